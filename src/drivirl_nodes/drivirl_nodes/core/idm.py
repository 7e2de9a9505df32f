"""Intelligent Driver Model (longitudinal) and MOBIL (lane change), vectorized over any shape.

One place for these models: the environment model's reactive neighbours, the IDM+MOBIL
baseline, the forecaster and the synthetic traffic generator all call these functions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, vectorize


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters (SI). Defaults: the paper's environment model (Sec. IV-D)."""

    a_max: float = 5.0        # maximum acceleration [m/s^2]
    b: float = 3.0            # comfortable deceleration [m/s^2]
    tau: float = 1.0          # desired time gap [s]
    s0: float = 1.0           # minimum bumper-to-bumper gap [m]
    delta: float = 4.0        # free-road exponent
    a_clip: float = 5.0       # |output| is clipped to this [m/s^2]
    floor_dynamic_term: bool = True  # clamp s* >= s0 (the reference code does not: P13)


ENV_IDM = IDMParams()                                                   # paper, environment model
BASELINE_IDM = IDMParams(a_max=1.3, b=0.7, tau=1.2, s0=1.5, a_clip=5.0)  # paper, IDM+MOBIL baseline


# ---- IDM: one scalar definition, compiled; the array API is its ufunc -----------------------
@njit(cache=True)
def _nan_max(a: float, b: float) -> float:
    """max like np.maximum: NaN in either gives NaN (no ordered compare of a NaN)."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return a if a >= b else b


@njit(cache=True)
def _nan_min(a: float, b: float) -> float:
    """min like np.minimum: NaN in either gives NaN (no ordered compare of a NaN)."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return a if a <= b else b


@njit(cache=True)
def desired_gap(v: float, v_lead: float, a_max: float, b: float, tau: float, s0: float,
                floor_dynamic_term: bool) -> float:
    """IDM desired gap s* [m] = s0 + v*tau + v*(v - v_lead) / (2 sqrt(a b)), one vehicle."""
    dyn = v * tau + v * (v - v_lead) / (2.0 * math.sqrt(a_max * b))
    if floor_dynamic_term:
        dyn = _nan_max(dyn, 0.0)
    return s0 + dyn


@njit(cache=True)
def acceleration(v: float, v0: float, gap: float, v_lead: float, a_max: float, b: float,
                 tau: float, s0: float, delta: float, a_clip: float,
                 floor_dynamic_term: bool) -> float:
    """IDM acceleration [m/s^2] of one vehicle; gap = inf (or NaN): no leader."""
    v = _nan_max(v, 0.0)
    ratio = v / _nan_max(v0, 0.1)
    if delta == 4.0:          # the common case, without a general power
        ratio *= ratio
        ratio *= ratio
    else:
        ratio = ratio ** delta
    q = 0.0
    if math.isfinite(gap):
        q = desired_gap(v, v_lead, a_max, b, tau, s0, floor_dynamic_term) / _nan_max(gap, 0.01)
    acc = a_max * (1.0 - ratio - q * q)
    return _nan_min(_nan_max(acc, -a_clip), a_clip)


_desired_gap_ufunc = vectorize(["f8(f8, f8, f8, f8, f8, f8, b1)"], cache=True)(
    desired_gap.py_func)
_acceleration_ufunc = vectorize(["f8(f8, f8, f8, f8, f8, f8, f8, f8, f8, f8, b1)"], cache=True)(
    acceleration.py_func)


def idm_desired_gap(v: np.ndarray, v_lead: np.ndarray, p: IDMParams) -> np.ndarray:
    """IDM desired gap s* [m] (:func:`desired_gap`), elementwise over any shape."""
    with np.errstate(invalid="ignore"):   # compiled compares of NaN set the flag; result as numpy
        return _desired_gap_ufunc(v, v_lead, p.a_max, p.b, p.tau, p.s0, p.floor_dynamic_term)


def idm_acceleration(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, v_lead: np.ndarray,
                     p: IDMParams = ENV_IDM) -> np.ndarray:
    """IDM acceleration [m/s^2] (:func:`acceleration`), elementwise over any shape.

    v: own speed [m/s]; v0: desired speed [m/s]; gap: bumper-to-bumper gap to the leader [m]
    (np.inf where there is no leader); v_lead: leader speed [m/s] (ignored where gap is inf).
    """
    with np.errstate(invalid="ignore"):   # compiled compares of NaN set the flag; result as numpy
        return _acceleration_ufunc(v, v0, gap, v_lead, p.a_max, p.b, p.tau, p.s0, p.delta,
                                   p.a_clip, p.floor_dynamic_term)


# ---- MOBIL ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class MOBILParams:
    """MOBIL lane-change parameters (SI). Defaults: the paper's IDM+MOBIL baseline (Sec. V)."""

    politeness: float = 0.01      # p, weight of the followers' acceleration change [-]
    a_threshold: float = 0.2      # minimum total advantage to change lane [m/s^2]
    b_safe: float = 2.0           # maximum braking imposed on the new follower [m/s^2]


def mobil_incentive(a_self_old: np.ndarray, a_self_new: np.ndarray,
                    a_newF: np.ndarray, a_newF_pred: np.ndarray,
                    a_oldF: np.ndarray, a_oldF_pred: np.ndarray,
                    p: MOBILParams = MOBILParams()) -> tuple[np.ndarray, np.ndarray]:
    """MOBIL incentive [m/s^2] and safety flag, elementwise over any shape.

    incentive = (a_self_new - a_self_old) + p * ((a_newF_pred - a_newF) + (a_oldF_pred - a_oldF));
    safe = a_newF_pred >= -b_safe. A missing follower contributes 0 to the politeness term
    (pass equal old/pred values, e.g. 0 and 0) and is always safe (pass +inf or 0).
    The lane change is taken where ``safe & (incentive >= a_threshold)``.
    """
    a_self_old, a_self_new = np.asarray(a_self_old, float), np.asarray(a_self_new, float)
    a_newF, a_newF_pred = np.asarray(a_newF, float), np.asarray(a_newF_pred, float)
    a_oldF, a_oldF_pred = np.asarray(a_oldF, float), np.asarray(a_oldF_pred, float)
    incentive = (a_self_new - a_self_old) + p.politeness * ((a_newF_pred - a_newF)
                                                            + (a_oldF_pred - a_oldF))
    safe = a_newF_pred >= -p.b_safe
    return incentive, safe


@dataclass
class LaneNeighbours:
    """Leader and follower of each query vehicle in one lane band (indices into the population).

    leader_idx/follower_idx: (Q,) int, -1 where none. lead_gap/follow_gap: (Q,) bumper-to-bumper
    gaps [m] (np.inf where none; can be negative when boxes overlap).
    """

    leader_idx: np.ndarray
    follower_idx: np.ndarray
    lead_gap: np.ndarray
    follow_gap: np.ndarray


def neighbours_in_lanes(x: np.ndarray, y: np.ndarray, lengths: np.ndarray,
                        target_lane_y: np.ndarray, lane_width: float | np.ndarray,
                        query: np.ndarray | None = None, present: np.ndarray | None = None,
                        also_in_lane_y: np.ndarray | None = None) -> LaneNeighbours:
    """For each query vehicle, its leader and follower in the lane band centred on target_lane_y.

    Continuous-road search (no per-segment cut): vehicle j is in the band when
    |y_j - c| <= lane_width/2, or when ``also_in_lane_y[j]`` (a second lane it occupies, e.g.
    the target of a lane change in progress; NaN = none) equals c within lane_width/2.
    The leader is the in-band vehicle with the smallest x_j >= x_i (ties broken by index), the
    follower the one with the largest x_j < x_i. A query vehicle never counts as its own
    neighbour; absent vehicles (``present`` False) never count.

    x, y, lengths, present, also_in_lane_y: (P,) population [m]. query: (Q,) indices into the
    population (default all). target_lane_y: (Q,) band centre [m] (NaN: no lane, no neighbours).
    lane_width: scalar or (Q,) [m]. One (Q, P) masked reduction, no loop.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    lengths = np.asarray(lengths, float)
    n_pop = x.shape[0]
    q = np.arange(n_pop) if query is None else np.asarray(query, dtype=int)
    c = np.asarray(target_lane_y, float).reshape(-1)
    half_w = np.broadcast_to(np.asarray(lane_width, float), c.shape) / 2.0
    pres = np.ones(n_pop, bool) if present is None else np.asarray(present, bool)
    pres = pres & np.isfinite(x) & np.isfinite(y)

    in_band = np.abs(y[None, :] - c[:, None]) <= half_w[:, None]            # (Q, P)
    if also_in_lane_y is not None:
        y2 = np.asarray(also_in_lane_y, float)
        in_band |= np.abs(y2[None, :] - c[:, None]) <= half_w[:, None]      # NaN compares False
    cand = in_band & pres[None, :] & np.isfinite(c)[:, None]
    cand[np.arange(q.shape[0]), q] = False                                  # not its own neighbour

    dx = x[None, :] - x[q][:, None]                                         # (Q, P) centre distance
    idx = np.arange(n_pop)[None, :]
    # ties (dx == 0) count as ahead for the higher index, behind for the lower one
    ahead = cand & ((dx > 0) | ((dx == 0) & (idx > q[:, None])))
    behind = cand & ~ahead
    d_ahead = np.where(ahead, dx, np.inf)
    d_behind = np.where(behind, -dx, np.inf)
    lead = np.argmin(d_ahead, axis=1)
    fol = np.argmin(d_behind, axis=1)
    has_lead = np.isfinite(d_ahead[np.arange(q.shape[0]), lead])
    has_fol = np.isfinite(d_behind[np.arange(q.shape[0]), fol])
    half_len = 0.5 * (lengths[q])
    lead_gap = np.where(has_lead, d_ahead.min(axis=1) - half_len - 0.5 * lengths[lead], np.inf)
    follow_gap = np.where(has_fol, d_behind.min(axis=1) - half_len - 0.5 * lengths[fol], np.inf)
    return LaneNeighbours(np.where(has_lead, lead, -1), np.where(has_fol, fol, -1),
                          lead_gap, follow_gap)


def _gap_between(x: np.ndarray, lengths: np.ndarray, rear: np.ndarray, front: np.ndarray) -> np.ndarray:
    """Bumper-to-bumper gap [m] from vehicle ``rear`` to vehicle ``front`` (-1 in either: inf)."""
    ok = (rear >= 0) & (front >= 0)
    r, f = np.clip(rear, 0, None), np.clip(front, 0, None)
    gap = x[f] - x[r] - 0.5 * (lengths[f] + lengths[r])
    return np.where(ok, gap, np.inf)


@dataclass
class MOBILDecision:
    """MOBIL outcome per query vehicle: direction (+1 left, -1 right, 0 keep; left is +y),
    target lane centre y [m] (own lane centre when keeping) and the (Q, 2) incentives/safety
    for [left, right] (NaN incentive where the lane does not exist)."""

    direction: np.ndarray
    target_y: np.ndarray
    incentive: np.ndarray
    safe: np.ndarray


def mobil_decide(x: np.ndarray, y: np.ndarray, v: np.ndarray, v0: np.ndarray,
                 lengths: np.ndarray, query: np.ndarray, own_lane_y: np.ndarray,
                 left_lane_y: np.ndarray, right_lane_y: np.ndarray,
                 lane_width: float | np.ndarray, idm: IDMParams, mobil: MOBILParams = MOBILParams(),
                 present: np.ndarray | None = None,
                 also_in_lane_y: np.ndarray | None = None) -> MOBILDecision:
    """MOBIL lane-change decision for the query vehicles among a population, vectorized.

    Population arrays (P,): x, y [m], v, v0 [m/s], lengths [m], present, also_in_lane_y.
    Query arrays (Q,): own/left/right lane centres [m] (NaN = no such lane). For each side it
    finds the leaders/followers of the query vehicle in its own and in the target lane
    (:func:`neighbours_in_lanes`), evaluates IDM for the vehicle and both followers before and
    after the change, applies :func:`mobil_incentive`, and requires positive gaps to the new
    leader and follower. Of two admissible sides the larger incentive wins.
    """
    x, v, v0 = np.asarray(x, float), np.asarray(v, float), np.asarray(v0, float)
    lengths = np.asarray(lengths, float)
    q = np.asarray(query, dtype=int)
    kw = dict(query=q, present=present, also_in_lane_y=also_in_lane_y)
    own = neighbours_in_lanes(x, y, lengths, own_lane_y, lane_width, **kw)

    def v_of(i: np.ndarray) -> np.ndarray:
        return np.where(i >= 0, v[np.clip(i, 0, None)], 0.0)

    def v0_of(i: np.ndarray) -> np.ndarray:
        return np.where(i >= 0, v0[np.clip(i, 0, None)], 1.0)

    a_self_old = idm_acceleration(v[q], v0[q], own.lead_gap, v_of(own.leader_idx), idm)
    of = own.follower_idx
    has_of = of >= 0
    a_oldF = np.where(has_of, idm_acceleration(v_of(of), v0_of(of), own.follow_gap, v[q], idm), 0.0)
    gap_of_pred = _gap_between(x, lengths, of, own.leader_idx)
    a_oldF_pred = np.where(has_of, idm_acceleration(v_of(of), v0_of(of), gap_of_pred,
                                                    v_of(own.leader_idx), idm), 0.0)

    incentives, safes = [], []
    for side_y in (left_lane_y, right_lane_y):        # two sides, not a loop over vehicles
        side_y = np.asarray(side_y, float)
        new = neighbours_in_lanes(x, y, lengths, side_y, lane_width, **kw)
        nf = new.follower_idx
        has_nf = nf >= 0
        a_self_new = idm_acceleration(v[q], v0[q], new.lead_gap, v_of(new.leader_idx), idm)
        gap_nf_old = _gap_between(x, lengths, nf, new.leader_idx)
        a_newF = np.where(has_nf, idm_acceleration(v_of(nf), v0_of(nf), gap_nf_old,
                                                   v_of(new.leader_idx), idm), 0.0)
        a_newF_pred = np.where(has_nf, idm_acceleration(v_of(nf), v0_of(nf), new.follow_gap,
                                                        v[q], idm), 0.0)
        inc, safe = mobil_incentive(a_self_old, a_self_new, a_newF, a_newF_pred,
                                    a_oldF, a_oldF_pred, mobil)
        exists = np.isfinite(side_y)
        safe = safe & exists & (new.lead_gap > 0) & (new.follow_gap > 0)
        incentives.append(np.where(exists, inc, np.nan))
        safes.append(safe)
    incentive = np.stack(incentives, axis=1)
    safe = np.stack(safes, axis=1)
    ok = safe & (np.nan_to_num(incentive, nan=-np.inf) >= mobil.a_threshold)
    score = np.where(ok, incentive, -np.inf)
    best = np.argmax(score, axis=1)
    any_ok = ok.any(axis=1)
    direction = np.where(any_ok, np.where(best == 0, 1, -1), 0)
    target_y = np.where(direction == 1, left_lane_y, np.where(direction == -1, right_lane_y,
                                                                own_lane_y))
    return MOBILDecision(direction.astype(int), np.asarray(target_y, float), incentive, safe)
