"""NGSIM readers: every raw layout parses to the same 18 standard columns (real I-80 rows)."""
from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from drivirl_nodes.core.ngsim import (
    EXPORT_COLUMNS,
    STANDARD_COLUMNS,
    detect_format,
    normalize_location,
    read_ngsim,
)
from tests.core.textfiles import write_text

N_ROWS = 400  # real rows used for the synthetic-format files


@pytest.fixture(scope="module")
def i80_lines(i80_path: Path) -> list[str]:
    """The first N_ROWS data lines of the real I-80 file, as text (CRLF stripped)."""
    with gzip.open(i80_path, "rt") as fh:
        return [next(fh).rstrip("\r\n") for _ in range(N_ROWS)]


@pytest.fixture(scope="module")
def i80_ref(i80_path: Path) -> pd.DataFrame:
    return read_ngsim(i80_path, "i-80")


def _write(path: Path, text: str) -> Path:
    return write_text(path, text)


def _export_rows(lines: list[str], location: str, id_offset: int = 0) -> list[str]:
    """25-column export rows from 18-column lines: zone/section fields inserted, Location last.

    Global_Time and Global_X are written with thousands separators inside quotes, as the
    data.transportation.gov export may do.
    """
    out = []
    for ln in lines:
        f = ln.split(",")
        f[0] = str(int(f[0]) + id_offset)
        f[3] = f'"{int(f[3]):,}"'
        f[6] = f'"{float(f[6]):,.6f}"'
        out.append(",".join(f[:14] + ["", "", "", "", "2", ""] + f[14:] + [location]))
    return out


def test_real_i80_file(i80_path: Path, i80_ref: pd.DataFrame) -> None:
    fmt = detect_format(i80_path)
    assert (fmt.n_columns, fmt.delimiter, fmt.header, fmt.compressed) == (18, ",", False, True)
    assert list(i80_ref.columns) == list(STANDARD_COLUMNS) + ["Location"]
    assert len(i80_ref) == 4259
    assert i80_ref["Vehicle_ID"].nunique() == 77
    assert i80_ref["Global_Time"].dtype == np.int64
    assert i80_ref["Local_Y"].dtype == np.float64
    assert (i80_ref["Location"] == "i-80").all()
    assert i80_ref["Global_Time"].min() == 1113433136600
    assert set(i80_ref["Lane_ID"].unique()) == set(range(1, 8))
    # the index is the file line of each row (no header: row i is line i + 1)
    assert i80_ref.index.name == "line"
    assert np.array_equal(i80_ref.index.to_numpy(), np.arange(1, 4260))


@pytest.mark.parametrize("name,header,sep", [
    ("plain.csv", False, ","), ("header.csv", True, ","), ("plain.txt", False, " "),
    ("header.txt", True, "  "), ("tabs.txt", False, "\t"), ("plain.txt.gz", False, " "),
    ("header.csv.gz", True, ","),
])
def test_18_column_layouts_parse_identically(tmp_path: Path, i80_lines: list[str],
                                             i80_ref: pd.DataFrame, name: str, header: bool,
                                             sep: str) -> None:
    body = [sep.join(ln.split(",")) for ln in i80_lines]
    if header:
        body.insert(0, sep.join(STANDARD_COLUMNS))
    p = _write(tmp_path / name, "\n".join(body) + "\n")
    fmt = detect_format(p)
    assert fmt.n_columns == 18 and fmt.header == header
    assert fmt.delimiter == ("," if sep == "," else "whitespace")
    df = read_ngsim(p, "I-80")
    want = i80_ref[list(STANDARD_COLUMNS)].iloc[:N_ROWS]
    pd.testing.assert_frame_equal(df[list(STANDARD_COLUMNS)].reset_index(drop=True),
                                  want.reset_index(drop=True))
    assert np.array_equal(df.index.to_numpy(), want.index.to_numpy() + header)
    assert (df["Location"] == "i-80").all()
    assert df.index[0] == (2 if header else 1)


def test_crlf_and_blank_lines_keep_line_numbers(tmp_path: Path, i80_lines: list[str]) -> None:
    body = i80_lines[:5] + [""] + i80_lines[5:10]
    p = _write(tmp_path / "crlf.csv", "\r\n".join(body) + "\r\n")
    df = read_ngsim(p)
    assert len(df) == 10
    assert list(df.index) == [1, 2, 3, 4, 5, 7, 8, 9, 10, 11]


@pytest.mark.parametrize("suffix", [".csv", ".csv.gz"])
def test_25_column_export_filtered_by_location(tmp_path: Path, i80_lines: list[str],
                                               i80_ref: pd.DataFrame, suffix: str) -> None:
    half = N_ROWS // 2
    rows = (_export_rows(i80_lines[:half], "i-80")
            + _export_rows(i80_lines[:50], "us-101", id_offset=9000)
            + _export_rows(i80_lines[half:], "I-80"))
    header = ",".join(EXPORT_COLUMNS)
    p = _write(tmp_path / f"export{suffix}", header + "\n" + "\n".join(rows) + "\n")
    fmt = detect_format(p)
    assert (fmt.n_columns, fmt.header, fmt.kind) == (25, True, "export")
    for spelling in ("i-80", "I80", "I 80", "i_80"):
        df = read_ngsim(p, spelling)
        pd.testing.assert_frame_equal(
            df[list(STANDARD_COLUMNS)].reset_index(drop=True),
            i80_ref[list(STANDARD_COLUMNS)].iloc[:N_ROWS].reset_index(drop=True))
        assert (df["Location"] == "i-80").all()
    us = read_ngsim(p, "US-101")
    assert len(us) == 50 and (us["Vehicle_ID"] >= 9000).all()
    assert list(us.index) == list(range(half + 2, half + 52))
    both = read_ngsim(p)
    assert len(both) == N_ROWS + 50
    assert set(both["Location"]) == {"i-80", "us-101"}


def test_export_header_names_are_case_insensitive(tmp_path: Path, i80_lines: list[str],
                                                  i80_ref: pd.DataFrame) -> None:
    header = ",".join(c.lower() if i % 2 else c.upper() for i, c in enumerate(EXPORT_COLUMNS))
    p = _write(tmp_path / "export_case.csv",
               header + "\n" + "\n".join(_export_rows(i80_lines[:20], "i-80")) + "\n")
    df = read_ngsim(p, "i-80")
    assert np.array_equal(df["Local_Y"].to_numpy(), i80_ref["Local_Y"].to_numpy()[:20])


def test_normalize_location() -> None:
    for s in ("us-101", "US-101", "us101", "US 101", "US_101", " us - 101 "):
        assert normalize_location(s) == "us-101"
    for s in ("i-80", "I-80", "I80", "i 80"):
        assert normalize_location(s) == "i-80"
    assert normalize_location("Lankershim") == "lankershim"
