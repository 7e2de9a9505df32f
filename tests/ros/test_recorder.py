"""Recorder: no loss at 20x real time, clean close on SIGTERM, complete chunks survive kill -9."""
from __future__ import annotations

import re
import signal
import subprocess
import time

import numpy as np
import pytest
import yaml

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.io import bagio
from drivirl_nodes.ros import launch
from tests.ros.helpers import wait_for


def _start_pair(tmp_path, source, rate, name, **extra):
    """Recorder and replay; the replay's log (progress every 0.5 s) in ``<name>.replay.log``."""
    rec = launch.start("recorder", {"bag_name": name, "bags_dir": str(tmp_path)}, quiet=True)
    log = open(tmp_path / f"{name}.replay.log", "w")  # noqa: SIM115 (the child holds it)
    rep = launch.start("replay", {"source": str(source), "rate": rate, "wait_for_subscribers": 1,
                                  "markers_hz": 5.0, "progress_period_s": 0.5, **extra},
                       stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return rec, rep


def _replay_log(tmp_path, name) -> str:
    return (tmp_path / f"{name}.replay.log").read_text()


def _published(tmp_path, name) -> int:
    """Frames the replay has published by its last progress line (0 before the first)."""
    got = re.findall(r"frame (\d+)/\d+ sim t=", _replay_log(tmp_path, name))
    return int(got[-1]) if got else 0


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
        # 20 s of sim time published (the recorder written within 100 frames of it), however
        # long the two processes took to start: not a fixed sleep
        assert wait_for(lambda: _published(tmp_path, "k") >= 200 or rep.poll() is not None,
                        120.0), _replay_log(tmp_path, "k")[-2000:]
        assert rep.poll() is None, _replay_log(tmp_path, "k")[-2000:]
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
    rec, rep = _start_pair(tmp_path, i80_path, 0.0, "loop", duration_s=3.0, loop=True,
                           markers_hz=0.0)
    try:    # six passes of the 30-frame window streamed, however long start-up took, then 3 s
        # for the recorder to write what it has received (it may run up to 100 frames behind)
        assert wait_for(lambda: _replay_log(tmp_path, "loop").count("streaming started") >= 6
                        or rep.poll() is not None, 120.0), _replay_log(tmp_path, "loop")[-2000:]
        time.sleep(3.0)
    finally:
        launch.stop([rep])
        launch.stop([rec])
    snaps = bagio.read_snapshots(tmp_path / "loop")
    frames = np.array([s.frame for s in snaps])
    stamps = np.array([s.t_s for s in snaps])
    assert len(frames) > 60, "more than one pass of the 30-frame window"
    assert np.all(np.diff(frames) == 1)
    assert np.allclose(np.diff(stamps), 0.1, atol=1e-6)
