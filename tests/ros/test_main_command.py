"""The README's main command: with no data it replays the embedded synthetic default and records a
bag labelled synthetic; with the data setting it does the same on a real source."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.io import bagio

SCRIPT = Path(__file__).resolve().parents[2] / "ros2_ws" / "start_replay.py"


def _run(tmp_path, *args, data=None):
    env = dict(os.environ)
    env.pop("DRIVIRL_DATA", None)
    if data:
        env["DRIVIRL_DATA"] = str(data)
    return subprocess.run([sys.executable, str(SCRIPT), "--bags-dir", str(tmp_path), *args],
                          env=env, capture_output=True, text=True, timeout=300)


def _custom(bag):
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return meta.get("custom_data") or {}


def test_no_data_replays_the_synthetic_default(tmp_path):
    res = _run(tmp_path, "--rate", "0", "--duration", "20", "--bag", "syn")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "synthetic" in res.stdout.lower() and "SYNTHETIC" in res.stderr
    bag = tmp_path / "syn"
    assert _custom(bag)["drivirl.synthetic"] == "true"
    assert "not NGSIM" in _custom(bag)["drivirl.source"]
    snaps = bagio.read_snapshots(bag)
    assert len(snaps) == 200 and all(s.synthetic for s in snaps)
    assert sum(len(s.id) for s in snaps) > 200 * 20, "multi-lane traffic, not a handful of cars"


def test_data_setting_replays_real_rows(tmp_path, ngsim_dir):
    res = _run(tmp_path, "--rate", "0", "--duration", "10", "--bag", "real", data=ngsim_dir)
    assert res.returncode == 0, res.stderr[-3000:]
    bag = tmp_path / "real"
    assert _custom(bag)["drivirl.synthetic"] == "false"
    snaps = bagio.read_snapshots(bag)
    assert len(snaps) == 100 and not any(s.synthetic for s in snaps)
    assert snaps[0].location == "i-80"
