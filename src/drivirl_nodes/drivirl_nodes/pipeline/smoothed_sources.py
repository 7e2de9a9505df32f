"""Sources with a chosen state filter: the replay's loaders (``pipeline.sources``) for the
centred filter, the same files through the causal filter (``core.smoothing``) otherwise."""
from __future__ import annotations

from pathlib import Path

from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.smoothing import Smoothing
from drivirl_nodes.pipeline import sources


def parse_smoothing(value: str) -> Smoothing:
    """The filter named by a parameter / option; ConfigError (one line) otherwise."""
    try:
        return Smoothing(str(value))
    except ValueError:
        raise ConfigError(f"smoothing must be one of {[m.value for m in Smoothing]}, "
                          f"not {value!r}", field="smoothing") from None


def load(path: str | Path | None, location: str | None = None, seed: int = 0,
         smoothing: str = "centred") -> sources.Source:
    """A Source (tracks, road, label, synthetic) whose states come from ``smoothing``."""
    kind = parse_smoothing(smoothing)
    if kind is Smoothing.CENTRED:
        return sources.load_source(path, location, seed=seed)
    from drivirl_nodes.core.commonroad import read_commonroad
    from drivirl_nodes.core.ngsim import normalize_location
    from drivirl_nodes.core.road import load_road
    from drivirl_nodes.core.tracks import guess_location, load_tracks
    synthetic = path is None or str(path) == ""
    if synthetic:
        from drivirl_nodes.core import synthetic as syn
        p = syn.default_source(seed=seed)
        tracks = load_tracks(p, location="us-101", smooth=kind.value)
        tracks.synthetic = True
        return sources.Source(tracks, load_road("us-101"),
                              f"{syn.SYNTHETIC_LABEL}, seed {seed}, causal smoothing", True)
    p = Path(path).expanduser()
    if p.is_dir() or not p.exists():
        base = sources.load_source(p, location, seed=seed)       # its errors and dir lookup
        p = Path(str(base.tracks.source).split(";")[0])
    if p.suffix.lower() == ".xml":
        tracks, road = read_commonroad(p, smooth=kind.value)
        return sources.Source(tracks, road, f"CommonRoad {p.name}, causal smoothing", False)
    loc = normalize_location(location) if location else guess_location(p)
    tracks = load_tracks(p, location=loc, smooth=kind.value)
    name = loc or tracks.location
    return sources.Source(tracks, load_road(name), f"NGSIM {name} {p.name}, causal smoothing",
                          False)
