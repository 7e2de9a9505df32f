"""Recorder: no loss at 20x real time, clean close on SIGTERM, complete chunks survive kill -9."""
from __future__ import annotations

import signal
import time

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.io import bagio
from drivirl_nodes.ros import launch


def _start_pair(tmp_path, source, rate, name):
    rec = launch.start("recorder", {"bag_name": name, "bags_dir": str(tmp_path)}, quiet=True)
    rep = launch.start("replay", {"source": str(source), "rate": rate, "wait_for_subscribers": 1,
                                  "markers_hz": 5.0}, quiet=True)
    return rec, rep


def test_sigterm_closes_bag_and_20x_loses_nothing(tmp_path, i80_path):
    rec, rep = _start_pair(tmp_path, i80_path, 20.0, "b")
    try:
        assert rep.wait(timeout=120) == 0
        rec.send_signal(signal.SIGTERM)
        assert rec.wait(timeout=30) == 0
    finally:
        launch.stop([rec, rep])
    bag = tmp_path / "b"
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts["/traffic"] == 601 and counts["/clock"] == 601
    assert counts["/road"] == 1                       # latched, recorded with its QoS
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
           for t in meta["topics_with_message_count"]}
    assert "transient_local" in str(qos["/road"]).lower()
    assert len(bagio.read_snapshots(bag)) == 601


def test_kill9_leaves_every_complete_chunk_readable(tmp_path, i80_path):
    rec, rep = _start_pair(tmp_path, i80_path, 4.0, "k")
    try:
        time.sleep(8.0)                                # ~ (8 s - startup) x 4 of sim time recorded
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
    finally:
        launch.stop([rec, rep])
    bag = tmp_path / "k"
    assert not (bag / "metadata.yaml").exists()        # the writer never closed
    snaps = bagio.read_snapshots(bag)                  # recovers into k.recovered
    assert (tmp_path / "k.recovered" / "metadata.yaml").exists()
    assert any(bag.glob("*.mcap")), "the original is left in place"
    frames = np.array([s.frame for s in snaps])
    assert 20 <= len(frames) < 601
    assert np.array_equal(frames, np.arange(frames[0], frames[0] + len(frames))), "no hole"


def test_loop_continues_time_and_frames(tmp_path, i80_path):
    """--loop: the second pass continues the clock and the frame numbers (no jump back)."""
    rec = launch.start("recorder", {"bag_name": "loop", "bags_dir": str(tmp_path)}, quiet=True)
    rep = launch.start("replay", {"source": str(i80_path), "rate": 0.0, "wait_for_subscribers": 1,
                                  "duration_s": 3.0, "loop": True, "markers_hz": 0.0}, quiet=True)
    try:
        time.sleep(8.0)
    finally:
        launch.stop([rep])
        launch.stop([rec])
    snaps = bagio.read_snapshots(tmp_path / "loop")
    frames = np.array([s.frame for s in snaps])
    stamps = np.array([s.t_s for s in snaps])
    assert len(frames) > 60, "more than one pass of the 30-frame window"
    assert np.all(np.diff(frames) == 1)
    assert np.allclose(np.diff(stamps), 0.1, atol=1e-6)
