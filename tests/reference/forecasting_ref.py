"""Reference IDM + MOBIL forecaster (the former NumPy implementation of
``core/forecasting.py``), for equivalence tests and benchmarks.

The compiled ``forecast_idm_mobil`` and ``mobil_targets`` of the package must equal these to
1e-9. Vectorized over vehicles, one Python loop over time steps; the neighbour search and MOBIL
are ``core.idm.neighbours_in_lanes`` / ``core.idm.mobil_decide`` (NumPy, (Q, P) reductions).
"""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core.forecasting import FixedTraffic, Forecast
from drivirl_nodes.core.idm import (
    BASELINE_IDM,
    PAPER_MOBIL,
    IDMParams,
    MOBILParams,
    idm_acceleration,
    load_mobil,
    mobil_decide,
    neighbours_in_lanes,
)
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.types import DT_S, HORIZON_STEPS, Scene

SETTINGS = ("neighbours, ego CV, paper", "neighbours, ego CV, calibrated",
            "neighbours alone, v0 15", "ego among logged neighbours")


def _smoothstep5(tau: np.ndarray) -> np.ndarray:
    """Quintic 0->1 with zero end velocity and acceleration: 10t^3 - 15t^4 + 6t^5."""
    t = np.clip(tau, 0.0, 1.0)
    return t ** 3 * (10.0 - 15.0 * t + 6.0 * t * t)


def _lane_centre_width(road: Road, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre y and width of the nearest lane at (x, y); off the road: own y, median width."""
    idx = road.lane_index(x, y)
    ok = idx >= 0
    ii = np.clip(idx, 0, None)
    w_default = float(np.median(road.widths))
    return np.where(ok, road.centres[ii], y), np.where(ok, road.widths[ii], w_default)


def mobil_targets_ref(road: Road, x: np.ndarray, y: np.ndarray, mobil: MOBILParams,
                  hov_allowed: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left y, right y, side bias (Q, 2) [m/s^2]) of MOBIL's targets: the lane rules by kind.

    Always: ramps are never entered (on-ramps only left, off-ramps not modelled: routes are
    unknown). With ``mobil.lane_rules``: an HOV lane only for drivers in ``hov_allowed``
    (default: none), an auxiliary lane costs ``auxiliary_bias``, leaving an on-ramp earns
    ``ramp_exit_bonus``. Forbidden sides get NaN (no lane). The one place of these rules: the
    forecaster, the IDM+MOBIL baseline and the synthetic traffic all call it.
    """
    own, left, right = road.lane_neighbours(x, y)
    kinds = np.append(road.kinds, "none")            # index -1 -> "none"
    k_own = kinds[own]
    allowed = np.zeros(np.shape(own), bool) if hov_allowed is None else \
        np.broadcast_to(np.asarray(hov_allowed, bool), np.shape(own))
    sides, bias = [], np.zeros(np.shape(own) + (2,))
    for j, idx in enumerate((left, right)):
        k = kinds[idx]
        ok = (idx >= 0) & (k != "on_ramp") & (k != "off_ramp") & (k != "none")
        if mobil.lane_rules:
            ok &= (k != "hov") | allowed | (k_own == "hov")
            bias[..., j] -= np.where(k == "auxiliary", mobil.auxiliary_bias, 0.0)
            bias[..., j] += np.where(k_own == "on_ramp", mobil.ramp_exit_bonus, 0.0)
        sides.append(np.where(ok, road.centres[np.clip(idx, 0, None)], np.nan))
    return sides[0], sides[1], bias


def forecast_idm_mobil_ref(ids: np.ndarray, x: np.ndarray, y: np.ndarray, vx: np.ndarray,
                       length: np.ndarray, width: np.ndarray, road: Road,
                       steps: int = HORIZON_STEPS, dt_s: float = DT_S,
                       idm: IDMParams = BASELINE_IDM, mobil: MOBILParams = PAPER_MOBIL,
                       v0: float | np.ndarray | None = None, decision_period_s: float = 1.0,
                       fixed: FixedTraffic | None = None, lane_change_s: float = 3.0,
                       lane_changes: bool = True,
                       hov_allowed: np.ndarray | None = None) -> Forecast:
    """Simulate all given vehicles jointly with IDM + MOBIL from their current states.

    ids, x, y [m], vx [m/s], length, width [m]: (N,) current states. v0: desired speed [m/s]
    (scalar or (N,)); None = each vehicle's current speed. ``fixed``: optional non-reacting
    vehicles (e.g. logged neighbours) that the simulated ones follow and must not cut off.
    MOBIL runs at steps 0, P, 2P, ... (P = decision_period_s / dt_s) for vehicles not already
    changing lane, toward the lanes :func:`mobil_targets_ref` admits (``hov_allowed`` (N,): may
    enter an HOV lane; default: those in one at step 0). While a vehicle changes lane it occupies
    both lanes for the others, and follows one leader itself: the one in the target lane
    (following the tighter of two leaders brakes twice for one change).
    """
    ids = np.asarray(ids)
    x0 = np.asarray(x, float).copy()
    y0 = np.asarray(y, float).copy()
    v = np.maximum(np.asarray(vx, float).copy(), 0.0)
    lengths = np.asarray(length, float)
    n = x0.shape[0]
    v_des = v.copy() if v0 is None else np.broadcast_to(np.asarray(v0, float), (n,)).copy()

    n_fix = 0 if fixed is None else int(np.asarray(fixed.x).shape[0])
    if n_fix:
        fx = np.asarray(fixed.x, float)
        fy = np.asarray(fixed.y, float)
        fv = np.asarray(fixed.vx, float)
        fp = (np.isfinite(fx) & np.isfinite(fy)) if fixed.present is None else \
            np.asarray(fixed.present, bool) & np.isfinite(fx) & np.isfinite(fy)
        if fx.shape[1] < steps + 1:
            raise ValueError(f"fixed traffic has {fx.shape[1]} samples, need {steps + 1}")
        pop_len = np.concatenate([lengths, np.asarray(fixed.length, float)])
    else:
        pop_len = lengths
    sim_idx = np.arange(n)

    X = np.empty((n, steps + 1))
    Y = np.empty((n, steps + 1))
    V = np.empty((n, steps + 1))
    X[:, 0], Y[:, 0], V[:, 0] = x0, y0, v
    xc, yc = x0.copy(), y0.copy()
    changing = np.zeros(n, bool)
    y_from = y0.copy()
    y_to = np.full(n, np.nan)
    k_start = np.zeros(n, int)
    n_lc = max(1, int(round(lane_change_s / dt_s)))
    period = max(1, int(round(decision_period_s / dt_s)))
    n_changes = np.zeros(n, int)
    if hov_allowed is None:
        own0 = road.lane_index(x0, y0)
        hov_allowed = (own0 >= 0) & (np.append(road.kinds, "none")[own0] == "hov")

    for k in range(steps):
        if n_fix:
            px = np.concatenate([xc, fx[:, k]])
            py = np.concatenate([yc, fy[:, k]])
            pv = np.concatenate([v, np.nan_to_num(fv[:, k])])
            pv0 = np.concatenate([v_des, np.maximum(np.nan_to_num(fv[:, k]), 0.1)])
            pres = np.concatenate([np.ones(n, bool), fp[:, k]])
        else:
            px, py, pv, pv0, pres = xc, yc, v, v_des, np.ones(n, bool)
        also = np.concatenate([np.where(changing, y_to, np.nan), np.full(n_fix, np.nan)])
        own_y, own_w = _lane_centre_width(road, xc, yc)

        # --- longitudinal: IDM to the one leader in the own lane, the target lane when changing
        follow_y = np.where(changing, y_to, own_y)
        nb = neighbours_in_lanes(px, py, pop_len, follow_y, own_w, query=sim_idx, present=pres,
                                 also_in_lane_y=also)
        lv = np.where(nb.leader_idx >= 0, pv[np.clip(nb.leader_idx, 0, None)], 0.0)
        acc = idm_acceleration(v, v_des, nb.lead_gap, lv, idm)

        # --- lateral: MOBIL decisions every period for vehicles not changing lane
        if lane_changes and k % period == 0:
            left, right, bias = mobil_targets_ref(road, xc, yc, mobil, hov_allowed)
            free = ~changing
            dec = mobil_decide(px, py, pv, pv0, pop_len, sim_idx, own_y,
                               np.where(free, left, np.nan), np.where(free, right, np.nan),
                               own_w, idm, mobil, present=pres, also_in_lane_y=also,
                               side_bias=bias)
            start = dec.direction != 0
            changing |= start
            y_from = np.where(start, yc, y_from)
            y_to = np.where(start, dec.target_y, y_to)
            k_start = np.where(start, k, k_start)
            n_changes += start

        # --- integrate (ballistic, no reversing)
        v_next = v + acc * dt_s
        dx = np.where(v_next >= 0.0, v * dt_s + 0.5 * acc * dt_s ** 2,
                      v ** 2 / (2.0 * np.maximum(-acc, 1e-9)))
        xc = xc + dx
        v = np.maximum(v_next, 0.0)
        tau = (k + 1 - k_start) / n_lc
        yc = np.where(changing, y_from + (y_to - y_from) * _smoothstep5(tau), yc)
        done = changing & (tau >= 1.0)
        yc = np.where(done, y_to, yc)
        changing &= ~done
        X[:, k + 1], Y[:, k + 1], V[:, k + 1] = xc, yc, v

    vy = np.gradient(Y, dt_s, axis=1) if steps >= 1 else np.zeros_like(Y)
    return Forecast(ids, X, Y, V, vy, dt_s, "idm_mobil", n_changes)


def forecast_inputs(sc: Scene, setting: int, alone: bool = False) -> tuple[tuple, dict]:
    """(args, kwargs) of forecast_idm_mobil in one of ``SETTINGS``, as the package's callers
    build them (``scene_with_forecast``, ``baselines.idm_mobil_prediction``); ``alone``: without
    the scene's neighbours."""
    steps, dt = sc.steps, sc.dt_s
    if setting == 3:      # core.baselines.idm_mobil_prediction
        n = 0 if alone else sc.n_neighbours
        fixed = FixedTraffic(sc.neighbour_x[:n], sc.neighbour_y[:n], sc.neighbour_vx[:n],
                             sc.neighbour_length[:n], sc.neighbour_present[:n])
        args = ([sc.ego_id], [sc.ego_x[0]], [sc.ego_y[0]], [max(float(sc.ego_vx[0]), 0.0)],
                [sc.ego_length], [sc.ego_width])
        return args, {"fixed": fixed, "steps": steps, "dt_s": dt}
    keep = sc.neighbour_present[:, 0] & np.isfinite(sc.neighbour_x[:, 0]) & (not alone)
    args = (sc.neighbour_ids[keep], sc.neighbour_x[keep, 0], sc.neighbour_y[keep, 0],
            np.nan_to_num(sc.neighbour_vx[keep, 0]), sc.neighbour_length[keep],
            sc.neighbour_width[keep])
    kw = {"steps": steps, "dt_s": dt}
    if setting == 2:
        kw["v0"] = 15.0
        return args, kw
    t = np.arange(steps + 1) * dt
    kw["fixed"] = FixedTraffic((sc.ego_x[0] + sc.ego_vx[0] * t)[None],
                               np.full((1, steps + 1), sc.ego_y[0]),
                               np.full((1, steps + 1), sc.ego_vx[0]), np.array([sc.ego_length]))
    kw["mobil"] = PAPER_MOBIL if setting == 0 else load_mobil("calibrated")
    return args, kw
