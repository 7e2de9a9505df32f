"""One entry point for every traffic source the replay, the trainer and the CLI accept.

``load_source(path)`` takes an NGSIM trajectory file (18- or 25-column, .txt/.csv, optionally
.gz), a CommonRoad scenario XML, a data directory (``$DRIVIRL_DATA``-style: the I-80 file is
used) or nothing (the embedded synthetic default) and returns cleaned tracks and their road.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.core.road import Road, load_road
from drivirl_nodes.core.types import TrackSet


@dataclass
class Source:
    tracks: TrackSet
    road: Road
    label: str          # human-readable origin, says "synthetic" for the default
    synthetic: bool


def _check_readable(p: Path) -> None:
    """An unreadable path (permissions, a directory where a file is expected, I/O error) is a
    one-line DataError, whatever the format."""
    try:
        with open(p, "rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise DataError(f"cannot read file ({exc.strerror or exc})", path=str(p)) from None


def load_source(path: str | Path | None = None, location: str | None = None, *,
                seed: int = 0, synthetic_duration_s: float = 180.0) -> Source:
    """Tracks + road for a source path (see module doc). DataError on bad input."""
    if path is None or str(path) == "":
        from drivirl_nodes.core import synthetic
        p = synthetic.default_source(seed=seed, duration_s=synthetic_duration_s)
        from drivirl_nodes.core.tracks import load_tracks
        tracks = load_tracks(p, location="us-101")
        tracks.synthetic = True
        return Source(tracks, load_road("us-101"), f"{synthetic.SYNTHETIC_LABEL}, seed {seed}", True)
    p = Path(path).expanduser()
    if p.is_dir():
        from drivirl_nodes.pipeline.datasets import i80_file
        if not i80_file(p).exists():
            raise DataError("directory holds no known trajectory file", path=str(p))
        p = i80_file(p)
    if not p.exists():
        raise DataError("file not found", path=str(p))
    _check_readable(p)
    if p.suffix.lower() == ".xml":
        from drivirl_nodes.core.commonroad import read_commonroad
        tracks, road = read_commonroad(p)
        return Source(tracks, road, f"CommonRoad {p.name}", False)
    from drivirl_nodes.core.ngsim import normalize_location
    from drivirl_nodes.core.tracks import guess_location, load_tracks
    loc = normalize_location(location) if location else guess_location(p)
    tracks = load_tracks(p, location=loc)
    road_name = loc or tracks.location
    return Source(tracks, load_road(road_name), f"NGSIM {road_name} {p.name}", False)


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
