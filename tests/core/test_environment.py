"""Environment model: ego tracking, the IDM override chain, collisions, off-road, equivalence."""
from __future__ import annotations

import pickle

import numpy as np
import pytest

from drivirl_nodes.core import kernels
from drivirl_nodes.core.environment import (
    EnvironmentConfig,
    NeighbourMode,
    constant_velocity_scene,
    rollout,
)
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from drivirl_nodes.core.scenes import extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from tests.core.straight_roads import W, five_lanes, pick
from tests.reference.environment_ref import rollout_loop


def test_no_neighbours_keep_lane_tracks_reference():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 20.0))
    c = sample_candidates(sc, road)
    r = rollout(sc, c, road)
    assert r.neighbour_x.shape == (33, 0, 51)
    assert not r.terminated.any() and (r.stop_step == 50).all()
    keep = pick(c, 0, 20.0)
    rk = rollout(sc, keep, road)
    np.testing.assert_allclose(rk.x[0], 100.0 + 20.0 * rk.t, atol=1e-9)
    np.testing.assert_allclose(rk.y[0], -2 * W, atol=1e-12)
    # a lane change ends near the target lane; a speed change lags but gets there
    lc = rollout(sc, pick(c, 1, 25.0), road)
    assert lc.y[0, -1] == pytest.approx(-W, abs=0.3)
    assert 23.0 < lc.vx[0, -1] < 25.5


def platoon_scene():
    """Ego in lane 3 at 10 m/s; lane 4 (to its right) holds a platoon at 12 m/s behind it."""
    followers = [(85.0, -3 * W, 12.0), (70.0, -3 * W, 12.0), (55.0, -3 * W, 12.0)]
    far = [(300.0, 0.0, 12.0)]                               # unrelated vehicle in lane 1
    return constant_velocity_scene((100.0, -2 * W, 10.0), followers + far)


def test_cut_in_overrides_platoon_in_order_and_they_brake():
    road = five_lanes()
    sc = platoon_scene()
    cand = pick(sample_candidates(sc, road), -1, 10.0)      # change right, keep speed
    r = rollout(sc, cand, road)
    steps = r.override_step[0]
    assert (steps[:3] > 0).all() and steps[3] == -1
    assert steps[0] < steps[1] < steps[2]
    for i in range(3):
        a = r.neighbour_accel[0, i]
        assert a.min() < -0.5                                 # they brake
        assert np.all(a[:steps[i] + 1] == 0)                  # not before being overridden
        # replay until overridden: the log speed; afterwards slower than the log
        assert r.neighbour_v[0, i, steps[i]] == pytest.approx(12.0)
        assert r.neighbour_v[0, i, -1] < 12.0 - 0.5
    assert not r.terminated[0]
    # the keep-lane candidate leaves the platoon alone
    rk = rollout(sc, pick(sample_candidates(sc, road), 0, 10.0), road)
    assert not rk.overridden.any()
    # pure replay: nobody reacts, whatever the ego does
    rl = rollout(sc, cand, road, EnvironmentConfig(neighbour_mode="log"))
    assert not rl.overridden.any() and not rl.neighbour_accel.any()
    np.testing.assert_allclose(rl.neighbour_x[0, 0], 85.0 + 12.0 * rl.t)


def test_collision_with_stopped_vehicle_and_freeze():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 15.0), [(140.0, -2 * W, 0.0), (400.0, -W, 5.0)])
    cand = pick(sample_candidates(sc, road), 0, 15.0)
    r = rollout(sc, cand, road)
    assert r.collided[0] and not r.offroad[0] and r.collision_with[0] == 0
    k = r.stop_step[0]
    # contact when the 0.9-scaled boxes touch: centre gap <= 0.9 * 4.5
    assert r.x[0, k] >= 140.0 - 0.9 * 4.5 - 1e-9 > r.x[0, k - 1]
    assert np.all(r.x[0, k:] == r.x[0, k]) and np.all(r.ax_long[0, k + 1:] == 0)
    # the same obstacle absent from the log takes no part (method §8.1)
    sc.neighbour_present[0] = False
    sc.neighbour_x[0] = np.nan
    r2 = rollout(sc, cand, road)
    assert not r2.terminated[0] and r2.stop_step[0] == 50


def test_offroad_left_of_leftmost_lane():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, 0.0, 20.0))
    c = sample_candidates(sc, road, SamplingConfig(all_lateral=True))
    r = rollout(sc, c, road)
    left = c.lateral == 1
    assert r.offroad[left].all() and not r.collided.any()
    assert not r.terminated[~left].any()
    k = r.stop_step[left]
    assert (k < 50).all()
    assert np.all(r.y[left, k] > W / 2)                      # centre beyond the left lane edge


def test_paper_preset_49_steps_and_validation():
    road = five_lanes()
    sc = platoon_scene()
    r = rollout(sc, sample_candidates(sc, road), road, EnvironmentConfig.paper())
    assert r.x.shape == (33, 50) and r.steps == 49
    with pytest.raises(ValueError):
        EnvironmentConfig(neighbour_mode="replay")


def dense_scene(seed=1, n_lanes=5, per_lane=5):
    rng = np.random.default_rng(seed)
    nb = []
    for lane in range(n_lanes):
        for q in range(per_lane):
            x0 = 90 + q * 22 + rng.uniform(-4, 4)
            if abs(x0 - 160) < 8 and lane == 2:
                continue
            nb.append((x0, -lane * W + rng.uniform(-0.3, 0.3), 12 + rng.uniform(-2, 2),
                       int(rng.integers(0, 5)), int(rng.integers(40, 51))))
    return constant_velocity_scene((160.0, -2 * W, 12.0), nb)


@pytest.mark.parametrize("cfg", [EnvironmentConfig(),
                                 EnvironmentConfig.paper(overridden_lateral="log")])
def test_vectorized_equals_loop(cfg):
    road = five_lanes()
    sc = dense_scene()
    c = sample_candidates(sc, road, SamplingConfig.paper_code(seed=2), human=True)
    a, b = rollout(sc, c, road, cfg), rollout_loop(sc, c, road, cfg)
    assert a.overridden.any() and a.terminated.any()          # the scene exercises both paths
    for name in ("x", "y", "vx", "heading", "ax_long", "steer", "neighbour_x", "neighbour_y",
                 "neighbour_v", "neighbour_heading", "neighbour_accel"):
        u, v = getattr(a, name), getattr(b, name)
        assert np.array_equal(np.isnan(u), np.isnan(v)), name
        np.testing.assert_allclose(np.nan_to_num(u), np.nan_to_num(v), atol=1e-9, rtol=0,
                                   err_msg=name)
    for name in ("neighbour_present", "overridden", "collided", "offroad", "stop_step",
                 "collision_with"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def assert_same(a, b):
    for name in ("x", "y", "vx", "heading", "ax_long", "steer", "neighbour_x", "neighbour_y",
                 "neighbour_v", "neighbour_heading", "neighbour_accel"):
        u, v = getattr(a, name), getattr(b, name)
        assert u.shape == v.shape, name
        assert np.array_equal(np.isnan(u), np.isnan(v)), name
        np.testing.assert_allclose(np.nan_to_num(u), np.nan_to_num(v), atol=1e-9, rtol=0,
                                   err_msg=name)
    for name in ("neighbour_present", "overridden", "collided", "offroad", "stop_step",
                 "collision_with"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_early_end_when_every_candidate_has_crashed_equals_loop():
    """A wall of stopped vehicles across all lanes: every candidate crashes into it, after a
    platoon behind the ego was overridden; the vectorized rollout ends its loop early."""
    road = five_lanes()
    wall = [(122.0, -lane * W, 0.0) for lane in range(5)]
    platoon = [(91.0, -2 * W, 13.0), (78.0, -2 * W, 13.0), (88.0, -3 * W, 13.0)]
    sc = constant_velocity_scene((100.0, -2 * W, 12.0), wall + platoon)
    c = sample_candidates(sc, road, human=True)
    a, b = rollout(sc, c, road), rollout_loop(sc, c, road)
    assert a.collided.all() and a.stop_step.max() < 40 and a.overridden.any()
    assert set(a.collision_with.tolist()) <= set(range(5))
    assert_same(a, b)
    # frozen after the stop step, overridden vehicles included
    m = int(np.flatnonzero(a.overridden.any((1, 2)))[0])
    k = int(a.stop_step[m])
    assert np.all(a.neighbour_x[m, :, k:] == a.neighbour_x[m, :, k:k + 1])
    assert np.all(a.neighbour_accel[m, :, k + 1:] == 0)


def test_no_possible_override_is_pure_replay():
    """Neighbours far from the ego: the reactive model equals the log replay."""
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 12.0), [(400.0, -W, 12.0), (20.0, 0.0, 12.0)])
    c = sample_candidates(sc, road)
    a = rollout(sc, c, road)
    b = rollout(sc, c, road, EnvironmentConfig(neighbour_mode="log"))
    assert not a.overridden.any()
    assert_same(a, b)
    assert a.neighbour_x.flags.writeable and b.neighbour_x.flags.writeable


def test_vectorized_equals_loop_on_real_i80_scenes(i80_path):
    """Real I-80 scenes (the densest of two drivers, one with early crashes), both configs."""
    tracks = load_tracks(i80_path)
    road = load_road("i-80")
    ids, counts = np.unique(tracks.vehicle_id, return_counts=True)
    checked = 0
    for ego in ids[np.argsort(-counts)][:2]:
        scenes = extract_scenes(tracks, int(ego), mode="paper", n_paper=10)
        sc = max(scenes, key=lambda s: s.n_neighbours)
        assert sc.n_neighbours >= 5
        for cfg, scfg in ((EnvironmentConfig(), SamplingConfig()),
                          (EnvironmentConfig.paper(), SamplingConfig.paper_code(seed=3))):
            c = sample_candidates(sc, road, scfg, human=True)
            assert_same(rollout(sc, c, road, cfg), rollout_loop(sc, c, road, cfg))
            checked += 1
    assert checked == 4


def test_ego_speed_controller_and_cap_by_hand():
    """Keep lane, target speed v0 + 5 (the quartic's reference speed is not constant): the
    first step's acceleration is K_v (v_ref,1 - v0) with v_ref,1 from the reference's first
    x step; above the 30 m/s cap the controller never accelerates (a <= v_max - v), so the
    speed stays within one step's overshoot of the cap; a straight lane needs no steering."""
    road = five_lanes()
    for v0 in (12.0, 29.0):
        sc = constant_velocity_scene((100.0, -2 * W, v0))
        c = pick(sample_candidates(sc, road), 0, v0 + 5.0)
        r = rollout(sc, c, road, EnvironmentConfig())
        v_ref1 = (c.x[0, 1] - c.x[0, 0]) / 0.1
        assert r.ax_long[0, 1] == pytest.approx(5.0 * (v_ref1 - v0), abs=1e-12)
        assert r.vx[0, 1] == pytest.approx(v0 + 0.1 * 5.0 * (v_ref1 - v0), abs=1e-12)
        assert r.x[0, 1] == pytest.approx(100.0 + 0.1 * v0, abs=1e-12)
        assert np.all(r.steer[0] == 0.0) and np.all(r.y[0] == -2 * W)
    # 29 m/s with a 34 m/s target: capped at 30 m/s (plus at most one step of 5 m/s^2 x 0.1 s)
    assert 29.9 < r.vx[0, -1] <= 30.0 + 0.5 and r.vx[0].max() <= 30.5
    over = r.vx[0, :-1] > 30.0
    assert over.any() and np.all(r.ax_long[0, 1:][over] <= 30.0 - r.vx[0, :-1][over] + 1e-12)


def test_config_is_frozen_with_enums():
    cfg = EnvironmentConfig(neighbour_mode="log")
    assert cfg.neighbour_mode is NeighbourMode.LOG and cfg.neighbour_mode == "log"
    assert hash(cfg) == hash(EnvironmentConfig(neighbour_mode=NeighbourMode.LOG))
    with pytest.raises(Exception):
        cfg.neighbour_mode = "reactive"
    for bad in (dict(idm_v0="x"), dict(overridden_lateral="x"), dict(initial_heading="x"),
                dict(n_steps=-1), dict(dt_s=0.0)):
        with pytest.raises(ValueError):
            EnvironmentConfig(**bad)


def test_non_finite_present_neighbour_is_refused():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 12.0), [(120.0, -2 * W, 12.0)])
    sc.neighbour_vx[0, 7] = np.nan
    with pytest.raises(ValueError, match="non-finite neighbour_vx"):
        rollout(sc, sample_candidates(sc, road), road)


def test_unpickled_road_needs_no_second_kernel_specialization():
    """A road sent to a Dask worker (pickled) gives the kernels the same argument types as the
    original: its cached lane arrays are rebuilt read-only, not shipped writable (numba would
    compile every kernel again for writable arrays, ~20 s per worker on a cold cache)."""
    road = five_lanes()
    sc = constant_velocity_scene((50.0, 0.0, 10.0), [(70.0, 0.0, 8.0)], steps=10)
    cands = sample_candidates(sc, road, human=True)
    before = rollout(sc, cands, road, neighbours=False)
    known = set(kernels.rollout_all.signatures)
    shipped = pickle.loads(pickle.dumps(road))
    assert "lane_table" not in shipped.__dict__ and shipped == road
    assert not shipped.lane_table.flags.writeable
    after = rollout(sc, cands, shipped, neighbours=False)
    assert set(kernels.rollout_all.signatures) == known
    np.testing.assert_array_equal(after.features, before.features)
