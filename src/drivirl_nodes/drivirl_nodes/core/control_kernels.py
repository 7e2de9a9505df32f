"""Compiled ego motion (docs/method.md §7.2, §7.3): the cascaded proportional controller on the
time-indexed reference and the kinematic bicycle it drives, one explicit-Euler step."""
from __future__ import annotations

import math

from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)

TWO_PI = 2 * math.pi


@njit(cache=True, inline="always")
def wrap_angle(d):
    """(d + pi) % (2 pi) - pi, the same bits, without the floating modulo where d + pi is
    already in [0, 2 pi) (there the modulo returns its argument)."""
    q = d + math.pi
    if not (0.0 <= q < TWO_PI):
        q = q % TWO_PI
    return q - math.pi


@njit(cache=True, inline="always")
def ego_step(x, y, h, cos_h, v, x_ref_prev, x_ref, y_ref, wheelbase, p):
    """One explicit-Euler step: lateral v_cmd -> heading reference (clipped) -> heading rate ->
    steering (clipped) (``p.lookahead_min`` > 0, the driving controller: the heading reference
    looks at the lateral error from at least that distance ahead, so it stays small at low
    speed); a = K_v (v_ref - v), v_ref the reference's speed. ``cos_h``: cos(h), which the
    caller has at hand (the ego's speed along x). Returns the new (x, y, heading, speed), the
    (acceleration, steering) applied and sin(h) (for the caller's safety checks)."""
    vs = max(v, p.v_min)
    if p.lookahead_min > 0.0:        # pursuit of a point max(v / K_lat, minimum) ahead
        h_ref = math.atan((y_ref - y) / max(vs / p.k_lateral, p.lookahead_min))
    else:
        v_lat = p.k_lateral * (y_ref - y)
        h_ref = math.asin(min(max(v_lat / vs, -1.0), 1.0))
    h_ref = min(max(h_ref, -p.heading_ref_max), p.heading_ref_max)
    h_err = wrap_angle(h_ref - h)
    heading_rate = p.k_heading * h_err
    steer = min(max(math.atan(wheelbase * heading_rate / vs), -p.steer_max), p.steer_max)
    a = p.k_speed * ((x_ref - x_ref_prev) / p.dt - v)
    if v > p.v_max:
        a = min(a, p.v_max - v)
    sin_h = math.sin(h)
    return (x + v * cos_h * p.dt, y + v * sin_h * p.dt,
            h + v * math.tan(steer) / wheelbase * p.dt, v + a * p.dt, a, steer, sin_h)
