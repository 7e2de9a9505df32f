"""When no candidate can yield, the closed loop's own at-fault rule decides (seen in closed
loop, ``--source all``, ``--start pass``, seed 0, every learned driver: 10 of the 10 fallbacks of
i-80:1, 79 and 87 were a vehicle in the next lane, behind the ego or beside it, predicted to
drift into its side; every candidate, the stop profiles too, overlapped it as predicted, and
the cut-in rule (only a follower in the ego's lane is trusted to yield) made each of them at
fault, so the fallback braked at 8 m/s^2 in the lane, where it was hit all the same)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from drivirl_nodes.core.closed_loop import Reference, reference_candidates
from drivirl_nodes.core.closed_loop_fault import ContactState, attribute
from drivirl_nodes.core.driving_candidates import DrivingCandidatesConfig, fallback_candidate
from drivirl_nodes.core.environment import EnvironmentConfig, constant_velocity_scene, rollout
from drivirl_nodes.core.planner import DrivingConfig, plan
from drivirl_nodes.core.prediction import Prediction
from drivirl_nodes.core.safety import FALLBACK_TIER, SafetyConfig, select
from drivirl_nodes.core.sampler import SamplingConfig
from tests.core.straight_roads import W
from tests.core.test_closed_loop import lanes
from tests.core.test_driving import weights

EGO_V = 3.7


def _drifting_in_from_behind():
    """The ego (4.4 m x 1.95 m) at 3.7 m/s on its lane's centre (the right lane); a 6.3 m x
    2.44 m vehicle 9.6 m behind in the left lane at 9.5 m/s, 1.96 m to the left (its box
    already 0.24 m over the ego's side), drifting right at 0.88 m/s for 2 s (i-80:1's bus
    3355 at 46 s)."""
    sc = constant_velocity_scene((100.0, -W, EGO_V), [(90.4, -W + 1.96, 9.5)], steps=50,
                                 ego_size=(4.4, 1.95))
    t = np.arange(sc.steps + 1) * sc.dt_s
    ny = sc.neighbour_y.copy()
    ny[0] = -W + 1.96 - 0.88 * np.minimum(t, 2.0)
    return replace(sc, neighbour_y=ny, neighbour_vy=np.where(t < 2.0, -0.88, 0.0)[None],
                   neighbour_length=np.array([6.3]), neighbour_width=np.array([2.44]))


def _plan(sc, road, unavoidable_by_judge=True):
    return plan(sc, None, road, weights(), SamplingConfig.driving(),
                EnvironmentConfig.driving(),
                DrivingConfig(prediction=Prediction.ORACLE,
                              safety=SafetyConfig(unavoidable_by_judge=unavoidable_by_judge)),
                np.random.default_rng(0), v_start_mps=EGO_V, desired_speed_mps=EGO_V)


def _executed(sc, road, x, y):
    """The reference executed among the vehicle as it drives (not reacting)."""
    ref = reference_candidates(Reference(x, y), sc.dt_s)
    return rollout(sc, ref, road, EnvironmentConfig.driving(neighbour_mode="log"),
                   neighbours=False)


def _judged(sc, road, ro) -> bool:
    """The closed loop's verdict on the rollout's contact (ego and vehicle at it, 1 s before)."""
    k = int(ro.stop_step[0])
    kb = max(0, k - 10)
    state = ContactState(
        ego_x_m=float(ro.x[0, k]), ego_y_m=float(ro.y[0, k]),
        ego_heading_rad=float(ro.heading[0, k]), ego_speed_mps=float(ro.vx[0, k]),
        ego_x_before_m=float(ro.x[0, kb]), ego_y_before_m=float(ro.y[0, kb]),
        partner_x_m=float(sc.neighbour_x[0, k]), partner_y_m=float(sc.neighbour_y[0, k]),
        partner_x_before_m=float(sc.neighbour_x[0, kb]),
        partner_y_before_m=float(sc.neighbour_y[0, kb]), partner_age_s=10.0,
        ego_length_m=4.4, ego_width_m=1.95)
    return attribute(state, road).at_fault


def test_a_vehicle_drifting_in_from_behind_does_not_make_the_ego_fall_back():
    """Every candidate overlaps the vehicle as predicted, so every one is at fault by the
    cut-in rule: before, the fallback braked hard (and was hit all the same, braking does not
    get out of the way of a vehicle from behind). Now the candidates whose contact the closed
    loop's rule does not blame on the ego are allowed (tier 2), the reward chooses among them,
    and the contact that follows is judged not the ego's fault."""
    road = lanes(2)
    sc = _drifting_in_from_behind()
    old = _plan(sc, road, unavoidable_by_judge=False)
    assert old.tier == FALLBACK_TIER and old.chosen == len(old.candidates)
    fb = fallback_candidate(sc, road, old.candidates.t, DrivingCandidatesConfig())
    hit_braking = _executed(sc, road, fb.x[0], fb.y[0])
    assert hit_braking.collided[0] and not _judged(sc, road, hit_braking)
    p = _plan(sc, road)
    assert p.tier == 2 and p.chosen < len(p.candidates) and p.allowed[p.chosen]
    assert p.allowed.sum() >= 5 and (p.candidates.lateral[p.allowed] >= 0).all()
    ro = _executed(sc, road, p.x_m, p.y_m)
    assert not ro.collided[0] or not _judged(sc, road, ro)
    assert ro.x[0, -1] > hit_braking.x[0, -1] + 1.0          # it kept going


def test_a_contact_the_judge_blames_still_falls_back():
    """The tier stops at the judge: candidates it blames (here all) leave only the fallback,
    and an unsafe merge or off-road corner is never re-admitted."""
    z = np.zeros(4, bool)
    every = np.ones(4, bool)
    cfg = SafetyConfig()
    sa = select(every, z, np.zeros(4), cfg, z, every, every)
    assert sa.tier == FALLBACK_TIER and not sa.allowed.any()
    merge = np.array([True, False, False, False])
    off = np.array([False, True, False, False])
    blamed = np.array([False, False, True, False])
    sa = select(every, off, np.array([0.0, 0.0, 0.0, 2.0]), cfg, merge, every, blamed)
    assert sa.tier == 2 and np.array_equal(sa.allowed, [False, False, False, True])
    assert select(every, off, np.zeros(4), replace(cfg, unavoidable_by_judge=False), merge,
                  every, blamed).tier == FALLBACK_TIER
