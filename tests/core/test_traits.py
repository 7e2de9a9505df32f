"""A driver's traits from its own past, by hand: the headway of a hand-built following past,
shrinkage to the population, and causality (what happens from the scene start on is not read)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, ClosedLoopSim
from drivirl_nodes.core.features import scene_context
from drivirl_nodes.core.scenes import scene_at
from drivirl_nodes.core.traits import (
    POPULATION_HEADWAY_S,
    PRIOR_WEIGHT_S,
    PastTraits,
    scene_past,
    shrunk,
)
from tests.core.test_closed_loop import DT, lanes, tracks_of

V = 10.0          # m/s, everybody


def _following(gap_before_m: float, gap_after_m: float, t_switch_s: float, frames: int,
               leader_lane_y: float = 0.0) -> tuple:
    """An ego at V; a leader V ahead by ``gap_before_m`` (centre to centre) until
    ``t_switch_s``, then by ``gap_after_m`` (it jumps: only the headway before matters)."""
    t = np.arange(frames) * DT
    ego = 100.0 + V * t
    leader = ego + np.where(t < t_switch_s, gap_before_m, gap_after_m)
    return tracks_of({1: (ego, 0.0), 2: (leader, leader_lane_y)}, frames), ego


def test_headway_of_a_hand_built_following_past():
    # 40 s of following at 12 m / 10 m/s = 1.2 s THW, then the scene starts at 40 s
    tracks, _ = _following(12.0, 60.0, 40.0, 500)
    sc = scene_at(tracks, 1, 400)
    past = scene_past(sc)
    assert past.headway_s == pytest.approx(1.2, abs=0.02)
    assert past.following_s == pytest.approx(40.0, abs=1.0)      # the whole past followed
    assert math.isnan(past.free_speed_mps) and past.free_s == 0.0
    # shrunk to the population by PRIOR_WEIGHT_S of pseudo-following
    want = (40.0 * 1.2 + PRIOR_WEIGHT_S * POPULATION_HEADWAY_S) / (40.0 + PRIOR_WEIGHT_S)
    assert past.preferred_headway_s() == pytest.approx(want, abs=0.02)
    # the feature context of the scene carries it
    assert scene_context(sc, lanes(2)).headway_s == pytest.approx(want, abs=0.02)


def test_only_the_past_before_the_scene_start_is_read():
    # the leader closes up to 0.6 s THW at 40 s, the scene starts at 40 s: not seen
    a, _ = _following(25.0, 6.0, 40.0, 500)
    b, _ = _following(25.0, 25.0, 40.0, 500)
    pa, pb = scene_past(scene_at(a, 1, 400)), scene_past(scene_at(b, 1, 400))
    assert pa == pb
    assert pa.headway_s == pytest.approx(2.5, abs=0.02)


def test_no_past_or_no_leader_gives_the_population_value():
    tracks, _ = _following(12.0, 12.0, 100.0, 300)
    first = scene_past(scene_at(tracks, 1, 0))          # the pass starts here: no past
    assert first == PastTraits() and first.preferred_headway_s() == POPULATION_HEADWAY_S
    # a vehicle in the next lane is not a leader: the ego drove free
    other, _ = _following(12.0, 12.0, 100.0, 500, leader_lane_y=-3.6576)
    free = scene_past(scene_at(other, 1, 400))
    assert math.isnan(free.headway_s) and free.following_s == 0.0
    assert free.free_speed_mps == pytest.approx(V, abs=0.01) and free.free_s > 30.0
    assert free.preferred_headway_s() == POPULATION_HEADWAY_S


def test_shrinkage_weights():
    assert shrunk(1.0, 10.0, 2.0, 10.0) == pytest.approx(1.5)
    assert shrunk(1.0, 90.0, 2.0, 10.0) == pytest.approx(1.1)
    assert shrunk(math.nan, 5.0, 2.0, 10.0) == 2.0


def test_a_closed_loop_run_starts_with_the_humans_own_past_else_the_road():
    tracks, _ = _following(12.0, 12.0, 100.0, 600)
    cfg = ClosedLoopConfig(max_duration_s=5.0)
    later = ClosedLoopSim(tracks, lanes(2), 1, cfg, frame0=400)     # 40 s of the human before
    want = (40.0 * 1.2 + PRIOR_WEIGHT_S * POPULATION_HEADWAY_S) / (40.0 + PRIOR_WEIGHT_S)
    assert later.traits.headway_s == pytest.approx(want, abs=0.02)
    assert later.traits.desired_speed_mps == pytest.approx(V, abs=0.01)
    assert later.period_start().headway_s == later.traits.headway_s
    assert later.view().desired_speed_mps == later.traits.desired_speed_mps
    first = ClosedLoopSim(tracks, lanes(2), 1, cfg)                  # the pass starts here
    assert first.traits.headway_s == POPULATION_HEADWAY_S
    assert first.traits.desired_speed_mps == pytest.approx(V, abs=0.01)   # its speed then
    # a standing start: the road's flow around it (a vehicle passing at 12 m/s next lane)
    t = np.arange(300) * DT
    standing = tracks_of({1: (np.full(300, 100.0), 0.0), 2: (60.0 + 12.0 * t, -3.6576)}, 300)
    stood = ClosedLoopSim(standing, lanes(2), 1, cfg)
    assert stood.traits.desired_speed_mps == pytest.approx(12.0, abs=0.01)
