"""Bad input: each case raises a one-line DataError naming file, 1-based line and column."""
from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.core.ngsim import EXPORT_COLUMNS, STANDARD_COLUMNS, guess_location, read_ngsim
from drivirl_nodes.core.scenes import extract_scenes, scene_at
from drivirl_nodes.core.tracks import clean_tracks, load_tracks, tracks_from_arrays
from tests.core.textfiles import write_text

N = 60


@pytest.fixture(scope="module")
def lines(i80_path: Path) -> list[str]:
    with gzip.open(i80_path, "rt") as fh:
        return [next(fh).rstrip("\r\n") for _ in range(N)]


def _write(path: Path, rows: list[str], sep: str = ",", header: bool = False) -> Path:
    rows = [sep.join(r.split(",")) for r in rows]
    if header:
        rows = [sep.join(STANDARD_COLUMNS)] + rows
    return write_text(path, "\n".join(rows) + "\n")


def _raises(path: Path, line: int | None, column: str | None, *words: str,
            location: str | None = None) -> DataError:
    with pytest.raises(DataError) as info:
        read_ngsim(path, location)
    err = info.value
    msg = str(err)
    assert "\n" not in msg, msg
    assert str(path) in msg and err.path == str(path)
    assert err.line == line, msg
    if line is not None:
        assert f"line {line}" in msg
    assert err.column == column, msg
    if column is not None:
        assert column in msg
    for w in words:
        assert w in msg.lower(), msg
    return err


LAYOUTS = [("f.csv", ",", False), ("f.txt", " ", False), ("h.csv", ",", True),
           ("f.txt.gz", " ", False)]


@pytest.mark.parametrize("name,sep,header", LAYOUTS)
def test_truncated_last_line(tmp_path: Path, lines: list[str], name: str, sep: str,
                             header: bool) -> None:
    cut = lines[N - 1][:31]            # cut mid-row, inside Local_X
    n_fields = len(cut.split(","))
    p = _write(tmp_path / name, lines[:N - 1] + [cut], sep, header)
    _raises(p, N + header, STANDARD_COLUMNS[n_fields], "truncated", f"{n_fields} of 18")


@pytest.mark.parametrize("name,sep,header", LAYOUTS)
def test_extra_field(tmp_path: Path, lines: list[str], name: str, sep: str,
                     header: bool) -> None:
    rows = list(lines)
    rows[9] = rows[9] + ",1.5"
    p = _write(tmp_path / name, rows, sep, header)
    err = _raises(p, 10 + header, "#19 (extra field)", "column count", "19")
    assert "expected 18" in str(err)


@pytest.mark.parametrize("name,sep,header", LAYOUTS)
def test_missing_fields_mid_file(tmp_path: Path, lines: list[str], name: str, sep: str,
                                 header: bool) -> None:
    rows = list(lines)
    rows[20] = ",".join(rows[20].split(",")[:16])
    p = _write(tmp_path / name, rows, sep, header)
    _raises(p, 21 + header, "Space_Headway", "column count", "found 16")


@pytest.mark.parametrize("name,sep,header", LAYOUTS)
@pytest.mark.parametrize("col", ["Vehicle_ID", "Local_X", "Lane_ID", "Time_Headway"])
def test_non_numeric_field(tmp_path: Path, lines: list[str], name: str, sep: str, header: bool,
                           col: str) -> None:
    rows = list(lines)
    f = rows[33].split(",")
    f[STANDARD_COLUMNS.index(col)] = "12a.5"
    rows[33] = ",".join(f)
    p = _write(tmp_path / name, rows, sep, header)
    _raises(p, 34 + header, col, "not a number", "12a.5")


def test_non_integer_id(tmp_path: Path, lines: list[str]) -> None:
    rows = list(lines)
    f = rows[12].split(",")
    f[STANDARD_COLUMNS.index("Lane_ID")] = "2.5"
    rows[12] = ",".join(f)
    _raises(_write(tmp_path / "i.csv", rows), 13, "Lane_ID", "not an integer", "2.5")


def test_empty_field_in_csv(tmp_path: Path, lines: list[str]) -> None:
    rows = list(lines)
    f = rows[4].split(",")
    f[5] = ""
    rows[4] = ",".join(f)
    _raises(_write(tmp_path / "e.csv", rows), 5, "Local_Y", "empty field")


@pytest.mark.parametrize("text", ["", "\n\n  \n"])
def test_empty_file(tmp_path: Path, text: str) -> None:
    p = tmp_path / "empty.txt"
    p.write_text(text)
    _raises(p, None, None, "empty")


def test_header_only_file_is_an_empty_window(tmp_path: Path) -> None:
    p = tmp_path / "hdr.csv"
    p.write_text(",".join(STANDARD_COLUMNS) + "\n")
    _raises(p, 2, None, "empty", "no data rows")


def test_wrong_column_count_on_first_line(tmp_path: Path, lines: list[str]) -> None:
    p = _write(tmp_path / "w.csv", [",".join(lines[0].split(",")[:12])] + lines[1:])
    _raises(p, 1, None, "expected 18 or 25 fields", "found 12")


def _export(tmp_path: Path, lines: list[str], location: str) -> Path:
    rows = [",".join(ln.split(",")[:14] + ["", "", "", "", "2", ""] + ln.split(",")[14:]
                     + [location]) for ln in lines]
    p = tmp_path / "export.csv"
    p.write_text(",".join(EXPORT_COLUMNS) + "\n" + "\n".join(rows) + "\n")
    return p


def test_unknown_location(tmp_path: Path, lines: list[str]) -> None:
    p = _export(tmp_path, lines, "i-80")
    err = _raises(p, None, "Location", "unknown location", "us-101", "i-80",
                  location="US-101")
    assert "holds: i-80" in str(err)
    err = _raises(p, None, "Location", "unknown location", "atlantis", location="Atlantis")
    assert "known:" in str(err)


def test_unknown_location_for_per_period_file(tmp_path: Path, lines: list[str]) -> None:
    p = _write(tmp_path / "per_period.csv", lines)
    _raises(p, None, "Location", "unknown location", "us-101", location="Route 66")
    assert (read_ngsim(p, "US 101")["Location"] == "us-101").all()


def test_truncated_gzip_stream(tmp_path: Path, lines: list[str]) -> None:
    good = _write(tmp_path / "g.csv.gz", lines * 200)
    data = good.read_bytes()
    p = tmp_path / "cut.csv.gz"
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as info:
        read_ngsim(p)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        read_ngsim(tmp_path / "nope.csv")


def test_clean_tracks_nan_names_vehicle_and_line(tmp_path: Path, lines: list[str]) -> None:
    raw = read_ngsim(_write(tmp_path / "ok.csv", lines), "i-80")
    raw.loc[18, "Local_X"] = np.nan               # index = file line
    with pytest.raises(DataError) as info:
        clean_tracks(raw, "i-80")
    msg = str(info.value)
    assert f"vehicle {raw.loc[18, 'Vehicle_ID']}" in msg and "line 18" in msg
    assert "Local_X" in msg and "\n" not in msg


def test_clean_tracks_empty_window() -> None:
    raw = pd.DataFrame({c: [] for c in STANDARD_COLUMNS})
    with pytest.raises(DataError, match="empty window"):
        clean_tracks(raw, "i-80", source="x.csv")


def test_load_tracks_needs_a_location(tmp_path: Path, lines: list[str]) -> None:
    p = _write(tmp_path / "anon.csv", lines)
    with pytest.raises(DataError, match="location"):
        load_tracks(p)
    assert load_tracks(p, "I-80").location == "i-80"


def _tiny_tracks(nan_vehicle: int | None = None):
    n = 60
    frame = np.tile(np.arange(n), 2)
    vid = np.repeat([1, 2], n)
    x = np.concatenate([np.arange(n) * 1.0, np.arange(n) * 1.0 + 10.0])
    y = np.zeros(2 * n)
    ts = tracks_from_arrays("test", 0.0, frame, vid, x, y, 4.5, 1.8, smooth=False)
    if nan_vehicle is not None:
        ts.x[ts.rows_of(nan_vehicle)[30]] = np.nan
    return ts


def test_scene_nan_names_vehicle() -> None:
    with pytest.raises(DataError, match="vehicle 2"):
        extract_scenes(_tiny_tracks(nan_vehicle=2), 1, mode="clean")
    with pytest.raises(DataError, match="vehicle 1"):
        scene_at(_tiny_tracks(nan_vehicle=1), 1, 0)


def test_ego_not_present() -> None:
    ts = _tiny_tracks()
    with pytest.raises(DataError, match="vehicle 7 is not in the tracks"):
        extract_scenes(ts, 7)
    with pytest.raises(DataError, match="not present at every frame 20..70"):
        scene_at(ts, 1, 20)


def test_tracks_from_arrays_rejects_nan() -> None:
    with pytest.raises(DataError, match="vehicle 5"):
        tracks_from_arrays("t", 0.0, [0, 1, 2], [5, 5, 5], [0.0, np.nan, 2.0], [0, 0, 0], 4, 2)


# ---- values a parser accepts but later steps cannot use: refused where they are -------------
BAD_VALUES = [("Local_X", "inf", "non-finite value inf"),
              ("Local_Y", "-inf", "non-finite value -inf"),
              ("v_Vel", "nan", "non-finite value 'nan'"),
              ("Global_Time", "1e308", "64-bit integer range"),
              ("Global_Time", "-1113433135300", "plausible range"),
              ("Vehicle_ID", "99999999999999999999", "64-bit integer range"),
              ("Vehicle_ID", "250000", "plausible range")]


@pytest.mark.parametrize("name,sep,header", LAYOUTS)
@pytest.mark.parametrize("col,value,words", BAD_VALUES)
def test_unusable_value(tmp_path: Path, lines: list[str], name: str, sep: str, header: bool,
                        col: str, value: str, words: str) -> None:
    rows = list(lines)
    f = rows[40].split(",")
    f[STANDARD_COLUMNS.index(col)] = value
    rows[40] = ",".join(f)
    p = _write(tmp_path / name, rows, sep, header)
    _raises(p, 41 + header, col, words.lower())


def test_unreadable_path(tmp_path: Path) -> None:
    d = tmp_path / "traj.csv"        # a directory where a file is expected: open() fails
    d.mkdir()
    err = _raises(d, None, None, "cannot read file")
    assert "directory" in str(err).lower()


def test_one_location_guesser(tmp_path: Path) -> None:
    cases = {"i80_0400.csv": "i-80", "I-80-x.txt": "i-80", "us101.txt": "us-101",
             "trajectories-0750am-0805am.txt": "us-101", "US_101.csv": "us-101", "x.csv": None}
    assert {n: guess_location(tmp_path / n) for n in cases} == cases
