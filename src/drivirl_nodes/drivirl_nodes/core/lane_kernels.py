"""Compiled lane geometry of the road: lane bands, nearest and side lanes, the box overlap test
and the road's edges (the lane rule of docs/method.md §3.3, §9)."""
from __future__ import annotations

import math

from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .kernel_layout import X_END, X_START, C, W


@njit(cache=True, inline="always")
def boxes_overlap(x1, y1, h1, l1, w1, x2, y2, h2, l2, w2) -> bool:
    """Separating-axis test of two oriented rectangles (full lengths/widths); touching overlaps."""
    dx, dy = x2 - x1, y2 - y1
    c1, s1, c2, s2 = math.cos(h1), math.sin(h1), math.cos(h2), math.sin(h2)
    a1, b1, a2, b2 = l1 / 2, w1 / 2, l2 / 2, w2 / 2
    for ux, uy in ((c1, s1), (-s1, c1), (c2, s2), (-s2, c2)):
        proj_d = abs(dx * ux + dy * uy)
        r1 = a1 * abs(c1 * ux + s1 * uy) + b1 * abs(-s1 * ux + c1 * uy)
        r2 = a2 * abs(c2 * ux + s2 * uy) + b2 * abs(-s2 * ux + c2 * uy)
        if proj_d > r1 + r2:
            return False
    return True


@njit(cache=True, inline="always")
def on_road(x, y, lanes) -> bool:
    """The point lies inside some lane band (x range and |y - centre| <= width / 2)."""
    for q in range(lanes.shape[1]):
        if lanes[X_START, q] <= x <= lanes[X_END, q] and \
                abs(y - lanes[C, q]) <= lanes[W, q] / 2:
            return True
    return False


@njit(cache=True, inline="always")
def nearest_lane(x, y, lanes, among) -> int:
    """Index of the nearest lane (|y - centre|; ties: the first) among those in ``among``
    ((L,) bool, None: all) whose x range holds x; -1: none."""
    best, q_best = math.inf, -1
    for q in range(lanes.shape[1]):
        if (among is None or among[q]) and lanes[X_START, q] <= x <= lanes[X_END, q]:
            d = abs(y - lanes[C, q])
            if d < best:
                best, q_best = d, q
    return q_best


@njit(cache=True, inline="always")
def side_lane(x, own, sign, lanes, among) -> int:
    """The lane next to lane ``own`` on side ``sign`` (+1 left, -1 right) at x among
    ``among``: the closest whose centre is one own-lane width away (within 25 %) and whose x
    range holds x; -1: none."""
    if own < 0:
        return -1
    c_own, w_own = lanes[C, own], lanes[W, own]
    best, q_best = math.inf, -1
    for q in range(lanes.shape[1]):
        if among[q] and lanes[X_START, q] <= x <= lanes[X_END, q]:
            off = abs(lanes[C, q] - c_own - sign * w_own)
            if off <= 0.25 * w_own and off < best:
                best, q_best = off, q
    return q_best


@njit(cache=True, nogil=True)
def lane_neighbours_all(x, y, lanes, among, out):
    """(own, left, right) lane indices of the points (x, y) (n,) into out (3, n): the one
    adjacency rule of ``Road.lane_neighbours``."""
    for i in range(x.size):
        own = nearest_lane(x[i], y[i], lanes, among)
        out[0, i] = own
        out[1, i] = side_lane(x[i], own, 1.0, lanes, among)
        out[2, i] = side_lane(x[i], own, -1.0, lanes, among)


@njit(cache=True, inline="always")
def lane_band(x, y, lanes, default_width, margin):
    """(centre, half-width) of the band of the nearest lane whose x range holds x; outside every
    lane: centred on y with the default width. Half-width = width / 2 + margin."""
    q = nearest_lane(x, y, lanes, None)
    if q < 0:
        return y, default_width / 2.0 + margin
    return lanes[C, q], lanes[W, q] / 2.0 + margin


@njit(cache=True, inline="always")
def off_road(x, y, lanes, x_lo, x_hi) -> bool:
    """The ego centre lies outside every lane band (x clamped to the road's x range, so
    reaching the road's end is not off-road); a road without lanes has no off-road."""
    if lanes.shape[1] == 0:
        return False
    return not on_road(min(max(x, x_lo), x_hi), y, lanes)


@njit(cache=True, inline="always")
def off_road_from(x, y, lanes, x_lo, x_hi, hint):
    """(``off_road``, the lane found holding the point or ``hint``): the lane ``hint`` (the
    last one found, -1: none) is tried first; whether some lane holds the point does not
    depend on the order they are tried in."""
    if lanes.shape[1] == 0:
        return False, hint
    xc = min(max(x, x_lo), x_hi)
    if hint >= 0 and lanes[X_START, hint] <= xc <= lanes[X_END, hint] and \
            abs(y - lanes[C, hint]) <= lanes[W, hint] / 2:
        return False, hint
    for q in range(lanes.shape[1]):
        if lanes[X_START, q] <= xc <= lanes[X_END, q] and abs(y - lanes[C, q]) <= lanes[W, q] / 2:
            return False, q
    return True, hint


@njit(cache=True, inline="always")
def ends_cell(x, x_start, x_end):
    """(lo, hi): the open interval around x that holds no lane end (lane q from x_start[q]
    to x_end[q]), so every lane's x-range test answers at any x in it as at x; (NaN, NaN)
    when x is a lane end. One rule for both lane layouts (``x_cell``, the forecaster's
    ``own_lane_cell``)."""
    lo, hi = -math.inf, math.inf
    for q in range(x_start.size):
        for e in (x_start[q], x_end[q]):
            if e == x:
                return math.nan, math.nan
            if e < x:
                if e > lo:
                    lo = e
            elif e < hi:
                hi = e
    return lo, hi


@njit(cache=True, inline="always")
def x_cell(x, lanes):
    """``ends_cell`` of the kernels' lane table (4, L)."""
    return ends_cell(x, lanes[X_START], lanes[X_END])


@njit(cache=True, nogil=True)
def lane_of_point(x, y, lanes) -> int:
    """``nearest_lane`` of one point among all lanes (``Road.lane_index`` of a scalar)."""
    return nearest_lane(x, y, lanes, None)
