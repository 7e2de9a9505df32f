"""The safety layer does not trust a vehicle cutting in to brake for the ego (seen in closed
loop on i-80:13 of a 10 Hz rendition of the shared I-80 pass: a car in the next lane, just
ahead and slower, drifting in at 1 m/s; the planner's reacting rollout had it yield behind
the ego, the replayed car did not, and the ego ran into it). Only a vehicle that already
followed the ego in its lane is trusted to brake for it."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from drivirl_nodes.core.closed_loop import Reference, reference_candidates
from drivirl_nodes.core.environment import EnvironmentConfig, constant_velocity_scene, rollout
from drivirl_nodes.core.planner import DrivingConfig, plan
from drivirl_nodes.core.prediction import Prediction
from drivirl_nodes.core.safety import SafetyConfig, assess
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from tests.core.straight_roads import W
from tests.core.test_closed_loop import lanes
from tests.core.test_driving import weights

EGO_Y = -W - 0.3          # 0.3 m right of its lane's centre, inside the keep margin


def _cut_in_scene():
    """The ego at 8.4 m/s in the right lane; a car 2 m ahead in the left lane (0.3 m right
    of its centre) at 7.1 m/s, drifting right at 0.95 m/s for 3 s: its box ends 1.9 m inside
    the ego's lane."""
    sc = constant_velocity_scene((100.0, EGO_Y, 8.4), [(102.0, -0.3, 7.1)], steps=50)
    t = np.arange(sc.steps + 1) * sc.dt_s
    ny = sc.neighbour_y.copy()
    ny[0] = -0.3 - 0.95 * np.minimum(t, 3.0)
    nvy = np.where(t < 3.0, -0.95, 0.0)[None]
    return replace(sc, neighbour_y=ny, neighbour_vy=nvy)


def _assessed(scene, road):
    c = sample_candidates(scene, road, SamplingConfig.driving())
    ro = rollout(scene, c, road, EnvironmentConfig.driving(neighbour_mode="reactive"),
                 neighbours=False)
    return c, ro, assess(ro, road, SafetyConfig(), scene)


def test_a_car_cutting_in_alongside_is_not_trusted_to_yield():
    """Keeping the lane at speed puts the ego beside the car as it arrives. The reacting
    rollout has the car brake behind the ego and stop drifting, so nothing touches there:
    the old check allowed these candidates. As predicted (not reacting) it drives into the
    ego's side, and they are at fault now."""
    road = lanes(2)
    c, ro, sa = _assessed(_cut_in_scene(), road)
    keep = np.flatnonzero((c.lateral == 0) & (c.target_vx >= 8.0))
    assert keep.size and not ro.collided[keep].any()
    assert sa.at_fault[keep].all() and not sa.allowed[keep].any()


def test_the_planner_lets_the_car_in():
    """The whole planning cycle (the drift as its prediction) chooses a candidate that,
    executed among the car as it drives (not reacting), touches nothing. Overtaking it by a
    lane change into the lane it leaves is touched from behind in the rollout (an excused
    contact, it cut in): a candidate that touches nothing is preferred to an excused one."""
    road = lanes(2)
    sc = _cut_in_scene()
    p = plan(sc, None, road, weights(), SamplingConfig.driving(), EnvironmentConfig.driving(),
             DrivingConfig(prediction=Prediction.ORACLE), np.random.default_rng(0),
             v_start_mps=8.4, desired_speed_mps=8.4)
    assert p.tier < 2
    ref = reference_candidates(Reference(p.x_m, p.y_m), sc.dt_s)
    ro = rollout(sc, ref, road, EnvironmentConfig.driving(neighbour_mode="log"),
                 neighbours=False)
    assert not ro.collided[0]


def test_a_follower_in_the_ego_lane_is_still_trusted_to_brake():
    """A car 9 m behind the ego in its lane at 9 m/s: braking would be hit by it as
    predicted (not reacting), but a follower brakes for its leader: braking is not at fault."""
    road = lanes(2)
    sc = constant_velocity_scene((100.0, -W, 8.4), [(91.0, -W, 9.0)], steps=50)
    c, ro, sa = _assessed(sc, road)
    slow = np.flatnonzero((c.lateral == 0) & (c.target_vx <= 4.0))
    assert slow.size and not sa.at_fault[slow].any()
