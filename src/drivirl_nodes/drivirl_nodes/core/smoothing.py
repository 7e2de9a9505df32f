"""Causal state estimation: every sample's position, velocity and acceleration from data up to
its own time.

The centred 2 s filter of ``tracks`` fits a cubic over [t - 1 s, t + 1 s], so a scene's initial
state at t0 uses 1 s of the future the planner is supposed to predict. Two causal estimators:

* ``causal_savgol_runs``: the same cubic over the past window [t - 2 s, t], evaluated at t. Its
  acceleration at the window end is noise-dominated (an end-point second derivative of a cubic:
  1.31 m/s^2 RMS against the centred filter on I-80), so most human polynomials built from it
  fail the validity filter. Near the start of a run fewer past samples exist: the window is what
  is available, and the order drops so that the fit stays over-determined (order <=
  (samples - 1) // 3, at least 1 with two samples); with a single sample the velocity and
  acceleration are unknown and set to 0.
* ``causal_kalman_runs`` (the default ``causal`` filter): a forward constant-acceleration Kalman
  filter per axis (state position, velocity, acceleration; white-jerk process noise of spectral
  density q [m^2/s^5]; position measurements with sd r [m]), no smoother pass. q and r are
  chosen on validation data by ``pipeline.state_filter_study`` (``KalmanConfig`` defaults).
  Every run starts with the first position and zero velocity/acceleration under a wide
  covariance; the gains are the same for every run (one measurement per 0.1 s), so the filter
  runs over all runs at once, one step per sample index.

``history_samples`` says how many samples of the run each estimate used; the protocol only
starts scenes with the full 2 s of history.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np


class Smoothing(StrEnum):
    """Which filter turns positions into states."""

    CENTRED = "centred"      # the reference's 2 s window centred on t (uses 1 s of future)
    CAUSAL = "causal"        # data up to t only (no look-ahead): the Kalman filter below


@dataclass(frozen=True)
class KalmanConfig:
    """Noise of the constant-acceleration model, per axis (x longitudinal, y lateral).

    q_*: white-jerk spectral density [m^2/s^5]; r_m: position measurement sd [m]; the initial
    sd of velocity [m/s] and acceleration [m/s^2] at a run's first sample. Defaults: chosen on
    the CommonRoad validation data by ``pipeline.state_filter_study`` (RMS a_x error against the
    centred estimate 1.11 m/s^2 vs 1.93 for the one-sided SG; on I-80, never used in the choice,
    0.80 vs 1.33). The criterion is flat along q / r^2, the ratio that sets the filter's gains.
    """

    q_x: float = 0.03
    q_y: float = 0.01
    r_m: float = 0.01
    v0_sd: float = 20.0
    a0_sd: float = 3.0

    def __post_init__(self) -> None:
        if min(self.q_x, self.q_y, self.r_m, self.v0_sd, self.a0_sd) <= 0:
            raise ValueError("Kalman noise parameters must be > 0")


def _kalman_gains(n: int, q: float, r: float, dt: float, v0_sd: float, a0_sd: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(F (3, 3), K (n, 3)): transition and the gain at each sample index of a run (the same
    for every run: one position measurement per step). K[0] is the first sample's update."""
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q = q * np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6],
                      [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                      [dt ** 3 / 6, dt ** 2 / 2, dt]])
    P = np.diag([r * r, v0_sd ** 2, a0_sd ** 2])       # after the first sample: x = z0
    K = np.zeros((n, 3))
    K[0] = (1.0, 0.0, 0.0)
    for i in range(1, n):                               # Riccati recursion, scalar measurement
        P = F @ P @ F.T + Q
        k = P[:, 0] / (P[0, 0] + r * r)
        P = P - np.outer(k, P[0])
        K[i] = k
        if i > 8 and np.allclose(K[i], K[i - 1], rtol=1e-12, atol=0.0):
            K[i + 1:] = k                               # steady state reached
            break
    return F, K


def causal_kalman_runs(values: np.ndarray, starts: np.ndarray, ends: np.ndarray, dt_s: float,
                       config: KalmanConfig = KalmanConfig()
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward Kalman filter of every run of ``values`` (R, 2: x, y): (position, d/dt, d2/dt2),
    each row from rows start .. i of its run only."""
    R, C = values.shape
    out = [np.zeros((R, C)) for _ in range(3)]
    if R == 0:
        return out[0], out[1], out[2]
    lengths = ends - starts
    n = int(lengths.max())
    for c in range(C):
        q = config.q_x if c == 0 else config.q_y
        F, K = _kalman_gains(n, q, config.r_m, dt_s, config.v0_sd, config.a0_sd)
        state = np.zeros((starts.shape[0], 3))
        state[:, 0] = values[starts, c]
        for d in range(3):
            out[d][starts, c] = state[:, d]
        for i in range(1, n):
            live = np.flatnonzero(lengths > i)
            if live.size == 0:
                break
            rows = starts[live] + i
            pred = state[live] @ F.T
            state[live] = pred + np.outer(values[rows, c] - pred[:, 0], K[i])
            for d in range(3):
                out[d][rows, c] = state[live, d]
    return out[0], out[1], out[2]


def _order_for(samples: int, order: int) -> int:
    if samples <= 1:
        return 0
    return int(min(order, max(1, (samples - 1) // 3)))


def _coeffs(samples: int, order: int, dt_s: float) -> np.ndarray:
    """(3, samples) dot-product weights: position, d/dt and d2/dt2 at the window's last sample."""
    # deferred on purpose: scipy.signal loads scipy.stats (~0.5 s of CPU at import), and only
    # the state filter study uses the one-sided SG filter
    from scipy.signal import savgol_coeffs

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

    Same signature as ``tracks.savgol_runs``; row i of a run uses rows max(start, i - window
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
