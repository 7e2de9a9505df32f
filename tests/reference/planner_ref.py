"""Reference driving planning cycle (the straightforward form of ``core.planner.plan`` before
its cost was cut), for the equivalence test and the benchmark.

Every stage as it was first written, in NumPy around the compiled kernels that did not change
(the forecaster, the rollout with its eight features, the IDM following and safety kernels):
predict (``predicted_scene``), propose (the sampler, then the stop / IDM / IDM+MOBIL
candidates, concatenated), roll out, the extended features from the rollout's per-step
columns, the reward, the safety layer on broadcast views of the predicted scene, and the
Boltzmann choice (scipy's log-sum-exp). ``core.planner.plan`` must choose the same candidate
and the same trajectory on every scene.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from drivirl_nodes.core.baselines import idm_mobil_prediction
from drivirl_nodes.core.driving_candidates import (
    DRIVING_IDM,
    DrivingCandidatesConfig,
    idm_following_kernel,
)
from drivirl_nodes.core.environment import EnvironmentConfig, Rollout, WorldStart, rollout
from drivirl_nodes.core.features import (
    FEATURES,
    FLOW_AHEAD_M,
    FeatureContext,
    desired_speed_estimate,
)
from drivirl_nodes.core.forecasting import (
    FixedTraffic,
    forecast_constant_velocity,
    forecast_idm_mobil,
)
from drivirl_nodes.core.planner import DrivingConfig, Plan
from drivirl_nodes.core.prediction import (
    BRAKING_MPS2,
    DRIFT_MPS,
    DRIFT_S,
    Prediction,
)
from drivirl_nodes.core.reward import RewardWeights, probabilities, rewards
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.safety import (
    FALLBACK_TIER,
    SafetyAssessment,
    SafetyConfig,
    SafetyMode,
    assess_kernel,
    kernel_thresholds,
    select,
)
from drivirl_nodes.core.sampler import (
    Candidates,
    SamplingConfig,
    poly_eval,
    quintic_lateral,
    sample_candidates,
)
from drivirl_nodes.core.traits import JAM_SPACING_M, POPULATION_HEADWAY_S
from drivirl_nodes.core.types import LANE_WIDTH_M, Scene

EXTENDED_NAMES = ("speed_shortfall", "speed_shortfall_end", "flow_speed_deviation",
                  "headway_shortfall")


def lane_flow_speed(scene, road, *, road_flow=False):
    """``features.lane_flow_speed`` as first written (NumPy masks and np.median)."""
    x, y = float(scene.ego_x[0]), float(scene.ego_y[0])
    idx = int(road.lane_index(x, y)) if road.lanes else -1
    c, hw = (float(road.centres[idx]), float(road.widths[idx]) / 2) if idx >= 0 else (y, 1.8)
    nx, ny, nv = scene.neighbour_x[:, 0], scene.neighbour_y[:, 0], scene.neighbour_vx[:, 0]
    with np.errstate(invalid="ignore"):
        ok = np.asarray(scene.neighbour_present[:, 0], bool) & np.isfinite(nv)
        ok &= (np.abs(nx - x) <= FLOW_AHEAD_M) if road_flow else \
            (np.abs(ny - c) <= hw) & (nx > x) & (nx - x <= FLOW_AHEAD_M)
    return float(np.median(nv[ok])) if ok.any() else math.nan


# ---- predict -----------------------------------------------------------------------------------
def observed_now(scene, start, range_m, behind_m=None):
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


def interaction_range(v_ego_mps, horizon_s):
    return 20.0 + 0.8 * horizon_s * max(v_ego_mps, 0.0), 40.0


def _state_now(scene, start, keep):
    x = np.nan_to_num(scene.neighbour_x[keep, 0]).astype(float)
    y = np.nan_to_num(scene.neighbour_y[keep, 0]).astype(float)
    vx = np.nan_to_num(scene.neighbour_vx[keep, 0]).astype(float)
    if start is not None:
        o = np.asarray(start.overridden, bool)[keep]
        x[o] = np.asarray(start.x_m)[keep][o]
        y[o] = np.asarray(start.y_m)[keep][o]
        vx[o] = (np.asarray(start.v_mps) * np.cos(start.heading_rad))[keep][o]
    return x, y, vx


def _subset_start(start, keep, ego):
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


def _ax_now(scene, start, keep):
    a = np.zeros(int(keep.sum())) if scene.neighbour_ax0 is None else \
        np.nan_to_num(np.asarray(scene.neighbour_ax0, float)[keep])
    if start is not None:
        o = np.asarray(start.overridden, bool)[keep]
        a[o] = np.asarray(start.accel_mps2)[keep][o]
    return a


def _vy_now(scene, start, keep):
    vy = np.nan_to_num(np.asarray(scene.neighbour_vy[keep, 0], float))
    if start is not None:
        vy[np.asarray(start.overridden, bool)[keep]] = 0.0
    return vy


def _lateral_drift(y, vy, vy0, dt):
    drift = (np.abs(vy0) > DRIFT_MPS) & (np.abs(y[:, -1] - y[:, 0]) < 0.1)
    if not drift.any():
        return y, vy
    t = np.arange(y.shape[1]) * dt
    y, vy = y.copy(), vy.copy()
    y[drift] = y[drift, :1] + vy0[drift, None] * np.minimum(t, DRIFT_S)[None, :]
    vy[drift] = np.where(t[None, :] < DRIFT_S, vy0[drift, None], 0.0)
    return y, vy


def _braking_bound(x, vx, x0, v0, a0, dt):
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


def predicted_scene(scene: Scene, start: WorldStart | None, road: Road,
                    prediction: Prediction | str = Prediction.IDM_MOBIL,
                    range_m: float | None = None) -> tuple[Scene, WorldStart | None]:
    prediction = Prediction(prediction)
    if prediction == Prediction.ORACLE:
        return scene, start
    v_ego = float(np.hypot(scene.ego_vx[0], scene.ego_vy[0])) if start is None else \
        float(start.ego_speed_mps)
    ahead, behind = interaction_range(v_ego, scene.steps * scene.dt_s) if range_m is None \
        else (range_m, range_m)
    keep = observed_now(scene, start, ahead, behind)
    ids = scene.neighbour_ids[keep]
    x0, y0, vx0 = _state_now(scene, start, keep)
    L, W = scene.neighbour_length[keep], scene.neighbour_width[keep]
    steps, dt = scene.steps, scene.dt_s
    if start is None:
        ego = (float(scene.ego_x[0]), float(scene.ego_y[0]),
               math.atan2(scene.ego_vy[0], scene.ego_vx[0]), float(np.hypot(scene.ego_vx[0],
                                                                          scene.ego_vy[0])))
    else:
        ego = (start.ego_x_m, start.ego_y_m, start.ego_heading_rad, start.ego_speed_mps)
    ego_vx = ego[3] * math.cos(ego[2])
    if prediction != Prediction.IDM_MOBIL or ids.size == 0:
        fc = forecast_constant_velocity(ids, x0, y0, vx0, L, W, road, steps=steps, dt_s=dt)
    else:
        t = np.arange(steps + 1) * dt
        fixed = FixedTraffic((ego[0] + ego_vx * t)[None], np.full((1, steps + 1), ego[1]),
                             np.full((1, steps + 1), ego_vx), np.array([scene.ego_length]))
        v = np.maximum(vx0, 0.0)
        v0 = v + np.clip(_ax_now(scene, start, keep), 0.0, None) * steps * dt
        fc = forecast_idm_mobil(ids, x0, y0, v, L, W, road, steps=steps, dt_s=dt, fixed=fixed,
                                v0=v0)
    fx, fvx = _braking_bound(fc.x, fc.vx, x0, vx0, _ax_now(scene, start, keep), dt)
    fy, vy = _lateral_drift(fc.y, fc.vy if fc.vy is not None else np.zeros_like(fc.y),
                            _vy_now(scene, start, keep), dt)
    out = replace(scene, scene_id=f"{scene.scene_id}+predicted-{prediction.value}",
                  neighbour_ids=ids, neighbour_x=fx, neighbour_y=fy, neighbour_vx=fvx,
                  neighbour_vy=vy, neighbour_present=np.ones(fc.x.shape, bool),
                  neighbour_lane=np.zeros(fc.x.shape, scene.neighbour_lane.dtype),
                  neighbour_length=L.copy(), neighbour_width=W.copy(),
                  neighbour_ax0=_ax_now(scene, start, keep))
    return out, _subset_start(start, keep, ego)


# ---- propose -----------------------------------------------------------------------------------
def _ego_now(scene):
    return (float(scene.ego_x[0]), float(scene.ego_vx[0]), float(scene.ego_ax[0]),
            float(scene.ego_y[0]), float(scene.ego_vy[0]), float(scene.ego_ay[0]))


def lane_centre_path(scene, road, t, lane_change_s):
    _, _, _, y0, vy0, ay0 = _ego_now(scene)
    idx = int(road.lane_index(float(scene.ego_x[0]), y0))
    yc = float(road.centres[idx]) if idx >= 0 else y0
    T = min(float(lane_change_s), float(t[-1]))
    c = quintic_lateral(y0, vy0, ay0, yc, 0.0, 0.0, T)
    tt = np.minimum(t, T)
    y, vy, ay = (poly_eval(c, tt, k)[0] for k in range(3))
    vy[t > T], ay[t > T] = 0.0, 0.0
    return y, vy, ay


def braking_profile(x0, v0, decel, t):
    v0 = max(v0, 0.0)
    t_stop = v0 / decel
    tt = np.minimum(t, t_stop)
    x = x0 + v0 * tt - 0.5 * decel * tt * tt
    vx = np.maximum(v0 - decel * t, 0.0)
    ax = np.where(t < t_stop, -decel, 0.0)
    return x, vx, ax


def _lane_band(road, x, y):
    idx = int(road.lane_index(x, y)) if road.lanes else -1
    return (float(road.centres[idx]), float(road.widths[idx]) / 2) if idx >= 0 else (y, 1.8)


def idm_following(scene, road, t, v_desired, params=DRIVING_IDM):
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


def _as_candidates(xs, vxs, axs, ys, vys, ays, t):
    M = len(xs)
    x, vx = np.array(xs), np.array(vxs)
    return Candidates(target_vx=vx[:, -1].copy(), target_y=np.array([y[-1] for y in ys]),
                      lateral=np.zeros(M, np.int8), t=t, x=x, y=np.array(ys), vx=vx,
                      vy=np.array(vys), ax=np.array(axs), ay=np.array(ays),
                      coeff_x=np.full((M, 5), np.nan), coeff_y=np.full((M, 6), np.nan))


def driving_candidates(scene, predicted, road, t, v_desired, config):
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
        vxm = np.gradient(xm, dt)
        if road.lane_index(xm[-1], ym[-1]) == road.lane_index(xm[0], ym[0]):   # kept: centred
            add(xm, vxm, np.gradient(vxm, dt))
        else:
            vym = np.gradient(ym, dt)
            add(xm, vxm, np.gradient(vxm, dt), ym, vym, np.gradient(vym, dt))
    return _as_candidates(X, VX, AX, Y, VY, AY, t)


def fallback_candidate(scene, road, t, config):
    y, vy, ay = lane_centre_path(scene, road, t, config.lane_change_s)
    x, vx, ax = braking_profile(float(scene.ego_x[0]), float(scene.ego_vx[0]),
                                config.fallback_decel_mps2, t)
    return _as_candidates([x], [vx], [ax], [y], [vy], [ay], t)


def concat_candidates(a, b):
    cat = lambda n: np.concatenate([getattr(a, n), getattr(b, n)])  # noqa: E731
    return Candidates(**{n: cat(n) for n in ("target_vx", "target_y", "lateral", "x", "y", "vx",
                                             "vy", "ax", "ay", "coeff_x", "coeff_y",
                                             "is_human")}, t=a.t)


# ---- score -------------------------------------------------------------------------------------
def gap_limited_speed(x_m, y_m, scene, headway_s, half_lane_m=LANE_WIDTH_M / 2):
    """``traits.gap_limited_speed`` in NumPy, (M, N, S+1) at once."""
    nx, ny = scene.neighbour_x, scene.neighbour_y
    out = np.full(x_m.shape, np.inf)
    if nx.shape[0] == 0:
        return out
    S1 = x_m.shape[1]
    present = np.asarray(scene.neighbour_present[:, :S1], bool)
    nx, ny = nx[:, :S1], ny[:, :S1]
    length = np.where(np.isfinite(scene.neighbour_length), scene.neighbour_length, 4.5)
    stand = (float(scene.ego_length) + length) / 2 + JAM_SPACING_M
    with np.errstate(invalid="ignore"):
        dx = nx[None] - x_m[:, None]
        ahead = present[None] & (dx > 0) & (np.abs(ny[None] - y_m[:, None]) <= half_lane_m)
        room = np.where(ahead, dx - stand[None, :, None], np.inf).min(axis=1)
    return np.where(np.isfinite(room), np.maximum(room, 0.0) / headway_s, np.inf)


def _extended_step_values(values, executed, context, names, v_gap):
    speed, front = values[:, :, 0], values[:, :, 4]
    live = executed.copy()
    live[:, 0] = False
    out = np.zeros(speed.shape + (len(names),))
    for j, n in enumerate(names):
        if n in ("speed_shortfall", "speed_shortfall_end"):
            v = np.maximum(np.minimum(context.desired_speed_mps, v_gap) - speed, 0.0)
            if n == "speed_shortfall_end":          # only at the last executed step
                v = np.where(live & ~np.pad(live[:, 1:], ((0, 0), (0, 1))), v, 0.0)
        elif n == "flow_speed_deviation":
            v = np.abs(speed - context.flow_speed_mps) if math.isfinite(
                context.flow_speed_mps) else np.zeros_like(speed)
        else:
            with np.errstate(divide="ignore"):
                thw = np.where(front > 0.0, -np.log(np.where(front > 0.0, front, 1.0)), np.inf)
            v = np.maximum(context.headway_s - thw, 0.0)
        out[:, :, j] = np.where(live, v, 0.0)
    return out


def compute_features(ro: Rollout, names: tuple[str, ...], ctx: FeatureContext,
                     scene: Scene) -> np.ndarray:
    """(M, K) trajectory features: the kernel's sums, the extended ones summed in NumPy."""
    base, summed = ro.step_features, ro.features
    ext_names = tuple(n for n in names if n not in FEATURES)
    ext = _extended_step_values(base, ro.executed, ctx, ext_names,
                                gap_limited_speed(ro.x, ro.y, scene, ctx.headway_s))
    out = np.empty(base.shape[:2] + (len(names),))
    e = 0
    for j, n in enumerate(names):
        if n in FEATURES:
            out[:, :, j] = base[:, :, FEATURES[n].kernel_column]
        else:
            out[:, :, j] = ext[:, :, e]
            e += 1
    res = out.sum(1)
    for j, n in enumerate(names):
        if n in FEATURES:
            res[:, j] = summed[:, FEATURES[n].kernel_column]
    return res


# ---- safety ------------------------------------------------------------------------------------
def assess(ro: Rollout, road: Road, config: SafetyConfig, scene: Scene) -> SafetyAssessment:
    M = ro.n_candidates
    S1 = ro.steps + 1
    shape = (M, scene.n_neighbours, S1)
    view = lambda a: np.broadcast_to(a[None, :, :S1], shape)  # noqa: E731
    vx, vy = scene.neighbour_vx[:, :S1], scene.neighbour_vy[:, :S1]
    nx, ny = view(scene.neighbour_x), view(scene.neighbour_y)
    nv, nh = view(np.hypot(vx, vy)), view(np.arctan2(vy, vx))
    pres = view(np.asarray(scene.neighbour_present, np.bool_))
    at_fault, offroad = np.empty(M, np.bool_), np.empty(M, np.bool_)
    deficit, merge, blamed = np.empty(M), np.empty(M, np.bool_), np.empty(M, np.bool_)
    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    _w, x_lo, x_hi = road.kernel_shape
    dt = float(ro.dt_s) if ro.dt_s else 0.1
    assess_kernel(f64(ro.x), f64(ro.y), f64(ro.vx), f64(ro.heading),
                  np.ascontiguousarray(ro.stop_step, np.int64),
                  np.ascontiguousarray(ro.collided, np.bool_),
                  np.ascontiguousarray(ro.collision_with, np.int64), nx, ny, nv, nh, pres,
                  float(ro.ego_length), float(ro.ego_width), f64(ro.neighbour_length),
                  f64(ro.neighbour_width), road.lane_table, float(x_lo), float(x_hi),
                  *kernel_thresholds(config, dt), at_fault, offroad, deficit, merge, blamed,
                  np.empty((0, 0, 0)))
    return select(at_fault, offroad, deficit, config, merge, np.asarray(ro.collided, np.bool_),
                  blamed)


# ---- the cycle ---------------------------------------------------------------------------------
def plan(scene: Scene, start: WorldStart | None, road: Road, weights: RewardWeights,
         sampling: SamplingConfig, environment: EnvironmentConfig, config: DrivingConfig,
         rng: np.random.Generator, v_start_mps: float, temperature: float = 1.0,
         sampled: bool = False, desired_speed_mps: float = math.nan,
         headway_s: float = POPULATION_HEADWAY_S) -> Plan:
    """The planning cycle as first written (see the module docstring)."""
    pred, pred_start = predicted_scene(scene, start, road, config.prediction,
                                       config.prediction_range_m)
    if config.forecast_until_forced and pred_start is not None and \
            config.prediction != Prediction.ORACLE:      # nobody starts reacting
        pred_start = replace(pred_start, overridden=np.zeros(len(pred_start.overridden), bool))
    cand = sample_candidates(scene, road, sampling, rng)
    v_des = desired_speed_mps if math.isfinite(desired_speed_mps) else desired_speed_estimate(
        math.nan, v_start_mps, lane_flow_speed(scene, road, road_flow=True))
    if config.desired_at_least_flow and math.isfinite(lane_flow_speed(pred, road)):
        v_des = max(v_des, lane_flow_speed(pred, road))
    if config.candidates is not None:
        cand = concat_candidates(cand, driving_candidates(scene, pred, road, cand.t, v_des,
                                                          config.candidates))
    ro = rollout(pred, cand, road, environment, pred_start, neighbours=False)
    ctx = FeatureContext(v_des, lane_flow_speed(pred, road), headway_s)
    names = tuple(weights.feature_names)
    if all(n in FEATURES for n in names):
        f = ro.features[:, [FEATURES[n].kernel_column for n in names]]
    else:
        f = compute_features(ro, names, ctx, pred)
    if config.comfort_never_rewarded:      # comfort weights that pay for discomfort read as 0
        w = np.array(weights.weights, float)
        for i, n in enumerate(names):
            if n in ("abs_ax", "abs_ay", "abs_jerk_x"):
                w[i] = min(w[i], 0.0)
        weights = replace(weights, weights=w)
    r = rewards(f, weights)
    if config.safety.mode != SafetyMode.OFF:
        sa = assess(ro, road, config.safety, pred)
    else:
        z = np.zeros(len(cand), bool)
        sa = select(z, z, np.zeros(len(cand)), config.safety)
    if sa.tier == FALLBACK_TIER:
        fb = fallback_candidate(scene, road, cand.t, config.candidates or
                                DrivingCandidatesConfig())
        return Plan(fb.x[0], fb.y[0], len(cand), math.nan, FALLBACK_TIER, cand,
                    np.zeros(len(cand)), sa.allowed, v_des)
    p = np.zeros(len(cand))
    p[sa.allowed] = probabilities(r[sa.allowed], temperature)
    j = int(rng.choice(p.size, p=p)) if sampled else int(np.argmax(p))
    return Plan(cand.x[j], cand.y[j], j, float(p[j]), sa.tier, cand, p, sa.allowed, v_des)
