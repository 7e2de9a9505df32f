"""Reference features (the former NumPy implementation), for equivalence tests and benchmarks.

The compiled features of ``core/features.py`` must equal these to 1e-9.

Each feature gives a per-step value (M, S+1) from a Rollout; the trajectory feature is the sum of
the per-step values over the executed steps 1..stop_step (no dt factor, as the reference). Steps
where a finite difference needs samples before step 0 contribute 0 (second differences from
step 2, the third difference from step 3), as the reference does for its first steps.

Order (the weight index): speed, abs_ax, abs_ay, abs_jerk_x, front_risk, rear_risk, collision,
interaction.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivirl_nodes.core.environment import EnvironmentConfig, Rollout
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.types import Scene

FEATURE_NAMES = ("speed", "abs_ax", "abs_ay", "abs_jerk_x", "front_risk", "rear_risk",
                 "collision", "interaction")
COLLISION = "collision"
INTERACTION = "interaction"
RISK_MIN_SPEED_MPS = 1.0   # risks are 0 below this speed (docs/method.md §10.2)
_EPS = 1e-6


@dataclass(frozen=True)
class Feature:
    """A named per-step feature: fn(ctx) -> (M, S+1) values, summed over executed steps 1..stop."""

    name: str
    fn: Callable[[_Ctx], np.ndarray]
    description: str = ""


class _Ctx:
    """What a feature function may read; derived arrays are computed once and cached."""

    def __init__(self, rollout: Rollout, scene: Scene, road: Road, config: EnvironmentConfig):
        self.r, self.scene, self.road, self.config = rollout, scene, road, config
        self.dt = config.dt_s
        self._cache: dict[str, np.ndarray] = {}

    def diff(self, arr: np.ndarray, order: int) -> np.ndarray:
        """order-th backward difference / dt^order, (M, S+1), 0 where undefined."""
        out = np.zeros_like(arr)
        out[:, order:] = np.diff(arr, n=order, axis=1) / self.dt ** order
        return out

    def risks(self) -> tuple[np.ndarray, np.ndarray]:
        """(front, rear) exp(-THW) per step to the nearest present vehicle ahead/behind in the
        ego's lane band (|dy| < ego width), centre-to-centre (method §10.2)."""
        if "front" not in self._cache:
            r = self.r
            if r.neighbour_x.shape[1] == 0:
                z = np.zeros(r.x.shape)
                self._cache["front"], self._cache["rear"] = z, z.copy()
                return self._cache["front"], self._cache["rear"]
            pres = r.neighbour_present
            dx = r.neighbour_x - r.x[:, None, :]                                   # (M, N, S+1)
            same = np.abs(r.neighbour_y - r.y[:, None, :])
            same = np.less(same, r.ego_width, out=np.empty(dx.shape, bool))
            same &= pres
            ahead = dx > 0
            ahead &= same
            d_front = np.where(ahead, dx, np.inf).min(1)
            v_e = r.vx
            front = np.where(np.isfinite(d_front) & (v_e >= RISK_MIN_SPEED_MPS),
                             np.exp(-d_front / np.maximum(v_e, _EPS)), 0.0)
            # behind, faster than the minimum speed (absent vehicles are masked by ``same``)
            vj = r.neighbour_v
            behind = dx < 0
            behind &= same
            behind &= vj >= RISK_MIN_SPEED_MPS
            np.negative(dx, out=dx)
            thw_r = np.divide(dx, np.maximum(vj, _EPS), out=np.full(dx.shape, np.inf),
                              where=behind).min(1)
            rear = np.where(np.isfinite(thw_r), np.exp(-thw_r), 0.0)
            self._cache["front"], self._cache["rear"] = front, rear
        return self._cache["front"], self._cache["rear"]


def _speed(c: _Ctx) -> np.ndarray:
    return np.abs(c.diff(c.r.x, 1))


def _abs_ax(c: _Ctx) -> np.ndarray:
    return np.abs(c.diff(c.r.x, 2))


def _abs_ay(c: _Ctx) -> np.ndarray:
    return np.abs(c.diff(c.r.y, 2))


def _abs_jerk_x(c: _Ctx) -> np.ndarray:
    return np.abs(c.diff(c.r.x, 3))


def _front_risk(c: _Ctx) -> np.ndarray:
    return c.risks()[0]


def _rear_risk(c: _Ctx) -> np.ndarray:
    return c.risks()[1]


def _collision(c: _Ctx) -> np.ndarray:
    r = c.r
    out = np.zeros(r.x.shape)
    out[np.arange(r.n_candidates), r.stop_step] = r.terminated.astype(float)
    return out


def _interaction(c: _Ctx) -> np.ndarray:
    """Sum of the decelerations of overridden neighbours (their IDM braking; crash braking does
    not exist in this model because a candidate stops at its first collision, method §10.3)."""
    r = c.r
    if r.neighbour_accel.shape[1] == 0:
        return np.zeros(r.x.shape)
    return np.maximum(-r.neighbour_accel, 0.0).sum(1)


FEATURES: dict[str, Feature] = {f.name: f for f in (
    Feature("speed", _speed, "ego longitudinal speed |dx/dt| [m/s]"),
    Feature("abs_ax", _abs_ax, "|longitudinal acceleration|, 2nd difference of x [m/s^2]"),
    Feature("abs_ay", _abs_ay, "|lateral acceleration|, 2nd difference of y [m/s^2]"),
    Feature("abs_jerk_x", _abs_jerk_x, "|longitudinal jerk|, 3rd difference of x [m/s^3]"),
    Feature("front_risk", _front_risk, "exp(-THW) to the nearest vehicle ahead in the ego's band"),
    Feature("rear_risk", _rear_risk, "exp(-THW) of the nearest vehicle behind in the ego's band"),
    Feature("collision", _collision, "1 if the ego collided or left the road"),
    Feature("interaction", _interaction, "decelerations of overridden neighbours [m/s^2]"),
)}


def step_features(rollout: Rollout, scene: Scene, road: Road,
                  config: EnvironmentConfig | None = None,
                  names: tuple[str, ...] = FEATURE_NAMES) -> np.ndarray:
    """Per-step feature values (M, S+1, K), 0 outside the executed steps 1..stop_step."""
    ctx = _Ctx(rollout, scene, road, config or EnvironmentConfig())
    mask = rollout.executed.copy()
    mask[:, 0] = False
    vals = [np.where(mask, FEATURES[n].fn(ctx), 0.0) for n in names]
    return np.stack(vals, axis=-1) if vals else np.zeros(mask.shape + (0,))


def compute_features(rollout: Rollout, scene: Scene, road: Road,
                     config: EnvironmentConfig | None = None,
                     names: tuple[str, ...] = FEATURE_NAMES) -> np.ndarray:
    """Trajectory features (M, K): per-step values summed over the executed steps."""
    unknown = [n for n in names if n not in FEATURES]
    if unknown:
        raise KeyError(f"unknown feature(s) {unknown}; known: {list(FEATURES)}")
    return step_features(rollout, scene, road, config, names).sum(axis=1)
