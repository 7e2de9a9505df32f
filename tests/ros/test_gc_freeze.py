"""Every node freezes its start-up heap (common.run): a full garbage-collector pass over a
replay's messages and the imported libraries stalled it for ~90 ms, a burst of late snapshots
at 10x that made the planner miss deadlines it had met."""
from __future__ import annotations

import re
import subprocess

import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.ros import launch


def test_replay_freezes_its_start_up_heap(i80_path):
    """Logged at DEBUG: ``--log-level debug`` shows it."""
    res = subprocess.run([*launch.node_command("replay", {"source": str(i80_path),
                                                         "duration_s": 1.0, "rate": 0.0}),
                          "--log-level", "debug"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    found = re.search(r"start-up heap frozen: (\d+) objects", res.stderr)
    assert found, res.stderr[-2000:]
    assert int(found.group(1)) > 50_000      # the libraries and the I-80 minute's messages


def test_heap_freeze_is_not_logged_at_info():
    """A detail, not news for every node of every run (issue 22)."""
    res = subprocess.run(launch.node_command("replay", {"duration_s": 0.5, "rate": 0.0}),
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "replay finished" in res.stderr
    assert "heap frozen" not in res.stderr
