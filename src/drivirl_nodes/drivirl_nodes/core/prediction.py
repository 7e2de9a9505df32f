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
import math

import numpy as np

from .environment import WorldStart
from .features import FLOW_AHEAD_M
from .forecast_leaders import SCAN_UP_TO
from .forecasting import forecast_lanes, idm_args, mobil_args
from .idm import BASELINE_IDM, PAPER_MOBIL
from .prediction_kernels import (  # noqa: F401 - the thresholds are re-exported
    BRAKING_MPS2,
    DRIFT_MPS,
    DRIFT_S,
    FINITE,
    FORECAST_INPUTS,
    forecast_bounded,
    observed_kernel,
)
from .road import Road
from .types import Scene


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
    return _observed(scene, start, range_m, range_m if behind_m is None else behind_m)[0]


def _observed(scene: Scene, start: WorldStart | None, ahead_m: float, behind_m: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """(keep (N,) as ``observed_now``, (5, K) the kept neighbours' x, y, vx, vy [m, m/s] and
    acceleration [m/s^2] now): the log's step 0 (non-finite values as np.nan_to_num makes
    them; acceleration 0 where unknown), or the running world's simulated state of an
    overridden vehicle (holding its lane: vy 0)."""
    n = scene.n_neighbours
    keep, now = np.empty(n, np.bool_), np.empty((5, n))
    ax0 = scene.neighbour_ax0
    if start is None:
        o, start_x = np.zeros(n, np.bool_), np.zeros(n)
    else:
        o = np.ascontiguousarray(start.overridden, np.bool_)
        start_x = np.ascontiguousarray(start.x_m, np.float64)
    k = observed_kernel(scene.neighbour_present, scene.neighbour_x, scene.neighbour_y,
                        scene.neighbour_vx, scene.neighbour_vy,
                        start_x if ax0 is None else np.ascontiguousarray(ax0, np.float64),
                        ax0 is not None, o, start_x,
                        float(scene.ego_x[0]) if start is None else float(start.ego_x_m),
                        float(ahead_m), float(behind_m), keep, now)
    now = now[:, :k]
    if start is not None and o.any():
        x, y, vx, vy, a = now
        o = o[keep]
        x[o] = np.asarray(start.x_m)[keep][o]
        y[o] = np.asarray(start.y_m)[keep][o]
        vx[o] = (np.asarray(start.v_mps) * np.cos(start.heading_rad))[keep][o]
        vy[o] = 0.0
        a[o] = np.asarray(start.accel_mps2)[keep][o]
    return keep, now


def subset_start(start: WorldStart | None, keep: np.ndarray, ego: tuple[float, ...]
                  ) -> WorldStart:
    """The world start restricted to the kept neighbours (no overridden ones in open loop)."""
    n = int(keep.sum())
    if start is None:
        return WorldStart(*ego, np.zeros(n, bool), *np.zeros((10, n)))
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
    pred, keep, ego = predicted_parts(scene, start, road, prediction, range_m)
    return pred, subset_start(start, keep, ego)


def predicted_parts(scene: Scene, start: WorldStart | None, road: Road,
                    prediction: Prediction, range_m: float | None
                    ) -> tuple[Scene, np.ndarray, tuple[float, float, float, float]]:
    """``predicted_scene``'s scene (not ``oracle``), which neighbours it kept (N,) and the
    ego's (x, y, heading, speed) [m, rad, m/s] its world starts from: the parts a planner
    needs without the world start's arrays (``subset_start`` makes those)."""
    if start is None:
        evx, evy = scene.ego_vx[0], scene.ego_vy[0]
        v_ego = float(np.hypot(evx, evy))        # NumPy's (the C library's), not math.hypot's
        ego = (float(scene.ego_x[0]), float(scene.ego_y[0]), math.atan2(evy, evx), v_ego)
    else:
        v_ego = float(start.ego_speed_mps)
        ego = (start.ego_x_m, start.ego_y_m, start.ego_heading_rad, start.ego_speed_mps)
    ahead, behind = interaction_range(v_ego, scene.steps * scene.dt_s) if range_m is None \
        else (range_m, range_m)
    keep, (x0, y0, vx0, vy0, ax0) = _observed(scene, start, ahead, behind)
    ids = scene.neighbour_ids[keep]
    L, W = scene.neighbour_length[keep], scene.neighbour_width[keep]
    steps, dt = scene.steps, scene.dt_s
    ego_vx = ego[3] * math.cos(ego[2])
    idm = prediction != Prediction.CONSTANT_VELOCITY and ids.size > 0
    fx, fy, fvx, vy = np.empty((4, ids.size, steps + 1))
    lengths = np.ascontiguousarray(L, np.float64)
    bad = forecast_bounded(x0, y0, vx0, vy0, ax0, lengths, float(ego[0]), float(ego[1]),
                           float(ego_vx), float(scene.ego_length), idm, forecast_lanes(road),
                           _IDM_ARGS, _MOBIL_ARGS, float(dt),
                           max(1, int(round(LANE_CHANGE_S / dt))),
                           max(1, int(round(DECISION_PERIOD_S / dt))), SCAN_UP_TO, fx, fy, fvx,
                           vy)
    if bad != FINITE:
        raise ValueError(f"forecast_idm_mobil: {FORECAST_INPUTS[bad]} must be {ids.size} "
                         f"finite values")
    out = _replaced(scene, scene_id=f"{scene.scene_id}+predicted-{prediction.value}",
                    neighbour_ids=ids, neighbour_x=fx, neighbour_y=fy, neighbour_vx=fvx,
                    neighbour_vy=vy, neighbour_present=np.ones(fx.shape, bool),
                    neighbour_lane=np.zeros(fx.shape, scene.neighbour_lane.dtype),
                    neighbour_length=L, neighbour_width=W, neighbour_ax0=ax0.copy())
    return out, keep, ego


_IDM_ARGS, _MOBIL_ARGS = idm_args(BASELINE_IDM), mobil_args(PAPER_MOBIL)   # the kernel's form


def _replaced(obj, **changes):
    """``dataclasses.replace(obj, **changes)`` of a frozen dataclass without ``__post_init__``
    (the same object: every field copied, then the changed ones), without re-running its
    generated ``__init__`` field by field (a Scene has thirty)."""
    new = object.__new__(type(obj))
    new.__dict__.update(obj.__dict__)
    new.__dict__.update(changes)
    return new


LANE_CHANGE_S, DECISION_PERIOD_S = 3.0, 1.0    # the forecaster's defaults
