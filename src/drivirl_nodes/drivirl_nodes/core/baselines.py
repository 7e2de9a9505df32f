"""The paper's two baselines: constant velocity and IDM+MOBIL, each one deterministic trajectory.

IDM+MOBIL (clean, P4): the ego is driven by IDM with the paper's baseline parameters
(a_max 1.3, b 0.7, tau 1.2, s0 1.5) and MOBIL (p 0.01, a_th 0.2, b_safe 2, every 1 s) truly
active, among its neighbours, which replay their logs and do not react. v0 defaults to the ego's
step-0 speed (the reference implicitly used 15 m/s). The human likeness of a baseline is the
FDE of its one trajectory.
"""
from __future__ import annotations

import numpy as np

from .forecasting import FixedTraffic, forecast_idm_mobil
from .idm import BASELINE_IDM, IDMParams, MOBILParams
from .road import Road
from .types import Scene

BASELINE_NAMES = ("constant_velocity", "idm_mobil")


def constant_velocity_prediction(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Ego (x, y) [m], (steps+1,): x0 + vx0 * t, y0."""
    t = np.arange(scene.steps + 1) * scene.dt_s
    return scene.ego_x[0] + scene.ego_vx[0] * t, np.full(scene.steps + 1, scene.ego_y[0])


def idm_mobil_prediction(scene: Scene, road: Road, idm: IDMParams = BASELINE_IDM,
                         mobil: MOBILParams = MOBILParams(), v0: float | None = None,
                         decision_period_s: float = 1.0,
                         lane_change_s: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Ego (x, y) [m], (steps+1,): IDM + MOBIL among the logged (replayed) neighbours."""
    fixed = FixedTraffic(scene.neighbour_x, scene.neighbour_y, scene.neighbour_vx,
                         scene.neighbour_length, scene.neighbour_present)
    fc = forecast_idm_mobil([scene.ego_id], [scene.ego_x[0]], [scene.ego_y[0]],
                            [max(float(scene.ego_vx[0]), 0.0)], [scene.ego_length],
                            [scene.ego_width], road, steps=scene.steps, dt_s=scene.dt_s,
                            idm=idm, mobil=mobil, v0=v0, decision_period_s=decision_period_s,
                            fixed=fixed, lane_change_s=lane_change_s)
    return fc.x[0], fc.y[0]


def baseline_prediction(scene: Scene, road: Road, name: str, **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """Dispatch by baseline name ('constant_velocity' | 'idm_mobil')."""
    if name == "constant_velocity":
        return constant_velocity_prediction(scene)
    if name == "idm_mobil":
        return idm_mobil_prediction(scene, road, **kwargs)
    raise ValueError(f"unknown baseline {name!r} (known: {', '.join(BASELINE_NAMES)})")


def baseline_fde(scene: Scene, road: Road, name: str, step: int | None = None, **kwargs) -> float:
    """Final displacement error [m] of a baseline against the ego log at ``step`` (default last)."""
    x, y = baseline_prediction(scene, road, name, **kwargs)
    k = scene.steps if step is None else int(step)
    return float(np.hypot(x[k] - scene.ego_x[k], y[k] - scene.ego_y[k]))


def baseline_ade(scene: Scene, road: Road, name: str, **kwargs) -> float:
    """Average displacement error [m] over steps 1..S."""
    x, y = baseline_prediction(scene, road, name, **kwargs)
    return float(np.mean(np.hypot(x[1:] - scene.ego_x[1:], y[1:] - scene.ego_y[1:])))
