"""Closed loop by hand: free road, stopped leader, cut-in; carry-over, causality, determinism."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from drivirl_nodes.core import closed_loop_metrics as clm
from drivirl_nodes.core.closed_loop import (
    ClosedLoopConfig,
    PlanningView,
    Reference,
    WorldStart,
    simulate,
    trace_of,
)
from drivirl_nodes.core.closed_loop_drivers import (
    ConstantVelocityDriver,
    IdmMobilDriver,
    RewardDriver,
)
from drivirl_nodes.core.environment import EnvironmentConfig, constant_velocity_scene, rollout
from drivirl_nodes.core.features import FEATURE_NAMES
from drivirl_nodes.core.planner import DrivingConfig
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.core.road import load_road, road_from_dict
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.core.types import TrackSet
from tests.core.straight_roads import W, pick

DT = 0.1


def lanes(n: int, length_m: float = 2000.0):
    """n 12 ft lanes, lane 1 (leftmost) centred at y = 0, the others to the right."""
    return road_from_dict(dict(name=f"cl{n}", length_m=length_m, lanes=[
        dict(id=i + 1, y_centre_m=-i * W, width_m=W, x_start_m=0.0, x_end_m=length_m)
        for i in range(n)]))


def tracks_of(vehicles: dict[int, tuple[np.ndarray, float]], frames: int) -> TrackSet:
    """A TrackSet of vehicles given as id -> (x (frames,), y): straight along x, vx from x."""
    cols = {k: [] for k in ("frame", "vehicle_id", "x", "y", "vx", "ax")}
    for vid, (x, y) in sorted(vehicles.items()):
        vx = np.gradient(x, DT)
        cols["frame"].append(np.arange(frames))
        cols["vehicle_id"].append(np.full(frames, vid))
        cols["x"].append(x)
        cols["y"].append(np.full(frames, y))
        cols["vx"].append(vx)
        cols["ax"].append(np.gradient(vx, DT))
    c = {k: np.concatenate(v) for k, v in cols.items()}
    n = c["x"].size
    z = np.zeros(n)
    return TrackSet(location="synthetic", t0_s=0.0, frame=c["frame"].astype(np.int64),
                    vehicle_id=c["vehicle_id"].astype(np.int64),
                    original_id=c["vehicle_id"].astype(np.int64), x=c["x"], y=c["y"],
                    vx=c["vx"], vy=z.copy(), ax=c["ax"], ay=z.copy(),
                    lane=np.zeros(n, np.int16), length=np.full(n, 4.5), width=np.full(n, 1.8))


def weights(**w) -> RewardWeights:
    """Hand weights on unit scales (collision -10 as the method fixes it)."""
    base = dict(speed=0.0, abs_ax=-1.0, abs_ay=-1.0, abs_jerk_x=-1.0, front_risk=-1.0,
                rear_risk=-1.0, collision=-10.0, interaction=-1.0)
    base.update(w)
    return RewardWeights("hand", FEATURE_NAMES, np.array([base[n] for n in FEATURE_NAMES]),
                         np.ones(len(FEATURE_NAMES)))


@dataclass(frozen=True)
class CutIn:
    """A scripted driver: keep the speed; from ``at_s`` on, aim at lateral position ``y_m``."""

    at_s: float
    y_m: float
    name: str = "cut_in"

    def reference(self, view: PlanningView, rng) -> Reference:
        s = view.scene
        t = np.arange(s.steps + 1) * s.dt_s
        y = self.y_m if s.frame0 * s.dt_s >= self.at_s else s.ego_y[0]
        return Reference(s.ego_x[0] + s.ego_vx[0] * t, np.full(t.size, y))


# ---- by hand -----------------------------------------------------------------------------------
@pytest.mark.parametrize("driver", [RewardDriver("hand", weights()), IdmMobilDriver(),
                                    ConstantVelocityDriver()], ids=lambda d: d.name)
def test_free_road_constant_speed_stays_on_the_human_line(driver):
    frames = 201                                       # a 20 s pass at 15 m/s, middle lane
    t = np.arange(frames) * DT
    tr = tracks_of({7: (50.0 + 15.0 * t, -W)}, frames)
    run = simulate(tr, lanes(3), 7, driver)
    assert run.steps == frames - 1 and run.collision_step < 0 and run.offroad_step < 0
    m = clm.compute(trace_of(run, lanes(3)))
    assert m["ade_m"] < 1e-6 and m["fde_m"] < 1e-6
    assert m["lane_changes"] == 0 and m["progress_ratio"] == pytest.approx(1.0, abs=1e-9)
    assert np.max(np.abs(run.y_m + W)) < 1e-9


def _stopped_leader(frames: int = 401):
    t = np.arange(frames) * DT
    human = 50.0 + np.where(t < 20, 15 * t - 0.375 * t ** 2, 150.0)   # stops 15 m behind
    return tracks_of({1: (human, 0.0), 2: (np.full(frames, 215.0), 0.0)}, frames), lanes(1)


def test_stopped_leader_makes_the_risk_averse_ego_stop_without_collision():
    """Target speeds down to 0 (offsets -15..+5 m/s): the paper's +/-5 m/s within a 5 s
    horizon cannot stop from 15 m/s once the leader's risk shows (it then hits it)."""
    tr, road = _stopped_leader()
    cfg = ClosedLoopConfig(sampling=SamplingConfig(speed_offsets_mps=np.arange(-15.0, 5.5)))
    run = simulate(tr, road, 1, RewardDriver("risk", weights(front_risk=-20.0, abs_ax=-0.1)),
                   cfg)
    m = clm.compute(trace_of(run, road))
    assert run.collision_step < 0 and m["collision"] == 0.0
    assert run.steps == 400                             # drove (and stood) the whole pass
    assert abs(run.speed_mps[-1]) < 0.5                 # stopped ...
    gap = 215.0 - run.x_m[-1] - 4.5
    assert 0.0 < gap < 100.0                            # ... behind the leader
    assert np.min(run.speed_mps) > -0.1                 # no reversing to speak of
    narrow = simulate(tr, road, 1, RewardDriver("risk", weights(front_risk=-20.0, abs_ax=-0.1),
                                                DrivingConfig.paper()))
    assert narrow.collision_step > 0                    # the paper's planner: too late
    # the driving planner (stop profiles, safety layer, honest prediction) in the same space
    driving = simulate(tr, road, 1, RewardDriver("risk", weights(front_risk=-20.0, abs_ax=-0.1)))
    assert driving.collision_step < 0 and abs(driving.speed_mps[-1]) < 0.5
    # the contrast that makes the test able to fail: constant velocity drives into it
    cv = simulate(tr, road, 1, ConstantVelocityDriver())
    assert cv.collision_step > 0 and cv.collision_with == 2
    assert clm.compute(trace_of(cv, road))["collision"] == 1.0


def _cut_in_tracks(frames: int = 151):
    t = np.arange(frames) * DT
    return tracks_of({1: (100.0 + 15 * t, 0.0), 2: (85.0 + 15 * t, -W)}, frames), lanes(2)


def test_neighbour_behind_brakes_only_after_the_ego_cuts_in():
    tr, road = _cut_in_tracks()
    cfg = ClosedLoopConfig(record_neighbours=True)
    run = simulate(tr, road, 1, CutIn(at_s=2.0, y_m=-W), cfg)
    nb = run.neighbours
    j = [int(np.flatnonzero(ids == 2)[0]) for ids in nb.ids]
    ovr = np.array([o[i] for o, i in zip(nb.overridden, j)])
    v = np.array([s[i] for s, i in zip(nb.v_mps, j)])
    x = np.array([s[i] for s, i in zip(nb.x_m, j)])
    band = W / 2 + EnvironmentConfig().lane_margin_m
    k_cut = int(np.argmax(np.abs(run.y_m + W) <= band))   # ego centre enters its lane band
    k_ovr = int(np.argmax(ovr))
    assert run.collision_step < 0 and k_cut > 20
    assert k_cut <= k_ovr <= k_cut + 1                    # reacts to the cut-in, not before
    assert ovr[k_ovr:].all()                              # latched across every period
    np.testing.assert_allclose(v[:k_ovr + 1], 15.0, atol=1e-9)   # its log until then
    assert v[-1] < 14.5 and np.all(run.neighbour_brake_mps2[:k_ovr + 1] == 0.0)
    assert run.neighbour_brake_mps2[k_ovr + 1:].sum() > 0.0
    # carried over from its simulated state: Euler steps hold across period boundaries
    np.testing.assert_allclose(np.diff(x[k_ovr:]), v[k_ovr:-1] * DT, atol=1e-9)
    m = clm.compute(trace_of(run, road))
    assert m["neighbour_brake_mps2s"] > 0.0 and m["lane_changes"] == 1
    keep = simulate(tr, road, 1, CutIn(at_s=1e9, y_m=-W), cfg)
    assert 2 not in keep.overridden_ids and np.all(keep.neighbour_brake_mps2 == 0.0)


# ---- the kernel's carry-over -------------------------------------------------------------------
def test_rollout_split_with_world_start_equals_the_whole_rollout():
    road = lanes(2, 1000.0)
    sc = constant_velocity_scene((100.0, 0.0, 15.0), [(88.0, -W, 15.0), (140.0, -W, 13.0)],
                                 steps=50)
    c = pick(sample_candidates(sc, road), -1, 14.0)
    env = EnvironmentConfig()
    whole = rollout(sc, c, road, env)
    a = 25
    assert whole.overridden[0, :, a].any()                # the follower is overridden by then
    first = rollout(sc, c, road, replace(env, n_steps=a))
    o = first.overridden[0, :, a]
    cr = first.carry[:, 0]
    start = WorldStart(first.x[0, a], first.y[0, a], first.heading[0, a], first.vx[0, a], o,
                       first.neighbour_x[0, :, a], first.neighbour_y[0, :, a],
                       first.neighbour_v[0, :, a], first.neighbour_heading[0, :, a], *cr)
    cut = lambda arr: arr[..., a:]  # noqa: E731
    sc2 = replace(sc, **{n: cut(getattr(sc, n)) for n in (
        "ego_x", "ego_y", "ego_vx", "ego_vy", "ego_ax", "ego_ay", "ego_lane", "neighbour_x",
        "neighbour_y", "neighbour_vx", "neighbour_vy", "neighbour_present", "neighbour_lane")})
    c2 = replace(c, t=c.t[:-a], x=c.x[:, a:], y=c.y[:, a:])
    second = rollout(sc2, c2, road, env, start)
    for name in ("x", "y", "vx", "heading", "neighbour_x", "neighbour_v", "overridden"):
        np.testing.assert_array_equal(getattr(second, name)[..., 1:],
                                      getattr(whole, name)[..., a + 1:], err_msg=name)


def test_world_start_refuses_non_finite_overridden_state():
    road = lanes(2, 1000.0)
    sc = constant_velocity_scene((100.0, 0.0, 15.0), [(88.0, -W, 15.0)], steps=10)
    c = sample_candidates(sc, road)
    nan = np.array([np.nan])
    bad = WorldStart(100.0, 0.0, 0.0, 15.0, np.array([True]), nan, *([np.zeros(1)] * 9))
    with pytest.raises(ValueError, match="non-finite"):
        rollout(sc, c, road, None, bad)


# ---- real I-80 passes: causality and determinism ------------------------------------------------
@pytest.fixture(scope="module")
def i80(i80_path):
    t = load_tracks(i80_path)
    vids, first = np.unique(t.vehicle_id, return_index=True)
    counts = np.diff(np.append(first, len(t)))
    ego = int(vids[np.argmax(counts)])               # the longest logged pass
    return t, load_road(t.location), ego


def _same(a, b) -> None:
    for name in ("x_m", "y_m", "speed_mps", "heading_rad", "accel_mps2", "gap_front_m",
                 "neighbour_brake_mps2", "chosen"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.overridden_ids == b.overridden_ids and a.collision_step == b.collision_step


def test_planner_never_sees_the_humans_future(i80):
    tracks, road, ego = i80
    driver = RewardDriver("hand", weights())
    run = simulate(tracks, road, ego, driver)
    assert run.steps >= 100                          # >= 10 s: ten re-plans at least
    moved = replace(tracks, x=tracks.x.copy(), y=tracks.y.copy())
    later = (tracks.vehicle_id == ego) & (tracks.frame > run.frame0)
    moved.x[later] += 7.0                            # a different human future
    moved.y[later] -= 1.0
    other = simulate(moved, road, ego, driver)
    _same(run, other)                                # the simulated ego did not notice
    assert not np.array_equal(run.human_x_m, other.human_x_m)


def test_same_seed_bit_identical_sampled_runs_and_a_seed_matters(i80):
    tracks, road, ego = i80
    driver = RewardDriver("hand", weights())
    cfg = ClosedLoopConfig(selection="sampled", seed=3, max_duration_s=20.0)
    a, b = simulate(tracks, road, ego, driver, cfg), simulate(tracks, road, ego, driver, cfg)
    _same(a, b)
    c = simulate(tracks, road, ego, driver, replace(cfg, seed=4))
    assert not np.array_equal(a.chosen, c.chosen)
