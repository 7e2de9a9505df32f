"""The per-driver jobs on Dask: in this process, on a ``LocalCluster``, or on a running scheduler
whose workers run anywhere ``drivirl_nodes`` is installed (README, "Running on a cluster").

- Workers are checked on connect: each must import the same ``drivirl_nodes.__version__`` and
  the same code (SHA-256 of the package's ``.py`` files) as this client, else one
  ``ClusterError`` line names the worker and both versions (the commands exit 2). A job run on
  other code would give other weights without a word.
- Data moved once: an argument that repeats one object over the jobs (the source, a TrackSet
  and its Road, ~2 MB per I-80 minute, ~113 MB per 15-minute period) is sent to the cluster
  once, as the result of one holding task, and fetched once by each worker; each driver task
  carries only a reference to it. Should every worker holding it die, the scheduler recomputes
  it from the task (scattered data would be lost for good).
- Drivers go in batches (``batch_size``: ~8 tasks per worker, at most 16 drivers each), so the
  scheduler's per-task cost is paid per batch, not per driver.
- Nothing of drivirl reaches the scheduler: it unpickles every task spec it is given, so a
  spec naming a drivirl function or class would need drivirl where the scheduler runs. Each
  task is ``operator.call(runner, blob, *dependencies)``: the standard library, bytes (our
  pickled function and arguments) and futures (the runner itself is the result of a
  ``pickle.loads`` task, unpickled on a worker). A scheduler started from any Python with the
  pinned ``distributed`` runs the jobs.
- Results stream back as they finish (``as_completed``) under a tqdm bar named after the stage
  (``STAGES``: scene split and fits, refits, shrunk fits, closed-loop egos). A task
  whose worker dies is rerun on another worker by the scheduler
  (``distributed.scheduler.allowed-failures``); one that raises is retried ``retries`` times.
  Jobs are deterministic (seeded, order-free), so the result is the serial one.
- ``LocalProcesses``: a ``dask scheduler`` and N ``dask worker`` processes (the venv's CLIs) on
  127.0.0.1, for a try-out (``drivirl.py cluster``) and for the tests.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib
import json
import logging
import operator
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

import drivirl_nodes
from drivirl_nodes.core.errors import DrivirlError

PACKAGE = "drivirl_nodes"
LOOPBACK = "127.0.0.1"


class ClusterError(DrivirlError):
    """The cluster cannot run drivirl jobs: unreachable scheduler, no or mismatched workers."""


# ---- the workers' package --------------------------------------------------------------------
@dataclass(frozen=True)
class PackageIdentity:
    """Which drivirl code a process runs: the release and a fingerprint of the source files."""

    version: str
    fingerprint: str     # first 16 hex digits of SHA-256 over (relative path, bytes) of each .py

    def __str__(self) -> str:
        return f"{self.version} (code {self.fingerprint})"


@functools.cache
def package_identity() -> PackageIdentity:
    """This process's drivirl_nodes (cached: the code a process imported does not change)."""
    root = Path(drivirl_nodes.__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
    return PackageIdentity(str(drivirl_nodes.__version__), h.hexdigest()[:16])


def worker_identity() -> PackageIdentity:
    """Run on each worker by ``client.run``: unpickling it already needs the worker's package;
    importing the protocol also needs what its jobs import (``drivirl_msgs`` for bags: a worker
    given only ``drivirl_nodes`` on its PYTHONPATH failed in its first job, a traceback)."""
    importlib.import_module("drivirl_nodes.pipeline.protocol")
    return package_identity()


def check_workers(client, timeout_s: float = 30.0) -> dict[str, PackageIdentity]:
    """Every connected worker's identity; ClusterError (one line) on the first mismatch."""
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except TimeoutError:
        raise ClusterError(f"no worker connected to the scheduler {client.scheduler.address} "
                           f"within {timeout_s:.0f} s") from None
    mine = package_identity()
    got = client.run(worker_identity, on_error="return")
    for addr in sorted(got):
        theirs = got[addr]
        if isinstance(theirs, BaseException):
            why = str(theirs) if type(theirs) is Exception else f"{type(theirs).__name__}: {theirs}"
            why = " ".join(why.split())
            raise ClusterError(f"worker {addr} cannot run drivirl jobs ({why}); this client has "
                               f"{PACKAGE} {mine}: install the same {PACKAGE} on every worker")
        if theirs != mine:
            raise ClusterError(f"worker {addr} has {PACKAGE} {theirs}, this client has "
                               f"{PACKAGE} {mine}: install the same version on every worker")
    return got


# ---- map functions -----------------------------------------------------------------------------
# The stage each mapped function is (the progress bar's label); others show their own name.
STAGES = {
    "_driver_job": ("scenes + fits", "driver"),
    "_driver_refine": ("refits (shared scales)", "driver"),
    "_driver_shrunk": ("shrunk fits", "driver"),
    "run_ego": ("closed-loop egos", "ego"),
}


def stage_of(fn: Callable, desc: str = "") -> tuple[str, str]:
    """(label, unit) of the progress bar of one map over ``fn``."""
    name = getattr(fn, "__name__", "task")
    label, unit = STAGES.get(name, (name.strip("_").replace("_", " "), "job"))
    return (f"{desc}: {label}" if desc else label), unit


def _progress(total: int, desc: str, enabled: bool, unit: str = "driver"):
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, leave=True)


@dataclass
class SerialMap:
    """``map(fn, *iterables) -> list`` in this process, with a tqdm bar."""

    progress: bool = True
    desc: str = ""
    n_workers: int = 1

    def __call__(self, fn: Callable, *iterables) -> list:
        items = list(zip(*iterables))
        out = []
        label, unit = stage_of(fn, self.desc)
        with _progress(len(items), label, self.progress, unit) as bar:
            for args in items:
                out.append(fn(*args))
                bar.update(1)
        return out


class _Dep:
    """Placeholder in a task's pickled arguments for its i-th dependency (a held source)."""

    __slots__ = ("i",)

    def __init__(self, i: int) -> None:
        self.i = i


def _dumps(obj: Any) -> bytes:
    return pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)


def _opaque(client, obj: Any):
    """A future of ``obj`` whose spec is ``pickle.loads(bytes)``: the scheduler sees bytes, the
    worker that runs it unpickles ``obj`` (and imports drivirl there)."""
    return client.submit(pickle.loads, _dumps(obj), pure=False)


def _hold_repeats(client, column: list) -> list:
    """A column whose items repeat objects (one source for many drivers) -> one future per
    distinct object, sent once: the result of a task that holds it. Each worker fetches it from
    a peer on its first job. A task, not ``client.scatter``: scattered data whose every holder
    dies is lost for good (the run fails), a task result is recomputed from its spec (kept on
    the scheduler). A column of distinct items is returned as is."""
    # deferred on purpose (here and below): dask and distributed cost ~1 s of CPU to import;
    # serial runs, the nodes and the CLIs' --help never start a cluster
    import dask
    distinct = {id(x): x for x in column}
    if len(distinct) == len(column):
        return column
    with dask.config.set({"distributed.admin.large-graph-warning-threshold": "2GB"}):
        futures = [_opaque(client, x) for x in distinct.values()]
    by_id = dict(zip(distinct, futures))
    return [by_id[id(x)] for x in column]


def _run_batch(fn: Callable, *columns: list) -> list:
    """One task: ``fn`` over a batch of items, its arguments given column by column."""
    return [fn(*args) for args in zip(*columns)]


def _run_blob(blob: bytes, *deps: Any) -> list:
    """Runs on a worker: the batch pickled in ``blob`` with its placeholders replaced by the
    dependencies' values."""
    fn, columns = pickle.loads(blob)
    columns = [[deps[x.i] if isinstance(x, _Dep) else x for x in col] for col in columns]
    return _run_batch(fn, *columns)


def _batch_task(columns: list[list], is_future: Callable[[Any], bool]) -> tuple[list, list]:
    """(columns with futures replaced by ``_Dep`` placeholders, the distinct futures)."""
    deps: dict[str, Any] = {}
    out = []
    for col in columns:
        new = []
        for x in col:
            if is_future(x):
                deps.setdefault(x.key, x)
                new.append(_Dep(list(deps).index(x.key)))
            else:
                new.append(x)
        out.append(new)
    return out, list(deps.values())


def batch_size(n_items: int, n_workers: int, per_worker: int = 8, largest: int = 16) -> int:
    """Items per task: about ``per_worker`` tasks per worker (so a slow task does not leave
    the others idle at the end), at most ``largest`` items (results stream back in batches)."""
    return max(1, min(largest, -(-n_items // max(1, n_workers * per_worker))))


@dataclass
class DaskMap:
    """``map(fn, *iterables) -> list`` over a distributed Client: the items in batches of
    ``batch_size`` per task (thousands of one-second drivers would otherwise pay the scheduler's
    per-task overhead thousands of times), results in input order, streamed back as batches
    finish; a task's exception is re-raised."""

    client: Any
    n_workers: int
    progress: bool = True
    desc: str = ""
    retries: int = 2
    send_once: bool = True        # False: ship every argument with every task (the benchmark)
    # (True: a repeated argument is sent once, see ``_hold_repeats``)

    def __call__(self, fn: Callable, *iterables) -> list:
        from distributed import as_completed  # deferred: see _hold_repeats
        cols = [list(it) for it in iterables]
        if not cols or not cols[0]:
            return []
        if self.send_once:
            cols = [_hold_repeats(self.client, c) for c in cols]
        n = len(cols[0])
        size = batch_size(n, self.n_workers)
        starts = list(range(0, n, size))
        from distributed import Future  # deferred: see _hold_repeats
        name = getattr(fn, "__name__", "task")   # a batch task is named after its function
        runner = _opaque(self.client, _run_blob)
        futures = []
        for a in starts:
            batch, deps = _batch_task([c[a:a + size] for c in cols],
                                      lambda x: isinstance(x, Future))
            futures.append(self.client.submit(operator.call, runner, _dumps((fn, batch)), *deps,
                                              key=f"{name}-{uuid.uuid4().hex}",
                                              retries=self.retries))
        index = {f.key: a for f, a in zip(futures, starts)}
        out: list = [None] * n
        done = as_completed(futures, with_results=True)
        del futures                 # a finished result is released once it is here
        label, unit = stage_of(fn, self.desc)
        with _progress(n, label, self.progress, unit) as bar:
            for fut, res in done:
                a = index[fut.key]
                out[a:a + len(res)] = res
                fut.release()
                bar.update(len(res))
        return out


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _connect(address: str, timeout_s: float):
    from distributed import Client  # deferred: see _hold_repeats
    try:
        return Client(address, timeout=timeout_s)
    except (OSError, TimeoutError, ValueError) as exc:
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise ClusterError(f"cannot connect to the Dask scheduler {address}: {why}") from None


@contextlib.contextmanager
def parallel_map(scheduler: str | None = "local", n_workers: int | None = None,
                 progress: bool = True, desc: str = "", retries: int = 2,
                 send_once: bool = True, timeout_s: float = 30.0
                 ) -> Iterator[SerialMap | DaskMap]:
    """The map function of a training run.

    scheduler: 'serial' (or None/'') -> in this process; 'local' (default) -> a Dask
    ``LocalCluster`` with ``n_workers`` single-threaded worker processes (default: the available
    cores; they get this process's ``sys.path`` through multiprocessing's spawn); anything else
    -> the address of a running Dask scheduler (``tcp://host:8786``), whose workers are checked
    (``check_workers``). ``timeout_s``: connecting, and waiting for the first worker.
    """
    if scheduler in (None, "", "serial"):
        yield SerialMap(progress, desc)
        return
    from distributed import Client, LocalCluster  # deferred: see _hold_repeats
    cluster = None
    if scheduler == "local":
        n = int(n_workers or available_cores())
        # all on loopback; the scheduler's HTTP routes on a free port (not a taken :8787).
        # Worker logs at CRITICAL only: every task error and lost worker reaches this process
        # through its future (raised here with the remote traceback), while a Ctrl-C that
        # closes the client mid-transfer made a worker log a 'failed during get data'
        # traceback on stderr in one run of four.
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               host=LOOPBACK, dashboard_address=None,
                               scheduler_kwargs={"dashboard_address": f"{LOOPBACK}:0"},
                               silence_logs=logging.CRITICAL)
        client = Client(cluster)
    else:
        client = _connect(str(scheduler), timeout_s)
    try:
        workers = check_workers(client, timeout_s)
        yield DaskMap(client, len(workers), progress, desc, retries, send_once)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ---- a local scheduler + workers (processes) -------------------------------------------------
def dask_cli() -> str:
    """The ``dask`` command of this interpreter's environment (the pinned distributed)."""
    exe = Path(sys.executable).parent / "dask"
    if not exe.exists():
        raise ClusterError(f"no dask command next to {sys.executable}: is distributed installed?")
    return str(exe)


@dataclass
class LocalProcesses:
    """A ``dask scheduler`` and its ``dask worker`` processes on 127.0.0.1 (start with
    ``start``; ``stop`` ends them all: SIGTERM, then SIGKILL after ``grace_s``)."""

    address: str
    scheduler: subprocess.Popen
    workers: list[subprocess.Popen] = field(default_factory=list)
    workdir: Path = Path(".")
    grace_s: float = 10.0

    @classmethod
    def start(cls, n_workers: int = 2, port: int = 0, idle_timeout_s: float | None = None,
              timeout_s: float = 60.0, quiet: bool = True) -> LocalProcesses:
        """Scheduler on 127.0.0.1:``port`` (0: a free one) plus ``n_workers`` workers; returns
        once they are all connected. ``idle_timeout_s`` ends an idle scheduler by itself."""
        workdir = Path(tempfile.mkdtemp(prefix="drivirl-cluster-"))
        sfile = workdir / "scheduler.json"
        # --no-dashboard alone still serves HTTP routes on 0.0.0.0:8787: keep them on loopback
        cmd = [dask_cli(), "scheduler", "--host", LOOPBACK, "--port", str(int(port)),
               "--no-dashboard", "--dashboard-address", f"{LOOPBACK}:0",
               "--scheduler-file", str(sfile)]
        if idle_timeout_s:
            cmd += ["--idle-timeout", f"{idle_timeout_s:.0f}s"]
        out = subprocess.DEVNULL if quiet else None
        proc = subprocess.Popen(cmd, stdout=out, stderr=out, cwd=str(workdir))
        self = cls("", proc, [], workdir)
        try:
            self.address = self._wait_address(sfile, timeout_s)
            for _ in range(n_workers):
                self.add_worker(quiet=quiet)
            if n_workers:
                self.wait_workers(n_workers, timeout_s)
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_address(self, sfile: Path, timeout_s: float) -> str:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.scheduler.poll() is not None:
                raise ClusterError(f"dask scheduler exited with code {self.scheduler.returncode}"
                                   " (port in use?)")
            with contextlib.suppress(OSError, ValueError, KeyError):
                return str(json.loads(sfile.read_text())["address"])
            time.sleep(0.1)
        raise ClusterError(f"dask scheduler did not start within {timeout_s:.0f} s")

    def add_worker(self, env: dict[str, str] | None = None, nanny: bool = True,
                   quiet: bool = True, name: str | None = None) -> subprocess.Popen:
        """One single-threaded worker process (``env``: its environment, default ours)."""
        name = name or f"drivirl-{len(self.workers)}"
        cmd = [dask_cli(), "worker", self.address, "--host", LOOPBACK, "--nthreads", "1",
               "--nworkers", "1", "--name", name, "--no-dashboard",
               "--dashboard-address", f"{LOOPBACK}:0", "--death-timeout", "60",
               "--local-directory", str(self.workdir), "--nanny" if nanny else "--no-nanny"]
        out = subprocess.DEVNULL if quiet else None
        proc = subprocess.Popen(cmd, stdout=out, stderr=out, env=env, cwd=str(self.workdir))
        self.workers.append(proc)
        return proc

    def wait_workers(self, n: int, timeout_s: float = 60.0) -> None:
        from distributed import Client  # deferred: see _hold_repeats
        with Client(self.address, timeout=timeout_s) as client:
            try:
                client.wait_for_workers(n, timeout=timeout_s)
            except TimeoutError:
                raise ClusterError(f"{n} dask workers did not connect within {timeout_s:.0f} s"
                                   ) from None

    def stop(self) -> None:
        procs = [*self.workers, self.scheduler]
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        t_end = time.monotonic() + self.grace_s
        for p in procs:
            try:
                p.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=self.grace_s)
        shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> LocalProcesses:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
