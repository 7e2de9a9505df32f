"""Shared pytest fixtures. Real NGSIM data comes from $DRIVIRL_DATA (CI sets it)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from drivirl_nodes.pipeline import datasets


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
