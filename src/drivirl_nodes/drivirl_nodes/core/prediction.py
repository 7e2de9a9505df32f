"""Honest prediction of the neighbours for a closed-loop planner (the "predict" stage).

A planner that drives must not read the neighbours' logged future. From a planning scene
(the neighbours' log over the horizon, the running world's overridden vehicles) this module
keeps only what is observable *now*: the vehicles present at step 0 (or overridden, their
simulated state) within ``range_m`` of the ego, with their state at step 0; vehicles not yet
seen are unknown. Their future comes from the forecaster (``core.forecasting``): IDM + MOBIL
jointly (default; the ego takes part as a constant-velocity vehicle, so its followers do not
drive through it) or constant velocity. ``oracle`` returns the scene as it is (the logged
future): an upper bound, labelled as such, never a default for driving.

A vehicle observed drifting sideways (lateral speed beyond ``DRIFT_MPS``) whose forecast keeps
its lateral position drifts on for ``DRIFT_S``. IDM's desired speed of a vehicle is its speed
now, plus what its observed acceleration adds over the horizon when it accelerates (traffic
leaving a jam is not predicted to stay in it).
A vehicle observed braking (its estimated acceleration now, ``Scene.neighbour_ax0``, below
``-BRAKING_MPS2``) is not trusted to stop braking: its predicted position is at most that of
braking on at the same rate to standstill (a leader braking hard is then foreseen, not
discovered a second later).

The predicted scene has every kept neighbour present at every step, so the environment
model rolls the candidates out among the predicted vehicles (they still react to the ego
through the IDM override chain, as any forecast scene does).
"""
from __future__ import annotations

import enum
import functools
import math
from dataclasses import replace

import numpy as np

from .environment import WorldStart
from .features import FLOW_AHEAD_M
from .forecasting import (
    forecast_constant_velocity,
    forecast_kernel,
    forecast_lanes,
    idm_args,
    mobil_args,
)
from .idm import BASELINE_IDM, PAPER_MOBIL, IDMParams, MOBILParams
from .road import Road
from .types import Scene

BRAKING_MPS2 = 0.5     # an observed deceleration beyond this is extrapolated
DRIFT_MPS, DRIFT_S = 0.3, 2.0   # an observed lateral speed beyond this goes on this long


class Prediction(enum.StrEnum):
    """How a planner predicts the neighbours: IDM+MOBIL or constant velocity from their state
    now, or the logged future (``oracle``: an upper bound, not a deployable planner). The
    values are the model names of the driver registry (``core.drivers``): one name per model."""

    IDM_MOBIL = "idm_mobil"
    CONSTANT_VELOCITY = "constant_velocity"
    ORACLE = "oracle"


def observed_accel(ax_rows: np.ndarray, k: np.ndarray, slot: np.ndarray, n: int,
                   overridden: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """(n,) acceleration now [m/s^2] of a planning scene's neighbours (``Scene.neighbour_ax0``):
    the log's (the source's state filter) for the rows logged at step 0 (``ax_rows`` at grid
    steps ``k``, neighbour slots ``slot``), an overridden vehicle's simulated IDM acceleration,
    NaN for the others (not observed now)."""
    out = np.full(n, np.nan)
    now = k == 0
    out[slot[now]] = ax_rows[now]
    out[overridden] = accel[overridden]
    return out


def observed_now(scene: Scene, start: WorldStart | None, range_m: float,
                 behind_m: float | None = None) -> np.ndarray:
    """(N,) bool: neighbours observable at step 0 (logged present there, or overridden in the
    running world) whose centre is at most ``range_m`` [m] ahead of the ego along x and at most
    ``behind_m`` (default ``range_m``) behind it."""
    present = np.asarray(scene.neighbour_present[:, 0], bool) & np.isfinite(scene.neighbour_x[:, 0])
    x0 = np.where(present, scene.neighbour_x[:, 0], np.nan)
    if start is not None:
        o = np.asarray(start.overridden, bool)
        present = present | o
        x0 = np.where(o, start.x_m, x0)
    ex = float(scene.ego_x[0]) if start is None else float(start.ego_x_m)
    behind = range_m if behind_m is None else behind_m
    with np.errstate(invalid="ignore"):
        return present & (x0 - ex <= range_m) & (ex - x0 <= behind)


def _state_now(scene: Scene, start: WorldStart | None, keep: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, vx, vy) [m, m, m/s, m/s] of the kept neighbours at step 0 (non-finite values as
    np.nan_to_num makes them): the log's state, or the running world's simulated state of an
    overridden vehicle (holding its lane: vy 0)."""
    now = np.array((scene.neighbour_x[:, 0], scene.neighbour_y[:, 0], scene.neighbour_vx[:, 0],
                    scene.neighbour_vy[:, 0]), dtype=float)[:, keep]
    x, y, vx, vy = np.nan_to_num(now, copy=False)
    if start is not None:
        o = np.asarray(start.overridden, bool)[keep]
        x[o] = np.asarray(start.x_m)[keep][o]
        y[o] = np.asarray(start.y_m)[keep][o]
        vx[o] = (np.asarray(start.v_mps) * np.cos(start.heading_rad))[keep][o]
        vy[o] = 0.0
    return x, y, vx, vy


def _subset_start(start: WorldStart | None, keep: np.ndarray, ego: tuple[float, ...]
                  ) -> WorldStart:
    """The world start restricted to the kept neighbours (no overridden ones in open loop)."""
    n = int(keep.sum())
    if start is None:
        z = np.zeros(n)
        return WorldStart(*ego, np.zeros(n, bool), *(z.copy() for _ in range(10)))
    pick = lambda a: np.asarray(a)[keep].copy()  # noqa: E731
    return WorldStart(
        start.ego_x_m, start.ego_y_m, start.ego_heading_rad, start.ego_speed_mps,
        pick(start.overridden), pick(start.x_m), pick(start.y_m), pick(start.v_mps),
        pick(start.heading_rad), pick(start.accel_mps2), pick(start.v0_mps),
        pick(start.hold_centre_m), pick(start.hold_half_width_m), pick(start.band_centre_m),
        pick(start.band_half_width_m))


def interaction_range(v_ego_mps: float, horizon_s: float) -> tuple[float, float]:
    """(ahead, behind) [m] within which a vehicle observed now can interact with the ego over
    the horizon: ahead 20 m + 0.8 horizon x the ego's speed (what it covers while braking to a
    stop at the strongest stop profile takes less), behind 40 m (a vehicle 8 m/s faster
    closes that in 5 s)."""
    return 20.0 + 0.8 * horizon_s * max(v_ego_mps, 0.0), 40.0


def observed_range_m(v_ego_mps: float, horizon_s: float) -> float:
    """|x| distance [m] from the ego within which a closed-loop planning scene holds every
    vehicle observed now: the interaction range ahead, at least the road-flow reach
    (``features.FLOW_AHEAD_M``, what the desired-speed fallback reads)."""
    return max(interaction_range(v_ego_mps, horizon_s)[0], FLOW_AHEAD_M)


def predicted_scene(scene: Scene, start: WorldStart | None, road: Road,
                    prediction: Prediction | str = Prediction.IDM_MOBIL,
                    range_m: float | None = None) -> tuple[Scene, WorldStart | None]:
    """(scene, world start) the planner rolls its candidates out in: the neighbours observed
    now within ``range_m`` [m] (default ``interaction_range``), predicted over the horizon by
    ``prediction`` (see the module docstring). ``oracle`` returns the inputs unchanged."""
    prediction = Prediction(prediction)
    if prediction == Prediction.ORACLE:
        return scene, start
    v_ego = float(np.hypot(scene.ego_vx[0], scene.ego_vy[0])) if start is None else \
        float(start.ego_speed_mps)
    ahead, behind = interaction_range(v_ego, scene.steps * scene.dt_s) if range_m is None \
        else (range_m, range_m)
    keep = observed_now(scene, start, ahead, behind)
    ids = scene.neighbour_ids[keep]
    x0, y0, vx0, vy0 = _state_now(scene, start, keep)
    ax0 = _ax_now(scene, start, keep)
    L, W = scene.neighbour_length[keep], scene.neighbour_width[keep]
    steps, dt = scene.steps, scene.dt_s
    if start is None:
        ego = (float(scene.ego_x[0]), float(scene.ego_y[0]),
               math.atan2(scene.ego_vy[0], scene.ego_vx[0]), float(np.hypot(scene.ego_vx[0],
                                                                          scene.ego_vy[0])))
    else:
        ego = (start.ego_x_m, start.ego_y_m, start.ego_heading_rad, start.ego_speed_mps)
    ego_vx = ego[3] * math.cos(ego[2])
    if prediction == Prediction.CONSTANT_VELOCITY or ids.size == 0:
        fc = forecast_constant_velocity(ids, x0, y0, vx0, L, W, road, steps=steps, dt_s=dt)
        fcx, fcy, fcvx, fcvy = fc.x, fc.y, fc.vx, fc.vy
    else:
        t = _grid(steps, dt)
        fixed = np.empty((3, 1, steps + 1))             # the ego at constant velocity
        fixed[0, 0] = ego[0] + ego_vx * t
        fixed[1, 0], fixed[2, 0] = ego[1], ego_vx
        v = np.maximum(vx0, 0.0)
        v0 = v + np.clip(ax0, 0.0, None) * steps * dt
        fcx, fcy, fcvx, fcvy = idm_mobil_forecast(
            x0, y0, v, v0, L, fixed[0], fixed[1], fixed[2], None,
            np.array([float(scene.ego_length)]), road, steps, dt)
    fx, fvx = _braking_bound(fcx, fcvx, x0, vx0, ax0, dt)
    fy, vy = _lateral_drift(fcy, fcvy, vy0, dt)
    out = replace(scene, scene_id=f"{scene.scene_id}+predicted-{prediction.value}",
                  neighbour_ids=ids, neighbour_x=fx, neighbour_y=fy, neighbour_vx=fvx,
                  neighbour_vy=vy, neighbour_present=np.ones(fx.shape, bool),
                  neighbour_lane=np.zeros(fx.shape, scene.neighbour_lane.dtype),
                  neighbour_length=L.copy(), neighbour_width=W.copy(),
                  neighbour_ax0=ax0.copy())
    return out, _subset_start(start, keep, ego)


@functools.lru_cache(maxsize=8)
def _grid(steps: int, dt: float) -> np.ndarray:
    """The sample times (S+1,) [s] (read-only, once per grid)."""
    t = np.arange(steps + 1) * dt
    t.flags.writeable = False
    return t


def idm_mobil_forecast(x0: np.ndarray, y0: np.ndarray, v: np.ndarray, v_desired: np.ndarray,
                       length: np.ndarray, fixed_x: np.ndarray, fixed_y: np.ndarray,
                       fixed_vx: np.ndarray, fixed_present: np.ndarray | None,
                       fixed_length: np.ndarray, road: Road, steps: int, dt_s: float,
                       idm: IDMParams = BASELINE_IDM, mobil: MOBILParams = PAPER_MOBIL
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, vx, vy) (n, S+1) of ``forecasting.forecast_idm_mobil`` (lane changes over 3 s,
    MOBIL every 1 s, the HOV rule of step 0) for inputs already in its form: (n,) float
    states, (F, >= S+1) fixed traffic; the planning cycle's two forecasts without the general
    entry's conversions. Non-finite vehicle states: ValueError, as there."""
    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731 - no copy if so
    x0, y0, length, v_desired = f64(x0), f64(y0), f64(length), f64(v_desired)
    v = np.maximum(f64(v), 0.0)
    n = x0.shape[0]
    states = (("x", x0), ("y", y0), ("vx", v), ("length", length), ("v0", v_desired))
    if any(a.shape != (n,) for _, a in states) or \
            not np.isfinite(np.concatenate([a for _, a in states])).all():
        bad = next(k for k, a in states if a.shape != (n,) or not np.all(np.isfinite(a)))
        raise ValueError(f"forecast_idm_mobil: {bad} must be {n} finite values")
    if fixed_x.shape[0]:
        fx, fy, fv = f64(fixed_x), f64(fixed_y), f64(fixed_vx)
        fp = np.isfinite(fx) & np.isfinite(fy)
        if fixed_present is not None:
            fp &= np.asarray(fixed_present, bool)
        if fx.shape[1] < steps + 1:
            raise ValueError(f"fixed traffic has {fx.shape[1]} samples, need {steps + 1}")
        flen = f64(fixed_length).reshape(-1)
    else:
        fx = fy = fv = np.empty((0, steps + 1))
        fp, flen = np.empty((0, steps + 1), bool), np.empty(0)
    X, Y, V, VY = (np.empty((n, steps + 1)) for _ in range(4))
    lane, n_changes = np.empty((n, steps + 1), np.int64), np.zeros(n, np.int64)
    forecast_kernel(x0, y0, v, v_desired, length, np.zeros(n, bool), True, fx, fy, fv,
                    np.ascontiguousarray(fp), flen, forecast_lanes(road), idm_args(idm),
                    mobil_args(mobil), float(dt_s), max(1, int(round(LANE_CHANGE_S / dt_s))),
                    max(1, int(round(DECISION_PERIOD_S / dt_s))), True, X, Y, V, VY, lane,
                    n_changes)
    return X, Y, V, VY


LANE_CHANGE_S, DECISION_PERIOD_S = 3.0, 1.0    # the forecaster's defaults


def _ax_now(scene: Scene, start: WorldStart | None, keep: np.ndarray) -> np.ndarray:
    """(K,) acceleration now [m/s^2] of the kept neighbours (0 where unknown)."""
    a = np.zeros(int(keep.sum())) if scene.neighbour_ax0 is None else \
        np.nan_to_num(np.asarray(scene.neighbour_ax0, float)[keep])
    if start is not None:
        o = np.asarray(start.overridden, bool)[keep]
        a[o] = np.asarray(start.accel_mps2)[keep][o]
    return a


def _lateral_drift(y: np.ndarray, vy: np.ndarray, vy0: np.ndarray, dt: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(y, vy) (K, S+1): a vehicle observed drifting sideways (|vy now| > DRIFT_MPS) whose
    forecast keeps its lateral position goes on drifting for DRIFT_S (a vehicle edging into
    the ego's lane is foreseen); a forecast lane change is kept as it is."""
    drift = (np.abs(vy0) > DRIFT_MPS) & (np.abs(y[:, -1] - y[:, 0]) < 0.1)
    if not drift.any():
        return y, vy
    t = _grid(y.shape[1] - 1, dt)
    t_drift, drifting = np.minimum(t, DRIFT_S), t < DRIFT_S
    y, vy = y.copy(), vy.copy()
    for i in np.flatnonzero(drift).tolist():     # a few vehicles: row by row
        y[i] = y[i, 0] + vy0[i] * t_drift
        vy[i] = np.where(drifting, vy0[i], 0.0)
    return y, vy


def _braking_bound(x: np.ndarray, vx: np.ndarray, x0: np.ndarray, v0: np.ndarray,
                   a0: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(x, vx) (K, S+1): the forecast, capped by braking on at the observed rate to a stop
    for the vehicles observed braking harder than BRAKING_MPS2."""
    brake = a0 < -BRAKING_MPS2
    if not brake.any():
        return x, vx
    t = np.arange(x.shape[1]) * dt
    b = -a0[brake, None]
    v = np.maximum(v0[brake, None], 0.0)
    tt = np.minimum(t[None, :], v / b)
    xb = x0[brake, None] + v * tt - 0.5 * b * tt * tt
    vb = np.maximum(v - b * t[None, :], 0.0)
    x, vx = x.copy(), vx.copy()
    cap = xb < x[brake]
    x[brake] = np.where(cap, xb, x[brake])
    vx[brake] = np.where(cap, vb, vx[brake])
    return x, vx
