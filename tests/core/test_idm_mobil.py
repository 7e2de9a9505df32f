"""IDM against its closed forms; neighbour search; MOBIL decisions (incentive, safety, politeness)."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core.idm import (
    BASELINE_IDM,
    ENV_IDM,
    IDMParams,
    MOBILParams,
    idm_acceleration,
    idm_desired_gap,
    mobil_decide,
    mobil_incentive,
    neighbours_in_lanes,
)

W = 3.6576  # lane width [m]


@pytest.mark.parametrize("p", [ENV_IDM, BASELINE_IDM])
def test_idm_free_road_closed_form(p: IDMParams) -> None:
    v0 = 25.0
    v = np.linspace(0.0, 24.0, 25)
    a = idm_acceleration(v, v0, np.full_like(v, np.inf), np.zeros_like(v), p)
    np.testing.assert_allclose(a, np.clip(p.a_max * (1 - (v / v0) ** 4), -p.a_clip, p.a_clip))


@pytest.mark.parametrize("p", [ENV_IDM, BASELINE_IDM])
def test_idm_equilibrium_gap_gives_zero_acceleration(p: IDMParams) -> None:
    v0 = 30.0
    v = np.linspace(1.0, 28.0, 12)
    s_e = (p.s0 + v * p.tau) / np.sqrt(1 - (v / v0) ** 4)
    np.testing.assert_allclose(idm_acceleration(v, v0, s_e, v, p), 0.0, atol=1e-9)
    # closer than equilibrium: brakes; farther: accelerates
    assert np.all(idm_acceleration(v, v0, 0.8 * s_e, v, p) < 0)
    assert np.all(idm_acceleration(v, v0, 1.2 * s_e, v, p) > 0)


def test_idm_desired_gap_dynamic_term() -> None:
    p = BASELINE_IDM
    s = idm_desired_gap(np.array([20.0]), np.array([15.0]), p)
    assert s[0] == pytest.approx(p.s0 + 20 * p.tau + 20 * 5 / (2 * np.sqrt(p.a_max * p.b)))


def _brute_neighbours(x, y, L, c, w, present):
    n = len(x)
    out = []
    for i in range(n):
        best_l, best_f = (np.inf, -1), (np.inf, -1)
        for j in range(n):
            if j == i or not present[j] or abs(y[j] - c[i]) > w / 2:
                continue
            dx = x[j] - x[i]
            if dx > 0 or (dx == 0 and j > i):
                best_l = min(best_l, (dx, j))
            else:
                best_f = min(best_f, (-dx, j))
        lg = best_l[0] - (L[i] + L[best_l[1]]) / 2 if best_l[1] >= 0 else np.inf
        fg = best_f[0] - (L[i] + L[best_f[1]]) / 2 if best_f[1] >= 0 else np.inf
        out.append((best_l[1], best_f[1], lg, fg))
    return out


def test_neighbours_in_lanes_matches_brute_force() -> None:
    rng = np.random.default_rng(3)
    n = 40
    x = rng.uniform(0, 600, n)               # spans section boundaries: one continuous search
    lanes = rng.integers(0, 5, n)
    y = lanes * W + rng.normal(0, 0.3, n)
    L = rng.uniform(4, 12, n)
    present = rng.random(n) > 0.1
    target = (np.clip(lanes + rng.integers(-1, 2, n), 0, 4)) * W
    nb = neighbours_in_lanes(x, y, L, target, W, present=present)
    ref = _brute_neighbours(x, y, L, target, W, present)
    np.testing.assert_array_equal(nb.leader_idx, [r[0] for r in ref])
    np.testing.assert_array_equal(nb.follower_idx, [r[1] for r in ref])
    np.testing.assert_allclose(nb.lead_gap, [r[2] for r in ref])
    np.testing.assert_allclose(nb.follow_gap, [r[3] for r in ref])
    assert not np.any(np.isin(nb.leader_idx, np.flatnonzero(~present)))


def test_neighbours_query_subset_and_second_lane() -> None:
    x = np.array([0.0, 30.0, 60.0, 10.0])
    y = np.array([0.0, 0.0, 0.0, W])
    L = np.full(4, 5.0)
    # vehicle 3 is changing from lane W into lane 0: it counts in lane 0 too
    also = np.array([np.nan, np.nan, np.nan, 0.0])
    nb = neighbours_in_lanes(x, y, L, np.array([0.0]), W, query=np.array([0]), also_in_lane_y=also)
    assert nb.leader_idx[0] == 3 and nb.lead_gap[0] == pytest.approx(5.0)
    nb = neighbours_in_lanes(x, y, L, np.array([0.0]), W, query=np.array([0]))
    assert nb.leader_idx[0] == 1 and nb.follower_idx[0] == -1 and np.isinf(nb.follow_gap[0])
    nb = neighbours_in_lanes(x, y, L, np.array([np.nan]), W, query=np.array([0]))
    assert nb.leader_idx[0] == -1 and nb.follower_idx[0] == -1


def test_mobil_incentive_formula() -> None:
    p = MOBILParams(politeness=0.5, a_threshold=0.2, b_safe=2.0)
    inc, safe = mobil_incentive(-1.0, 0.5, 0.3, -0.7, -0.2, 0.4, p)
    assert inc == pytest.approx(1.5 + 0.5 * ((-0.7 - 0.3) + (0.4 + 0.2)))
    assert bool(safe)
    _, safe = mobil_incentive(-1.0, 0.5, 0.3, -2.5, -0.2, 0.4, p)
    assert not bool(safe)


def _decide(x, y, v, v0, politeness=0.01, left=W, right=np.nan):
    x, y, v, v0 = map(lambda a: np.asarray(a, float), (x, y, v, v0))
    return mobil_decide(x, y, v, v0, np.full(x.shape, 4.5), np.array([0]), np.array([0.0]),
                        np.array([left]), np.array([right]), W, BASELINE_IDM,
                        MOBILParams(politeness=politeness))


def test_mobil_changes_to_free_faster_lane() -> None:
    d = _decide([0, 25], [0, 0], [20, 12], [25, 12])
    assert d.direction[0] == 1 and d.target_y[0] == pytest.approx(W)
    assert d.incentive[0, 0] > 0.2 and d.safe[0, 0]
    # to the right instead when only the right lane exists
    d = _decide([0, 25], [0, 0], [20, 12], [25, 12], left=np.nan, right=-W)
    assert d.direction[0] == -1 and d.target_y[0] == pytest.approx(-W)
    # no slow leader: no incentive, keep lane
    d = _decide([0], [0], [20], [20])
    assert d.direction[0] == 0 and d.target_y[0] == 0.0


def test_mobil_unsafe_gap_blocks_change() -> None:
    # fast follower close behind in the target lane: it would have to brake harder than b_safe
    d = _decide([0, 25, -10], [0, 0, W], [20, 12, 25], [25, 12, 25])
    assert not d.safe[0, 0] and d.direction[0] == 0
    # the same follower far behind: change allowed
    d = _decide([0, 25, -150], [0, 0, W], [20, 12, 25], [25, 12, 25])
    assert d.safe[0, 0] and d.direction[0] == 1
    # a vehicle alongside (overlapping boxes) blocks it as well
    d = _decide([0, 25, 1.0], [0, 0, W], [20, 12, 12], [25, 12, 12])
    assert d.direction[0] == 0


def test_mobil_politeness_effect() -> None:
    args = ([0, 60, -30], [0, 0, W], [20, 18, 20], [25, 18, 20])
    selfish = _decide(*args, politeness=0.01)
    polite = _decide(*args, politeness=1.0)
    assert selfish.safe[0, 0] and polite.safe[0, 0]
    assert selfish.direction[0] == 1 and polite.direction[0] == 0
    assert polite.incentive[0, 0] < selfish.incentive[0, 0]


def test_mobil_vectorized_over_vehicles() -> None:
    # two independent blocked vehicles in lanes 0 and 2W, lane W free: both change, one each side
    x = np.array([0, 25, 1000, 1025.0])
    y = np.array([0, 0, 2 * W, 2 * W])
    v = np.array([20, 12, 20, 12.0])
    d = mobil_decide(x, y, v, np.array([25, 12, 25, 12.0]), np.full(4, 4.5), np.array([0, 2]),
                     np.array([0.0, 2 * W]), np.array([W, np.nan]), np.array([np.nan, W]), W,
                     BASELINE_IDM, MOBILParams())
    np.testing.assert_array_equal(d.direction, [1, -1])
    np.testing.assert_allclose(d.target_y, [W, W])
