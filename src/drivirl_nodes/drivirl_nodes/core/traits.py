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
    n = int(round(past_s / tracks.dt_s))
    rows = ego_rows[max(0, i0 - n):i0]
    if rows.size == 0:
        return PastTraits()
    f = tracks.frame[rows]
    f0 = int(tracks.frame[ego_rows[i0]])
    ok = (f0 - f) == np.arange(rows.size, 0, -1)        # contiguous up to the scene start
    first = rows.size - int(np.argmin(ok[::-1])) if not ok.all() else 0
    step = max(1, int(round(SAMPLE_EVERY_S / tracks.dt_s)))
    rows = rows[first:][::-1][::step][::-1]              # every step-th, ending at i0 - 1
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


def scene_past(scene) -> PastTraits:
    """The traits a scene carries of its ego's past (``Scene.ego_past_*``)."""
    return PastTraits(float(scene.ego_past_headway_s), float(scene.ego_past_following_s),
                      float(scene.ego_past_free_speed_mps), float(scene.ego_past_free_s))
