"""The driving planner by hand: a braking leader, free road, drive-off, the fallback, and
honest prediction (the planner never reads a neighbour's logged future)."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from drivirl_nodes.core.closed_loop import (
    ClosedLoopConfig,
    PlanningView,
    Reference,
    reference_candidates,
    simulate,
)
from drivirl_nodes.core.closed_loop_drivers import (
    PREFERRED_HEADWAY_KEY,
    IdmMobilDriver,
    RewardDriver,
)
from drivirl_nodes.core.environment import (
    EnvironmentConfig,
    WorldStart,
    constant_velocity_scene,
    rollout,
)
from drivirl_nodes.core.features import DRIVING_FEATURE_NAMES, FEATURE_NAMES
from drivirl_nodes.core.planner import DrivingConfig, plan
from drivirl_nodes.core.prediction import Prediction
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.core.safety import FALLBACK_TIER, SafetyConfig, assess
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from tests.core.straight_roads import W
from tests.core.test_closed_loop import DT, lanes, tracks_of

# Scales of the order of the fitted ones on I-80 (sum over 50 steps); the signs the fits learn
# on the extended set: the speed shortfall and comfort terms negative, speed itself slightly
# negative (past the desired speed nothing pays for more; tests/core/test_fitted_driving.py
# checks the same behaviour with weights fitted on real training windows).
SCALES = {"speed": 1000.0, "abs_ax": 100.0, "abs_ay": 30.0, "abs_jerk_x": 1000.0,
          "front_risk": 30.0, "rear_risk": 30.0, "collision": 1.0, "interaction": 30.0,
          "speed_shortfall": 250.0, "speed_shortfall_end": 10.0, "flow_speed_deviation": 250.0,
          "headway_shortfall": 30.0}
BASE = {"speed": -1.0, "abs_ax": -2.0, "abs_ay": -2.0, "abs_jerk_x": -1.0, "front_risk": -1.0,
        "rear_risk": -0.5, "collision": -10.0, "interaction": -1.0,
        "speed_shortfall": -20.0, "speed_shortfall_end": -3.0, "flow_speed_deviation": 0.0,
        "headway_shortfall": -2.0}


def weights(names=DRIVING_FEATURE_NAMES, **w) -> RewardWeights:
    b = dict(BASE, **w)
    return RewardWeights("hand", tuple(names), np.array([b[n] for n in names]),
                         np.array([SCALES[n] for n in names]))


@dataclass(frozen=True)
class WithDesired:
    """A reward driver whose run began with the desired speed ``v_mps``."""

    inner: RewardDriver
    v_mps: float
    name: str = "with_desired"

    def reference(self, view: PlanningView, rng):
        return self.inner.reference(replace(view, desired_speed_mps=self.v_mps), rng)


def _speed_profile(v0: float, frames: int, brake_at_s: float | None = None,
                   decel: float = 0.0, x0: float = 0.0) -> np.ndarray:
    t = np.arange(frames) * DT
    v = np.full(frames, v0)
    if brake_at_s is not None:
        v = np.maximum(v0 - decel * np.clip(t - brake_at_s, 0.0, None), 0.0)
    return x0 + np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])


def test_leader_braking_at_6_mps2_is_avoided():
    frames = 301
    ego = _speed_profile(20.0, frames, x0=100.0)
    leader = _speed_profile(20.0, frames, brake_at_s=3.0, decel=6.0, x0=135.0)
    tracks = tracks_of({1: (ego, 0.0), 2: (leader, 0.0)}, frames)
    road = lanes(1)
    run = simulate(tracks, road, 1, RewardDriver("learned", weights()),
                   ClosedLoopConfig(max_duration_s=25.0))
    assert run.collision_step == -1 and run.offroad_step == -1
    assert run.speed_mps[-1] < 0.5                     # stopped behind the stopped leader
    gap = leader[run.steps] - run.x_m[-1] - 4.5
    assert 0.5 < gap < 15.0, gap


def test_the_paper_planner_on_the_same_leader_collides():
    """The case above is not easy: the paper's planner (its candidates, no safety layer,
    even with the logged future) hits the leader."""
    frames = 301
    ego = _speed_profile(20.0, frames, x0=100.0)
    leader = _speed_profile(20.0, frames, brake_at_s=3.0, decel=6.0, x0=135.0)
    tracks = tracks_of({1: (ego, 0.0), 2: (leader, 0.0)}, frames)
    driver = RewardDriver("paper", weights(FEATURE_NAMES, speed=7.0), DrivingConfig.paper())
    run = simulate(tracks, lanes(1), 1, driver, ClosedLoopConfig(max_duration_s=25.0))
    assert run.collision_step >= 0


def test_free_road_converges_to_the_desired_speed():
    frames = 601
    tracks = tracks_of({1: (_speed_profile(12.0, frames, x0=50.0), 0.0)}, frames)
    road = lanes(2, 3000.0)
    cfg = ClosedLoopConfig(max_duration_s=40.0)
    run = simulate(tracks, road, 1, WithDesired(RewardDriver("learned", weights()), 20.0), cfg)
    v_end = run.speed_mps[-100:]
    assert np.all(np.abs(v_end - 20.0) < 1.0), v_end.min()
    assert run.speed_mps.max() < 21.5
    # the paper's eight features alone (the same weights) know no set-point: the comfort
    # terms hold the start speed, a stronger speed weight runs away
    for w_speed, ok in ((7.0, lambda v: v < 13.0), (30.0, lambda v: v > 25.0)):
        run8 = simulate(tracks, road, 1, WithDesired(RewardDriver(
            "eight", weights(FEATURE_NAMES, speed=w_speed)), 20.0), cfg)
        assert ok(run8.speed_mps[-1]), (w_speed, run8.speed_mps[-1])


def test_a_stopped_ego_with_a_free_lane_ahead_drives_off():
    frames = 301
    ego = np.full(frames, 100.0)                       # the human stood still
    other = _speed_profile(12.0, frames, x0=60.0)      # traffic flows in the next lane
    tracks = tracks_of({1: (ego, 0.0), 2: (other, -3.6576)}, frames)
    run = simulate(tracks, lanes(2), 1, RewardDriver("learned", weights()),
                   ClosedLoopConfig(max_duration_s=20.0))
    assert run.collision_step == -1
    assert run.x_m[-1] - run.x_m[0] > 60.0
    assert run.speed_mps[-1] > 5.0


def test_fallback_when_every_candidate_is_unsafe():
    road = lanes(1)
    # a stopped vehicle 3 m ahead (bumper gap) of an ego at 20 m/s: every candidate hits it
    sc = constant_velocity_scene((100.0, 0.0, 20.0), [(107.5, 0.0, 0.0)], steps=50)
    rng = np.random.default_rng(0)
    p = plan(sc, None, road, weights(), SamplingConfig.clean(), EnvironmentConfig(),
             DrivingConfig(), rng, v_start_mps=20.0)
    assert p.tier == FALLBACK_TIER and p.chosen == len(p.candidates) and not p.allowed.any()
    v_ref = np.diff(p.x_m) / sc.dt_s
    assert np.isclose(v_ref[0], 20.0 - 8.0 * sc.dt_s / 2, atol=0.05)   # 8 m/s^2 braking
    assert v_ref[-1] == 0.0


def test_the_planner_never_reads_a_neighbours_logged_future():
    """Two worlds equal up to now and different after (the leader brakes hard in one): the
    honest planners plan the same; the oracle does not."""
    road = lanes(2)
    a = constant_velocity_scene((100.0, 0.0, 15.0), [(130.0, 0.0, 15.0), (90.0, -3.6576, 18.0)],
                                steps=50)
    nx = a.neighbour_x.copy()
    t = np.arange(51) * DT
    nx[0, 1:] = 130.0 + np.cumsum(np.maximum(15.0 - 6.0 * t, 0.0))[:-1] * DT
    nvx = np.gradient(nx, DT, axis=1)
    nvx[:, 0] = a.neighbour_vx[:, 0]                   # the same state now
    b = replace(a, neighbour_x=nx, neighbour_vx=nvx)
    for pred in (Prediction.IDM_MOBIL, Prediction.CONSTANT_VELOCITY, Prediction.ORACLE):
        cfg = DrivingConfig(prediction=pred)
        pa, pb = (plan(s, None, road, weights(), SamplingConfig.clean(), EnvironmentConfig(),
                       cfg, np.random.default_rng(0), 15.0) for s in (a, b))
        same = np.array_equal(pa.x_m, pb.x_m) and np.array_equal(pa.probabilities,
                                                                  pb.probabilities)
        assert same == (pred != Prediction.ORACLE), pred


def test_the_idm_mobil_baseline_never_reads_a_neighbours_logged_future():
    """The closed-loop IDM+MOBIL driver in the same two worlds: it drives the same in both
    (it plans among the neighbours predicted from now); planning on the log (the oracle
    variant) it does not."""
    road = lanes(1)                              # no lane to escape to: it must brake
    a = constant_velocity_scene((100.0, 0.0, 15.0), [(130.0, 0.0, 15.0)], steps=50)
    nx = a.neighbour_x.copy()
    t = np.arange(51) * DT
    nx[0, 1:] = 130.0 + np.cumsum(np.maximum(15.0 - 6.0 * t, 0.0))[:-1] * DT
    b = replace(a, neighbour_x=nx)
    start = WorldStart(100.0, 0.0, 0.0, 15.0, np.zeros(1, bool), *([np.zeros(1)] * 10))
    for pred in (Prediction.IDM_MOBIL, Prediction.CONSTANT_VELOCITY, Prediction.ORACLE):
        drv = IdmMobilDriver(prediction=pred)
        ra, rb = (drv.reference(PlanningView(s, start, road, ClosedLoopConfig(), 15.0),
                                np.random.default_rng(0)) for s in (a, b))
        assert np.array_equal(ra.x_m, rb.x_m) == (pred != Prediction.ORACLE), pred
    assert rb.x_m[-1] < ra.x_m[-1] - 5.0        # the oracle saw the braking coming


def test_low_speed_lateral_control_keeps_the_heading_small():
    """At 2 m/s toward a lane centre 1 m to the side: the paper's law swings the heading to its
    45 deg clip (side-swipes); the driving controller's minimum look-ahead keeps it small."""
    road = lanes(2)
    sc = constant_velocity_scene((100.0, -1.0, 2.0), [], steps=50)
    t = np.arange(51) * DT
    ref = reference_candidates(Reference(100.0 + 2.0 * t, np.zeros(51)), DT)
    swing = {}
    for name, env in (("paper", EnvironmentConfig()), ("driving", EnvironmentConfig.driving())):
        ro = rollout(sc, ref, road, env)
        swing[name] = float(np.degrees(np.abs(ro.heading[0]).max()))
        assert abs(ro.y[0, -1]) < 0.3, (name, ro.y[0, -1])     # both reach the centre
    assert swing["paper"] > 30.0 and swing["driving"] < 15.0, swing


def test_safety_layer_faults_the_ego_for_a_vehicle_ahead_not_for_one_from_behind():
    road = lanes(1)
    cfg = EnvironmentConfig(neighbour_mode="log")     # nobody reacts: the contacts happen
    ahead = constant_velocity_scene((100.0, 0.0, 15.0), [(125.0, 0.0, 0.0)], steps=50)
    behind = constant_velocity_scene((100.0, 0.0, 10.0), [(80.0, 0.0, 25.0)], steps=50)
    for sc, fault in ((ahead, True), (behind, False)):
        c = sample_candidates(sc, road, SamplingConfig.clean())
        ro = rollout(sc, c, road, cfg, neighbours=False)
        sa = assess(ro, road, SafetyConfig(), sc)
        hit = ro.collided
        assert hit.any(), fault
        assert np.array_equal(sa.at_fault[hit], np.full(int(hit.sum()), fault)), fault
        assert not sa.offroad.any()
        assert (sa.deficit_m[~hit] >= 0).all()
    assert sa.deficit_m.max() == 0.0          # behind: nothing ahead, no headway shortfall


def test_a_queued_ego_drives_off_after_its_leader_despite_its_followers():
    """Stopped behind a standing leader with a vehicle queued (reacting) behind it: when the
    leader leaves, the ego follows. The planner's rollout starts every predicted neighbour on
    its forecast (reacting only once a candidate forces it, as the demonstrations were scored);
    started as reacting, the follower's IDM overshoot behind a departing ego made standing
    the cheaper candidate for a reward that weighs the others' braking strongly."""
    frames = 301
    t = np.arange(frames) * DT
    v_lead = np.clip(1.5 * (t - 8.0), 0.0, 12.0)           # stands 8 s, then drives off
    leader = 120.0 + np.concatenate([[0.0], np.cumsum(v_lead[:-1] * DT)])
    ego = np.full(frames, 113.0)                            # the human stood still
    follower = _speed_profile(6.0, frames, x0=85.0)         # its log runs into the ego
    tracks = tracks_of({1: (ego, 0.0), 2: (leader, 0.0), 3: (follower, 0.0)}, frames)
    road = lanes(1)
    w = weights(interaction=-10.0, speed_shortfall=-5.0, speed_shortfall_end=-1.0)
    cfg = ClosedLoopConfig(max_duration_s=25.0)
    runs = {f: simulate(tracks, road, 1, WithDesired(RewardDriver(
        "learned", w, DrivingConfig(forecast_until_forced=f)), 12.0), cfg)
        for f in (True, False)}
    run = runs[True]
    assert run.collision_step == -1 and 3 in run.overridden_ids   # the follower queued
    assert run.x_m[70] - run.x_m[0] < 2.0                 # waited behind the leader
    assert run.x_m[-1] - run.x_m[0] > 80.0 and run.speed_mps[-1] > 6.0
    assert runs[False].x_m[-1] - runs[False].x_m[0] < 0.5 * (run.x_m[-1] - run.x_m[0])


def test_a_run_that_began_in_a_queue_keeps_up_when_its_lane_speeds_up():
    """The run began at 3 m/s behind a leader at 3 m/s (its desired speed: 3 m/s, all it had
    shown); the leader then speeds up to 12 m/s. The desired speed is at least the lane's
    flow observed ahead, so the ego keeps up; held at the start's 3 m/s it falls behind."""
    frames = 401
    t = np.arange(frames) * DT
    v_lead = np.clip(3.0 + 1.0 * (t - 5.0), 3.0, 12.0)
    leader = 130.0 + np.concatenate([[0.0], np.cumsum(v_lead[:-1] * DT)])
    ego = _speed_profile(3.0, frames, x0=110.0)
    tracks = tracks_of({1: (ego, 0.0), 2: (leader, 0.0)}, frames)
    cfg = ClosedLoopConfig(max_duration_s=35.0)
    runs = {f: simulate(tracks, lanes(1), 1, WithDesired(RewardDriver(
        "learned", weights(), DrivingConfig(desired_at_least_flow=f)), 3.0), cfg)
        for f in (True, False)}
    up, held = runs[True], runs[False]
    assert up.collision_step == -1
    assert up.speed_mps[-50:].min() > 10.0, up.speed_mps[-50:].min()
    gap = leader[up.steps] - up.x_m[-1]
    assert gap < 60.0, gap
    assert held.speed_mps[-50:].max() < 5.0


def test_a_personal_headway_carried_by_the_weights_is_the_one_kept():
    """The same reward with a preferred headway of 2.5 s or 1.0 s in its weights' summary
    (a personal model's trait from its training windows) behind a leader at 10 m/s: the
    first follows farther back."""
    frames = 401
    ego = _speed_profile(10.0, frames, x0=100.0)
    leader = _speed_profile(10.0, frames, x0=125.0)
    tracks = tracks_of({1: (ego, 0.0), 2: (leader, 0.0)}, frames)
    gaps = {}
    for h in (2.5, 1.0):
        w = weights(headway_shortfall=-20.0)
        w = replace(w, summary={PREFERRED_HEADWAY_KEY: h})
        assert RewardDriver("p", w).headway_s == h
        run = simulate(tracks, lanes(1), 1, WithDesired(RewardDriver("p", w), 14.0),
                       ClosedLoopConfig(max_duration_s=35.0))
        assert run.collision_step == -1
        gaps[h] = float(np.median(leader[run.steps - 50:run.steps + 1] - run.x_m[-51:]))
    assert gaps[2.5] > gaps[1.0] + 5.0, gaps
    assert RewardDriver("g", weights()).headway_s is None      # general: the run's


def test_a_wide_ego_standing_on_its_lane_line_centres_beside_a_passing_truck():
    """A 9.4 m x 2.6 m truck stands 0.6 m off its lane centre (its footprint at the lane line,
    as i-80:51 of the I-80 test start, seed 1, stood in closed loop) while a 2.6 m wide truck
    passes in the next lane and drifts to its own lane's edge. A lateral contact is the ego's
    fault when its footprint is in two lanes, so the driving planner's keep target lies inside
    the lane on the footprint (and the IDM+MOBIL candidate is centred when it keeps its lane):
    the ego drives off without an at-fault contact and ends with its footprint inside its lane
    (slowly: the tracking controller follows a 0.2 m lateral step over many periods).
    With the paper's keep target (the current y) it stays on the line."""
    frames, y_ego = 301, -W + 0.59
    ego = np.full(frames, 100.0)                                  # the human stood still
    truck = _speed_profile(3.0, frames, x0=80.0)                  # passes at 3 m/s
    t = replace(tracks_of({1: (ego, y_ego), 2: (truck, 0.0)}, frames))
    two = t.vehicle_id == 2
    drift = np.clip(np.arange(frames) * DT / 5.0, 0.0, 1.0) * -0.5   # 0.5 m to its lane edge
    y = np.where(two, np.tile(drift, 2)[:t.y.size], t.y)
    vy = np.where(two, np.gradient(np.tile(drift, 2)[:t.y.size], DT), 0.0)
    t = replace(t, y=y, vy=vy, length=np.where(two, 8.0, 9.4), width=np.full(t.y.size, 2.59))
    road = lanes(2)
    half_room = (W - 2.59) / 2
    runs = {}
    for name, sampling in (("driving", SamplingConfig.driving()),
                           ("paper_keep", SamplingConfig.clean())):
        runs[name] = simulate(t, road, 1, RewardDriver("learned", weights()),
                              ClosedLoopConfig(max_duration_s=20.0, sampling=sampling))
    run = runs["driving"]
    assert not any(c.at_fault for c in run.contacts) and run.collision_step == -1
    assert run.x_m[-1] - run.x_m[0] > 20.0                        # it drove off
    off_centre = abs(run.y_m[-1] + W)
    assert off_centre < half_room - 0.05                          # inside its lane
    assert off_centre < abs(run.y_m[0] + W) - 0.1                 # and moving inwards
    assert abs(runs["paper_keep"].y_m[-1] + W) > half_room - 0.05  # on the line without it
