"""Compiled neighbours of the environment model (docs/method.md §8): the log as time-major
arrays, the state at step 0, log replay, the leader search on the continuous road and the IDM
override chain, one step at a time."""
from __future__ import annotations

import math

from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .feature_kernels import risk_features
from .idm import acceleration as idm_acceleration
from .idm import desired_gap as idm_desired_gap
from .kernel_layout import (
    ACC,
    BAD_START,
    BAD_VX,
    BAD_VY,
    BAD_X,
    BAD_Y,
    BAND_C,
    BAND_HW,
    GAP,
    HOLD_C,
    HOLD_HW,
    LC,
    LENGTH,
    LH,
    LHW,
    LV,
    LX,
    LY,
    OK,
    OVERRIDDEN,
    PRESENT,
    REACH,
    REC_ACC,
    RISK_EPS,
    RISK_MIN_SPEED_MPS,
    START_ROWS,
    V0,
    V_LEAD,
    WIDTH,
    H,
    V,
    X,
    Y,
)
from .lane_kernels import boxes_overlap, lane_band, x_cell


# ---- the scene: neighbour log and the state at step 0 -----------------------------------------
@njit(cache=True, inline="always")
def log_arrays(S, present, x, y, vx, vy, lanes, default_width, margin, lp, log) -> int:
    """The neighbour log over steps 0..S, time-major (a step reads one row), 0 where absent,
    into lp (S+1, N) and log (6, S+1, N): x, y, vx, heading, lane band centre and half-width
    (the band of the nearest lane, on the continuous road: method §3.3; a vehicle whose y is
    the last step's and whose x stays between the same lane ends keeps its band, which is
    what the search finds again). Inputs (N, >= S+1) as the Scene holds them. Returns OK, or
    which logged value is non-finite where present."""
    for i in range(present.shape[0]):
        y_band, lo, hi = math.nan, math.nan, math.nan     # where the band was found
        c = hw = 0.0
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
            xk, yk = log[LX, k, i], log[LY, k, i]
            same_y = yk == y_band and math.copysign(1.0, yk) == math.copysign(1.0, y_band)
            if not (same_y and lo < xk < hi):
                c, hw = lane_band(xk, yk, lanes, default_width, margin)
                # the lane ends around x only once y repeats (a logged y rarely does)
                lo, hi = x_cell(xk, lanes) if same_y else (math.nan, math.nan)
                y_band = yk
            log[LC, k, i], log[LHW, k, i] = c, hw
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


# the state rows a step sets: those of the log row (replaying vehicles), and REC_ACC
STASH_ROWS = (X, Y, V, H, BAND_C, BAND_HW, REC_ACC)


@njit(cache=True, inline="always")
def replay_rows(k, log, s, overridden, n_overridden, stash, live, n_live):
    """Every live neighbour (live[:n_live]) takes log row k (x, y, vx, heading, band;
    recorded acceleration 0), then the overridden ones get back the state they just moved to
    (kept in ``stash``): what the per-vehicle replay of the vehicles not overridden leaves."""
    for a in range(n_overridden):
        i = overridden[a]
        for r in range(len(STASH_ROWS)):
            stash[r, a] = s[STASH_ROWS[r], i]
    for a in range(n_live):
        i = live[a]
        s[X, i], s[Y, i], s[V, i] = log[LX, k, i], log[LY, k, i], log[LV, k, i]
        s[H, i], s[BAND_C, i], s[BAND_HW, i] = log[LH, k, i], log[LC, k, i], log[LHW, k, i]
        s[REC_ACC, i] = 0.0
    for a in range(n_overridden):
        i = overridden[a]
        for r in range(len(STASH_ROWS)):
            s[STASH_ROWS[r], i] = stash[r, a]


@njit(cache=True, inline="always")
def advance_neighbours(m, k, p, record, lp, log, s, f, ex, ey, eh, ev, evx, ego_length,
                       ego_width, nb_size, overridden, n_overridden, need, stash, NF, NB, F,
                       active, live, n_live):
    """Step k-1 -> k: the overridden vehicles move by IDM (acceleration from state k-1;
    lateral: held with their band, or the log's); then one pass over the neighbours: the others
    take log row k; each is recorded when ``record`` (the override check after it only latches
    new overrides, which it records itself), box-tested against the ego's state k, enters the step's
    neighbour features F[m, k, 4:8] (risk_features; the override check changes none of their
    inputs) and, when present and overridden or possibly overridden now (may_be_overridden,
    reactive mode), is listed in need for the leader search. A neighbour not ``active``
    (``relevant_neighbours``: it can neither touch the ego, enter its risks nor be overridden)
    only replays and keeps its present flag, for the others' leader search; only the ``live``
    ones (live[:n_live]) are visited at all. Returns (the
    first present neighbour whose box overlaps the ego's or -1, the number listed in
    need)."""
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
    replay_rows(k, log, s, overridden, n_overridden, stash, live, n_live)
    # the front-most special vehicle (the ego, the overridden ones): a neighbour at or ahead of
    # it has none ahead, so may_be_overridden is False for it (skipped; NaN x never counts)
    x_front = -math.inf
    if ex > x_front:
        x_front = ex
    for a in range(n_overridden):
        if s[X, overridden[a]] > x_front:
            x_front = s[X, overridden[a]]
    hit, n_need = -1, 0
    d_front, thw_rear, interaction = math.inf, math.inf, 0.0
    for a in range(n_live):
        i = live[a]
        f[PRESENT, i] = f[OVERRIDDEN, i] or lp[k, i]
        if record:
            record_neighbour(m, k, i, s, f, NF, NB)
        if not (f[PRESENT, i] and active[i]):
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
        if p.reactive and (f[OVERRIDDEN, i] or (s[X, i] < x_front and may_be_overridden(
                i, ex, ey, evx, ego_length, nb_size, s, overridden, n_overridden, p))):
            need[n_need] = i
            n_need += 1
    F[m, k, 4], F[m, k, 5] = risk_features(d_front, thw_rear, ev)
    F[m, k, 7] = interaction
    return hit, n_need


# a bound of the prune below stands for a test within this [m] (far above their rounding)
PRUNE_MARGIN_M = 1e-6


@njit(cache=True, inline="always")
def neighbour_ranges(lp, log, rel):
    """Per neighbour over its logged-present steps (rel (5, N)): its y range (rows 0, 1), its
    lane band's range (2, 3: centre -/+ half-width) and the largest |heading| (4); never
    present: +inf, -inf, +inf, -inf, 0."""
    for i in range(lp.shape[1]):
        y_lo, y_hi, b_lo, b_hi, h_max = math.inf, -math.inf, math.inf, -math.inf, 0.0
        for k in range(lp.shape[0]):
            if lp[k, i]:
                y, c, hw = log[LY, k, i], log[LC, k, i], log[LHW, k, i]
                y_lo, y_hi = min(y_lo, y), max(y_hi, y)
                b_lo, b_hi = min(b_lo, c - hw), max(b_hi, c + hw)
                h_max = max(h_max, abs(log[LH, k, i]))
        rel[0, i], rel[1, i], rel[2, i], rel[3, i], rel[4, i] = y_lo, y_hi, b_lo, b_hi, h_max


@njit(cache=True, inline="always")
def relevant_neighbours(m, E, rel, nb_size, ego_length, ego_width, box_scale, active, chain,
                        keep, live) -> int:
    """Which neighbours can matter to candidate m (its ego states E[:, m] over every step, the
    ego moving as it would without neighbours; ``neighbour_ranges`` rel) into ``active``:

    * those the IDM override chain can reach: a vehicle is overridden only behind a special
      leader (the ego or an overridden vehicle) whose centre lies in its band, so a vehicle
      whose band range meets no y of the ego and of no reachable vehicle is never overridden
      (then it replays: its recorded acceleration is 0 and its interaction term nothing);
    * those that can come within the risk band (|dy| < ego width) or touch the ego's box
      (the boxes' y extents are at most L/2 |sin h| + W/2, |sin h| <= min(|h|, 1)).

    The others are neither overlapped, in the risks nor in the leader search's list. Of those,
    a vehicle whose y range meets no band of a reachable one never leads a vehicle that
    searches a leader either: it need not move at all. The ones that must (the active ones and
    the possible leaders) into live[:n], in index order; n returned. A non-finite ego state
    keeps every one (n = -1: all live)."""
    n = rel.shape[1]
    e_lo, e_hi, h_max = math.inf, -math.inf, 0.0
    for k in range(E.shape[2]):
        y, h = E[1, m, k], E[3, m, k]
        if not (math.isfinite(y) and math.isfinite(h)):
            for i in range(n):
                active[i] = True
            return -1
        e_lo, e_hi, h_max = min(e_lo, y), max(e_hi, y), max(h_max, abs(h))
    tol = PRUNE_MARGIN_M
    n_chain = 0
    for i in range(n):                   # bands that hold some y of the ego
        active[i] = not (rel[2, i] - e_hi > tol or e_lo - rel[3, i] > tol)   # NaN: kept
        if active[i]:
            chain[n_chain] = i
            n_chain += 1
    a = 0
    while a < n_chain:                   # bands that hold some y of a reachable vehicle
        j = chain[a]
        a += 1
        for i in range(n):
            if not active[i] and not (rel[2, i] - rel[1, j] > tol or
                                      rel[0, j] - rel[3, i] > tol):
                active[i] = True
                chain[n_chain] = i
                n_chain += 1
    for i in range(n):                   # y ranges in the band of some reachable vehicle
        keep[i] = active[i]
        a = 0
        while not keep[i] and a < n_chain:
            j = chain[a]
            keep[i] = not (rel[2, j] - rel[1, i] > tol or rel[0, i] - rel[3, j] > tol)
            a += 1
    ext_e = box_scale * (ego_length / 2 * min(h_max, 1.0) + ego_width / 2)
    n_live = 0
    for i in range(n):
        if not active[i]:
            ext_i = box_scale * (nb_size[LENGTH, i] / 2 * min(rel[4, i], 1.0) +
                                 nb_size[WIDTH, i] / 2)
            reach = max(ego_width, ext_e + ext_i) + tol
            active[i] = not (rel[0, i] - e_hi > reach or e_lo - rel[1, i] > reach)
        if active[i] or keep[i]:
            live[n_live] = i
            n_live += 1
    return n_live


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


# up to this many followers, each leader is found by one pass over the vehicles (no sort)
SCAN_LEADERS = 4


@njit(cache=True, inline="always")
def scan_leader(i, ex, ey, evx, ego_length, nb_size, s, f, lead, special):
    """find_leaders' leader of neighbour i by one pass over the columns: the smallest
    (x, column) among the present vehicles ahead (x larger) whose centre lies in i's band, the
    very vehicle the walk along the sorted order stops at (column 0, the ego, wins ties)."""
    xi, c, hw = s[X, i], s[BAND_C, i], s[BAND_HW, i]
    best, x_best = -1, math.inf
    if ex - xi > 0.0 and abs(ey - c) <= hw:
        best, x_best = 0, ex
    for j in range(s.shape[1]):
        xj = s[X, j]
        if f[PRESENT, j] and xj < x_best and xj - xi > 0.0 and abs(s[Y, j] - c) <= hw:
            best, x_best = j + 1, xj
    if best == 0:
        lead[GAP, i] = (ex - xi) - (ego_length + nb_size[LENGTH, i]) / 2
        lead[V_LEAD, i], special[i] = evx, True
    elif best > 0:
        j = best - 1
        lead[GAP, i] = (s[X, j] - xi) - (nb_size[LENGTH, j] + nb_size[LENGTH, i]) / 2
        lead[V_LEAD, i], special[i] = s[V, j], f[OVERRIDDEN, j]
    else:
        lead[GAP, i], lead[V_LEAD, i], special[i] = math.inf, 0.0, False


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
    if n_need <= SCAN_LEADERS:
        for b in range(n_need):
            scan_leader(need[b], ex, ey, evx, ego_length, nb_size, s, f, lead, special)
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
