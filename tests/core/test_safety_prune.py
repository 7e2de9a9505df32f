"""safety.assess_kernel's shortcuts (the lateral prune by windows of steps, the cosines left out
when a bound decides the headway or merge test) change no result: the same outputs, bit for
bit, as the kernel that visits every present neighbour at every step
(tests/reference/safety_unpruned.py), on random scenes that exercise every check."""
from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from drivirl_nodes.core.road import Lane, Road
from drivirl_nodes.core.safety import NO_COSINES, SafetyConfig, assess_kernel, kernel_thresholds
from tests.reference.safety_unpruned import assess_unpruned

W = 3.6576
ROAD = Road("prune", 400.0, tuple(Lane(q + 1, -q * W, W, 0.0, 400.0) for q in range(4)))
UNPRUNED = njit(assess_unpruned)   # compiled here (no cache): the same helpers, no shortcuts


def scene(rng: np.random.Generator, M: int = 9, N: int = 14, S: int = 40,
          per_candidate: bool = False) -> tuple:
    """Ego candidates keeping, changing lanes or swerving (large headings), some standing;
    neighbours around them in every lane, some drifting, not always present, a few with an
    unknown speed or heading."""
    t = np.arange(S + 1) * 0.1
    v0 = rng.uniform(0.0, 20.0, M)
    v0[rng.random(M) < 0.2] = 0.0
    ex = 100.0 + v0[:, None] * t
    target = -W * rng.integers(-1, 3, M) + rng.uniform(-0.5, 0.5, M)
    ey = -W + (target + W)[:, None] * np.clip(t / rng.uniform(1.0, 4.0, M)[:, None], 0, 1)
    ey += rng.uniform(-1.5, 1.5, M)[:, None] * np.sin(t * rng.uniform(0, 3, M)[:, None])
    eh = np.arctan2(np.gradient(ey, axis=1), np.maximum(np.gradient(ex, axis=1), 1e-3))
    eh += rng.normal(0.0, 0.3, (M, 1)) * (rng.random((M, 1)) < 0.3)
    ev = np.repeat(v0[:, None], S + 1, axis=1)
    stop = rng.integers(S // 2, S + 1, M).astype(np.int64)
    collided = rng.random(M) < 0.3
    partner = rng.integers(0, N, M).astype(np.int64)
    Mn = M if per_candidate else 1
    nx0 = rng.uniform(60.0, 180.0, N) + rng.normal(0.0, 1.0, (Mn, N))
    nv_ = rng.uniform(0.0, 25.0, N)
    nx = nx0[:, :, None] + nv_[None, :, None] * t
    lane = rng.integers(-1, 4, N)
    ny = np.repeat((-W * lane + rng.uniform(-0.8, 0.8, N))[None, :, None], S + 1, axis=2)
    drift = rng.uniform(-1.0, 1.0, N) * (rng.random(N) < 0.3)
    ny = ny + drift[None, :, None] * t + rng.normal(0.0, 0.05, (Mn, N, 1))
    nv = np.repeat(np.repeat(nv_[None, :, None], S + 1, axis=2), Mn, axis=0)
    nh = np.arctan2(np.full_like(ny, 0.0) + drift[None, :, None], np.maximum(nv, 0.1))
    nv[rng.random(nv.shape) < 0.01] = math.nan
    nh[rng.random(nh.shape) < 0.01] = math.nan
    present = rng.random((Mn, N, S + 1)) < 0.95
    present[:, rng.random(N) < 0.15, :20] = False
    nlen, nwid = rng.uniform(4.0, 12.0, N), rng.uniform(1.6, 2.6, N)
    return (ex, ey, ev, eh, stop, collided, partner, nx, ny, nv, nh, present, 4.5, 1.8, nlen,
            nwid)


def outputs(kernel, args: tuple, config: SafetyConfig, *extra) -> tuple:
    M = args[0].shape[0]
    out = (np.empty(M, np.bool_), np.empty(M, np.bool_), np.empty(M), np.empty(M, np.bool_),
           np.empty(M, np.bool_))
    _w, x_lo, x_hi = ROAD.kernel_shape
    c = [np.ascontiguousarray(a) if isinstance(a, np.ndarray) else a for a in args]
    kernel(*c, ROAD.lane_table, float(x_lo), float(x_hi), *kernel_thresholds(config, 0.1), *out,
           *extra)
    return out


def cosines(eh: np.ndarray) -> np.ndarray:
    """(2, M, S+1) cos and sin of the headings by the C library (math's), as the rollout
    hands them to the planner's checks."""
    return np.array([[[f(h) for h in row] for row in eh] for f in (math.cos, math.sin)])


@pytest.mark.parametrize("per_candidate", [False, True])
@pytest.mark.parametrize("margin", [0.2, 0.0, -0.4])
def test_assess_kernel_matches_the_unpruned_checks_bit_for_bit(per_candidate, margin):
    config = SafetyConfig(lateral_margin_m=margin)
    seen = np.zeros(4, int)               # at fault, blamed, deficit > 0, unsafe merge
    for seed in range(40):
        args = scene(np.random.default_rng(seed), per_candidate=per_candidate)
        want = outputs(UNPRUNED, args, config)
        # the headings' cosines and sines computed by the kernel, or handed to it
        got = outputs(assess_kernel, args, config, NO_COSINES if seed % 2 else cosines(args[3]))
        for name, g, w in zip(("at_fault", "offroad", "deficit", "unsafe_merge", "blamed"),
                              got, want):
            assert g.tobytes() == w.tobytes(), (seed, name, g, w)
        at_fault, _off, deficit, merge, blamed = want
        seen += (at_fault.sum(), blamed.sum(), (deficit > 0).sum(), merge.sum())
    assert (seen > 0).all(), seen         # the scenes exercise every check compared
