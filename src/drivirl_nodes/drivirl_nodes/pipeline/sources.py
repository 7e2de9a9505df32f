"""The source registry: one ``SourceKind`` per traffic-data format, and the one resolver every
command (replay, train, report, protocol, closedloop, online) takes ``--data``/``--source`` through.

A kind says which paths are its own (suffixes, or a ``claims`` test for directories such as bags),
how to read one into (TrackSet, Road), which ``TrackSet.location`` values its tracks carry (a
regular expression: the only place a location name is interpreted), how reports group its
locations, whether its drivers have few scenes, and which of its files a data directory holds
(``--source NAME`` with ``--data DIR``). Adding a format is one module that calls
:func:`register_source_kind`; the built-in ones (NGSIM 18/25-column, CommonRoad XML, synthetic,
bag) are registered at the end of this module.
"""
from __future__ import annotations

import functools
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivirl_nodes.core import synthetic
from drivirl_nodes.core.commonroad import LOCATION_PREFIX, read_commonroad
from drivirl_nodes.core.errors import ConfigError, DataError
from drivirl_nodes.core.ngsim import KNOWN_LOCATIONS, guess_location, normalize_location
from drivirl_nodes.core.road import Road, load_road
from drivirl_nodes.core.smoothing import Smoothing
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.core.types import TrackSet
from drivirl_nodes.pipeline.bag_source import is_bag, load_bag
from drivirl_nodes.pipeline.datasets import COMMONROAD_ARCHIVE, commonroad_files, data_dir, i80_file

Reader = Callable[[Path | None, "str | None", Smoothing, int], tuple[TrackSet, Road]]
"""(path or None, location or None, state filter, seed) -> (tracks, road); DataError on bad
input."""


@dataclass(frozen=True)
class SourceKind:
    """One data format: how its files are recognised and read, and what its tracks are."""

    name: str                                   # registry key, e.g. 'ngsim', 'commonroad'
    label: str                                  # human-readable, first word of a Source label
    read: Reader
    suffixes: tuple[str, ...] = ()              # lower-case file-name endings it reads
    claims: Callable[[Path], bool] | None = None   # paths the suffixes do not tell (directories)
    location_pattern: str = ""                  # regex its TrackSet.location values fullmatch
    group_by_location: bool = True              # report group: the location, else the kind name
    short_scenes: bool = False                  # few scenes per driver (protocol: short minimum)
    data_name: str = ""                         # ``--source NAME`` picks its files in ``--data``
    data_files: Callable[[Path], list[Path]] | None = None   # those files in a data directory
    keeps_states: bool = False                  # states come recorded (bags): no state filter
    location_in_label: bool = True              # 'NGSIM i-80 <file>' rather than '<kind> <file>'

    def owns_location(self, location: str) -> bool:
        return bool(self.location_pattern) and re.fullmatch(self.location_pattern,
                                                            str(location)) is not None

    def owns_path(self, path: Path) -> bool:
        if self.claims is not None and self.claims(path):
            return True
        name = path.name.lower()
        return path.is_file() and any(name.endswith(s) for s in self.suffixes)


@dataclass(frozen=True)
class SourceSpec:
    """What a Source was loaded from, enough to load it again (on a Dask worker, say)."""

    path: str                                   # '' = the synthetic default
    location: str | None = None
    smoothing: Smoothing = Smoothing.CENTRED
    seed: int = 0


@dataclass(frozen=True)
class Source:
    """Tracks and road of one source, with the kind they came from and how to reload them."""

    tracks: TrackSet
    road: Road
    label: str                                  # human-readable origin, says "synthetic" for it
    synthetic: bool
    kind: SourceKind
    spec: SourceSpec

    @property
    def pair(self) -> tuple[TrackSet, Road]:
        """(tracks, road), the protocol's form of a source."""
        return self.tracks, self.road

    @property
    def group(self) -> str:
        return source_group(self.tracks.location)


_KINDS: dict[str, SourceKind] = {}


def register_source_kind(kind: SourceKind, *, replace: bool = False) -> SourceKind:
    """Add a format to the registry (from any module); a second kind of the same name is a
    ConfigError unless ``replace``. Returns the kind."""
    if kind.name in _KINDS and not replace:
        raise ConfigError(f"source kind {kind.name!r} is registered already", field="source")
    if kind.data_name == ALL:
        raise ConfigError(f"data name {ALL!r} is reserved", field="source")
    _KINDS[kind.name] = kind
    return kind


def unregister_source_kind(name: str) -> None:
    """Remove a kind (tests that register a toy format clean up with it)."""
    _KINDS.pop(name, None)


def source_kinds() -> tuple[SourceKind, ...]:
    """Every registered kind, in registration order."""
    return tuple(_KINDS.values())


def source_kind(name: str) -> SourceKind:
    try:
        return _KINDS[name]
    except KeyError:
        raise ConfigError(f"unknown source kind {name!r} (known: {', '.join(_KINDS)})",
                          field="source") from None


def kind_of_location(location: str) -> SourceKind | None:
    """The kind whose tracks carry ``location`` (its location rule), else None."""
    return next((k for k in _KINDS.values() if k.owns_location(location)), None)


def source_group(location: str) -> str:
    """How tables and reports group a location: NGSIM by location ('i-80'), CommonRoad's
    scenarios together ('commonroad'); a location no kind owns is its own group."""
    kind = kind_of_location(location)
    return str(location) if kind is None or kind.group_by_location else kind.name


def group_label(group: str) -> str:
    """A group's title in reports: the kind's label, with the location when grouped by it."""
    kind = _KINDS.get(group) or kind_of_location(group)
    if kind is None:
        return group
    return f"{kind.label} {group}" if kind.group_by_location else kind.label


def short_scenes(tracks: TrackSet) -> bool:
    """True when the tracks' kind has few scenes per driver (CommonRoad snippets)."""
    kind = kind_of_location(tracks.location)
    return kind is not None and kind.short_scenes


def data_names() -> tuple[str, ...]:
    """The ``--source`` names that pick files from ``--data`` (plus 'all')."""
    return (*(k.data_name for k in _KINDS.values() if k.data_name), ALL)


ALL = "all"


# ---- resolving paths ------------------------------------------------------------------------
def _check_readable(p: Path) -> None:
    """An unreadable path (permissions, a directory where a file is expected, I/O error) is a
    one-line DataError, whatever the format."""
    try:
        with open(p, "rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise DataError(f"cannot read file ({exc.strerror or exc})", path=str(p)) from None


def kind_for_path(p: Path) -> SourceKind:
    """The kind that reads ``p`` (a claiming kind first, then the longest matching suffix)."""
    claimed = [k for k in _KINDS.values() if k.claims is not None and k.claims(p)]
    if claimed:
        return claimed[0]
    name = p.name.lower()
    best = max(((len(s), k) for k in _KINDS.values() for s in k.suffixes if name.endswith(s)),
               key=lambda t: t[0], default=None)
    if best is None:
        known = ", ".join(sorted({s for k in _KINDS.values() for s in k.suffixes}))
        raise DataError(f"unknown source format (known endings: {known})", path=str(p))
    return best[1]


def _directory_file(p: Path) -> Path:
    """A data directory given as a path: the first file a kind finds in it (the I-80 file)."""
    for k in _KINDS.values():
        if k.data_files is not None:
            files = [f for f in k.data_files(p) if f.exists()]
            if files:
                return files[0]
    raise DataError("directory holds no known trajectory file", path=str(p))


def load_source(path: str | Path | None = None, location: str | None = None, *,
                seed: int = 0, smoothing: Smoothing | str = Smoothing.CENTRED) -> Source:
    """The Source of a path: a file of any registered format, a directory a kind claims (a bag),
    a data directory (its I-80 file) or nothing (the embedded synthetic default)."""
    sm = parse_smoothing(smoothing)
    if path is None or str(path) == "":
        kind = source_kind("synthetic")
        tracks, road = kind.read(None, None, sm, seed)
        label = f"{synthetic.SYNTHETIC_LABEL}, seed {seed}" + _filter_note(kind, sm)
        return Source(tracks, road, label, True, kind, SourceSpec("", None, sm, seed))
    p = Path(path).expanduser()
    if not p.exists():
        raise DataError("file not found", path=str(p))
    if p.is_dir() and not any(k.claims is not None and k.claims(p) for k in _KINDS.values()):
        p = _directory_file(p)
    if p.is_file():
        _check_readable(p)
    kind = kind_for_path(p)
    tracks, road = kind.read(p, location, sm, seed)
    where = f"{tracks.location} " if kind.location_in_label else ""
    label = f"{kind.label} {where}{p.name}" + _filter_note(kind, sm)
    return Source(tracks, road, label, bool(tracks.synthetic), kind,
                  SourceSpec(str(p), location, sm, seed))


def _filter_note(kind: SourceKind, sm: Smoothing) -> str:
    return ", causal smoothing" if sm is Smoothing.CAUSAL and not kind.keeps_states else ""


@functools.lru_cache(maxsize=64)
def load_spec(spec: SourceSpec) -> Source:
    """``load_source`` of a spec, cached per process (workers load a file once)."""
    return load_source(spec.path or None, spec.location, seed=spec.seed, smoothing=spec.smoothing)


def parse_smoothing(value: Smoothing | str) -> Smoothing:
    """The filter named by a parameter / option; ConfigError (one line) otherwise."""
    try:
        return Smoothing(str(value))
    except ValueError:
        raise ConfigError(f"smoothing must be one of {[m.value for m in Smoothing]}, "
                          f"not {value!r}", field="smoothing") from None


def data_sources(data: str | Path, which: str = ALL, smoothing: Smoothing | str =
                 Smoothing.CENTRED) -> list[Source]:
    """The files of a data directory that ``which`` names (a kind's data name, or 'all')."""
    root = data_dir(data)
    if root is None:
        raise DataError("data directory not found", path=str(data))
    if which not in data_names():
        raise ConfigError(f"unknown data selection {which!r} (known: {', '.join(data_names())})",
                          field="source")
    out = []
    looked = []                       # the data names looked for ('all': every kind's)
    for k in _KINDS.values():
        if k.data_files is not None and which in (ALL, k.data_name):
            looked.append(k.data_name)
            out += [load_source(f, None, smoothing=smoothing) for f in k.data_files(root)
                    if f.exists()]
    if not out:
        raise DataError(f"no {' or '.join(looked) or which} data in the directory",
                        path=str(root))
    return out


def resolve_sources(items: Sequence[str], data: str | Path | None = None,
                    location: str | None = None,
                    smoothing: Smoothing | str = Smoothing.CENTRED) -> list[Source]:
    """The sources of a ``--source`` list: data names (from ``data``) and paths of any
    registered format, files and directories alike; the same recording given twice is used
    once, two that overlap otherwise are refused (their drivers would count twice)."""
    out: list[Source] = []
    for item in items:
        if item in data_names():
            if data is None:
                raise ConfigError(f"--source {item} needs --data", field="data")
            out += data_sources(data, item, smoothing)
            continue
        p = Path(item).expanduser()
        if not p.exists():
            raise DataError("source not found", path=str(p))
        out.append(load_source(p, location, smoothing=smoothing))
    return distinct(out)


def distinct(sources: Sequence[Source]) -> list[Source]:
    """``sources`` without repeats of one recording (same location, time base and frames);
    DataError when two share a location and time base and their frames partly overlap."""
    seen: list[tuple[tuple, Source]] = []
    out = []
    for s in sources:
        t = s.tracks
        key = (t.location, round(t.t0_s * 1000), int(t.frame.min()) if len(t) else 0,
               int(t.frame.max()) if len(t) else -1, len(t))
        dup = False
        for k2, s2 in seen:
            if key[:2] != k2[:2] or key[3] < k2[2] or k2[3] < key[2]:
                continue
            if key == k2:
                dup = True
                break
            raise DataError(f"overlaps {s2.label}: the same source ({key[0]}) in frames "
                            f"{max(key[2], k2[2])}-{min(key[3], k2[3])}; give each recording "
                            "once", path=s.spec.path or None)
        if not dup:
            seen.append((key, s))
            out.append(s)
    return out


def select(tracks: TrackSet, *, start_offset_s: float = 0.0, duration_s: float = 0.0,
           vehicle_ids: list[int] | None = None) -> TrackSet:
    """A time window (relative to the first frame) and/or a vehicle subset of a TrackSet.

    DataError when nothing is left (empty window / unknown vehicles).
    """
    keep = np.ones(len(tracks), dtype=bool)
    f0 = int(tracks.frame.min()) if len(tracks) else 0
    lo = f0 + int(round(start_offset_s / tracks.dt_s))
    keep &= tracks.frame >= lo
    if duration_s and duration_s > 0:
        keep &= tracks.frame < lo + int(round(duration_s / tracks.dt_s))
    if vehicle_ids:
        keep &= np.isin(tracks.vehicle_id, np.asarray(vehicle_ids, dtype=np.int64))
    if not keep.any():
        what = f"window start {start_offset_s} s, duration {duration_s or 'all'} s"
        if vehicle_ids:
            what += f", vehicles {list(vehicle_ids)[:5]}"
        raise DataError(f"empty selection ({what}): no rows left", path=tracks.source or None)
    fields = {k: (v[keep] if isinstance(v, np.ndarray) and v.shape[:1] == (len(tracks),) else v)
              for k, v in vars(tracks).items()}
    return TrackSet(**fields)


# ---- the built-in kinds -------------------------------------------------------------------
def _read_ngsim(p: Path | None, location: str | None, sm: Smoothing, seed: int
                ) -> tuple[TrackSet, Road]:
    loc = normalize_location(location) if location else guess_location(p)
    tracks = load_tracks(p, location=loc, **({} if sm is Smoothing.CENTRED else
                                              {"smooth": sm.value}))
    return tracks, load_road(loc or tracks.location)


def _read_commonroad(p: Path | None, location: str | None, sm: Smoothing, seed: int
                     ) -> tuple[TrackSet, Road]:
    if sm is Smoothing.CENTRED:
        return read_commonroad(p)
    return read_commonroad(p, smooth=sm.value)


def _read_synthetic(p: Path | None, location: str | None, sm: Smoothing, seed: int
                    ) -> tuple[TrackSet, Road]:
    f = synthetic.default_source(seed=seed)
    tracks = load_tracks(f, location="us-101", **({} if sm is Smoothing.CENTRED else
                                                   {"smooth": sm.value}))
    tracks.synthetic = True
    return tracks, load_road("us-101")


def _commonroad_files(root: Path) -> list[Path]:
    return commonroad_files(root) if (root / COMMONROAD_ARCHIVE).exists() else []


def _read_bag(p: Path | None, location: str | None, sm: Smoothing, seed: int
              ) -> tuple[TrackSet, Road]:
    return load_bag(p, location).source


NGSIM = register_source_kind(SourceKind(
    "ngsim", "NGSIM", _read_ngsim, suffixes=(".txt", ".csv", ".txt.gz", ".csv.gz"),
    location_pattern="|".join(re.escape(n) for n in KNOWN_LOCATIONS),
    data_name="i80", data_files=lambda root: [i80_file(root)]))
COMMONROAD = register_source_kind(SourceKind(
    "commonroad", "CommonRoad", _read_commonroad, suffixes=(".xml",),
    location_pattern=re.escape(LOCATION_PREFIX) + ".+", group_by_location=False,
    short_scenes=True, data_name="commonroad", data_files=_commonroad_files,
    location_in_label=False))
SYNTHETIC = register_source_kind(SourceKind("synthetic", "synthetic", _read_synthetic))
BAG = register_source_kind(SourceKind(
    "bag", "bag", _read_bag, suffixes=(".mcap",), claims=is_bag, keeps_states=True,
    location_in_label=False))
