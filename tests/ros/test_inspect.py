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
    return inspect_all([args], timeout_s)[0]


def inspect_all(arg_lists, timeout_s: float = 120.0) -> list[subprocess.CompletedProcess]:
    """The inspection commands run side by side (each its own process and DDS participant, as
    from several terminals); their results in the order given."""
    cmds = [[sys.executable, "-m", "drivirl_nodes.ros.inspect", *args] for args in arg_lists]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for c in cmds]
    out = []
    try:
        for cmd, proc in zip(cmds, procs):
            stdout, stderr = proc.communicate(timeout=timeout_s)
            out.append(subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return out


@pytest.fixture(scope="module")
def live(tmp_path_factory, i80_path):
    """A replay at real time (30 s of I-80 in 30 s wall) recorded into a bag. The five
    inspection processes of the live test each import, discover the graph and wait for a
    sample, ~5-8 s apiece on a loaded 2-core machine: one after the other they once outlasted
    a 1x replay in a full run beside the heavy CPU tests (then it ran at 0.5x: 60 s wall);
    they now run side by side."""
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
LIVE_RATE = 1.0          # x real time of the live replay (its /clock at 10 Hz x this)


def test_topics_echo_hz_on_a_live_replay(live):
    proc, _ = live
    topics, traffic, road, nope, hz = inspect_all([
        ("topics",), ("echo", "/traffic", "--once", "--field", "frame", "--timeout", "20"),
        ("echo", "/road", "--once", "--field", "name", "--timeout", "20"),
        ("echo", "/traffic", "--once", "--field", "nope", "--timeout", "20"),
        ("hz", "/clock", "--duration", "4")])
    assert proc.poll() is None, "the replay must still be running while we look"
    res = topics
    assert res.returncode == 0, res.stderr
    assert re.search(r"^/traffic \[drivirl_msgs/msg/TrafficSnapshot\]  publishers: 1, "
                     r"subscribers: [1-9]", res.stdout, re.M), res.stdout
    assert "pub /drivirl_replay: reliable, volatile" in res.stdout
    assert "sub /drivirl_recorder: reliable, volatile" in res.stdout
    assert re.search(r"^/road .*\n(    .*\n)*    pub /drivirl_replay: reliable, transient_local",
                     res.stdout, re.M), res.stdout
    res = traffic
    assert res.returncode == 0 and int(res.stdout.split("\n")[0]) >= 0, res.stderr
    res = road
    assert res.returncode == 0 and res.stdout.startswith("i-80"), (res.stdout, res.stderr)
    res = nope
    assert res.returncode == 2 and res.stderr.startswith("error: --field nope"), res.stderr
    assert "Traceback" not in res.stderr
    res = hz
    assert res.returncode == 0, res.stderr
    rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+)", res.stdout)]
    # 10 Hz frames at LIVE_RATE x real time
    assert rates and 5.0 * LIVE_RATE < np.median(rates) < 15.0 * LIVE_RATE, res.stdout


def test_bag_info_and_play_into_a_recorder(live, tmp_path):
    proc, bag = live
    proc.communicate(timeout=240)
    assert proc.returncode == 0
    # the recorder of the bag played below starts up while `bag info` reads (the live replay
    # is over: it records nothing before the play)
    rec = launch.start("recorder", {"bag_name": "again", "bags_dir": str(tmp_path)},
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        res = inspect("bag", "info", str(bag))
        assert res.returncode == 0, res.stderr
        frames = bagio.read_snapshots(bag)
        assert len(frames) == 300
        assert "Topic: /traffic | Type: drivirl_msgs/msg/TrafficSnapshot | Count: 300 |" \
            in res.stdout
        assert re.search(r"^Start: +\w{3} \d\d \d{4} \d\d:\d\d:\d\d\.\d{9} UTC", res.stdout,
                         re.M)
        assert re.search(r"^Bag size: +[0-9.]+ (KiB|MiB)$", res.stdout, re.M)
        assert re.search(r"^Storage id: +mcap$", res.stdout, re.M)
        # integer ns as ros2 bag info prints them; stamps are whole microseconds (no float64
        # noise)
        assert re.search(r"^Duration: +29\.900000000s$", res.stdout, re.M), res.stdout
        assert "drivirl.synthetic: false" in res.stdout
        assert "drivirl.source: NGSIM-derived" in res.stdout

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
    res, play = inspect_all([("bag", "info", str(tmp_path / "missing")),
                             ("bag", "play", str(tmp_path / "missing"))])
    assert res.returncode == 2 and res.stderr.startswith("error: ")
    assert "bag not found" in res.stderr
    res = play
    assert res.returncode == 2 and "Traceback" not in res.stderr
