"""The driver models of the closed loop: each turns a PlanningView into a reference trajectory
for the horizon, which the same tracking controller then executes (``core.closed_loop``)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from . import numba_cache
from .baselines import idm_mobil_prediction
from .closed_loop import ClosedLoopConfig, PlanningView, Reference, Selection, simulate
from .driving_candidates import driving_rows_kernel
from .environment import WorldStart
from .feature_registry import DRIVING_FEATURE_NAMES
from .features import warm_up as warm_planning
from .planner import DrivingConfig, Plan, plan
from .planner_kernels import scored_checks
from .prediction import Prediction, predicted_scene
from .prediction_kernels import forecast_bounded, observed_kernel
from .reward import RewardWeights
from .road import Lane, Road
from .types import Scene, TrackSet

# a personal model's own preferred time headway [s] (from its training windows), carried in
# its weights' summary beside the weights it was fitted with
PREFERRED_HEADWAY_KEY = "preferred_headway_s"


@dataclass(frozen=True)
class RewardDriver:
    """The learned planner (``core.planner``): propose -> predict -> safety layer -> the
    reward's most probable allowed candidate (or a seeded draw). ``driving``: its stages;
    ``DrivingConfig.paper()`` is the paper's planner on the log window (an oracle). Its
    preferred headway: the weights' own (``PREFERRED_HEADWAY_KEY``, a personal model's)
    when they carry one, else the run's (the log before it, else the population)."""

    name: str
    weights: RewardWeights
    driving: DrivingConfig = field(default_factory=DrivingConfig)

    @property
    def headway_s(self) -> float | None:
        h = (self.weights.summary or {}).get(PREFERRED_HEADWAY_KEY)
        return None if h is None else float(h)

    def plan(self, view: PlanningView, rng: np.random.Generator) -> Plan:
        cfg = view.config
        own = self.headway_s
        return plan(view.scene, view.start, view.road, self.weights, cfg.sampling,
                    cfg.environment, self.driving, rng, view.v_start_mps, cfg.temperature,
                    cfg.selection == Selection.SAMPLED, view.desired_speed_mps,
                    view.headway_s if own is None else own)

    def reference(self, view: PlanningView, rng: np.random.Generator) -> Reference:
        p = self.plan(view, rng)
        return Reference(p.x_m, p.y_m, p.chosen, p.probability)


@dataclass(frozen=True)
class ConstantVelocityDriver:
    """x0 + vx0 t, y0: the paper's constant-velocity baseline as a driver."""

    name: str = "constant_velocity"

    def reference(self, view: PlanningView, rng: np.random.Generator) -> Reference:
        s = view.scene
        t = np.arange(s.steps + 1) * s.dt_s
        return Reference(s.ego_x[0] + s.ego_vx[0] * t, np.full(t.size, s.ego_y[0]))


@dataclass(frozen=True)
class IdmMobilDriver:
    """IDM+MOBIL (the paper's baseline parameters) from the simulated state; v0 = the ego's
    speed when the run began (re-planning from the current speed would never speed up).
    It plans among the neighbours as the learned planner predicts them (``prediction``,
    from what is observed now: IDM+MOBIL by default), never their logged future."""

    name: str = "idm_mobil"
    prediction: Prediction = Prediction.IDM_MOBIL

    def reference(self, view: PlanningView, rng: np.random.Generator) -> Reference:
        scene = _overridden_at_cv(view.scene, view.start) if self.prediction == \
            Prediction.ORACLE else predicted_scene(view.scene, view.start, view.road,
                                                   self.prediction)[0]
        x, y = idm_mobil_prediction(scene, view.road, v0=max(view.v_start_mps, 0.1))
        return Reference(np.asarray(x, float), np.asarray(y, float))


def _overridden_at_cv(scene: Scene, start: WorldStart) -> Scene:
    """The scene with the overridden neighbours' log replaced by constant velocity from their
    simulated state (what a forecasting driver can know of them)."""
    o = np.asarray(start.overridden, bool)
    if not o.any():
        return scene
    t = np.arange(scene.steps + 1) * scene.dt_s
    vx = start.v_mps * np.cos(start.heading_rad)
    arr = {n: getattr(scene, n).copy() for n in
           ("neighbour_x", "neighbour_y", "neighbour_vx", "neighbour_vy", "neighbour_present")}
    arr["neighbour_x"][o] = start.x_m[o, None] + vx[o, None] * t[None, :]
    arr["neighbour_y"][o] = start.y_m[o, None]
    arr["neighbour_vx"][o] = vx[o, None]
    arr["neighbour_vy"][o] = 0.0
    arr["neighbour_present"][o] = True
    return replace(scene, **arr)


@dataclass(frozen=True, eq=False)
class HumanLogDriver:
    """The human's own logged path as the reference (from the current frame over the horizon;
    past the log's end at its last velocity): the same tracking controller following what the
    human did. Not a planner (it reads the ego's logged future): the simulator's floor, what
    controller, bicycle and reacting neighbours cost a driver that knew every move."""

    log: TrackSet
    name: str = "human_log"

    def reference(self, view: PlanningView, rng: np.random.Generator) -> Reference:
        s, t = view.scene, self.log
        rows = t.rows_of(s.ego_id)
        f = t.frame[rows].astype(float)
        want = s.frame0 + np.arange(s.steps + 1, dtype=float)
        x, y = np.interp(want, f, t.x[rows]), np.interp(want, f, t.y[rows])
        after = want > f[-1]
        dt_after = (want[after] - f[-1]) * t.dt_s
        x[after] = t.x[rows[-1]] + t.vx[rows[-1]] * dt_after
        y[after] = t.y[rows[-1]] + t.vy[rows[-1]] * dt_after
        return Reference(x, y)


def warm_up() -> numba_cache.WarmUp:
    """Compile (or load from the on-disk cache) the kernels of the driving path: a 3 s closed
    loop of the reward driver (prediction, driving candidates, safety layer, extended
    features) and of IDM+MOBIL on a two-lane toy road. A process that drives (the test run's
    controller, a closed-loop planner node) calls it once so the first re-plan does not
    compile; the kernels of ``features.warm_up`` come first."""
    warm_planning()
    t0 = time.perf_counter()
    w = 3.6576
    road = Road("warm-up", 400.0, (Lane(1, 0.0, w, 0.0, 400.0), Lane(2, -w, w, 0.0, 400.0)))
    n = 60
    t = np.arange(n) * 0.1
    rows = [(1, 50.0 + 10.0 * t, 0.0, 10.0), (2, 70.0 + 9.0 * t, 0.0, 9.0),
            (3, 40.0 + 12.0 * t, -w, 12.0)]
    col = lambda f: np.concatenate([f(r) for r in rows])   # noqa: E731
    tracks = TrackSet(location="warm-up", t0_s=0.0, frame=col(lambda r: np.arange(n)),
                      vehicle_id=col(lambda r: np.full(n, r[0], np.int64)),
                      original_id=col(lambda r: np.full(n, r[0], np.int64)),
                      x=col(lambda r: r[1]), y=col(lambda r: np.full(n, r[2])),
                      vx=col(lambda r: np.full(n, r[3])), vy=np.zeros(3 * n),
                      ax=np.zeros(3 * n), ay=np.zeros(3 * n), lane=np.ones(3 * n, np.int16),
                      length=np.full(3 * n, 4.5), width=np.full(3 * n, 1.8))
    names = tuple(DRIVING_FEATURE_NAMES)
    weights = RewardWeights("warm-up", names, -np.ones(len(names)), np.ones(len(names)))
    cfg = ClosedLoopConfig(max_duration_s=3.0)
    for driver in (RewardDriver("warm-up", weights), IdmMobilDriver()):
        simulate(tracks, road, 1, driver, cfg)
    return numba_cache.warm_up_result("driving", time.perf_counter() - t0,
                                      (observed_kernel, forecast_bounded, driving_rows_kernel,
                                       scored_checks))
