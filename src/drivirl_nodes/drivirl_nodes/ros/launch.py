"""Process wiring for the startup scripts (our stand-in for ``ros2 launch``).

Each node runs as its own OS process: ``python -m drivirl_nodes.ros.nodes.<node> --ros-args
--params-file config/<node>.yaml --params-file <overrides>``. ``stop`` sends SIGINT, then SIGTERM,
then SIGKILL, waiting between steps, so nodes close their files cleanly. ``Supervisor`` is a
run's set of nodes: it notices a node that dies (which one, its exit code), turns
SIGINT/SIGTERM/SIGHUP into one clean stop, and a second Ctrl-C into a note, not a traceback.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dataclasses import dataclass
from collections.abc import Callable

import yaml

from drivirl_nodes.paths import CONFIG_DIR as CONFIG  # noqa: E402
from drivirl_nodes.paths import PROJECT_ROOT as ROOT  # noqa: E402


def node_command(node: str, overrides: dict | None = None, node_name: str | None = None) -> list[str]:
    """Command line of one node with its YAML config and parameter overrides."""
    cmd = [sys.executable, "-m", f"drivirl_nodes.ros.nodes.{node}", "--ros-args"]
    cfg = CONFIG / f"{node}.yaml"
    if cfg.exists():
        cmd += ["--params-file", str(cfg)]
    if overrides:
        fd, path = tempfile.mkstemp(prefix=f"drivirl_{node}_", suffix=".yaml")
        with os.fdopen(fd, "w") as fh:
            yaml.safe_dump({"/**": {"ros__parameters": overrides}}, fh)
        cmd += ["--params-file", path]
    if node_name:
        cmd += ["-r", f"__node:={node_name}"]
    return cmd


def start(node: str, overrides: dict | None = None, *, quiet: bool = False, **popen) -> subprocess.Popen:
    """Start one node process (its own process group, so a terminal Ctrl-C reaches us first)."""
    out = subprocess.DEVNULL if quiet else None
    return subprocess.Popen(node_command(node, overrides), stdout=popen.pop("stdout", out),
                            stderr=popen.pop("stderr", out), start_new_session=True, **popen)


def stop(procs: list[subprocess.Popen], timeout_s: float = 15.0) -> None:
    """SIGINT every process, then escalate for those that do not exit in time."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        alive = [p for p in procs if p.poll() is None]
        if not alive:
            return
        for p in alive:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        t_end = time.monotonic() + timeout_s
        for p in alive:
            try:
                p.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass


def report_bag(path: Path) -> bool:
    """Print what a recorded bag holds (one line); False when no complete bag is there."""
    if not (Path(path) / "metadata.yaml").exists():
        print(f"[drivirl] no bag was written at {path}", file=sys.stderr)
        return False
    from drivirl_nodes.io.bagio import open_reader
    reader = open_reader(path)
    counts = {c.topic: c.msgcount for c in reader.connections}
    reader.close()
    print(f"[drivirl] bag {path}: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())),
          flush=True)
    return True


@dataclass(frozen=True)
class Outcome:
    """How a supervised run ended: ``finished`` (the main node exited), ``signal`` (SIGINT /
    SIGTERM / SIGHUP to us) or ``died`` (another node exited first); ``code`` is the process
    exit status that ended it (the signal number for ``signal``)."""

    reason: str
    node: str = ""
    code: int = 0

    @property
    def exit_code(self) -> int:
        """Our exit code: 0 for a clean end, 128 + signal, else non-zero."""
        if self.reason == "signal":
            return 128 + self.code
        if self.reason == "died":
            return self.code if self.code > 0 else 1
        return self.code if self.code >= 0 else 1


def _say(text: str) -> None:
    """Write from a signal handler: unbuffered, so it never re-enters a half-done print."""
    try:
        os.write(2, text.encode())
    except OSError:
        pass


def _exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class Supervisor:
    """The node processes of one run. Construct it first thing: from then on SIGINT, SIGTERM
    and SIGHUP request one stop (before any node runs they interrupt at once, as Ctrl-C
    does); further signals while stopping are only acknowledged."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen] = {}
        self.stop_signal: int | None = None
        self.stopping = False
        for sig in self.SIGNALS:
            signal.signal(sig, self._on_signal)

    def _on_signal(self, sig: int, _frame) -> None:
        name = signal.Signals(sig).name
        if self.stopping or self.stop_signal is not None:
            _say(f"\n[drivirl] {name} again: already stopping (closing the bag), please wait\n")
            return
        self.stop_signal = sig
        _say(f"\n[drivirl] {name}: stopping every node\n")
        if not self.procs:
            raise KeyboardInterrupt   # nothing started yet: leave at once

    def start(self, node: str, overrides: dict | None = None, **popen) -> subprocess.Popen:
        if node in self.procs:
            raise ValueError(f"node {node!r} started twice")
        self.procs[node] = start(node, overrides, **popen)
        return self.procs[node]

    def died(self, ended: tuple[str, ...] = ()) -> tuple[str, int] | None:
        """(name, exit code) of the first node not in ``ended`` that is no longer running."""
        for name, p in self.procs.items():
            if name not in ended and p.poll() is not None:
                return name, p.returncode
        return None

    def watch(self, main: str = "", seconds: float | None = None,
              tick: Callable[[], None] | None = None, period_s: float = 0.2,
              ended: tuple[str, ...] = ()) -> Outcome | None:
        """Wait until ``main`` exits, a signal arrives or another node (not in ``ended``, the
        ones already done) dies: its name and exit status are printed. With ``seconds``, at
        most that long (None: nothing happened)."""
        t_end = None if seconds is None else time.monotonic() + seconds
        while True:
            if self.stop_signal is not None:
                return Outcome("signal", "", self.stop_signal)
            gone = self.died((main, *ended))
            if gone is not None:
                print(f"\n[drivirl] node {gone[0]} ended ({_exit_text(gone[1])}) while the "
                      f"run was going on; stopping the run", file=sys.stderr, flush=True)
                return Outcome("died", gone[0], gone[1])
            p = self.procs.get(main)
            if p is not None and p.poll() is not None:
                return Outcome("finished", main, p.returncode)
            if t_end is not None and time.monotonic() >= t_end:
                return None
            if tick is not None:
                tick()
            time.sleep(period_s)

    def stop(self, timeout_s: float = 15.0) -> None:
        """Stop every node (SIGINT, then escalate); signals meanwhile are only acknowledged."""
        self.stopping = True
        stop(list(self.procs.values()), timeout_s)
