"""Runs on one machine cannot see each other: the bootstrap gives every run its own DDS domain
(flock'd claim + a probe for live participants) and refuses a second run in an explicitly
forced domain that another run holds. Real bootstraps, real replays, real bags."""
from __future__ import annotations

import importlib.util
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.io import bagio  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
BOOTSTRAP = ROOT / "ros2_ws" / "drivirl.py"


def _bootstrap_module():
    spec = importlib.util.spec_from_file_location("drivirl_bootstrap", BOOTSTRAP)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _env(domain: int | None = None) -> dict[str, str]:
    """The user's environment: no domain (default selection) unless one is forced."""
    env = dict(os.environ)
    for k in ("ROS_DOMAIN_ID", "DRIVIRL_DOMAIN_CLAIM", "DRIVIRL_DATA"):
        env.pop(k, None)
    if domain is not None:
        env["ROS_DOMAIN_ID"] = str(domain)
    return env


def _replay(tmp_path: Path, bag: str, *args: str, domain: int | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(BOOTSTRAP), "replay", "--bags-dir",
                             str(tmp_path), "--bag", bag, *args], env=_env(domain),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(p: subprocess.Popen, timeout_s: float = 150.0) -> tuple[int, str, str]:
    try:
        out, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        pytest.fail(f"run did not end in {timeout_s} s: {err[-2000:]}")
    return p.returncode, out, err


def _domain_of(stderr: str) -> int:
    m = re.search(r"ROS_DOMAIN_ID=(\d+) \(this run's own DDS domain", stderr)
    assert m, stderr[-2000:]
    return int(m.group(1))


def _locations(bag: Path) -> dict[tuple[str, bool], int]:
    out: dict[tuple[str, bool], int] = {}
    for s in bagio.read_snapshots(bag):
        out[(s.location, s.synthetic)] = out.get((s.location, s.synthetic), 0) + 1
    return out


def test_two_default_runs_record_only_their_own_traffic(tmp_path, i80_path):
    # 20 s of traffic at 2x real time: each streams for ~10 s, so the two runs overlap
    syn = _replay(tmp_path, "syn", "--rate", "2", "--duration", "20")
    real = _replay(tmp_path, "real", "--source", str(i80_path), "--rate", "2", "--duration", "20")
    t_started = time.monotonic()
    (rc_s, _, err_s), (rc_r, _, err_r) = _finish(syn), _finish(real)
    assert time.monotonic() - t_started > 8.0          # they did run at the same time
    assert rc_s == 0, err_s[-3000:]
    assert rc_r == 0, err_r[-3000:]
    d_syn, d_real = _domain_of(err_s), _domain_of(err_r)
    assert d_syn != d_real and d_syn != int(os.environ.get("ROS_DOMAIN_ID", "-1"))
    assert _locations(tmp_path / "syn") == {("us-101", True): 200}
    assert _locations(tmp_path / "real") == {("i-80", False): 200}


def _free_domain() -> int:
    """A domain no drivirl run holds and with no participants (released again for the test)."""
    boot = _bootstrap_module()
    for d in range(100, 0, -1):
        fd = boot._lock_domain(d)
        if fd is None:
            continue
        busy = boot._domain_has_participants(d)
        os.close(fd)
        if not busy:
            return d
    pytest.fail("no free DDS domain on this machine")


def test_second_run_in_a_forced_domain_refuses(tmp_path, i80_path):
    domain = _free_domain()
    log = tmp_path / "first.log"
    first = subprocess.Popen([sys.executable, str(BOOTSTRAP), "replay", "--bags-dir",
                              str(tmp_path), "--bag", "first", "--source", str(i80_path),
                              "--rate", "1"], env=_env(domain), stdout=open(log, "w"),
                             stderr=subprocess.STDOUT, text=True)
    try:
        t_end = time.monotonic() + 120        # the first run is up and streaming
        while "streaming started" not in log.read_text():
            assert first.poll() is None and time.monotonic() < t_end, log.read_text()[-3000:]
            time.sleep(0.1)
        second = _replay(tmp_path, "second", "--rate", "0", "--duration", "10", domain=domain)
        rc, out, err = _finish(second, 60)
        assert rc == 2, (rc, err[-2000:])
        lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and "Traceback" not in err, err
        assert f"ROS_DOMAIN_ID={domain} is in use by another drivirl run (pid {first.pid}" \
            in lines[0]
        assert not (tmp_path / "second").exists()
        t_end = time.monotonic() + 60         # frames published (progress line every 5 s)
        while not re.search(r"frame \d+/\d+ sim t=", log.read_text()):
            assert first.poll() is None and time.monotonic() < t_end, log.read_text()[-3000:]
            time.sleep(0.2)
    finally:
        first.send_signal(signal.SIGINT)                  # Ctrl-C: stops and closes its bag
        try:
            first.wait(timeout=60)
        except subprocess.TimeoutExpired:
            first.kill()
            pytest.fail("first run did not stop: " + log.read_text()[-3000:])
    assert first.returncode in (0, 130), log.read_text()[-2000:]
    locs = _locations(tmp_path / "first")
    assert list(locs) == [("i-80", False)] and locs[("i-80", False)] > 0


def test_default_selection_skips_claimed_and_populated_domains():
    """Domain d held by a run, d+1 with a live DDS participant (of no drivirl run): a default
    run starting its search at d takes d+2."""
    boot = _bootstrap_module()

    def unclaimed(k: int) -> bool:       # no other run (another test worker) holds domain k
        fd = boot._lock_domain(k)
        if fd is not None:
            os.close(fd)
        return fd is not None
    d = next(d for d in range(97, 1, -1)
             if all(unclaimed(k) and not boot._domain_has_participants(k)
                    for k in (d, d + 1, d + 2)))
    held = boot._lock_domain(d)
    assert held is not None
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=d + 1)
    node = rclpy.create_node("foreign_participant", context=ctx)
    got = None
    try:
        assert boot._domain_has_participants(d + 1)
        got, fd = boot.claim_domain({}, start=d)
        os.close(fd)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        os.close(held)
    assert got == d + 2
    forced, fd = boot.claim_domain({"ROS_DOMAIN_ID": str(d + 1)})
    assert forced == d + 1      # explicit is respected (no drivirl run holds it)
    os.close(fd)


def test_online_joins_only_a_live_train_publish_run_and_only_once():
    """``online --join N``: domain N must be held by a live ``train --bag B --publish`` run (it
    records and subscribes to nothing); one run joins it at a time; any other run's domain, or
    no run, is one line, exit 2. The trainer keeps its domain lock."""
    boot = _bootstrap_module()

    def unclaimed(k: int) -> bool:
        fd = boot._lock_domain(k)
        if fd is not None:
            os.close(fd)
        return fd is not None
    d = next(d for d in range(97, 1, -1) if unclaimed(d) and unclaimed(d - 1))
    trainer, other = boot._lock_domain(d), boot._lock_domain(d - 1)
    for fd, what in ((trainer, boot.JOINABLE), (other, "replay")):
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}: drivirl.py {what}\n".encode(), 0)
    joined = None
    try:
        got, joined, rest = boot.join_domain(["--ego", "44", "--join", str(d), "--closed-loop"])
        assert (got, rest) == (d, ["--ego", "44", "--closed-loop"]) and joined is not None
        assert boot._lock_domain(d) is None             # still the trainer's
        for bad in (str(d), str(d - 1), "x"):           # joined already; not a trainer; no run
            with pytest.raises(SystemExit) as ei:
                boot.join_domain(["--join", bad])
            assert ei.value.code == 2
        assert boot.join_domain(["--ego", "44"]) == (None, None, ["--ego", "44"])
    finally:
        for fd in (trainer, other, joined):
            if fd is not None:
                os.close(fd)
