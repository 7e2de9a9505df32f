"""The driving planner's compiled scoring after the rollout: the safety checks and the
gap-limited speed in one call (``core.planner``).

Each stage is the kernel its own module defines (``safety.assess_kernel``,
``feature_kernels.gap_limited_kernel``), called here from compiled code on the rollout's own
output arrays: a planning cycle pays one dispatch and none of the array plumbing between them
(the Rollout, views, conversions, the neighbours' speeds), the same bits. The rollout itself
stays its own call (``kernels.rollout_all``): its machine code is then the one the paper's
cycle and the training buffers run too (compiled into this kernel it would be a second copy,
compiled and cached twice). What needs a transcendental function NumPy computes with its own
vector code (the neighbours' headings, THW's logarithm) stays in NumPy: its bits differ from
the C library's.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .feature_kernels import gap_limited_kernel
from .safety import SafetyConfig, assess_kernel, kernel_thresholds, select_kernel
from .traits import JAM_SPACING_M


def packed_thresholds(config: SafetyConfig, dt_s: float) -> np.ndarray:
    """``safety.kernel_thresholds`` as one read-only float array (its two step counts are
    small integers, exact as floats; ``scored_checks`` casts them back): one argument
    instead of ten, made once for the last (config, dt) asked. A change of that tuple's
    layout is refused here rather than read wrongly."""
    last = _LAST_THRESHOLDS
    if last and last[0] is config and last[1] == dt_s:
        return last[2]
    values = kernel_thresholds(config, dt_s)
    if len(values) != 10 or [i for i, v in enumerate(values) if isinstance(v, int)] != [3, 7]:
        raise TypeError("safety.kernel_thresholds changed its layout: update "
                        "planner_kernels.scored_checks")
    out = np.array(values, dtype=np.float64)
    out.flags.writeable = False
    _LAST_THRESHOLDS[:] = [config, dt_s, out]
    return out


_LAST_THRESHOLDS: list = []      # [config, dt_s, packed]


@njit(cache=True, nogil=True)
def scored_checks(ego0, present, nx, ny, nvx, nvy, nb_size, lanes, E, events, safety, heading,
                  x_lo, x_hi, th, at_fault, offroad, deficit, merge, blamed, gap, half_lane,
                  headway, v_gap, tolerance, by_judge, allowed) -> int:
    """After ``kernels.rollout_all`` (its arguments ego0 .. lanes, outputs E and events; not
    recording the neighbours) of the candidates among the predicted neighbours (nx, ny, nvx,
    nvy, present (N, >= S+1)): when ``safety``, the safety layer's checks (``safety.assess``
    on the predicted scene: its neighbours shared by every candidate, the ego's heading
    cosines and sines E[6:8] the rollout's; ``heading`` (N, S+1) =
    np.arctan2(vy, vx) of it, th: ``kernel_thresholds`` as floats) into at_fault, offroad,
    deficit, merge, blamed (M,) and the allowed set into ``allowed`` (M,)
    (``safety.select_kernel``: deficit ``tolerance`` [m], ``by_judge`` the tier 2 of the
    closed loop's rule; without ``safety`` everything allowed), and, when ``gap``, the
    gap-limited speed (``traits.gap_limited_speed`` at ``headway`` [s]) into v_gap (M, S+1).
    Returns the safety tier."""
    S1, M, N = E.shape[2], E.shape[1], nb_size.shape[1]
    ex, ey = E[0], E[1]
    if safety:
        speed = np.empty((1, N, S1))
        for i in range(N):
            for k in range(S1):       # hypot(x, +-0) is |x| exactly (C99 F.10.4.3)
                speed[0, i, k] = abs(nvx[i, k]) if nvy[i, k] == 0.0 else \
                    math.hypot(nvx[i, k], nvy[i, k])
        collided = np.empty(M, np.bool_)
        for m in range(M):
            collided[m] = events[1, m] != 0
        assess_kernel(ex, ey, E[2], E[3], events[0], collided, events[3],
                      nx[np.newaxis, :, :S1], ny[np.newaxis, :, :S1], speed,
                      heading[np.newaxis, :, :S1], present[np.newaxis, :, :S1], ego0[4],
                      ego0[5], nb_size[0], nb_size[1], lanes, x_lo, x_hi, th[0], th[1], th[2],
                      int(th[3]), th[4], th[5], th[6], int(th[7]), th[8], th[9], at_fault,
                      offroad, deficit, merge, blamed, E[6:8])
        tier = select_kernel(at_fault, offroad, deficit, merge, collided, blamed, tolerance,
                             by_judge, allowed)
    else:
        tier = 0
        for m in range(M):
            allowed[m] = True
    if gap:
        stand = np.empty(N)
        for i in range(N):
            length = nb_size[0, i] if math.isfinite(nb_size[0, i]) else 4.5
            stand[i] = (ego0[4] + length) / 2 + JAM_SPACING_M
        if N > 0:
            gap_limited_kernel(ex, ey, nx[:, :S1], ny[:, :S1], present[:, :S1], stand,
                               half_lane, headway, v_gap)
        else:                                        # nobody ahead
            v_gap[:] = math.inf
    return tier
