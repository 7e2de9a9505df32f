"""The planner's two modes as strategies behind one interface (``plan(request, weights) ->
PlanOutput``), ROS-free: the planner node converts messages into requests, calls its strategy and
publishes the output (plan or reference, candidates, markers, diagnostics).

* :class:`OpenLoopStrategy`: a scheduler ``Cycle`` (forecast or logged neighbours) -> the
  reward's candidates, scored; the plan is the most probable one's rollout.
* :class:`ClosedLoopStrategy`: a replay's world start -> the reference of a driver model of the
  registry (``core.drivers``: the reward drivers, IDM+MOBIL, constant velocity, any registered
  one) for that period, with the candidate it chose when the driver plans over candidates.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from drivirl_nodes.core import closed_loop_drivers, features
from drivirl_nodes.core.closed_loop import (
    ClosedLoopConfig,
    PeriodStart,
    planner_digest,
    planning_view,
    run_rng,
)
from drivirl_nodes.core.closed_loop_drivers import PREFERRED_HEADWAY_KEY
from drivirl_nodes.core.drivers import driver_model
from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.features import FEATURE_NAMES
from drivirl_nodes.core.reward import (
    RewardWeights,
    load_weights,
    resolve_weights_path,
    validate_weights,
)
from drivirl_nodes.core.road import Road, load_road
from drivirl_nodes.core.sampler import SamplingConfig
from drivirl_nodes.core.scenes import scene_at
from drivirl_nodes.core.types import Scene, TrackSet
from drivirl_nodes.pipeline import online
from drivirl_nodes.pipeline.scheduler import Cycle

HOW_TO_GET_WEIGHTS = ("train them with `python3 ros2_ws/drivirl.py train` (writes "
                      "config/weights/<id>.yaml and general.yaml), or quick-start with "
                      "`python3 ros2_ws/drivirl.py online --ego ID --fit-weights`")
AUTO_DRIVER = ""
"""The closed-loop driver parameter's default: the reward driver of the loaded weights
(``personalized`` for an ego's own weights, ``general`` otherwise)."""
DRIVING_SUBDIR = "driving"
"""``<weights_dir>/driving/``: the driving weights ``train`` writes beside the paper's
(``pipeline.driving_weights``); the closed-loop planner drives with them when present."""
FITTED_FOR_KEY, FITTED_FOR_DRIVING = "fitted_for", "driving"   # their summary says so
SHRUNK_SUBDIR = "shrunk"       # <weights_dir>/driving/shrunk/<ego>.yaml: the shrunk fits
VALIDATED_SUBDIR = "validated"  # driving/validated/<ego>.yaml: closed-loop validated fits
VALIDATED_STRENGTH_KEY = "closed_loop_cv_strength"
"""A closed-loop validated fit's chosen strength (``personal_validation``): in its summary, on
file and on /reward_weights, so it says what it is."""
PERSONAL_MODEL_KEY, SHRUNK_MODEL = "personal_model", "shrunk"
"""On /reward_weights a shrunk fit says so in its summary (a file says it by its directory)."""
TOPIC_SOURCE = "/reward_weights"
"""How the planner names weights it received (``topic_source``), not read from a file."""
DRIVING_RANK = 2
"""``weights_rank`` of driving weights: general ones 2, an ego's own 3 (paper weights 0 / 1)."""


def warm_up(driving: bool = False) -> str:
    """Compile or load the planner's kernels now, not at the first plan (what was done);
    ``driving``: also those of the closed-loop driving path (prediction, driving candidates,
    safety layer)."""
    return str(closed_loop_drivers.warm_up()) if driving else str(features.warm_up())


def road_named(name: str) -> Road:
    """The road description of a location (``config/roads/<name>.yaml``)."""
    return load_road(name)


@dataclass(frozen=True)
class PlanOutput:
    """One answer of a strategy: the plan (S+1,) [m, m/s, m/s^2], the candidates it was chosen
    from (M, S+1; M = 0 for a driver without candidates), their probabilities and the chosen
    index (-1: none) with its probability (NaN: none)."""

    ego_id: int
    t0_s: float
    dt_s: float
    x: np.ndarray
    y: np.ndarray
    candidates_x: np.ndarray
    candidates_y: np.ndarray
    probabilities: np.ndarray
    chosen: int
    probability: float
    driver: str
    scene: Scene
    result: online.PlanResult | None = None     # open loop: what /planner/candidates carries

    def velocities(self) -> dict[str, np.ndarray]:
        """x, y and their finite-difference velocities and accelerations (S+1,)."""
        vx, vy = (np.gradient(a, self.dt_s) if a.size > 1 else np.zeros_like(a)
                  for a in (self.x, self.y))
        ax, ay = (np.gradient(a, self.dt_s) if a.size > 1 else np.zeros_like(a)
                  for a in (vx, vy))
        return {"x": self.x, "y": self.y, "vx": vx, "vy": vy, "ax": ax, "ay": ay}

    def first_nonfinite(self) -> str | None:
        """The first output field with a non-finite value (None: all finite)."""
        if self.result is not None:
            return self.result.first_nonfinite()
        for name, arr in (("x", self.x), ("y", self.y), ("candidates.x", self.candidates_x),
                          ("candidates.y", self.candidates_y),
                          ("probabilities", self.probabilities)):
            if not np.all(np.isfinite(np.asarray(arr, float))):
                return name
        return None


@dataclass(frozen=True)
class WorldStartRequest:
    """A decoded ``/closed_loop/world_start``: the period's start and the neighbours' log."""

    start: PeriodStart
    log: TrackSet


class PlanningStrategy(Protocol):
    def plan(self, request, weights: RewardWeights, personalized: bool) -> PlanOutput: ...


@dataclass
class OpenLoopStrategy:
    """Open loop on replayed traffic: score the reward's candidates on the cycle's scene."""

    sampling: SamplingConfig
    environment: EnvironmentConfig
    temperature: float
    neighbour_range_m: float
    road: Road | None = None

    def plan(self, request: Cycle, weights: RewardWeights, personalized: bool) -> PlanOutput:
        c = request
        if c.tracks is not None:   # log_replay: exactly the offline scene
            scene = scene_at(c.tracks, c.ego, c.frame0, self.sampling.steps,
                             self.neighbour_range_m)
        else:
            if c.snapshot is None:
                raise KeyError(f"snapshot frame {c.frame0} no longer buffered")
            scene = online.forecast_scene(c.snapshot, c.ego, c.forecast, self.road)
        res = online.plan_scene(scene, self.road, weights, self.sampling, self.environment,
                                self.temperature)
        plan = res.plan_arrays()
        j = res.chosen
        return PlanOutput(c.ego, c.t0_s, scene.dt_s, plan["x"], plan["y"], res.rollout.x,
                          res.rollout.y, res.probabilities, j, float(res.probabilities[j]),
                          weights.driver_id, scene, res)


def reads_neighbour_future(driver: str) -> bool:
    """True when closed-loop driver ``driver`` (``AUTO_DRIVER``: the reward driver) plans on the
    neighbours' logged window: the replay is then told to send it (``closed_loop_log_window``)."""
    return driver != AUTO_DRIVER and driver_model(driver).reads_neighbour_future


@dataclass
class ClosedLoopStrategy:
    """Closed loop with the replay: the period's planning view -> a registered driver's
    reference. ``driver``: a closed-loop model of ``core.drivers`` (``AUTO_DRIVER``: the reward
    driver of the weights). The run's generator restarts at period 0, as ``simulate`` does."""

    config: ClosedLoopConfig
    driver: str = AUTO_DRIVER
    road: Road | None = None

    def __post_init__(self) -> None:
        if self.driver != AUTO_DRIVER:
            model = driver_model(self.driver)
            if model.closed_loop is None:
                raise ConfigError(f"driver model {self.driver!r} does not drive closed loop",
                                  path="planner parameters", field="closed_loop_driver")
            if model.needs_log:     # the live planner gets the neighbours' window, not the log
                raise ConfigError(f"driver model {self.driver!r} reads the ego's logged "
                                  "future: it runs offline only (closedloop)",
                                  path="planner parameters", field="closed_loop_driver")
        self._rng: np.random.Generator | None = None
        self.last_period: int | None = None

    @property
    def digest(self) -> str:
        """The settings' fingerprint a replay must share (``core.closed_loop.planner_digest``)."""
        return planner_digest(self.config, reads_neighbour_future(self.driver))

    def driver_name(self, personalized: bool) -> str:
        if self.driver != AUTO_DRIVER:
            return self.driver
        return "personalized" if personalized else "general"

    def gap(self, period: int) -> bool:
        """True when ``period`` does not follow the last one answered (a sampled selection
        will then differ from the offline run)."""
        return period != 0 and self.last_period is not None and period != self.last_period + 1

    def plan(self, request: WorldStartRequest, weights: RewardWeights,
             personalized: bool) -> PlanOutput:
        start, log = request.start, request.log
        name = self.driver_name(personalized)
        model = driver_model(name)
        driver = model.driver(weights if model.weights_key is not None else None)
        if start.period == 0 or self._rng is None:
            self._rng = run_rng(self.config, start.location, start.ego_id, name)
        view = planning_view(log, np.arange(len(log)), start, self.road, self.config)
        cx = cy = np.zeros((0, view.scene.steps + 1))
        probs = np.zeros(0)
        plan_fn = getattr(driver, "plan", None)
        if callable(plan_fn):      # a driver planning over candidates: they are shown too
            p = plan_fn(view, self._rng)
            x, y, chosen, prob = p.x_m, p.y_m, int(p.chosen), float(p.probability)
            cx, cy, probs = p.candidates.x, p.candidates.y, np.asarray(p.probabilities, float)
        else:
            ref = driver.reference(view, self._rng)
            x, y, chosen, prob = ref.x_m, ref.y_m, int(ref.chosen), float(ref.probability)
        self.last_period = start.period
        return PlanOutput(start.ego_id, view.scene.t0_s, view.scene.dt_s, np.asarray(x, float),
                          np.asarray(y, float),
                          np.asarray(cx, float), np.asarray(cy, float), probs, chosen, prob,
                          name, view.scene)


# ---- per-ego state and weights -------------------------------------------------------------
@dataclass
class EgoState:
    """Weights and running statistics of one planned ego."""

    ego: int
    weights: RewardWeights | None = None
    weights_source: str = ""
    personalized: bool = False
    rank: int = -1             # closed loop: ``weights_rank`` of the weights (-1: none yet)
    plans: int = 0
    misses: int = 0
    refused: int = 0           # cycles not published: non-finite outputs
    latencies_ms: deque = field(default_factory=lambda: deque(maxlen=1000))
    compute_ms: deque = field(default_factory=lambda: deque(maxlen=1000))
    last_hl: float = float("nan")
    hls: list = field(default_factory=list)

    def load_file_weights(self, weights_dir: Path, closed_loop_driver: str | None = None
                          ) -> None:
        """``<weights_dir>/<ego>.yaml``, else ``general.yaml``; ConfigError saying how to get
        some otherwise. Closed loop (``closed_loop_driver`` not None): the driving weights
        first (``closed_loop_weights_path``), of any registered feature set."""
        try:
            path = resolve_weights_path(weights_dir, self.ego) if closed_loop_driver is None \
                else closed_loop_weights_path(weights_dir, self.ego, closed_loop_driver)
        except ConfigError:
            raise ConfigError(f"no weights for ego {self.ego}: neither {self.ego}.yaml nor "
                              f"general.yaml; {HOW_TO_GET_WEIGHTS}", path=str(weights_dir)
                              ) from None
        self.weights = load_weights(path, expected_names=scored_names(closed_loop_driver))
        self.personalized = path.stem != "general"
        self.weights_source = str(path)
        if closed_loop_driver is not None:
            self.rank = weights_rank(self.weights, self.ego, closed_loop_driver,
                                     path.parent.name == SHRUNK_SUBDIR) or 0


def scored_names(closed_loop_driver: str | None) -> tuple[str, ...] | None:
    """The feature names a planner's weights must have: open loop the paper's eight (its
    scoring has no driver traits); closed loop any registered set (None: the driving planner
    scores every feature by name, with the run's desired speed and headway)."""
    return FEATURE_NAMES if closed_loop_driver is None else None


def closed_loop_weights_path(weights_dir: str | Path, ego: int,
                             driver: str = AUTO_DRIVER) -> Path:
    """The weights file the closed-loop planner drives ``ego`` with: from
    ``<weights_dir>/driving/`` when it exists (``driving/<ego>.yaml``, else
    ``driving/general.yaml``; driver ``shrunk`` / ``validated``: ``driving/shrunk/<ego>.yaml``
    / ``driving/validated/<ego>.yaml`` first; ``general``: ``driving/general.yaml``), else
    ``<weights_dir>``'s own (``<ego>.yaml``, else ``general.yaml``: the paper's weights, not
    fitted for driving). ConfigError with none."""
    d = Path(weights_dir)
    sub = d / DRIVING_SUBDIR
    if sub.is_dir():
        names = {"general": ["general.yaml"],
                 "shrunk": [f"{SHRUNK_SUBDIR}/{ego}.yaml", "general.yaml"],
                 "validated": [f"{VALIDATED_SUBDIR}/{ego}.yaml", "general.yaml"]
                 }.get(driver, [f"{ego}.yaml", "general.yaml"])
        for name in names:
            if (sub / name).is_file():
                return sub / name
    return resolve_weights_path(d, ego)


def fitted_for_driving(weights: RewardWeights) -> bool:
    """True for driving weights (``pipeline.driving_weights`` marks their summary)."""
    return (weights.summary or {}).get(FITTED_FOR_KEY) == FITTED_FOR_DRIVING


def closed_loop_weights_note(weights: RewardWeights, source: str | Path, driver: str
                             ) -> tuple[bool, str]:
    """(is a warning, one line) on the weights closed-loop ``driver`` drives with: the driving
    weights' source (a file, or ``/reward_weights ...``) and preferred headway, or a warning
    that they were not fitted for driving (a driver that needs no weights: which source only)."""
    model = None if driver == AUTO_DRIVER else driver_model(driver)
    if model is not None and model.weights_key is None:
        return False, f"{driver} drives (no reward weights; {source} loaded)"
    if fitted_for_driving(weights):
        h = (weights.summary or {}).get(PREFERRED_HEADWAY_KEY)
        own = f", preferred headway {float(h):.2f} s" if h is not None else ""
        return False, (f"drives with driving weights {source} ({len(weights.feature_names)} "
                       f"features, costs <= 0{own})")
    if str(source).startswith(TOPIC_SOURCE):
        return True, (f"drives with {source}: paper weights, NOT fitted for driving "
                      "(`drivirl.py train --publish` publishes driving weights beside them)")
    return True, (f"drives with {source}: paper weights, NOT fitted for driving (no "
                  f"{DRIVING_SUBDIR}/ beside them; `drivirl.py train` writes "
                  f"<out>/{DRIVING_SUBDIR}/)")


def topic_source(weights: RewardWeights) -> str:
    """The name of received weights in the planner's log lines and diagnostics."""
    kind = (" driving" + (" shrunk" if is_shrunk(weights) else "")
            if fitted_for_driving(weights) else "")
    return f"{TOPIC_SOURCE} (driver {weights.driver_id!r}{kind})"


def is_shrunk(weights: RewardWeights) -> bool:
    """True for a shrunk fit received on /reward_weights (``PERSONAL_MODEL_KEY``)."""
    return (weights.summary or {}).get(PERSONAL_MODEL_KEY) == SHRUNK_MODEL


def weights_rank(weights: RewardWeights, ego: int, driver: str, shrunk: bool) -> int | None:
    """How well ``weights`` suit closed-loop ``driver`` driving ``ego`` (higher is better, the
    order ``closed_loop_weights_path`` picks files in): driving weights before paper ones, the
    ego's own before general. None: not for this ego or driver (another vehicle's; a shrunk fit
    for any driver but ``shrunk``, a plain one for ``shrunk``, likewise a validated one for
    ``validated``; an ego's own driving fit for ``general``)."""
    general = weights.driver_id == "general"
    if not general and weights.driver_id.rpartition(":")[2] != str(ego):
        return None
    driving = fitted_for_driving(weights)
    validated = VALIDATED_STRENGTH_KEY in (weights.summary or {})
    if not general and driving and (shrunk != (driver == "shrunk") or driver == "general"
                                    or validated != (driver == "validated")):
        return None
    return (DRIVING_RANK if driving else 0) + (0 if general else 1)


@dataclass(frozen=True)
class WeightsOffer:
    """What the closed-loop planner does with weights received for one ego: take them or not,
    and the one line it logs (a warning when ``warn``)."""

    take: bool
    warn: bool
    line: str


def closed_loop_offer(st: EgoState, weights: RewardWeights, source: str, driver: str
                      ) -> WeightsOffer | None:
    """Received ``weights`` for ego ``st`` in closed loop: taken when they suit ``driver`` at
    least as well as what it drives with now (``weights_rank``; a newer version of the same
    kind replaces the old); paper weights never replace driving ones (refused, one warning
    line). None: not for this ego or driver (nothing to say)."""
    rank = weights_rank(weights, st.ego, driver, is_shrunk(weights))
    if rank is None:
        return None
    if st.weights is None or rank >= st.rank:
        warn, line = closed_loop_weights_note(weights, source, driver)
        return WeightsOffer(True, warn, line)
    if rank < DRIVING_RANK <= st.rank:
        return WeightsOffer(False, True, f"ignored {source}: paper weights, NOT fitted for "
                            f"driving; keeps driving weights {st.weights_source}")
    return WeightsOffer(False, False, f"ignored {source} (general); keeps its own "
                        f"{st.weights_source}")


def take_weights(st: EgoState, weights: RewardWeights, source: str, driver: str) -> None:
    """``st`` drives with ``weights`` from now on (closed loop: their ``weights_rank``)."""
    swap_weights([st], weights, source)
    st.rank = weights_rank(weights, st.ego, driver, is_shrunk(weights)) or 0


def offer_weights(egos: dict[int, EgoState], weights: RewardWeights, source: str,
                  driver: str) -> list[tuple[bool, str]]:
    """Closed loop: received ``weights`` offered to every ego (``closed_loop_offer``), taken
    where they suit; (is a warning, log line) per ego they were for (none: for no ego here)."""
    lines = []
    for st in egos.values():
        offer = closed_loop_offer(st, weights, source, driver)
        if offer is None:
            continue
        if offer.take:
            take_weights(st, weights, source, driver)
            lines.append((offer.warn, f"ego {st.ego}: weights swapped; ego {st.ego} "
                                      f"{offer.line}"))
        else:
            lines.append((offer.warn, f"ego {st.ego}: {offer.line}"))
    return lines


@dataclass
class WeightsWait:
    """The closed-loop planner's wait for driving weights on /reward_weights before its first
    answer (``until``: a monotonic time; None: no wait, or over)."""

    until: float | None
    wait_s: float

    def ready(self, egos: dict[int, EgoState], now: float, weights_dir: Path | str
              ) -> list[str] | None:
        """None while waiting; else the warning lines of the egos that drive without driving
        weights (at the end of the wait). ConfigError when an ego has no weights at all."""
        if self.until is None:
            return []
        if all(st.rank >= DRIVING_RANK for st in egos.values()):
            self.until = None
            return []
        if now < self.until:
            return None
        self.until = None
        none = [st.ego for st in egos.values() if st.weights is None]
        if none:
            raise ConfigError(f"no weights for ego {none[0]}: none in {weights_dir} and none "
                              f"on {TOPIC_SOURCE} within {self.wait_s:g} s",
                              path="planner parameters", field="closed_loop_weights_wait_s")
        return [f"ego {st.ego}: no driving weights on {TOPIC_SOURCE} within {self.wait_s:g} s;"
                f" drives with {st.weights_source}" for st in egos.values()
                if st.rank < DRIVING_RANK]


def weights_targets(egos: dict[int, EgoState], weights: RewardWeights) -> list[EgoState]:
    """The egos a received weights set is for: its driver id is the vehicle id, optionally
    qualified by its location ('i-80:54', as the trainer writes it when it pools sources), or
    'general' for egos without personalized weights."""
    vid = weights.driver_id.rpartition(":")[2]
    return [st for st in egos.values()
            if vid == str(st.ego) or (weights.driver_id == "general" and not st.personalized)]


def swap_weights(targets: list[EgoState], weights: RewardWeights, source: str) -> None:
    for st in targets:
        st.weights, st.weights_source = weights, source
        st.personalized = weights.driver_id != "general"


def checked_weights(weights: RewardWeights, source: str,
                    names: tuple[str, ...] | None = FEATURE_NAMES) -> RewardWeights:
    """Received weights validated against the planner's features (``scored_names``;
    ConfigError / ValueError)."""
    return validate_weights(weights, source, names)
