"""Helpers of the user-flow tests: the startup scripts run as a user runs them (their own
process, their own output), in a sandbox project root so bags/, runs/ and reports/ of the
checkout are never touched, and interrupted the way a terminal does (one SIGINT)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivirl_nodes.paths import CACHE_DIR

ROOT = Path(__file__).resolve().parents[2]
WS = ROOT / "ros2_ws"


def sandbox(tmp: Path) -> dict[str, str]:
    """An environment whose project root is ``tmp`` (config/ and src/ linked to the checkout's,
    bags/, runs/, reports/ its own; the data cache shared)."""
    tmp.mkdir(parents=True, exist_ok=True)
    for name in ("config", "src"):
        if not (tmp / name).exists():
            (tmp / name).symlink_to(ROOT / name)
    env = dict(os.environ)
    env.update(DRIVIRL_ROOT=str(tmp), DRIVIRL_CACHE=str(CACHE_DIR))
    return env


def script(name: str, *args: str) -> list[str]:
    return [sys.executable, str(WS / f"start_{name}.py"), *map(str, args)]


def module(mod: str, *args: str) -> list[str]:
    return [sys.executable, "-m", mod, *map(str, args)]


@dataclass
class Ended:
    code: int
    out: str
    err: str

    def lines(self, prefix: str) -> list[str]:
        return [ln for ln in self.err.replace("\r", "\n").splitlines() if ln.startswith(prefix)]


def run(cmd: list[str], env: dict[str, str], timeout_s: float = 180.0, cwd: Path = ROOT
        ) -> Ended:
    res = subprocess.run(cmd, env=env, cwd=str(cwd), capture_output=True, text=True,
                         timeout=timeout_s)
    return Ended(res.returncode, res.stdout, res.stderr)


def interrupt_when(cmd: list[str], env: dict[str, str], ready, tmp: Path,
                   timeout_s: float = 240.0, cwd: Path = ROOT) -> Ended:
    """Start ``cmd``; once ``ready(stdout + stderr so far)`` is true send one SIGINT (a
    terminal's Ctrl-C reaching the command, as drivirl.py forwards it); wait for the end."""
    out_f, err_f = tmp / f"out-{time.monotonic_ns()}", tmp / f"err-{time.monotonic_ns()}"
    with open(out_f, "w") as o, open(err_f, "w") as e:
        proc = subprocess.Popen(cmd, env=env, cwd=str(cwd), stdout=o, stderr=e, text=True,
                                start_new_session=True)
    try:
        t_end = time.monotonic() + timeout_s
        while not ready(out_f.read_text() + err_f.read_text()):
            if proc.poll() is not None or time.monotonic() > t_end:
                pytest.fail(f"never ready (exit {proc.poll()}): {err_f.read_text()[-3000:]}")
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    return Ended(proc.returncode, out_f.read_text(), err_f.read_text())


def hidden_leftovers(*dirs: Path) -> list[Path]:
    """Temporary (.partial-/.old-) directories left in ``dirs``."""
    return [p for d in dirs if d.is_dir() for p in d.iterdir()
            if p.name.startswith(".") and (".partial-" in p.name or ".old-" in p.name)]
