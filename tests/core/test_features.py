"""Features: hand-computed values on constant-speed runs, events, interaction, FDE/ADE."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivirl_nodes.core.environment import EnvironmentConfig, constant_velocity_scene, rollout
from drivirl_nodes.core.features import (
    COLLISION,
    FEATURE_NAMES,
    FEATURES,
    INTERACTION,
    average_displacement_error,
    compute_features,
    final_displacement_error,
    step_features,
)
from drivirl_nodes.core.sampler import human_candidate, sample_candidates
from tests.core.straight_roads import W, five_lanes, pick


def test_registry_order():
    assert tuple(FEATURES) == FEATURE_NAMES
    assert FEATURE_NAMES[6] == COLLISION and FEATURE_NAMES[7] == INTERACTION


def test_constant_speed_run_by_hand():
    road = five_lanes()
    v, g_front, g_rear = 15.0, 30.0, 24.0
    sc = constant_velocity_scene((100.0, -2 * W, v), [(100.0 + g_front, -2 * W, v),
                                                      (100.0 - g_rear, -2 * W, v),
                                                      (100.0 + 10.0, -W, v)])  # other lane
    cfg = EnvironmentConfig()
    r = rollout(sc, human_candidate(sc), road, cfg)
    assert not r.terminated[0] and not r.overridden.any()
    f = dict(zip(FEATURE_NAMES, compute_features(r, sc, road, cfg)[0]))
    S = 50
    assert f["speed"] == pytest.approx(v * S, abs=1e-9)
    assert f["abs_ax"] < 1e-6 and f["abs_ay"] < 1e-6 and f["abs_jerk_x"] < 1e-6
    assert f["front_risk"] == pytest.approx(S * math.exp(-g_front / v), rel=1e-9)
    assert f["rear_risk"] == pytest.approx(S * math.exp(-g_rear / v), rel=1e-9)
    assert f["collision"] == 0 and f["interaction"] == 0
    per = step_features(r, sc, road, cfg)
    assert per.shape == (1, S + 1, 8) and np.all(per[0, 0] == 0)
    assert final_displacement_error(r, sc)[0] < 1e-9
    assert average_displacement_error(r, sc)[0] < 1e-9


def test_no_risk_below_1_mps_and_no_neighbours():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 0.5), [(110.0, -2 * W, 0.5)])
    r = rollout(sc, human_candidate(sc), road)
    f = dict(zip(FEATURE_NAMES, compute_features(r, sc, road)[0]))
    assert f["front_risk"] == 0 and f["rear_risk"] == 0
    sc0 = constant_velocity_scene((100.0, -2 * W, 20.0))
    c = sample_candidates(sc0, road)
    F = compute_features(rollout(sc0, c, road), sc0, road)
    assert F.shape == (33, 8) and np.isfinite(F).all()
    assert np.all(F[:, 4:] == 0)
    # faster candidates have the larger speed feature, lane changes the larger |a_y|
    keep = c.lateral == 0
    assert np.all(np.diff(F[keep, 0]) > 0)
    assert F[c.lateral != 0, 2].min() > F[keep, 2].max()


def test_collision_feature_and_truncated_sums():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 15.0), [(140.0, -2 * W, 0.0)])
    r = rollout(sc, pick(sample_candidates(sc, road), 0, 15.0), road)
    f = dict(zip(FEATURE_NAMES, compute_features(r, sc, road)[0]))
    k = int(r.stop_step[0])
    assert f["collision"] == 1.0 and k < 50
    assert f["speed"] == pytest.approx(np.abs(np.diff(r.x[0, :k + 1])).sum() / 0.1)
    assert f["speed"] < 15.0 * 50
    # FDE measured at the stop step against the log at that step
    assert final_displacement_error(r, sc)[0] == pytest.approx(
        math.hypot(r.x[0, k] - sc.ego_x[k], r.y[0, k] - sc.ego_y[k]))


def test_interaction_is_the_platoon_braking():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 10.0), [(85.0, -3 * W, 12.0),
                                                         (70.0, -3 * W, 12.0)])
    cand = pick(sample_candidates(sc, road), -1, 10.0)
    r = rollout(sc, cand, road)
    f = compute_features(r, sc, road, names=("interaction", "speed"))
    assert f.shape == (1, 2)
    expect = np.maximum(-r.neighbour_accel[0], 0).sum()
    assert f[0, 0] == pytest.approx(expect) and expect > 1.0
    rl = rollout(sc, cand, road, EnvironmentConfig(neighbour_mode="log"))
    assert compute_features(rl, sc, road, names=("interaction",))[0, 0] == 0
    # the lane change ends about one lane width from the lane-keeping log
    assert 2.5 < final_displacement_error(r, sc)[0] < 4.5
    with pytest.raises(KeyError):
        compute_features(r, sc, road, names=("nope",))
