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

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .baselines import idm_mobil_prediction
from .idm import IDMParams
from .idm import acceleration as idm_acceleration
from .road import Road
from .sampler import Candidates, poly_eval, quintic_lateral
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
    c = quintic_lateral(y0, vy0, ay0, yc, 0.0, 0.0, T)
    tt = np.minimum(t, T)
    y, vy, ay = (poly_eval(c, tt, k)[0] for k in range(3))
    vy[t > T], ay[t > T] = 0.0, 0.0
    return y, vy, ay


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


def _lane_band(road: Road, x: float, y: float) -> tuple[float, float]:
    """(centre, half-width) [m] of the lane of (x, y); off every lane: y and 1.8 m."""
    idx = int(road.lane_index(x, y)) if road.lanes else -1
    return (float(road.centres[idx]), float(road.widths[idx]) / 2) if idx >= 0 else (y, 1.8)


def idm_following(scene: Scene, road: Road, t: np.ndarray, v_desired: float,
                  params: IDMParams = DRIVING_IDM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, vx, ax) of IDM in the ego's lane toward the predicted leader (explicit Euler on
    the scene's grid; speed floored at 0)."""
    x0, v0, _, y0, _, _ = _ego_now(scene)
    dt = float(t[1] - t[0]) if t.size > 1 else 0.1
    c, hw = _lane_band(road, x0, y0)
    xs, vs, acc = np.empty(t.size), np.empty(t.size), np.empty(t.size)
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
    ego's state at step 0 of ``scene``, among the ``predicted`` neighbours."""
    x0, v0 = float(scene.ego_x[0]), float(scene.ego_vx[0])
    y, vy, ay = lane_centre_path(scene, road, t, config.lane_change_s)
    X, VX, AX, Y, VY, AY = [], [], [], [], [], []

    def add(x, vx, ax, yy=y, vyy=vy, ayy=ay):
        for lst, a in zip((X, VX, AX, Y, VY, AY), (x, vx, ax, yy, vyy, ayy)):
            lst.append(np.asarray(a, float))

    for d in config.stop_decels_mps2:
        add(*braking_profile(x0, v0, d, t))
    if config.idm_following:
        add(*idm_following(predicted, road, t, v_desired))
    if config.idm_mobil_reference:
        xm, ym = idm_mobil_prediction(predicted, road, v0=max(v_desired, 0.1))
        dt = float(t[1] - t[0])
        vxm, vym = np.gradient(xm, dt), np.gradient(ym, dt)
        add(xm, vxm, np.gradient(vxm, dt), ym, vym, np.gradient(vym, dt))
    return _as_candidates(X, VX, AX, Y, VY, AY, t)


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
