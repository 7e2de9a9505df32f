"""Process wiring for the startup scripts (our stand-in for ``ros2 launch``).

Each node runs as its own OS process: ``python -m drivirl_nodes.ros.nodes.<node> --ros-args
--params-file config/<node>.yaml --params-file <overrides>``. ``stop`` sends SIGINT, then SIGTERM,
then SIGKILL, waiting between steps, so nodes close their files cleanly.
"""
from __future__ import annotations

import os
import signal
import threading
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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


RUNS = ROOT / "runs"


def weights_out_dir(out: str, name: str, force: bool) -> Path:
    """Where a training run writes its weights: ``out``, else ``runs/<name>/weights``. A
    directory that already holds weights files is only replaced with ``force`` (no silent
    overwrite of config/weights or an earlier run): ConfigError otherwise."""
    from drivirl_nodes.core.errors import ConfigError
    path = Path(out) if out else RUNS / name / "weights"
    existing = sorted(path.rglob("*.yaml")) if path.is_dir() else []
    if existing and not force:
        raise ConfigError(f"holds {len(existing)} weights files already; add --force to "
                          f"replace them, or choose another --out", path=str(path))
    return path


FOXGLOVE_PORT = 8765


def _forward(stream) -> None:
    for line in stream:
        print(line, end="", flush=True)


def add_foxglove_args(ap) -> None:
    """--foxglove [PORT] and --foxglove-host of the startup scripts (replay, online)."""
    ap.add_argument("--foxglove", type=int, nargs="?", const=FOXGLOVE_PORT, default=None,
                    metavar="PORT", help=f"serve the live graph to Foxglove on ws://HOST:PORT "
                    f"(default port {FOXGLOVE_PORT})")
    ap.add_argument("--foxglove-host", default="127.0.0.1",
                    help="bind address of the Foxglove server (default 127.0.0.1, loopback only)")


def start_foxglove(args) -> subprocess.Popen | None:
    """The bridge process when --foxglove was given, once its port accepts connections (it
    subscribes to /traffic: one more subscriber for the replay to wait for). A bridge that
    cannot start (port taken, bad address) has printed its one error line: exit 2."""
    if args.foxglove is None:
        return None
    if not 1 <= args.foxglove <= 65535:
        print(f"error: --foxglove: port must be in 1..65535, got {args.foxglove}",
              file=sys.stderr, flush=True)
        raise SystemExit(2)
    proc = start("foxglove_bridge", {"port": int(args.foxglove), "host": args.foxglove_host},
                 stdout=subprocess.PIPE, text=True)
    serving = False
    for line in proc.stdout:       # its "serving ws://..." line: the port accepts clients
        print(line, end="", flush=True)
        if line.startswith("[foxglove_bridge] serving"):
            serving = True
            break
    if not serving:
        proc.wait()
        raise SystemExit(2)
    threading.Thread(target=_forward, args=(proc.stdout,), daemon=True).start()
    print(f"[drivirl] Foxglove: open ws://{args.foxglove_host}:{args.foxglove} in the app "
          f"(layout {CONFIG / 'foxglove' / 'drivirl_layout.json'}); ros tools: "
          f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')} drivirl.py topics", flush=True)
    return proc


def report_bag(path: Path) -> bool:
    """Print what a recorded bag holds and its /traffic frame counts; False when no complete,
    loss-free bag is there. A bag whose recorder died (no metadata.yaml) is said to be
    incomplete, its complete chunks are recovered next to it, and the recovery is reported."""
    from drivirl_nodes.core.errors import DrivirlError
    from drivirl_nodes.io import bagio
    path = Path(path)
    mcaps = sorted(path.glob("*.mcap")) if path.is_dir() else []
    if not (path / "metadata.yaml").exists():
        if not mcaps:
            print(f"[drivirl] no bag was written at {path}", file=sys.stderr)
            return False
        size = sum(f.stat().st_size for f in mcaps) / 1e6
        print(f"[drivirl] bag {path} is INCOMPLETE: the recorder stopped before closing it "
              f"({size:.1f} MB of MCAP, no metadata.yaml). It is recoverable: train/report "
              "read its complete chunks by themselves, or bagio.recover_bag(path) writes "
              f"{path.name}.recovered", file=sys.stderr, flush=True)
        try:
            path = bagio.recover_bag(path)
        except DrivirlError as exc:
            print(f"[drivirl] recovery failed: {exc}", file=sys.stderr, flush=True)
            return False
        print(f"[drivirl] recovered the complete chunks into {path}", file=sys.stderr, flush=True)
        ok = False
    else:
        ok = True
    try:
        reader = bagio.open_reader(path)
        counts = {c.topic: c.msgcount for c in reader.connections}
        reader.close()
        info = bagio.read_traffic(path).integrity if "/traffic" in counts else None
    except DrivirlError as exc:
        print(f"[drivirl] bag {path} cannot be read: {exc}", file=sys.stderr, flush=True)
        return False
    print(f"[drivirl] bag {path}: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())),
          flush=True)
    if info is not None:
        lost = info.lossy
        print(f"[drivirl] {'LOST DATA: ' if lost else ''}{info.summary()}", flush=True,
              file=sys.stderr if lost else sys.stdout)
        ok = ok and not lost
    return ok
