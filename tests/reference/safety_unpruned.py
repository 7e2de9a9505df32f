"""The safety layer's checks without the shortcuts of ``safety.assess_kernel`` (every
present neighbour visited at every step, every cosine computed): a plain function, compiled by
the test that compares the two (tests/core/test_safety_prune.py) with the same helpers."""
from __future__ import annotations

import math

import numpy as np

from drivirl_nodes.core.safety import _inside_from, _judged_at_fault, _lane_of


def assess_unpruned(ex, ey, ev, eh, stop, collided, partner, nx, ny, nv, nh, present, L_e,
                    W_e, nlen, nwid, lanes, x_lo, x_hi, d0, tgap, ttc_min, keep_steps, v_still,
                    lat_margin, b_safe, react_steps, v_stopped, tie, at_fault, offroad, deficit,
                    unsafe_merge, blamed):
    """``safety.assess_kernel`` before its lateral prune and cosine bounds. The checks of every
    candidate (ego (M, S+1), neighbours (M, N, S+1), read only
    where present: the rollout's own views, no copies; or (1, N, S+1): the same neighbours
    for every candidate) into at_fault, offroad, deficit, unsafe_merge, blamed (M,)."""
    M, S1 = ex.shape
    N = nx.shape[1]
    has_lanes = lanes.shape[1] > 0
    shared = nx.shape[0] == 1
    half_l, half_w = np.empty(N), np.empty(N)      # the pair's half sizes, as the tests write them
    for i in range(N):
        half_l[i], half_w[i] = (L_e + nlen[i]) / 2, (W_e + nwid[i]) / 2
    for m_e in range(M):
        m = 0 if shared else m_e
        k_end = stop[m_e]
        at_fault[m_e] = False
        blamed[m_e] = False
        if collided[m_e]:
            j, k = partner[m_e], k_end
            c, s = math.cos(eh[m_e, k]), math.sin(eh[m_e, k])
            along = (nx[m, j, k] - ex[m_e, k]) * c + (ny[m, j, k] - ey[m_e, k]) * s
            kb = max(0, k - keep_steps)
            kept = (not has_lanes) or _lane_of(ex[m_e, k], ey[m_e, k], lanes) == \
                _lane_of(ex[m_e, kb], ey[m_e, kb], lanes)
            if ev[m_e, k] < 0.0:                  # reversing: "behind" is where it goes
                along = -along
            judged = _judged_at_fault(m_e, m, j, k, ex, ey, ev, eh, nx, ny, present, L_e,
                                      W_e, lanes, react_steps, v_stopped, tie)
            at_fault[m_e] = not ((along < 0.0 and kept) or abs(ev[m_e, k]) <= v_still) or judged
            blamed[m_e] = judged or (at_fault[m_e] and not along < 0.0)   # a partner not behind
        q0 = _lane_of(ex[m_e, 0], ey[m_e, 0], lanes) if has_lanes else -1
        merge_bad = False
        off = False
        worst = 0.0
        c0, s0 = math.cos(eh[m_e, 0]), math.sin(eh[m_e, 0])
        corner_lane = -1                              # the lane last found holding a corner
        for k in range(1, k_end + 1):
            x, y, h, v = ex[m_e, k], ey[m_e, k], eh[m_e, k], ev[m_e, k]
            c, s = math.cos(h), math.sin(h)
            if has_lanes and not off:
                for a in (-0.5, 0.5):
                    for b in (-0.5, 0.5):
                        cx = x + a * L_e * c - b * W_e * s
                        cy = y + a * L_e * s + b * W_e * c
                        inside, corner_lane = _inside_from(cx, cy, lanes, x_lo, x_hi,
                                                           corner_lane)
                        if not inside:
                            off = True
            merging = has_lanes and q0 >= 0 and _lane_of(x, y, lanes) != q0
            for i in range(N):
                if not present[m, i, k]:
                    continue
                dx, dy = nx[m, i, k] - x, ny[m, i, k] - y
                along = dx * c + dy * s
                lat = abs(-dx * s + dy * c)
                if not blamed[m_e] and abs(along) < half_l[i] and lat < half_w[i] and \
                        abs(v) > v_still:
                    # a box overlap with a neighbour as predicted (not reacting): only a
                    # vehicle that followed the ego in its lane is trusted to brake for it;
                    # whether the closed loop's rule would blame the ego for it is kept apart
                    follower = has_lanes and q0 >= 0 and \
                        (nx[m, i, 0] - ex[m_e, 0]) * c0 + (ny[m, i, 0] - ey[m_e, 0]) * s0 < 0.0 \
                        and _lane_of(nx[m, i, 0], ny[m, i, 0], lanes) == q0
                    if not follower:
                        at_fault[m_e] = True
                        blamed[m_e] = not math.copysign(1.0, v) * along < 0.0 or \
                            _judged_at_fault(m_e, m, i, k, ex, ey, ev, eh, nx, ny, present,
                                             L_e, W_e, lanes, react_steps, v_stopped, tie)
                if lat > half_w[i] + lat_margin:
                    continue
                if along <= 0.0:
                    if merging and not merge_bad:      # the new follower, as predicted
                        gap_r = -along - half_l[i]
                        closing_r = max(nv[m, i, k] * math.cos(nh[m, i, k] - h) - v, 0.0)
                        merge_bad = gap_r < d0 + closing_r * closing_r / (2.0 * b_safe)
                    continue
                gap = along - half_l[i]
                closing = v - nv[m, i, k] * math.cos(nh[m, i, k] - h)
                need = max(d0 + tgap * v, ttc_min * closing)
                worst = max(worst, need - gap)
        offroad[m_e] = off
        deficit[m_e] = worst
        unsafe_merge[m_e] = merge_bad
