"""The README's second-terminal flow, run as written through ``drivirl.py`` (issue 22): a live
``replay`` claims its own DDS domain and prints it; ``ROS_DOMAIN_ID=N drivirl.py topics``,
``echo --once`` and ``hz`` look at it from "another terminal" without being refused (looking is
read-only: it does not claim the run's domain), ``--run PID`` finds it without the variable;
the replay answers parameter services while it streams and takes ``--ros-args -p``; a
``bag play`` is watched by ``echo`` the same way and stops on Ctrl-C with one line, exit 130."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

import rclpy
from rcl_interfaces.srv import GetParameters

from drivirl_nodes.ros import launch
from tests.ros.flows_helpers import ROOT, interrupt_when, sandbox

BOOTSTRAP = ROOT / "ros2_ws" / "drivirl.py"


def _user_env(tmp: Path, domain: int | None = None) -> dict[str, str]:
    """A user's shell: no claimed domain (unless ``ROS_DOMAIN_ID=N`` is typed)."""
    env = sandbox(tmp)
    for k in ("ROS_DOMAIN_ID", "DRIVIRL_DOMAIN_CLAIM"):
        env.pop(k, None)
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    return env


def drivirl(tmp: Path, *args: str, domain: int | None = None, timeout_s: float = 90.0
            ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(BOOTSTRAP), *map(str, args)],
                          env=_user_env(tmp, domain), capture_output=True, text=True,
                          timeout=timeout_s, cwd=str(ROOT))


def _wait_line(path: Path, pattern: str, proc: subprocess.Popen, timeout_s: float) -> re.Match:
    t_end = time.monotonic() + timeout_s
    while True:
        m = re.search(pattern, path.read_text())
        if m:
            return m
        if proc.poll() is not None or time.monotonic() > t_end:
            pytest.fail(f"no {pattern!r} (exit {proc.poll()}): {path.read_text()[-3000:]}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def live(tmp_path_factory, i80_path):
    """``drivirl.py replay`` at real time on I-80 (60 s), in a user's environment."""
    tmp = tmp_path_factory.mktemp("live_flow")
    log = tmp / "replay.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, str(BOOTSTRAP), "replay", "--source",
                                 str(i80_path), "--rate", "1", "--bag", "live", "--ros-args",
                                 "-p", "replay:progress_period_s:=2.5"], env=_user_env(tmp),
                                stdout=fh, stderr=subprocess.STDOUT, text=True, cwd=str(ROOT))
    try:
        domain = int(_wait_line(log, r"ROS_DOMAIN_ID=(\d+) \(this run's own DDS domain", proc,
                                120).group(1))
        _wait_line(log, r"streaming started", proc, 120)
        yield tmp, proc, domain
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()


def test_second_terminal_topics_echo_hz_on_the_printed_domain(live):
    tmp, proc, domain = live
    res = drivirl(tmp, "topics", domain=domain)
    assert res.returncode == 0, res.stderr
    assert "in use by another drivirl run" not in res.stderr
    assert re.search(r"^/traffic \[drivirl_msgs/msg/TrafficSnapshot\]  publishers: 1, "
                     r"subscribers: [1-9]", res.stdout, re.M), res.stdout
    res = drivirl(tmp, "echo", "/traffic", "--once", "--field", "frame", domain=domain)
    assert res.returncode == 0, res.stderr
    assert int(res.stdout.split("\n")[0]) >= 0
    res = drivirl(tmp, "echo", "/traffic", "--once", "--no-arr", domain=domain)
    assert res.returncode == 0 and re.search(r"^x: '?<sequence type: \w+, length: \d+>", res.stdout,
                                             re.M), res.stdout
    res = drivirl(tmp, "hz", "/traffic", "--duration", "4", domain=domain)
    assert res.returncode == 0, res.stderr
    rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+)", res.stdout)]
    assert rates and 5.0 < np.median(rates) < 15.0, res.stdout       # 10 Hz at 1x
    assert proc.poll() is None, "the replay must still be running while we look"


def test_inspector_finds_the_run_without_the_variable(live):
    tmp, proc, domain = live
    res = drivirl(tmp, "runs")
    assert re.search(rf"^ROS_DOMAIN_ID={domain}  pid {proc.pid}: drivirl.py replay$",
                     res.stdout, re.M), res.stdout
    res = drivirl(tmp, "echo", "/traffic", "--once", "--field", "location", "--run",
                  str(proc.pid))
    assert res.returncode == 0 and res.stdout.startswith("i-80"), res.stderr
    assert f"looking at the live run in ROS_DOMAIN_ID={domain}" in res.stderr


def test_replay_answers_parameter_services_while_streaming_and_takes_ros_args(live):
    _tmp, proc, domain = live
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        node = rclpy.create_node("flows_param_probe", context=ctx)
        cli = node.create_client(GetParameters, "/drivirl_replay/get_parameters")
        assert cli.wait_for_service(timeout_sec=30), "no parameter service"
        t0 = time.monotonic()
        fut = cli.call_async(GetParameters.Request(names=["progress_period_s", "rate"]))
        ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.spin_until_future_complete(fut, timeout_sec=10)
        assert fut.done(), "get_parameters unanswered for 10 s while streaming"
        values = [v.double_value for v in fut.result().values]
        assert values == [2.5, 1.0]            # the --ros-args -p override, the --rate
        assert time.monotonic() - t0 < 10
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    assert proc.poll() is None


def test_wrongly_typed_ros_arg_is_one_line(tmp_path):
    res = drivirl(tmp_path, "replay", "--no-record", "--ros-args", "-p", "replay:rate:=fast")
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr[-3000:]
    assert "'rate'" in lines[0] and "string 'fast'" in lines[0], lines
    res = drivirl(tmp_path, "replay", "--ros-args", "--remap", "a:=b")
    assert res.returncode == 2 and "not supported here" in res.stderr


def test_no_domain_line_for_help_and_offline_commands(tmp_path):
    for args in (("replay", "--help"), ("protocol", "--help"), ("bag", "info", "missing")):
        res = drivirl(tmp_path, *args)
        assert "ROS_DOMAIN_ID" not in res.stderr, (args, res.stderr)


def test_bag_play_watched_by_echo_then_ctrl_c(tmp_path, i80_bag):
    log = tmp_path / "play.log"
    with open(log, "w") as fh:
        play = subprocess.Popen([sys.executable, str(BOOTSTRAP), "bag", "play", str(i80_bag),
                                 "--rate", "1"], env=_user_env(tmp_path), stdout=fh,
                                stderr=subprocess.STDOUT, text=True, cwd=str(ROOT))
    try:
        domain = int(_wait_line(log, r"ROS_DOMAIN_ID=(\d+) \(this run's own", play, 90).group(1))
        res = drivirl(tmp_path, "echo", "/traffic", "--once", "--field", "frame", domain=domain)
        assert res.returncode == 0, res.stderr
        assert int(res.stdout.split("\n")[0]) >= 0
        _wait_line(log, r"bag play i80:", play, 30)              # its progress bar
        play.send_signal(signal.SIGINT)
        play.wait(timeout=60)
    finally:
        if play.poll() is None:
            play.kill()
            play.wait(timeout=10)
    text = log.read_text()
    assert play.returncode == 130, text[-3000:]
    assert "Traceback" not in text
    assert len(re.findall(r"^\[drivirl\] interrupted \(SIGINT\): bag play stopped after \d+ "
                          r"messages$", text, re.M)) == 1, text[-3000:]


def test_ctrl_c_protocol_is_one_line_exit_130(tmp_path, i80_path):
    env = sandbox(tmp_path)
    res = interrupt_when([sys.executable, "-m", "drivirl_nodes.pipeline.protocol_cli",
                          "--source", str(i80_path), "--workers", "2", "--max-drivers", "4"],
                         env, lambda text: "scenes + fits" in text, tmp_path)
    assert res.code == 130, res.err[-3000:]
    assert "Traceback" not in res.err, res.err[-3000:]
    assert len(res.lines("[drivirl] interrupted")) == 1, res.err[-3000:]


def test_ctrl_c_closedloop_is_one_line_exit_130_and_writes_no_report(tmp_path, ngsim_dir):
    env = sandbox(tmp_path)
    res = interrupt_when([sys.executable, "-m", "drivirl_nodes.pipeline.closed_loop_cli",
                          "--data", str(ngsim_dir), "--source", "i80", "--max-egos", "2",
                          "--name", "cl"], env, lambda text: "scenes + fits" in text
                         or "egos" in text, tmp_path)
    assert res.code == 130, res.err[-3000:]
    assert "Traceback" not in res.err, res.err[-3000:]
    assert len(res.lines("[drivirl] interrupted")) == 1, res.err[-3000:]
    assert not (tmp_path / "reports" / "cl").exists()



def test_wrongly_typed_parameter_of_a_node_run_directly_is_one_line(tmp_path):
    """``ros2 run``'s way (the node executable, no config file): rclpy's type error is one
    line, exit 2, not a traceback."""
    res = subprocess.run([*launch.node_executable("replay"), "--ros-args", "-p", "rate:=fast"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "'rate'" in lines[0] and "STRING" in lines[0], res.stderr
