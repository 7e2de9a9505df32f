"""The inspection commands on a live replay and on recorded bags: topics, echo, hz, bag info,
bag play (a played bag recorded again gives the same /traffic)."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.io import bagio
from drivirl_nodes.ros import launch
from tests.ros.helpers import wait_for

WS = Path(__file__).resolve().parents[2] / "ros2_ws"


def inspect(*args, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "drivirl_nodes.ros.inspect", *args],
                          capture_output=True, text=True, timeout=timeout_s)


@pytest.fixture(scope="module")
def live(tmp_path_factory, i80_path):
    """A replay at half real time (30 s of I-80 in 60 s wall: the five inspection processes
    of the live test each import, discover the graph and wait for a sample, ~5-8 s apiece on
    a loaded 2-core machine; at 1x the replay had ended before the last of them, once in a
    full run beside the heavy CPU tests) recorded into a bag."""
    tmp = tmp_path_factory.mktemp("inspect")
    proc = subprocess.Popen([sys.executable, str(WS / "start_replay.py"), "--source",
                             str(i80_path), "--rate", str(LIVE_RATE), "--duration", "30",
                             "--bags-dir",
                             str(tmp), "--bag", "live"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=dict(os.environ))
    assert wait_for(lambda: inspect("echo", "/clock", "--once", "--timeout", "20").returncode
                    == 0, 90), "the replay never published /clock"
    yield proc, tmp / "live"
    launch.stop([proc])


# the two tests of the one live replay (looked at while it runs, then its bag) run on one
# worker: the module is one work unit (tests/conftest.py ModuleScheduling)
LIVE_RATE = 0.5          # x real time of the live replay (its /clock at 10 Hz x this)


def test_topics_echo_hz_on_a_live_replay(live):
    proc, _ = live
    res = inspect("topics")
    assert res.returncode == 0, res.stderr
    assert re.search(r"^/traffic \[drivirl_msgs/msg/TrafficSnapshot\]  publishers: 1, "
                     r"subscribers: [1-9]", res.stdout, re.M), res.stdout
    assert "pub /drivirl_replay: reliable, volatile" in res.stdout
    assert "sub /drivirl_recorder: reliable, volatile" in res.stdout
    assert re.search(r"^/road .*\n(    .*\n)*    pub /drivirl_replay: reliable, transient_local",
                     res.stdout, re.M), res.stdout
    res = inspect("echo", "/traffic", "--once", "--field", "frame", "--timeout", "20")
    assert res.returncode == 0 and int(res.stdout.split("\n")[0]) >= 0, res.stderr
    res = inspect("echo", "/road", "--once", "--field", "name", "--timeout", "20")
    assert res.returncode == 0 and res.stdout.startswith("i-80"), (res.stdout, res.stderr)
    res = inspect("echo", "/traffic", "--once", "--field", "nope", "--timeout", "20")
    assert res.returncode == 2 and res.stderr.startswith("error: --field nope"), res.stderr
    assert "Traceback" not in res.stderr
    res = inspect("hz", "/clock", "--duration", "4")
    assert res.returncode == 0, res.stderr
    rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+)", res.stdout)]
    # 10 Hz frames at LIVE_RATE x real time
    assert rates and 5.0 * LIVE_RATE < np.median(rates) < 15.0 * LIVE_RATE, res.stdout
    assert proc.poll() is None, "the replay must still be running while we look"


def test_bag_info_and_play_into_a_recorder(live, tmp_path):
    proc, bag = live
    proc.communicate(timeout=240)
    assert proc.returncode == 0
    res = inspect("bag", "info", str(bag))
    assert res.returncode == 0, res.stderr
    frames = bagio.read_snapshots(bag)
    assert len(frames) == 300
    assert "Topic: /traffic | Type: drivirl_msgs/msg/TrafficSnapshot | Count: 300 |" in res.stdout
    assert re.search(r"^Start: +\w{3} \d\d \d{4} \d\d:\d\d:\d\d\.\d{9} UTC", res.stdout,
                     re.M)
    assert re.search(r"^Bag size: +[0-9.]+ (KiB|MiB)$", res.stdout, re.M)
    assert re.search(r"^Storage id: +mcap$", res.stdout, re.M)
    # integer ns as ros2 bag info prints them; stamps are whole microseconds (no float64 noise)
    assert re.search(r"^Duration: +29\.900000000s$", res.stdout, re.M), res.stdout
    assert "drivirl.synthetic: false" in res.stdout
    assert "drivirl.source: NGSIM-derived" in res.stdout

    rec = launch.start("recorder", {"bag_name": "again", "bags_dir": str(tmp_path)},
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        res = inspect("bag", "play", str(bag), "--rate", "0", "--wait-for-subscribers", "1")
    finally:
        launch.stop([rec])
    assert res.returncode == 0, res.stderr
    again = bagio.read_snapshots(tmp_path / "again")
    assert [s.frame for s in again] == [s.frame for s in frames]
    for a, b in zip(again, frames):
        assert a.t_s == b.t_s and np.array_equal(a.id, b.id) and np.array_equal(a.lane, b.lane)
        for name in ("x", "y", "vx", "vy", "ax", "ay", "length", "width"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    info = bagio.open_reader(tmp_path / "again")
    counts = {c.topic: c.msgcount for c in info.connections}
    info.close()
    assert counts["/clock"] == 300 and counts["/road"] == 1


def test_bag_commands_bad_input(tmp_path):
    res = inspect("bag", "info", str(tmp_path / "missing"))
    assert res.returncode == 2 and res.stderr.startswith("error: ")
    assert "bag not found" in res.stderr
    res = inspect("bag", "play", str(tmp_path / "missing"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
