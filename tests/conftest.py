"""Shared pytest fixtures. Real NGSIM data comes from $DRIVIRL_DATA (CI sets it).

The default run (``drivirl.py test``) runs most tests on pytest-xdist workers, then the
``serial`` ones alone (ros2_ws/drivirl.py ``test_phases``). Each worker joins its own DDS domain,
claimed like a run's (flock'd, no live participants), so the node processes of two tests on two
workers never see each other's topics.
"""
from __future__ import annotations

import fcntl
import importlib.util
import os
import shutil
from pathlib import Path

import pytest

from drivirl_nodes.pipeline import datasets

ROOT = Path(__file__).resolve().parents[1]
BOOTSTRAP = ROOT / "ros2_ws" / "drivirl.py"

# Tests that must not run beside others (the ``serial`` mark, set here so files owned by other
# work need no edit): node id -> why.
SERIAL_TESTS = {
    "tests/ros/test_noloss_stress.py::test_rate0_loses_nothing_with_both_cores_busy":
        "its two busy loops take both cores: every test beside it would starve",
}

_worker_domain_lock: int | None = None    # held for the worker's lifetime (its DDS domain)


def bootstrap_module():
    """ros2_ws/drivirl.py as a module (its domain claim; standard library only)."""
    spec = importlib.util.spec_from_file_location("drivirl_bootstrap", BOOTSTRAP)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def pytest_configure(config) -> None:
    """An xdist worker claims its own DDS domain before any test (rclpy reads ROS_DOMAIN_ID at
    init; node processes inherit it): the run's domain belongs to the controller process."""
    global _worker_domain_lock
    if not os.environ.get("PYTEST_XDIST_WORKER") or _worker_domain_lock is not None:
        return
    boot = bootstrap_module()
    env = {k: v for k, v in os.environ.items()
           if k not in ("ROS_DOMAIN_ID", boot.DOMAIN_CLAIM_ENV)}
    domain, _worker_domain_lock = boot.claim_domain(env)
    os.environ["ROS_DOMAIN_ID"] = os.environ[boot.DOMAIN_CLAIM_ENV] = str(domain)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items) -> None:
    """Mark SERIAL_TESTS ``serial`` (before -m selects); an entry naming no test of its
    (collected) module is an error, not a test that silently runs beside others."""
    modules = {}
    for item in items:
        base = item.nodeid.split("@", 1)[0].split("[", 1)[0]   # no @xdist_group, [params]
        if base in SERIAL_TESTS:
            item.add_marker(pytest.mark.serial)
        if getattr(item, "module", None) is not None:
            modules[item.nodeid.split("::", 1)[0]] = item.module
    for nodeid in SERIAL_TESTS:
        path, *names = nodeid.split("::")
        obj = modules.get(path)
        for name in names if obj is not None else ():
            obj = getattr(obj, name, None)
        if path in modules and obj is None:
            raise pytest.UsageError(f"tests/conftest.py SERIAL_TESTS: no test {nodeid}")


@pytest.fixture(scope="session")
def ngsim_dir() -> Path:
    """The shared data directory; skips visibly when absent, fails when DRIVIRL_REQUIRE_DATA=1."""
    root = datasets.data_dir()
    if root is None:
        msg = "real NGSIM data not available: set DRIVIRL_DATA to ../shared/data/ngsim"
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


@pytest.fixture(scope="session")
def i80_bag(tmp_path_factory, i80_path: Path) -> Path:
    """The I-80 minute replayed at rate 0 and recorded (real replay and recorder processes over
    DDS), once per test run for every test that trains or checks on it; read-only for them (copy
    it to change it). tests/ros/test_replay_record.py checks that it equals the reader's tracks.
    Under xdist the workers share it: the first records it under an flock, the others wait."""
    from tests.ros.helpers import replay_and_record
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent              # the run's directory, above the workers' own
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
