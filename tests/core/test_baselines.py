"""Baselines: constant velocity (exact) and IDM+MOBIL with MOBIL really active; real I-80 scenes."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from drivirl_nodes.core.baselines import (
    constant_velocity_prediction,
    human_outcome,
    idm_mobil_prediction,
)
from drivirl_nodes.core.drivers import baseline_ade, baseline_fde, baseline_outcome
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.idm import MOBILParams, load_mobil
from drivirl_nodes.core.road import Lane, Road, load_road
from drivirl_nodes.core.scenes import extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.core.types import Scene

W = 3.6576
ROADS = Path(__file__).resolve().parents[2] / "config" / "roads"


def make_road(n_lanes: int, length: float = 2000.0) -> Road:
    return Road("test", length, tuple(Lane(k + 1, -k * W, W, 0.0, length, "main")
                                      for k in range(n_lanes)))


def make_scene(ego_v=20.0, ego_vy=0.0, nb_x0=(), nb_y=(), nb_v=(), steps=50, dt=0.1) -> Scene:
    """Ego at x=100, y=0 with a logged straight path; neighbours at constant speed."""
    t = np.arange(steps + 1) * dt
    n = len(nb_x0)
    nx = np.asarray(nb_x0, float).reshape(n, 1) + np.asarray(nb_v, float).reshape(n, 1) * t
    ny = np.repeat(np.asarray(nb_y, float).reshape(n, 1), steps + 1, axis=1)
    z = np.zeros(steps + 1)
    return Scene("s", "test", 1, 0, 0.0, 4.5, 1.8, 100.0 + ego_v * t, ego_vy * t, z + ego_v,
                 z + ego_vy, z.copy(), z.copy(), np.ones(steps + 1, int), np.arange(n) + 10,
                 nx, ny, np.repeat(np.asarray(nb_v, float).reshape(n, 1), steps + 1, 1),
                 np.zeros((n, steps + 1)), np.ones((n, steps + 1), bool),
                 np.ones((n, steps + 1), int), np.full(n, 4.5), np.full(n, 1.8), dt)


def test_constant_velocity_prediction_exact() -> None:
    sc = make_scene(ego_v=17.3, ego_vy=0.4)
    x, y = constant_velocity_prediction(sc)
    t = np.arange(51) * 0.1
    np.testing.assert_allclose(x, 100.0 + 17.3 * t)
    np.testing.assert_array_equal(y, np.zeros(51))
    # the log drifts left at 0.4 m/s: FDE is exactly that lateral drift
    assert baseline_fde(sc, make_road(2), "constant_velocity") == pytest.approx(0.4 * 5.0)
    assert baseline_ade(sc, make_road(2), "constant_velocity") == pytest.approx(0.4 * np.mean(t[1:]))


def test_idm_mobil_free_road_equals_constant_velocity() -> None:
    sc = make_scene(ego_v=22.0)
    x, y = idm_mobil_prediction(sc, make_road(3))
    np.testing.assert_allclose(x, constant_velocity_prediction(sc)[0], atol=1e-9)  # v0 = v
    np.testing.assert_array_equal(y, 0.0)
    # with the reference's implicit v0 = 15 m/s it slows down instead
    x15, _ = idm_mobil_prediction(sc, make_road(3), v0=15.0)
    assert x15[-1] < x[-1] - 5.0


def test_idm_mobil_changes_lane_around_slow_leader() -> None:
    road = make_road(2)
    sc = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(0.0,), nb_v=(12.0,))
    x, y = idm_mobil_prediction(sc, road, v0=25.0)
    assert y[-1] == pytest.approx(-W)                       # moved to the free lane (right)
    assert np.all(np.diff(y) <= 1e-12) and np.max(np.abs(np.diff(y))) < 0.25
    gaps = sc.neighbour_x[0] - x - 4.5
    assert np.all((gaps > 0) | (y < -W / 2))                 # never ran into the leader in its lane
    # MOBIL off (huge threshold): stays behind the leader and brakes
    x2, y2 = idm_mobil_prediction(sc, road, v0=25.0, mobil=MOBILParams(a_threshold=1e9))
    assert np.all(y2 == 0.0) and np.all(sc.neighbour_x[0] - x2 - 4.5 > 0)
    assert x2[-1] < x[-1]


def test_idm_mobil_blocked_by_logged_follower() -> None:
    road = make_road(2)
    # slow leader ahead and a logged vehicle close behind in the free lane: the checks at 0, 1
    # and 2 s find the change unsafe (follower too close, then alongside); once that vehicle has
    # passed, the lane behind is free and the change happens
    sc = make_scene(ego_v=20.0, nb_x0=(125.0, 92.0), nb_y=(0.0, -W), nb_v=(12.0, 20.0))
    x, y = idm_mobil_prediction(sc, road, v0=25.0)
    assert np.all(y[:31] == 0.0)
    assert np.all(sc.neighbour_x[0] - x - 4.5 > 0)
    free = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(0.0,), nb_v=(12.0,))
    assert idm_mobil_prediction(free, road, v0=25.0)[1][5] < 0.0   # without it: changes at once


def test_unknown_baseline_raises() -> None:
    with pytest.raises(ConfigError, match="unknown driver model"):
        baseline_fde(make_scene(), make_road(1), "no_such_model")
    with pytest.raises(ConfigError, match="no open-loop prediction"):
        baseline_fde(make_scene(), make_road(1), "general")


@pytest.fixture(scope="module")
def i80_scenes(i80_path):
    tracks = load_tracks(i80_path)
    road = load_road(ROADS / "i-80.yaml")
    counts = sorted(((len(tracks.rows_of(v)), int(v)) for v in tracks.vehicle_ids()), reverse=True)
    scenes = [s for _, v in counts[:5] for s in extract_scenes(tracks, v, mode="clean")]
    return scenes, road


def test_baselines_on_real_i80_scenes(i80_scenes) -> None:
    scenes, road = i80_scenes
    assert len(scenes) >= 20
    cv = np.array([baseline_fde(s, road, "constant_velocity") for s in scenes])
    im = np.array([baseline_fde(s, road, "idm_mobil") for s in scenes])
    assert np.all(np.isfinite(cv)) and np.all(np.isfinite(im))
    assert 0.5 < cv.mean() < 15.0 and 0.5 < im.mean() < 15.0
    lane_changes = 0
    for s in scenes:
        x, y = idm_mobil_prediction(s, road)
        assert np.all(np.diff(x) >= -1e-9)                   # never reverses
        lane_changes += abs(y[-1] - y[0]) > 2.0
        # never drives into a logged vehicle of its own lane band
        # (logged vehicles do not react and may enter the section next to the ego: only those
        # present from the start are checked)
        inlane = s.neighbour_present & s.neighbour_present[:, :1] & \
            (np.abs(s.neighbour_y - y[None]) < 1.0)
        ahead = inlane & (s.neighbour_x > x[None])
        gaps = np.where(ahead, s.neighbour_x - x[None] - 0.5 * (s.neighbour_length[:, None] +
                                                               s.ego_length), np.inf)
        assert gaps.min() > -0.5
    assert lane_changes >= 1                                 # MOBIL is active on real traffic
    assert np.any(np.abs(cv - im) > 0.1)                     # and the two baselines differ


# ---- the calibrated MOBIL: bias, lane kinds, one leader -------------------------------------
def kinds_road(kinds: tuple[str, ...], length: float = 2000.0) -> Road:
    """Lane k+1 at y = -k W with the given kinds (lane 1 leftmost)."""
    return Road("kinds", length, tuple(Lane(k + 1, -k * W, W, 0.0, length, kind)
                                       for k, kind in enumerate(kinds)))


def test_keep_lane_bias_raises_the_bar() -> None:
    """A slow leader 25 m ahead, free lane to the right: the paper's MOBIL changes at once; a
    keep-lane bias larger than the incentive keeps the lane, a smaller one does not."""
    road = make_road(2)
    sc = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(0.0,), nb_v=(12.0,))
    assert idm_mobil_prediction(sc, road, v0=25.0)[1][-1] == pytest.approx(-W)
    y_big = idm_mobil_prediction(sc, road, v0=25.0, mobil=MOBILParams(keep_lane_bias=50.0))[1]
    assert np.all(y_big == 0.0)
    y_small = idm_mobil_prediction(sc, road, v0=25.0, mobil=MOBILParams(keep_lane_bias=0.1))[1]
    assert y_small[-1] == pytest.approx(-W)


def test_keep_right_bias_picks_the_right_side_of_equal_gaps() -> None:
    """Free lanes on both sides (equal incentive): the symmetric rule takes the left (first)
    side; the asymmetric keep-right variant goes right."""
    road = make_road(3)
    sc = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(-W,), nb_v=(12.0,))
    sc = replace(sc, ego_y=sc.ego_y - W)                   # ego in the middle lane
    y_sym = idm_mobil_prediction(sc, road, v0=25.0)[1]
    y_kr = idm_mobil_prediction(sc, road, v0=25.0, mobil=MOBILParams(keep_right_bias=0.1))[1]
    assert y_sym[-1] == pytest.approx(0.0) and y_kr[-1] == pytest.approx(-2 * W)


def test_hov_lane_closed_unless_in_it_and_aux_discouraged() -> None:
    road = kinds_road(("hov", "main"))
    sc = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(-W,), nb_v=(12.0,))
    sc = replace(sc, ego_y=sc.ego_y - W)                   # ego behind the leader in lane 2
    paper = baseline_outcome(sc, road, "idm_mobil", v0=25.0)
    assert paper.lane_change and paper.entered_hov         # the paper's MOBIL takes the HOV lane
    cal = baseline_outcome(sc, road, "idm_mobil_calibrated", v0=25.0)
    assert not cal.lane_change and not cal.entered_hov
    # a driver already in the HOV lane may leave it
    sc_hov = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(0.0,), nb_v=(12.0,))
    out = baseline_outcome(sc_hov, road, "idm_mobil_calibrated", v0=25.0)
    assert out.lane_change and out.start_kind == "hov" and out.end_kind == "main"
    # an auxiliary lane costs its bias: a bias above the incentive keeps the ego out of it
    aux = kinds_road(("main", "auxiliary"))
    sc_aux = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(0.0,), nb_v=(12.0,))
    rules = replace(load_mobil("calibrated"), keep_lane_bias=0.0)
    assert baseline_outcome(sc_aux, aux, "idm_mobil", v0=25.0, mobil=rules).lane_change
    assert not baseline_outcome(sc_aux, aux, "idm_mobil", v0=25.0,
                                mobil=replace(rules, auxiliary_bias=50.0)).lane_change
    with pytest.raises(ValueError):
        MOBILParams(keep_lane_bias=-1.0)


def test_on_ramp_is_left_never_entered() -> None:
    road = kinds_road(("main", "on_ramp"))
    # nothing ahead: no incentive, only the ramp-exit bonus moves the ego onto the main lane
    sc = replace(make_scene(ego_v=20.0), ego_y=make_scene().ego_y - W)
    rules = replace(load_mobil("calibrated"), keep_lane_bias=0.0)
    assert baseline_outcome(sc, road, "idm_mobil", v0=25.0, mobil=rules).end_kind == "main"
    assert not baseline_outcome(sc, road, "idm_mobil", v0=25.0).lane_change   # paper: no bonus
    # slow leader in the main lane, free ramp lane beside: never into the ramp, either setting
    sc_main = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(0.0,), nb_v=(12.0,))
    for name in ("idm_mobil", "idm_mobil_calibrated"):
        assert not baseline_outcome(sc_main, road, name, v0=25.0).lane_change


def test_one_leader_during_a_change() -> None:
    """Once the change starts the ego follows the target lane's (free) leader only: it does not
    brake for the slow leader it leaves (the old rule took the tighter of the two leaders)."""
    road = make_road(2)
    sc = make_scene(ego_v=20.0, nb_x0=(130.0,), nb_y=(0.0,), nb_v=(15.0,))
    x, y = idm_mobil_prediction(sc, road, v0=20.0)
    assert y[-1] == pytest.approx(-W)
    v = np.diff(x) / sc.dt_s
    # step 0 brakes for the old leader (the decision follows the IDM step); from then on the
    # ego only accelerates back towards v0 = 20 m/s
    assert np.all(np.diff(v[1:]) >= -1e-9) and v[1:].min() > 19.4
    x_idm, y_idm = idm_mobil_prediction(sc, road, v0=20.0, lane_changes=False)
    assert np.all(y_idm == 0.0) and np.diff(x_idm).min() / sc.dt_s < 19.0   # IDM alone brakes


def test_lane_change_flag_and_idm_only() -> None:
    road = make_road(2)
    sc = make_scene(ego_v=20.0, nb_x0=(125.0,), nb_y=(0.0,), nb_v=(12.0,))
    assert baseline_outcome(sc, road, "idm_mobil", v0=25.0).lane_change
    assert not baseline_outcome(sc, road, "idm", v0=25.0).lane_change
    assert not baseline_outcome(sc, road, "constant_velocity").lane_change
    assert not human_outcome(sc, road).lane_change             # the log stays in lane 1
    moved = replace(sc, ego_y=np.linspace(0.0, -W, sc.steps + 1))
    assert human_outcome(moved, road).lane_change
