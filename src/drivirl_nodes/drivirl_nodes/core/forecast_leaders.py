"""The forecaster's leader and follower search (``core.forecasting``): a scan of the population,
or a walk along the population sorted by x; both find the same vehicles, to the bit.

IDM needs every simulated vehicle's leader at every step and MOBIL its leader and follower in
three lanes at every decision: a scan visits the whole population each time (all pairs, most
of a forecast's cost with tens of vehicles). With the population sorted by (x, index) once per
step (an insertion sort of the last step's order, linear when the order barely changes), the
leader is the first vehicle in the band walking forward from the vehicle, the follower the
first walking backward: a few vehicles instead of all. Ties are those of the scan (the closest
by the computed distance, the lowest index among equal distances).
"""
from __future__ import annotations

import math

from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)

# up to this many simulated vehicles, the scan (sorting the whole population costs more)
SCAN_UP_TO = 4


@njit(cache=True, nogil=True)
def leader_follower(i, c, half_w, px, py, plen, pres, also):
    """(leader, follower, lead gap, follow gap) of vehicle i in the lane band centred on c.

    Vehicle j is in the band when |y_j - c| <= half_w or its second lane ``also[j]`` (NaN: none)
    is within half_w of c; absent vehicles and i itself never count. The leader is the closest
    one with x_j > x_i (equal x: the higher index leads), the follower the closest behind
    (``core.idm.neighbours_in_lanes``). Gaps are bumper to bumper [m], inf where none; -1: none.
    """
    lead = fol = -1
    d_lead = d_fol = math.inf
    if math.isfinite(c):
        for j in range(px.size):
            if j == i or not pres[j]:
                continue
            if not (abs(py[j] - c) <= half_w or abs(also[j] - c) <= half_w):
                continue
            dx = px[j] - px[i]
            if dx > 0.0 or (dx == 0.0 and j > i):
                if dx < d_lead:
                    d_lead, lead = dx, j
            elif -dx < d_fol:
                d_fol, fol = -dx, j
    lead_gap = d_lead - 0.5 * plen[i] - 0.5 * plen[lead] if lead >= 0 else math.inf
    fol_gap = d_fol - 0.5 * plen[i] - 0.5 * plen[fol] if fol >= 0 else math.inf
    return lead, fol, lead_gap, fol_gap


@njit(cache=True, inline="always")
def _before(a, b, px, pres) -> bool:
    """Vehicle a sorts before b: present ones first, by (x, index); absent ones by index."""
    if pres[a] != pres[b]:
        return pres[a]
    if not pres[a]:
        return a < b
    return px[a] < px[b] or (px[a] == px[b] and a < b)


@njit(cache=True, inline="always")
def sort_population(order, pos, px, pres) -> int:
    """Insertion sort of ``order`` (a permutation of the population, last step's order) by
    ``_before``; pos[j]: where vehicle j stands in it. Returns the number present (they come
    first)."""
    n = order.size
    for a in range(1, n):
        c = order[a]
        b = a - 1
        while b >= 0 and _before(c, order[b], px, pres):
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = c
    n_present = 0
    for a in range(n):
        pos[order[a]] = a
        if pres[order[a]]:
            n_present += 1
    return n_present


@njit(cache=True, inline="always")
def _in_band(j, c, half_w, py, also) -> bool:
    return abs(py[j] - c) <= half_w or abs(also[j] - c) <= half_w


@njit(cache=True, inline="always")
def leader_follower_sorted(i, c, half_w, px, py, plen, pres, also, order, pos, n_present,
                           follower):
    """``leader_follower`` by the walk along the sorted population (``sort_population`` of
    this state; vehicle i present); the follower only when ``follower`` (else -1, inf).

    Along the walk the computed distance never decreases (rounding is monotone), so the first
    vehicle in the band is the closest; the walk goes on over equal distances for the lowest
    index, as the scan's strict comparison keeps it."""
    lead = fol = -1
    d_lead = d_fol = math.inf
    if math.isfinite(c):
        xi = px[i]
        for a in range(pos[i] + 1, n_present):
            j = order[a]
            dx = px[j] - xi
            if lead >= 0 and dx != d_lead:
                break
            if _in_band(j, c, half_w, py, also) and (lead < 0 or j < lead):
                d_lead, lead = dx, j
        if follower:
            for a in range(pos[i] - 1, -1, -1):
                j = order[a]
                d = -(px[j] - xi)
                if fol >= 0 and d != d_fol:
                    break
                if _in_band(j, c, half_w, py, also) and (fol < 0 or j < fol):
                    d_fol, fol = d, j
    lead_gap = d_lead - 0.5 * plen[i] - 0.5 * plen[lead] if lead >= 0 else math.inf
    fol_gap = d_fol - 0.5 * plen[i] - 0.5 * plen[fol] if fol >= 0 else math.inf
    return lead, fol, lead_gap, fol_gap


@njit(cache=True, inline="always")
def neighbours_of(i, c, half_w, px, py, plen, pres, also, order, pos, n_present, follower):
    """(leader, follower, lead gap, follow gap) of vehicle i: the walk when the population is
    sorted (``n_present`` >= 0) and i is present, else the scan."""
    if n_present >= 0 and pres[i]:
        return leader_follower_sorted(i, c, half_w, px, py, plen, pres, also, order, pos,
                                      n_present, follower)
    return leader_follower(i, c, half_w, px, py, plen, pres, also)
