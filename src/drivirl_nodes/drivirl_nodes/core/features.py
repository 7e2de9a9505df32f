"""Trajectory features of the reward (paper Sec. III-D; docs/method.md §10): the values of the
features registered in ``core.feature_registry``, from a Rollout.

Each feature gives a per-step value (M, S+1); the trajectory feature is the sum of the per-step
values over the executed steps 1..stop_step (no dt factor, as the reference). Steps where a
finite difference needs samples before step 0 contribute 0 (second differences from step 2, the
third difference from step 3), as the reference does for its first steps.
The paper's eight are computed inside the compiled rollout, step by step while its state is at
hand (``feature_kernels.ego_features``, ``feature_kernels.risk_features``; the former NumPy form
is the reference in ``tests/reference/features_ref.py``); every other registered feature is its
registration's ``step_values`` on those per-step columns and the driver's ``FeatureContext``.

Order of the eight (the weight index): speed, abs_ax, abs_ay, abs_jerk_x, front_risk, rear_risk,
collision, interaction.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from . import feature_kernels, kernel_layout, kernels, numba_cache
from .environment import EnvironmentConfig, Rollout, constant_velocity_scene, rollout
from .feature_registry import (  # noqa: F401  (re-exported: the names the package reads)
    COLLISION,
    DRIVING_FEATURE_NAMES,
    EXTENDED_FEATURE_NAMES,
    FEATURE_NAMES,
    INTERACTION,
    FeatureSpec,
    StepColumns,
    feature,
    feature_specs,
    kernel_columns,
)
from .lane_kernels import lane_neighbours_all
from .polynomial_kernels import candidate_polynomials
from .road import Lane, Road
from .sampler import sample_candidates
from .traits import (
    FLOW_AHEAD_M,
    POPULATION_HEADWAY_S,
    desired_speed_estimate,
    gap_limited_speed,
    scene_past,
)
from .types import Scene

RISK_MIN_SPEED_MPS = kernel_layout.RISK_MIN_SPEED_MPS  # risks are 0 below it (method §10.2)


# the compiled rollout's eight by name (their column order is the weight layout)
FEATURES: dict[str, FeatureSpec] = {f.name: f for f in feature_specs() if f.compiled}
assert tuple(FEATURES) == FEATURE_NAMES and len(FEATURES) == kernel_layout.N_FEATURES
assert tuple(feature(n).compiled_code for n in EXTENDED_FEATURE_NAMES) == (
    feature_kernels.SHORTFALL, feature_kernels.SHORTFALL_END, feature_kernels.FLOW_SPEED,
    feature_kernels.HEADWAY)

PREFERRED_HEADWAY_S = POPULATION_HEADWAY_S   # a driver's THW when its past shows no following


@dataclass(frozen=True)
class FeatureContext:
    """The per-driver parameters of the extended features, estimated from what is known at
    t0 only: desired speed [m/s], flow speed of the ego's lane [m/s] (NaN: nobody observed
    ahead), preferred time headway [s]."""

    desired_speed_mps: float
    flow_speed_mps: float
    headway_s: float = PREFERRED_HEADWAY_S


def lane_flow_speed(scene: Scene, road: Road, x: float | None = None, y: float | None = None,
                    *, road_flow: bool = False) -> float:
    """Median speed [m/s] of the vehicles observed at step 0 ahead of (x, y) (default the
    ego's step 0) in its lane within FLOW_AHEAD_M; ``road_flow``: of every vehicle within
    FLOW_AHEAD_M of it in any lane. NaN when none."""
    x = float(scene.ego_x[0]) if x is None else float(x)
    y = float(scene.ego_y[0]) if y is None else float(y)
    return float(feature_kernels.flow_speed_kernel(
        scene.neighbour_x, scene.neighbour_y, scene.neighbour_vx, scene.neighbour_present, x, y,
        road.lane_table, bool(road_flow), FLOW_AHEAD_M, 1.8))


def scene_context(scene: Scene, road: Road) -> FeatureContext:
    """The open-loop context of a scene: the desired speed from the ego's own past
    (``desired_speed_estimate``), the lane's flow at t0, the preferred headway from the ego's
    own past following (``traits.PastTraits.preferred_headway_s``: shrunk to the population)."""
    past = scene_past(scene)
    v_des = desired_speed_estimate(float(scene.ego_past_speed_mps), float(scene.ego_vx[0]),
                                   lane_flow_speed(scene, road, road_flow=True),
                                   past.free_speed_mps)
    return FeatureContext(v_des, lane_flow_speed(scene, road), past.preferred_headway_s())


def _derived_step_values(rollout: Rollout, scene: Scene, values: np.ndarray,
                         context: FeatureContext, names: tuple[str, ...]) -> np.ndarray:
    """(M, S+1, K) per-step values of the derived features ``names`` (each registration's
    ``step_values`` on the kernel's per-step columns), 0 outside the executed steps
    1..stop_step."""
    cols = StepColumns(values, rollout.x, rollout.y, float(rollout.dt_s), scene,
                       rollout.stop_step)
    live = rollout.executed.copy()
    live[:, 0] = False
    out = np.zeros(values.shape[:2] + (len(names),))
    for j, n in enumerate(names):
        out[:, :, j] = np.where(live, feature(n).step_values(cols, context), 0.0)
    return out


def _checked(rollout: Rollout, dt_s: float, per_step: bool) -> np.ndarray:
    """(M, S+1, 8) per-step values of every feature, or (M, 8) their sums: the compiled
    rollout computes both as it runs (``neighbour_kernels.advance_neighbours``,
    ``feature_kernels.ego_features``, summed in step order at the candidate's end). A rollout
    without them, or with another time step, is refused."""
    values = rollout.step_features if per_step else rollout.features
    if values is None:
        raise ValueError("this Rollout carries no features (they come from "
                         "core.environment.rollout)")
    if rollout.dt_s != float(dt_s):
        raise ValueError(f"features at dt {dt_s} s of a rollout at dt {rollout.dt_s} s")
    return values


def _with_derived(rollout: Rollout, scene: Scene, road: Road, dt_s: float,
                  names: tuple[str, ...], context: FeatureContext | None, per_step: bool
                  ) -> np.ndarray:
    """The features ``names`` of which some are derived: the kernel's columns and the
    registered ones (``context``, default ``scene_context``): in one compiled pass when every
    derived one has a ``compiled_code`` (``_compiled``), else by their ``step_values``."""
    ctx = scene_context(scene, road) if context is None else context
    layout = _compiled_layout(tuple(feature(n) for n in names))
    if layout is not None:
        return _compiled(rollout, scene, dt_s, layout, ctx, per_step)
    idx = kernel_columns(names)
    base = _checked(rollout, dt_s, True)
    ext_names = tuple(n for j, n in enumerate(names) if idx[j] < 0)
    ext = _derived_step_values(rollout, scene, base, ctx, ext_names)
    out = np.empty(base.shape[:2] + (len(names),))
    e = 0
    for j in range(len(names)):
        if idx[j] >= 0:
            out[:, :, j] = base[:, :, idx[j]]
        else:
            out[:, :, j] = ext[:, :, e]
            e += 1
    if per_step:
        return out
    summed = _checked(rollout, dt_s, False)
    res = out.sum(1)
    for j in range(len(names)):
        if idx[j] >= 0:
            res[:, j] = summed[:, idx[j]]     # the kernel's sums: the same bits as before
    return res


@functools.lru_cache(maxsize=64)
def _compiled_layout(specs: tuple[FeatureSpec, ...]
                     ) -> tuple[np.ndarray, np.ndarray, bool, bool] | None:
    """(kernel column or -1, compiled code or -1) per feature, and whether THW / the
    gap-limited speed are needed, when the compiled pass computes every one of ``specs``
    (registrations, keyed by identity); else None."""
    columns = np.array([-1 if f.kernel_column is None else f.kernel_column for f in specs],
                       dtype=np.int64)
    codes = np.array([-1 if f.compiled_code is None else f.compiled_code for f in specs],
                     dtype=np.int64)
    if ((columns < 0) & (codes < 0)).any():
        return None
    return (columns, codes, bool((codes == feature_kernels.HEADWAY).any()),
            bool(np.isin(codes, (feature_kernels.SHORTFALL, feature_kernels.SHORTFALL_END)).any()))


def _compiled(rollout: Rollout, scene: Scene, dt_s: float,
              layout: tuple[np.ndarray, np.ndarray, bool, bool], ctx: FeatureContext,
              per_step: bool) -> np.ndarray:
    """The kernel columns and the compiled derived features in one pass
    (``feature_kernels.extended_features``; THW = -log(front risk) and the gap-limited speed
    ``traits.gap_limited_speed``, in NumPy)."""
    base, summed = _checked(rollout, dt_s, True), _checked(rollout, dt_s, False)
    v_gap = gap_limited_speed(rollout.x, rollout.y, scene, ctx.headway_s) if layout[3] \
        else _NO_THW
    return compiled_features(base, summed, rollout.stop_step, v_gap, layout, ctx, per_step)


def compiled_layout(names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, bool, bool] | None:
    """``names``' layout for ``compiled_features`` (see ``_compiled_layout``); None when some
    derived one has no compiled code."""
    return _compiled_layout(tuple(feature(n) for n in names))


def compiled_features(base: np.ndarray, summed: np.ndarray, stop_step: np.ndarray,
                      v_gap: np.ndarray, layout: tuple[np.ndarray, np.ndarray, bool, bool],
                      ctx: FeatureContext, per_step: bool = False) -> np.ndarray:
    """The features of ``layout`` from a compiled rollout's per-step values ``base`` (M, S+1,
    8), their sums ``summed`` (M, 8), its stop steps and the gap-limited speed ``v_gap`` (M,
    S+1; read only when the layout needs it): (M, K), or (M, S+1, K) when ``per_step``."""
    columns, codes, need_thw, _ = layout
    M, S1 = base.shape[:2]
    if (codes < 0).all():         # the kernel's columns only: as compute_features picks them
        return base[:, :, columns] if per_step else summed[:, columns]
    if need_thw:            # the logarithm of values > 0 only: no warning to silence
        front = base[:, :, 4]
        ahead = front > 0.0
        thw = np.where(ahead, -np.log(np.where(ahead, front, 1.0)), np.inf)
    else:
        thw = _NO_THW
    out = np.empty((M, len(columns)))
    steps = np.empty((M, S1, len(columns)) if per_step else (0, 0, 0))
    feature_kernels.extended_features(base, summed, np.ascontiguousarray(stop_step, np.int64),
                                      thw, v_gap if layout[3] else _NO_THW, columns, codes,
                                      float(ctx.desired_speed_mps), float(ctx.flow_speed_mps),
                                      float(ctx.headway_s), out, per_step, steps)
    return steps if per_step else out


_NO_THW = np.empty((0, 0))


def step_features(rollout: Rollout, scene: Scene, road: Road,
                  config: EnvironmentConfig | None = None,
                  names: tuple[str, ...] = FEATURE_NAMES,
                  context: FeatureContext | None = None) -> np.ndarray:
    """Per-step feature values (M, S+1, K), 0 outside the executed steps 1..stop_step."""
    idx = kernel_columns(tuple(names))
    dt = (config or EnvironmentConfig()).dt_s
    if (idx < 0).any():
        return _with_derived(rollout, scene, road, dt, tuple(names), context, True)
    return _checked(rollout, dt, True)[:, :, idx]


def compute_features(rollout: Rollout, scene: Scene, road: Road,
                     config: EnvironmentConfig | None = None,
                     names: tuple[str, ...] = FEATURE_NAMES,
                     context: FeatureContext | None = None) -> np.ndarray:
    """Trajectory features (M, K): per-step values summed over the executed steps. Derived
    features (registered with ``step_values``) use ``context`` (default: ``scene_context``)."""
    idx = kernel_columns(tuple(names))
    dt = (config or EnvironmentConfig()).dt_s
    if (idx < 0).any():
        return _with_derived(rollout, scene, road, dt, tuple(names), context, False)
    return _checked(rollout, dt, False)[:, idx]


def _displacements(rollout: Rollout, scene: Scene) -> np.ndarray:
    S = rollout.steps
    return np.hypot(rollout.x - scene.ego_x[None, :S + 1], rollout.y - scene.ego_y[None, :S + 1])


def final_displacement_error(rollout: Rollout, scene: Scene) -> np.ndarray:
    """(M,) distance [m] between the ego at its last executed step and the log at that step."""
    d = _displacements(rollout, scene)
    return d[np.arange(rollout.n_candidates), rollout.stop_step]


def average_displacement_error(rollout: Rollout, scene: Scene) -> np.ndarray:
    """(M,) mean distance [m] to the log over the executed steps 1..stop_step."""
    d = _displacements(rollout, scene)
    mask = rollout.executed.copy()
    mask[:, 0] = False
    n = np.maximum(mask.sum(1), 1)
    return np.where(mask, d, 0.0).sum(1) / n


# ---- start-up --------------------------------------------------------------------------------
def warm_up() -> numba_cache.WarmUp:
    """Compile (or load from the on-disk cache) every kernel of the planning cycle by running a
    small cycle through the public API in both environment presets, so the first real plan is
    as fast as the hundredth. Safe to call more than once."""
    t0 = time.perf_counter()
    road = Road("warm-up", 200.0, (Lane(1, 0.0, 3.6576, 0.0, 200.0), Lane(2, -3.6576, 3.6576,
                                                                          0.0, 200.0)))
    sc = constant_velocity_scene((50.0, 0.0, 10.0), [(62.0, 0.0, 9.0), (40.0, -3.6576, 12.0)],
                                 steps=12)
    for cfg in (EnvironmentConfig(), EnvironmentConfig.paper(),
                EnvironmentConfig(neighbour_mode="log")):
        c = sample_candidates(sc, road, human=True)
        compute_features(rollout(sc, c, road, cfg, neighbours=False), sc, road, cfg)
    return numba_cache.warm_up_result("planning", time.perf_counter() - t0,
                                      (candidate_polynomials, lane_neighbours_all,
                                       kernels.rollout_all))
