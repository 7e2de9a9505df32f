"""The safety layer of a driving planner (the hard multipliers before the learned reward).

On the planner's own rollout among the *predicted* neighbours (``core.prediction``), every
candidate is checked over its executed steps (compiled, one pass):

* at-fault collision: the rollout's first box overlap, unless both rules excuse it: the
  partner is behind the ego (centre behind along the ego's heading) while the ego kept its
  lane over the last ``lane_keep_s`` or stood still, *and* the closed loop's own at-fault rule
  (``closed_loop_fault``, its numbers ``fault``) does not blame the ego: a contact from behind
  across a lane line is a lateral one, the ego's fault when it moved more towards the partner
  over the reaction time (a side-swipe by a vehicle passing in the next lane while the ego
  drifts towards it is not excused as "hit from behind"). The partner's first-seen rule does
  not apply: every predicted vehicle is observed now;
* unsafe merge (MOBIL's safety criterion on the predicted new follower): at a step where the
  ego's centre is in another lane than at step 0, a present vehicle behind it that overlaps
  it laterally (``lateral_margin_m``) would, as predicted (not reacting), have to brake harder
  than ``b_safe_mps2`` to stay ``d0_m`` behind it. The rollout's reacting neighbours brake up
  to the environment's IDM limit for a cut-in, so without it a lane change in front of a fast
  follower passed as collision-free;
* a cut-in not trusted to yield: a box overlap, at any step, with a neighbour as predicted
  (not reacting) while the ego moves is at fault unless that neighbour followed the ego in its
  lane at step 0. The rollout's reacting neighbours brake (and stop drifting) for an ego ahead
  of them, so a car drifting in alongside "yields" there; a log-replayed one does not. A
  follower is still trusted to brake for its leader;
* drivable area on the footprint: a corner of the ego's full box outside every lane band
  (x clamped to the road's x range, as the centre test of the environment model);
* headway: the bumper gap to the nearest vehicle ahead overlapping the ego laterally must be
  at least ``d0_m + time_gap_s * v`` and at least ``ttc_min_s`` times the closing speed
  (TTC); the worst shortfall over the steps is the candidate's ``deficit_m``.

Selection (``select``): the candidates without an at-fault collision, unsafe merge, off-road
corner or deficit are allowed, those among them whose rollout touches nothing (no excused
contact either) first (tier 0); if none, those without the first three whose
deficit is within ``deficit_tolerance_m`` of the smallest (tier 1); if none (tier 2,
``unavoidable_by_judge``), those without an unsafe merge or off-road corner whose predicted
contacts and overlaps the closed loop's own rule does not blame on the ego and whose partners
are behind the ego's centre (not ``blamed``), again by the smallest deficit: the two rules
stricter than that one (a cut-in is not trusted to yield, a contact with a partner ahead is
never excused) are there so that the ego yields when it can, and when no candidate can (a
vehicle from behind or alongside predicted to drift into the ego's side: braking does not get
out of its way) the fallback's hard braking in the lane is no safer than keeping the lane. A
partner ahead is not left to the rule: braking does get out of its way, and the rule's verdict
on it turns with the contact's timing (a car cutting in ahead is the ego's `front` once it has
been in the ego's lane for the reaction time, so one drifting slower than predicted turns an
excused contact into an at-fault one); if none, the fallback (tier 3, ``FALLBACK_TIER``: the
strongest braking in the lane, ``core.driving_candidates``). The learned reward ranks the
allowed ones. ``mode='off'``: everything allowed (the paper's planner).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)
from .closed_loop_fault import FaultConfig

if TYPE_CHECKING:      # types only: the kernel cache's digest follows compiled modules' imports
    from .environment import Rollout
    from .road import Road
    from .types import Scene


class SafetyMode(enum.StrEnum):
    """Whether the safety layer filters candidates before the reward ranks them."""

    EXCLUDE = "exclude"
    OFF = "off"


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the safety layer (SI). Enums accept their string values."""

    mode: SafetyMode = SafetyMode.EXCLUDE
    d0_m: float = 1.0                  # standstill gap
    time_gap_s: float = 0.5            # gap per m/s of the ego's speed
    ttc_min_s: float = 1.0
    deficit_tolerance_m: float = 0.0
    lane_keep_s: float = 2.0
    standstill_mps: float = 0.2
    lateral_margin_m: float = 0.2      # a vehicle ahead counts when boxes overlap laterally + this
    b_safe_mps2: float = 2.0           # braking a lane change may impose on the new follower
    # when every candidate is excluded: allow those the closed loop's at-fault rule alone does
    # not blame (tier 2) before the fallback (see the module docstring)
    unavoidable_by_judge: bool = True
    # the closed loop's at-fault rule (its reaction time, standstill speed, tie): a predicted
    # contact that rule blames on the ego is at fault here too
    fault: FaultConfig = field(default_factory=FaultConfig)

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "mode", SafetyMode(self.mode))
        except ValueError:
            raise ValueError(f"safety mode must be one of {[m.value for m in SafetyMode]}, "
                             f"not {self.mode!r}") from None
        if min(self.d0_m, self.time_gap_s, self.ttc_min_s, self.deficit_tolerance_m) < 0:
            raise ValueError("safety thresholds must be >= 0")
        if not self.b_safe_mps2 > 0:
            raise ValueError("b_safe_mps2 must be > 0")


@dataclass(frozen=True)
class SafetyAssessment:
    """Per candidate (M,): at-fault collision, footprint off the drivable area, headway
    deficit [m] (0: none), and the allowed mask chosen by ``select``; ``tier`` 0 all checks
    passed, 1 best deficit only, 2 only the closed loop's rule excuses the contacts,
    ``FALLBACK_TIER`` nothing allowed (the fallback drives); ``unsafe_merge``: a lane change
    the new follower would have to brake harder than ``b_safe_mps2`` for; ``blamed``: an
    at-fault predicted contact or overlap that the closed loop's at-fault rule blames on the
    ego, or whose partner is not behind the ego's centre (tier 2 excuses neither)."""

    at_fault: np.ndarray
    offroad: np.ndarray
    deficit_m: np.ndarray
    allowed: np.ndarray
    tier: int
    unsafe_merge: np.ndarray | None = None
    blamed: np.ndarray | None = None


FALLBACK_TIER = 3           # the tier at which nothing is allowed and the fallback drives


@njit(cache=True, inline="always")
def _lane_of(x, y, lanes):
    best, q_best = math.inf, -1
    for q in range(lanes.shape[1]):
        if lanes[2, q] <= x <= lanes[3, q]:
            d = abs(y - lanes[0, q])
            if d < best:
                best, q_best = d, q
    return q_best


@njit(cache=True, inline="always")
def _inside_from(x, y, lanes, x_lo, x_hi, hint):
    """(the point lies inside some lane band, x clamped to the road's x range; the lane found
    holding it, else ``hint``): lane ``hint`` (the last found, -1: none) is tried first;
    whether some lane holds the point does not depend on the order they are tried in."""
    xc = min(max(x, x_lo), x_hi)
    if hint >= 0 and lanes[2, hint] <= xc <= lanes[3, hint] and \
            abs(y - lanes[0, hint]) <= lanes[1, hint] / 2:
        return True, hint
    for q in range(lanes.shape[1]):
        if lanes[2, q] <= xc <= lanes[3, q] and abs(y - lanes[0, q]) <= lanes[1, q] / 2:
            return True, q
    return False, hint


@njit(cache=True, inline="always")
def _leaves_lane(x, y, h, L, W, lanes):
    """The footprint's y is not inside the band of the lane its centre is in
    (``closed_loop_fault._leaves_lane``)."""
    q = _lane_of(x, y, lanes)
    if q < 0:
        return True
    c, s = math.cos(h), math.sin(h)
    for a in (-0.5, 0.5):
        for b in (-0.5, 0.5):
            if abs(y + a * L * s + b * W * c - lanes[0, q]) > lanes[1, q] / 2:
                return True
    return False


@njit(cache=True, inline="always")
def _judged_at_fault(m_e, m, j, k, ex, ey, ev, eh, nx, ny, present, L_e, W_e, lanes,
                     react_steps, v_stopped, tie):
    """``closed_loop_fault.attribute`` of the contact at step k with partner j (without its
    first-seen rule: a predicted vehicle is observed now); before = ``react_steps`` earlier."""
    if abs(ev[m_e, k]) < v_stopped:
        return False
    kb = max(0, k - react_steps)
    px, py = nx[m, j, k], ny[m, j, k]
    px0, py0 = (nx[m, j, kb], ny[m, j, kb]) if present[m, j, kb] else (px, py)
    q = _lane_of(ex[m_e, k], ey[m_e, k], lanes)
    if q >= 0 and q == _lane_of(ex[m_e, kb], ey[m_e, kb], lanes) and \
            q == _lane_of(px, py, lanes) and q == _lane_of(px0, py0, lanes):
        return math.copysign(1.0, ev[m_e, k]) * (                  # front, else rear
            (px - ex[m_e, k]) * math.cos(eh[m_e, k]) + (py - ey[m_e, k]) * math.sin(eh[m_e, k])
        ) > 0.0
    gap0 = py0 - ey[m_e, kb]
    side = math.copysign(1.0, gap0 if gap0 != 0.0 else py - ey[m_e, k])
    diff = side * (ey[m_e, k] - ey[m_e, kb]) + side * (py - py0)
    return diff > tie or (diff >= -tie and _leaves_lane(ex[m_e, k], ey[m_e, k], eh[m_e, k],
                                                         L_e, W_e, lanes))


PRUNE_STEPS = 8         # the steps of one window of the lateral prune (``assess_kernel``)
PRUNE_MARGIN_M = 1e-6   # far above the rounding of the bound and of the tests it stands for


@njit(cache=True, nogil=True)
def _neighbour_windows(nx, ny, present, n_windows):
    """Per (candidate or 1, neighbour, window of ``PRUNE_STEPS`` steps from step 1): the
    neighbour's x and y range over its present steps there (rows x_lo, x_hi, y_lo, y_hi), and
    whether it is present there at all and finite (row 4: 1 none present, 0 some, NaN some
    non-finite value)."""
    Mn, N, S1 = nx.shape
    out = np.empty((Mn, N, n_windows, 5))
    for m in range(Mn):
        for i in range(N):
            for w in range(n_windows):
                x_lo, x_hi, y_lo, y_hi = math.inf, -math.inf, math.inf, -math.inf
                empty, finite = 1.0, True
                for k in range(1 + w * PRUNE_STEPS, min(S1, 1 + (w + 1) * PRUNE_STEPS)):
                    if not present[m, i, k]:
                        continue
                    x, y = nx[m, i, k], ny[m, i, k]
                    empty = 0.0
                    if not (math.isfinite(x) and math.isfinite(y)):
                        finite = False
                        continue
                    x_lo, x_hi = min(x_lo, x), max(x_hi, x)
                    y_lo, y_hi = min(y_lo, y), max(y_hi, y)
                out[m, i, w, 0], out[m, i, w, 1] = x_lo, x_hi
                out[m, i, w, 2], out[m, i, w, 3] = y_lo, y_hi
                out[m, i, w, 4] = empty if finite else math.nan
    return out


@njit(cache=True, inline="always")
def _near_in_window(nb, m, cs, ex, ey, m_e, k0, k1, reach, near):
    """The neighbours (in index order, into ``near``; their count returned) that may come
    within ``reach`` [m] (+ ``PRUNE_MARGIN_M``) of the ego's heading line laterally at some step
    k0..k1 of candidate m_e: at each such step the lateral distance |dy c - dx s| is at least
    |dy| min|c| - |dx| max|s| over the window, with |dy|, |dx| bounded by the two x and y
    ranges. A neighbour not present there is left out; a non-finite value keeps it."""
    x_lo, x_hi, y_lo, y_hi = math.inf, -math.inf, math.inf, -math.inf
    c_min, s_max = math.inf, 0.0
    finite = True
    for k in range(k0, k1 + 1):
        x, y = ex[m_e, k], ey[m_e, k]
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(cs[0, k]) and
                math.isfinite(cs[1, k])):
            finite = False
        x_lo, x_hi = min(x_lo, x), max(x_hi, x)
        y_lo, y_hi = min(y_lo, y), max(y_hi, y)
        c_min, s_max = min(c_min, abs(cs[0, k])), max(s_max, abs(cs[1, k]))
    w, n = (k0 - 1) // PRUNE_STEPS, 0
    for i in range(nb.shape[1]):
        flag = nb[m, i, w, 4]
        if flag == 1.0:                          # not present in the window
            continue
        if finite and flag == 0.0:
            dy = max(nb[m, i, w, 2] - y_hi, y_lo - nb[m, i, w, 3], 0.0)
            dx = max(nb[m, i, w, 1] - x_lo, x_hi - nb[m, i, w, 0])
            if dy * c_min - dx * s_max > reach[i] + PRUNE_MARGIN_M:
                continue
        near[n] = i
        n += 1
    return n


@njit(cache=True, nogil=True)
def assess_kernel(ex, ey, ev, eh, stop, collided, partner, nx, ny, nv, nh, present, L_e, W_e,
                  nlen, nwid, lanes, x_lo, x_hi, d0, tgap, ttc_min, keep_steps, v_still,
                  lat_margin, b_safe, react_steps, v_stopped, tie, at_fault, offroad, deficit,
                  unsafe_merge, blamed, ecs):
    """``ecs`` (2, M, S+1): cos and sin of the headings eh, as the rollout computed them
    (``kernels.rollout_candidate``: the same C library calls on the same values), or (0, 0, 0):
    computed here. The checks of every candidate (ego (M, S+1), neighbours (M, N, S+1), read only
    where present: the rollout's own views, no copies; or (1, N, S+1): the same neighbours
    for every candidate) into at_fault, offroad, deficit, unsafe_merge, blamed (M,). A
    neighbour that cannot come laterally within the overlap or the margin of the ego's heading
    line at any step of a window of ``PRUNE_STEPS`` steps is not visited there
    (``_near_in_window``: it would pass neither test, the same results); the others are
    visited in index order at every step, as without the prune."""
    M, S1 = ex.shape
    N = nx.shape[1]
    has_lanes = lanes.shape[1] > 0
    shared = nx.shape[0] == 1
    half_l, half_w = np.empty(N), np.empty(N)      # the pair's half sizes, as the tests write them
    reach = np.empty(N)          # farther laterally than this, a neighbour is skipped (below)
    for i in range(N):
        half_l[i], half_w[i] = (L_e + nlen[i]) / 2, (W_e + nwid[i]) / 2
        reach[i] = half_w[i] + lat_margin if lat_margin >= 0.0 else \
            (half_w[i] if lat_margin < 0.0 else math.nan)           # NaN: never skipped
    n_windows = max(1, (S1 - 1 + PRUNE_STEPS - 1) // PRUNE_STEPS)
    nb = _neighbour_windows(nx, ny, present, n_windows)
    cs = np.empty((2, S1))
    has_cs = ecs.shape[0] == 2
    near = np.empty(N, np.int64)
    for m_e in range(M):
        m = 0 if shared else m_e
        k_end = stop[m_e]
        at_fault[m_e] = False
        blamed[m_e] = False
        if collided[m_e]:
            j, k = partner[m_e], k_end
            c, s = (ecs[0, m_e, k], ecs[1, m_e, k]) if has_cs else \
                (math.cos(eh[m_e, k]), math.sin(eh[m_e, k]))
            along = (nx[m, j, k] - ex[m_e, k]) * c + (ny[m, j, k] - ey[m_e, k]) * s
            kb = max(0, k - keep_steps)
            kept = (not has_lanes) or _lane_of(ex[m_e, k], ey[m_e, k], lanes) == \
                _lane_of(ex[m_e, kb], ey[m_e, kb], lanes)
            if ev[m_e, k] < 0.0:                  # reversing: "behind" is where it goes
                along = -along
            judged = _judged_at_fault(m_e, m, j, k, ex, ey, ev, eh, nx, ny, present, L_e,
                                      W_e, lanes, react_steps, v_stopped, tie)
            at_fault[m_e] = not ((along < 0.0 and kept) or abs(ev[m_e, k]) <= v_still) or judged
            # tier 2 excuses an at-fault contact only with a partner behind (see ``blamed``)
            blamed[m_e] = judged or (at_fault[m_e] and not along < 0.0)
        q0 = _lane_of(ex[m_e, 0], ey[m_e, 0], lanes) if has_lanes else -1
        merge_bad = False
        off = False
        worst = 0.0
        corner_lane = -1                              # the lane last found holding a corner
        if has_cs:
            c0, s0 = ecs[0, m_e, 0], ecs[1, m_e, 0]
            for k in range(1, k_end + 1):
                cs[0, k], cs[1, k] = ecs[0, m_e, k], ecs[1, m_e, k]
        else:
            c0, s0 = math.cos(eh[m_e, 0]), math.sin(eh[m_e, 0])
            for k in range(1, k_end + 1):
                cs[0, k], cs[1, k] = math.cos(eh[m_e, k]), math.sin(eh[m_e, k])
        n_near = 0
        for k in range(1, k_end + 1):
            x, y, h, v = ex[m_e, k], ey[m_e, k], eh[m_e, k], ev[m_e, k]
            c, s = cs[0, k], cs[1, k]
            if (k - 1) % PRUNE_STEPS == 0:   # a neighbour laterally beyond reach at every step
                # of this window is left out: it is neither overlapped nor within the margin
                n_near = _near_in_window(nb, m, cs, ex, ey, m_e, k,
                                         min(k_end, k + PRUNE_STEPS - 1), reach, near)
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
            for a_i in range(n_near):
                i = near[a_i]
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
                # the closing speeds below are at most |nv| -/+ v (|cos| <= 1, each rounding
                # monotone): when that bound already decides the test, the cosine is not needed
                nv_i, nh_i = nv[m, i, k], nh[m, i, k]
                bounded = math.isfinite(nv_i) and math.isfinite(nh_i)
                if along <= 0.0:
                    if merging and not merge_bad:      # the new follower, as predicted
                        gap_r = -along - half_l[i]
                        top = max(abs(nv_i) - v, 0.0)
                        if not (bounded and b_safe > 0.0 and
                                gap_r >= d0 + top * top / (2.0 * b_safe)):
                            closing_r = max(nv_i * math.cos(nh_i - h) - v, 0.0)
                            merge_bad = gap_r < d0 + closing_r * closing_r / (2.0 * b_safe)
                    continue
                gap = along - half_l[i]
                if bounded and ttc_min >= 0.0 and \
                        max(d0 + tgap * v, ttc_min * (v + abs(nv_i))) - gap < worst:
                    continue                          # worst stays
                closing = v - nv_i * math.cos(nh_i - h)
                need = max(d0 + tgap * v, ttc_min * closing)
                worst = max(worst, need - gap)
        offroad[m_e] = off
        deficit[m_e] = worst
        unsafe_merge[m_e] = merge_bad


def assess(ro: Rollout, road: Road, config: SafetyConfig, scene: Scene | None = None
           ) -> SafetyAssessment:
    """The checks of every candidate of a rollout, and the allowed set (see the module
    docstring). The neighbours are the rollout's own when it recorded them; else those of
    ``scene`` (the predicted scene it ran in, shared by every candidate: the vehicles ahead do
    not react to the ego, and a reacting follower only brakes, so its predicted position is the
    conservative one for the at-fault test)."""
    M = ro.n_candidates
    if ro.neighbour_x is not None:
        nx, ny, nv, nh, pres = (ro.neighbour_x, ro.neighbour_y, ro.neighbour_v,
                                ro.neighbour_heading, ro.neighbour_present)
    elif scene is not None:                  # (1, N, S+1): shared by every candidate
        S1 = ro.steps + 1
        vx, vy = scene.neighbour_vx[:, :S1], scene.neighbour_vy[:, :S1]
        nx, ny = scene.neighbour_x[None, :, :S1], scene.neighbour_y[None, :, :S1]
        nv, nh = np.hypot(vx, vy)[None], np.arctan2(vy, vx)[None]
        pres = np.asarray(scene.neighbour_present, np.bool_)[None, :, :S1]
    else:
        raise ValueError("the safety layer needs the rollout's neighbours or its scene")
    at_fault, offroad = np.empty(M, np.bool_), np.empty(M, np.bool_)
    deficit, merge, blamed = np.empty(M), np.empty(M, np.bool_), np.empty(M, np.bool_)
    f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    _w, x_lo, x_hi = road.kernel_shape
    dt = float(ro.dt_s) if ro.dt_s else 0.1
    assess_kernel(f64(ro.x), f64(ro.y), f64(ro.vx), f64(ro.heading),
                  np.ascontiguousarray(ro.stop_step, np.int64),
                  np.ascontiguousarray(ro.collided, np.bool_),
                  np.ascontiguousarray(ro.collision_with, np.int64), nx, ny, nv, nh, pres,
                  float(ro.ego_length), float(ro.ego_width), f64(ro.neighbour_length),
                  f64(ro.neighbour_width), road.lane_table, float(x_lo), float(x_hi),
                  *kernel_thresholds(config, dt), at_fault, offroad, deficit, merge, blamed,
                  NO_COSINES)
    return select(at_fault, offroad, deficit, config, merge, np.asarray(ro.collided, np.bool_),
                  blamed)


NO_COSINES = np.empty((0, 0, 0))     # assess_kernel's ecs: compute the cosines and sines


def kernel_thresholds(config: SafetyConfig, dt_s: float) -> tuple:
    """``assess_kernel``'s arguments from d0 to the tie, in its order (steps on a grid of
    ``dt_s``)."""
    f = config.fault
    return (float(config.d0_m), float(config.time_gap_s), float(config.ttc_min_s),
            int(round(config.lane_keep_s / dt_s)), float(config.standstill_mps),
            float(config.lateral_margin_m), float(config.b_safe_mps2),
            int(round(f.reaction_s / dt_s)), float(f.stopped_speed_mps), float(f.tie_m))


@njit(cache=True, nogil=True)
def select_kernel(at_fault, offroad, deficit, unsafe_merge, contact, blamed, tolerance,
                  by_judge, allowed) -> int:
    """``select`` in one compiled pass (mode exclude, with the unsafe merges, contacts and
    blamed flags (M,)): the allowed mask into ``allowed`` (M,), the tier returned. The
    smallest deficit of a tier is NumPy's minimum (NaN when one is NaN: nothing allowed)."""
    M = at_fault.shape[0]
    n_clear = n_safe = 0
    for m in range(M):
        if not offroad[m] and not unsafe_merge[m] and not at_fault[m] and deficit[m] <= 0.0:
            n_safe += 1
            n_clear += not contact[m]
    if n_safe:
        for m in range(M):
            allowed[m] = not offroad[m] and not unsafe_merge[m] and not at_fault[m] and \
                deficit[m] <= 0.0 and (n_clear == 0 or not contact[m])
        return 0
    for tier in (1, 2):
        if tier == 2 and not by_judge:
            break
        best, found = math.inf, False
        for m in range(M):
            if not offroad[m] and not unsafe_merge[m] and \
                    not (at_fault[m] if tier == 1 else blamed[m]):
                found = True
                if math.isnan(deficit[m]) or math.isnan(best):
                    best = math.nan
                elif deficit[m] < best:
                    best = deficit[m]
        if found:
            limit = best + tolerance
            for m in range(M):
                allowed[m] = not offroad[m] and not unsafe_merge[m] and \
                    not (at_fault[m] if tier == 1 else blamed[m]) and deficit[m] <= limit
            return tier
    for m in range(M):
        allowed[m] = False
    return FALLBACK_TIER


def select(at_fault: np.ndarray, offroad: np.ndarray, deficit: np.ndarray,
           config: SafetyConfig, unsafe_merge: np.ndarray | None = None,
           contact: np.ndarray | None = None, blamed: np.ndarray | None = None
           ) -> SafetyAssessment:
    """The allowed candidates by tier (see the module docstring): ``select_kernel``, the one
    form of the rule (flags not given are all False; tier 2 needs ``blamed``)."""
    M = np.asarray(at_fault).size
    if config.mode == SafetyMode.OFF:
        return SafetyAssessment(at_fault, offroad, deficit, np.ones(M, bool), 0, unsafe_merge,
                                blamed)
    def flag(a):
        return np.zeros(M, np.bool_) if a is None else np.ascontiguousarray(a, np.bool_)

    allowed = np.empty(M, np.bool_)
    tier = select_kernel(flag(at_fault), flag(offroad),
                         np.ascontiguousarray(deficit, np.float64), flag(unsafe_merge),
                         flag(contact), flag(blamed), float(config.deficit_tolerance_m),
                         bool(config.unavoidable_by_judge and blamed is not None), allowed)
    return SafetyAssessment(at_fault, offroad, deficit, allowed, tier, unsafe_merge, blamed)
