"""The default run's work units (tests/conftest.py ModuleScheduling): a module runs on one
worker, so its module fixtures are built once; SPREAD_MODULES' tests are units of their own."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests import conftest

WORKER = os.environ.get("PYTEST_XDIST_WORKER", "main")


def test_units_are_modules_except_spread_ones():
    split = conftest.ModuleScheduling._split_scope
    assert split(None, "tests/core/test_x.py::test_a[1-2]") == "tests/core/test_x.py"
    spread = f"{conftest.SPREAD_MODULES[0]}::test_a[1]"
    assert split(None, spread) == spread


def test_first_of_this_module(tmp_path_factory):
    (_run_dir(tmp_path_factory) / "test_scheduling.worker").write_text(WORKER)


def test_second_of_this_module_on_the_same_worker(tmp_path_factory, request):
    if not any(i.name == "test_first_of_this_module" for i in request.session.items):
        pytest.skip("test_first_of_this_module is not selected in this run")
    seen = _run_dir(tmp_path_factory) / "test_scheduling.worker"
    assert seen.exists() and seen.read_text() == WORKER, "this module was split over workers"


def _run_dir(tmp_path_factory):
    """The run's directory, above the workers' own (as tests/conftest.py i80_bag)."""
    root = tmp_path_factory.getbasetemp()
    return root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root


def test_the_test_run_has_the_dds_profile_every_command_has():
    """ros2_ws/drivirl.py gives every process its Fast DDS profile (0.1 s heartbeats), the
    test run included: the tests run what users run."""
    env = conftest.bootstrap_module().runtime_env()
    profile = Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"])
    assert profile.is_file() and profile.parent.name == "ros2_ws"
    assert "<heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>" in \
        profile.read_text()
    assert os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") == str(profile)
