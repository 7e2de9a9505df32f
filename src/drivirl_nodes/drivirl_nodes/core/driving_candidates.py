"""Candidates that can always be safe (the "propose" stage beside the paper's polynomials).

The paper's candidate set (quartic to v0 +/- 5 m/s, quintic to a lane) brakes at about
1 m/s^2 in the executed first second: behind a braking leader every candidate can collide.
A driving planner adds, in the current lane (lateral target: the lane centre, reached by the
same quintic as the sampled candidates):

* stop profiles: constant deceleration at each of ``stop_decels_mps2`` to standstill, then
  standing still;
* car following: IDM toward the nearest predicted vehicle ahead in the lane, desired speed
  the driver's desired speed (optionally also the forecaster's IDM+MOBIL ego trajectory);
* the emergency fallback, used only when the safety layer leaves nothing: the strongest
  braking (``fallback_decel_mps2``) in the lane.

All are references for the same tracking controller (``core.environment``), as (M, S+1)
arrays in a ``Candidates`` with ``lateral`` 0. Paper mode never calls this module.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .forecast_leaders import SCAN_UP_TO
from .forecasting import forecast_kernel, forecast_lanes, idm_args, mobil_args
from .idm import BASELINE_IDM, PAPER_MOBIL, IDMParams
from .idm import acceleration as idm_acceleration
from .kernel_layout import C, W
from .lane_kernels import nearest_lane
from .polynomial_kernels import quintic
from .prediction import DECISION_PERIOD_S, LANE_CHANGE_S
from .prediction_kernels import FINITE, FORECAST_INPUTS
from .road import Road
from .sampler import (
    Candidates,
    SamplingConfig,
    poly_basis,
    sampled_targets,
    samples_into,
    time_grid,
)
from .types import Scene

# Treiber's highway parameters; braking up to the stop profiles' strongest
DRIVING_IDM = IDMParams(a_max=1.5, b=2.0, tau=1.2, s0=2.0, delta=4.0, a_clip=8.0)


@dataclass(frozen=True)
class DrivingCandidatesConfig:
    """Which extra candidates a driving planner proposes (SI)."""

    stop_decels_mps2: tuple[float, ...] = (2.0, 4.0, 6.0)
    idm_following: bool = True
    idm_mobil_reference: bool = True
    fallback_decel_mps2: float = 8.0
    lane_change_s: float = 3.0          # horizon of the quintic to the lane centre

    def __post_init__(self) -> None:
        if any(not (d > 0) for d in self.stop_decels_mps2) or not self.fallback_decel_mps2 > 0:
            raise ValueError("stop and fallback decelerations must be > 0")


def _ego_now(scene: Scene) -> tuple[float, float, float, float, float, float]:
    return (float(scene.ego_x[0]), float(scene.ego_vx[0]), float(scene.ego_ax[0]),
            float(scene.ego_y[0]), float(scene.ego_vy[0]), float(scene.ego_ay[0]))


def lane_centre_path(scene: Scene, road: Road, t: np.ndarray, lane_change_s: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(y, vy, ay) (S+1,) from the ego's lateral state to its own lane's centre over
    ``lane_change_s`` (then held); off every lane: the current y held."""
    _, _, _, y0, vy0, ay0 = _ego_now(scene)
    idx = int(road.lane_index(float(scene.ego_x[0]), y0))
    yc = float(road.centres[idx]) if idx >= 0 else y0
    T = min(float(lane_change_s), float(t[-1]))
    c = np.empty((1, 6))
    quintic(y0, vy0, ay0, yc, 0.0, 0.0, T, c[0])       # = sampler.quintic_lateral's row
    b0, b1, b2, after = _held_basis(T, t.tobytes())
    y, vy, ay = ((c @ b)[0] for b in (b0, b1, b2))
    vy[after], ay[after] = 0.0, 0.0
    return y, vy, ay


@functools.lru_cache(maxsize=16)
def _held_basis(T: float, t_bytes: bytes) -> tuple[np.ndarray, ...]:
    """The quintic's value/velocity/acceleration bases at min(t, T) (``sampler.poly_eval``'s,
    read-only) and the mask t > T, once per grid and lane-change time."""
    t = np.frombuffer(t_bytes)
    tt = np.minimum(t, T)
    out = tuple(poly_basis(tt, 6, k) for k in range(3)) + (t > T,)
    for a in out:
        a.flags.writeable = False
    return out


def braking_profile(x0: float, v0: float, decel: float, t: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, vx, ax) of a constant deceleration ``decel`` [m/s^2] from (x0, v0) to standstill."""
    v0 = max(v0, 0.0)
    t_stop = v0 / decel
    tt = np.minimum(t, t_stop)
    x = x0 + v0 * tt - 0.5 * decel * tt * tt
    vx = np.maximum(v0 - decel * t, 0.0)
    ax = np.where(t < t_stop, -decel, 0.0)
    return x, vx, ax


@njit(cache=True, nogil=True)
def idm_following_kernel(x0, v0, y, c, hw, nx, ny, nv, present, nlen, ego_length, dt,
                         v_desired, a_max, b, tau, s0, delta, a_clip, floor_dyn, xs, vs, acc):
    """IDM of the ego in the lane band (centre c, half-width hw) toward the nearest predicted
    vehicle ahead in it (neighbours (N, S+1)); explicit Euler, speed floored at 0. Into xs,
    vs, acc (S+1,)."""
    x, v = x0, max(v0, 0.0)
    xs[0], vs[0], acc[0] = x, v, 0.0
    for k in range(1, xs.shape[0]):
        gap, v_lead = math.inf, 0.0
        for i in range(nx.shape[0]):
            if present[i, k - 1] and abs(ny[i, k - 1] - c) <= hw and nx[i, k - 1] > x:
                g = nx[i, k - 1] - x - (nlen[i] + ego_length) / 2
                if g < gap:
                    gap, v_lead = g, nv[i, k - 1]
        a = idm_acceleration(v, max(v_desired, 0.1), gap, v_lead, a_max, b, tau, s0, delta,
                             a_clip, floor_dyn)
        a = max(a, -v / dt)
        x, v = x + v * dt + 0.5 * a * dt * dt, v + a * dt
        xs[k], vs[k], acc[k] = x, v, a


@njit(cache=True, nogil=True)
def stop_profiles_kernel(x0, v0, decels, t, xs, vs, acc):
    """``braking_profile`` of each deceleration (rows of xs, vs, acc (D, S+1)), the same
    expressions scalar by scalar."""
    v0 = max(v0, 0.0)
    for d in range(decels.shape[0]):
        decel = decels[d]
        t_stop = v0 / decel
        for k in range(t.shape[0]):
            tt = min(t[k], t_stop)
            xs[d, k] = x0 + v0 * tt - 0.5 * decel * tt * tt
            vs[d, k] = max(v0 - decel * t[k], 0.0)
            acc[d, k] = -decel if t[k] < t_stop else 0.0


@njit(cache=True, nogil=True)
def gradient_kernel(f, dt, out):
    """np.gradient(f, dt) of f (S+1 >= 2,): central differences inside, one-sided at the ends."""
    n = f.shape[0]
    out[0] = (f[1] - f[0]) / dt
    out[n - 1] = (f[n - 1] - f[n - 2]) / dt
    for k in range(1, n - 1):
        out[k] = (f[k + 1] - f[k - 1]) / (2.0 * dt)


def _lane_band(road: Road, x: float, y: float) -> tuple[float, float]:
    """(centre, half-width) [m] of the lane of (x, y); off every lane: y and 1.8 m."""
    idx = int(road.lane_index(x, y)) if road.lanes else -1
    return (float(road.centres[idx]), float(road.widths[idx]) / 2) if idx >= 0 else (y, 1.8)


def idm_following(scene: Scene, road: Road, t: np.ndarray, v_desired: float,
                  params: IDMParams = DRIVING_IDM, out: tuple[np.ndarray, ...] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, vx, ax) of IDM in the ego's lane toward the predicted leader (explicit Euler on
    the scene's grid; speed floored at 0); into ``out`` (three (S+1,) rows) when given."""
    x0, v0, _, y0, _, _ = _ego_now(scene)
    dt = float(t[1] - t[0]) if t.size > 1 else 0.1
    c, hw = _lane_band(road, x0, y0)
    xs, vs, acc = out if out is not None else (np.empty(t.size), np.empty(t.size),
                                               np.empty(t.size))
    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    idm_following_kernel(x0, v0, y0, c, hw, f64(scene.neighbour_x), f64(scene.neighbour_y),
                         f64(scene.neighbour_vx),
                         np.ascontiguousarray(scene.neighbour_present, np.bool_),
                         f64(scene.neighbour_length), float(scene.ego_length), dt,
                         float(v_desired), params.a_max, params.b, params.tau, params.s0,
                         params.delta, params.a_clip, bool(params.floor_dynamic_term), xs, vs,
                         acc)
    return xs, vs, acc


def _as_candidates(xs: list[np.ndarray], vxs: list[np.ndarray], axs: list[np.ndarray],
                   ys: list[np.ndarray], vys: list[np.ndarray], ays: list[np.ndarray],
                   t: np.ndarray) -> Candidates:
    M = len(xs)
    x, vx = np.array(xs), np.array(vxs)
    return Candidates(target_vx=vx[:, -1].copy(), target_y=np.array([y[-1] for y in ys]),
                      lateral=np.zeros(M, np.int8), t=t, x=x, y=np.array(ys), vx=vx,
                      vy=np.array(vys), ax=np.array(axs), ay=np.array(ays),
                      coeff_x=np.full((M, 5), np.nan), coeff_y=np.full((M, 6), np.nan))


def driving_candidates(scene: Scene, predicted: Scene, road: Road, t: np.ndarray,
                       v_desired: float, config: DrivingCandidatesConfig) -> Candidates:
    """The stop profiles, IDM following and (optionally) the IDM+MOBIL reference of the
    ego's state at step 0 of ``scene``, among the ``predicted`` neighbours, in that order
    (``driving_rows_kernel``: one compiled call besides the lane-centre path).

    The reference is ``baselines.idm_mobil_prediction`` (the paper's IDM and MOBIL, desired
    speed the driver's) among the predicted neighbours as non-reacting traffic: a simulation
    of its own, not a row of the prediction (there the neighbours react to a constant-velocity
    ego and are then bounded by their observed braking and drift)."""
    return _driving_set(None, scene, predicted, road, t, v_desired, config)


def with_driving_candidates(sampled: Candidates, scene: Scene, predicted: Scene, road: Road,
                            v_desired: float, config: DrivingCandidatesConfig) -> Candidates:
    """``concat_candidates(sampled, driving_candidates(scene, predicted, road, sampled.t,
    v_desired, config))`` in one allocation: the driving rows are computed in place after
    the sampled ones (the same bits)."""
    return _driving_set(sampled, scene, predicted, road, sampled.t, v_desired, config)


def propose(scene: Scene, predicted: Scene, road: Road, sampling: SamplingConfig,
            rng: np.random.Generator | None, v_desired: float,
            config: DrivingCandidatesConfig) -> Candidates:
    """``with_driving_candidates(sample_candidates(scene, road, sampling, rng), scene,
    predicted, road, v_desired, config)`` in one allocation: the sampled rows are written
    where the driving rows follow them (``sampler.samples_into``; the same bits)."""
    targets, lateral, is_human = sampled_targets(scene, road, sampling, rng)
    M0, t = targets.shape[1], time_grid(sampling)
    M = _n_driving(config)
    P = np.empty((6, M0 + M, t.size))            # x, vx, ax, y, vy, ay
    cx, cy = np.empty((M0 + M, 5)), np.empty((M0 + M, 6))
    cx[M0:], cy[M0:] = math.nan, math.nan
    samples_into(scene, targets[0], targets[1], sampling, P, cx, cy)
    _driving_rows(scene, predicted, road, t, v_desired, config, P, M0)
    target_vx, target_y = np.empty(M0 + M), np.empty(M0 + M)
    target_vx[:M0], target_y[:M0] = targets[0], targets[1]
    target_vx[M0:], target_y[M0:] = P[1, M0:, -1], P[3, M0:, -1]
    lat, human = np.zeros(M0 + M, np.int8), np.zeros(M0 + M, bool)
    lat[:M0], human[:M0] = lateral, is_human
    return Candidates(target_vx=target_vx, target_y=target_y, lateral=lat, t=t, x=P[0],
                      y=P[3], vx=P[1], vy=P[4], ax=P[2], ay=P[5], coeff_x=cx, coeff_y=cy,
                      is_human=human)


def _n_driving(config: DrivingCandidatesConfig) -> int:
    return len(config.stop_decels_mps2) + bool(config.idm_following) + \
        bool(config.idm_mobil_reference)


def _driving_set(sampled: Candidates | None, scene: Scene, predicted: Scene, road: Road,
                 t: np.ndarray, v_desired: float, config: DrivingCandidatesConfig
                 ) -> Candidates:
    M = _n_driving(config)
    M0 = 0 if sampled is None else len(sampled)
    P = np.empty((6, M0 + M, t.size))            # x, vx, ax, y, vy, ay
    if sampled is not None:
        for q, name in enumerate(("x", "vx", "ax", "y", "vy", "ay")):
            P[q, :M0] = getattr(sampled, name)
    _driving_rows(scene, predicted, road, t, v_desired, config, P, M0)
    target_vx, target_y = P[1, M0:, -1].copy(), P[3, M0:, -1].copy()
    lateral, no_x, no_y = np.zeros(M, np.int8), np.full((M, 5), np.nan), np.full((M, 6), np.nan)
    is_human = np.zeros(M, bool)
    if sampled is not None:
        cat = np.concatenate
        target_vx, target_y = cat([sampled.target_vx, target_vx]), \
            cat([sampled.target_y, target_y])
        lateral, no_x, no_y = cat([sampled.lateral, lateral]), cat([sampled.coeff_x, no_x]), \
            cat([sampled.coeff_y, no_y])
        is_human = cat([sampled.is_human, is_human])
    return Candidates(target_vx=target_vx, target_y=target_y, lateral=lateral, t=t, x=P[0],
                      y=P[3], vx=P[1], vy=P[4], ax=P[2], ay=P[5], coeff_x=no_x, coeff_y=no_y,
                      is_human=is_human)


def _driving_rows(scene: Scene, predicted: Scene, road: Road, t: np.ndarray,
                  v_desired: float, config: DrivingCandidatesConfig, P: np.ndarray, M0: int
                  ) -> None:
    """The driving candidates' rows M0.. of P (6, M0 + M, S+1): the lane-centre path and
    ``driving_rows_kernel``."""
    x0, v0 = float(scene.ego_x[0]), float(scene.ego_vx[0])
    y, vy, ay = lane_centre_path(scene, road, t, config.lane_change_s)
    P[3, M0:], P[4, M0:], P[5, M0:] = y, vy, ay
    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731 - no copy if so
    nx, ny, nv = f64(predicted.neighbour_x), f64(predicted.neighbour_y), \
        f64(predicted.neighbour_vx)
    if config.idm_mobil_reference and nx.shape[0] and nx.shape[1] < predicted.steps + 1:
        raise ValueError(f"fixed traffic has {nx.shape[1]} samples, need "
                         f"{predicted.steps + 1}")
    # the reference's speed now as the forecaster's entry takes it (max twice, in NumPy)
    v_ref = np.maximum(np.array([max(float(predicted.ego_vx[0]), 0.0)]), 0.0)
    p, dt_s = DRIVING_IDM, float(predicted.dt_s)
    bad = driving_rows_kernel(
        x0, v0, float(predicted.ego_x[0]), float(predicted.ego_vx[0]),
        float(predicted.ego_y[0]), _decels(config.stop_decels_mps2), t,
        float(t[1] - t[0]) if t.size > 1 else 0.1, nx, ny, nv,
        np.ascontiguousarray(predicted.neighbour_present, np.bool_),
        f64(predicted.neighbour_length), float(predicted.ego_length), road.lane_table,
        float(v_desired), p.a_max, p.b, p.tau, p.s0, p.delta, p.a_clip,
        bool(p.floor_dynamic_term), bool(config.idm_following),
        bool(config.idm_mobil_reference), v_ref, np.array([max(float(v_desired), 0.1)]),
        forecast_lanes(road), _REF_IDM, _REF_MOBIL, dt_s,
        max(1, int(round(LANE_CHANGE_S / dt_s))), max(1, int(round(DECISION_PERIOD_S / dt_s))),
        SCAN_UP_TO, P, M0)
    if bad != FINITE:
        raise ValueError(f"forecast_idm_mobil: {FORECAST_INPUTS[bad]} must be 1 finite values")


@functools.lru_cache(maxsize=8)
def _decels(decels: tuple[float, ...]) -> np.ndarray:
    """The stop profiles' decelerations as the kernel reads them (read-only, once each)."""
    out = np.asarray(decels, np.float64)
    out.flags.writeable = False
    return out


_REF_IDM, _REF_MOBIL = idm_args(BASELINE_IDM), mobil_args(PAPER_MOBIL)   # the kernel's form


@njit(cache=True, nogil=True)
def driving_rows_kernel(x0, v0, f_x0, f_v0, f_y0, decels, t, dt, nx, ny, nv, present, nlen,
                        ego_length, lanes, v_desired, a_max, b, tau, s0, delta, a_clip,
                        floor_dyn, following, reference, v_ref, v0_ref, flanes, ip, mp, dt_s,
                        n_lc, period, scan_up_to, P, r0) -> int:
    """The longitudinal rows (and the reference's lateral ones) of ``driving_candidates``
    into P (6, >= r0 + M, S+1) from row r0 on (x, vx, ax, y, vy, ay; y, vy, ay hold the
    lane-centre path; the rows before r0 are not touched): the stop
    profiles of the ego at (x0, v0); IDM following (``idm_following``) from the predicted
    scene's ego (f_x0, f_v0, f_y0) in its lane's band; the IDM+MOBIL reference
    (``_idm_mobil_reference``: ``prediction.idm_mobil_forecast`` among the predicted
    neighbours as fixed traffic) from v_ref at desired speed v0_ref, its lateral rows its own
    only when it ends in another lane, differentiated as np.gradient. Returns FINITE, or the
    index in FORECAST_INPUTS of the reference's first non-finite input (nothing written for
    it then)."""
    n_stop = decels.shape[0]
    stop_profiles_kernel(x0, v0, decels, t, P[0, r0:], P[1, r0:], P[2, r0:])
    r = r0 + n_stop
    if following:
        q = nearest_lane(f_x0, f_y0, lanes, None)
        c, hw = (lanes[C, q], lanes[W, q] / 2) if q >= 0 else (f_y0, 1.8)
        idm_following_kernel(f_x0, f_v0, f_y0, c, hw, nx, ny, nv, present, nlen, ego_length, dt,
                             v_desired, a_max, b, tau, s0, delta, a_clip, floor_dyn, P[0, r],
                             P[1, r], P[2, r])
        r += 1
    if not reference:
        return FINITE
    ex, ey = np.array([f_x0]), np.array([f_y0])
    length = np.array([ego_length])
    for what, a in enumerate((ex, ey, v_ref, length, v0_ref)):
        if not math.isfinite(a[0]):
            return what
    N, S1 = nx.shape[0], P.shape[2]
    fp = np.empty((N, S1), np.bool_)           # present where the log is finite
    for i in range(N):
        for k in range(S1):
            fp[i, k] = math.isfinite(nx[i, k]) and math.isfinite(ny[i, k]) and present[i, k]
    X, Y, V, VY = np.empty((1, S1)), np.empty((1, S1)), np.empty((1, S1)), np.empty((1, S1))
    lane, n_changes = np.empty((1, S1), np.int64), np.zeros(1, np.int64)
    forecast_kernel(ex, ey, v_ref, v0_ref, length, np.zeros(1, np.bool_), True, nx, ny, nv, fp,
                    nlen, flanes, ip, mp, dt_s, n_lc, period, True, scan_up_to, X, Y, V, VY,
                    lane, n_changes)
    for k in range(S1):
        P[0, r, k] = X[0, k]
    same = nearest_lane(X[0, S1 - 1], Y[0, S1 - 1], lanes, None) == \
        nearest_lane(X[0, 0], Y[0, 0], lanes, None)
    if not same:
        for k in range(S1):
            P[3, r, k] = Y[0, k]
    gradient_kernel(P[0, r], dt, P[1, r])
    gradient_kernel(P[1, r], dt, P[2, r])
    if not same:
        gradient_kernel(P[3, r], dt, P[4, r])
        gradient_kernel(P[4, r], dt, P[5, r])
    return FINITE


def fallback_candidate(scene: Scene, road: Road, t: np.ndarray,
                       config: DrivingCandidatesConfig) -> Candidates:
    """The emergency fallback: the strongest braking, in the lane."""
    y, vy, ay = lane_centre_path(scene, road, t, config.lane_change_s)
    x, vx, ax = braking_profile(float(scene.ego_x[0]), float(scene.ego_vx[0]),
                                config.fallback_decel_mps2, t)
    return _as_candidates([x], [vx], [ax], [y], [vy], [ay], t)



def concat_candidates(a: Candidates, b: Candidates) -> Candidates:
    """The candidates of a, then those of b (same time grid)."""
    if a.t.shape != b.t.shape:
        raise ValueError(f"candidates on {a.t.size} and {b.t.size} samples")
    cat = lambda n: np.concatenate([getattr(a, n), getattr(b, n)])  # noqa: E731
    return Candidates(**{n: cat(n) for n in ("target_vx", "target_y", "lateral", "x", "y", "vx",
                                             "vy", "ax", "ay", "coeff_x", "coeff_y",
                                             "is_human")}, t=a.t)
