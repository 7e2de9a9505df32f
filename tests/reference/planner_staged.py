"""The driving planning cycle stage by stage through the public stage functions, as
``core.planner.plan`` ran it before its stages were fused into compiled calls: predict,
propose (sampled, then the driving candidates, concatenated), ``rollout``,
``compute_features``, ``rewards``, ``assess`` (or ``select`` of nothing when the safety layer is
off), the Boltzmann choice. ``plan`` must return the same bits (tests/core/test_planner_bitwise.py):
the stage functions are the rules' one home, the fused cycle re-implements only the plumbing."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from drivirl_nodes.core.driving_candidates import (
    DrivingCandidatesConfig,
    concat_candidates,
    driving_candidates,
    fallback_candidate,
)
from drivirl_nodes.core.environment import EnvironmentConfig, WorldStart, rollout
from drivirl_nodes.core.features import (
    PREFERRED_HEADWAY_S,
    FeatureContext,
    compute_features,
    lane_flow_speed,
)
from drivirl_nodes.core.planner import (
    DrivingConfig,
    Plan,
    boltzmann,
    desired_speed,
    driving_weights,
)
from drivirl_nodes.core.prediction import Prediction, predicted_scene
from drivirl_nodes.core.reward import RewardWeights, rewards
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.safety import FALLBACK_TIER, SafetyMode, assess, select
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from drivirl_nodes.core.types import Scene


def plan(scene: Scene, start: WorldStart | None, road: Road, weights: RewardWeights,
         sampling: SamplingConfig, environment: EnvironmentConfig, config: DrivingConfig,
         rng: np.random.Generator, v_start_mps: float, temperature: float = 1.0,
         sampled: bool = False, desired_speed_mps: float = math.nan,
         headway_s: float = PREFERRED_HEADWAY_S) -> Plan:
    pred, pred_start = predicted_scene(scene, start, road, config.prediction,
                                       config.prediction_range_m)
    if config.forecast_until_forced and pred_start is not None and \
            config.prediction != Prediction.ORACLE and pred_start.overridden.any():
        pred_start = replace(pred_start, overridden=np.zeros_like(pred_start.overridden))
    cand = sample_candidates(scene, road, sampling, rng)
    v_des = desired_speed_mps if math.isfinite(desired_speed_mps) else \
        desired_speed(v_start_mps, scene, road)
    flow = lane_flow_speed(pred, road)
    if config.desired_at_least_flow and math.isfinite(flow):
        v_des = max(v_des, flow)
    if config.candidates is not None:
        cand = concat_candidates(cand, driving_candidates(scene, pred, road, cand.t, v_des,
                                                          config.candidates))
    ro = rollout(pred, cand, road, environment, pred_start, neighbours=False)
    ctx = FeatureContext(v_des, flow, headway_s)
    f = compute_features(ro, pred, road, environment, tuple(weights.feature_names), ctx)
    r = rewards(f, driving_weights(weights) if config.comfort_never_rewarded else weights)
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
    p[sa.allowed] = boltzmann(r[sa.allowed], temperature)
    j = int(rng.choice(p.size, p=p)) if sampled else int(np.argmax(p))
    return Plan(cand.x[j], cand.y[j], j, float(p[j]), sa.tier, cand, p, sa.allowed, v_des)
