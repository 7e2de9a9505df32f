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

from .errors import ConfigError

from drivirl_nodes.paths import ROADS_DIR  # noqa: E402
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

        NaN where there is none. Left is +y (REP-103). A neighbour lane counts when its centre
        is one own-lane width (within 25 %) away and its x range holds x. The one place this rule
        lives: the sampler, MOBIL, the forecaster and the synthetic traffic all call it.
        """
        x = np.asarray(x, dtype=float)[..., None]
        y = np.asarray(y, dtype=float)[..., None]
        c, w = self.centres, self.widths
        ok = (x >= self.x_starts) & (x <= self.x_ends) & self.drivable
        d_own = np.where(ok, np.abs(y - c), np.inf)
        own = np.argmin(d_own, axis=-1)[..., None]
        has = np.isfinite(d_own.min(axis=-1))
        own_c = np.take_along_axis(np.broadcast_to(c, ok.shape), own, axis=-1)
        own_w = np.take_along_axis(np.broadcast_to(w, ok.shape), own, axis=-1)
        d = c - own_c
        left_ok = ok & (np.abs(d - own_w) <= 0.25 * own_w)
        right_ok = ok & (np.abs(d + own_w) <= 0.25 * own_w)
        left = np.where(left_ok, c, -np.inf).max(axis=-1)
        right = np.where(right_ok, c, np.inf).min(axis=-1)
        return (np.where(has & np.isfinite(left), left, np.nan),
                np.where(has & np.isfinite(right), right, np.nan))


    def lane_neighbours(self, x: np.ndarray, y: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(own, left, right) lane indices at (x, y), -1 where none, over lanes of every kind.

        own is the nearest lane whose x range holds x (``lane_index``); a neighbour is a lane
        whose x range holds x and whose centre is one own-lane width (within 25 %) to the left
        (+y) or right. MOBIL applies its per-kind rules on top (a vehicle on an on-ramp sees
        the lane next to it, not the one beyond).
        """
        own = self.lane_index(x, y)
        x = np.asarray(x, dtype=float)[..., None]
        c, w = self.centres, self.widths
        in_x = (x >= self.x_starts) & (x <= self.x_ends)
        oi = np.clip(own, 0, None)
        d = c - c[oi][..., None]
        tol = 0.25 * w[oi][..., None]
        out = []
        for sign in (1.0, -1.0):
            ok = in_x & (np.abs(d - sign * w[oi][..., None]) <= tol) & (own >= 0)[..., None]
            dist = np.where(ok, np.abs(d - sign * w[oi][..., None]), np.inf)
            out.append(np.where(ok.any(axis=-1), np.argmin(dist, axis=-1), -1))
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
