"""Process wiring for the startup scripts (our stand-in for ``ros2 launch``).

Each node runs as its own OS process from the installed package: ``lib/drivirl_nodes/<node>
--ros-args --params-file config/<node>.yaml --params-file <overrides>``. ``stop`` sends SIGINT,
then SIGTERM, then SIGKILL, waiting between steps, so nodes close their files cleanly.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from drivirl_nodes.paths import CONFIG_DIR as CONFIG
from drivirl_nodes.paths import PROJECT_ROOT as ROOT  # noqa: F401  (start_*.py use launch.ROOT)


def node_executable(node: str) -> list[str]:
    """How to run one node from the installed package: its entry point
    ``<prefix>/lib/drivirl_nodes/<node>`` (what ``ros2 run drivirl_nodes <node>`` runs), or
    ``python -m drivirl_nodes.ros.nodes.<node>`` where no install knows it (a node module not yet
    in setup.py's ``NODES``)."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    try:
        exe = Path(get_package_prefix("drivirl_nodes")) / "lib" / "drivirl_nodes" / node
    except (PackageNotFoundError, ValueError):
        exe = None
    if exe is not None and os.access(exe, os.X_OK):
        return [str(exe)]
    return [sys.executable, "-m", f"drivirl_nodes.ros.nodes.{node}"]


def node_command(node: str, overrides: dict | None = None,
                 node_name: str | None = None) -> list[str]:
    """Command line of one node with its YAML config and parameter overrides."""
    cmd = [*node_executable(node), "--ros-args"]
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
