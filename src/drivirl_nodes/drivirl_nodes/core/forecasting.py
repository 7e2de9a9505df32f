"""Traffic forecasting: IDM + MOBIL for all vehicles jointly (compiled), and constant velocity.

The forecasting model of the paper's Table 3: the neighbours of a scene no longer replay their
logs but are simulated from their step-0 states. Longitudinal motion is IDM toward the leader in
the own lane (continuous-road search, bumper-to-bumper gaps); lane changes are MOBIL decisions
taken every ``decision_period_s`` and executed as a smooth quintic lateral motion over
``lane_change_s`` (about 3 s).

The simulation is one numba kernel (``cache=True``), written as the plain loop over time steps
and vehicles: for each vehicle its lane, its leader (a scan of the population: tens of
vehicles), IDM (the one definition, ``core.idm.acceleration``) and, every decision period, MOBIL
(``core.idm.incentive``) toward the lanes :func:`side_targets` admits. The former NumPy version
is the reference in ``tests/reference/forecasting_ref.py``; the two agree to 1e-9.

Desired speed: by default each vehicle's v0 is its current (step-0) speed, so a free vehicle
cruises and a blocked one has a MOBIL incentive to pass. The reference code implicitly used a
fixed 15 m/s for its baseline ego (docs/method.md §14.1); pass ``v0=15.0`` to reproduce that.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numba import njit

from . import numba_cache  # first: where the compiled kernels are cached
from .borrowed import borrowed, keep_alive
from .forecast_leaders import SCAN_UP_TO, neighbours_of, sort_population
from .forecast_mobil import idm_of, mobil_direction, speed_of
from .idm import (
    BASELINE_IDM,
    PAPER_MOBIL,
    IDMParams,
    MOBILParams,
    side_thresholds,
)
from .lane_kernels import ends_cell
from .road import LANE_KINDS, Lane, Road
from .types import DT_S, HORIZON_STEPS, Scene

NO_LANE = -1                                            # kind code of "no lane"
HOV, AUXILIARY, ON_RAMP, OFF_RAMP = (LANE_KINDS.index(k) for k in
                                     ("hov", "auxiliary", "on_ramp", "off_ramp"))
MIN_V0_FIXED_MPS = 0.1    # desired speed of a fixed (non-reacting) vehicle as a follower, floor


@dataclass
class Forecast:
    """Forecast states of N vehicles over ``steps`` steps: arrays (N, steps+1), index 0 = now."""

    ids: np.ndarray               # (N,) int64
    x: np.ndarray                 # m
    y: np.ndarray                 # m (left positive)
    vx: np.ndarray                # m/s
    vy: np.ndarray | None = None  # m/s
    dt_s: float = DT_S
    model: str = "idm_mobil"
    lane_changes: np.ndarray | None = None   # (N,) int, lane changes started per vehicle
    lane_index: np.ndarray | None = None     # (N, steps+1) int, Road.lane_index of (x, y)

    @property
    def steps(self) -> int:
        return int(self.x.shape[1]) - 1


@dataclass
class FixedTraffic:
    """Vehicles that are not simulated but take part as leaders/followers (e.g. logged traffic).

    x, y, vx: (F, steps+1) [m, m, m/s]; present: (F, steps+1) bool; length: (F,) [m].
    """

    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    length: np.ndarray
    present: np.ndarray | None = None


# ---- the road and the parameters as the kernel reads them ---------------------------------------
class ForecastLanes(NamedTuple):
    """Lane bands (L,) of the road: centre y, width [m], x range [m], kind (index into
    ``LANE_KINDS``); ``default_width`` [m]: the band width of a vehicle outside every lane."""

    centre: np.ndarray
    width: np.ndarray
    x_start: np.ndarray
    x_end: np.ndarray
    kind: np.ndarray
    default_width: float


class IDMArgs(NamedTuple):
    """``IDMParams`` as scalars (SI), in the argument order of ``core.idm.acceleration``."""

    a_max: float
    b: float
    tau: float
    s0: float
    delta: float
    a_clip: float
    floor_dynamic_term: bool


class MOBILArgs(NamedTuple):
    """``MOBILParams`` as scalars: thresholds per side (``side_thresholds``) [m/s^2], the
    incentive's desired-speed floor [m/s] (-inf: none) and the lane-kind rules."""

    politeness: float
    b_safe: float
    threshold_left: float
    threshold_right: float
    desired_speed_min: float
    lane_rules: bool
    auxiliary_bias: float
    ramp_exit_bonus: float


def forecast_lanes(road: Road) -> ForecastLanes:
    """The kernel's view of ``road`` (default width: the median lane width); cached per road
    (frozen), the online forecaster asks for the same road every cycle: by the road object
    first (hashing a road's lanes costs more than the lookup), then by its value."""
    hit = _LANES_OF.get(id(road))
    if hit is not None and hit[0] is road:
        return hit[1]
    lanes = _forecast_lanes(road)
    if len(_LANES_OF) >= 32:
        _LANES_OF.clear()
    _LANES_OF[id(road)] = (road, lanes)       # the road held: its id stays its own
    return lanes


_LANES_OF: dict[int, tuple[Road, ForecastLanes]] = {}


@lru_cache(maxsize=32)
def _forecast_lanes(road: Road) -> ForecastLanes:
    def f(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a, dtype=np.float64)
    widths = f(road.widths)
    kinds = np.array([LANE_KINDS.index(ln.kind) for ln in road.lanes], dtype=np.int64)
    return ForecastLanes(f(road.centres), widths, f(road.x_starts), f(road.x_ends), kinds,
                         float(np.median(widths)) if widths.size else math.nan)


def _params(convert, p):
    """convert(p), cached for hashable (scalar) parameters."""
    try:
        return convert(p)
    except TypeError:           # array fields: unhashable; _scalar refuses them
        return convert.__wrapped__(p)


def _scalar(name: str, value) -> float:
    if np.ndim(value) != 0:
        raise ValueError(f"the forecaster takes one value of {name}, not an array")
    return float(value)


@lru_cache(maxsize=32)
def idm_args(p: IDMParams) -> IDMArgs:
    return IDMArgs(*(_scalar(f"IDMParams.{k}", getattr(p, k)) for k in IDMArgs._fields[:-1]),
                   bool(p.floor_dynamic_term))


@lru_cache(maxsize=32)
def mobil_args(p: MOBILParams) -> MOBILArgs:
    th_left, th_right = side_thresholds(p)
    v_min = -math.inf if p.desired_speed_mps is None else p.desired_speed_mps
    return MOBILArgs(_scalar("politeness", p.politeness), _scalar("b_safe", p.b_safe),
                     _scalar("a_threshold", th_left), _scalar("a_threshold", th_right),
                     _scalar("desired_speed_mps", v_min), bool(p.lane_rules),
                     _scalar("auxiliary_bias", p.auxiliary_bias),
                     _scalar("ramp_exit_bonus", p.ramp_exit_bonus))


# ---- lanes --------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def own_lane(x, y, lanes) -> int:
    """Index of the nearest lane (|y - centre|) whose x range holds x; -1: none
    (``Road.lane_index``; ties: the first lane)."""
    best, q_best = math.inf, -1
    for q in range(lanes.centre.size):
        if lanes.x_start[q] <= x <= lanes.x_end[q]:
            d = abs(y - lanes.centre[q])
            if d < best:
                best, q_best = d, q
    return q_best


@njit(cache=True, inline="always")
def own_lane_cell(x, lanes):
    """(lo, hi): the open interval around x holding no lane's x start or end, where
    ``own_lane`` at a given y answers as at x; (NaN, NaN) when x is one of them
    (``lane_kernels.ends_cell`` of the forecaster's lanes)."""
    return ends_cell(x, lanes.x_start, lanes.x_end)


@njit(cache=True, nogil=True)
def side_lane(x, q_own, sign, lanes) -> int:
    """The lane next to ``q_own`` on side ``sign`` (+1 left, -1 right) at x: one own-lane width
    away (within 25 %), x range holding x, the closest such; -1: none (``Road.lane_neighbours``)."""
    if q_own < 0:
        return -1
    c_own, w_own = lanes.centre[q_own], lanes.width[q_own]
    best, q_best = math.inf, -1
    for q in range(lanes.centre.size):
        if lanes.x_start[q] <= x <= lanes.x_end[q]:
            off = abs(lanes.centre[q] - c_own - sign * w_own)
            if off <= 0.25 * w_own and off < best:
                best, q_best = off, q
    return q_best


@njit(cache=True, nogil=True)
def side_targets(x, y, hov_allowed, lanes, mp):
    """(left y, right y, left bias, right bias) of MOBIL's targets at (x, y) [m, m/s^2]; a
    forbidden or missing side has y NaN. The lane rules by kind: see :func:`mobil_targets`."""
    return side_targets_of(own_lane(x, y, lanes), x, hov_allowed, lanes, mp)


@njit(cache=True, inline="always")
def side_targets_of(q_own, x, hov_allowed, lanes, mp):
    """``side_targets`` of a vehicle at x in lane ``q_own`` (``own_lane`` of its position)."""
    k_own = lanes.kind[q_own] if q_own >= 0 else NO_LANE
    target_l = target_r = math.nan
    bias_l = bias_r = 0.0
    for side in range(2):
        q = side_lane(x, q_own, 1.0 if side == 0 else -1.0, lanes)
        k = lanes.kind[q] if q >= 0 else NO_LANE
        ok = q >= 0 and k != ON_RAMP and k != OFF_RAMP
        bias = 0.0
        if mp.lane_rules:
            ok = ok and (k != HOV or hov_allowed or k_own == HOV)
            if k == AUXILIARY:
                bias -= mp.auxiliary_bias
            if k_own == ON_RAMP:
                bias += mp.ramp_exit_bonus
        target = lanes.centre[q] if ok else math.nan
        if side == 0:
            target_l, bias_l = target, bias
        else:
            target_r, bias_r = target, bias
    return target_l, target_r, bias_l, bias_r


@njit(cache=True, nogil=True)
def _side_targets_all(x, y, hov_allowed, lanes, mp, left, right, bias):
    for i in range(x.size):
        left[i], right[i], bias[i, 0], bias[i, 1] = side_targets(x[i], y[i], hov_allowed[i],
                                                                 lanes, mp)


def mobil_targets(road: Road, x: np.ndarray, y: np.ndarray, mobil: MOBILParams,
                  hov_allowed: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left y, right y, side bias (..., 2) [m/s^2]) of MOBIL's targets: the lane rules by kind.

    Always: ramps are never entered (on-ramps only left, off-ramps not modelled: routes are
    unknown). With ``mobil.lane_rules``: an HOV lane only for drivers in ``hov_allowed``
    (default: none), an auxiliary lane costs ``auxiliary_bias``, leaving an on-ramp earns
    ``ramp_exit_bonus``. Forbidden sides get NaN (no lane). The one place of these rules
    (:func:`side_targets`): the forecaster, the IDM+MOBIL baseline and the synthetic traffic.
    """
    xb, yb = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    allowed = np.zeros(xb.shape, bool) if hov_allowed is None else \
        np.broadcast_to(np.asarray(hov_allowed, bool), xb.shape)
    n = xb.size
    left, right, bias = np.empty(n), np.empty(n), np.empty((n, 2))
    _side_targets_all(np.ascontiguousarray(xb).ravel(), np.ascontiguousarray(yb).ravel(),
                      np.ascontiguousarray(allowed).ravel(), forecast_lanes(road),
                      _params(mobil_args, mobil), left, right, bias)
    return left.reshape(xb.shape), right.reshape(xb.shape), bias.reshape(xb.shape + (2,))


@njit(cache=True, nogil=True)
def smoothstep5(tau):
    """Quintic 0->1 with zero end velocity and acceleration: 10t^3 - 15t^4 + 6t^5."""
    t = min(max(tau, 0.0), 1.0)
    return t ** 3 * (10.0 - 15.0 * t + 6.0 * t * t)


@njit(cache=True, nogil=True)
def _finite_or_max(v):
    """np.nan_to_num of one value: NaN -> 0, +-inf -> +-largest float."""
    if math.isnan(v):
        return 0.0
    if math.isinf(v):
        return 1.7976931348623157e308 if v > 0 else -1.7976931348623157e308
    return v


# ---- the forecast ---------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def forecast_kernel(x0, y0, v_init, v_des, length, hov_allowed, hov_default, fx, fy, fv, fp,
                    flen, lanes, ip, mp, dt, n_lc, period, lane_changes, scan_up_to, out_x,
                    out_y, out_v, out_vy, out_lane, n_changes):
    """The joint IDM + MOBIL simulation of :func:`forecast_idm_mobil`: fills out_x/out_y/out_v
    (N, steps+1), out_vy (np.gradient of y), out_lane (the lane index of each state, -1: none)
    and n_changes (N,). Population = the N simulated
    vehicles, then the F fixed ones (their states at each step given). ``hov_default``: the
    vehicles in an HOV lane at step 0 may use one (``hov_allowed`` is filled). Leaders and
    followers: the scan up to ``scan_up_to`` simulated vehicles, else the walk along the
    population sorted once per step (``core.forecast_leaders``; the same vehicles)."""
    n, n_fix = x0.size, fx.shape[0]
    steps = out_x.shape[1] - 1
    n_pop = n + n_fix
    owned = (np.empty(n_pop), np.empty(n_pop), np.empty(n_pop), np.empty(n_pop),
             np.empty(n_pop), np.empty(n_pop), np.empty(n_pop, np.bool_),
             np.arange(n_pop), np.empty(n_pop, np.int64))
    # the helpers get borrowed views (no reference counts per call; core.borrowed), kept
    # alive to the end
    b = borrowed
    px, py, pv, pv0, plen, also, pres = (b(owned[0]), b(owned[1]), b(owned[2]), b(owned[3]),
                                         b(owned[4]), b(owned[5]), b(owned[6]))
    order, pos = b(owned[7]), b(owned[8])
    walk = n > scan_up_to
    n_present = -1                              # -1: not sorted, the helpers scan
    lanes = ForecastLanes(b(lanes.centre), b(lanes.width), b(lanes.x_start), b(lanes.x_end),
                          b(lanes.kind), lanes.default_width)
    plen[:n] = length
    plen[n:] = flen
    xc, yc, v = x0.copy(), y0.copy(), v_init.copy()
    changing = np.zeros(n, np.bool_)
    y_from, y_to = y0.copy(), np.full(n, math.nan)
    k_start = np.zeros(n, np.int64)
    own_y, half_w, acc = np.empty(n), np.empty(n), np.empty(n)
    # own lane found at y_lane, valid while y repeats and x stays in (x_lo, x_hi)
    y_lane, x_lo, x_hi = np.full(n, math.nan), np.full(n, math.nan), np.full(n, math.nan)
    q_lane = np.empty(n, np.int64)
    out_x[:, 0], out_y[:, 0], out_v[:, 0] = xc, yc, v
    n_changes[:] = 0
    if hov_default:
        for i in range(n):
            q = own_lane(x0[i], y0[i], lanes)
            hov_allowed[i] = q >= 0 and lanes.kind[q] == HOV
    dt2 = dt ** 2
    for k in range(steps):
        # -- the population now: simulated vehicles (a changing one also in its target lane)
        for i in range(n):
            px[i], py[i], pv[i], pv0[i] = xc[i], yc[i], v[i], v_des[i]
            pres[i] = math.isfinite(xc[i]) and math.isfinite(yc[i])
            also[i] = y_to[i] if changing[i] else math.nan
        for f in range(n_fix):
            j = n + f
            px[j], py[j] = fx[f, k], fy[f, k]
            pv[j] = _finite_or_max(fv[f, k])
            pv0[j] = max(pv[j], MIN_V0_FIXED_MPS)
            pres[j] = fp[f, k]
            also[j] = math.nan
        for i in range(n):
            if yc[i] == y_lane[i] and x_lo[i] < xc[i] < x_hi[i]:
                q = q_lane[i]
            else:
                q = own_lane(xc[i], yc[i], lanes)
                x_lo[i], x_hi[i] = own_lane_cell(xc[i], lanes) if yc[i] == y_lane[i] else \
                    (math.nan, math.nan)
                y_lane[i], q_lane[i] = yc[i], q
            out_lane[i, k] = q
            own_y[i] = lanes.centre[q] if q >= 0 else yc[i]
            half_w[i] = (lanes.width[q] if q >= 0 else lanes.default_width) / 2.0
        if walk:
            n_present = sort_population(order, pos, px, pres)

        # -- longitudinal: IDM to the one leader in the own lane (the target lane when changing)
        for i in range(n):
            band = y_to[i] if changing[i] else own_y[i]
            lead, _, gap, _ = neighbours_of(i, band, half_w[i], px, py, plen, pres, also, order,
                                            pos, n_present, False)
            acc[i] = idm_of(i, gap, speed_of(lead, pv), pv, pv0, ip)

        # -- lateral: MOBIL decisions every period for vehicles not changing lane
        if lane_changes and k % period == 0:
            for i in range(n):
                if changing[i]:
                    continue
                left, right, bias_l, bias_r = side_targets_of(out_lane[i, k], xc[i],
                                                              hov_allowed[i], lanes, mp)
                d = mobil_direction(i, own_y[i], half_w[i], left, right, bias_l, bias_r, px, py,
                                    pv, pv0, plen, pres, also, order, pos, n_present, acc[i],
                                    ip, mp)
                if d != 0:
                    changing[i] = True
                    y_from[i], y_to[i] = yc[i], (left if d > 0 else right)
                    k_start[i] = k
                    n_changes[i] += 1

        # -- integrate (ballistic, no reversing); lane changes along the quintic
        for i in range(n):
            a, vi = acc[i], v[i]
            v_next = vi + a * dt
            if v_next >= 0.0:
                xc[i] += vi * dt + 0.5 * a * dt2
            else:
                xc[i] += vi * vi / (2.0 * max(-a, 1e-9))
            v[i] = max(v_next, 0.0)
            if changing[i]:
                tau = (k + 1 - k_start[i]) / n_lc
                yc[i] = y_from[i] + (y_to[i] - y_from[i]) * smoothstep5(tau)
                if tau >= 1.0:
                    yc[i] = y_to[i]
                    changing[i] = False
            out_x[i, k + 1], out_y[i, k + 1], out_v[i, k + 1] = xc[i], yc[i], v[i]
    # -- lateral speed: np.gradient along time (central inside, one-sided at the ends)
    for i in range(n):
        out_lane[i, steps] = own_lane(xc[i], yc[i], lanes)
        if steps < 1:
            out_vy[i, 0] = 0.0
            continue
        out_vy[i, 0] = (out_y[i, 1] - out_y[i, 0]) / dt
        out_vy[i, steps] = (out_y[i, steps] - out_y[i, steps - 1]) / dt
        for k in range(1, steps):
            out_vy[i, k] = (out_y[i, k + 1] - out_y[i, k - 1]) / (2.0 * dt)
    keep_alive(owned)


def forecast_idm_mobil(ids: np.ndarray, x: np.ndarray, y: np.ndarray, vx: np.ndarray,
                       length: np.ndarray, width: np.ndarray, road: Road,
                       steps: int = HORIZON_STEPS, dt_s: float = DT_S,
                       idm: IDMParams = BASELINE_IDM, mobil: MOBILParams = PAPER_MOBIL,
                       v0: float | np.ndarray | None = None, decision_period_s: float = 1.0,
                       fixed: FixedTraffic | None = None, lane_change_s: float = 3.0,
                       lane_changes: bool = True,
                       hov_allowed: np.ndarray | None = None) -> Forecast:
    """Simulate all given vehicles jointly with IDM + MOBIL from their current states.

    ids, x, y [m], vx [m/s], length, width [m]: (N,) current states (finite; else ValueError).
    v0: desired speed [m/s] (scalar or (N,)); None = each vehicle's current speed. ``fixed``:
    optional non-reacting vehicles (e.g. logged neighbours) that the simulated ones follow and
    must not cut off. MOBIL runs at steps 0, P, 2P, ... (P = decision_period_s / dt_s) for
    vehicles not already changing lane, toward the lanes :func:`mobil_targets` admits
    (``hov_allowed`` (N,): may enter an HOV lane; default: those in one at step 0). While a
    vehicle changes lane it occupies both lanes for the others, and follows one leader itself:
    the one in the target lane (following the tighter of two leaders brakes twice for one
    change). IDM and MOBIL parameters are scalars here (one model for every vehicle).
    """
    def f64(a) -> np.ndarray:
        return np.ascontiguousarray(a, dtype=np.float64)

    ids = np.asarray(ids)
    x0, y0, lengths = f64(x).reshape(-1), f64(y).reshape(-1), f64(length).reshape(-1)
    v = np.maximum(f64(vx).reshape(-1), 0.0)
    n = x0.shape[0]
    v_des = v.copy() if v0 is None else f64(np.broadcast_to(np.asarray(v0, float), (n,)))
    for name, a in (("x", x0), ("y", y0), ("vx", v), ("length", lengths), ("v0", v_des)):
        if a.shape != (n,) or not np.all(np.isfinite(a)):
            raise ValueError(f"forecast_idm_mobil: {name} must be {n} finite values")
    lanes = forecast_lanes(road)
    if fixed is not None and np.asarray(fixed.x).shape[0]:
        fx, fy, fv = f64(fixed.x), f64(fixed.y), f64(fixed.vx)
        fp = np.isfinite(fx) & np.isfinite(fy)
        if fixed.present is not None:
            fp &= np.asarray(fixed.present, bool)
        if fx.shape[1] < steps + 1:
            raise ValueError(f"fixed traffic has {fx.shape[1]} samples, need {steps + 1}")
        flen = f64(fixed.length).reshape(-1)
    else:
        fx = fy = fv = np.empty((0, steps + 1))
        fp, flen = np.empty((0, steps + 1), bool), np.empty(0)
    hov = np.zeros(n, bool) if hov_allowed is None else \
        np.ascontiguousarray(np.broadcast_to(np.asarray(hov_allowed, bool), (n,)))
    X, Y, V, VY = (np.empty((n, steps + 1)) for _ in range(4))
    lane, n_changes = np.empty((n, steps + 1), np.int64), np.zeros(n, np.int64)
    forecast_kernel(x0, y0, v, v_des, lengths, hov, hov_allowed is None, fx, fy, fv,
                    np.ascontiguousarray(fp), flen, lanes, _params(idm_args, idm),
                    _params(mobil_args, mobil), float(dt_s),
                    max(1, int(round(lane_change_s / dt_s))),
                    max(1, int(round(decision_period_s / dt_s))), bool(lane_changes),
                    SCAN_UP_TO, X, Y, V, VY, lane, n_changes)
    return Forecast(ids, X, Y, V, VY, dt_s, "idm_mobil", n_changes, lane)


# ---- start-up --------------------------------------------------------------------------------
def warm_up() -> numba_cache.WarmUp:
    """Compile (or load from the on-disk cache) the forecaster's kernels by forecasting a small
    two-lane scene (a fixed vehicle, a lane change, the lane rules), so that the first real
    forecast is as fast as the hundredth. Safe to call more than once."""
    t0 = time.perf_counter()
    w = 3.6576
    road = Road("warm-up", 300.0, (Lane(1, 0.0, w, 0.0, 300.0, "hov"),
                                   Lane(2, -w, w, 0.0, 300.0, "main")))
    ego = FixedTraffic(np.linspace(60.0, 70.0, 13)[None], np.full((1, 13), -w),
                       np.full((1, 13), 10.0), np.array([4.5]))
    forecast_idm_mobil([1, 2], [40.0, 80.0], [-w, -w], [15.0, 5.0], [4.5, 4.5], [1.8, 1.8], road,
                       steps=12, fixed=ego, mobil=MOBILParams(lane_rules=True))
    mobil_targets(road, np.array([50.0]), np.array([-w]), PAPER_MOBIL)
    return numba_cache.warm_up_result("forecaster", time.perf_counter() - t0,
                                  (forecast_kernel, _side_targets_all))


def forecast_constant_velocity(ids: np.ndarray, x: np.ndarray, y: np.ndarray, vx: np.ndarray,
                               length: np.ndarray | None = None, width: np.ndarray | None = None,
                               road: Road | None = None, steps: int = HORIZON_STEPS,
                               dt_s: float = DT_S) -> Forecast:
    """Constant velocity along the road: x = x0 + vx0 * t, y = y0 (length/width/road unused)."""
    t = np.arange(steps + 1) * dt_s
    x = np.asarray(x, float)[:, None]
    vx = np.asarray(vx, float)[:, None]
    X = x + vx * t[None, :]
    Y = np.repeat(np.asarray(y, float)[:, None], steps + 1, axis=1)
    V = np.repeat(vx, steps + 1, axis=1)
    return Forecast(np.asarray(ids), X, Y, V, np.zeros_like(Y), dt_s, "constant_velocity",
                    np.zeros(X.shape[0], int))


def scene_with_forecast(scene: Scene, road: Road, model: str = "idm_mobil",
                        ego: str = "constant_velocity", **kwargs) -> Scene:
    """A copy of ``scene`` whose neighbours follow a forecast instead of their logs.

    The neighbours present at step 0 are forecast from their step-0 states (x, y, vx) with
    ``model`` ('idm_mobil' or 'constant_velocity'); the others are dropped. The result has all
    kept neighbours present at every step. With model 'idm_mobil' and ``ego='constant_velocity'``
    (default) the ego takes part as a non-reacting vehicle at its step-0 speed, so that its
    followers do not drive through it; ``ego='ignore'`` leaves it out. The ego's own log (the
    demonstration) is unchanged. kwargs go to :func:`forecast_idm_mobil`.
    """
    keep = np.asarray(scene.neighbour_present[:, 0], bool) & np.isfinite(scene.neighbour_x[:, 0])
    ids = scene.neighbour_ids[keep]
    x0, y0 = scene.neighbour_x[keep, 0], scene.neighbour_y[keep, 0]
    vx0 = np.nan_to_num(scene.neighbour_vx[keep, 0])
    L, W = scene.neighbour_length[keep], scene.neighbour_width[keep]
    steps, dt = scene.steps, scene.dt_s
    if model == "constant_velocity":
        fc = forecast_constant_velocity(ids, x0, y0, vx0, L, W, road, steps=steps, dt_s=dt)
    elif model == "idm_mobil":
        fixed = None
        if ego == "constant_velocity":
            ego_fc = forecast_constant_velocity([scene.ego_id], [scene.ego_x[0]], [scene.ego_y[0]],
                                                [scene.ego_vx[0]], steps=steps, dt_s=dt)
            fixed = FixedTraffic(ego_fc.x, ego_fc.y, ego_fc.vx, np.array([scene.ego_length]))
        elif ego != "ignore":
            raise ValueError(f"ego must be 'constant_velocity' or 'ignore', not {ego!r}")
        fc = forecast_idm_mobil(ids, x0, y0, vx0, L, W, road, steps=steps, dt_s=dt,
                                fixed=fixed, **kwargs)
    else:
        raise ValueError(f"unknown forecast model {model!r} (idm_mobil | constant_velocity)")
    idx = road.lane_index(fc.x, fc.y) if fc.lane_index is None else fc.lane_index
    lane = np.where(idx >= 0, road.lane_ids[np.clip(idx, 0, None)], 0)
    vy = fc.vy if fc.vy is not None else np.zeros_like(fc.y)
    return replace(scene, scene_id=f"{scene.scene_id}+{model}", neighbour_ids=ids,
                   neighbour_x=fc.x, neighbour_y=fc.y, neighbour_vx=fc.vx, neighbour_vy=vy,
                   neighbour_present=np.ones(fc.x.shape, bool),
                   neighbour_lane=lane.astype(scene.neighbour_lane.dtype, copy=False),
                   neighbour_length=L, neighbour_width=W)
