"""No frame lost or duplicated at rate 0 while both cores are busy.

Two busy-loop processes occupy the machine's 2 cores (each stops by itself after 480 s, the
longest the four runs may take on a loaded machine, and is killed by its pid at the end).
Looped and plain rate-0 replays of the synthetic default and of the real I-80 minute are
recorded by the recorder node over real DDS; the bag must hold every published frame exactly
once, by the recorder's counts and by recounting the bag.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.io import bagio
from tests.ros.helpers import replay_and_record

BUSY = "import time\nt = time.monotonic() + 480\nwhile time.monotonic() < t:\n    pass\n"


@pytest.fixture
def busy_cores():
    procs = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait()


def test_rate0_loses_nothing_with_both_cores_busy(tmp_path, i80_path, busy_cores):
    runs = [("synthetic looped", "", {"duration_s": 10.0, "loop": True, "passes": 4}, 400),
            ("synthetic plain", "", {"duration_s": 40.0}, 400),
            ("i80 looped", str(i80_path), {"duration_s": 10.0, "loop": True, "passes": 4}, 400),
            ("i80 plain", str(i80_path), {"duration_s": 60.0}, 600)]
    for i, (name, source, extra, n) in enumerate(runs):
        assert all(p.poll() is None for p in busy_cores), "load present during every run"
        bag, rep = replay_and_record(tmp_path, source, rate=0.0, extra=extra, bag=f"b{i}",
                                     timeout_s=90.0)
        assert rep.returncode == 0, f"{name}: {rep.stderr[-1500:]}"
        info = bagio.read_traffic(bag).integrity
        assert (info.published, info.written, info.missing, info.duplicated) == (n, n, 0, 0), \
            f"{name}: {info.summary()}"
        frames = np.array([s.frame for s in bagio.read_snapshots(bag)])
        assert len(frames) == n and np.all(np.diff(frames) == 1), name
