"""Trajectory features of the reward (paper Sec. III-D; docs/method.md §10), a named registry.

Each feature gives a per-step value (M, S+1) from a Rollout; the trajectory feature is the sum of
the per-step values over the executed steps 1..stop_step (no dt factor, as the reference). Steps
where a finite difference needs samples before step 0 contribute 0 (second differences from
step 2, the third difference from step 3), as the reference does for its first steps.
All eight are computed inside the compiled rollout, step by step while its state is at hand
(``feature_kernels.ego_features``, ``feature_kernels.risk_features``); the former NumPy form
is the reference in ``tests/reference/features_ref.py``.

Order (the weight index): speed, abs_ax, abs_ay, abs_jerk_x, front_risk, rear_risk, collision,
interaction.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

from . import kernel_layout, kernels, numba_cache
from .environment import EnvironmentConfig, Rollout, constant_velocity_scene, rollout
from .feature_names import COLLISION, FEATURE_NAMES, INTERACTION  # noqa: F401
from .lane_kernels import lane_neighbours_all
from .polynomial_kernels import candidate_polynomials
from .road import Lane, Road
from .sampler import sample_candidates
from .types import Scene

RISK_MIN_SPEED_MPS = kernel_layout.RISK_MIN_SPEED_MPS  # risks are 0 below it (method §10.2)


@dataclass(frozen=True)
class Feature:
    """A named per-step feature: column ``index`` of the kernel's per-step values."""

    name: str
    index: int
    description: str = ""


FEATURES: dict[str, Feature] = {f.name: f for f in (
    Feature("speed", 0, "ego longitudinal speed |dx/dt| [m/s]"),
    Feature("abs_ax", 1, "|longitudinal acceleration|, 2nd difference of x [m/s^2]"),
    Feature("abs_ay", 2, "|lateral acceleration|, 2nd difference of y [m/s^2]"),
    Feature("abs_jerk_x", 3, "|longitudinal jerk|, 3rd difference of x [m/s^3]"),
    Feature("front_risk", 4, "exp(-THW) to the nearest vehicle ahead in the ego's band"),
    Feature("rear_risk", 5, "exp(-THW) of the nearest vehicle behind in the ego's band"),
    Feature("collision", 6, "1 if the ego collided or left the road"),
    Feature("interaction", 7, "decelerations of overridden neighbours (their IDM braking; a "
            "candidate stops at its first collision, so there is no crash braking, method §10.3) "
            "[m/s^2]"),
)}
assert tuple(FEATURES) == FEATURE_NAMES and len(FEATURES) == kernel_layout.N_FEATURES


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


@functools.lru_cache(maxsize=64)
def _indices(names: tuple[str, ...]) -> np.ndarray:
    """The feature columns of names (read-only; once per tuple of names)."""
    unknown = [n for n in names if n not in FEATURES]
    if unknown:
        raise KeyError(f"unknown feature(s) {unknown}; known: {list(FEATURES)}")
    idx = np.array([FEATURES[n].index for n in names], dtype=np.intp)
    idx.flags.writeable = False
    return idx


def step_features(rollout: Rollout, scene: Scene, road: Road,
                  config: EnvironmentConfig | None = None,
                  names: tuple[str, ...] = FEATURE_NAMES) -> np.ndarray:
    """Per-step feature values (M, S+1, K), 0 outside the executed steps 1..stop_step."""
    idx = _indices(tuple(names))
    return _checked(rollout, (config or EnvironmentConfig()).dt_s, True)[:, :, idx]


def compute_features(rollout: Rollout, scene: Scene, road: Road,
                     config: EnvironmentConfig | None = None,
                     names: tuple[str, ...] = FEATURE_NAMES) -> np.ndarray:
    """Trajectory features (M, K): per-step values summed over the executed steps."""
    idx = _indices(tuple(names))
    return _checked(rollout, (config or EnvironmentConfig()).dt_s, False)[:, idx]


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
