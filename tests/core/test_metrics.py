"""Metrics: human likeness, top-1 FDE/ADE, demonstration log-likelihood, summary statistics."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from drivirl_nodes.core.metrics import (
    demo_log_likelihood,
    human_likeness,
    mean_std_ci,
    paired_t_test,
    top1_ade,
    top1_fde,
)


def test_human_likeness_is_min_fde_over_top_k() -> None:
    fde = np.array([5.0, 1.0, 3.0, 0.5, 4.0])
    p = np.array([0.40, 0.05, 0.30, 0.05, 0.20])
    assert human_likeness(fde, p, k=3) == 3.0              # top 3: entries 0, 2, 4
    assert human_likeness(fde, p, k=1) == 5.0
    assert human_likeness(fde, p, k=5) == 0.5
    assert top1_fde(fde, p) == 5.0
    assert top1_ade(fde * 0.5, p) == 2.5


def test_human_likeness_batched_and_masked() -> None:
    rng = np.random.default_rng(0)
    fde = rng.uniform(0, 10, (50, 31))
    p = rng.dirichlet(np.ones(31), 50)
    mask = rng.random((50, 31)) > 0.2
    hl = human_likeness(fde, p, k=3, mask=mask)
    for s in range(50):                                     # per-scene reference
        idx = np.flatnonzero(mask[s])
        top = idx[np.argsort(-p[s, idx], kind="stable")[:3]]
        assert hl[s] == pytest.approx(fde[s, top].min())
    # an entry masked out never counts, even if most probable and perfect
    f = np.array([0.0, 2.0, 3.0, 4.0])
    pr = np.array([0.9, 0.05, 0.03, 0.02])
    assert human_likeness(f, pr, k=3, mask=np.array([False, True, True, True])) == 2.0
    # fewer valid entries than k: min over the valid ones; none valid: NaN
    assert human_likeness(f, pr, k=3, mask=np.array([False, False, False, True])) == 4.0
    assert np.isnan(human_likeness(f, pr, mask=np.zeros(4, bool)))


def test_demo_log_likelihood() -> None:
    p = np.array([[0.5, 0.25, 0.25], [0.1, 0.1, 0.8]])
    np.testing.assert_allclose(demo_log_likelihood(p, [1, 2]), np.log([0.25, 0.8]))
    assert demo_log_likelihood(p[0], 0) == pytest.approx(np.log(0.5))
    assert np.isfinite(demo_log_likelihood(np.array([1.0, 0.0]), 1))


def test_mean_std_ci_t_distribution() -> None:
    v = np.array([2.1, 1.9, 2.5, 2.0, 2.4, np.nan])
    s = mean_std_ci(v)
    x = v[:-1]
    assert s["n"] == 5 and s["mean"] == pytest.approx(x.mean()) and s["std"] == pytest.approx(x.std(ddof=1))
    lo, hi = stats.t.interval(0.95, 4, loc=x.mean(), scale=stats.sem(x))
    assert s["ci_low"] == pytest.approx(lo) and s["ci_high"] == pytest.approx(hi)
    one = mean_std_ci([3.0])
    assert one["mean"] == 3.0 and np.isnan(one["std"])


def test_paired_t_test_detects_difference() -> None:
    rng = np.random.default_rng(1)
    base = rng.normal(2.5, 0.5, 100)
    better = base - 0.6 + rng.normal(0, 0.2, 100)
    r = paired_t_test(better, base)
    assert r["p"] < 1e-3 and r["t"] < 0 and r["n"] == 100
    assert r["mean_diff"] == pytest.approx(np.mean(better - base))
    same = paired_t_test(base + rng.normal(0, 0.2, 100), base)
    assert same["p"] > 1e-3
    a = better.copy()
    a[3] = np.nan
    assert paired_t_test(a, base)["n"] == 99
