"""Road descriptions: straight lane bands in the road frame (x along travel, y to the left).

A road is data, not code: ``config/roads/<name>.yaml`` (US-101, I-80) or a description derived
from CommonRoad lanelets. The queries are vectorized over positions (``adjacent_centres``:
one point, the sampler's per-scene lookup).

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

import functools
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import yaml

from drivirl_nodes.paths import ROADS_DIR

from .errors import ConfigError
from .lane_kernels import lane_neighbours_all, lane_of_point
from .types import LANE_WIDTH_M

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

    def __getstate__(self) -> dict:
        """The fields only: the cached arrays are rebuilt (read-only) where the road is
        unpickled. Pickled, they arrived writable, a different array type to numba, so every
        Dask worker compiled a second specialization of each kernel (about 20 s each)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    # ---- arrays over lanes (L,), built once per road (read-only: shared by every caller) ----
    def _lane_array(self, name: str, dtype=float) -> np.ndarray:
        a = np.array([getattr(ln, name) for ln in self.lanes], dtype=dtype)
        a.flags.writeable = False
        return a

    @functools.cached_property
    def centres(self) -> np.ndarray:
        return self._lane_array("y_centre_m")

    @functools.cached_property
    def widths(self) -> np.ndarray:
        return self._lane_array("width_m")

    @functools.cached_property
    def x_starts(self) -> np.ndarray:
        return self._lane_array("x_start_m")

    @functools.cached_property
    def x_ends(self) -> np.ndarray:
        return self._lane_array("x_end_m")

    @functools.cached_property
    def lane_ids(self) -> np.ndarray:
        return self._lane_array("lane_id", int)

    @functools.cached_property
    def kinds(self) -> np.ndarray:
        """(L,) str: the lane kinds (``LANE_KINDS``)."""
        return self._lane_array("kind", object)

    @functools.cached_property
    def drivable(self) -> np.ndarray:
        """(L,) bool: lanes a planner may target (main, HOV and auxiliary, not ramps)."""
        a = np.array([ln.kind in DRIVABLE_KINDS for ln in self.lanes], dtype=bool)
        a.flags.writeable = False
        return a

    @functools.cached_property
    def lane_table(self) -> np.ndarray:
        """(4, L) float64 rows centre, width, x start, x end: the lanes as the kernels read them
        (``kernel_layout.C, W, X_START, X_END``)."""
        a = np.ascontiguousarray(np.stack([self.centres, self.widths, self.x_starts,
                                           self.x_ends]).reshape(4, -1), dtype=np.float64)
        a.flags.writeable = False
        return a

    @functools.cached_property
    def kernel_shape(self) -> tuple[float, float, float]:
        """(the width [m] used outside every lane: the median lane width, LANE_WIDTH_M without
        lanes; the road's x range [m]) as the rollout kernel reads them."""
        if not self.lanes:
            return LANE_WIDTH_M, -math.inf, math.inf
        return (float(np.median(self.widths)), float(self.x_starts.min()),
                float(self.x_ends.max()))

    @functools.cached_property
    def _centres_or_nan(self) -> tuple[float, ...]:
        """The lane centres [m] as Python floats and a NaN last (index -1: no lane)."""
        return (*self.centres.tolist(), math.nan)

    @functools.cached_property
    def _all_lanes(self) -> np.ndarray:
        a = np.ones(len(self.lanes), dtype=np.bool_)
        a.flags.writeable = False
        return a

    # ---- queries, vectorized over any shape of x, y ----------------------------------------
    def inside(self, x: np.ndarray, y: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """(..., L) bool: position inside each lane band (x range and |dy| <= w/2 + margin)."""
        x = np.asarray(x, dtype=float)[..., None]
        y = np.asarray(y, dtype=float)[..., None]
        in_x = (x >= self.x_starts) & (x <= self.x_ends)
        return in_x & (np.abs(y - self.centres) <= self.widths / 2 + margin_m)

    def lane_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Index into ``lanes`` of the nearest lane whose x range holds x, or -1 (no lane at x);
        of one point (Python or NumPy scalars) by one compiled call, as an np.int64."""
        if type(x) in _SCALARS and type(y) in _SCALARS:
            return np.int64(lane_of_point(float(x), float(y), self.lane_table))
        return self.lane_neighbours(x, y)[0]

    def on_road(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True where the point (centre of a vehicle) lies inside any lane band, ramps included."""
        return self.inside(x, y).any(axis=-1)

    def adjacent_centres(self, x: float, y: float) -> tuple[float, float]:
        """(left, right) centre y [m] of the drivable lanes next to the nearest drivable lane at
        the point (x, y); NaN where there is none. Left is +y (REP-103).

        The sampler's rule: ``lane_neighbours`` among the drivable lanes (MOBIL uses all kinds,
        with its per-kind rules). One point, floats in and out: the sampler asks once per scene,
        and the vectorized form's array wrapping would cost more than the lookup.
        """
        out = np.empty((3, 1), dtype=np.int64)
        lane_neighbours_all(np.array((float(x),)), np.array((float(y),)),
                                    self.lane_table, self.drivable, out)
        _, left, right = out[:, 0].tolist()
        return self._centres_or_nan[left], self._centres_or_nan[right]

    def lane_neighbours(self, x: np.ndarray, y: np.ndarray, among: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(own, left, right) lane indices at (x, y), -1 where none; the one adjacency rule
        (``lane_kernels.nearest_lane``, ``lane_kernels.side_lane``), any shape of x, y.

        Only lanes in ``among`` ((L,) bool, default all kinds) whose x range holds x count. own
        is the nearest of them; a neighbour is one whose centre is one own-lane width (within
        25 %) to the left (+y) or right.
        """
        xb, yb = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        if xb.shape != yb.shape:
            xb, yb = np.broadcast_arrays(xb, yb)
        out = np.empty((3, xb.size), dtype=np.int64)
        among = self._all_lanes if among is None else np.ascontiguousarray(among, np.bool_)
        lane_neighbours_all(np.ravel(xb), np.ravel(yb), self.lane_table, among, out)
        own, left, right = out.reshape((3,) + xb.shape)
        return own, left, right


_SCALARS = (float, int, np.float64)     # what lane_index answers by the one-point call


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
        # deferred: the one list of known locations; the reader is not needed to load a road
        from .ngsim import usable_locations
        raise ConfigError(f"unknown location {name_or_path!r} (known: "
                          f"{', '.join(usable_locations())})", path=str(p))
    with open(p) as fh:
        return road_from_dict(yaml.safe_load(fh), source=str(p))
