"""Compiled stages of the planner's prediction (``core.prediction``): who is observed now and
their state, and the forecast bounded by the observed braking and drift, each in one call.

The planning cycle predicts its neighbours every cycle; in NumPy that was some forty small
array operations around the forecaster (a few microseconds each, more than the arithmetic).
These kernels are those operations scalar by scalar, in the same order (arithmetic and
comparisons only: the same bits); what uses a transcendental function stays in NumPy.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .forecasting import _finite_or_max, forecast_kernel

BRAKING_MPS2 = 0.5     # an observed deceleration beyond this is extrapolated
DRIFT_MPS, DRIFT_S = 0.3, 2.0   # an observed lateral speed beyond this goes on this long

# forecast_bounded's status: the first non-finite input of the forecast (x, y, vx, length, v0)
FORECAST_INPUTS = ("x", "y", "vx", "length", "v0")
FINITE = -1


@njit(cache=True, nogil=True)
def observed_kernel(present, nx, ny, nvx, nvy, ax0, has_ax0, overridden, start_x, ex, ahead,
                    behind, keep, now) -> int:
    """``prediction.observed_now`` and the kept vehicles' state now: keep (N,) the neighbours
    logged present at step 0 with a finite x, or overridden (at ``start_x``), at most
    ``ahead`` [m] ahead of the ego's x ``ex`` and ``behind`` behind it; now (5, N), the first
    K columns: x, y, vx, vy of the log's step 0 and the acceleration ax0 (0 when unknown), as
    np.nan_to_num makes them. Returns K."""
    K = 0
    for i in range(present.shape[0]):
        p = present[i, 0] and math.isfinite(nx[i, 0])
        x0 = nx[i, 0] if p else math.nan
        if overridden[i]:
            p, x0 = True, start_x[i]
        keep[i] = p and x0 - ex <= ahead and ex - x0 <= behind
        if keep[i]:
            now[0, K], now[1, K] = _finite_or_max(nx[i, 0]), _finite_or_max(ny[i, 0])
            now[2, K], now[3, K] = _finite_or_max(nvx[i, 0]), _finite_or_max(nvy[i, 0])
            now[4, K] = _finite_or_max(ax0[i]) if has_ax0 else 0.0
            K += 1
    return K


@njit(cache=True, inline="always")
def _maximum(a, b):
    """np.maximum of two values: NaN propagates; of equal values the second."""
    return a if (a > b or a != a) else b


@njit(cache=True, nogil=True)
def forecast_bounded(x0, y0, vx0, vy0, ax0, length, ego_x, ego_y, ego_vx, ego_length, idm,
                     lanes, ip, mp, dt, n_lc, period, scan_up_to, X, Y, V, VY) -> int:
    """The kept neighbours' forecast (X, Y, V, VY (K, S+1)) from their state now (x0, y0,
    vx0, vy0, ax0; v = max(vx0, 0)): IDM+MOBIL when ``idm`` (from speed max(v, 0), desired
    speed v + max(ax0, 0) S dt: the observed acceleration carried over the horizon; the ego a
    fixed vehicle at constant velocity ``ego_vx`` from (ego_x, ego_y)) or constant velocity
    (the maxima as np.maximum takes them); then capped by braking on from v at an observed
    deceleration beyond BRAKING_MPS2 to a stop, and drifting on for DRIFT_S at an observed
    lateral speed beyond DRIFT_MPS where the forecast keeps the lateral position. Returns
    FINITE, or the index in FORECAST_INPUTS of the first non-finite forecast input (nothing
    forecast then)."""
    n, S1 = x0.shape[0], X.shape[1]
    steps = S1 - 1
    v = np.empty(n)
    for i in range(n):
        v[i] = _maximum(vx0[i], 0.0)
    if idm:
        v_init, v_des = np.empty(n), np.empty(n)
        for i in range(n):
            v_init[i] = _maximum(v[i], 0.0)
            v_des[i] = v[i] + _maximum(ax0[i], 0.0) * steps * dt
        for what, a in enumerate((x0, y0, v_init, length, v_des)):
            for i in range(n):
                if not math.isfinite(a[i]):
                    return what
        fx, fy, fv = np.empty((1, S1)), np.empty((1, S1)), np.empty((1, S1))
        fp = np.empty((1, S1), np.bool_)
        for k in range(S1):
            fx[0, k] = ego_x + ego_vx * (k * dt)
            fy[0, k], fv[0, k] = ego_y, ego_vx
            fp[0, k] = math.isfinite(fx[0, k]) and math.isfinite(fy[0, k])
        flen = np.empty(1)
        flen[0] = ego_length
        lane, n_changes = np.empty((n, S1), np.int64), np.zeros(n, np.int64)
        forecast_kernel(x0, y0, v_init, v_des, length, np.zeros(n, np.bool_), True, fx, fy, fv,
                        fp, flen, lanes, ip, mp, dt, n_lc, period, True, scan_up_to, X, Y, V,
                        VY, lane, n_changes)
    else:
        for i in range(n):
            for k in range(S1):
                X[i, k] = x0[i] + vx0[i] * (k * dt)
                Y[i, k], V[i, k], VY[i, k] = y0[i], vx0[i], 0.0
    for i in range(n):
        if ax0[i] < -BRAKING_MPS2:                      # braking on to a stop
            b = -ax0[i]
            t_stop = v[i] / b
            for k in range(S1):
                t = k * dt
                tt = min(t, t_stop)
                xb = x0[i] + v[i] * tt - 0.5 * b * tt * tt
                if xb < X[i, k]:
                    X[i, k], V[i, k] = xb, max(v[i] - b * t, 0.0)
        if abs(vy0[i]) > DRIFT_MPS and abs(Y[i, steps] - Y[i, 0]) < 0.1:   # drifting on
            y_start = Y[i, 0]
            for k in range(S1):
                t = k * dt
                Y[i, k] = y_start + vy0[i] * min(t, DRIFT_S)
                VY[i, k] = vy0[i] if t < DRIFT_S else 0.0
    return FINITE
