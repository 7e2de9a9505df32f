"""ruff (config in pyproject.toml) over src/, tests/ and ros2_ws/, as a ratchet.

Files listed in ``tests/ruff_baseline.txt`` (``<count> <path>``) had that many findings when the
check was introduced; they may only go down. Every other file must be clean. When a file gets
cleaner, lower (or delete) its line: the test prints which ones.
"""
from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RUFF = Path(sys.executable).parent / "ruff"
BASELINE = Path(__file__).with_name("ruff_baseline.txt")


def ruff(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(RUFF), "check", "--config", str(ROOT / "pyproject.toml"),
                           "--no-cache", "--output-format", "json", *args], cwd=str(ROOT),
                          input=stdin, capture_output=True, text=True, timeout=120)


def read_baseline() -> dict[str, int]:
    out = {}
    for n, raw in enumerate(BASELINE.read_text().splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if line:
            count, path = line.split(maxsplit=1)
            assert path not in out, f"{BASELINE}, line {n}: {path} listed twice"
            out[path] = int(count)
    return out


def test_ruff_config_is_live():
    """The selected rules really fire (a typo in the config would silently check nothing)."""
    code = "import os\n\n\ndef f(x=[]):\n    return x  # " + "y" * 100 + "\n"
    res = ruff("--stdin-filename", "src/probe.py", "-", stdin=code)
    found = {d["code"] for d in json.loads(res.stdout)}
    assert {"F401", "E501", "B006"} <= found, found


def test_no_new_findings():
    res = ruff("src", "tests", "ros2_ws")
    assert res.returncode in (0, 1), res.stderr[-2000:]
    findings = json.loads(res.stdout)
    per_file = Counter(str(Path(d["filename"]).resolve().relative_to(ROOT)) for d in findings)
    baseline = read_baseline()
    worse = {f: (n, baseline.get(f, 0)) for f, n in per_file.items() if n > baseline.get(f, 0)}
    better = {f: (per_file.get(f, 0), n) for f, n in baseline.items() if per_file.get(f, 0) < n}
    if better:
        print("ruff: lower these lines of tests/ruff_baseline.txt (now, was):", better)
    detail = [f"{d['filename']}:{d['location']['row']}: {d['code']} {d['message']}"
              for d in findings if str(Path(d["filename"]).resolve().relative_to(ROOT)) in worse]
    assert not worse, f"new ruff findings (file: now, allowed): {worse}\n" + "\n".join(detail)
