"""Compiled kernels of the planning cycle: the reactive environment rollout and the features.

Plain loops over candidates, steps and vehicles, the model as ``core/environment.py`` and
``core/features.py`` document it, compiled by numba (``cache=True``: compiled once per machine,
then loaded from the on-disk cache). The IDM is the one definition in ``core/idm.py``.

The leader search keeps, per candidate, the ego and the neighbours sorted along x (an insertion
sort of last step's order, linear when the order barely changes) and walks forward from the
follower to the first present vehicle in its lane band: about (vehicles per lane) steps instead
of a scan over every vehicle.
"""
from __future__ import annotations

import math
import os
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


class LaneArrays(NamedTuple):
    """Lane bands (L,) of the road, and the width used for positions outside every lane."""

    centre: np.ndarray
    width: np.ndarray
    x_start: np.ndarray
    x_end: np.ndarray
    default_width: float


# ---- geometry ---------------------------------------------------------------------------------
@njit(cache=True)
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


@njit(cache=True)
def on_road(x, y, lanes) -> bool:
    """The point lies inside some lane band (x range and |y - centre| <= width / 2)."""
    for q in range(lanes.centre.size):
        if lanes.x_start[q] <= x <= lanes.x_end[q] and \
                abs(y - lanes.centre[q]) <= lanes.width[q] / 2:
            return True
    return False


@njit(cache=True)
def lane_band(x, y, lanes, margin):
    """(centre, half-width) of the band of the nearest lane whose x range holds x; outside every
    lane: centred on y with the default width. Half-width = width / 2 + margin."""
    best, q_best = math.inf, -1
    for q in range(lanes.centre.size):
        if lanes.x_start[q] <= x <= lanes.x_end[q]:
            d = abs(y - lanes.centre[q])
            if d < best:
                best, q_best = d, q
    if q_best < 0:
        return y, lanes.default_width / 2.0 + margin
    return lanes.centre[q_best], lanes.width[q_best] / 2.0 + margin


# ---- ego: cascaded P controller on a kinematic bicycle ----------------------------------------
@njit(cache=True)
def ego_step(x, y, h, v, x_ref_prev, x_ref, y_ref, wheelbase, p):
    """One explicit-Euler step: lateral v_cmd -> heading reference (clipped) -> heading rate ->
    steering (clipped); a = K_v (v_ref - v), v_ref the reference's speed. Returns the new
    (x, y, heading, speed) and the (acceleration, steering) applied."""
    vs = max(v, p.v_min)
    v_lat = p.k_lateral * (y_ref - y)
    h_ref = min(max(math.asin(min(max(v_lat / vs, -1.0), 1.0)), -p.heading_ref_max),
                p.heading_ref_max)
    h_err = (h_ref - h + math.pi) % (2 * math.pi) - math.pi
    heading_rate = p.k_heading * h_err
    steer = min(max(math.atan(wheelbase * heading_rate / vs), -p.steer_max), p.steer_max)
    a = p.k_speed * ((x_ref - x_ref_prev) / p.dt - v)
    if v > p.v_max:
        a = min(a, p.v_max - v)
    return (x + v * math.cos(h) * p.dt, y + v * math.sin(h) * p.dt,
            h + v * math.tan(steer) / wheelbase * p.dt, v + a * p.dt, a, steer)


# ---- neighbours: log replay, IDM once overridden ----------------------------------------------
@njit(cache=True)
def log_arrays(present, x, y, vx, vy, lanes, margin):
    """The neighbour log (N, S+1) with 0 where absent: x, y, vx, heading, lane band centre and
    half-width (the band of the nearest lane, on the continuous road: P12)."""
    n, s1 = present.shape
    lx, ly, lv = np.zeros((n, s1)), np.zeros((n, s1)), np.zeros((n, s1))
    lh, lc, lhw = np.zeros((n, s1)), np.zeros((n, s1)), np.zeros((n, s1))
    for i in range(n):
        for k in range(s1):
            if present[i, k]:
                lx[i, k], ly[i, k], lv[i, k] = x[i, k], y[i, k], vx[i, k]
                lh[i, k] = math.atan2(vy[i, k], vx[i, k])
            lc[i, k], lhw[i, k] = lane_band(lx[i, k], ly[i, k], lanes, margin)
    return present, lx, ly, lv, lh, lc, lhw


@njit(cache=True)
def advance_neighbours(k, p, log, st):
    """Step k-1 -> k: overridden vehicles move by IDM (acceleration from state k-1; lateral:
    held with their band, or the log's), the others take log row k."""
    lp, lx, ly, lv, lh, lc, lhw = log
    nx, ny, nv, nh, acc, rec_acc, v0o, co, hwo, bc, bhw, pres, ovr = st
    for i in range(nx.size):
        if ovr[i]:
            v_new = max(nv[i] + acc[i] * p.dt, 0.0)
            rec_acc[i] = (v_new - nv[i]) / p.dt
            nx[i] = nx[i] + nv[i] * p.dt
            nv[i] = v_new
            if p.lateral_from_log and lp[i, k]:
                ny[i], nh[i], bc[i], bhw[i] = ly[i, k], lh[i, k], lc[i, k], lhw[i, k]
            else:
                nh[i], bc[i], bhw[i] = 0.0, co[i], hwo[i]
        else:
            rec_acc[i] = 0.0
            nx[i], ny[i], nv[i], nh[i] = lx[i, k], ly[i, k], lv[i, k], lh[i, k]
            bc[i], bhw[i] = lc[i, k], lhw[i, k]
        pres[i] = ovr[i] or lp[i, k]


@njit(cache=True)
def sort_along_x(order, xs):
    """Insertion sort of the columns by (x, column): last step's order is nearly sorted."""
    for a in range(1, order.size):
        c = order[a]
        b = a - 1
        while b >= 0 and (xs[order[b]] > xs[c] or (xs[order[b]] == xs[c] and order[b] > c)):
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = c


@njit(cache=True)
def find_leaders(ego, nl, st, srt, lead):
    """Leader of every present neighbour at this state: the nearest present vehicle ahead
    (centre x larger) whose centre lies in the follower's band; column 0 is the ego (it wins
    ties), column j+1 neighbour j. lead: bumper gap (inf: none), leader speed along x, and
    whether the leader is special (the ego, or overridden before this step)."""
    ex, ey, evx, ego_length = ego
    nx, ny, nv, _nh, _a, _ra, _v0, _co, _hw, bc, bhw, pres, ovr = st
    order, pos, xs, ys = srt
    gap, v_lead, special = lead
    n = nx.size
    xs[0], ys[0] = ex, ey
    xs[1:] = nx
    ys[1:] = ny
    sort_along_x(order, xs)
    for a in range(n + 1):
        pos[order[a]] = a
    for i in range(n):
        gap[i], v_lead[i], special[i] = math.inf, 0.0, False
        if not pres[i]:
            continue
        for a in range(pos[i + 1] + 1, n + 1):
            c = order[a]
            if c > 0 and not pres[c - 1]:
                continue
            d = xs[c] - nx[i]
            if d > 0.0 and abs(ys[c] - bc[i]) <= bhw[i]:
                if c == 0:
                    gap[i], v_lead[i], special[i] = d - (ego_length + nl[i]) / 2, evx, True
                else:
                    gap[i], v_lead[i] = d - (nl[c - 1] + nl[i]) / 2, nv[c - 1]
                    special[i] = ovr[c - 1]
                break


@njit(cache=True)
def override_and_idm(k, p, log, st, lead):
    """A replaying, logged-present vehicle is overridden (latched) when its leader is special
    and the gap is below the IDM desired gap; overridden vehicles get their IDM acceleration
    (desired speed: the logged speed where the log goes on, else the speed at override)."""
    lp, lv = log[0], log[3]
    nx, _ny, nv, _nh, acc, _ra, v0o, co, hwo, bc, bhw, pres, ovr = st
    gap, v_lead, special = lead
    for i in range(nx.size):
        if not ovr[i] and lp[i, k] and special[i] and math.isfinite(gap[i]) and \
                gap[i] < idm_desired_gap(nv[i], v_lead[i], p.idm_a_max, p.idm_b, p.idm_tau,
                                         p.idm_s0, p.idm_floor):
            ovr[i], pres[i] = True, True
            v0o[i], co[i], hwo[i] = nv[i], bc[i], bhw[i]
        acc[i] = 0.0
        if ovr[i]:
            v0 = lv[i, k] if (p.v0_from_log and lp[i, k]) else v0o[i]
            acc[i] = idm_acceleration(nv[i], v0, gap[i], v_lead[i], p.idm_a_max, p.idm_b,
                                      p.idm_tau, p.idm_s0, p.idm_delta, p.idm_a_clip,
                                      p.idm_floor)


# ---- events, recording, the rollout -----------------------------------------------------------
@njit(cache=True)
def ego_event(ego_pose, ego_size, nb_size, st, p, lanes, x_range):
    """Events at this state: (index of the first present neighbour whose box overlaps the ego's,
    -1 none; off-road: the ego centre outside every lane band, x clamped to the road)."""
    ex, ey, eh = ego_pose
    bs, ego_length, ego_width = p.box_scale, ego_size[0], ego_size[1]
    nl, nw = nb_size
    nx, ny, _nv, nh = st[0], st[1], st[2], st[3]
    pres = st[11]
    r_ego = math.hypot(ego_length, ego_width)
    for i in range(nx.size):
        if not pres[i]:
            continue
        reach = bs * (r_ego + math.hypot(nl[i], nw[i])) / 2 * (1.0 + 1e-9) + 1e-9
        if abs(nx[i] - ex) > reach or abs(ny[i] - ey) > reach:
            continue                      # farther apart than the circumscribed circles
        if boxes_overlap(ex, ey, eh, bs * ego_length, bs * ego_width,
                         nx[i], ny[i], nh[i], bs * nl[i], bs * nw[i]):
            return i, False
    if lanes.centre.size == 0:
        return -1, False
    return -1, not on_road(min(max(ex, x_range[0]), x_range[1]), ey, lanes)


@njit(cache=True)
def record(m, k, ego_state, st, out):
    """Write state k of candidate m: ego (x, y, v, heading, accel, steer); neighbours (x, y, v,
    heading NaN where absent; accel; present; overridden)."""
    E, NF, NB = out[0], out[1], out[2]
    for f in range(6):
        E[f, m, k] = ego_state[f]
    nx, ny, nv, nh, _a, rec_acc = st[0], st[1], st[2], st[3], st[4], st[5]
    pres, ovr = st[11], st[12]
    for i in range(nx.size):
        if pres[i]:
            NF[0, m, i, k], NF[1, m, i, k], NF[2, m, i, k], NF[3, m, i, k] = \
                nx[i], ny[i], nv[i], nh[i]
        else:
            for f in range(4):
                NF[f, m, i, k] = math.nan
        NF[4, m, i, k] = rec_acc[i]
        NB[0, m, i, k], NB[1, m, i, k] = pres[i], ovr[i]


@njit(cache=True)
def freeze(m, stop, out):
    """After the stop step every state keeps its stop-step value; accelerations are 0."""
    E, NF, NB = out[0], out[1], out[2]
    for k in range(stop + 1, E.shape[2]):
        for f in range(6):
            E[f, m, k] = E[f, m, stop] if f < 4 else 0.0
        for i in range(NF.shape[2]):
            for f in range(5):
                NF[f, m, i, k] = NF[f, m, i, stop] if f < 4 else 0.0
            NB[0, m, i, k], NB[1, m, i, k] = NB[0, m, i, stop], NB[1, m, i, stop]


@njit(cache=True)
def rollout_candidate(m, p, ego0, ref, log, init, nb_size, lanes, x_range, out):
    """Candidate m through the environment model, step by step until its first event.

    init: the neighbour state at step 0 (x, y, v, heading, IDM accel, v0 at override, band at
    override (centre, half-width), band, present, overridden), (N,) each: the log's step 0 and
    nobody overridden, or a closed loop's carried-over world."""
    x_ref, y_ref = ref
    ex, ey, eh, ev, ego_length, ego_width, wheelbase = ego0
    n, n_steps = log[1].shape[0], x_ref.shape[1] - 1
    st = (init[0].copy(), init[1].copy(), init[2].copy(), init[3].copy(), init[4].copy(),
          np.zeros(n), init[5].copy(), init[6].copy(), init[7].copy(), init[8].copy(),
          init[9].copy(), init[10].copy(), init[11].copy())
    srt = (np.arange(n + 1), np.zeros(n + 1, np.int64), np.zeros(n + 1), np.zeros(n + 1))
    lead = (np.zeros(n), np.zeros(n), np.zeros(n, np.bool_))
    record(m, 0, (ex, ey, ev, eh, 0.0, 0.0), st, out)
    stop, hit, offroad = n_steps, -1, False
    for k in range(1, n_steps + 1):
        ex, ey, eh, ev, a, steer = ego_step(ex, ey, eh, ev, x_ref[m, k - 1], x_ref[m, k],
                                            y_ref[m, k], wheelbase, p)
        advance_neighbours(k, p, log, st)
        if p.reactive:
            find_leaders((ex, ey, ev * math.cos(eh), ego_length), nb_size[0], st, srt, lead)
            override_and_idm(k, p, log, st, lead)
        record(m, k, (ex, ey, ev, eh, a, steer), st, out)
        hit, offroad = ego_event((ex, ey, eh), (ego_length, ego_width), nb_size, st, p,
                                 lanes, x_range)
        if hit >= 0 or offroad:
            stop = k
            break
    freeze(m, stop, out)
    events = out[3]
    events[0, m], events[1, m], events[2, m], events[3, m] = stop, hit >= 0, offroad, hit
    carry = out[4]               # the state a next rollout starts from (closed loop)
    for i in range(n):
        carry[0, m, i], carry[1, m, i], carry[2, m, i] = st[4][i], st[6][i], st[7][i]
        carry[3, m, i], carry[4, m, i], carry[5, m, i] = st[8][i], st[9][i], st[10][i]


@njit(cache=True)
def rollout_all(p, ego0, ref, log, init, nb_size, lanes, x_range, out):
    """Every candidate (rows of ref) in the same scene; out: ego (6, M, S+1), neighbour floats
    (5, M, N, S+1), neighbour flags (2, M, N, S+1), events (4, M): stop, collided, off-road,
    collision partner; carry (6, M, N): IDM accel, v0 at override, band at override (centre,
    half-width), band (centre, half-width) at the last executed step."""
    for m in range(ref[0].shape[0]):
        rollout_candidate(m, p, ego0, ref, log, init, nb_size, lanes, x_range, out)


# ---- features --------------------------------------------------------------------------------
@njit(cache=True)
def risks(x, y, v, ego_width, nx, ny, nv, pres):
    """(front, rear) exp(-THW) at one step: to the nearest present vehicle ahead / of the nearest
    present vehicle behind (faster than the minimum speed) in the ego's band (|dy| < ego
    width), centre to centre (P15); 0 where none or the THW's speed is below the minimum."""
    d_front, thw_rear = math.inf, math.inf
    for j in range(nx.size):
        if not pres[j] or not abs(ny[j] - y) < ego_width:
            continue
        dx = nx[j] - x
        if dx > 0.0:
            d_front = min(d_front, dx)
        elif dx < 0.0 and nv[j] >= RISK_MIN_SPEED_MPS:
            thw_rear = min(thw_rear, -dx / max(nv[j], RISK_EPS))
    front = 0.0
    if math.isfinite(d_front) and v >= RISK_MIN_SPEED_MPS:
        front = math.exp(-d_front / max(v, RISK_EPS))
    rear = math.exp(-thw_rear) if math.isfinite(thw_rear) else 0.0
    return front, rear


@njit(cache=True)
def step_features(ego, nb, stop, terminated, ego_width, dt_pow, out):
    """Per-step features (M, S+1, 8) into out, 0 outside the executed steps 1..stop: |dx/dt|,
    |d2x/dt2|, |d2y/dt2|, |d3x/dt3| (0 where a difference needs samples before step 0), front
    and rear risk, collision (1 at the stop step of a terminated candidate), interaction (the
    decelerations of the neighbours). ego: (x, y, v) (M, S+1); nb: (x, y, v, accel, present)."""
    x, y, v = ego
    nx, ny, nv, nacc, npres = nb
    out[:] = 0.0
    for m in range(x.shape[0]):
        for k in range(1, stop[m] + 1):
            f = out[m, k]
            f[0] = abs((x[m, k] - x[m, k - 1]) / dt_pow[1])
            if k >= 2:
                d2x = (x[m, k] - x[m, k - 1]) - (x[m, k - 1] - x[m, k - 2])
                d2y = (y[m, k] - y[m, k - 1]) - (y[m, k - 1] - y[m, k - 2])
                f[1] = abs(d2x / dt_pow[2])
                f[2] = abs(d2y / dt_pow[2])
            if k >= 3:
                d2x_prev = (x[m, k - 1] - x[m, k - 2]) - (x[m, k - 2] - x[m, k - 3])
                f[3] = abs((d2x - d2x_prev) / dt_pow[3])
            f[4], f[5] = risks(x[m, k], y[m, k], v[m, k], ego_width, nx[m, :, k], ny[m, :, k],
                               nv[m, :, k], npres[m, :, k])
            f[6] = 1.0 if (k == stop[m] and terminated[m]) else 0.0
            for j in range(nacc.shape[1]):
                f[7] += max(-nacc[m, j, k], 0.0)
