"""Evaluation metrics: human likeness (HL), top-1 FDE/ADE, demonstration log-likelihood, stats.

Arrays are (M,) for one scene or (S, M) for S scenes (entries along the last axis); ``mask``
marks the valid entries (padding False). HL = min FDE over the k most probable valid entries.
"""
from __future__ import annotations

import numpy as np


def _masked(values: np.ndarray, probs: np.ndarray, mask: np.ndarray | None):
    v = np.asarray(values, float)
    p = np.asarray(probs, float)
    m = np.ones(p.shape, bool) if mask is None else np.asarray(mask, bool)
    return np.atleast_2d(v), np.atleast_2d(p), np.atleast_2d(m), v.ndim == 1


def human_likeness(fde: np.ndarray, probs: np.ndarray, k: int = 3,
                   mask: np.ndarray | None = None) -> np.ndarray | float:
    """Min FDE [m] over the k most probable valid entries (fewer if fewer are valid)."""
    v, p, m, single = _masked(fde, probs, mask)
    score = np.where(m, p, -np.inf)
    order = np.argsort(-score, axis=-1, kind="stable")[:, :k]
    top_v = np.take_along_axis(v, order, axis=-1)
    top_ok = np.take_along_axis(m, order, axis=-1)
    hl = np.min(np.where(top_ok, top_v, np.inf), axis=-1)
    hl = np.where(np.isfinite(hl), hl, np.nan)
    return float(hl[0]) if single else hl


def top1_fde(fde: np.ndarray, probs: np.ndarray, mask: np.ndarray | None = None):
    """FDE [m] of the most probable valid entry."""
    return human_likeness(fde, probs, k=1, mask=mask)


def top1_ade(ade: np.ndarray, probs: np.ndarray, mask: np.ndarray | None = None):
    """ADE [m] of the most probable valid entry."""
    return human_likeness(ade, probs, k=1, mask=mask)


def demo_log_likelihood(probs: np.ndarray, human_index: np.ndarray | int) -> np.ndarray | float:
    """log P(human) per scene (probabilities from a softmax that includes the human entry)."""
    p = np.asarray(probs, float)
    if p.ndim == 1:
        return float(np.log(max(p[int(human_index)], 1e-300)))
    hi = np.asarray(human_index, int)
    return np.log(np.maximum(p[np.arange(p.shape[0]), hi], 1e-300))


def mean_std_ci(values: np.ndarray, confidence: float = 0.95) -> dict:
    """n, mean, std (ddof 1) and the t-distribution confidence interval of the mean (NaN ignored)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    mean = float(v.mean()) if n else float("nan")
    std = float(v.std(ddof=1)) if n > 1 else float("nan")
    if n > 1:
        # deferred on purpose: scipy.stats costs ~1 s of CPU to import and every planner and
        # forecaster node imports this module for human likeness, never for these statistics
        from scipy import stats

        half = float(stats.t.ppf(0.5 + confidence / 2.0, n - 1) * std / np.sqrt(n))
    else:
        half = float("nan")
    return {"n": n, "mean": mean, "std": std, "ci_low": mean - half, "ci_high": mean + half,
            "confidence": confidence}


def paired_t_test(a: np.ndarray, b: np.ndarray) -> dict:
    """Paired t-test of a vs b (pairs with a NaN dropped): t, p (two-sided), n, mean difference."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    from scipy import stats  # deferred on purpose: see mean_std_ci

    res = stats.ttest_rel(a[ok], b[ok])
    return {"t": float(res.statistic), "p": float(res.pvalue), "n": int(ok.sum()),
            "mean_diff": float(np.mean(a[ok] - b[ok])) if ok.any() else float("nan")}
