"""Bad input stops the replay node with one clear line (file, line, column) and exit code 2."""
from __future__ import annotations

import gzip
import subprocess

import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.ros import launch  # noqa: E402


def _replay(params: dict) -> subprocess.CompletedProcess:
    return subprocess.run(launch.node_command("replay", params), capture_output=True, text=True,
                          timeout=120)


@pytest.fixture(scope="module")
def i80_lines(i80_path) -> list[str]:
    with gzip.open(i80_path, "rt") as fh:
        return fh.read().splitlines()[:400]


def _one_line_error(res: subprocess.CompletedProcess, *needles: str) -> str:
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr, res.stderr
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1, res.stderr
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


def test_truncated_file(tmp_path, i80_lines):
    p = tmp_path / "i80_cut.csv"
    text = "\n".join(i80_lines)
    p.write_text(text[: len(text) - 40])  # cut the last row mid-way
    _one_line_error(_replay({"source": str(p), "location": "i-80"}), str(p), "line 400")


def test_wrong_column_count(tmp_path, i80_lines):
    p = tmp_path / "i80_cols.csv"
    lines = list(i80_lines)
    lines[122] = ",".join(lines[122].split(",")[:15])
    p.write_text("\n".join(lines) + "\n")
    _one_line_error(_replay({"source": str(p), "location": "i-80"}), str(p), "line 123")


def test_non_numeric_field(tmp_path, i80_lines):
    p = tmp_path / "i80_nan.csv"
    lines = list(i80_lines)
    cells = lines[250].split(",")
    cells[5] = "12x.5"                    # Local_Y
    lines[250] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")
    _one_line_error(_replay({"source": str(p), "location": "i-80"}), str(p), "line 251", "Local_Y")


def test_unknown_location(i80_path):
    _one_line_error(_replay({"source": str(i80_path), "location": "route-66"}), "route-66")


def test_empty_window(i80_path):
    err = _one_line_error(_replay({"source": str(i80_path), "start_offset_s": 500.0}), "empty")
    assert "500" in err


def test_missing_file(tmp_path):
    _one_line_error(_replay({"source": str(tmp_path / "nope.txt")}), "nope.txt", "not found")
