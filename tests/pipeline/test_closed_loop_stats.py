"""The closed-loop report's statistics against values known by hand."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.pipeline.closed_loop_stats import (
    binomial_rate,
    bootstrap_mean,
    paired_wilcoxon,
)


def test_exact_binomial_interval_of_a_rare_event():
    zero = binomial_rate(np.zeros(20))
    assert zero.mean == 0.0 and zero.low == 0.0
    assert zero.high == pytest.approx(1 - 0.025 ** (1 / 20))    # 0.168: 0/20 allows 17 %
    one = binomial_rate(np.r_[np.ones(1), np.zeros(51), np.nan])  # NaN: a missing run
    assert one.n == 52 and one.mean == pytest.approx(1 / 52)
    assert one.low < 1 / 52 < one.high < 0.11


def test_bootstrap_interval_is_seeded_and_covers_the_mean():
    v = np.r_[np.arange(10.0), np.inf]                  # inf (no leader) is not a value
    a, b = bootstrap_mean(v), bootstrap_mean(v)
    assert a == b and a.n == 10 and a.mean == 4.5 and a.median == 4.5
    assert 2.5 < a.low < 4.5 < a.high < 6.5
    same = bootstrap_mean(np.full(7, 3.0))
    assert same.low == same.high == 3.0
    assert bootstrap_mean([]).n == 0


def test_paired_wilcoxon():
    a = np.arange(1.0, 13.0)
    t = paired_wilcoxon(a, a + 1.0)                     # a lower on every ego
    assert t.n == 12 and t.a_lower == 12 and t.median_diff == -1.0
    assert t.p < 0.001
    assert np.isnan(paired_wilcoxon(a, a).p)            # no difference: no test
    mixed = paired_wilcoxon(np.r_[a, np.nan], np.r_[a[::-1], 5.0])
    assert mixed.n == 12 and mixed.p > 0.5
