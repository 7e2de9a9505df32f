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
    floor_dynamic_term: bool = True  # clamp s* >= s0 (the reference does not: method §8.3)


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
    """MOBIL lane-change parameters (SI); Kesting, Treiber & Helbing (2007), "General
    lane-changing model MOBIL for car-following models", Transp. Res. Rec. 1999.

    Defaults: the paper's IDM+MOBIL baseline (Sec. V: p 0.01, a_th 0.2, b_safe 2), no bias, no
    lane-type rules, incentive at the motion's desired speed. Fields may be arrays over the
    deciding vehicles (per-driver parameters of the synthetic traffic).
    """

    politeness: float = 0.01      # p, weight of the followers' acceleration change [-]
    a_threshold: float = 0.2      # Delta a_th, minimum total advantage to change lane [m/s^2]
    b_safe: float = 2.0           # maximum braking imposed on the new follower [m/s^2]
    keep_lane_bias: float = 0.0   # added to a_th on both sides (inertia of the lane) [m/s^2]
    keep_right_bias: float = 0.0  # Delta a_bias of the asymmetric variant: + left, - right
    desired_speed_mps: float | None = None   # incentive at max(v0, this) [m/s]; None = v0
    lane_rules: bool = False      # apply the per-kind rules below (False: every lane ordinary)
    auxiliary_bias: float = 0.0   # lower incentive into an auxiliary lane [m/s^2]
    ramp_exit_bonus: float = 0.0  # higher incentive out of an on-ramp [m/s^2]

    def __post_init__(self) -> None:
        for name in ("a_threshold", "b_safe", "keep_lane_bias", "auxiliary_bias",
                     "ramp_exit_bonus"):
            if np.any(np.asarray(getattr(self, name), float) < 0):
                raise ValueError(f"MOBILParams.{name} must be >= 0")
        if np.any(np.asarray(self.politeness, float) < 0):
            raise ValueError("MOBILParams.politeness must be >= 0")


PAPER_MOBIL = MOBILParams()
MOBIL_SETTINGS = ("paper", "calibrated")


def load_mobil(setting: str = "paper", path: str | None = None) -> MOBILParams:
    """MOBILParams of a named setting of ``config/mobil.yaml`` (sources in that file)."""
    import yaml

    from drivirl_nodes.paths import CONFIG_DIR

    from .errors import ConfigError

    src = str(path or CONFIG_DIR / "mobil.yaml")
    if setting not in MOBIL_SETTINGS:
        raise ConfigError(f"unknown MOBIL setting {setting!r} (known: "
                          f"{', '.join(MOBIL_SETTINGS)})", path=src, field="mobil")
    with open(src) as fh:
        data = yaml.safe_load(fh) or {}
    if setting not in data:
        raise ConfigError("missing setting", path=src, field=setting)
    try:
        return MOBILParams(**data[setting])
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc).splitlines()[0], path=src, field=setting) from None


@njit(cache=True)
def incentive(a_self_old: float, a_self_new: float, a_newF: float, a_newF_pred: float,
              a_oldF: float, a_oldF_pred: float, politeness: float) -> float:
    """MOBIL incentive [m/s^2] of one lane change: the own gain plus p times the gains of the new
    and the old follower (the one definition; :func:`mobil_incentive` is its ufunc)."""
    return (a_self_new - a_self_old) + politeness * ((a_newF_pred - a_newF)
                                                     + (a_oldF_pred - a_oldF))


_incentive_ufunc = vectorize(["f8(f8, f8, f8, f8, f8, f8, f8)"], cache=True)(incentive.py_func)


def mobil_incentive(a_self_old: np.ndarray, a_self_new: np.ndarray,
                    a_newF: np.ndarray, a_newF_pred: np.ndarray,
                    a_oldF: np.ndarray, a_oldF_pred: np.ndarray,
                    p: MOBILParams = PAPER_MOBIL) -> tuple[np.ndarray, np.ndarray]:
    """MOBIL incentive [m/s^2] and safety flag, elementwise over any shape.

    incentive = (a_self_new - a_self_old) + p * ((a_newF_pred - a_newF) + (a_oldF_pred - a_oldF));
    safe = a_newF_pred >= -b_safe. A missing follower contributes 0 to the politeness term
    (pass equal old/pred values, e.g. 0 and 0) and is always safe (pass +inf or 0).
    The lane change is taken where ``safe & (incentive >= threshold)`` (see ``mobil_decide``).
    """
    a_newF_pred = np.asarray(a_newF_pred, float)
    gain = _incentive_ufunc(a_self_old, a_self_new, a_newF, a_newF_pred, a_oldF, a_oldF_pred,
                            p.politeness)
    safe = a_newF_pred >= -p.b_safe
    return gain, safe


def side_thresholds(p: MOBILParams) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) incentive thresholds [m/s^2]: a_th + keep-lane bias +- keep-right bias."""
    base = np.asarray(p.a_threshold, float) + np.asarray(p.keep_lane_bias, float)
    kr = np.asarray(p.keep_right_bias, float)
    return base + kr, base - kr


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
    target lane centre y [m] (own lane centre when keeping) and, (Q, 2) for [left, right], the
    biased incentive [m/s^2] (NaN: no lane), its margin over the side's threshold and the
    safety flag (the side exists, the new follower's braking and the gaps are acceptable)."""

    direction: np.ndarray
    target_y: np.ndarray
    incentive: np.ndarray
    margin: np.ndarray
    safe: np.ndarray


def idm_take(p: IDMParams, i: np.ndarray) -> IDMParams:
    """IDMParams of the vehicles ``i`` when the fields are per-vehicle arrays (else ``p``)."""
    ii = np.clip(np.asarray(i, int), 0, None)
    vals = {k: (np.asarray(v)[ii] if np.ndim(v) else v) for k, v in vars(p).items()}
    return p if all(np.ndim(v) == 0 for v in vars(p).values()) else IDMParams(**vals)


def mobil_decide(x: np.ndarray, y: np.ndarray, v: np.ndarray, v0: np.ndarray,
                 lengths: np.ndarray, query: np.ndarray, own_lane_y: np.ndarray,
                 left_lane_y: np.ndarray, right_lane_y: np.ndarray,
                 lane_width: float | np.ndarray, idm: IDMParams, mobil: MOBILParams = PAPER_MOBIL,
                 present: np.ndarray | None = None,
                 also_in_lane_y: np.ndarray | None = None,
                 side_bias: np.ndarray | None = None,
                 min_gaps: tuple[np.ndarray, np.ndarray] | None = None) -> MOBILDecision:
    """MOBIL lane-change decision for the query vehicles among a population, vectorized.

    Population arrays (P,): x, y [m], v, v0 [m/s], lengths [m], present, also_in_lane_y; ``idm``
    fields may be (P,) arrays (each vehicle its own IDM). Query arrays (Q,): own/left/right lane
    centres [m] (NaN = no such lane); ``mobil`` fields may be (Q,). For each side it finds the
    leaders/followers of the query vehicle in its own and in the target lane
    (:func:`neighbours_in_lanes`), evaluates IDM for the vehicle and both followers before and
    after the change (the deciding vehicle at max(v0, desired_speed_mps)), applies
    :func:`mobil_incentive` plus ``side_bias`` (Q, 2) [m/s^2] for [left, right] (lane kinds,
    routes; -inf forbids), and requires positive gaps to the new leader and follower (or the
    (lead, follow) ``min_gaps`` (Q,) [m]). The change is taken where the biased incentive
    reaches :func:`side_thresholds`; of two admissible sides the larger margin wins.
    """
    x, v, v0 = np.asarray(x, float), np.asarray(v, float), np.asarray(v0, float)
    lengths = np.asarray(lengths, float)
    q = np.asarray(query, dtype=int)
    kw = dict(query=q, present=present, also_in_lane_y=also_in_lane_y)
    own = neighbours_in_lanes(x, y, lengths, own_lane_y, lane_width, **kw)
    v0_self = v0[q] if mobil.desired_speed_mps is None else \
        np.maximum(v0[q], mobil.desired_speed_mps)
    p_self = idm_take(idm, q)

    def v_of(i: np.ndarray) -> np.ndarray:
        return np.where(i >= 0, v[np.clip(i, 0, None)], 0.0)

    def idm_of(i: np.ndarray, gap: np.ndarray, v_lead: np.ndarray) -> np.ndarray:
        ii = np.clip(i, 0, None)
        a = idm_acceleration(v[ii], v0[ii], gap, v_lead, idm_take(idm, ii))
        return np.where(i >= 0, a, 0.0)

    a_self_old = idm_acceleration(v[q], v0_self, own.lead_gap, v_of(own.leader_idx), p_self)
    of = own.follower_idx
    a_oldF = idm_of(of, own.follow_gap, v[q])
    a_oldF_pred = idm_of(of, _gap_between(x, lengths, of, own.leader_idx), v_of(own.leader_idx))
    bias = np.zeros((q.shape[0], 2)) if side_bias is None else np.asarray(side_bias, float)
    incentives, margins, safes = [], [], []
    for k, (side_y, th) in enumerate(zip((left_lane_y, right_lane_y), side_thresholds(mobil))):
        side_y = np.asarray(side_y, float)
        new = neighbours_in_lanes(x, y, lengths, side_y, lane_width, **kw)
        nf = new.follower_idx
        a_self_new = idm_acceleration(v[q], v0_self, new.lead_gap, v_of(new.leader_idx), p_self)
        a_newF = idm_of(nf, _gap_between(x, lengths, nf, new.leader_idx), v_of(new.leader_idx))
        a_newF_pred = idm_of(nf, new.follow_gap, v[q])
        inc, safe = mobil_incentive(a_self_old, a_self_new, a_newF, a_newF_pred,
                                    a_oldF, a_oldF_pred, mobil)
        lead_min, fol_min = (0.0, 0.0) if min_gaps is None else min_gaps
        exists = np.isfinite(side_y)
        safe = safe & exists & (new.lead_gap > lead_min) & (new.follow_gap > fol_min)
        with np.errstate(invalid="ignore"):
            biased = np.where(exists, inc + bias[:, k], np.nan)
        incentives.append(biased)
        margins.append(biased - th)
        safes.append(safe)
    incentive, margin = np.stack(incentives, axis=1), np.stack(margins, axis=1)
    safe = np.stack(safes, axis=1)
    ok = safe & (np.nan_to_num(margin, nan=-np.inf) >= 0.0)
    best = np.argmax(np.where(ok, margin, -np.inf), axis=1)
    any_ok = ok.any(axis=1)
    direction = np.where(any_ok, np.where(best == 0, 1, -1), 0)
    target_y = np.where(direction == 1, left_lane_y, np.where(direction == -1, right_lane_y,
                                                                own_lane_y))
    return MOBILDecision(direction.astype(int), np.asarray(target_y, float), incentive, margin,
                         safe)
