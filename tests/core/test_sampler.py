"""Polynomial sampler: boundary conditions, candidate sets, the human polynomial."""
from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from drivirl_nodes.core.environment import constant_velocity_scene
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import (
    Candidates,
    SamplingConfig,
    human_candidate,
    poly_eval,
    quartic_longitudinal,
    quintic_lateral,
    sample_candidates,
)
from drivirl_nodes.core.scenes import drivers_with_scenes, extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from tests.core.straight_roads import W, five_lanes
from tests.reference import sampler_ref


def test_quartic_boundary_conditions():
    rng = np.random.default_rng(3)
    M, T = 40, rng.uniform(2.0, 6.0, 40)
    x0, v0, a0 = rng.normal(100, 50, M), rng.uniform(0, 30, M), rng.normal(0, 2, M)
    ve, ae = rng.uniform(0, 30, M), rng.normal(0, 1, M)
    c = quartic_longitudinal(x0, v0, a0, ve, ae, T)
    assert c.shape == (M, 5)
    at = lambda order, t: np.array([poly_eval(c[i:i + 1], [t[i]], order)[0, 0] for i in range(M)])
    zero = np.zeros(M)
    for order, start, end in ((0, x0, None), (1, v0, ve), (2, a0, ae)):
        np.testing.assert_allclose(at(order, zero), start, atol=1e-9, rtol=0)
        if end is not None:
            np.testing.assert_allclose(at(order, T), end, atol=1e-9, rtol=0)


def test_quintic_boundary_conditions():
    rng = np.random.default_rng(4)
    M, T = 40, 5.0
    y0, vy0, ay0 = rng.normal(0, 5, M), rng.normal(0, 1, M), rng.normal(0, 0.5, M)
    ye, vye, aye = rng.normal(0, 5, M), rng.normal(0, 1, M), rng.normal(0, 0.5, M)
    c = quintic_lateral(y0, vy0, ay0, ye, vye, aye, T)
    assert c.shape == (M, 6)
    for order, start, end in ((0, y0, ye), (1, vy0, vye), (2, ay0, aye)):
        v = poly_eval(c, [0.0, T], order)
        np.testing.assert_allclose(v[:, 0], start, atol=1e-9, rtol=0)
        np.testing.assert_allclose(v[:, 1], end, atol=1e-9, rtol=0)
    # the textbook special case: rest to rest is y0 + dy (10 s^3 - 15 s^4 + 6 s^5)
    c1 = quintic_lateral(1.0, 0.0, 0.0, 4.0, 0.0, 0.0, T)
    s = np.linspace(0, 1, 11)
    np.testing.assert_allclose(poly_eval(c1, s * T)[0], 1 + 3 * (10 * s**3 - 15 * s**4 + 6 * s**5),
                               atol=1e-9)


def test_33_candidates_in_a_middle_lane_and_their_targets():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 20.0))
    c = sample_candidates(sc, road)
    assert len(c) == 33 and c.x.shape == (33, 51) and c.t[-1] == pytest.approx(5.0)
    assert sorted(set(c.lateral.tolist())) == [-1, 0, 1]
    np.testing.assert_allclose(np.unique(c.target_vx), np.arange(15.0, 25.5, 1.0))
    np.testing.assert_allclose(sorted(set(c.target_y.round(9))), [-3 * W, -2 * W, -W])
    np.testing.assert_allclose(c.y[c.lateral == 1, -1], -W, atol=1e-9)
    np.testing.assert_allclose(c.vx[:, -1], c.target_vx, atol=1e-9)
    np.testing.assert_allclose(c.x[:, 0], 100.0, atol=1e-12)
    np.testing.assert_allclose(c.vy[:, [0, -1]], 0.0, atol=1e-9)


def test_road_edge_drops_unavailable_lane_unless_all_lateral():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, 0.0, 20.0))          # leftmost lane: no left lane
    assert np.isnan(road.adjacent_centres(100.0, 0.0)[0])
    c = sample_candidates(sc, road)
    assert len(c) == 22 and 1 not in c.lateral
    c_all = sample_candidates(sc, road, SamplingConfig(all_lateral=True))
    assert len(c_all) == 33
    np.testing.assert_allclose(c_all.target_y[c_all.lateral == 1], W)   # off the road


def test_speeds_clipped_at_zero_for_a_standing_ego():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 0.0))
    c = sample_candidates(sc, road)
    assert c.target_vx.min() == 0.0 and c.target_vx.max() == 5.0
    assert len(c) == 3 * 6                                     # 0..5 m/s, duplicates dropped
    c_dup = sample_candidates(sc, road, SamplingConfig(dedupe_speeds=False))
    assert len(c_dup) == 33 and (c_dup.target_vx >= 0).all()


def test_paper_code_preset_noise_is_seeded():
    road = five_lanes()
    sc = constant_velocity_scene((100.0, -2 * W, 20.0))
    cfg = SamplingConfig.paper_code(seed=7)
    a, b = sample_candidates(sc, road, cfg), sample_candidates(sc, road, cfg)
    assert len(a) == 30
    np.testing.assert_allclose(np.unique(a.target_vx), np.linspace(15, 25, 10))
    np.testing.assert_array_equal(a.target_y, b.target_y)
    base = np.repeat([-W, -2 * W, -3 * W], 10)
    dev = a.target_y - base
    assert np.all(dev != 0) and 0.05 < dev.std() < 0.5
    c = sample_candidates(sc, road, cfg, rng=np.random.default_rng(8))
    assert not np.allclose(c.target_y, a.target_y)


def test_human_candidate_reaches_logged_end_state():
    """Clean: the demonstration's quartic ends on the logged end position (its target speed is
    the one that gets there from the initial state); paper code: on the logged end speed."""
    sc = constant_velocity_scene((50.0, -W, 15.0))
    t = np.arange(51) * 0.1
    sc.ego_y = -W - 1.5 * (t / 5.0) ** 2                       # a drift to the right
    sc.ego_vx = 15.0 + 0.4 * t
    sc.ego_x = 50.0 + 15.0 * t + 0.2 * t ** 2
    sc.ego_ax = np.full(51, 1.3)                               # a wrong initial acceleration
    sc.ego_vy = np.gradient(sc.ego_y, 0.1)
    h = human_candidate(sc)
    assert len(h) == 1 and h.is_human.all()
    assert h.y[0, -1] == pytest.approx(sc.ego_y[-1], abs=1e-9)
    assert h.x[0, -1] == pytest.approx(sc.ego_x[-1], abs=1e-9)
    assert h.vx[0, 0] == pytest.approx(15.0) and h.ax[0, 0] == pytest.approx(1.3)
    assert h.vy[0, 0] == pytest.approx(sc.ego_vy[0], abs=1e-9)
    assert h.lateral[0] == -1
    ref = human_candidate(sc, SamplingConfig.paper_code())
    assert ref.vx[0, -1] == pytest.approx(sc.ego_vx[-1], abs=1e-9)
    # the reference's quartic travels v0 T + a0 T^2 / 12 + (v_e - v0) T / 2, not the logged 80 m
    assert ref.x[0, -1] - sc.ego_x[-1] == pytest.approx(1.3 * 25 / 12 + 2.0 * 2.5 - 5.0,
                                                         abs=1e-9)
    short = constant_velocity_scene((50.0, -W, 15.0), steps=30)    # scene ends before T
    short.ego_x = short.ego_x + 0.05 * (np.arange(31) * 0.1) ** 3
    assert human_candidate(short).x[0, 30] == pytest.approx(short.ego_x[30], abs=1e-9)
    both = sample_candidates(sc, five_lanes(), human=True)
    assert len(both) == 34 and both.is_human.sum() == 1 and both.is_human[-1]
    assert both.subset(both.is_human).target_y[0] == pytest.approx(sc.ego_y[-1])
    assert_same_candidates(both.subset(np.arange(33)), sample_candidates(sc, five_lanes()), "")
    assert_same_candidates(both.subset([33]), h, "")
    with pytest.raises(ValueError, match="human_end"):
        SamplingConfig(human_end="end")


def assert_same_candidates(a: Candidates, b: Candidates, what: str) -> None:
    """Every field bit for bit equal, dtypes and shapes included."""
    for f in fields(Candidates):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.dtype == y.dtype and x.shape == y.shape, f"{what}: {f.name}"
        if not np.array_equal(x, y):                    # the quick check; the report on failure
            np.testing.assert_array_equal(x, y, err_msg=f"{what}: {f.name}", strict=True)


def test_candidates_equal_reference_on_every_real_scene(i80_path: Path):
    """The sampler's assembly (one compiled call for sampled + human, targets as lists) gives
    the reference's candidates bit for bit on every paper- and clean-mode I-80 scene, in the
    clean and the paper-code configuration (seeded noise: an rng passed, and config.seed)."""
    tracks = load_tracks(i80_path)
    road = load_road(tracks.location)
    seen = {"scenes": 0, "three lateral": 0, "a lane missing": 0, "clipped speeds": 0,
            "human changes lane": 0}
    for mode in ("paper", "clean"):
        for vid in drivers_with_scenes(tracks, 1, mode=mode):
            for sc in extract_scenes(tracks, vid, mode=mode):
                n = seen["scenes"]
                for cfg in (SamplingConfig(), SamplingConfig.paper_code(seed=n)):
                    what = f"{sc.scene_id} {mode} paper_code={cfg.paper_code_speeds}"
                    ref = sampler_ref.scene_candidates(sc, road, cfg, np.random.default_rng(n))
                    got = sample_candidates(sc, road, cfg, np.random.default_rng(n), human=True)
                    assert_same_candidates(got, ref, what)
                    assert_same_candidates(sample_candidates(sc, road, cfg),
                                           sampler_ref.sample_candidates(sc, road, cfg), what)
                    assert_same_candidates(human_candidate(sc, cfg),
                                           sampler_ref.human_candidate(sc, cfg), what)
                ys, _ = sampler_ref.lateral_targets(sc, road, SamplingConfig())
                seen["scenes"] += 1
                seen["three lateral"] += len(ys) == 3
                seen["a lane missing"] += len(ys) < 3
                seen["clipped speeds"] += float(sc.ego_vx[0]) < 5.0
                seen["human changes lane"] += int(ref.lateral[-1]) != 0
    print(f"candidates equal the reference: {seen}")
    assert all(v > 0 for v in seen.values()), seen
