"""MOBIL's lane-change decision of one simulated vehicle of the forecaster (``core.forecasting``),
with the IDM evaluations it needs: the population's helpers (gap, speed, IDM of a vehicle).

A decision asks what changes for the vehicle and its old and new followers; it evaluates only
what the answer depends on: a side whose new follower would have to brake too hard (or with no
room) is refused before its gains are computed, and the vehicle's own acceleration in its lane
is the one the step has already computed for it. The decision is that of evaluating
everything (the same comparisons of the same values).
"""
from __future__ import annotations

import math

from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .forecast_leaders import neighbours_of
from .idm import acceleration as idm_acceleration
from .idm import incentive as mobil_gain


@njit(cache=True, nogil=True)
def gap_between(rear, front, px, plen):
    """Bumper-to-bumper gap [m] from vehicle ``rear`` to vehicle ``front``; inf if either is -1."""
    if rear < 0 or front < 0:
        return math.inf
    return px[front] - px[rear] - 0.5 * (plen[front] + plen[rear])


@njit(cache=True, nogil=True)
def speed_of(j, pv):
    """Speed [m/s] of vehicle j, 0 for none (-1)."""
    return pv[j] if j >= 0 else 0.0


@njit(cache=True, nogil=True)
def idm_of(j, gap, v_lead, pv, pv0, ip):
    """IDM acceleration [m/s^2] of population vehicle j behind a leader at ``gap`` [m] driving
    ``v_lead`` [m/s]; 0 for none (-1)."""
    if j < 0:
        return 0.0
    return idm_acceleration(pv[j], pv0[j], gap, v_lead, ip.a_max, ip.b, ip.tau, ip.s0,
                            ip.delta, ip.a_clip, ip.floor_dynamic_term)


@njit(cache=True, nogil=True)
def mobil_direction(i, own_y, half_w, left_y, right_y, bias_l, bias_r, px, py, pv, pv0, plen,
                    pres, also, order, pos, n_present, a_now, ip, mp):
    """MOBIL decision of vehicle i: +1 left, -1 right, 0 keep (``core.idm.mobil_decide``).

    The incentive (own gain at max(v0, desired_speed_min) + politeness times the followers'
    gains) plus the side's bias must reach the side's threshold; the new follower brakes at most
    b_safe and both new gaps are positive. Of two admissible sides the larger margin wins
    (ties: left). ``a_now``: i's IDM acceleration behind its leader in the band ``own_y``
    (its desired speed pv0[i]), as the step computed it."""
    if not (math.isfinite(left_y) or math.isfinite(right_y)):
        return 0
    v_self = pv[i]
    v0_self = max(pv0[i], mp.desired_speed_min)
    own = False                                  # the own lane's terms, once a side needs them
    a_self_old = a_old_f = a_old_f_pred = 0.0
    direction, best = 0, -math.inf
    for side in range(2):
        side_y = left_y if side == 0 else right_y
        if not math.isfinite(side_y):
            continue
        new_l, new_f, new_l_gap, new_f_gap = neighbours_of(i, side_y, half_w, px, py, plen,
                                                           pres, also, order, pos, n_present,
                                                           True)
        a_new_f_pred = idm_of(new_f, new_f_gap, v_self, pv, pv0, ip)
        if not (a_new_f_pred >= -mp.b_safe and new_l_gap > 0.0 and new_f_gap > 0.0):
            continue                             # not safe
        if not own:
            lead, fol, lead_gap, fol_gap = neighbours_of(i, own_y, half_w, px, py, plen, pres,
                                                         also, order, pos, n_present, True)
            a_self_old = a_now if v0_self == pv0[i] else idm_acceleration(
                v_self, v0_self, lead_gap, speed_of(lead, pv), ip.a_max, ip.b, ip.tau, ip.s0,
                ip.delta, ip.a_clip, ip.floor_dynamic_term)
            a_old_f = idm_of(fol, fol_gap, v_self, pv, pv0, ip)
            a_old_f_pred = idm_of(fol, gap_between(fol, lead, px, plen), speed_of(lead, pv), pv,
                                  pv0, ip)
            own = True
        a_self_new = idm_acceleration(v_self, v0_self, new_l_gap, speed_of(new_l, pv), ip.a_max,
                                      ip.b, ip.tau, ip.s0, ip.delta, ip.a_clip,
                                      ip.floor_dynamic_term)
        a_new_f = idm_of(new_f, gap_between(new_f, new_l, px, plen), speed_of(new_l, pv), pv,
                         pv0, ip)
        gain = mobil_gain(a_self_old, a_self_new, a_new_f, a_new_f_pred, a_old_f, a_old_f_pred,
                          mp.politeness)
        if side == 0:
            margin = (gain + bias_l) - mp.threshold_left
        else:
            margin = (gain + bias_r) - mp.threshold_right
        if margin >= 0.0 and margin > best:
            direction, best = (1 if side == 0 else -1), margin
    return direction
