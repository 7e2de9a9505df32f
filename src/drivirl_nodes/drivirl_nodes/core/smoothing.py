"""Causal (one-sided) Savitzky-Golay smoothing: every sample from data up to its own time.

The centred 2 s filter of ``tracks`` fits a cubic over [t - 1 s, t + 1 s], so a scene's initial
state at t0 uses 1 s of the future the planner is supposed to predict. The causal filter fits
the same polynomial over the past window [t - 2 s, t] and evaluates it (and its derivatives) at
t. Near the start of a run fewer past samples exist: the window is what is available, and the
order drops so that the fit stays over-determined (order <= (samples - 1) // 3, at least 1 with
two samples); with a single sample the velocity and acceleration are unknown and set to 0 (the
``history_samples`` counted here say how many samples each estimate used).
"""
from __future__ import annotations

from enum import StrEnum

import numpy as np
from scipy.signal import savgol_coeffs


class Smoothing(StrEnum):
    """Which filter turns positions into states."""

    CENTRED = "centred"      # the reference's 2 s window centred on t (uses 1 s of future)
    CAUSAL = "causal"        # a 2 s window ending at t (no look-ahead)


def _order_for(samples: int, order: int) -> int:
    if samples <= 1:
        return 0
    return int(min(order, max(1, (samples - 1) // 3)))


def _coeffs(samples: int, order: int, dt_s: float) -> np.ndarray:
    """(3, samples) dot-product weights: position, d/dt and d2/dt2 at the window's last sample."""
    out = np.zeros((3, samples))
    if samples == 1:
        out[0, 0] = 1.0
        return out
    o = _order_for(samples, order)
    for d in range(min(o, 2) + 1):          # derivatives above the order are 0
        out[d] = savgol_coeffs(samples, o, deriv=d, delta=dt_s, pos=samples - 1, use="dot")
    return out


def causal_savgol_runs(values: np.ndarray, starts: np.ndarray, ends: np.ndarray, window: int,
                       order: int, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-sided SG filter of every run of ``values`` (R, C): (smoothed, d/dt, d2/dt2).

    Same signature as ``tracks._savgol_runs``; row i of a run uses rows max(start, i - window
    + 1) .. i only.
    """
    R = values.shape[0]
    out = [np.zeros_like(values, dtype=float) for _ in range(3)]
    if R == 0:
        return out[0], out[1], out[2]
    run_of = np.repeat(np.arange(starts.shape[0]), ends - starts)
    pos = np.arange(R) - starts[run_of]                     # samples before row i in its run
    full = pos >= window - 1
    if full.any():
        c = _coeffs(window, order, dt_s)
        rows = np.flatnonzero(full)
        idx = rows[:, None] - (window - 1) + np.arange(window)   # (n, window), inside the run
        for d in range(3):
            out[d][rows] = np.einsum("w,nwc->nc", c[d], values[idx])
    for p in range(min(window - 1, int(pos.max()) + 1)):
        rows = np.flatnonzero(pos == p)
        if rows.size == 0:
            continue
        n = p + 1
        c = _coeffs(n, order, dt_s)
        idx = rows[:, None] - p + np.arange(n)
        for d in range(3):
            out[d][rows] = np.einsum("w,nwc->nc", c[d], values[idx])
    return out[0], out[1], out[2]


def history_samples(starts: np.ndarray, ends: np.ndarray, window: int) -> np.ndarray:
    """(R,) number of samples the causal estimate of each row used (1 .. window)."""
    run_of = np.repeat(np.arange(starts.shape[0]), ends - starts)
    pos = np.arange(run_of.shape[0]) - starts[run_of]
    return np.minimum(pos + 1, window)
