"""Closed-loop recordings are not human demonstrations: train and report refuse them.

(The live ROS closed loop itself, replay integrating /planner/plan, is not built yet; see the
README's closed-loop section.)"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.core.errors import DataError  # noqa: E402
from drivirl_nodes.io import conversions as cv  # noqa: E402
from drivirl_nodes.pipeline import training  # noqa: E402
from drivirl_nodes.pipeline.sources import load_source, select  # noqa: E402
from tests.ros.helpers import write_messages  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _bag(path: Path, i80_path: Path, custom: dict | None) -> Path:
    src = load_source(i80_path)
    tracks = select(src.tracks, duration_s=2.0)
    items = [("/road", "drivirl_msgs/msg/RoadDescription", 1, cv.road_to_msg(src.road))]
    for i, s in enumerate(cv.snapshots_from_tracks(tracks)):
        items.append(("/traffic", "drivirl_msgs/msg/TrafficSnapshot", 2 + i,
                      cv.snapshot_to_msg(s)))
    return write_messages(path, items, custom_data=custom)


def test_train_and_report_refuse_closed_loop_bags(tmp_path, i80_path):
    open_loop = _bag(tmp_path / "open", i80_path, {"drivirl.recorder": "test"})
    closed = _bag(tmp_path / "closed", i80_path, {training.CLOSED_LOOP_BAG_KEY: "54"})
    assert len(training.load_bag(open_loop).tracks) > 0          # the same bag, unmarked, loads
    with pytest.raises(DataError) as ei:
        training.load_bag(closed)
    msg = str(ei.value)
    assert "closed-loop recording (ego 54" in msg and "\n" not in msg and str(closed) in msg
    for script in ("start_training.py", "start_report.py"):
        res = subprocess.run([sys.executable, str(ROOT / "ros2_ws" / script), "--bag",
                              str(closed), "--scheduler", "serial"],
                             capture_output=True, text=True, timeout=120)
        last = res.stderr.strip().splitlines()[-1]
        assert res.returncode == 2 and last.startswith("error: "), res.stderr
        assert "closed-loop recording" in last and "Traceback" not in res.stderr
