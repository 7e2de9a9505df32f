"""The paper's baselines, each one deterministic ego trajectory among the logged neighbours
(registered under these names by ``core.drivers``):

* ``constant_velocity``: x0 + vx0 t, y0;
* ``idm``: IDM alone in the own lane (the paper's baseline IDM a_max 1.3, b 0.7, tau 1.2, s0 1.5);
* ``idm_mobil``: IDM + MOBIL with the paper's parameters (p 0.01, a_th 0.2, b_safe 2, every 1 s);
* ``idm_mobil_calibrated``: IDM + the ``calibrated`` MOBIL of ``config/mobil.yaml`` (lane
  rules, keep-lane bias fitted on training windows only).

The neighbours replay their logs and do not react; v0 defaults to the ego's step-0 speed (the
reference implicitly used 15 m/s, docs/method.md §14.1). The human likeness of a baseline is the
FDE of its one trajectory. A window "has a lane change" when the lane at its last step differs
from the lane at step 0, for the baseline and for the human alike.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .forecasting import FixedTraffic, forecast_idm_mobil
from .idm import BASELINE_IDM, PAPER_MOBIL, IDMParams, MOBILParams, load_mobil
from .road import Road
from .types import Scene


@lru_cache(maxsize=1)
def calibrated_mobil() -> MOBILParams:
    """The ``calibrated`` setting of ``config/mobil.yaml`` (read once)."""
    return load_mobil("calibrated")


@dataclass(frozen=True)
class BaselineOutcome:
    """One baseline on one scene: FDE [m], whether its window ends in another lane, and the
    kinds of the start and end lanes ("none" off the road)."""

    fde_m: float
    lane_change: bool
    start_kind: str = "none"
    end_kind: str = "none"

    @property
    def entered_hov(self) -> bool:
        return self.end_kind == "hov" and self.start_kind != "hov"


def constant_velocity_prediction(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Ego (x, y) [m], (steps+1,): x0 + vx0 * t, y0."""
    t = np.arange(scene.steps + 1) * scene.dt_s
    return scene.ego_x[0] + scene.ego_vx[0] * t, np.full(scene.steps + 1, scene.ego_y[0])


def idm_mobil_prediction(scene: Scene, road: Road, idm: IDMParams = BASELINE_IDM,
                         mobil: MOBILParams = PAPER_MOBIL, v0: float | None = None,
                         decision_period_s: float = 1.0, lane_change_s: float = 3.0,
                         lane_changes: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Ego (x, y) [m], (steps+1,): IDM + MOBIL among the logged (replayed) neighbours."""
    fixed = FixedTraffic(scene.neighbour_x, scene.neighbour_y, scene.neighbour_vx,
                         scene.neighbour_length, scene.neighbour_present)
    fc = forecast_idm_mobil([scene.ego_id], [scene.ego_x[0]], [scene.ego_y[0]],
                            [max(float(scene.ego_vx[0]), 0.0)], [scene.ego_length],
                            [scene.ego_width], road, steps=scene.steps, dt_s=scene.dt_s,
                            idm=idm, mobil=mobil, v0=v0, decision_period_s=decision_period_s,
                            fixed=fixed, lane_change_s=lane_change_s, lane_changes=lane_changes)
    return fc.x[0], fc.y[0]


def _start_end_lanes(road: Road, x: np.ndarray, y: np.ndarray, step: int | None
                     ) -> tuple[np.ndarray, np.ndarray]:
    k = len(x) - 1 if step is None else int(step)
    idx = road.lane_index(np.array([x[0], x[k]]), np.array([y[0], y[k]]))
    ids = np.where(idx >= 0, road.lane_ids[np.clip(idx, 0, None)], 0)
    return ids, np.append(road.kinds, "none")[idx]


def changes_lane(road: Road, x: np.ndarray, y: np.ndarray, step: int | None = None) -> bool:
    """True when the lane at ``step`` (default the last) differs from the lane at step 0."""
    ids, _ = _start_end_lanes(road, x, y, step)
    return bool(ids[0] != ids[1])


def human_changes_lane(scene: Scene, road: Road, step: int | None = None) -> bool:
    """The lane-change rule of :func:`changes_lane` on the ego's log."""
    return changes_lane(road, scene.ego_x, scene.ego_y, step)


def human_outcome(scene: Scene, road: Road, step: int | None = None) -> BaselineOutcome:
    """The ego's log as an outcome (FDE 0): lane change and start/end lane kinds."""
    ids, kinds = _start_end_lanes(road, scene.ego_x, scene.ego_y, step)
    return BaselineOutcome(0.0, bool(ids[0] != ids[1]), str(kinds[0]), str(kinds[1]))


def outcome_of(scene: Scene, road: Road, x: np.ndarray, y: np.ndarray,
               step: int | None = None) -> BaselineOutcome:
    """FDE [m] at ``step`` (default last) of one predicted ego trajectory (x, y) and its
    lane-change flag (``core.drivers.baseline_outcome`` predicts by model name)."""
    k = scene.steps if step is None else int(step)
    fde = float(np.hypot(x[k] - scene.ego_x[k], y[k] - scene.ego_y[k]))
    ids, kinds = _start_end_lanes(road, x, y, k)
    return BaselineOutcome(fde, bool(ids[0] != ids[1]), str(kinds[0]), str(kinds[1]))


def ade_of(scene: Scene, x: np.ndarray, y: np.ndarray) -> float:
    """Average displacement error [m] over steps 1..S of one predicted ego trajectory."""
    return float(np.mean(np.hypot(x[1:] - scene.ego_x[1:], y[1:] - scene.ego_y[1:])))
