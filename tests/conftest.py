"""Shared pytest fixtures. Real NGSIM data comes from $DRIVIRL_DATA (CI sets it).

The default run (``drivirl.py test``) runs most tests on pytest-xdist workers, then the
``serial`` ones alone (ros2_ws/drivirl.py ``test_phases``). Each worker joins its own DDS domain,
claimed like a run's (flock'd, no live participants), so the node processes of two tests on two
workers never see each other's topics. ``ModuleScheduling`` decides which worker runs what.
"""
from __future__ import annotations

import fcntl
import hashlib
import importlib.util
import os
import pickle
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from xdist.scheduler import LoadScopeScheduling

from drivirl_nodes.core.commonroad import read_commonroad
from drivirl_nodes.pipeline import datasets

ROOT = Path(__file__).resolve().parents[1]
BOOTSTRAP = ROOT / "ros2_ws" / "drivirl.py"

# Tests that must not run beside others (the ``serial`` mark, set here so files owned by other
# work need no edit): node id -> why.
SERIAL_TESTS = {
    "tests/ros/test_noloss_stress.py::test_rate0_loses_nothing_with_both_cores_busy":
        "its two busy loops take both cores: every test beside it would starve",
}
SERIAL_MODULES = frozenset(nodeid.split("::", 1)[0] for nodeid in SERIAL_TESTS)

# Modules whose tests the xdist workers take one by one; every other module is one work unit
# of one worker (``ModuleScheduling``), so its module fixtures (the 27 CommonRoad files read, a
# protocol run, a training on the recorded bag, a live replay looked at by two tests) are built
# once, not once per worker. These ones are long tests of separate node processes with cheap
# fixtures.
SPREAD_MODULES = (
    "tests/ros/test_replay_record.py",
    "tests/ros/test_online.py",
    "tests/ros/test_foxglove.py",
    "tests/ros/test_isolation.py",
    "tests/ros/test_replay_errors.py",
    "tests/ros/test_malformed.py",
    "tests/ros/test_main_command.py",
    "tests/ros/test_entry_points.py",
)

# Modules whose work units the xdist workers take first, the longest first (from the durations
# every run prints; a group's unit is its whole module, a SPREAD_MODULES test is a unit of its
# own): a long unit taken last runs alone at the end of the parallel phase while the other
# workers idle. Every other module follows in ``_interleave``'s order. A stale entry costs only
# balance, never a test. ros2_ws/drivirl.py passes --no-loadscope-reorder so xdist keeps this order.
LONG_FIRST = (
    "tests/ros/test_cluster.py",
    "tests/ros/test_flows_data.py",
    "tests/ros/test_trainer.py",
    "tests/ros/test_closed_loop_ros.py",
    "tests/core/test_kernel_equivalence.py",
    "tests/ros/test_flows_inspect.py",
    "tests/ros/test_online.py",
    "tests/ros/test_inspect.py",
    "tests/pipeline/test_personal_validation.py",
    "tests/ros/test_foxglove.py",
    "tests/ros/test_bag_integrity.py",
    "tests/core/test_population.py",
    "tests/pipeline/test_closed_loop_cli.py",
    "tests/ros/test_flows_commands.py",
    "tests/core/test_commonroad.py",
    "tests/core/test_synthetic.py",
    "tests/ros/test_recorder.py",
    "tests/core/test_forecast_equivalence.py",
    "tests/ros/test_online_adapt.py",
    "tests/ros/test_isolation.py",
)

_worker_domain_lock: int | None = None    # held for the worker's lifetime (its DDS domain)

# The DDS profile (reliable writers heartbeat every 0.1 s) is every drivirl process's:
# ros2_ws/drivirl.py runtime_env sets it, so the test run and what it starts use what users run.


def bootstrap_module():
    """ros2_ws/drivirl.py as a module (its domain claim; standard library only)."""
    spec = importlib.util.spec_from_file_location("drivirl_bootstrap", BOOTSTRAP)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def pytest_configure(config) -> None:
    """The xdist controller fills numba's on-disk cache before the workers start; a worker
    claims its own DDS domain before any test (rclpy reads ROS_DOMAIN_ID at init; node
    processes inherit it): the run's domain belongs to the controller."""
    global _worker_domain_lock
    _terminal_sigint()
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        if getattr(config.option, "numprocesses", None):
            _warm_numba_cache()
        return
    if _worker_domain_lock is not None:
        return
    boot = bootstrap_module()
    env = {k: v for k, v in os.environ.items()
           if k not in ("ROS_DOMAIN_ID", boot.DOMAIN_CLAIM_ENV)}
    domain, _worker_domain_lock = boot.claim_domain(env)
    os.environ["ROS_DOMAIN_ID"] = os.environ[boot.DOMAIN_CLAIM_ENV] = str(domain)


def _terminal_sigint() -> None:
    """SIGINT as a terminal's foreground job has it. A run started in the background of a
    non-interactive shell (``bash .ci/run &``) inherits SIGINT *ignored*, every process it
    starts too, and Python then installs no KeyboardInterrupt: the Ctrl-C tests' commands
    (``protocol``, ``closedloop``, ``bag play``) ignored the test's SIGINT and ended with exit
    0 (a clean clone's run beside another job). The tests play a user at a terminal."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _warm_numba_cache() -> None:
    """Compile the planning, forecaster and fitting kernels once: on a cold cache (a fresh
    clone) every worker, and every node, training or Dask worker process started before the
    cache is written, would compile them at the same time (of CPU each: ~23 s planning, ~10 s
    forecasting, ~8 s fitting, on the 2 shared cores; then the closed-loop driving path's,
    ~25 s, which a worker's first closed-loop test otherwise compiled in its own process:
    33 s of setup of test_closed_loop_ros's module fixture in a clean clone's run). Cold, the
    forecasting and fitting ones compile in a child process beside the planning ones here
    (both cores: ~23 s instead of ~40 s before the workers start); warm, this only loads
    them."""
    child = subprocess.Popen([sys.executable, "-c", "from drivirl_nodes.core import "
                              "forecasting, irl; forecasting.warm_up(); irl.warm_up()"])
    # deferred on purpose: only the xdist controller warms the cache; a worker imports these
    # with its tests
    from drivirl_nodes.core import closed_loop_drivers
    closed_loop_drivers.warm_up()        # the planning kernels, then the driving path's
    if child.wait() != 0:
        raise pytest.UsageError("tests/conftest.py: the forecasting/fitting kernel warm-up failed "
                                f"(exit {child.returncode}, its traceback above)")


def pytest_ignore_collect(collection_path: Path, config) -> bool | None:
    """The serial phase of the default run (``-m serial``, ros2_ws/drivirl.py ``test_phases``)
    imports only the modules of SERIAL_TESTS, the only serial tests (a ``serial`` mark set in a
    module is refused below), not every test module (~5 s of one core while nothing else runs)."""
    if config.getoption("markexpr") != "serial" or not collection_path.name.startswith("test_") \
            or collection_path.suffix != ".py" or not collection_path.is_relative_to(ROOT):
        return None
    return collection_path.relative_to(ROOT).as_posix() not in SERIAL_MODULES or None


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items) -> None:
    """Mark SERIAL_TESTS ``serial`` (before -m selects); an entry naming no test of its
    (collected) module is an error, not a test that silently runs beside others."""
    modules = {}
    for item in items:
        base = item.nodeid.split("[", 1)[0]                     # no [params]
        path = base.split("::", 1)[0]
        if base in SERIAL_TESTS:
            item.add_marker(pytest.mark.serial)
        elif item.get_closest_marker("serial") is not None:
            raise pytest.UsageError(f"{item.nodeid} is marked serial in its module: list it in "
                                    "tests/conftest.py SERIAL_TESTS (the serial phase collects "
                                    "only their modules)")
        if getattr(item, "module", None) is not None:
            modules[path] = item.module
    _interleave(items)
    for nodeid in SERIAL_TESTS:
        path, *names = nodeid.split("::")
        obj = modules.get(path)
        for name in names if obj is not None else ():
            obj = getattr(obj, name, None)
        if path in modules and obj is None:
            raise pytest.UsageError(f"tests/conftest.py SERIAL_TESTS: no test {nodeid}")


class ModuleScheduling(LoadScopeScheduling):
    """``--dist loadscope`` as the default run uses it: a module is one work unit (its module
    fixtures built once), a SPREAD_MODULES test is a unit of its own; units go out in collection
    order (``_interleave``; ``--no-loadscope-reorder``) and a worker takes its next unit only
    when its last test is running, so no long unit waits behind another on a busy worker while
    one idles. (pytest-xdist's ``xdist_group`` cannot do this here: its nodeid suffix has no
    effect with pytest 9.2, so every test was a unit of its own and a module's fixtures were
    built on every worker that ran one of its tests.)"""

    def _split_scope(self, nodeid: str) -> str:
        path = nodeid.split("::", 1)[0]
        return nodeid if path in SPREAD_MODULES else path

    def _reschedule(self, node) -> None:
        # xdist's own threshold is 2 pending tests: each worker then holds up to three units.
        # A worker runs a test only once it knows the next one, so 1 is the least that never
        # leaves it waiting for the controller.
        if node.shutting_down:
            return
        if not self.workqueue:
            node.shutdown()
            return
        if self._pending_of(self.assigned_work[node]) <= 1:
            self._assign_work_unit(node)


@pytest.hookimpl(optionalhook=True)     # a hook of xdist: absent under -p no:xdist
def pytest_xdist_make_scheduler(config, log):
    """``ModuleScheduling`` for ``--dist loadscope`` (the default run); xdist's own otherwise."""
    if config.getvalue("dist") == "loadscope":
        return ModuleScheduling(config, log)
    return None


def _interleave(items) -> None:
    """LONG_FIRST first, then the other modules round-robin over tests/core, tests/pipeline,
    tests/ros, ... (each module's tests stay together, in file order): the workers then mix
    CPU-bound method tests with ROS tests that mostly wait for processes, instead of all
    computing, then all waiting."""
    by_dir: dict[str, dict[str, list]] = {}
    first: dict[str, list] = {path: [] for path in LONG_FIRST}
    for item in items:
        path = item.nodeid.split("::", 1)[0]
        if path in first:
            first[path].append(item)
        else:
            by_dir.setdefault(str(Path(path).parent), {}).setdefault(path, []).append(item)
    queues = [list(mods.values()) for mods in by_dir.values()]
    ordered = [item for module in first.values() for item in module]
    while any(queues):
        for q in queues:
            if q:
                ordered.extend(q.pop(0))
    items[:] = ordered


@pytest.fixture(scope="session")
def ngsim_dir() -> Path:
    """The shared data directory; skips visibly when absent, fails when DRIVIRL_REQUIRE_DATA=1."""
    root = datasets.data_dir()
    if root is None:
        msg = "real NGSIM data not available: set DRIVIRL_DATA to the NGSIM data directory"
        if os.environ.get("DRIVIRL_REQUIRE_DATA") == "1":
            pytest.fail(msg + " (DRIVIRL_REQUIRE_DATA=1: CI must not skip)")
        pytest.skip(msg)
    return root


@pytest.fixture(scope="session")
def i80_path(ngsim_dir: Path) -> Path:
    return datasets.i80_file(ngsim_dir)


@pytest.fixture(scope="session")
def commonroad_paths(ngsim_dir: Path) -> list[Path]:
    return datasets.commonroad_files(ngsim_dir)


def run_dir(tmp_path_factory) -> Path:
    """The test run's own directory: under xdist the one above the workers' own (shared by
    them, gone with the run's basetemp)."""
    root = tmp_path_factory.getbasetemp()
    return root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root


@pytest.fixture(scope="session")
def commonroad_read(tmp_path_factory):
    """``read_commonroad(path)`` (its defaults) done once per test run for every test that
    takes a scenario as input (the reader costs ~0.5 s of CPU per file; the 27 files were
    read ~50 times a run): the first caller in the run reads it, under an flock per file,
    and pickles the result into the run's directory; every call returns a fresh unpickled
    copy (exactly the reader's arrays; free to change). Never kept across runs, so never
    stale."""
    root = run_dir(tmp_path_factory) / "commonroad_read"
    root.mkdir(exist_ok=True)

    def read(path):
        path = Path(path).resolve()
        key = hashlib.sha256(str(path).encode()).hexdigest()[:12]
        out = root / f"{path.stem}-{key}.pickle"
        if not out.exists():
            with open(root / f"{out.stem}.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                if not out.exists():
                    part = out.with_suffix(".part")
                    part.write_bytes(pickle.dumps(read_commonroad(path),
                                                  protocol=pickle.HIGHEST_PROTOCOL))
                    part.replace(out)
        return pickle.loads(out.read_bytes())
    return read


@pytest.fixture(scope="session")
def i80_bag(tmp_path_factory, i80_path: Path) -> Path:
    """The I-80 minute replayed at rate 0 and recorded (real replay and recorder processes over
    DDS), once per test run for every test that trains or checks on it; read-only for them (copy
    it to change it). tests/ros/test_replay_record.py checks that it equals the reader's tracks.
    Under xdist the workers share it: the first records it under an flock, the others wait."""
    from tests.ros.helpers import replay_and_record  # deferred on purpose: it imports rclpy
    root = run_dir(tmp_path_factory)
    out, done = root / "i80_bag", root / "i80_bag.ok"
    with open(root / "i80_bag.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(out, ignore_errors=True)       # an earlier worker's failed attempt
            out.mkdir()
            bag, rep = replay_and_record(out, str(i80_path), bag="i80")
            assert rep.returncode == 0, rep.stderr
            done.write_text(str(bag))
    return Path(done.read_text())
