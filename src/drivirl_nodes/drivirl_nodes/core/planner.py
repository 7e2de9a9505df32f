"""A planner you could let drive: propose -> predict -> score (safety layer, then the reward).

One planning cycle of the learned driver in closed loop (the PDM-Closed shape):

1. predict: the neighbours observed now, forecast over the horizon (``core.prediction``:
   IDM+MOBIL by default, CV selectable, the logged future only as the labelled ``oracle``);
2. propose: the paper's polynomial candidates (``core.sampler``) plus the driving candidates
   (stop profiles, IDM following, the IDM+MOBIL reference: ``core.driving_candidates``);
3. roll every candidate out among the predicted neighbours (``core.environment``), apply the
   safety layer (``core.safety``: at-fault collision, footprint off the drivable area,
   headway/TTC), and let the learned reward rank what remains (Boltzmann, most probable or a
   seeded draw); nothing left: the emergency fallback (strongest braking in the lane).

The reward reads the paper's eight features and, when its weights name them, the extended
ones (``core.feature_registry``) with the driver's context: the desired speed and preferred
headway fixed when the run began from what was known then (``core.traits.run_traits``: the
human's log before the run when there is one, else its speed then or the road's flow around
it, and the population headway; a personal model's own headway from its training windows,
``closed_loop_drivers.RewardDriver``); the flow of its lane now, which is also a floor of the
desired speed (``DrivingConfig.desired_at_least_flow``).

``DrivingConfig.paper()`` is the paper's planner (oracle log window, its candidates only, no
safety layer): the behaviour of the closed loop before this module.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .driving_candidates import DrivingCandidatesConfig, fallback_candidate, propose
from .environment import EnvironmentConfig, RolloutJob, WorldStart, rollout
from .features import (
    PREFERRED_HEADWAY_S,
    FeatureContext,
    compiled_features,
    compiled_layout,
    compute_features,
    desired_speed_estimate,
    lane_flow_speed,
)
from .kernels import rollout_all
from .planner_kernels import packed_thresholds, scored_checks
from .prediction import Prediction, predicted_parts, subset_start
from .reward import RewardWeights, rewards
from .road import Road
from .safety import FALLBACK_TIER, SafetyConfig, SafetyMode, assess, select
from .sampler import Candidates, SamplingConfig, sample_candidates
from .traits import MIN_DESIRED_SPEED_MPS
from .types import LANE_WIDTH_M, Scene


@dataclass(frozen=True)
class DrivingConfig:
    """The planner's stages (enums accept their string values). Defaults: driving."""

    prediction: Prediction = Prediction.IDM_MOBIL
    prediction_range_m: float | None = None    # None: prediction.interaction_range
    candidates: DrivingCandidatesConfig | None = field(default_factory=DrivingCandidatesConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    # a learned weight that pays for discomfort (|a|, |jerk| > 0) is read as 0 when driving:
    # the demonstrations' polynomial fits are jerkier than the sampled candidates, so a fit can
    # come out paying for jerk, which the stop profiles (never in training) then exploit
    comfort_never_rewarded: bool = True
    # the candidates' rollout starts every predicted neighbour on its forecast, reacting (the
    # IDM override chain) only once a candidate forces it, as the demonstrations were scored
    # in training (neighbours replay until forced); carried over as reacting, a queue behind a
    # standing ego made every drive-off pay for its followers' IDM overshoot (interaction)
    forecast_until_forced: bool = True
    # the desired speed is at least the flow of the ego's lane observed ahead now (a stand-in
    # for the training scenes' recent-speed estimate, which follows a human keeping up with
    # its lane): a desired speed fixed at a queue's speed when the run began capped the speed
    # shortfall's target there after the queue had dissolved (re-estimating it from the
    # ego's own driven speeds instead lowered it whenever the ego fell behind)
    desired_at_least_flow: bool = True

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "prediction", Prediction(self.prediction))
        except ValueError:
            raise ValueError(f"prediction must be one of {[p.value for p in Prediction]}, "
                             f"not {self.prediction!r}") from None

    @classmethod
    def paper(cls) -> DrivingConfig:
        """The paper's planner: the log window (oracle), its candidates, no safety layer."""
        return cls(prediction=Prediction.ORACLE, candidates=None,
                   safety=SafetyConfig(mode=SafetyMode.OFF), comfort_never_rewarded=False,
                   forecast_until_forced=False, desired_at_least_flow=False)


COMFORT_FEATURES = ("abs_ax", "abs_ay", "abs_jerk_x")
# costs by their definition (comfort, running below the desired or the gap's speed, off the
# lane's flow, closer than the preferred headway): a driving fit keeps their weights <= 0
# (``irl.IRLConfig.nonpositive``) instead of clipping a fitted reward for them afterwards. The
# speed itself too: with the desired speed in the shortfalls, a positive weight on speed is a
# reward for going faster than any desired speed, unbounded on a free road (docs/method.md §16.4)
DRIVING_COSTS = COMFORT_FEATURES + ("speed", "speed_shortfall", "speed_shortfall_end",
                                    "flow_speed_deviation", "headway_shortfall")


def driving_weights(weights: RewardWeights) -> RewardWeights:
    """``weights`` with the comfort features' weights clipped at 0 from above (see
    ``DrivingConfig.comfort_never_rewarded``); the same object when none is positive. The
    last answer is kept for the same weights object with the same weight values (a planner
    asks every cycle)."""
    values = np.asarray(weights.weights)
    key = (values.tobytes(), tuple(weights.feature_names))
    last = _LAST_DRIVING_WEIGHTS
    if last and last[0] is weights and last[1] == key:
        return last[2]
    idx = [i for i, n in enumerate(weights.feature_names) if n in COMFORT_FEATURES]
    if not idx or (values[idx] <= 0).all():
        out = weights
    else:
        w = np.array(weights.weights, float)
        w[idx] = np.minimum(w[idx], 0.0)
        out = replace(weights, weights=w)
    _LAST_DRIVING_WEIGHTS[:] = [weights, key, out]
    return out


_LAST_DRIVING_WEIGHTS: list = []        # [weights, (their values, names), driving_weights]


@dataclass(frozen=True)
class Plan:
    """One cycle's outcome: the reference (S+1,), the executed candidate's index among
    ``candidates`` (``n_candidates``: the fallback, whose probability is NaN), its
    probability, the safety tier (0 safe, 1 best headway only, 2 only the closed loop's
    at-fault rule excuses its contacts, ``safety.FALLBACK_TIER`` the fallback), and what was
    scored."""

    x_m: np.ndarray
    y_m: np.ndarray
    chosen: int
    probability: float
    tier: int
    candidates: Candidates
    probabilities: np.ndarray
    allowed: np.ndarray
    desired_speed_mps: float


def desired_speed(v_start_mps: float, scene: Scene, road: Road) -> float:
    """The driver's desired speed [m/s] (``features.desired_speed_estimate``): its speed when
    the run began is its own past; the road's flow now when that was nearly standstill (only
    then is the flow looked up)."""
    own = math.isfinite(v_start_mps) and v_start_mps >= MIN_DESIRED_SPEED_MPS
    return desired_speed_estimate(math.nan, v_start_mps, math.nan if own else
                                  lane_flow_speed(scene, road, road_flow=True))


def boltzmann(r: np.ndarray, temperature: float) -> np.ndarray:
    """``reward.probabilities`` of one (M,) vector (M >= 1), the same bits without its
    general-purpose overhead: scipy's log-sum-exp (the maxima separated out of the sum,
    log1p of the rest) in the NumPy calls it makes. With a finite maximum no step can warn
    (exp of values <= 0, log of values >= 1): NumPy's warning state is left alone then."""
    z = np.asarray(r, float) / float(temperature)
    z_max = z.max(keepdims=True)
    if math.isfinite(z_max[0]):
        return _boltzmann(z, z_max)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _boltzmann(z, z_max)


def _boltzmann(z: np.ndarray, z_max: np.ndarray) -> np.ndarray:
    top = z == z_max
    m = top.sum(keepdims=True, dtype=float)
    s = np.exp(np.where(top, -np.inf, z) - z_max).sum(keepdims=True)
    s = np.where(s == 0, s, s / m)
    lse = np.log1p(s) + np.log(m) + z_max
    if not np.isfinite(lse[0]):
        lse = np.log(np.exp(z).sum(keepdims=True))
    return np.exp(z - lse)


def _scored(pred: Scene, start: WorldStart | None, pose: tuple | None, cand: Candidates,
            road: Road, environment: EnvironmentConfig, safety: SafetyConfig, layout: tuple,
            ctx: FeatureContext, weights: RewardWeights, safety_on: bool
            ) -> tuple[np.ndarray, np.ndarray, int]:
    """(rewards, allowed mask, safety tier) of the candidates: the compiled rollout (from
    ``start``, else ``pose`` with nobody overridden), then the safety layer's checks, its
    selection and the gap-limited speed in one compiled call
    (``planner_kernels.scored_checks``), the features and the reward; the bits of
    ``rollout``, ``assess`` and ``compute_features``."""
    job = RolloutJob.of(pred, cand, road, environment, start, False, pose)
    S1, M = job.steps + 1, len(cand)
    heading = np.arctan2(pred.neighbour_vy[:, :S1], pred.neighbour_vx[:, :S1]) if safety_on \
        else _NONE_2D
    flags = np.empty((5, M), np.bool_)     # at fault, off road, unsafe merge, blamed, allowed
    deficit = np.empty(M)
    v_gap = np.empty((M, S1)) if layout[3] else _NONE_2D
    _w, x_lo, x_hi = road.kernel_shape
    i, o = job.inputs, job.outputs
    job.check(rollout_all(*i, False, *o))
    tier = scored_checks(i[1], i[4], i[5], i[6], i[7], i[8], i[9], i[10], o[0], o[5],
                         safety_on, heading, float(x_lo), float(x_hi),
                         packed_thresholds(safety, job.dt_s), flags[0], flags[1], deficit,
                         flags[2], flags[3], layout[3], LANE_WIDTH_M / 2, float(ctx.headway_s),
                         v_gap, float(safety.deficit_tolerance_m),
                         bool(safety.unavoidable_by_judge), flags[4])
    _E, _NF, _NB, F, FS, ev, _carry = o
    r = rewards(compiled_features(F, FS, ev[0], v_gap, layout, ctx), weights)
    return r, flags[4].copy(), tier


_NONE_2D = np.empty((0, 0))


def plan(scene: Scene, start: WorldStart | None, road: Road, weights: RewardWeights,
         sampling: SamplingConfig, environment: EnvironmentConfig, config: DrivingConfig,
         rng: np.random.Generator, v_start_mps: float, temperature: float = 1.0,
         sampled: bool = False, desired_speed_mps: float = math.nan,
         headway_s: float = PREFERRED_HEADWAY_S) -> Plan:
    """One planning cycle (see the module docstring). ``sampled``: a seeded draw from the
    allowed candidates' probabilities instead of the most probable. ``desired_speed_mps``
    (NaN: ``desired_speed`` from ``v_start_mps`` and the road now), ``headway_s``: the
    driver's parameters."""
    if config.prediction == Prediction.ORACLE:        # the log as it is
        pred, pred_start, pose, keep = scene, start, None, None
    else:
        pred, keep, pose = predicted_parts(scene, start, road, config.prediction,
                                           config.prediction_range_m)
        # a world start that overrides nobody is the pose alone (its arrays are never read)
        pred_start = None if start is None or config.forecast_until_forced or \
            not np.asarray(start.overridden)[keep].any() else subset_start(start, keep, pose)
    v_des = desired_speed_mps if math.isfinite(desired_speed_mps) else \
        desired_speed(v_start_mps, scene, road)
    flow = lane_flow_speed(pred, road)
    if config.desired_at_least_flow and math.isfinite(flow):
        v_des = max(v_des, flow)
    if config.candidates is not None:
        cand = propose(scene, pred, road, sampling, rng, v_des, config.candidates)
    else:
        cand = sample_candidates(scene, road, sampling, rng)
    safety_on = config.safety.mode != SafetyMode.OFF
    ctx = FeatureContext(v_des, flow, headway_s)
    w = driving_weights(weights) if config.comfort_never_rewarded else weights
    layout = compiled_layout(tuple(weights.feature_names))
    if layout is None:             # a derived feature without compiled code: stage by stage
        if pred_start is None and keep is not None:
            pred_start = subset_start(None, keep, pose)
        ro = rollout(pred, cand, road, environment, pred_start, neighbours=False)
        r = rewards(compute_features(ro, pred, road, environment, tuple(weights.feature_names),
                                     ctx), w)
        if safety_on:
            sa = assess(ro, road, config.safety, pred)
        else:
            z = np.zeros(len(cand), bool)
            sa = select(z, z, np.zeros(len(cand)), config.safety)
        allowed, tier = sa.allowed, sa.tier
    else:
        r, allowed, tier = _scored(pred, pred_start, pose, cand, road, environment,
                                   config.safety, layout, ctx, w, safety_on)
    if tier == FALLBACK_TIER:
        fb = fallback_candidate(scene, road, cand.t, config.candidates or
                                DrivingCandidatesConfig())
        return Plan(fb.x[0], fb.y[0], len(cand), math.nan, FALLBACK_TIER, cand,
                    np.zeros(len(cand)), allowed, v_des)
    p = np.zeros(len(cand))
    p[allowed] = boltzmann(r[allowed], temperature)
    j = int(rng.choice(p.size, p=p)) if sampled else int(np.argmax(p))
    return Plan(cand.x[j], cand.y[j], j, float(p[j]), tier, cand, p, allowed, v_des)
