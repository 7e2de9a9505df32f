"""Compiled kernels of the planning cycle: the candidates' polynomials, the lane rule, and the
reactive environment rollout with the features.

Plain loops over candidates, steps and vehicles, the model as ``core/environment.py`` and
``core/features.py`` document it, compiled by numba (``cache=True``: compiled once per machine,
then loaded from the on-disk cache; ``fastmath`` off: the results equal the reference's bits;
``nogil`` on the entry kernels: a node's DDS thread keeps receiving while its main thread plans).
The IDM is the one definition in ``core/idm.py``.

Why it is fast: one compiled call per rollout (log, step-0 state, checks and every candidate);
the state crosses the helpers as a few packed 2-D arrays (numba updates a reference count per
array per call, so tuples of many arrays cost more than the arithmetic) and the helpers are
inlined; per-step arrays are time-major (a step reads and writes contiguous rows). A step is
one pass over the neighbours after the overridden ones have moved: replay, record, box test,
the step's features (computed here, while the state is at hand, not re-read from the recorded
arrays) and the list of who needs a leader. Leaders are searched only where they matter: an
overridden vehicle needs its leader for the IDM, a replaying one only when the ego or an
overridden vehicle is ahead in its band closer than the IDM desired gap (else it cannot be
overridden now and replays its log); the override check visits only those. The search keeps
the ego and the neighbours sorted along x (an insertion sort of the last order, linear when
the order barely changes) and walks forward from the follower to the first present vehicle in
its band.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import config as numba_config
from numba import njit

from drivirl_nodes.paths import CACHE_DIR

from .idm import acceleration as idm_acceleration
from .idm import desired_gap as idm_desired_gap

if not numba_config.CACHE_DIR and not os.access(Path(__file__).parent, os.W_OK):
    numba_config.CACHE_DIR = str(CACHE_DIR / "numba")  # the package dir is read-only here

N_FEATURES = 8
RISK_MIN_SPEED_MPS = 1.0   # risks are 0 below this speed (reference, P15)
RISK_EPS = 1e-6


@dataclass(frozen=True)
class WarmUp:
    """What a start-up warm-up did: which kernels, wall time [s] and how many kernel versions
    numba compiled (cold cache) or loaded from its on-disk cache."""

    what: str
    seconds: float
    compiled: int
    loaded: int

    def __str__(self) -> str:
        return (f"{self.what} kernels ready in {self.seconds * 1e3:.0f} ms "
                f"({self.compiled} compiled, {self.loaded} loaded from numba's cache)")


def warm_up_result(what: str, seconds: float, functions) -> WarmUp:
    """The WarmUp of ``functions`` (numba dispatchers) after they have run once."""
    return WarmUp(what, seconds,
                  sum(sum(f.stats.cache_misses.values()) for f in functions),
                  sum(sum(f.stats.cache_hits.values()) for f in functions))


class KernelParams(NamedTuple):
    """The environment configuration as the kernel reads it (SI; see EnvironmentConfig)."""

    dt: float
    k_lateral: float
    heading_ref_max: float
    k_heading: float
    steer_max: float
    k_speed: float
    v_max: float
    v_min: float
    box_scale: float
    lane_margin: float
    reactive: bool
    v0_from_log: bool
    lateral_from_log: bool
    idm_a_max: float
    idm_b: float
    idm_tau: float
    idm_s0: float
    idm_delta: float
    idm_a_clip: float
    idm_floor: bool
    lookahead_min: float = 0.0    # > 0: lateral law atan(e_y / look-ahead), look-ahead >= this


# Row indices of the packed arrays.
C, W, X_START, X_END = 0, 1, 2, 3                       # lanes (4, L)
LX, LY, LV, LH, LC, LHW = 0, 1, 2, 3, 4, 5              # neighbour log (6, S+1, N)
X, Y, V, H, ACC, REC_ACC, V0, HOLD_C, HOLD_HW, BAND_C, BAND_HW = range(11)  # state (11, N)
PRESENT, OVERRIDDEN = 0, 1                              # flags (2, N) and NB (2, M, S+1, N)
GAP, V_LEAD = 0, 1                                      # leaders (2, N)
LENGTH, WIDTH, REACH = 0, 1, 2                          # neighbour sizes (3, N)
EGO_ROWS = 6                                            # E (6, M, S+1): x, y, v, h, a, steer
# WorldStart rows (10, N), the state rows they start: x, y, v, heading, accel, v0, hold, band
START_ROWS = (X, Y, V, H, ACC, V0, HOLD_C, HOLD_HW, BAND_C, BAND_HW)
CARRY_ROWS = (ACC, V0, HOLD_C, HOLD_HW, BAND_C, BAND_HW)   # carry (6, M, N)
# rollout_all's status: 0 ok, else what is non-finite (environment.rollout names it)
OK, BAD_X, BAD_Y, BAD_VX, BAD_VY, BAD_EGO, BAD_START = range(7)


# ---- geometry ---------------------------------------------------------------------------------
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


# ---- candidates: the sampler's polynomials ----------------------------------------------------
@njit(cache=True, inline="always")
def quartic(x0, vx0, ax0, vxe, axe, T, out):
    """Coefficients (5,) into out of x(t) with x(0)=x0, x'(0)=vx0, x''(0)=ax0, x'(T)=vxe,
    x''(T)=axe (free end position; the 2x2 end system in closed form, dv and da the end speed
    and acceleration the head does not reach)."""
    dv = vxe - vx0 - ax0 * T
    da = axe - ax0
    out[0], out[1], out[2] = x0, vx0, ax0 / 2.0
    out[3] = (3.0 * dv - T * da) / (3.0 * T * T)
    out[4] = (T * da - 2.0 * dv) / (4.0 * T * T * T)


@njit(cache=True, inline="always")
def quintic(y0, vy0, ay0, ye, vye, aye, T, out):
    """Coefficients (6,) into out of y(t) matching position, velocity and acceleration at 0
    and T (the 3x3 end system in closed form on the end residuals of the head)."""
    c2 = ay0 / 2.0
    dp = ye - (y0 + vy0 * T + c2 * T * T)
    dv = (vye - (vy0 + 2.0 * c2 * T)) * T
    da = (aye - 2.0 * c2) * T * T
    T3 = T * T * T
    out[0], out[1], out[2] = y0, vy0, c2
    out[3] = (10.0 * dp - 4.0 * dv + 0.5 * da) / T3
    out[4] = (-15.0 * dp + 7.0 * dv - da) / (T3 * T)
    out[5] = (6.0 * dp - 3.0 * dv + 0.5 * da) / (T3 * T * T)


@njit(cache=True, nogil=True)
def quartics(x0, vx0, ax0, vxe, axe, T, out):
    """quartic of every row: arguments (M,), out (M, 5)."""
    for m in range(out.shape[0]):
        quartic(x0[m], vx0[m], ax0[m], vxe[m], axe[m], T[m], out[m])


@njit(cache=True, nogil=True)
def quintics(y0, vy0, ay0, ye, vye, aye, T, out):
    """quintic of every row: arguments (M,), out (M, 6)."""
    for m in range(out.shape[0]):
        quintic(y0[m], vy0[m], ay0[m], ye[m], vye[m], aye[m], T[m], out[m])


@njit(cache=True, inline="always")
def horner(c, t, out, m):
    """Value, first and second derivative of the polynomial c (ascending powers) at the times
    t into out[0, m], out[1, m], out[2, m] (S+1,)."""
    n = c.shape[0]
    for k in range(t.shape[0]):
        tk = t[k]
        p, dp, ddp = c[n - 1], 0.0, 0.0
        for j in range(n - 2, -1, -1):
            ddp = ddp * tk + 2.0 * dp
            dp = dp * tk + p
            p = p * tk + c[j]
        out[0, m, k], out[1, m, k], out[2, m, k] = p, dp, ddp


@njit(cache=True, nogil=True)
def candidate_polynomials(start, ends, T, target_vx, target_y, t, cx, cy, px, py):
    """Every candidate's reference from the ego's start (6,) x, vx, ax, y, vy, ay and the end
    derivatives ends (3,) a_xe, v_ye, a_ye to its target speed and lateral target (M,) at the
    horizon T: coefficients cx (M, 5), cy (M, 6) and the samples at t (S+1,) of x, vx, ax into
    px (3, M, S+1) and y, vy, ay into py."""
    for m in range(target_vx.shape[0]):
        quartic(start[0], start[1], start[2], target_vx[m], ends[0], T, cx[m])
        quintic(start[3], start[4], start[5], target_y[m], ends[1], ends[2], T, cy[m])
        horner(cx[m], t, px, m)
        horner(cy[m], t, py, m)


# ---- ego: cascaded P controller on a kinematic bicycle ----------------------------------------
@njit(cache=True, inline="always")
def ego_step(x, y, h, v, x_ref_prev, x_ref, y_ref, wheelbase, p):
    """One explicit-Euler step: lateral v_cmd -> heading reference (clipped) -> heading rate ->
    steering (clipped) (with ``p.lookahead_min`` > 0 the heading reference looks at the lateral
    error from a look-ahead distance of at least that, so it stays small at low speed); a = K_v (v_ref - v), v_ref the reference's speed. Returns the new
    (x, y, heading, speed) and the (acceleration, steering) applied."""
    vs = max(v, p.v_min)
    if p.lookahead_min > 0.0:        # pursuit of a point max(v / K_lat, minimum) ahead
        h_ref = math.atan((y_ref - y) / max(vs / p.k_lateral, p.lookahead_min))
    else:
        v_lat = p.k_lateral * (y_ref - y)
        h_ref = math.asin(min(max(v_lat / vs, -1.0), 1.0))
    h_ref = min(max(h_ref, -p.heading_ref_max), p.heading_ref_max)
    h_err = (h_ref - h + math.pi) % (2 * math.pi) - math.pi
    heading_rate = p.k_heading * h_err
    steer = min(max(math.atan(wheelbase * heading_rate / vs), -p.steer_max), p.steer_max)
    a = p.k_speed * ((x_ref - x_ref_prev) / p.dt - v)
    if v > p.v_max:
        a = min(a, p.v_max - v)
    return (x + v * math.cos(h) * p.dt, y + v * math.sin(h) * p.dt,
            h + v * math.tan(steer) / wheelbase * p.dt, v + a * p.dt, a, steer)


# ---- the scene: neighbour log and the state at step 0 -----------------------------------------
@njit(cache=True, inline="always")
def log_arrays(S, present, x, y, vx, vy, lanes, default_width, margin, lp, log) -> int:
    """The neighbour log over steps 0..S, time-major (a step reads one row), 0 where absent,
    into lp (S+1, N) and log (6, S+1, N): x, y, vx, heading, lane band centre and half-width
    (the band of the nearest lane, on the continuous road: P12). Inputs (N, >= S+1) as the
    Scene holds them. Returns OK, or which logged value is non-finite where present."""
    for i in range(present.shape[0]):
        for k in range(S + 1):
            lp[k, i] = present[i, k]
            if present[i, k]:
                for bad, a in ((BAD_X, x), (BAD_Y, y), (BAD_VX, vx), (BAD_VY, vy)):
                    if not math.isfinite(a[i, k]):
                        return bad
                log[LX, k, i], log[LY, k, i], log[LV, k, i] = x[i, k], y[i, k], vx[i, k]
                log[LH, k, i] = math.atan2(vy[i, k], vx[i, k])
            else:
                log[LX, k, i] = log[LY, k, i] = log[LV, k, i] = log[LH, k, i] = 0.0
            log[LC, k, i], log[LHW, k, i] = lane_band(log[LX, k, i], log[LY, k, i], lanes,
                                                      default_width, margin)
    return OK


@njit(cache=True, inline="always")
def initial_state(lp, log, start_overridden, start, s0, f0) -> int:
    """The neighbour state at step 0 into s0 (11, N), f0 (2, N): the log's step 0, nobody
    overridden; a closed loop's carried-over vehicles (start_overridden, start (10, N) in
    START_ROWS order) replace theirs. Returns OK or BAD_START (non-finite carried state)."""
    for i in range(s0.shape[1]):
        s0[:, i] = 0.0
        s0[X, i], s0[Y, i], s0[V, i], s0[H, i] = log[LX, 0, i], log[LY, 0, i], log[LV, 0, i], \
            log[LH, 0, i]
        s0[BAND_C, i], s0[BAND_HW, i] = log[LC, 0, i], log[LHW, 0, i]
        f0[PRESENT, i], f0[OVERRIDDEN, i] = lp[0, i], False
        if start_overridden[i]:
            for r in range(len(START_ROWS)):
                if not math.isfinite(start[r, i]):
                    return BAD_START
                s0[START_ROWS[r], i] = start[r, i]
            f0[PRESENT, i], f0[OVERRIDDEN, i] = True, True
    return OK


# ---- neighbours: log replay, IDM once overridden ----------------------------------------------
@njit(cache=True, inline="always")
def record_neighbour(m, k, i, s, f, NF, NB):
    """Write neighbour i's state k of candidate m: x, y, v, heading (NaN where absent), accel,
    present, overridden (time-major: one row per step)."""
    if f[PRESENT, i]:
        NF[0, m, k, i], NF[1, m, k, i], NF[2, m, k, i], NF[3, m, k, i] = \
            s[X, i], s[Y, i], s[V, i], s[H, i]
    else:
        NF[0, m, k, i] = NF[1, m, k, i] = NF[2, m, k, i] = NF[3, m, k, i] = math.nan
    NF[4, m, k, i] = s[REC_ACC, i]
    NB[PRESENT, m, k, i], NB[OVERRIDDEN, m, k, i] = f[PRESENT, i], f[OVERRIDDEN, i]


@njit(cache=True, inline="always")
def advance_neighbours(m, k, p, record, lp, log, s, f, ex, ey, eh, ev, evx, ego_length,
                       ego_width, nb_size, overridden, n_overridden, need, NF, NB, F):
    """Step k-1 -> k: the overridden vehicles move by IDM (acceleration from state k-1;
    lateral: held with their band, or the log's); then one pass over the neighbours: the others
    take log row k; each is recorded when ``record`` (the override check after it only latches
    new overrides, which it records itself), box-tested against the ego's state k, enters the step's
    neighbour features F[m, k, 4:8] (risk_features; the override check changes none of their
    inputs) and, when present and overridden or possibly overridden now (may_be_overridden,
    reactive mode), is listed in need for the leader search. Returns (the first present
    neighbour whose box overlaps the ego's or -1, the number listed in need)."""
    for a in range(n_overridden):
        i = overridden[a]
        v_new = max(s[V, i] + s[ACC, i] * p.dt, 0.0)
        s[REC_ACC, i] = (v_new - s[V, i]) / p.dt
        s[X, i] = s[X, i] + s[V, i] * p.dt
        s[V, i] = v_new
        if p.lateral_from_log and lp[k, i]:
            s[Y, i], s[H, i] = log[LY, k, i], log[LH, k, i]
            s[BAND_C, i], s[BAND_HW, i] = log[LC, k, i], log[LHW, k, i]
        else:
            s[H, i], s[BAND_C, i], s[BAND_HW, i] = 0.0, s[HOLD_C, i], s[HOLD_HW, i]
    hit, n_need = -1, 0
    d_front, thw_rear, interaction = math.inf, math.inf, 0.0
    for i in range(s.shape[1]):
        if not f[OVERRIDDEN, i]:
            s[REC_ACC, i] = 0.0
            s[X, i], s[Y, i], s[V, i], s[H, i] = log[LX, k, i], log[LY, k, i], log[LV, k, i], \
                log[LH, k, i]
            s[BAND_C, i], s[BAND_HW, i] = log[LC, k, i], log[LHW, k, i]
        f[PRESENT, i] = f[OVERRIDDEN, i] or lp[k, i]
        if record:
            record_neighbour(m, k, i, s, f, NF, NB)
        if not f[PRESENT, i]:
            continue
        if hit < 0 and hits_ego(i, ex, ey, eh, ego_length, ego_width, nb_size, s, p.box_scale):
            hit = i
        interaction += max(-s[REC_ACC, i], 0.0)
        if abs(s[Y, i] - ey) < ego_width:
            dx = s[X, i] - ex
            if dx > 0.0:
                d_front = min(d_front, dx)
            elif dx < 0.0 and s[V, i] >= RISK_MIN_SPEED_MPS:
                thw_rear = min(thw_rear, -dx / max(s[V, i], RISK_EPS))
        if p.reactive and (f[OVERRIDDEN, i] or may_be_overridden(
                i, ex, ey, evx, ego_length, nb_size, s, overridden, n_overridden, p)):
            need[n_need] = i
            n_need += 1
    F[m, k, 4], F[m, k, 5] = risk_features(d_front, thw_rear, ev)
    F[m, k, 7] = interaction
    return hit, n_need


@njit(cache=True, inline="always")
def risk_features(d_front, thw_rear, v):
    """(front, rear) risk: exp(-THW) to the nearest present vehicle ahead (distance d_front,
    the ego's speed v) / of the nearest present vehicle behind (its THW thw_rear; only vehicles
    at >= the minimum speed count) in the ego's band (|dy| < ego width), centre to centre
    (P15); 0 where none or the ego is below the minimum speed."""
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


@njit(cache=True, inline="always")
def hits_ego(i, ex, ey, eh, ego_length, ego_width, nb_size, s, box_scale) -> bool:
    """Neighbour i's box overlaps the ego's (a cheap bound first: farther apart than the sum of
    the circumscribed radii is no overlap)."""
    reach = nb_size[REACH, i]
    if abs(s[X, i] - ex) > reach or abs(s[Y, i] - ey) > reach:
        return False
    return boxes_overlap(ex, ey, eh, box_scale * ego_length, box_scale * ego_width,
                         s[X, i], s[Y, i], s[H, i], box_scale * nb_size[LENGTH, i],
                         box_scale * nb_size[WIDTH, i])


@njit(cache=True, inline="always")
def sort_along_x(order, xs):
    """Insertion sort of the columns by (x, column): last step's order is nearly sorted."""
    for a in range(1, order.size):
        c = order[a]
        b = a - 1
        while b >= 0 and (xs[order[b]] > xs[c] or (xs[order[b]] == xs[c] and order[b] > c)):
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = c


@njit(cache=True, inline="always")
def may_be_overridden(i, ex, ey, evx, ego_length, nb_size, s, overridden, n_overridden, p):
    """Some special vehicle (the ego, or one of the n_overridden overridden before this step)
    lies ahead of replaying neighbour i in its band closer than the IDM desired gap: only then
    can i be overridden now (its leader is that vehicle, or a closer one that is not special).
    The gap and desired gap are the very expressions of find_leaders and override_and_idm."""
    c, hw, xi, vi = s[BAND_C, i], s[BAND_HW, i], s[X, i], s[V, i]
    d = ex - xi
    if d > 0.0 and abs(ey - c) <= hw and \
            d - (ego_length + nb_size[LENGTH, i]) / 2 < idm_desired_gap(
                vi, evx, p.idm_a_max, p.idm_b, p.idm_tau, p.idm_s0, p.idm_floor):
        return True
    for a in range(n_overridden):
        j = overridden[a]
        d = s[X, j] - xi
        if d > 0.0 and abs(s[Y, j] - c) <= hw and \
                d - (nb_size[LENGTH, j] + nb_size[LENGTH, i]) / 2 < idm_desired_gap(
                    vi, s[V, j], p.idm_a_max, p.idm_b, p.idm_tau, p.idm_s0, p.idm_floor):
            return True
    return False


@njit(cache=True, inline="always")
def find_leaders(ex, ey, evx, ego_length, nb_size, s, f, order, pos, xy, lead, special, need,
                 n_need):
    """Leader of the neighbours listed in need[:n_need] at this state (advance_neighbours lists
    the overridden vehicles, for their IDM, and the replaying ones that may be overridden now;
    the others replay their log): the nearest present vehicle ahead (centre x larger) whose
    centre lies in the follower's band; column 0 is the ego (it wins ties), column j+1
    neighbour j. lead: bumper gap (inf: none) and leader speed along x; special: the leader is
    the ego or was overridden before this step."""
    n = s.shape[1]
    if n_need == 0:
        return
    xy[0, 0], xy[1, 0] = ex, ey
    for i in range(n):
        xy[0, i + 1], xy[1, i + 1] = s[X, i], s[Y, i]
    sort_along_x(order, xy[0])
    for a in range(n + 1):
        pos[order[a]] = a
    for b in range(n_need):
        i = need[b]
        lead[GAP, i], lead[V_LEAD, i], special[i] = math.inf, 0.0, False
        for a in range(pos[i + 1] + 1, n + 1):
            c = order[a]
            if c > 0 and not f[PRESENT, c - 1]:
                continue
            d = xy[0, c] - s[X, i]
            if d > 0.0 and abs(xy[1, c] - s[BAND_C, i]) <= s[BAND_HW, i]:
                if c == 0:
                    lead[GAP, i] = d - (ego_length + nb_size[LENGTH, i]) / 2
                    lead[V_LEAD, i], special[i] = evx, True
                else:
                    lead[GAP, i] = d - (nb_size[LENGTH, c - 1] + nb_size[LENGTH, i]) / 2
                    lead[V_LEAD, i], special[i] = s[V, c - 1], f[OVERRIDDEN, c - 1]
                break


@njit(cache=True, inline="always")
def override_and_idm(m, k, p, record, lp, log, s, f, lead, special, need, n_need, overridden,
                     n_overridden, NB) -> int:
    """Of the vehicles in need[:n_need]: a replaying, logged-present one is overridden
    (latched, appended to overridden, recorded) when its leader is special and the gap is below
    the IDM desired gap; overridden vehicles get their IDM acceleration (desired speed: the
    logged speed where the log goes on, else the speed at override). The others keep
    acceleration 0. Returns the new number of overridden vehicles."""
    for b in range(n_need):
        i = need[b]
        gap, v_lead = lead[GAP, i], lead[V_LEAD, i]
        if not f[OVERRIDDEN, i] and lp[k, i] and special[i] and math.isfinite(gap) and \
                gap < idm_desired_gap(s[V, i], v_lead, p.idm_a_max, p.idm_b, p.idm_tau,
                                      p.idm_s0, p.idm_floor):
            f[OVERRIDDEN, i], f[PRESENT, i] = True, True
            if record:
                NB[OVERRIDDEN, m, k, i] = True
            s[V0, i], s[HOLD_C, i], s[HOLD_HW, i] = s[V, i], s[BAND_C, i], s[BAND_HW, i]
            overridden[n_overridden] = i
            n_overridden += 1
        if f[OVERRIDDEN, i]:
            v0 = log[LV, k, i] if (p.v0_from_log and lp[k, i]) else s[V0, i]
            s[ACC, i] = idm_acceleration(s[V, i], v0, gap, v_lead, p.idm_a_max, p.idm_b,
                                         p.idm_tau, p.idm_s0, p.idm_delta, p.idm_a_clip,
                                         p.idm_floor)
    return n_overridden


# ---- events, the rollout ----------------------------------------------------------------------
@njit(cache=True, inline="always")
def off_road(x, y, lanes, x_lo, x_hi) -> bool:
    """The ego centre lies outside every lane band (x clamped to the road's x range, so
    reaching the road's end is not off-road); a road without lanes has no off-road."""
    if lanes.shape[1] == 0:
        return False
    return not on_road(min(max(x, x_lo), x_hi), y, lanes)


@njit(cache=True, inline="always")
def freeze(m, stop, record, E, NF, NB):
    """After the stop step every state keeps its stop-step value; accelerations are 0."""
    for k in range(stop + 1, E.shape[2]):
        for r in range(EGO_ROWS):
            E[r, m, k] = E[r, m, stop] if r < 4 else 0.0
        if not record:
            continue
        for i in range(NF.shape[3]):
            for r in range(5):
                NF[r, m, k, i] = NF[r, m, stop, i] if r < 4 else 0.0
            NB[0, m, k, i], NB[1, m, k, i] = NB[0, m, stop, i], NB[1, m, stop, i]


@njit(cache=True, inline="always")
def rollout_candidate(m, p, ego0, x_ref, y_ref, lp, log, s0, f0, nb_size, lanes, x_lo, x_hi,
                      dt_pow, scratch, record, E, NF, NB, F, FS, events, carry):
    """Candidate m through the environment model from the state (s0, f0), step by step until
    its first event, with the features of each executed step (F[m], 0 elsewhere) and their sums
    over the steps (FS[m], in step order: the bits of NumPy's sum over that axis); carry: the
    state a next rollout starts from (closed loop). The neighbours' states go to NF, NB only
    when ``record``."""
    ex, ey, eh, ev, ego_length, ego_width, wheelbase = ego0
    s, f, order, pos, overridden, xy, lead, special, need = scratch
    n, n_steps = s.shape[1], E.shape[2] - 1
    s[:] = s0
    f[:] = f0
    n_overridden = 0
    for i in range(n):
        if f[OVERRIDDEN, i]:
            overridden[n_overridden] = i
            n_overridden += 1
    for a in range(n + 1):
        order[a] = a
    E[0, m, 0], E[1, m, 0], E[2, m, 0], E[3, m, 0], E[4, m, 0], E[5, m, 0] = \
        ex, ey, ev, eh, 0.0, 0.0
    if record:
        for i in range(n):
            record_neighbour(m, 0, i, s, f, NF, NB)
    F[m] = 0.0
    stop, hit, offroad = n_steps, -1, False
    for k in range(1, n_steps + 1):
        ex, ey, eh, ev, a, steer = ego_step(ex, ey, eh, ev, x_ref[m, k - 1], x_ref[m, k],
                                            y_ref[m, k], wheelbase, p)
        E[0, m, k], E[1, m, k], E[2, m, k], E[3, m, k], E[4, m, k], E[5, m, k] = \
            ex, ey, ev, eh, a, steer
        ego_features(m, k, E, dt_pow, F)
        evx = ev * math.cos(eh)
        hit, n_need = advance_neighbours(m, k, p, record, lp, log, s, f, ex, ey, eh, ev, evx,
                                         ego_length, ego_width, nb_size, overridden,
                                         n_overridden, need, NF, NB, F)
        if p.reactive:
            find_leaders(ex, ey, evx, ego_length, nb_size, s, f, order, pos, xy, lead, special,
                         need, n_need)
            n_overridden = override_and_idm(m, k, p, record, lp, log, s, f, lead, special,
                                            need, n_need, overridden, n_overridden, NB)
        offroad = hit < 0 and off_road(ex, ey, lanes, x_lo, x_hi)
        if hit >= 0 or offroad:
            stop = k
            break
    freeze(m, stop, record, E, NF, NB)
    F[m, stop, 6] = 1.0 if (hit >= 0 or offroad) else 0.0
    for j in range(F.shape[2]):
        total = 0.0
        for k in range(F.shape[1]):
            total += F[m, k, j]
        FS[m, j] = total
    events[0, m], events[1, m], events[2, m], events[3, m] = stop, hit >= 0, offroad, hit
    for r in range(len(CARRY_ROWS)):
        for i in range(n):
            carry[r, m, i] = s[CARRY_ROWS[r], i]


@njit(cache=True, nogil=True)
def rollout_all(p, ego0, x_ref, y_ref, present, nx, ny, nvx, nvy, nb_size, lanes,
                road_shape, start_overridden, start, dt_pow, record, E, NF, NB, F, FS,
                events, carry) -> int:
    """Every candidate (rows of x_ref, y_ref (M, >= S+1)) in one scene over S steps (S+1 =
    E.shape[2]). Scene: the neighbour log (N, >= S+1) present, x, y, vx, vy; nb_size (3, N)
    lengths, widths and (filled here) the reach of the box test; road: lanes (4, L),
    road_shape (default lane width, x start, x end). Step 0: the log's, or the carried-over
    vehicles of a closed loop (start_overridden (N,), start (10, N), START_ROWS order).
    Out: ego E (6, M, S+1); neighbour floats NF (5, M, S+1, N) (x, y, v, heading, accel) and
    flags NB (2, M, S+1, N) (present, overridden), time-major, written only when ``record``
    (else they may be empty: the planner and the training buffers read none of them, and
    writing them was most of a rollout's memory traffic); events (4, M): stop step,
    collided, off-road, collision partner; carry (6, M, N), CARRY_ROWS at the stop step; the
    per-step features F (M, S+1, N_FEATURES) of the executed steps 1..stop (dt_pow: [1, dt,
    dt^2, dt^3] of the finite differences), 0 elsewhere, and their sums FS (M, N_FEATURES) (the
    trajectory features). Returns OK, or what is non-finite (nothing is rolled out then)."""
    S, n = E.shape[2] - 1, nb_size.shape[1]
    for v in ego0:
        if not math.isfinite(v):
            return BAD_EGO
    for m in range(x_ref.shape[0]):
        for k in range(S + 1):
            if not (math.isfinite(x_ref[m, k]) and math.isfinite(y_ref[m, k])):
                return BAD_EGO
    default_width, x_lo, x_hi = road_shape
    lp, log = np.empty((S + 1, n), np.bool_), np.empty((6, S + 1, n))
    status = log_arrays(S, present, nx, ny, nvx, nvy, lanes, default_width, p.lane_margin,
                        lp, log)
    if status != OK:
        return status
    s0, f0 = np.empty((11, n)), np.empty((2, n), np.bool_)
    status = initial_state(lp, log, start_overridden, start, s0, f0)
    if status != OK:
        return status
    ego_radius = math.hypot(ego0[4], ego0[5])
    for i in range(n):             # sum of the circumscribed radii (+ slack)
        nb_radius = math.hypot(nb_size[LENGTH, i], nb_size[WIDTH, i])
        nb_size[REACH, i] = p.box_scale * (ego_radius + nb_radius) / 2 * (1.0 + 1e-9) + 1e-9
    scratch = (np.empty((11, n)), np.empty((2, n), np.bool_), np.empty(n + 1, np.int64),
               np.empty(n + 1, np.int64), np.empty(n, np.int64), np.empty((2, n + 1)),
               np.empty((2, n)), np.empty(n, np.bool_), np.empty(n, np.int64))
    for m in range(x_ref.shape[0]):
        rollout_candidate(m, p, ego0, x_ref, y_ref, lp, log, s0, f0, nb_size, lanes, x_lo,
                          x_hi, dt_pow, scratch, record, E, NF, NB, F, FS, events, carry)
    return OK
