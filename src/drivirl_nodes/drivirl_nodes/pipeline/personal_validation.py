"""Personalization chosen where it drives: a driver's prior strength by closed-loop validation
on its own training windows.

The shrunk model's strength is cross-validated open loop (``pipeline.personalization``: the
held-out human likeness of the candidate ranking, one strength for all drivers). In closed
loop the error is longitudinal drift over the pass, which an open-loop score does not see, and
drivers differ in whether their own few scenes help: plain personal weights drive much closer
than general on some egos and stall on others. Here each driver gets its own strength, chosen
by what the closed loop measures, on data it may use:

for each of the driver's (validity-filtered) training windows w that precede its first test
window, the weights are fitted at every strength of the grid (``shrunk_fit`` towards the
general weights; ``inf``: the general weights themselves) on training windows that the fold
does not drive, and the learned planner drives the ego in closed loop from w's start
(``Scheme``: to the first test window by default, or for w's horizon; the same planner,
prediction and safety layer as ``closedloop``'s defaults; the run's desired speed from what
is known at w's start, a personal model's own headway); the strength with the smallest mean
ADE over the folds wins (ties: the stronger prior, so general unless the driver's own data
drive closer). The final weights are fitted at that strength on all training windows.

No test window is read: the windows are the clean split's training scenes (disjoint from the
test windows), and only those before the first test window are driven, since a run's start
reads the log before it (its desired speed and headway) and a window after the test block
would read the test windows there; a driver with fewer than two such windows gets the general
weights. The general weights pool every evaluated driver's training scenes, the held-out ones
included (a bias towards general, i.e. against personalization).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, simulate, trace_of
from drivirl_nodes.core.closed_loop_drivers import PREFERRED_HEADWAY_KEY, RewardDriver
from drivirl_nodes.core.closed_loop_metrics import compute
from drivirl_nodes.core.irl import FeatureBuffer, IRLConfig
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.types import TrackSet
from drivirl_nodes.pipeline.personalization import shrunk_fit
from drivirl_nodes.pipeline.planning import VALIDATED_STRENGTH_KEY
from drivirl_nodes.pipeline.protocol import gather

# the open-loop grid's range where it differs from general on the driving fits, then general
CLOSED_LOOP_STRENGTHS = (0.0, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, math.inf)
STRENGTH_KEY = VALIDATED_STRENGTH_KEY          # the chosen strength in the weights' summary
HELD_OUT_KEY = "closed_loop_cv_ade_m"         # mean held-out window ADE per strength [m]


class Scheme(StrEnum):
    """What one validation fold drives. ``window``: one held-out training window for its
    horizon, fitted on all the others (leave-one-window-out). ``forward``: from a held-out
    window's start to the first test window (up to the whole stretch of training log before
    it), fitted on the training windows the drive does not cross; a long drive shows what a
    5 s window does not: drift and stalls that begin after a while (measured on the shared
    data, pass start: the window scheme chose personal weights for 20 of 54 drivers, three
    of which then stood nearly still for the pass; the forward scheme, chosen after seeing
    that, still keeps two whose stalls begin after the training stretch:
    docs/closed_loop_diagnosis.md, "Personalized vs general")."""

    WINDOW = "window"
    FORWARD = "forward"


@dataclass(frozen=True)
class ValidationConfig:
    """The strengths tried (per squared normalized weight; inf = the general weights), the
    fewest training windows before the test a driver needs to be validated (else: general)
    and the folds' scheme."""

    strengths: tuple[float, ...] = CLOSED_LOOP_STRENGTHS
    min_train_scenes: int = 2
    scheme: Scheme = Scheme.FORWARD
    # per-feature prior precisions the strengths multiply (the hierarchical prior's empirical-
    # Bayes 1 / (2 tau_k^2), ``personalization.hierarchical_precision``); None: isotropic
    precision: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        s = tuple(sorted(float(v) for v in self.strengths))
        if not s or s[0] < 0 or any(math.isnan(v) for v in s) or self.min_train_scenes < 2:
            raise ValueError("strengths must be >= 0 (non-empty), min_train_scenes >= 2")
        object.__setattr__(self, "strengths", s)
        object.__setattr__(self, "scheme", Scheme(self.scheme))
        if self.precision is not None:
            object.__setattr__(self, "precision", tuple(float(v) for v in self.precision))


@dataclass(frozen=True)
class ValidatedChoice:
    """One driver's choice: the strength, the mean held-out window ADE [m] per strength of
    the grid (NaN: not run), and how many windows were held out."""

    strength: float
    held_out_ade_m: tuple[float, ...]
    windows: int


def window_frame0(scene_id: str) -> int:
    """The start frame of a scene from its id ('<location>:<ego>:<frame0>')."""
    return int(str(scene_id).rsplit(":", 1)[1])


def weights_at(buffer: FeatureBuffer, general: RewardWeights, strength: float,
               irl: IRLConfig, key: str, precision: Sequence[float] | None = None
               ) -> RewardWeights:
    """The driver's weights at ``strength`` (times ``precision`` per feature when given):
    general itself at inf, else the MAP fit towards it (``personalization.shrunk_fit``; a
    buffer without scenes: general)."""
    if math.isinf(strength):
        return general
    lam = strength if precision is None else strength * np.asarray(precision, float)
    return shrunk_fit(buffer, general, lam, replace(irl, record_history=False), key)[0]


def window_ade(tracks: TrackSet, road: Road, ego_id: int, weights: RewardWeights,
               frame0: int, config: ClosedLoopConfig) -> float:
    """ADE [m] of the learned planner with ``weights`` driving the ego from ``frame0`` for
    ``config.max_duration_s`` (the window's horizon) against the human's log."""
    run = simulate(tracks, road, ego_id, RewardDriver("validation", weights), config,
                   int(frame0))
    return float(compute(trace_of(run, road), ("ade_m",))["ade_m"])


def choose_strength(tracks: TrackSet, road: Road, ego_id: int, buffer: FeatureBuffer,
                    general: RewardWeights, irl: IRLConfig, window_config: ClosedLoopConfig,
                    with_traits: Callable[[RewardWeights], RewardWeights],
                    before_frame: int, config: ValidationConfig = ValidationConfig(),
                    key: str = "") -> ValidatedChoice:
    """The driver's strength by closed-loop validation on its training ``buffer``, driving
    from the starts of the windows before ``before_frame`` (its first test window's start;
    module docstring, ``Scheme``). ``with_traits``: a personal fit with the driver's own
    set-points (its headway), as it drives; ``window_config``: the closed loop over one
    window's horizon."""
    grid = config.strengths
    n = buffer.n_scenes
    starts = np.array([window_frame0(i) for i in buffer.scene_ids], int)
    held = [i for i in range(n) if starts[i] < before_frame]
    if len(held) < config.min_train_scenes:
        return ValidatedChoice(math.inf, tuple(math.nan for _ in grid), 0)
    dt = window_config.environment.dt_s
    horizon = int(round(window_config.max_duration_s / dt))
    ade = np.full((len(held), len(grid)), np.nan)
    for row, i in enumerate(held):
        f0 = int(starts[i])
        if config.scheme is Scheme.WINDOW:
            rest, run_cfg = np.setdiff1d(np.arange(n), [i]), window_config
        else:       # to the frame before the first test window, fitted without the windows
            # the drive crosses
            rest = np.flatnonzero((starts + horizon < f0) | (starts >= before_frame))
            run_cfg = replace(window_config, max_duration_s=(before_frame - 1 - f0) * dt)
        fit_on = buffer.select(rest)
        for j, s in enumerate(grid):
            w = general if math.isinf(s) else with_traits(
                weights_at(fit_on, general, s, irl, key, config.precision))
            ade[row, j] = window_ade(tracks, road, ego_id, w, f0, run_cfg)
    mean = np.nanmean(ade, axis=0)
    return ValidatedChoice(best_strength(mean, grid), tuple(map(float, mean)), len(held))


def best_strength(mean_ade_m: Sequence[float], grid: Sequence[float]) -> float:
    """The strength of the smallest mean held-out ADE; of equal ones (1e-9 m) the strongest
    prior; inf (general) when nothing was measured."""
    m = np.asarray(mean_ade_m, float)
    if not np.isfinite(m).any():
        return math.inf
    lo = np.nanmin(m)
    return float(max(g for g, v in zip(grid, m) if np.isfinite(v) and v <= lo + 1e-9))


def validated_weights(buffer: FeatureBuffer, general: RewardWeights, choice: ValidatedChoice,
                      irl: IRLConfig, key: str,
                      with_traits: Callable[[RewardWeights], RewardWeights],
                      precision: Sequence[float] | None = None) -> RewardWeights:
    """The driver's weights at its chosen strength on all its training windows (general's
    weights at inf, without personal set-points), the choice in the summary."""
    w = weights_at(buffer, general, choice.strength, irl, key, precision)
    if not math.isinf(choice.strength):
        w = with_traits(w)
    strength = "inf" if math.isinf(choice.strength) else float(choice.strength)
    return replace(w, driver_id=str(key), summary={
        **(w.summary or {}), STRENGTH_KEY: strength, "scenes": int(buffer.n_scenes),
        HELD_OUT_KEY: [None if math.isnan(v) else round(v, 4) for v in choice.held_out_ade_m]})


def with_headway(weights: RewardWeights | None, headway_s: float) -> RewardWeights | None:
    """``weights`` carrying the driver's own preferred headway in their summary
    (``PREFERRED_HEADWAY_KEY``, read by ``RewardDriver``; weights files keep it)."""
    if weights is None or not math.isfinite(headway_s):
        return weights
    return replace(weights, summary={**weights.summary, PREFERRED_HEADWAY_KEY: float(headway_s)})


@dataclass(frozen=True)
class ValidationJob:
    """One driver's validation (picklable: the source travels beside it, as the protocol's
    driver jobs)."""

    key: str
    ego_id: int
    buffer: FeatureBuffer
    general: RewardWeights
    irl: IRLConfig
    headway_s: float
    test_frame0: int                   # the driver's first test window starts here (frame)
    window_config: ClosedLoopConfig
    config: ValidationConfig = ValidationConfig()


def run_validation(job: ValidationJob, source: tuple[TrackSet, Road]
                   ) -> tuple[RewardWeights, ValidatedChoice]:
    """A driver's validated weights and choice (module level: Dask pickles it)."""
    tracks, road = source
    traits = lambda w: with_headway(w, job.headway_s)   # noqa: E731
    choice = choose_strength(tracks, road, job.ego_id, job.buffer, job.general, job.irl,
                             job.window_config, traits, job.test_frame0, job.config,
                             job.key)
    return validated_weights(job.buffer, job.general, choice, job.irl, job.key, traits,
                             job.config.precision), choice


def validate_drivers(jobs: Sequence[ValidationJob], job_sources: Sequence, map_fn=map) -> list:
    """``run_validation`` of every job through a mapper (serial ``map`` or the cluster's)."""
    return list(gather(map_fn(run_validation, list(jobs), list(job_sources))))
