"""Readers of the raw NGSIM trajectory formats, unchanged (NGSIM units: ft, ft/s, ft/s^2, ms).

Two layouts are read:

* the 18-column per-period files (``trajectories-0750am-0805am.txt`` and friends):
  whitespace-separated ``.txt`` or comma ``.csv``, with or without a header line;
* the 25-column data.transportation.gov export (header line, with O_Zone, D_Zone, Int_ID,
  Section_ID, Direction, Movement and Location), filtered by ``Location``.

Either may be gzipped (``.gz``). The result is always the 18 standard columns plus ``Location``,
still in NGSIM units: the single feet -> metres conversion happens in ``core.tracks``.

Good files are read by one ``pandas.read_csv`` call (C engine). Problems are located after the
fast read, so every bad-input case raises a one-line ``DataError`` naming the file, the 1-based
line number as in the file, and the column.
"""
from __future__ import annotations

import csv
import gzip
import itertools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from drivirl_nodes.paths import ROADS_DIR

from .errors import DataError

STANDARD_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
    "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID",
    "Preceding", "Following", "Space_Headway", "Time_Headway",
)
EXPORT_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
    "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID",
    "O_Zone", "D_Zone", "Int_ID", "Section_ID", "Direction", "Movement",
    "Preceding", "Following", "Space_Headway", "Time_Headway", "Location",
)
INT_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "v_Class", "Lane_ID",
    "Preceding", "Following",
)


@dataclass(frozen=True)
class NgsimLocation:
    """One NGSIM study area: its name (the road YAML's, ``config/roads/<name>.yaml``) and the
    pattern a lower-case file name matches when it tells this location."""

    name: str
    file_pattern: str


# The one list of NGSIM locations (readers, the name guesser and the source registry use it);
# per-period US-101 files are named by their time window only (trajectories-0750am-0805am.txt).
NGSIM_LOCATIONS: tuple[NgsimLocation, ...] = (
    NgsimLocation("us-101", r"us[-_ ]?101|0750am|0805am|0820am"),
    NgsimLocation("i-80", r"i[-_ ]?80"),
    NgsimLocation("lankershim", r"lankershim"),
    NgsimLocation("peachtree", r"peachtree"),
)
KNOWN_LOCATIONS: tuple[str, ...] = tuple(loc.name for loc in NGSIM_LOCATIONS)


def guess_location(path: str | Path) -> str | None:
    """The location a file name tells (``i80``/``i-80``, ``us101``/``us-101``, a US-101 period
    name, ``lankershim``, ``peachtree``), else None. When several match, the first in the name."""
    name = Path(path).name.lower()
    found = [(m.start(), loc.name) for loc in NGSIM_LOCATIONS
             if (m := re.search(loc.file_pattern, name))]
    return min(found)[1] if found else None


def usable_locations() -> tuple[str, ...]:
    """The KNOWN_LOCATIONS drivirl can replay: those with a road description
    (``config/roads/<name>.yaml``). Every "unknown location" message names this one list, the
    road loader's included, so they never disagree."""
    return tuple(sorted(loc for loc in KNOWN_LOCATIONS if (ROADS_DIR / f"{loc}.yaml").exists()))


# Plausible ranges of the integer columns that later steps rely on (one place for the bounds):
# ids below the pass-id offset of core.tracks (NGSIM ids are < 10^4), Global_Time in ms since
# 1970 before 2100 (a negative or absurd time would break the grid and the bag's log times).
INT_RANGES: dict[str, tuple[int, int]] = {
    "Vehicle_ID": (0, 99_999),
    "Global_Time": (0, 4_102_444_800_000),
}
_INT64_MAX = 2 ** 63 - 1
_CHUNK_ROWS = 2_000_000


@dataclass(frozen=True)
class NgsimFormat:
    """What ``detect_format`` found out about a file."""

    n_columns: int        # 18 (per-period file) or 25 (data.transportation.gov export)
    delimiter: str        # ',' or 'whitespace'
    header: bool          # first non-blank line is a header
    compressed: bool      # gzip
    header_names: tuple[str, ...] = ()

    @property
    def kind(self) -> str:
        return "per-period" if self.n_columns == 18 else "export"


def normalize_location(name: str) -> str:
    """Canonical location name: 'US-101', 'us101', 'US 101' -> 'us-101'; 'I80' -> 'i-80'."""
    s = re.sub(r"[\s_\-]+", "", str(name).strip().lower())
    m = re.fullmatch(r"([a-z]+)(\d+)", s)
    return f"{m.group(1)}-{m.group(2)}" if m else s


def _canon(col: str) -> str:
    return re.sub(r"[^a-z0-9]", "", str(col).lower())


_CANON_TO_NAME = {_canon(c): c for c in EXPORT_COLUMNS}


def _open_text(path: Path):
    try:
        with open(path, "rb") as fh:
            magic = fh.read(2)
    except OSError as exc:   # permission denied, a directory, an I/O error: one line
        raise DataError(f"cannot read file ({exc.strerror or exc})", path=str(path)) from None
    compressed = magic == b"\x1f\x8b"
    if compressed:
        return gzip.open(path, "rt", encoding="utf-8", errors="replace", newline=""), True
    return open(path, encoding="utf-8", errors="replace", newline=""), False


def _is_number(tok: str) -> bool:
    try:
        float(tok.replace(",", "").strip().strip('"'))
        return True
    except ValueError:
        return False


def _split(line: str, delimiter: str) -> list[str]:
    if delimiter == ",":
        return next(csv.reader([line]))
    return line.split()


def detect_format(path: str | Path) -> NgsimFormat:
    """Look at the first non-blank line: delimiter, header, column count (18 or 25), gzip."""
    path = Path(path)
    if not path.exists():
        raise DataError("file not found", path=str(path))
    fh, compressed = _open_text(path)
    try:
        with fh:
            first, lineno = "", 0
            for lineno, raw in enumerate(fh, start=1):
                if raw.strip():
                    first = raw.rstrip("\r\n")
                    break
    except (EOFError, OSError) as exc:
        raise DataError(f"cannot read compressed data ({exc})", path=str(path)) from None
    if not first:
        raise DataError("empty file", path=str(path))
    delimiter = "," if "," in first else "whitespace"
    fields = [f.strip() for f in _split(first, delimiter)]
    header = not _is_number(fields[0])
    if len(fields) not in (18, 25):
        raise DataError(f"expected 18 or 25 fields, found {len(fields)}", path=str(path),
                        line=lineno)
    names: tuple[str, ...] = ()
    if header:
        names = tuple(fields)
        unknown = [f for f in names if _canon(f) not in _CANON_TO_NAME]
        if unknown:
            raise DataError(f"unknown header column {unknown[0]!r}", path=str(path), line=lineno,
                            column=unknown[0])
    return NgsimFormat(len(fields), delimiter, header, compressed, names)


def _column_names(fmt: NgsimFormat) -> list[str]:
    if fmt.header:
        return [_CANON_TO_NAME[_canon(c)] for c in fmt.header_names]
    return list(STANDARD_COLUMNS if fmt.n_columns == 18 else EXPORT_COLUMNS)


def _parse_error(exc: Exception, path: str, n_expected: int, header: bool) -> DataError:
    msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else repr(exc)
    m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", msg)
    if m:
        line = int(m.group(2))
        return DataError(f"wrong column count: expected {n_expected} fields, found {m.group(3)}",
                         path=path, line=line, column=f"#{n_expected + 1} (extra field)")
    return DataError(f"cannot parse ({msg})", path=path)


def _count_lines(path: Path) -> int:
    fh, _ = _open_text(path)
    with fh:
        return sum(1 for _ in fh)


def _line_text(path: Path, line: int) -> str:
    """Text of one 1-based line (error path only)."""
    fh, _ = _open_text(path)
    with fh:
        return next(itertools.islice(fh, line - 1, None), "").rstrip("\r\n")


def read_ngsim(path: str | Path, location: str | None = None) -> pd.DataFrame:
    """Read an NGSIM trajectory file into the 18 standard columns plus ``Location`` (NGSIM units).

    ``location`` filters the 25-column export (any common spelling: 'US-101', 'us101', 'I-80');
    for the 18-column per-period files, which hold one location, it labels the rows and must be
    one of ``KNOWN_LOCATIONS``.
    The index (named ``line``) is the 1-based file line of each row; ``attrs['source']`` and
    ``attrs['format']`` name the file and its layout.
    """
    path = Path(path)
    spath = str(path)
    fmt = detect_format(path)
    names = _column_names(fmt)
    want_loc = normalize_location(location) if location is not None else None
    if fmt.n_columns == 18 and "Location" in names:
        raise DataError("18-column file with a Location column", path=spath)
    if fmt.n_columns == 25 and "Location" not in names:
        raise DataError("25-column export without a Location column", path=spath)
    if fmt.n_columns == 18 and want_loc is not None and want_loc not in usable_locations():
        raise DataError(f"unknown location {location!r} (known: {', '.join(usable_locations())})",
                        path=spath, column="Location")

    kw: dict = dict(header=None, names=names, index_col=False, skiprows=0, skip_blank_lines=False,
                    compression="gzip" if fmt.compressed else None, engine="c",
                    chunksize=_CHUNK_ROWS, low_memory=False)
    if fmt.delimiter == ",":
        kw.update(sep=",", thousands=",", quotechar='"')
    else:
        kw.update(sep=r"\s+")
    str_cols = [c for c in ("Location", "Direction", "Movement", "O_Zone", "D_Zone",
                            "Int_ID", "Section_ID") if c in names]
    kw["dtype"] = dict.fromkeys(str_cols, str)
    if fmt.header:
        # the header is the first non-blank line; skip it and any blank lines before it
        kw["skiprows"] = _header_line(path)
    first_row_line = kw["skiprows"] + 1

    parts: list[pd.DataFrame] = []
    lines: list[np.ndarray] = []
    n_rows_total = 0
    locations_seen: set[str] = set()
    try:
        reader = pd.read_csv(path, **kw)
        for chunk in reader:
            line0 = first_row_line + n_rows_total
            n_rows_total += len(chunk)
            line_no = np.arange(line0, line0 + len(chunk), dtype=np.int64)
            blank = chunk.isna().all(axis=1).to_numpy()
            if blank.any():
                chunk = chunk.loc[~blank]
                line_no = line_no[~blank]
            if len(chunk) == 0:
                continue
            chunk = chunk.reset_index(drop=True)
            _check_chunk(chunk, line_no, spath, path)
            if "Location" in chunk:
                loc_raw = chunk["Location"].astype("string")
                canon = {v: normalize_location(v) for v in loc_raw.dropna().unique()}
                loc = loc_raw.map(canon)      # normalize each distinct spelling once
                locations_seen.update(loc.dropna().unique().tolist())
                if want_loc is not None:
                    keep = (loc == want_loc).fillna(False).to_numpy(dtype=bool)
                    chunk, line_no, loc = chunk.loc[keep], line_no[keep], loc[keep]
                chunk = chunk.assign(Location=loc.fillna("").astype(str).to_numpy())
            else:
                chunk = chunk.assign(Location=want_loc or "")
            parts.append(chunk[list(STANDARD_COLUMNS) + ["Location"]])
            lines.append(line_no)
    except pd.errors.ParserError as exc:
        raise _parse_error(exc, spath, fmt.n_columns, fmt.header) from None
    except (EOFError, OSError, gzip.BadGzipFile) as exc:
        raise DataError(f"cannot read compressed data ({exc})", path=spath) from None
    except pd.errors.EmptyDataError:
        raise DataError("empty file", path=spath) from None

    if n_rows_total == 0 or not parts and not locations_seen:
        raise DataError("empty file: no data rows", path=spath, line=first_row_line)
    df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(
        columns=list(STANDARD_COLUMNS) + ["Location"])
    if len(df) == 0:
        if want_loc is not None and "Location" in names:
            found = ", ".join(sorted(locations_seen)) or "none"
            usable = usable_locations()
            known = "" if want_loc in usable else f" (known: {', '.join(usable)})"
            raise DataError(f"unknown location {location!r}: no rows with Location == "
                            f"{want_loc!r}{known}; the file holds: {found}", path=spath,
                            column="Location")
        raise DataError("empty file: no data rows", path=spath, line=first_row_line)
    for c in INT_COLUMNS:
        df[c] = df[c].astype(np.int64)
    for c in STANDARD_COLUMNS:
        if c not in INT_COLUMNS:
            df[c] = df[c].astype(np.float64)
    df.index = pd.Index(np.concatenate(lines) if lines else np.zeros(0, np.int64), name="line")
    df.attrs["source"] = spath
    df.attrs["format"] = fmt.kind
    return df


def _header_line(path: Path) -> int:
    fh, _ = _open_text(path)
    with fh:
        for lineno, raw in enumerate(fh, start=1):
            if raw.strip():
                return lineno
    return 0


def _first_bad(first: tuple[int, str, str] | None, mask: np.ndarray, col: str,
               msg) -> tuple[int, str, str] | None:
    """The earliest (row, column, message) of the problems found so far and ``mask``."""
    if not mask.any():
        return first
    i = int(np.argmax(mask))
    if first is None or i < first[0]:
        return (i, col, msg(i))
    return first


def _check_chunk(chunk: pd.DataFrame, line_no: np.ndarray, spath: str, path: Path) -> None:
    """Locate non-numeric, non-finite, out-of-range and missing fields in one chunk (numbers
    converted in place); the earliest problem in file order is raised."""
    first_bad: tuple[int, str, str] | None = None  # (row, column, message)
    for c in STANDARD_COLUMNS:
        s = chunk[c]
        if not pd.api.types.is_numeric_dtype(s):
            txt = s.astype("string").str.strip().str.replace(",", "", regex=False)
            num = pd.to_numeric(txt, errors="coerce")
            bad = (num.isna() & txt.notna() & (txt != "")).to_numpy()
            first_bad = _first_bad(first_bad, bad, c, lambda i, s=s: f"not a number: {s.iloc[i]!r}")
            chunk[c] = num
        v = chunk[c].to_numpy(dtype=float)
        first_bad = _first_bad(first_bad, np.isinf(v), c,
                               lambda i, v=v: f"non-finite value {float(v[i])!r}")
    for c in INT_COLUMNS:
        v = chunk[c].to_numpy(dtype=float)
        fin = np.isfinite(v)
        first_bad = _first_bad(first_bad, fin & (v != np.round(v)), c,
                               lambda i, c=c: f"not an integer: {chunk[c].iloc[i]!r}")
        first_bad = _first_bad(first_bad, fin & (np.abs(v) > _INT64_MAX), c,
                               lambda i, v=v: f"{v[i]:g} is beyond the 64-bit integer range")
        if c in INT_RANGES:
            lo, hi = INT_RANGES[c]
            first_bad = _first_bad(first_bad, fin & ((v < lo) | (v > hi)), c,
                                   lambda i, v=v, lo=lo, hi=hi:
                                   f"{v[i]:.15g} out of the plausible range {lo}..{hi}")
    if first_bad is not None:
        i, c, msg = first_bad
        raise DataError(msg, path=spath, line=int(line_no[i]), column=c)
    miss = chunk[list(STANDARD_COLUMNS)].isna().to_numpy()
    if miss.any():
        _raise_missing(chunk, miss, line_no, spath, path)


def _raise_missing(chunk: pd.DataFrame, miss: np.ndarray, line_no: np.ndarray, spath: str,
                   path: Path) -> None:
    """Missing fields: a short row, a truncated last line, an empty field or a 'nan'."""
    rows = np.flatnonzero(miss.any(axis=1))
    i = int(rows[0])
    j = int(np.flatnonzero(miss[i])[0])
    col = STANDARD_COLUMNS[j]
    line = int(line_no[i])
    n_expected = len(chunk.columns)
    text = _line_text(path, line)
    delimiter = "," if "," in text else "whitespace"
    tokens = _split(text, delimiter)
    n_found = len(tokens)
    if n_found < n_expected:
        col = list(chunk.columns)[n_found]
        if line == _count_lines(path):
            msg = (f"truncated last line: only {n_found} of {n_expected} fields, "
                   f"{col} onwards missing")
        else:
            msg = f"wrong column count: expected {n_expected} fields, found {n_found}"
    else:
        tok = tokens[list(chunk.columns).index(col)].strip().strip('"')
        msg = f"non-finite value {tok!r}" if tok else "empty field"
    raise DataError(msg, path=spath, line=line, column=col)

