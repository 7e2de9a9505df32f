"""The compiled rollout of the planning cycle: every candidate of a scene through the reactive
environment model, with its features, in one call.

The kernels it runs live by concept beside it: ``polynomial_kernels`` (the candidates),
``lane_kernels`` (the lane rule, boxes, road edges), ``control_kernels`` (the ego's controller
and bicycle), ``neighbour_kernels`` (log replay, leaders, the IDM override chain),
``feature_kernels`` (the per-step features); ``kernel_layout`` names their packed arrays and
``numba_cache`` keeps their on-disk cache consistent across those files.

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
its band. Per candidate the ego's states come first (it tracks its reference whatever the
neighbours do); then only the neighbours that can touch it, enter its risks or be reached by
the override chain are checked, and (without neighbour records) only those and their possible
leaders move: the others stand still, absent to the leader search, with the same results
(``neighbour_kernels.relevant_neighbours``; tests/core/test_rollout_prune.py).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .borrowed import borrowed, keep_alive
from .control_kernels import ego_step
from .feature_kernels import ego_features
from .kernel_layout import (
    BAD_EGO,
    BAND_C,
    BAND_HW,
    CARRY_ROWS,
    EGO_ROWS,
    LC,
    LENGTH,
    LHW,
    OK,
    OVERRIDDEN,
    PRESENT,
    REACH,
    WIDTH,
)
from .lane_kernels import off_road_from
from .neighbour_kernels import (
    STASH_ROWS,
    advance_neighbours,
    find_leaders,
    initial_state,
    log_arrays,
    neighbour_ranges,
    override_and_idm,
    record_neighbour,
    relevant_neighbours,
)


# ---- events, the rollout ----------------------------------------------------------------------
@njit(cache=True, inline="always")
def freeze(m, stop, record, E, NF, NB):
    """After the stop step every state keeps its stop-step value; accelerations are 0."""
    for k in range(stop + 1, E.shape[2]):
        for r in range(EGO_ROWS):          # the heading's cosine and sine: frozen with it
            E[r, m, k] = E[r, m, stop] if r < 4 or r >= 6 else 0.0
        if not record:
            continue
        for i in range(NF.shape[3]):
            for r in range(5):
                NF[r, m, k, i] = NF[r, m, stop, i] if r < 4 else 0.0
            NB[0, m, k, i], NB[1, m, k, i] = NB[0, m, stop, i], NB[1, m, stop, i]


@njit(cache=True, inline="always")
def rollout_candidate(m, p, ego0, x_ref, y_ref, lp, log, s0, f0, nb_size, lanes, x_lo, x_hi,
                      dt_pow, scratch, prune, rel, record, E, NF, NB, F, FS, events, carry):
    """Candidate m through the environment model from the state (s0, f0), step by step until
    its first event, with the features of each executed step (F[m], 0 elsewhere) and their sums
    over the steps (FS[m], in step order: the bits of NumPy's sum over that axis); carry: the
    state a next rollout starts from (closed loop). The neighbours' states go to NF, NB only
    when ``record``. ``prune``: only the neighbours that can matter to it are checked
    against the ego (``neighbour_kernels.relevant_neighbours`` of the ranges ``rel``; the
    others only replay), with the same results."""
    ex, ey, eh, ev, ego_length, ego_width, wheelbase = ego0
    s, f, order, pos, overridden, xy, lead, special, need, stash, active, chain, keep, live = \
        scratch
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
    road_lane = -1                           # the lane last found holding the ego's centre
    # the ego tracks its reference whatever the neighbours do: every step first (those after
    # its first event are frozen below), then the neighbours step by step among its states
    cos_h = math.cos(eh)
    E[6, m, 0] = cos_h
    for k in range(1, n_steps + 1):
        ex, ey, eh, ev, a, steer, E[7, m, k - 1] = ego_step(ex, ey, eh, cos_h, ev,
                                                            x_ref[m, k - 1], x_ref[m, k],
                                                            y_ref[m, k], wheelbase, p)
        E[0, m, k], E[1, m, k], E[2, m, k], E[3, m, k], E[4, m, k], E[5, m, k] = \
            ex, ey, ev, eh, a, steer
        cos_h = math.cos(eh)
        E[6, m, k] = cos_h
    E[7, m, n_steps] = math.sin(eh)
    still, n_live = False, n                 # some neighbours stand still; how many move
    if prune:
        n_live = relevant_neighbours(m, E, rel, nb_size, ego_length, ego_width, p.box_scale,
                                     active, chain, keep, live)
        still = n_live >= 0 and not record   # recorded: every neighbour moves
    if still:                                # the others stand still, absent to the leaders
        for i in range(n):
            if not keep[i] and not active[i]:
                f[PRESENT, i] = False
    else:
        for i in range(n):
            live[i] = i
        n_live = n
    for k in range(1, n_steps + 1):
        ex, ey, ev, eh = E[0, m, k], E[1, m, k], E[2, m, k], E[3, m, k]
        ego_features(m, k, E, dt_pow, F)
        evx = ev * E[6, m, k]
        hit, n_need = advance_neighbours(m, k, p, record, lp, log, s, f, ex, ey, eh, ev, evx,
                                         ego_length, ego_width, nb_size, overridden,
                                         n_overridden, need, stash, NF, NB, F, active, live,
                                         n_live)
        if p.reactive:
            find_leaders(ex, ey, evx, ego_length, nb_size, s, f, order, pos, xy, lead, special,
                         need, n_need)
            n_overridden = override_and_idm(m, k, p, record, lp, log, s, f, lead, special,
                                            need, n_need, overridden, n_overridden, NB)
        if hit < 0:
            offroad, road_lane = off_road_from(ex, ey, lanes, x_lo, x_hi, road_lane)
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
    if still:                    # who stood still carries the band its log has at the stop
        for i in range(n):
            if not keep[i] and not active[i]:
                s[BAND_C, i], s[BAND_HW, i] = log[LC, stop, i], log[LHW, stop, i]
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
    Out: ego E (8, M, S+1) (kernel_layout.EGO_ROWS: x, y, v, heading, accel, steering, cos and
    sin of the heading); neighbour floats NF (5, M, S+1, N) (x, y, v, heading, accel) and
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
    b = borrowed
    status = log_arrays(S, b(present), b(nx), b(ny), b(nvx), b(nvy), b(lanes), default_width,
                        p.lane_margin, b(lp), b(log))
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
    owned = (np.empty((11, n)), np.empty((2, n), np.bool_), np.empty(n + 1, np.int64),
             np.empty(n + 1, np.int64), np.empty(n, np.int64), np.empty((2, n + 1)),
             np.empty((2, n)), np.empty(n, np.bool_), np.empty(n, np.int64),
             np.empty((len(STASH_ROWS), n)), np.ones(n, np.bool_), np.empty(n, np.int64),
             np.empty(n, np.bool_), np.empty(n, np.int64), np.empty((5, n)))
    # the prune of neighbours that cannot matter (``rollout_candidate``) starts from the log:
    # not with vehicles carried over overridden (their state is not the log's)
    prune = True
    for i in range(n):
        if start_overridden[i]:
            prune = False
    if prune:
        neighbour_ranges(lp, log, owned[14])
    # the candidates' loop passes borrowed views (no reference counts per helper call); the
    # arrays allocated here are kept alive to its end, the arguments by the caller
    scratch = (b(owned[0]), b(owned[1]), b(owned[2]), b(owned[3]), b(owned[4]), b(owned[5]),
               b(owned[6]), b(owned[7]), b(owned[8]), b(owned[9]), b(owned[10]), b(owned[11]),
               b(owned[12]), b(owned[13]))
    rel_b = b(owned[14])
    x_ref_b, y_ref_b, lp_b, log_b, s0_b, f0_b = b(x_ref), b(y_ref), b(lp), b(log), b(s0), b(f0)
    nb_b, lanes_b, dt_b, E_b, NF_b, NB_b = b(nb_size), b(lanes), b(dt_pow), b(E), b(NF), b(NB)
    F_b, FS_b, ev_b, carry_b = b(F), b(FS), b(events), b(carry)
    for m in range(x_ref.shape[0]):
        rollout_candidate(m, p, ego0, x_ref_b, y_ref_b, lp_b, log_b, s0_b, f0_b, nb_b, lanes_b,
                          x_lo, x_hi, dt_b, scratch, prune, rel_b, record, E_b, NF_b, NB_b,
                          F_b, FS_b, ev_b, carry_b)
    keep_alive((owned, lp, log, s0, f0))
    return OK
