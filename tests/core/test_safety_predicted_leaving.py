"""The safety layer does not trust a neighbour's predicted move away from the ego to make room
(seen in closed loop on commonroad:USA_US101-22_1_T-1:665 in the causal world: at every re-plan
the IDM+MOBIL prediction had the truck-sized car alongside in the next lane change lanes
further away, so the ego's lane change into its lane looked collision-free; the car kept its
lane and the ego, moving over for 2.5 s, swiped it). The neighbour is also checked held at its
lateral position now, x as predicted."""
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


def _leaving_scene(move_s: float = 3.0):
    """The ego at 14.4 m/s in lane 1 (y = 0); a car 3 m ahead in lane 2 (y = -W) at 14.0 m/s,
    predicted to move one more lane to the right over ``move_s`` from step 0 (as MOBIL
    predicts a lane change: at once, nothing observed)."""
    sc = constant_velocity_scene((100.0, 0.0, 14.4), [(103.0, -W, 14.0)], steps=50)
    t = np.arange(sc.steps + 1) * sc.dt_s
    ny = sc.neighbour_y.copy()
    ny[0] = -W - W * np.minimum(t / move_s, 1.0)
    nvy = np.where(t < move_s, -W / move_s, 0.0)[None]
    return replace(sc, neighbour_y=ny, neighbour_vy=nvy)


def _assessed(scene, road):
    c = sample_candidates(scene, road, SamplingConfig.driving())
    ro = rollout(scene, c, road, EnvironmentConfig.driving(neighbour_mode="reactive"),
                 neighbours=False)
    return c, ro, assess(ro, road, SafetyConfig(), scene)


def test_a_lane_change_into_the_room_a_predicted_lane_change_leaves_is_at_fault():
    """Changing right at about the car's speed: in the prediction the car has left before the
    ego arrives (no contact, no headway deficit: the old check allowed these candidates);
    held in its lane the car is beside the ego as it moves over: at fault, not allowed.
    Keeping the lane stays allowed (nothing moves towards the car)."""
    road = lanes(3)
    c, ro, sa = _assessed(_leaving_scene(), road)
    right = np.flatnonzero((c.lateral == -1) & (np.abs(c.target_vx - 14.2) <= 1.0))
    keep = np.flatnonzero((c.lateral == 0) & (np.abs(c.target_vx - 14.2) <= 1.0))
    assert right.size and keep.size
    assert not ro.collided[right].any() and (sa.deficit_m[right] <= 0).all()
    assert sa.at_fault[right].all() and not sa.allowed[right].any()
    assert not sa.at_fault[keep].any() and sa.allowed[keep].all()


def test_a_car_held_far_ahead_does_not_block_the_lane_change():
    """The same car 30 m further ahead: held in its lane too it is never beside the ego, so
    the lane change is not at fault (the held position counts step by step, with the car's
    predicted x, not as a closed lane)."""
    road = lanes(3)
    sc = _leaving_scene()
    sc = replace(sc, neighbour_x=sc.neighbour_x + 30.0)
    c, _ro, sa = _assessed(sc, road)
    right = np.flatnonzero((c.lateral == -1) & (np.abs(c.target_vx - 14.2) <= 1.0))
    assert right.size and not sa.at_fault[right].any()


def test_the_planner_keeps_out_of_the_car_that_keeps_its_lane():
    """The planning cycle on the scene as predicted (the car leaving), executed among the car
    as it drives (it keeps its lane, log replay): the chosen plan touches nothing."""
    road = lanes(3)
    sc = _leaving_scene()
    p = plan(sc, None, road, weights(), SamplingConfig.driving(), EnvironmentConfig.driving(),
             DrivingConfig(prediction=Prediction.ORACLE), np.random.default_rng(0),
             v_start_mps=14.4, desired_speed_mps=14.4)
    stays = constant_velocity_scene((100.0, 0.0, 14.4), [(103.0, -W, 14.0)], steps=50)
    ref = reference_candidates(Reference(p.x_m, p.y_m), sc.dt_s)
    ro = rollout(stays, ref, road, EnvironmentConfig.driving(neighbour_mode="log"),
                 neighbours=False)
    assert not ro.collided[0]
