"""The layer rule (ros > pipeline > io > core > paths; only ros/ imports rclpy), checked by
import-linter with the contracts of pyproject.toml, on this checkout and on broken copies of it."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import drivirl_nodes

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(drivirl_nodes.__file__).resolve().parent
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def lint_imports(package_parent: Path | None = None) -> subprocess.CompletedProcess:
    """``lint-imports`` (no cache) on the installed package, or on a copy under package_parent."""
    env = dict(os.environ)
    if package_parent is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(package_parent), env.get("PYTHONPATH", "")])
    return subprocess.run([str(LINT_IMPORTS), "--config", str(ROOT / "pyproject.toml"),
                           "--no-cache"], cwd=str(ROOT), env=env, capture_output=True,
                          text=True, timeout=120)


def test_installed_package_is_this_checkout():
    """The contracts must check the sources being edited, not a stale installed copy."""
    assert PACKAGE == ROOT / "src" / "drivirl_nodes" / "drivirl_nodes"


def test_contracts_kept():
    res = lint_imports()
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
    assert "0 broken" in res.stdout and "BROKEN" not in res.stdout


@pytest.mark.parametrize("module, line, contract", [
    ("core/scenes.py", "import rclpy", "Only ros/ imports rclpy"),
    ("core/metrics.py", "from drivirl_nodes.pipeline import online", "Layers"),
    ("io/conversions.py", "from drivirl_nodes.ros import launch", "Layers"),
    ("core/reward.py", "from drivirl_nodes.core import features", "learning side"),
    ("core/types.py", "from drivirl_nodes.core import scenes", "No import cycles"),
    ("ros/nodes/forecaster.py", "from drivirl_nodes.core import road", "only through the pipeline"),
    ("ros/nodes/recorder.py", "from drivirl_nodes.core.scenes import extract_scenes",
     "only through the pipeline"),
])
def test_violation_is_caught(tmp_path, module, line, contract):
    """One added import in a copy of the package breaks the named contract."""
    copy = tmp_path / "drivirl_nodes"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    target = copy / module
    target.write_text(target.read_text() + f"\n{line}  # the violation under test\n")
    res = lint_imports(tmp_path)
    assert res.returncode != 0, res.stdout[-3000:]
    broken = res.stdout.split("Broken contracts", 1)[-1]
    assert contract in broken and f".{Path(module).stem} -> " in broken, res.stdout[-3000:]
