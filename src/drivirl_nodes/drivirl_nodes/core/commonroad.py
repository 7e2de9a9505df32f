"""CommonRoad scenario reader: dynamic obstacles -> TrackSet, lanelets -> Road, in the road frame.

The CommonRoad NGSIM US-101 scenarios (2020a XML, read with ``commonroad-io``) live in a rotated
local frame (cars head at about -0.72 rad). The reader derives the road direction from the
lanelets (length-weighted mean direction of their centre lines, i.e. the sum of the lanelet
chords), and maps every position with one rigid motion (rotation + translation, determinant +1)
into the drivirl road frame: x along travel [m] with x = 0 at the upstream end of the mapped
section, y to the left [m] (REP-103) with y = 0 at the left edge of the leftmost lane.

Lanes: successor lanelets of one lane are merged into one chain; chains get lane ids 1..n from
left to right. Some maps are curved (the centre line of a 180 m lanelet can drift by 8 m away
from the chord), which one straight band per lane cannot hold. So each chain becomes a run of
straight ``Lane`` bands with the same lane id, split along x wherever the lane's lateral extent
inside one piece would exceed its width by more than ``band_tol_m``; on a straight map a lane is
one band. Each band covers the y range of the lane polygon over its x range (centre y and width
of that cover). Kinds: ``on_ramp``/``off_ramp`` for strongly turning lanelets with no lateral
neighbour, ``auxiliary`` for lanes right of the ``n_main_lanes`` mainline lanes or covering only
part of the section, else ``main``.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataError
from .road import Lane, Road
from .tracks import tracks_from_arrays
from .types import DT_S, TrackSet

# every scenario's TrackSet.location is this prefix + its scenario id (the source registry's
# location rule for CommonRoad)
LOCATION_PREFIX = "commonroad:"

RAMP_HEADING_RAD = 0.25      # a lanelet turning further than this from the road (and alone) is a ramp
JOIN_TOL_M = 1.0             # successor lanelets join when the centre lines meet within this


@dataclass(frozen=True)
class RoadFrame:
    """Rigid map from the scenario frame to the road frame: p_road = R(-theta) p - offset."""

    theta_rad: float              # road direction in the scenario frame [rad]
    offset_m: tuple[float, float]  # (x, y) subtracted after the rotation [m]

    @property
    def rotation(self) -> np.ndarray:
        """(2, 2) matrix R(-theta) taking scenario vectors to road vectors."""
        c, s = np.cos(self.theta_rad), np.sin(self.theta_rad)
        return np.array([[c, s], [-s, c]])

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) scenario positions [m] -> (..., 2) road positions [m]."""
        return np.asarray(xy, float) @ self.rotation.T - np.asarray(self.offset_m)

    def heading(self, psi_rad: np.ndarray) -> np.ndarray:
        """Scenario orientation [rad] -> road-frame heading [rad], wrapped to (-pi, pi]."""
        a = np.asarray(psi_rad, float) - self.theta_rad
        return np.angle(np.exp(1j * a))


@dataclass
class _Chain:
    """One lane: merged successor lanelets, vertices in the rotated (not yet shifted) frame."""

    lanelet_ids: list[int]
    left: np.ndarray      # (K, 2)
    right: np.ndarray     # (K, 2)
    centre: np.ndarray    # (K, 2)
    owner: np.ndarray     # (K,) index into lanelet_ids of the lanelet each vertex belongs to


# ---- file access -------------------------------------------------------------------------------
def _open(path: Path):
    """Scenario of a CommonRoad XML file; DataError naming the file on any failure."""
    # deferred on purpose: commonroad-io takes ~1 s to import (shapely, its own parsers) and is
    # needed only when a CommonRoad file is read, not by the NGSIM paths that import this module
    from commonroad.common.file_reader import CommonRoadFileReader

    if not path.is_file():
        raise DataError("CommonRoad file not found", path=str(path))
    try:
        scenario, _ = CommonRoadFileReader(str(path)).open()
    except ET.ParseError as exc:
        line = exc.position[0] if getattr(exc, "position", None) else None
        raise DataError(f"bad CommonRoad XML: {exc}", path=str(path), line=line) from None
    except Exception as exc:  # commonroad-io raises many kinds on malformed content
        raise DataError(f"cannot read CommonRoad scenario: {type(exc).__name__}: {exc}",
                        path=str(path)) from None
    return scenario


# ---- road geometry -----------------------------------------------------------------------------
def _road_direction(lanelets: list) -> float:
    """Road direction [rad]: the sum of the lanelet centre-line chords (length-weighted mean).

    Lanelets with a same-direction lateral neighbour are used when there are any, so that a
    strongly curved lone ramp does not tilt the mainline.
    """
    paired = [ll for ll in lanelets
              if (ll.adj_left is not None and ll.adj_left_same_direction)
              or (ll.adj_right is not None and ll.adj_right_same_direction)]
    use = paired or lanelets
    chord = np.sum([ll.center_vertices[-1] - ll.center_vertices[0] for ll in use], axis=0)
    return float(np.arctan2(chord[1], chord[0]))


def _chains(lanelets: list, rot: np.ndarray) -> list[_Chain]:
    """Merge successor lanelets into lane chains (mutually closest joins only)."""
    by_id = {ll.lanelet_id: ll for ll in lanelets}
    c_start = {i: ll.center_vertices[0] for i, ll in by_id.items()}
    c_end = {i: ll.center_vertices[-1] for i, ll in by_id.items()}
    nxt: dict[int, int] = {}
    for i, ll in by_id.items():
        cands = [j for j in (ll.successor or []) if j in by_id and j != i]
        if not cands:
            continue
        d = [float(np.hypot(*(c_start[j] - c_end[i]))) for j in cands]
        k = int(np.argmin(d))
        if d[k] <= JOIN_TOL_M:
            nxt[i] = cands[k]
    prev: dict[int, int] = {}
    for i, j in sorted(nxt.items(), key=lambda ij: np.hypot(*(c_start[ij[1]] - c_end[ij[0]]))):
        if j not in prev:          # closest predecessor wins a merge
            prev[j] = i
    nxt = {i: j for j, i in prev.items()}

    chains = []
    for start in sorted(i for i in by_id if i not in prev):
        ids, i = [], start
        while i is not None and i not in ids:
            ids.append(i)
            i = nxt.get(i)
        parts_l, parts_r, owner = [], [], []
        for k, lid in enumerate(ids):
            ll = by_id[lid]
            lv, rv = np.asarray(ll.left_vertices, float), np.asarray(ll.right_vertices, float)
            if parts_l and np.hypot(*(lv[0] - parts_l[-1][-1])) < 1e-6 \
                    and np.hypot(*(rv[0] - parts_r[-1][-1])) < 1e-6:
                lv, rv = lv[1:], rv[1:]      # drop the shared junction vertex
            parts_l.append(lv)
            parts_r.append(rv)
            owner.append(np.full(len(lv), k))
        left = np.vstack(parts_l) @ rot.T
        right = np.vstack(parts_r) @ rot.T
        chains.append(_Chain(ids, left, right, 0.5 * (left + right), np.concatenate(owner)))
    return chains


def _lanelet_kinds(lanelets: list, theta: float) -> dict[int, str | None]:
    """'on_ramp'/'off_ramp' for strongly turning lone lanelets, None for the others."""
    kinds: dict[int, str | None] = {}
    for ll in lanelets:
        d = np.diff(np.asarray(ll.center_vertices, float), axis=0)
        dev = np.abs(np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - theta))))
        alone = not ((ll.adj_left is not None and ll.adj_left_same_direction)
                     or (ll.adj_right is not None and ll.adj_right_same_direction))
        if alone and dev.size and dev.max() > RAMP_HEADING_RAD:
            kinds[ll.lanelet_id] = "off_ramp" if (ll.predecessor and not ll.successor) else "on_ramp"
        else:
            kinds[ll.lanelet_id] = None
    return kinds


def _bands(ch: _Chain, kinds: list[str], tol: float) -> list[tuple[float, float, float, float, str]]:
    """Split a chain into straight bands: (x_start, x_end, y_centre, width, kind) in the rotated frame."""
    yl, yr = ch.left[:, 1], ch.right[:, 1]
    xc = ch.centre[:, 0]
    w_perp = np.hypot(*(ch.left - ch.right).T)
    out = []
    s, n = 0, len(xc)
    while s < n - 1:
        e = s + 1
        while e + 1 < n and kinds[e + 1] == kinds[s]:
            lo, hi = yr[s:e + 2].min(), yl[s:e + 2].max()
            if (hi - lo) - w_perp[s:e + 2].max() > tol:
                break
            e += 1
        lo, hi = yr[s:e + 1].min(), yl[s:e + 1].max()
        out.append((float(xc[s]), float(xc[e]), float(0.5 * (lo + hi)), float(hi - lo), kinds[s]))
        s = e
    return out


def _road(name: str, lanelets: list, band_tol_m: float, n_main_lanes: int
          ) -> tuple[Road, RoadFrame]:
    """The Road (lane bands) and the rigid RoadFrame of a lanelet network."""
    theta = _road_direction(lanelets)
    frame0 = RoadFrame(theta, (0.0, 0.0))
    rot = frame0.rotation
    chains = _chains(lanelets, rot)
    # order chains left to right by their median lateral offset from the longest chain
    ref = max(chains, key=lambda ch: np.ptp(ch.centre[:, 0]))
    o = np.argsort(ref.centre[:, 0])
    rx, ry = ref.centre[o, 0], ref.centre[o, 1]
    offsets = [float(np.median(ch.centre[:, 1] - np.interp(ch.centre[:, 0], rx, ry))) for ch in chains]
    chains = [chains[i] for i in np.argsort(offsets)[::-1]]

    all_x = np.concatenate([ch.centre[:, 0] for ch in chains])
    x0 = float(all_x.min())                     # upstream end of the mapped lane centre lines
    y0 = float(np.median(chains[0].left[:, 1]))
    frame = RoadFrame(theta, (x0, y0))
    span = float(all_x.max() - x0)

    ramp_kind = _lanelet_kinds(lanelets, theta)
    lanes: list[Lane] = []
    for rank, ch in enumerate(chains, start=1):
        coverage = np.ptp(ch.centre[:, 0]) / max(span, 1e-9)
        lane_kind = "main" if (rank <= n_main_lanes and coverage >= 0.9) else "auxiliary"
        per_vertex = [ramp_kind[ch.lanelet_ids[k]] or lane_kind for k in ch.owner]
        for xs, xe, yc, w, kind in _bands(ch, per_vertex, band_tol_m):
            lanes.append(Lane(rank, yc - y0, w, xs - x0, xe - x0, kind))
    length = max(ln.x_end_m for ln in lanes)
    return Road(name, float(length), tuple(lanes)), frame


# ---- obstacles ---------------------------------------------------------------------------------
def _obstacle_arrays(scenario) -> dict[str, np.ndarray]:
    """Per-row arrays of every dynamic obstacle state (initial state included), scenario frame."""
    cols: dict[str, list] = {k: [] for k in ("id", "step", "x", "y", "psi", "v", "a", "length",
                                              "width", "type")}
    for ob in scenario.dynamic_obstacles:
        states = [ob.initial_state]
        traj = getattr(ob.prediction, "trajectory", None)
        if traj is not None:
            states += list(traj.state_list)
        n = len(states)
        pos = np.array([s.position for s in states], dtype=float).reshape(n, 2)
        cols["id"].append(np.full(n, int(ob.obstacle_id), dtype=np.int64))
        cols["step"].append(np.array([s.time_step for s in states], dtype=np.int64))
        cols["x"].append(pos[:, 0])
        cols["y"].append(pos[:, 1])
        cols["psi"].append(np.array([getattr(s, "orientation", 0.0) or 0.0 for s in states], float))
        cols["v"].append(np.array([getattr(s, "velocity", np.nan) for s in states], float))
        cols["a"].append(np.array([getattr(s, "acceleration", 0.0) or 0.0 for s in states], float))
        shape = ob.obstacle_shape
        cols["length"].append(np.full(n, float(getattr(shape, "length", 0.0))))
        cols["width"].append(np.full(n, float(getattr(shape, "width", 0.0))))
        cols["type"].append(np.full(n, ob.obstacle_type.value, dtype=object))
    if not cols["id"]:
        return {k: np.zeros(0) for k in cols}
    return {k: np.concatenate(v) for k, v in cols.items()}


# ---- public API --------------------------------------------------------------------------------
def read_commonroad(path: str | Path, smooth: bool = True, band_tol_m: float = 0.5,
                    n_main_lanes: int = 5) -> tuple[TrackSet, Road]:
    """Read one CommonRoad scenario into (TrackSet, Road) in the road frame (x along travel, y left).

    Each dynamic obstacle is one track (vehicle_id = obstacle id, length/width from its
    rectangle, positions from its states at 0.1 s, initial state included). ``smooth=True``
    passes the positions through the Savitzky-Golay smoothing of ``tracks_from_arrays``;
    ``smooth=False`` keeps the file's own positions, and its speed/orientation/acceleration
    become vx, vy, ax, ay. ``band_tol_m`` [m] bounds how far a lane band may exceed the lane
    width on curved maps; lanes beyond ``n_main_lanes`` from the left are auxiliary.
    ``meta`` holds the RoadFrame (``road_frame``), the scenario id and obstacle types.
    """
    path = Path(path)
    scenario = _open(path)
    sid = str(scenario.scenario_id)
    if abs(float(scenario.dt) - DT_S) > 1e-9:
        raise DataError(f"time step size {scenario.dt} s, drivirl needs {DT_S} s", path=str(path))
    lanelets = [ll for ll in scenario.lanelet_network.lanelets if len(ll.center_vertices) >= 2]
    if not lanelets:
        raise DataError("scenario has no lanelets, cannot derive the road", path=str(path))
    location = f"{LOCATION_PREFIX}{sid}"
    try:
        road, frame = _road(location, lanelets, band_tol_m, n_main_lanes)
    except (ValueError, IndexError) as exc:
        raise DataError(f"cannot derive lane bands from the lanelets: {exc}", path=str(path)) from None

    ob = _obstacle_arrays(scenario)
    if len(ob["id"]) == 0:
        raise DataError("scenario has no dynamic obstacles", path=str(path))
    xy = frame.apply(np.column_stack([ob["x"], ob["y"]]))
    idx = road.lane_index(xy[:, 0], xy[:, 1])
    lane = np.where(idx >= 0, road.lane_ids[np.clip(idx, 0, None)], 0).astype(np.int16)
    extra = {}
    if not smooth:
        h = frame.heading(ob["psi"])
        v = np.nan_to_num(ob["v"], nan=0.0)
        extra = dict(vx=v * np.cos(h), vy=v * np.sin(h), ax=ob["a"] * np.cos(h),
                     ay=ob["a"] * np.sin(h))
    ts = tracks_from_arrays(location, 0.0, ob["step"], ob["id"], xy[:, 0], xy[:, 1],
                            ob["length"], ob["width"], lane=lane, smooth=smooth,
                            source=str(path), **extra)
    ts.meta.update(road_frame=frame, scenario_id=sid,
                   obstacle_types=dict(zip(ob["id"].tolist(), ob["type"].tolist())))
    return ts, road


def read_commonroad_many(paths: Iterable[str | Path], **kwargs) -> list[tuple[TrackSet, Road]]:
    """read_commonroad for each path, in order (keyword arguments passed on)."""
    return [read_commonroad(p, **kwargs) for p in paths]
