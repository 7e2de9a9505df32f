"""Compiled per-step features of the reward (docs/method.md §10): the ego's kinematic terms from
its executed positions and the front/rear risks; the neighbour pass supplies the risks'
inputs and the interaction term (``neighbour_kernels.advance_neighbours``)."""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .kernel_layout import RISK_EPS, RISK_MIN_SPEED_MPS, C, W
from .lane_kernels import nearest_lane


@njit(cache=True, inline="always")
def risk_features(d_front, thw_rear, v):
    """(front, rear) risk: exp(-THW) to the nearest present vehicle ahead (distance d_front,
    the ego's speed v) / of the nearest present vehicle behind (its THW thw_rear; only vehicles
    at >= the minimum speed count) in the ego's band (|dy| < ego width), centre to centre
    (method §10.2); 0 where none or the ego is below the minimum speed."""
    front = 0.0
    if math.isfinite(d_front) and v >= RISK_MIN_SPEED_MPS:
        front = math.exp(-d_front / max(v, RISK_EPS))
    rear = math.exp(-thw_rear) if math.isfinite(thw_rear) else 0.0
    return front, rear


@njit(cache=True, inline="always")
def ego_features(m, k, E, dt_pow, F):
    """The ego's features of step k: |dx/dt|, |d2x/dt2|, |d2y/dt2|, |d3x/dt3| as finite
    differences of the executed positions (0 where a difference needs samples before step 0)."""
    x, y = E[0, m], E[1, m]
    F[m, k, 0] = abs((x[k] - x[k - 1]) / dt_pow[1])
    if k >= 2:
        d2x = (x[k] - x[k - 1]) - (x[k - 1] - x[k - 2])
        d2y = (y[k] - y[k - 1]) - (y[k - 1] - y[k - 2])
        F[m, k, 1] = abs(d2x / dt_pow[2])
        F[m, k, 2] = abs(d2y / dt_pow[2])
        if k >= 3:
            d2x_prev = (x[k - 1] - x[k - 2]) - (x[k - 2] - x[k - 3])
            F[m, k, 3] = abs((d2x - d2x_prev) / dt_pow[3])


# the extended features by their compiled_code (core.feature_registry): max(min(desired,
# gap-limited speed) - speed, 0) summed / at the last executed step only, |speed - flow|,
# max(preferred headway - THW, 0)
SHORTFALL, SHORTFALL_END, FLOW_SPEED, HEADWAY = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def extended_features(F, FS, stop, thw, v_gap, columns, codes, v_desired, v_flow, headway, out,
                      per_step, out_steps):
    """The features of one name tuple in one pass: column j is the rollout kernel's column
    ``columns[j]`` (its sums FS (M, 8), per-step values F (M, S+1, 8)) or, where that is < 0,
    the extended feature ``codes[j]`` from the per-step speed (F column 0), THW to the
    vehicle ahead (thw (M, S+1), inf: none) and the gap-limited speed (v_gap (M, S+1), inf:
    nobody ahead), 0 outside the executed steps 1..stop, summed in
    step order. Into out (M, J) and, when ``per_step``, out_steps (M, S+1, J)."""
    M, S1 = F.shape[0], F.shape[1]
    flow_known = math.isfinite(v_flow)
    for m in range(M):
        for j in range(columns.shape[0]):
            c = columns[j]
            if c >= 0:
                out[m, j] = FS[m, c]
                if per_step:
                    for k in range(S1):
                        out_steps[m, k, j] = F[m, k, c]
                continue
            code = codes[j]
            total = 0.0
            for k in range(S1):
                v = 0.0
                if 1 <= k <= stop[m]:
                    if code == SHORTFALL or (code == SHORTFALL_END and k == stop[m]):
                        v = max(min(v_desired, v_gap[m, k]) - F[m, k, 0], 0.0)
                    elif code == SHORTFALL_END:
                        v = 0.0
                    elif code == FLOW_SPEED:
                        v = abs(F[m, k, 0] - v_flow) if flow_known else 0.0
                    else:
                        v = max(headway - thw[m, k], 0.0)
                total += v
                if per_step:
                    out_steps[m, k, j] = v
            out[m, j] = total


@njit(cache=True, nogil=True)
def gap_limited_kernel(x, y, nx, ny, present, stand, half_lane, headway, out):
    """``traits.gap_limited_speed`` in one pass: per ego state (x, y (M, S+1)) the smallest
    centre distance minus standing spacing ``stand`` (N,) to the present vehicles (nx, ny
    (N, S+1)) ahead within ``half_lane`` of its y, floored at 0, over ``headway``; inf with
    nobody ahead (or a NaN distance, as NumPy's minimum then gives). A vehicle whose y range
    over the steps lies farther than ``half_lane`` (+ a margin far above rounding) from a
    candidate's y range is never within it: it is left out of that candidate's pass (the
    others are visited in index order, the same minimum)."""
    M, S1 = x.shape
    N = nx.shape[0]
    n_lo, n_hi = np.full(N, math.inf), np.full(N, -math.inf)
    for i in range(N):
        for k in range(S1):
            if present[i, k]:
                n_lo[i], n_hi[i] = min(n_lo[i], ny[i, k]), max(n_hi[i], ny[i, k])
    near = np.empty(N, np.int64)
    reach = half_lane + 1e-6
    for m in range(M):
        y_lo, y_hi = math.inf, -math.inf
        for k in range(S1):
            y_lo, y_hi = min(y_lo, y[m, k]), max(y_hi, y[m, k])
        n_near = 0
        for i in range(N):
            if not (n_lo[i] - y_hi > reach or y_lo - n_hi[i] > reach):
                near[n_near] = i
                n_near += 1
        for k in range(S1):
            room, nan = math.inf, False
            for a in range(n_near):
                i = near[a]
                if not present[i, k]:
                    continue
                dx = nx[i, k] - x[m, k]
                if dx > 0.0 and abs(ny[i, k] - y[m, k]) <= half_lane:
                    r = dx - stand[i]
                    if math.isnan(r):
                        nan = True
                    elif r < room:
                        room = r
            out[m, k] = math.inf if (nan or not math.isfinite(room)) else \
                max(room, 0.0) / headway


@njit(cache=True, nogil=True)
def flow_speed_kernel(nx, ny, nv, present, x, y, lanes, road_flow, ahead_m, off_lane_hw_m):
    """``features.lane_flow_speed`` in one call: the median of the speeds nv[:, 0] of the
    vehicles present at step 0 with a finite speed that lie ahead of (x, y) within ahead_m in
    its lane's band (the nearest lane holding x; off every lane: centred on y, half-width
    off_lane_hw_m) or, ``road_flow``, within ahead_m of x in any lane; NaN when none. The
    median as NumPy's: the middle value, or the mean of the two middle ones."""
    q = nearest_lane(x, y, lanes, None)
    c, hw = (lanes[C, q], lanes[W, q] / 2) if q >= 0 else (y, off_lane_hw_m)
    buf = np.empty(nx.shape[0])
    n = 0
    for i in range(nx.shape[0]):
        v = nv[i, 0]
        if not (present[i, 0] and math.isfinite(v)):
            continue
        d = nx[i, 0] - x
        if road_flow:
            ok = abs(d) <= ahead_m
        else:
            ok = abs(ny[i, 0] - c) <= hw and nx[i, 0] > x and d <= ahead_m
        if ok:
            buf[n] = v
            n += 1
    if n == 0:
        return math.nan
    b = np.sort(buf[:n])
    h = n // 2
    return b[h] if n % 2 == 1 else (b[h - 1] + b[h]) / 2.0
