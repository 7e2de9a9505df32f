"""Closed-loop metrics against hand-computed values."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core import closed_loop_metrics as clm
from drivirl_nodes.core.closed_loop_fault import Contact, ContactKind
from drivirl_nodes.core.road import road_from_dict


def _trace(T=100, v=20.0, dy=0.0, dv=0.0, **kw):
    t = np.arange(T + 1) * 0.1
    hx = v * t
    sx = (v + dv) * t
    z = np.zeros(T + 1)
    lane = np.full(T + 1, 2)
    base = {"sim_x": sx, "sim_y": z + dy, "sim_vx": z + v + dv, "sim_ax": z.copy(),
            "sim_lane": lane, "human_x": hx, "human_y": z, "human_vx": z + v,
            "human_ax": z.copy(), "human_lane": lane.copy()}
    base.update(kw)
    return clm.ClosedLoopTrace(**base)


def test_identical_paths_score_zero_error():
    m = clm.compute(_trace())
    assert m["ade_m"] == 0.0 and m["fde_m"] == 0.0
    assert m["segment_ade_m"] == 0.0 and m["segment_fde_m"] == 0.0
    assert m["progress_ratio"] == pytest.approx(1.0)
    assert m["collision"] == 0.0 and m["offroad"] == 0.0
    assert m["time_to_first_event_s"] == pytest.approx(10.0)
    assert m["speed_wasserstein_mps"] == 0.0
    assert m["lane_change_error"] == 0.0


def test_lateral_offset_and_speed_difference_by_hand():
    m = clm.compute(_trace(dy=1.5))
    assert m["ade_m"] == pytest.approx(1.5) and m["fde_m"] == pytest.approx(1.5)
    m = clm.compute(_trace(dv=1.0))          # 1 m/s faster: error grows 0.1 m per step
    assert m["fde_m"] == pytest.approx(10.0)
    assert m["ade_m"] == pytest.approx(np.mean(np.arange(1, 101) * 0.1))
    # two 5 s segments: ends at 5 s and 10 s -> (5 + 10) / 2
    assert m["segment_fde_m"] == pytest.approx(7.5)
    assert m["progress_ratio"] == pytest.approx(21.0 / 20.0)
    assert m["speed_wasserstein_mps"] == pytest.approx(1.0)


def test_events_headway_ttc_and_lane_changes():
    T = 50
    gap = np.full(T + 1, np.inf)
    gap[10:20] = 10.0
    gap[15] = 4.0
    closing = np.full(T + 1, np.nan)
    closing[15] = 2.0
    sim_lane = np.full(T + 1, 2)
    sim_lane[20:] = 3
    sim_lane[30:] = 2
    brake = np.zeros(T + 1)
    brake[5:15] = 1.0                         # 1 m/s^2 for 1 s
    m = clm.compute(_trace(T=T, collision_step=25, offroad_step=40, gap_front_m=gap,
                           closing_speed_mps=closing, sim_lane=sim_lane,
                           neighbour_brake_mps2=brake))
    assert m["collision"] == 1.0 and m["offroad"] == 1.0
    assert m["time_to_first_event_s"] == pytest.approx(2.5)
    assert m["min_time_headway_s"] == pytest.approx(4.0 / 20.0)
    assert m["min_time_to_collision_s"] == pytest.approx(2.0)
    assert m["lane_changes"] == 2.0 and m["lane_change_error"] == 2.0
    assert m["neighbour_brake_mps2s"] == pytest.approx(1.0)


def test_jerk_and_unknown_names():
    T = 20
    ax = np.zeros(T + 1)
    ax[10:] = 1.0                             # one step of 1 m/s^2 -> jerk 10 m/s^3 once
    m = clm.compute(_trace(T=T, sim_ax=ax), ("jerk_rms_mps3",))
    assert m["jerk_rms_mps3"] == pytest.approx(np.sqrt(100.0 / T))
    with pytest.raises(KeyError, match="unknown closed-loop metric"):
        clm.compute(_trace(), ("nope",))
    with pytest.raises(ValueError, match="human_x"):
        clm.ClosedLoopTrace(sim_x=np.zeros(5), sim_y=np.zeros(5), sim_vx=np.zeros(5),
                            sim_ax=np.zeros(5), sim_lane=np.zeros(5), human_x=np.zeros(4),
                            human_y=np.zeros(5), human_vx=np.zeros(5), human_ax=np.zeros(5),
                            human_lane=np.zeros(5))


# ---- nuPlan-style metrics on hand-built traces -------------------------------------------------
def _road2():
    return road_from_dict({"name": "two", "length_m": 1000.0, "lanes": [
        {"id": 1, "y_centre_m": 0.0, "width_m": 3.6, "x_start_m": 0.0, "x_end_m": 1000.0},
        {"id": 2, "y_centre_m": -3.6, "width_m": 3.6, "x_start_m": 0.0, "x_end_m": 1000.0}]})


def test_whole_pass_ade_holds_a_crashed_ego_where_it_stopped():
    """50 steps driven exactly on the human's line at 20 m/s, then a run-ending collision; the
    human's pass goes on for 50 more steps: the ego stays at x = 10 m, the human reaches 20 m."""
    t = np.arange(101) * 0.1
    human_x = 20.0 * t
    tr = _trace(T=50, collision_step=50, pass_human_x=human_x, pass_human_y=np.zeros(101))
    m = clm.compute(tr)
    assert m["ade_driven_m"] == 0.0
    gap = 20.0 * np.arange(1, 51) * 0.1                 # 2, 4, ... 100 m behind the human
    assert m["ade_m"] == pytest.approx(gap.sum() / 100)
    assert m["fde_m"] == pytest.approx(100.0)
    assert m["progress_ratio"] == pytest.approx(0.5) and m["ego_progress"] == pytest.approx(0.5)
    assert m["at_fault_collision"] == 1.0 and m["driving_score"] == 0.0
    with pytest.raises(ValueError, match="pass_human"):
        _trace(T=50, pass_human_x=human_x[:20], pass_human_y=np.zeros(20))


def test_contacts_count_by_fault():
    cs = (Contact(10, 5, ContactKind.REAR), Contact(30, 6, ContactKind.ENTERED))
    m = clm.compute(_trace(contacts=cs))
    assert m["collision"] == 1.0 and m["at_fault_collision"] == 0.0
    assert m["contacts_not_at_fault"] == 2.0
    m = clm.compute(_trace(contacts=cs + (Contact(40, 7, ContactKind.FRONT),), collision_step=40))
    assert m["at_fault_collision"] == 1.0 and m["contacts_not_at_fault"] == 2.0


def test_drivable_area_is_judged_on_the_footprint_corners():
    """Two 3.6 m lanes span y in [-5.4, 1.8]. A 4.5 x 1.8 m ego with its centre at y = 1.4
    (inside the road) has its left corners 0.5 m outside: a violation the centre misses."""
    road = _road2()
    T = 20
    inside = _trace(T=T, road=road)
    assert clm.compute(inside)["drivable_area_violation_m"] == 0.0
    edge = _trace(T=T, road=road, dy=1.4)
    m = clm.compute(edge)
    assert m["drivable_area_violation_m"] == pytest.approx(0.5)
    assert m["drivable_area_compliance"] == 0.0 and m["offroad"] == 0.0
    assert m["driving_score"] == 0.0                    # a multiplier
    # 0.2 m out is within the 0.3 m tolerance
    assert clm.compute(_trace(T=T, road=road, dy=1.1))["drivable_area_compliance"] == 1.0
    # heading matters: turned by 0.3 rad at y = 0.8, the front left corner reaches
    # 0.8 + 2.25 sin 0.3 + 0.9 cos 0.3 = 2.325 -> 0.525 m out
    turned = _trace(T=T, road=road, dy=0.8, sim_heading=np.full(T + 1, 0.3))
    expect = 0.8 + 2.25 * np.sin(0.3) + 0.9 * np.cos(0.3) - 1.8
    assert clm.compute(turned)["drivable_area_violation_m"] == pytest.approx(expect)
    assert clm.compute(_trace(T=T))["drivable_area_compliance"] == 1.0   # no road: not judged


def test_driving_direction_and_making_progress():
    T = 50
    x = np.zeros(T + 1)
    x[20:30] = -np.arange(1, 11) * 0.3                   # 3 m backward within 1 s
    x[30:] = -3.0
    m = clm.compute(_trace(T=T, sim_x=x))
    assert m["max_backward_m"] == pytest.approx(3.0)
    assert m["driving_direction_compliance"] == 0.5
    assert m["making_progress"] == 0.0 and m["ego_progress"] == 0.0     # went backwards
    x7 = np.concatenate([np.zeros(20), -np.arange(1, 11) * 0.7, np.full(T - 29, -7.0)])
    assert clm.compute(_trace(T=T, sim_x=x7))["driving_direction_compliance"] == 0.0
    slow = clm.compute(_trace(T=T, dv=-16.0))            # 4 m/s where the human drives 20
    assert slow["progress_ratio"] == pytest.approx(0.2)
    assert slow["making_progress"] == 1.0 and slow["driving_direction_compliance"] == 1.0
    assert clm.compute(_trace(T=T, dv=-17.0))["making_progress"] == 0.0


def test_ttc_within_bound_ignores_overlap_and_a_standing_ego():
    T = 30
    gap = np.full(T + 1, np.inf)
    closing = np.full(T + 1, np.nan)
    gap[10], closing[10] = 1.8, 2.0                       # 0.9 s < 0.95 s
    gap[20], closing[20] = 0.0, 5.0                       # overlapping along x: not a TTC
    m = clm.compute(_trace(T=T, gap_front_m=gap, closing_speed_mps=closing))
    assert m["min_time_to_collision_s"] == pytest.approx(0.9)
    assert m["ttc_within_bound"] == 0.0
    gap[10] = 2.0                                         # 1.0 s
    m = clm.compute(_trace(T=T, gap_front_m=gap, closing_speed_mps=closing))
    assert m["min_time_to_collision_s"] == pytest.approx(1.0) and m["ttc_within_bound"] == 1.0
    gap[10] = 1.0
    standing = _trace(T=T, gap_front_m=gap, closing_speed_mps=closing,
                      sim_speed=np.zeros(T + 1))
    assert clm.compute(standing)["min_time_to_collision_s"] == np.inf


def test_comfort_thresholds_and_the_composite_score():
    T = 100
    t = np.arange(T + 1) * 0.1
    comfy = clm.compute(_trace(T=T))
    assert comfy["comfortable"] == 1.0 and comfy["driving_score"] == pytest.approx(1.0)
    assert comfy["max_abs_lon_jerk_mps3"] == pytest.approx(0.0, abs=1e-9)
    # 3 m/s^2 of constant acceleration exceeds the 2.40 m/s^2 bound; 2 m/s^2 does not
    for a, ok in ((3.0, 0.0), (2.0, 1.0)):
        v = 10.0 + a * t
        m = clm.compute(_trace(T=T, sim_speed=v, sim_x=10 * t + a * t ** 2 / 2))
        assert m["max_lon_accel_mps2"] == pytest.approx(a, abs=1e-6)
        assert m["comfortable"] == ok
    # braking at 5 m/s^2 is beyond -4.05
    assert clm.compute(_trace(T=T, sim_speed=np.maximum(20.0 - 5.0 * t, 0.0)))[
        "min_lon_accel_mps2"] < -4.05
    # turning at 1.2 rad/s: the yaw rate bound (0.95) and 20 m/s x 1.2 = 24 m/s^2 laterally
    m = clm.compute(_trace(T=T, sim_heading=1.2 * t))
    assert m["max_abs_yaw_rate_radps"] == pytest.approx(1.2, abs=1e-6)
    assert m["max_abs_lat_accel_mps2"] == pytest.approx(24.0, abs=1e-4)
    assert m["comfortable"] == 0.0
    # (5 progress + 5 TTC + 2 comfort) / 12 with comfort failed
    assert m["driving_score"] == pytest.approx(10 / 12)
    # ... and Waymax's curvature bound: 1.2 rad/s at 20 m/s is 0.06 1/m, feasible
    assert m["kinematic_infeasible"] == 0.0
    tight = clm.compute(_trace(T=T, sim_heading=1.2 * t, sim_speed=np.full(T + 1, 2.0)))
    assert tight["kinematic_infeasible"] == 1.0           # 0.6 1/m > 0.3
    jump = np.full(T + 1, 10.0)
    jump[50:] = 12.0                                      # 2 m/s in one step: 20 m/s^2
    assert clm.compute(_trace(T=T, sim_speed=jump))["kinematic_infeasible"] == 1.0
