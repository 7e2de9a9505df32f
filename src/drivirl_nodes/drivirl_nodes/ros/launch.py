"""Process wiring for the startup scripts (our stand-in for ``ros2 launch``).

Each node runs as its own OS process from the installed package: ``lib/drivirl_nodes/<node>
--ros-args --params-file config/<node>.yaml --params-file <overrides>``. ``stop`` sends SIGTERM,
then SIGKILL, waiting between steps, so nodes close their files cleanly.
``Supervisor`` is a run's set of nodes: it notices a node that dies (which one, its exit code),
turns SIGINT/SIGTERM/SIGHUP into one clean stop, and a second Ctrl-C into a note, not a
traceback.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml
from ament_index_python.packages import PackageNotFoundError, get_package_prefix

from drivirl_nodes.core.errors import ConfigError, DrivirlError
from drivirl_nodes.io import bagio
from drivirl_nodes.paths import CONFIG_DIR as CONFIG
from drivirl_nodes.paths import PROJECT_ROOT as ROOT
from drivirl_nodes.pipeline.outputs import partial_path, rename_new, replace_dir


def node_executable(node: str) -> list[str]:
    """How to run one node from the installed package: its entry point
    ``<prefix>/lib/drivirl_nodes/<node>`` (what ``ros2 run drivirl_nodes <node>`` runs), or
    ``python -m drivirl_nodes.ros.nodes.<node>`` where no install knows it (a node module not yet
    in setup.py's ``NODES``)."""
    try:
        exe = Path(get_package_prefix("drivirl_nodes")) / "lib" / "drivirl_nodes" / node
    except (PackageNotFoundError, ValueError):
        exe = None
    if exe is not None and os.access(exe, os.X_OK):
        return [str(exe)]
    return [sys.executable, "-m", f"drivirl_nodes.ros.nodes.{node}"]


# The user's ``--ros-args -p [NODE:]name:=value`` / ``--params-file F`` of a startup command:
# (node or None for every node, tokens), appended after our own overrides, so they win.
USER_ROS_ARGS: list[tuple[str | None, list[str]]] = []


def split_ros_args(argv: list[str]) -> list[str]:
    """``argv`` without its ``--ros-args ...`` tail, which goes to every node this command
    starts (``-p NODE:name:=value``: only to NODE, e.g. ``replay:rate:=2``), as ``ros2 run``
    takes it. An unknown form is one line, exit 2."""
    if "--ros-args" not in argv:
        return argv
    i = argv.index("--ros-args")
    rest, tail = argv[:i], argv[i + 1:]
    k = 0
    while k < len(tail):
        flag = tail[k]
        if flag == "--ros-args":
            k += 1
            continue
        if flag in ("-p", "--param", "--params-file") and k + 1 < len(tail):
            value = tail[k + 1]
            if flag == "--params-file":
                if not Path(value).is_file():
                    _usage(f"--ros-args --params-file {value}: file not found")
                USER_ROS_ARGS.append((None, [flag, str(Path(value).absolute())]))
            else:
                name, sep, _ = value.partition(":=")
                if not sep or not name:
                    _usage(f"--ros-args {flag} {value}: expected name:=value")
                node, _, param = name.rpartition(":")
                target = node or None
                if target is not None and not (CONFIG / f"{target}.yaml").exists() \
                        and target not in NODES:
                    _usage(f"--ros-args {flag} {value}: no node {target!r} (nodes: "
                           f"{', '.join(NODES)})")
                raw = value.partition(":=")[2]
                _check_type(target, param, raw, f"--ros-args {flag} {value}")
                USER_ROS_ARGS.append((target, ["-p", f"{param}:={raw}"]))
            k += 2
            continue
        _usage(f"--ros-args: {flag!r} is not supported here (use -p [NODE:]name:=value or "
               "--params-file FILE)")
    return rest


NODES = ("replay", "recorder", "forecaster", "planner", "trainer", "foxglove_bridge")
_TYPES = {bool: "bool", int: "integer", float: "double", str: "string", list: "array"}


def _check_type(target: str | None, param: str, raw: str, what: str) -> None:
    """A value whose type differs from the parameter's in config/<node>.yaml is one line:
    rcl would otherwise keep the file's value without a word (it merges a mistyped value
    away). ROS's rule: YAML typing, an integer is not a double."""
    value = yaml.safe_load(raw) if raw.strip() else ""
    for node in ([target] if target else NODES):
        cfg = CONFIG / f"{node}.yaml"
        if not cfg.exists():
            continue
        params = {}
        for section in (yaml.safe_load(cfg.read_text()) or {}).values():
            params.update((section or {}).get("ros__parameters") or {})
        if param in params and type(params[param]) is not type(value):
            want = _TYPES.get(type(params[param]), type(params[param]).__name__)
            got = _TYPES.get(type(value), type(value).__name__)
            _usage(f"{what}: {node} parameter {param!r} is a {want} ({cfg.name}: "
                   f"{params[param]!r}), got a {got} {raw!r}")


def _usage(line: str) -> None:
    print(f"error: {line}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def node_command(node: str, overrides: dict | None = None,
                 node_name: str | None = None) -> list[str]:
    """Command line of one node with its YAML config, parameter overrides and the user's
    ``--ros-args`` (``split_ros_args``)."""
    cmd = [*node_executable(node), "--ros-args"]
    cfg = CONFIG / f"{node}.yaml"
    if cfg.exists():
        cmd += ["--params-file", str(cfg)]
    if overrides:
        fd, path = tempfile.mkstemp(prefix=f"drivirl_{node}_", suffix=".yaml")
        with os.fdopen(fd, "w") as fh:
            yaml.safe_dump({"/**": {"ros__parameters": overrides}}, fh)
        cmd += ["--params-file", path]
    mine = [tokens for target, tokens in USER_ROS_ARGS if target in (None, node)]
    params = {}
    for tokens in mine:
        if tokens[0] == "-p":      # as a params file after ours: a later file wins, -p not
            name, _, value = tokens[1].partition(":=")
            params[name] = yaml.safe_load(value) if value.strip() else ""
        else:
            cmd += tokens
    if params:
        fd, path = tempfile.mkstemp(prefix=f"drivirl_{node}_user_", suffix=".yaml")
        with os.fdopen(fd, "w") as fh:
            yaml.safe_dump({"/**": {"ros__parameters": params}}, fh)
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
    """SIGTERM every process, then SIGKILL those that do not exit in time. SIGTERM, not
    SIGINT: every node stops on it as cleanly as on Ctrl-C (bag closed), and a node still
    importing its modules ends silently instead of printing a KeyboardInterrupt traceback."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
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


def bag_target(bags_dir: str | Path, name: str, force: bool, always_temp: bool = False
               ) -> tuple[Path, Path]:
    """(the bag's path, where to record it), like ``ros2 bag record -o``: an existing bag is
    refused (ConfigError, one line) unless ``force``; then, and with ``always_temp``, the
    recording goes to a temporary sibling and replaces the bag only once it succeeded
    (``finish_bag``)."""
    final = Path(bags_dir or ROOT / "bags") / name
    if not name or "/" in name or name.startswith("."):
        raise ConfigError(f"bag name {name!r}: a plain directory name (no '/', not hidden)")
    if final.exists() and not force:
        raise ConfigError(f"bag {final} exists already (ros2 bag record refuses too): choose "
                          "another name, or add --force to replace it once the new recording "
                          "has succeeded")
    return final, (partial_path(final) if (final.exists() or always_temp) else final)


RECORDING_KEY = "drivirl.recording"
"""Custom data naming the run whose recorder made a bag (``recording_token``): a run removes
only a bag its own recorder made, never one another run made under the same name."""


def recording_token() -> str:
    """This run's recording id (``RECORDING_KEY``: give it to the recorder's metadata)."""
    return f"{os.getpid()}-{uuid.uuid4().hex[:12]}"


def recorded_by(path: Path, token: str) -> bool:
    """True when the bag directory ``path`` was made by the recorder given ``token``."""
    return bagio.saved_custom_data(path).get(RECORDING_KEY) == token


def finish_bag(recorded: Path, final: Path, force: bool = True) -> Path:
    """The finished recording under its name: ``force`` replaces an old bag only now; without
    it a bag that appeared there meanwhile (another run of the same name) is never replaced:
    DrivirlError, the other bag left as it was."""
    if Path(recorded) != Path(final):
        bagio.name_files_after(recorded, Path(final).name)   # not .<name>.partial-<pid>.mcap
        if force:
            replace_dir(recorded, final)
        else:
            try:
                rename_new(recorded, final)
            except FileExistsError:
                raise DrivirlError(f"bag {final} appeared while this run recorded (another "
                                   "run with the same name?): it was left as it was; choose "
                                   "another name") from None
    return final


def drop_bag(recorded: Path, final: Path) -> None:
    """Remove a failed/interrupted recording made under a temporary name (never ``final``)."""
    if Path(recorded) != Path(final):
        shutil.rmtree(recorded, ignore_errors=True)
        shutil.rmtree(Path(str(recorded) + ".recovered"), ignore_errors=True)


def weights_out_dir(out: str, name: str, force: bool) -> Path:
    """Where a training run writes its weights: ``out``, else ``runs/<name>/weights``. A
    directory that already holds weights files is only replaced with ``force`` (no silent
    overwrite of config/weights or an earlier run): ConfigError otherwise."""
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


def settle_bag(recorded: Path, final: Path, rc: int) -> int:
    """The end of a recording run: a ``--force`` recording (``recorded`` != ``final``) replaces
    the old bag only if the run succeeded (else it is dropped and the old bag stays), then the
    bag's summary. Returns the run's exit code (1 if the bag is incomplete or lossy)."""
    if recorded != final:
        if rc != 0:
            drop_bag(recorded, final)
            print(f"[drivirl] the new recording did not complete (exit {rc}): {final} was "
                  "left as it was", file=sys.stderr, flush=True)
            return rc
        finish_bag(recorded, final)
    if not report_bag(final):
        rc = rc or 1
    return rc


def report_bag(path: Path) -> bool:
    """Print what a recorded bag holds and its /traffic frame counts; False when no complete,
    loss-free bag is there. A bag whose recorder died (no metadata.yaml) is said to be
    incomplete, its complete chunks are recovered next to it, and the recovery is reported."""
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

    def adopt(self, node: str, proc: subprocess.Popen | None) -> subprocess.Popen | None:
        """Supervise a process started elsewhere (e.g. the Foxglove bridge); None is ignored."""
        if proc is not None:
            if node in self.procs:
                raise ValueError(f"node {node!r} started twice")
            self.procs[node] = proc
        return proc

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
        """Stop every node (SIGTERM, then SIGKILL); signals meanwhile are only acknowledged.
        The recorder last: it then still records what the others send while they stop (the
        replay's final published count on its latched status)."""
        self.stopping = True
        stop([p for n, p in self.procs.items() if n != "recorder"], timeout_s)
        stop([p for n, p in self.procs.items() if n == "recorder"], timeout_s)
