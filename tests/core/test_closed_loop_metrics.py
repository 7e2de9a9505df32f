"""Closed-loop metrics against hand-computed values."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core import closed_loop_metrics as clm


def _trace(T=100, v=20.0, dy=0.0, dv=0.0, **kw):
    t = np.arange(T + 1) * 0.1
    hx = v * t
    sx = (v + dv) * t
    z = np.zeros(T + 1)
    lane = np.full(T + 1, 2)
    base = dict(sim_x=sx, sim_y=z + dy, sim_vx=z + v + dv, sim_ax=z.copy(), sim_lane=lane,
                human_x=hx, human_y=z, human_vx=z + v, human_ax=z.copy(), human_lane=lane.copy())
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
