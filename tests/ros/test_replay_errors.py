"""Bad input stops the replay node with one clear line (file, line, column) and exit code 2."""
from __future__ import annotations

import gzip
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.core.ngsim import STANDARD_COLUMNS
from drivirl_nodes.ros import launch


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


# ---- every command that reads files, as a user runs it from another directory ---------------
BOOTSTRAP = launch.ROOT / "ros2_ws" / "drivirl.py"
I80_NAME = "i80_0400-0415_smoothed_2hz_first60s.csv.gz"
# (case, column, value, words of the error): values a parser takes that later steps cannot use
BAD_CELLS = [("inf", "Local_X", "inf", "non-finite value inf"),
             ("minus_inf", "Local_Y", "-inf", "non-finite value -inf"),
             ("time_1e308", "Global_Time", "1e308", "64-bit integer range"),
             ("time_negative", "Global_Time", "-1113433135300", "plausible range"),
             ("id_beyond_int64", "Vehicle_ID", "99999999999999999999", "64-bit integer range"),
             ("unreadable", None, None, "permission denied")]
COMMANDS = {"replay": ["replay", "--no-record", "--source"], "train": ["train", "--data"],
            "protocol": ["protocol", "--data"], "online": ["online", "--ego", "1", "--data"]}
# root reads any file: drop the capabilities that let it, so chmod 000 means unreadable
NO_DAC = ["setpriv", "--bounding-set=-dac_override,-dac_read_search",
          "--inh-caps=-dac_override,-dac_read_search"] if os.geteuid() == 0 else []


def _bad_file(tmp_path, lines, command: str, case: str, col, value) -> str:
    """The bad file, named relative to ``tmp_path`` (protocol reads a data directory)."""
    rows = list(lines)
    if col is not None:
        f = rows[100].split(",")
        f[STANDARD_COLUMNS.index(col)] = value
        rows[100] = ",".join(f)
    rel = Path(case) / (I80_NAME if command == "protocol" else f"i80_{case}.csv.gz")
    (tmp_path / rel).parent.mkdir()
    with gzip.open(tmp_path / rel, "wt") as fh:
        fh.write("\n".join(rows) + "\n")
    if case == "unreadable":
        (tmp_path / rel).chmod(0)
    return str(rel.parent if command == "protocol" else rel)


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("case,col,value,words", BAD_CELLS, ids=[c[0] for c in BAD_CELLS])
def test_bad_input_to_every_command(tmp_path, i80_lines, command, case, col, value, words):
    arg = _bad_file(tmp_path, i80_lines, command, case, col, value)
    env = {k: v for k, v in os.environ.items() if k != "DRIVIRL_DATA"}
    prefix = NO_DAC if case == "unreadable" else []
    res = subprocess.run([*prefix, sys.executable, str(BOOTSTRAP), *COMMANDS[command], arg],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    line = _one_line_error(res)
    assert arg in line and "not found" not in line, line   # found in the user's directory
    if col is not None:
        assert "line 101" in line and f"column {col}" in line, line
    assert words in line.lower(), line
