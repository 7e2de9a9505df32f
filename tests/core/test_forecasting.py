"""Forecasting: IDM platoons, MOBIL lane changes in the joint forecast, constant velocity,
and the Scene with forecast neighbours."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivirl_nodes.core.forecasting import (
    FixedTraffic,
    forecast_constant_velocity,
    forecast_idm_mobil,
    scene_with_forecast,
    warm_up,
)
from drivirl_nodes.core.idm import BASELINE_IDM, MOBILParams
from drivirl_nodes.core.road import Lane, Road, load_road
from drivirl_nodes.core.scenes import extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.core.types import Scene

W = 3.6576


def make_road(n_lanes: int, length: float = 2000.0) -> Road:
    """Lane 1 leftmost at y = 0, lane k at y = -(k-1) W (y left positive)."""
    return Road("test", length, tuple(Lane(k + 1, -k * W, W, 0.0, length, "main")
                                      for k in range(n_lanes)))


def make_scene(ego_x0=100.0, ego_v=20.0, nb_x0=(130.0, 60.0), nb_y=(0.0, 0.0), nb_v=(15.0, 25.0),
               steps=50, dt=0.1, absent_first: int | None = None) -> Scene:
    t = np.arange(steps + 1) * dt
    n = len(nb_x0)
    nx = np.asarray(nb_x0)[:, None] + np.asarray(nb_v)[:, None] * t
    ny = np.repeat(np.asarray(nb_y, float)[:, None], steps + 1, axis=1)
    pres = np.ones((n, steps + 1), bool)
    if absent_first is not None:
        pres[absent_first, :10] = False
    nx = np.where(pres, nx, np.nan)
    ny = np.where(pres, ny, np.nan)
    z = np.zeros(steps + 1)
    return Scene("s0", "test", 1, 0, 0.0, 4.5, 1.8, ego_x0 + ego_v * t, z.copy(), z + ego_v, z.copy(),
                 z.copy(), z.copy(), np.ones(steps + 1, int), np.arange(10, 10 + n),
                 nx, ny, np.where(pres, np.asarray(nb_v)[:, None] + 0 * t, np.nan),
                 np.where(pres, 0.0, np.nan), pres, np.ones((n, steps + 1), int),
                 np.full(n, 4.5), np.full(n, 1.8), dt)


def braking_leader(x0: float, v0: float, b: float, steps: int, dt: float) -> FixedTraffic:
    t = np.arange(steps + 1) * dt
    t_stop = v0 / b
    tt = np.minimum(t, t_stop)
    x = x0 + v0 * tt - 0.5 * b * tt ** 2
    v = np.maximum(v0 - b * t, 0.0)
    return FixedTraffic(x[None], np.zeros((1, steps + 1)), v[None], np.array([4.5]))


def test_platoon_behind_braking_leader_slows_without_collision() -> None:
    road = make_road(1)
    n, steps, dt = 6, 80, 0.1
    v = np.full(n, 20.0)
    p = BASELINE_IDM
    s_e = (p.s0 + 20.0 * p.tau) / np.sqrt(1 - (20.0 / 30.0) ** 4)   # equilibrium gap, v0 30
    x = 100.0 - np.arange(n) * (s_e + 4.5)
    lead = braking_leader(100.0 + s_e + 4.5, 20.0, 3.0, steps, dt)
    fc = forecast_idm_mobil(np.arange(n), x, np.zeros(n), v, np.full(n, 4.5), np.full(n, 1.8),
                            road, steps=steps, dt_s=dt, fixed=lead, v0=30.0)
    # before the leader brakes the platoon is in equilibrium: no reaction at step 0
    np.testing.assert_allclose(fc.vx[:, 1], 20.0, atol=0.02)
    assert fc.x.shape == (n, steps + 1) and fc.vx.shape == (n, steps + 1)
    assert np.all(fc.vx[:, -1] < 17.0) and fc.vx[0, -1] < 5.0  # everyone slowed down
    # the integration is ballistic: each step moves by the mean of its end speeds, as long as
    # the vehicle does not stop inside the step (then it moves v^2 / 2|a|, less)
    moving = fc.vx[:, 1:] > 0
    step_dx = np.diff(fc.x, axis=1)
    mean_v_dx = 0.5 * (fc.vx[:, :-1] + fc.vx[:, 1:]) * dt
    np.testing.assert_allclose(step_dx[moving], mean_v_dx[moving], atol=1e-9)
    assert moving.sum() > 0.9 * moving.size
    gaps_lead = lead.x[0][None, :] - fc.x[0] - 4.5
    gaps = fc.x[:-1] - fc.x[1:] - 4.5
    assert gaps_lead.min() > 0 and gaps.min() > 0            # no collision, order kept
    # the first follower reacts before the last one (the wave travels backwards)
    first_brake = np.argmax(np.diff(fc.vx, axis=1) < -0.05, axis=1)   # below -0.5 m/s^2
    assert np.all(np.diff(first_brake) > 0)
    assert np.all(fc.y == 0) and np.all(fc.lane_changes == 0)


def test_free_vehicle_cruises_at_current_speed() -> None:
    road = make_road(2)
    fc = forecast_idm_mobil([1], [0.0], [0.0], [22.0], [4.5], [1.8], road)
    np.testing.assert_allclose(fc.vx, 22.0, atol=1e-9)       # v0 = current speed by default
    np.testing.assert_allclose(fc.x[0, -1], 22.0 * 5.0, atol=1e-6)


def test_forecast_lane_change_when_beneficial() -> None:
    road = make_road(2)
    steps = 120
    # vehicle 0 behind a slow vehicle 1 in lane 1 (y = 0); lane 2 (y = -W) free
    fc = forecast_idm_mobil([7, 8], [0.0, 30.0], [0.0, 0.0], [20.0, 12.0], [4.5, 4.5],
                            [1.8, 1.8], road, steps=steps, v0=np.array([25.0, 12.0]))
    assert fc.lane_changes[0] == 1 and fc.lane_changes[1] == 0
    assert fc.y[0, -1] == pytest.approx(-W)
    assert np.all(fc.y[1] == 0.0)
    # lateral motion takes about 3 s: half-way after 1.5 s, not at all jumps
    k_mid = int(np.argmax(fc.y[0] <= -W / 2))
    assert 13 <= k_mid <= 17
    assert np.max(np.abs(np.diff(fc.y[0]))) <= 1.875 * W / 3.0 * 0.1 + 1e-9  # quintic peak
    k_end = int(np.argmax(fc.y[0] <= -W + 1e-9))
    assert 28 <= k_end <= 32
    # once in the free lane it accelerates past the slow vehicle
    assert fc.x[0, -1] > fc.x[1, -1]
    # disabled lane changes: it stays behind and slows
    fc2 = forecast_idm_mobil([7, 8], [0.0, 30.0], [0.0, 0.0], [20.0, 12.0], [4.5, 4.5],
                             [1.8, 1.8], road, steps=steps, v0=np.array([25.0, 12.0]),
                             lane_changes=False)
    assert np.all(fc2.y == 0.0) and fc2.x[0, -1] < fc2.x[1, -1]


def test_forecast_lane_change_blocked_by_unsafe_gap() -> None:
    road = make_road(2)
    # fast vehicle 2 just behind in the free lane: the change is unsafe at first
    fc = forecast_idm_mobil([0, 1, 2], [0.0, 30.0, -8.0], [0.0, 0.0, -W], [20.0, 12.0, 24.0],
                            np.full(3, 4.5), np.full(3, 1.8), road, steps=5,
                            v0=np.array([25.0, 12.0, 24.0]))
    assert fc.lane_changes[0] == 0
    assert np.all(fc.y[0] == 0.0)


def test_forecast_one_lane_road_never_changes() -> None:
    road = make_road(1)
    fc = forecast_idm_mobil([0, 1], [0.0, 30.0], [0.0, 0.0], [20.0, 12.0], [4.5, 4.5],
                            [1.8, 1.8], road, v0=np.array([25.0, 12.0]))
    assert np.all(fc.lane_changes == 0) and np.all(fc.y == 0)


def test_constant_velocity_exact() -> None:
    rng = np.random.default_rng(0)
    x, y, v = rng.uniform(0, 500, 7), rng.uniform(-15, 0, 7), rng.uniform(0, 30, 7)
    fc = forecast_constant_velocity(np.arange(7), x, y, v, steps=50, dt_s=0.1)
    t = np.arange(51) * 0.1
    np.testing.assert_allclose(fc.x, x[:, None] + v[:, None] * t[None])
    np.testing.assert_array_equal(fc.y, np.repeat(y[:, None], 51, 1))
    np.testing.assert_array_equal(fc.vx, np.repeat(v[:, None], 51, 1))


def test_scene_with_forecast_constant_velocity_and_presence() -> None:
    road = make_road(2)
    sc = make_scene(nb_x0=(130.0, 60.0, 300.0), nb_y=(0.0, 0.0, -W), nb_v=(15.0, 25.0, 20.0),
                    absent_first=2)
    out = scene_with_forecast(sc, road, model="constant_velocity")
    np.testing.assert_array_equal(out.neighbour_ids, sc.neighbour_ids[:2])  # absent at 0: dropped
    assert out.neighbour_present.all() and out.neighbour_x.shape == (2, sc.steps + 1)
    np.testing.assert_allclose(out.neighbour_x, sc.neighbour_x[:2])        # logs were CV already
    np.testing.assert_array_equal(out.ego_x, sc.ego_x)                      # demonstration kept
    assert out.neighbour_lane.shape == out.neighbour_x.shape
    with pytest.raises(ValueError):
        scene_with_forecast(sc, road, model="magic")


def test_scene_with_forecast_idm_mobil_followers_respect_ego() -> None:
    road = make_road(1)
    # neighbour 1 is 15 m behind the ego and 5 m/s faster; neighbour 0 is a slow leader
    sc = make_scene(ego_x0=100.0, ego_v=20.0, nb_x0=(160.0, 85.0), nb_y=(0.0, 0.0),
                    nb_v=(15.0, 25.0))
    out = scene_with_forecast(sc, road, model="idm_mobil")
    ego_cv = sc.ego_x[0] + sc.ego_vx[0] * np.arange(sc.steps + 1) * sc.dt_s
    assert np.all(ego_cv - out.neighbour_x[1] - 4.5 > 0)     # the follower stays behind the ego
    assert out.neighbour_vx[1, -1] < 25.0
    ign = scene_with_forecast(sc, road, model="idm_mobil", ego="ignore")
    assert ign.neighbour_x[1, -1] > out.neighbour_x[1, -1]   # without the ego it drives on


def test_forecast_of_dense_traffic_is_finite_and_changes_lanes() -> None:
    road = make_road(5, 3000.0)
    rng = np.random.default_rng(1)
    n = 120
    lane = rng.integers(0, 5, n)
    x = np.sort(rng.uniform(0, 2000, n))
    v = rng.uniform(8, 28, n)
    fc = forecast_idm_mobil(np.arange(n), x, -lane * W, v, np.full(n, 4.5), np.full(n, 1.8),
                            road, v0=np.full(n, 28.0), mobil=MOBILParams())
    assert np.all(np.isfinite(fc.x))           # its run time: tests/bench/bench_forecasting.py
    assert fc.lane_changes.sum() > 0                          # MOBIL is really active


def test_scene_with_forecast_on_real_i80_scenes(i80_path) -> None:


    tracks = load_tracks(i80_path)
    road = load_road(Path(__file__).resolve().parents[2] / "config" / "roads" / "i-80.yaml")
    counts = sorted(((len(tracks.rows_of(v)), int(v)) for v in tracks.vehicle_ids()), reverse=True)
    scenes = [s for _, v in counts[:6] for s in extract_scenes(tracks, v, mode="clean")]
    changes = 0
    for sc in scenes:
        out = scene_with_forecast(sc, road, model="idm_mobil")
        kept = sc.neighbour_present[:, 0]
        assert out.n_neighbours == int(kept.sum()) and out.neighbour_present.all()
        assert np.all(np.isfinite(out.neighbour_x)) and np.all(np.diff(out.neighbour_x, axis=1) > -1e-9)
        np.testing.assert_allclose(out.neighbour_x[:, 0], sc.neighbour_x[kept, 0])
        np.testing.assert_allclose(out.neighbour_y[:, 0], sc.neighbour_y[kept, 0])
        changes += int(np.sum(np.abs(out.neighbour_y[:, -1] - out.neighbour_y[:, 0]) > 2.0))
        # forecast vehicles that start apart in one lane and stay in it never overlap
        same = np.abs(out.neighbour_y[:, None, :] - out.neighbour_y[None, :, :]) < 0.5
        dx = out.neighbour_x[None, :, :] - out.neighbour_x[:, None, :]
        half = 0.5 * (out.neighbour_length[:, None] + out.neighbour_length[None, :])
        start_apart = np.abs(dx[..., 0]) > half + 0.5
        stay = same.all(-1) & start_apart
        np.fill_diagonal(stay, False)
        gap = np.abs(dx) - half[..., None]
        assert np.all(gap[stay] > 0)
    assert changes >= 1                    # MOBIL acts in the forecast of real traffic


def test_forecast_refuses_non_finite_states_and_per_vehicle_parameters() -> None:
    """Never silently wrong: a NaN state or an array-valued IDM/MOBIL parameter (the compiled
    forecaster has one model for all) is refused with the field named."""
    road = make_road(2)
    ok = ([1, 2], [0.0, 30.0], [0.0, -W], [20.0, 15.0], [4.5, 4.5], [1.8, 1.8], road)
    assert forecast_idm_mobil(*ok).x.shape == (2, 51)
    for i, name in ((1, "x"), (2, "y"), (3, "vx"), (4, "length")):
        bad = list(ok)
        bad[i] = [np.nan, bad[i][1]]
        with pytest.raises(ValueError, match=f" {name} must be"):
            forecast_idm_mobil(*bad)
    with pytest.raises(ValueError, match="v0 must be"):
        forecast_idm_mobil(*ok, v0=np.inf)
    with pytest.raises(ValueError, match="politeness"):
        forecast_idm_mobil(*ok, mobil=MOBILParams(politeness=np.array([0.1, 0.2])))


def test_warm_up_compiles_or_loads_the_kernels_and_forecasts_after_it() -> None:
    w = warm_up()
    assert w.compiled + w.loaded >= 2 and w.seconds > 0
    assert "forecaster kernels ready" in str(w)
    fc = forecast_idm_mobil([1], [0.0], [0.0], [22.0], [4.5], [1.8], make_road(1))
    assert np.all(np.isfinite(fc.x)) and fc.lane_index.shape == fc.x.shape
