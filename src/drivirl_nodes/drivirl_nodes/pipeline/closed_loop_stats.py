"""The statistics of the closed-loop report: 95 % intervals over egos and paired tests.

Every ego drives once per driver model, so drivers are compared on the same egos: intervals
are a percentile bootstrap over egos (seeded: the report is reproducible), rates of rare events
also get the exact binomial (Clopper-Pearson) interval (a bootstrap of 0 events out of 50 is
[0, 0], which says nothing), and differences are paired Wilcoxon signed-rank tests per ego.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats

BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Interval:
    """A mean (or rate) over egos with its 95 % interval; n: egos with a finite value."""

    n: int
    mean: float
    low: float
    high: float
    median: float = float("nan")


@dataclass(frozen=True)
class PairedTest:
    """a vs b on the egos where both are finite: median and mean of a - b, the Wilcoxon
    signed-rank p (two-sided; NaN when every difference is 0 or n < 2), and how often a < b."""

    n: int
    median_diff: float
    mean_diff: float
    p: float
    a_lower: int


def bootstrap_mean(values, resamples: int = BOOTSTRAP_RESAMPLES,
                   seed: int = BOOTSTRAP_SEED) -> Interval:
    """Mean and percentile-bootstrap 95 % interval over the finite values."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return Interval(0, float("nan"), float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, (resamples, v.size))].mean(axis=1)
    a = (1.0 - CONFIDENCE) / 2 * 100
    lo, hi = np.percentile(means, [a, 100 - a])
    return Interval(int(v.size), float(v.mean()), float(lo), float(hi), float(np.median(v)))


def binomial_rate(values) -> Interval:
    """The rate of 1s among the finite 0/1 values, with the exact Clopper-Pearson interval."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return Interval(0, float("nan"), float("nan"), float("nan"))
    k = int(np.count_nonzero(v > 0.5))
    ci = stats.binomtest(k, int(v.size)).proportion_ci(CONFIDENCE, method="exact")
    return Interval(int(v.size), k / v.size, float(ci.low), float(ci.high), float(np.median(v)))


def paired_wilcoxon(a, b) -> PairedTest:
    """a vs b per ego (see PairedTest)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    n = int(d.size)
    if n == 0:
        return PairedTest(0, float("nan"), float("nan"), float("nan"), 0)
    p = float("nan")
    if n >= 2 and np.any(d != 0):
        p = float(stats.wilcoxon(a[ok], b[ok]).pvalue)
    return PairedTest(n, float(np.median(d)), float(d.mean()), p, int(np.count_nonzero(d < 0)))
