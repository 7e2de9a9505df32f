"""Repository hygiene the code review would otherwise have to re-check by hand: no module over
600 lines, no ``sys.path`` edits outside the bootstrap (``ros2_ws/drivirl.py`` sets the import
path once, for tests and benches), and every benchmark importable as a module of ``tests``."""
from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BOOTSTRAP = ROOT / "ros2_ws" / "drivirl.py"
MAX_LINES = 600
# Being split by their owners this session; listed with today's length, which may only go down
# (delete the line when the module is under the limit).
KNOWN_LONG: dict[str, int] = {}


def python_files() -> list[Path]:
    files = sorted((ROOT / "ros2_ws").glob("*.py"))
    for top in ("src", "tests"):
        files += sorted(p for p in (ROOT / top).rglob("*.py")
                        if not any(part in {"build", "install", ".venv"} for part in p.parts))
    return files


def sys_path_edits(source: str) -> list[int]:
    """Lines that change ``sys.path`` (a call of one of its methods or an assignment to it),
    also inside code strings run by a child interpreter."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        target = None
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            target = node.func.value
        elif isinstance(node, (ast.Assign, ast.AugAssign)):
            target = node.targets[0] if isinstance(node, ast.Assign) else node.target
        if (isinstance(target, ast.Attribute) and target.attr == "path"
                and isinstance(target.value, ast.Name) and target.value.id == "sys"):
            lines.append(node.lineno)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and "sys.path." in node.value and "import" in node.value:
            lines.append(node.lineno)
    return lines


def test_the_checks_can_fail():
    assert sys_path_edits("import sys\nsys.path.insert(0, 'x')\n") == [2]
    assert sys_path_edits("import sys\nsys.path += ['x']\n") == [2]
    assert sys_path_edits("code = 'import sys; sys.path.append(1)'\n") == [1]
    assert sys_path_edits("import sys\nprint(sys.path)\n") == []


def test_no_sys_path_edits_outside_the_bootstrap():
    here = Path(__file__).resolve()
    bad = [f"{p.relative_to(ROOT)}:{n}" for p in python_files() if p not in (BOOTSTRAP, here)
           for n in sys_path_edits(p.read_text())]
    assert not bad, bad


def test_no_module_over_600_lines():
    lengths = {str(p.relative_to(ROOT)): len(p.read_text().splitlines()) for p in python_files()}
    long = {f: n for f, n in lengths.items() if n > max(MAX_LINES, KNOWN_LONG.get(f, 0))}
    assert not long, f"split these by concept: {long}"
    stale = [f for f in KNOWN_LONG if lengths.get(f, 0) <= MAX_LINES]
    assert not stale, f"under {MAX_LINES} lines now: delete from KNOWN_LONG: {stale}"


@pytest.mark.parametrize("bench", sorted(p.stem for p in (ROOT / "tests" / "bench").glob("*.py")
                                         if p.stem != "__init__"))
def test_bench_imports_as_a_module(bench):
    """``drivirl.py bench NAME`` runs ``python -m tests.bench.bench_NAME``."""
    module = importlib.import_module(f"tests.bench.{bench}")
    assert module.__file__ == str(ROOT / "tests" / "bench" / f"{bench}.py")
