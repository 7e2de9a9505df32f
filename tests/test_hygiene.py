"""Repository hygiene the code review would otherwise have to re-check by hand: no module over
600 lines, no ``sys.path`` edits outside the bootstrap (``ros2_ws/drivirl.py`` sets the import
path once, for tests and benches), imports at module top in the shipped code (src/, ros2_ws/)
unless deferred on purpose with a comment saying why, and every benchmark importable as a
module of ``tests``."""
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


def undeclared_local_imports(source: str) -> list[int]:
    """Lines of imports inside a function that do not say why they are deferred: the word
    ``deferred`` in a comment on the statement or on one of the 4 lines above it (a group of
    deferred imports shares one comment)."""
    lines = source.splitlines()
    bad = []

    def walk(node, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if in_function and isinstance(child, (ast.Import, ast.ImportFrom)):
                context = lines[max(0, child.lineno - 5):child.end_lineno]
                if not any("#" in ln and "deferred" in ln.split("#", 1)[1] for ln in context):
                    bad.append(child.lineno)
            walk(child, inside)
    walk(ast.parse(source), False)
    return bad


ABOVE_CORE = ("drivirl_nodes.pipeline", "drivirl_nodes.ros", "drivirl_nodes.io", "rclpy")


def imports_above_core(source: str) -> list[int]:
    """Line numbers of imports of a layer above the method core (or of rclpy)."""
    bad = []
    for node in ast.walk(ast.parse(source)):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
            [node.module or ""] if isinstance(node, ast.ImportFrom) else []
        if any(n == m or n.startswith(m + ".") for n in names for m in ABOVE_CORE):
            bad.append(node.lineno)
    return bad


def test_the_checks_can_fail():
    assert imports_above_core("from drivirl_nodes.pipeline.protocol import x\n") == [1]
    assert imports_above_core("import numpy\ndef f():\n    import rclpy\n") == [3]
    assert imports_above_core("from drivirl_nodes.core import features\n") == []
    assert undeclared_local_imports("import os\ndef f():\n    import sys\n") == [3]
    assert undeclared_local_imports("def f():\n    # deferred: heavy\n    import sys\n") == []
    assert undeclared_local_imports("def f():\n    import sys  # deferred: heavy\n") == []
    assert undeclared_local_imports("def f():\n    import sys  # deferred is a word\n"
                                    "\n\n\n\n\n    import os\n") == [8]
    assert sys_path_edits("import sys\nsys.path.insert(0, 'x')\n") == [2]
    assert sys_path_edits("import sys\nsys.path += ['x']\n") == [2]
    assert sys_path_edits("code = 'import sys; sys.path.append(1)'\n") == [1]
    assert sys_path_edits("import sys\nprint(sys.path)\n") == []


def test_no_sys_path_edits_outside_the_bootstrap():
    here = Path(__file__).resolve()
    bad = [f"{p.relative_to(ROOT)}:{n}" for p in python_files() if p not in (BOOTSTRAP, here)
           for n in sys_path_edits(p.read_text())]
    assert not bad, bad


def test_shipped_code_imports_at_module_top_or_says_why():
    """A function-local import hides who uses whom from a reader and from import-linter; the
    ones kept (start-up time of the node processes, optional or heavy dependencies, pyplot's
    backend) carry a ``# deferred ...`` comment saying why."""
    bad = [f"{p.relative_to(ROOT)}:{n}" for p in python_files()
           if not p.is_relative_to(ROOT / "tests") for n in undeclared_local_imports(p.read_text())]
    assert not bad, f"move to module top, or say why deferred: {bad}"


def test_core_tests_import_only_the_core():
    """tests/core/ tests the method alone, as the core is built: a test that needs the pipeline
    (protocol variants, buffers) lives in tests/pipeline/."""
    bad = [f"{p.relative_to(ROOT)}:{n}" for p in sorted((ROOT / "tests" / "core").glob("*.py"))
           for n in imports_above_core(p.read_text())]
    assert not bad, f"move to tests/pipeline/ (or import only core): {bad}"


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
