"""A driver's traits from its own observed past: preferred time headway and desired speed.

The extended reward features (``core.feature_registry``) measure a candidate against the
driver's own set-points. Those are estimated here, causally: only from what the driver did
*before* the moment it plans (its log before a scene's t0), never from the window it is judged
on. Time headway is a persistent per-driver trait (drivers keep their own following distance),
so a driver's past following gaps are a real estimate of it; with little past it is shrunk to
the population value. Units: m, s, m/s; road frame (x along travel, y to the left).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import feature_kernels
from .types import LANE_WIDTH_M, TrackSet

POPULATION_HEADWAY_S = 1.5     # a driver's preferred THW before any of its past is seen [s]
PRIOR_WEIGHT_S = 10.0          # the population value counts as this many seconds of following
HEADWAY_PAST_S = 60.0          # how far back a driver's own past is read [s]
SAMPLE_EVERY_S = 0.5           # past frames read at this spacing [s]
FOLLOW_MAX_THW_S = 4.0         # a vehicle ahead within this THW: the driver is following it
FOLLOW_MIN_SPEED_MPS = 2.0     # below it a THW says nothing (stop-and-go standstill)
FREE_MIN_THW_S = 6.0           # nobody ahead within this THW: the driver is unconstrained


@dataclass(frozen=True)
class PastTraits:
    """What a driver's past shows (NaN where it shows nothing): the median time headway to
    its leader while following (centre to centre, as the front-risk feature) and for how long
    it followed [s]; the 85th percentile of its speed while unconstrained and for how long."""

    headway_s: float = math.nan
    following_s: float = 0.0
    free_speed_mps: float = math.nan
    free_s: float = 0.0

    def preferred_headway_s(self, prior_s: float = POPULATION_HEADWAY_S,
                            prior_weight_s: float = PRIOR_WEIGHT_S) -> float:
        """The headway estimate shrunk to the population: a weighted mean of the driver's own
        median (weight: seconds of following seen) and the prior (weight prior_weight_s)."""
        return shrunk(self.headway_s, self.following_s, prior_s, prior_weight_s)


def shrunk(observed: float, weight: float, prior: float, prior_weight: float) -> float:
    """(weight * observed + prior_weight * prior) / (weight + prior_weight); the prior alone
    when nothing was observed."""
    if not (math.isfinite(observed) and weight > 0):
        return float(prior)
    return float((weight * observed + prior_weight * prior) / (weight + prior_weight))


PAST_S, PAST_MIN_S, PAST_PERCENTILE = 10.0, 1.0, 85.0     # the recent-speed estimate


def _contiguous_before(tracks: TrackSet, ego_rows: np.ndarray, i0: int, n: int) -> np.ndarray:
    """The ego's rows of the contiguous run of frames (at most n) that ends right before its
    row i0 (rows i0 - n .. i0 - 1 that are consecutive frames up to frame(i0) - 1)."""
    rows = ego_rows[max(0, i0 - n):i0]
    if rows.size == 0 or i0 >= ego_rows.size:
        return rows[:0]
    f = tracks.frame[rows]
    f0 = int(tracks.frame[ego_rows[i0]])
    ok = (f0 - f) == np.arange(rows.size, 0, -1)
    first = rows.size - int(np.argmin(ok[::-1])) if not ok.all() else 0
    return rows[first:]


def past_speed_mps(tracks: TrackSet, ego_rows: np.ndarray, i0: int) -> float:
    """The PAST_PERCENTILE-th percentile of the ego's logged vx over the PAST_S before its row
    i0 (contiguous frames only); NaN with less than PAST_MIN_S of past."""
    rows = _contiguous_before(tracks, ego_rows, i0, int(round(PAST_S / tracks.dt_s)))
    if rows.size < round(PAST_MIN_S / tracks.dt_s):
        return float("nan")
    v = tracks.vx[rows]
    v = v[np.isfinite(v)]
    return float(np.percentile(v, PAST_PERCENTILE)) if v.size else float("nan")


def leader_headways(ego_x: np.ndarray, ego_y: np.ndarray, ego_v: np.ndarray,
                    frame_of_ego: np.ndarray, other_frame: np.ndarray, other_x: np.ndarray,
                    other_y: np.ndarray, half_lane_m: float = LANE_WIDTH_M / 2) -> np.ndarray:
    """(F,) time headway [s] (centre to centre) of the ego to the nearest vehicle ahead in its
    lane (|dy| <= half_lane_m) at each of its F frames; inf where nobody is ahead or the ego is
    slower than FOLLOW_MIN_SPEED_MPS (no headway defined). ``other_*``: the other vehicles' rows
    of those frames (``frame_of_ego`` sorted ascending)."""
    F = ego_x.shape[0]
    gap = np.full(F, np.inf)
    if other_frame.size:
        k = np.searchsorted(frame_of_ego, other_frame)
        k = np.clip(k, 0, max(F - 1, 0))
        hit = frame_of_ego[k] == other_frame
        dx = other_x - ego_x[k]
        ok = hit & (dx > 0) & (np.abs(other_y - ego_y[k]) <= half_lane_m)
        np.minimum.at(gap, k[ok], dx[ok])
    with np.errstate(divide="ignore", invalid="ignore"):
        thw = np.where(ego_v >= FOLLOW_MIN_SPEED_MPS, gap / np.maximum(ego_v, 1e-9), np.inf)
    return thw


def past_traits(tracks: TrackSet, ego_rows: np.ndarray, i0: int, frame_rows,
                past_s: float = HEADWAY_PAST_S) -> PastTraits:
    """The traits shown by the ego's contiguous log before its row ``i0`` (at most ``past_s``,
    sampled every SAMPLE_EVERY_S). ``frame_rows(f0, f1)``: the TrackSet's rows with
    f0 <= frame <= f1 (a frame index)."""
    rows = _contiguous_before(tracks, ego_rows, i0, int(round(past_s / tracks.dt_s)))
    step = max(1, int(round(SAMPLE_EVERY_S / tracks.dt_s)))
    rows = rows[::-1][::step][::-1]                      # every step-th, ending at i0 - 1
    if rows.size == 0:
        return PastTraits()
    ef = tracks.frame[rows]
    other = frame_rows(int(ef[0]), int(ef[-1]))
    other = other[tracks.vehicle_id[other] != tracks.vehicle_id[rows[0]]]
    v = np.hypot(tracks.vx[rows], tracks.vy[rows])
    thw = leader_headways(tracks.x[rows], tracks.y[rows], v, ef, tracks.frame[other],
                          tracks.x[other], tracks.y[other])
    dt = step * tracks.dt_s
    follow = np.isfinite(thw) & (thw <= FOLLOW_MAX_THW_S)
    free = (thw > FREE_MIN_THW_S) & (v >= FOLLOW_MIN_SPEED_MPS)
    return PastTraits(
        headway_s=float(np.median(thw[follow])) if follow.any() else math.nan,
        following_s=float(follow.sum() * dt),
        free_speed_mps=float(np.percentile(v[free], 85.0)) if free.any() else math.nan,
        free_s=float(free.sum() * dt))


MIN_DESIRED_SPEED_MPS = 3.0    # a past below this says nothing of the desired speed
FLOW_AHEAD_M = 100.0           # vehicles this close to the ego define the flow around it


def desired_speed_estimate(past_speed_mps: float, v_now_mps: float, road_flow_mps: float,
                           free_speed_mps: float = math.nan) -> float:
    """A driver's desired speed [m/s] from what is known at t0: its own past (the higher of
    a high percentile of its recent speeds and of its speeds while unconstrained); without
    one, its speed now; when that is below MIN_DESIRED_SPEED_MPS too, the flow of the road
    around it (at least that minimum)."""
    past = max((v for v in (past_speed_mps, free_speed_mps) if math.isfinite(v)),
               default=math.nan)
    for v in (past, v_now_mps):
        if math.isfinite(v) and v >= MIN_DESIRED_SPEED_MPS:
            return float(v)
    flow = road_flow_mps if math.isfinite(road_flow_mps) else MIN_DESIRED_SPEED_MPS
    return max(float(flow), MIN_DESIRED_SPEED_MPS)


def road_flow_mps(tracks: TrackSet, frame_rows, frame: int, x_m: float, ego_id: int) -> float:
    """Median speed [m/s] of the other vehicles logged at ``frame`` within FLOW_AHEAD_M of
    x_m (any lane): what the road around the ego shows at that moment. NaN when none."""
    r = frame_rows(int(frame), int(frame))
    r = r[(tracks.vehicle_id[r] != ego_id) & (np.abs(tracks.x[r] - x_m) <= FLOW_AHEAD_M)]
    v = tracks.vx[r]
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


@dataclass(frozen=True)
class RunTraits:
    """A closed-loop run's driver parameters, fixed when the run starts: the desired speed
    [m/s] and the preferred time headway [s] (``run_traits``)."""

    desired_speed_mps: float
    headway_s: float


def run_traits(tracks: TrackSet, ego_id: int, frame0: int, v_start_mps: float,
               frame_rows) -> RunTraits:
    """The parameters a closed-loop run of ``ego_id`` from ``frame0`` starts with, from what
    is known then: the human's own log before frame0 when there is one (its recent and
    unconstrained speeds, its following headway, shrunk to the population), else its speed
    at the start and the road's flow around it (``desired_speed_estimate``), and the
    population headway."""
    rows = tracks.rows_of(int(ego_id))
    i0 = int(np.searchsorted(tracks.frame[rows], int(frame0)))
    past = past_traits(tracks, rows, i0, frame_rows)
    x0 = float(tracks.x[rows[min(i0, rows.size - 1)]])
    v_des = desired_speed_estimate(past_speed_mps(tracks, rows, i0), float(v_start_mps),
                                   road_flow_mps(tracks, frame_rows, frame0, x0, ego_id),
                                   past.free_speed_mps)
    return RunTraits(v_des, past.preferred_headway_s())


def scene_past(scene) -> PastTraits:
    """The traits a scene carries of its ego's past (``Scene.ego_past_*``)."""
    return PastTraits(float(scene.ego_past_headway_s), float(scene.ego_past_following_s),
                      float(scene.ego_past_free_speed_mps), float(scene.ego_past_free_s))


JAM_SPACING_M = 2.0            # bumper-to-bumper spacing of a standing queue [m]


def gap_limited_speed(x_m: np.ndarray, y_m: np.ndarray, scene, headway_s: float,
                      half_lane_m: float = LANE_WIDTH_M / 2) -> np.ndarray:
    """(M, S+1) the speed [m/s] at which the ego at (x_m, y_m) (M, S+1) would keep its
    preferred time headway to the nearest vehicle of ``scene`` ahead in its lane at each step:
    (centre distance - the standing spacing of the two) / headway_s; inf with nobody ahead."""
    nx, ny = scene.neighbour_x, scene.neighbour_y                        # (N, S+1)
    out = np.full(x_m.shape, np.inf)
    if nx.shape[0] == 0:
        return out
    S1 = x_m.shape[1]
    present = np.asarray(scene.neighbour_present[:, :S1], bool)
    nx, ny = nx[:, :S1], ny[:, :S1]
    length = np.where(np.isfinite(scene.neighbour_length), scene.neighbour_length, 4.5)
    stand = (float(scene.ego_length) + length) / 2 + JAM_SPACING_M       # (N,)
    feature_kernels.gap_limited_kernel(np.asarray(x_m, float), np.asarray(y_m, float), nx, ny,
                                       present, np.asarray(stand, float), float(half_lane_m),
                                       float(headway_s), out)     # the NumPy form, compiled
    return out
