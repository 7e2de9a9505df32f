"""``bag info`` only reads, and says what it read: on a bag still being recorded it describes
the complete chunks so far without writing a ``<bag>.recovered`` beside it (one written then
went stale as the recording went on, and every later reader used it); its stamps and durations
are whole microseconds (float64 epoch seconds had put noise in the nanoseconds: 29.900000129 s).
Real recorder and replay processes over DDS, a real MCAP bag."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.io import bagio
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.ros import launch


def bag_info(bag: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "drivirl_nodes.ros.inspect", "bag", "info",
                           str(bag)], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ))


def traffic_count(text: str) -> int:
    m = re.search(r"Topic: /traffic \| Type: \S+ \| Count: (\d+) \|", text)
    assert m, text
    return int(m.group(1))


def test_epoch_stamps_are_whole_microseconds() -> None:
    """An NGSIM epoch time: the old nanosecond rounding stamped 1113433136.6 s as
    ...599999872 ns; 300 frames later the difference was 29.900000128 s."""
    t0 = 1113433136.6
    ns = [cv.stamp_ns(cv.stamp_from_seconds(t0 + f * 0.1)) for f in range(300)]
    assert ns[0] == 1_113_433_136_600_000_000
    assert [b - a for a, b in zip(ns, ns[1:])] == [100_000_000] * 299
    for t in (t0, t0 + 12.3, 0.0, 1.5e-3):           # seconds -> stamp -> seconds -> stamp
        s = cv.stamp_from_seconds(t)
        assert cv.stamp_from_seconds(cv.seconds_from_stamp(s)) == s
    assert cv.stamp_ns(cv.stamp_from_ns(1_113_433_136_600_000_123)) == 1_113_433_136_600_000_123


def test_bag_info_of_a_bag_being_recorded_only_reads(tmp_path, i80_path) -> None:
    rec = launch.start("recorder", {"bag_name": "live", "bags_dir": str(tmp_path)},
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rep = None
    try:
        rep = subprocess.Popen(launch.node_command("replay", {
            "source": str(i80_path), "rate": 1.0, "duration_s": 40.0, "wait_for_subscribers": 1,
            "markers_hz": 0.0}), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
            start_new_session=True)
        mcap = tmp_path / "live" / "live.mcap"       # a first chunk is on disk (>= 1 s old)
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and not (mcap.exists() and mcap.stat().st_size > 20_000):
            time.sleep(0.05)
        during = bag_info(tmp_path / "live")
        assert rep.poll() is None and rec.poll() is None, "the recording must still go on"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["live"], \
            "bag info wrote beside the bag"
    finally:
        if rep is not None:
            launch.stop([rep])         # the replay first: the recorder closes the bag last
        launch.stop([rec])
    assert during.returncode == 0, during.stderr
    assert re.search(r"^Incomplete: +no metadata\.yaml", during.stdout, re.M), during.stdout
    assert re.search(r"^Bag path: +\S+/live$", during.stdout, re.M), during.stdout
    assert traffic_count(during.stdout) > 0
    # closed by the recorder now: complete, and the duration has no stamp noise
    done = bag_info(tmp_path / "live")
    assert done.returncode == 0, done.stderr
    assert "Incomplete:" not in done.stdout
    n = traffic_count(done.stdout)
    assert n == len(bagio.read_snapshots(tmp_path / "live")) >= 10
    assert traffic_count(during.stdout) < n          # read while the recording went on
    span_ds = n - 1                                       # frames at 0.1 s
    assert re.search(rf"^Duration: +{span_ds // 10}\.{span_ds % 10}00000000s$", done.stdout,
                     re.M), done.stdout
    assert re.search(r"^Start: +.* UTC \(\d+\.\d00000000\)$", done.stdout, re.M), done.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live"]
