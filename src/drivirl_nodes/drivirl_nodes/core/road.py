"""Road descriptions: straight lane bands in the road frame (x along travel, y to the left).

A road is data, not code: ``config/roads/<name>.yaml`` (US-101, I-80) or a description derived
from CommonRoad lanelets. All functions are vectorized over positions.

YAML schema::

    name: us-101
    length_m: 640.0
    lanes:                      # one entry per lane band
      - {id: 1, y_centre_m: -1.8288, width_m: 3.6576, x_start_m: 0.0, x_end_m: 640.0, kind: main}
      ...                       # kind: main | hov | auxiliary | on_ramp | off_ramp

The kind travels in ``RoadDescription.kind`` (a string per band), so a bag carries it too.
MOBIL's per-kind rules (``core.forecasting.mobil_targets``): HOV only for drivers already in
it, on-ramps only to leave them, auxiliary lanes discouraged, off-ramps never.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from drivirl_nodes.paths import ROADS_DIR

from .errors import ConfigError

DRIVABLE_KINDS = ("main", "hov", "auxiliary")
LANE_KINDS = ("main", "hov", "auxiliary", "on_ramp", "off_ramp")


@dataclass(frozen=True)
class Lane:
    """One straight lane band. y grows to the left (REP-103)."""

    lane_id: int
    y_centre_m: float
    width_m: float
    x_start_m: float
    x_end_m: float
    kind: str = "main"


@dataclass(frozen=True)
class Road:
    """A set of straight lane bands; lane ids follow the dataset (NGSIM Lane_ID)."""

    name: str
    length_m: float
    lanes: tuple[Lane, ...]

    # ---- arrays over lanes (L,) -------------------------------------------------------------
    @property
    def centres(self) -> np.ndarray:
        return np.array([ln.y_centre_m for ln in self.lanes], dtype=float)

    @property
    def widths(self) -> np.ndarray:
        return np.array([ln.width_m for ln in self.lanes], dtype=float)

    @property
    def x_starts(self) -> np.ndarray:
        return np.array([ln.x_start_m for ln in self.lanes], dtype=float)

    @property
    def x_ends(self) -> np.ndarray:
        return np.array([ln.x_end_m for ln in self.lanes], dtype=float)

    @property
    def lane_ids(self) -> np.ndarray:
        return np.array([ln.lane_id for ln in self.lanes], dtype=int)

    @property
    def kinds(self) -> np.ndarray:
        """(L,) str: the lane kinds (``LANE_KINDS``)."""
        return np.array([ln.kind for ln in self.lanes], dtype=object)

    @property
    def drivable(self) -> np.ndarray:
        """(L,) bool: lanes a planner may target (main, HOV and auxiliary, not ramps)."""
        return np.array([ln.kind in DRIVABLE_KINDS for ln in self.lanes])

    # ---- queries, vectorized over any shape of x, y ----------------------------------------
    def _inside(self, x: np.ndarray, y: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """(..., L) bool: position inside each lane band (x range and |dy| <= w/2 + margin)."""
        x = np.asarray(x, dtype=float)[..., None]
        y = np.asarray(y, dtype=float)[..., None]
        in_x = (x >= self.x_starts) & (x <= self.x_ends)
        return in_x & (np.abs(y - self.centres) <= self.widths / 2 + margin_m)

    def lane_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Index into ``lanes`` of the nearest lane whose x range holds x, or -1 (no lane at x)."""
        x = np.asarray(x, dtype=float)[..., None]
        y = np.asarray(y, dtype=float)[..., None]
        in_x = (x >= self.x_starts) & (x <= self.x_ends)
        dist = np.where(in_x, np.abs(y - self.centres), np.inf)
        idx = np.argmin(dist, axis=-1)
        return np.where(np.isfinite(np.min(dist, axis=-1)), idx, -1)

    def on_road(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where the point (centre of a vehicle) lies inside any lane band, ramps included."""
        return self._inside(x, y).any(axis=-1)

    def adjacent_centres(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) centre y of the drivable lanes next to the nearest drivable lane at (x, y).

        NaN where there is none. Left is +y (REP-103). The sampler's rule: ``lane_neighbours``
        among the drivable lanes (MOBIL uses all kinds, with its per-kind rules).
        """
        _, left, right = self.lane_neighbours(x, y, among=self.drivable)
        c = self.centres
        return (np.where(left >= 0, c[np.clip(left, 0, None)], np.nan),
                np.where(right >= 0, c[np.clip(right, 0, None)], np.nan))

    def lane_neighbours(self, x: np.ndarray, y: np.ndarray, among: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(own, left, right) lane indices at (x, y), -1 where none; the one adjacency rule.

        Only lanes in ``among`` ((L,) bool, default all kinds) whose x range holds x count. own
        is the nearest of them; a neighbour is one whose centre is one own-lane width (within
        25 %) to the left (+y) or right.
        """
        x = np.asarray(x, dtype=float)[..., None]
        y = np.asarray(y, dtype=float)[..., None]
        c, w = self.centres, self.widths
        ok = (x >= self.x_starts) & (x <= self.x_ends)
        if among is not None:
            ok = ok & np.asarray(among, bool)
        d_own = np.where(ok, np.abs(y - c), np.inf)
        own = np.where(np.isfinite(d_own.min(axis=-1)), np.argmin(d_own, axis=-1), -1)
        oi = np.clip(own, 0, None)
        d = c - c[oi][..., None]
        w_own = w[oi][..., None]
        out = []
        for sign in (1.0, -1.0):
            off = np.abs(d - sign * w_own)
            hit = ok & (off <= 0.25 * w_own) & (own >= 0)[..., None]
            out.append(np.where(hit.any(axis=-1), np.argmin(np.where(hit, off, np.inf), axis=-1),
                                -1))
        return own, out[0], out[1]


def road_from_dict(data: dict, source: str = "<dict>") -> Road:
    """Build a Road from the YAML schema above; ConfigError names the source and field."""
    try:
        lanes = []
        for i, ln in enumerate(data["lanes"]):
            kind = ln.get("kind", "main")
            if kind not in LANE_KINDS:
                raise ConfigError(f"unknown lane kind {kind!r}", path=source, field=f"lanes[{i}].kind")
            lanes.append(Lane(int(ln["id"]), float(ln["y_centre_m"]), float(ln["width_m"]),
                              float(ln["x_start_m"]), float(ln["x_end_m"]), kind))
        return Road(str(data["name"]), float(data["length_m"]), tuple(lanes))
    except KeyError as exc:
        raise ConfigError("missing field", path=source, field=str(exc.args[0])) from None


def load_road(name_or_path: str | Path) -> Road:
    """Load a road by location name (``us-101``, ``i-80``) or a YAML path."""
    p = Path(name_or_path)
    if not p.suffix:
        p = ROADS_DIR / f"{str(name_or_path).lower()}.yaml"
    if not p.exists():
        known = sorted(q.stem for q in ROADS_DIR.glob("*.yaml"))
        raise ConfigError(f"unknown location {name_or_path!r} (known: {', '.join(known)})",
                          path=str(p))
    with open(p) as fh:
        return road_from_dict(yaml.safe_load(fh), source=str(p))
