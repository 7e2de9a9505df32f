"""Reference environment model: plain Python loops, for equivalence tests and benchmarks only.

The straightforward reading of the model documented in ``core/environment.py`` (loop over
candidates, steps and vehicles; leader search over every vehicle; events checked inside the
loop). Slow on purpose; the compiled kernels in ``core/kernels.py`` must equal it to 1e-9.
"""
from __future__ import annotations

import math

import numpy as np

from drivirl_nodes.core.environment import EnvironmentConfig, Rollout
from drivirl_nodes.core.idm import idm_acceleration, idm_desired_gap
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.sampler import Candidates
from drivirl_nodes.core.types import Scene


def _n_steps(scene: Scene, candidates: Candidates, config: EnvironmentConfig) -> int:
    s = min(candidates.steps, scene.steps)
    return s if config.n_steps is None else min(int(config.n_steps), s)


def _log_arrays(scene: Scene, road: Road, S: int, config: EnvironmentConfig) -> dict:
    """Neighbour log over steps 0..S with NaN -> 0 under a presence mask; lane bands of the log."""
    p = np.asarray(scene.neighbour_present[:, :S + 1], bool)
    lx = np.where(p, scene.neighbour_x[:, :S + 1], 0.0)
    ly = np.where(p, scene.neighbour_y[:, :S + 1], 0.0)
    lvx = np.where(p, scene.neighbour_vx[:, :S + 1], 0.0)
    lvy = np.where(p, scene.neighbour_vy[:, :S + 1], 0.0)
    if len(road.lanes):
        idx = road.lane_index(lx, ly)
        on = idx >= 0
        ic = np.where(on, idx, 0)
        widths = road.widths
        c = np.where(on, road.centres[ic], ly)
        w = widths[ic] if on.all() else np.where(on, widths[ic], float(np.median(widths)))
    else:
        c, w = ly, np.full_like(ly, 3.66)
    return dict(p=p, x=lx, y=ly, vx=lvx, heading=np.arctan2(lvy, lvx),
                band_c=c, band_hw=w / 2.0 + config.lane_margin_m)


def _initial_ego(scene: Scene, config: EnvironmentConfig) -> tuple[float, float, float, float]:
    vx0, vy0 = float(scene.ego_vx[0]), float(scene.ego_vy[0])
    if config.initial_heading == "zero":
        return float(scene.ego_x[0]), float(scene.ego_y[0]), 0.0, vx0
    return float(scene.ego_x[0]), float(scene.ego_y[0]), math.atan2(vy0, vx0), math.hypot(vx0, vy0)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _boxes_overlap(x1, y1, h1, l1, w1, x2, y2, h2, l2, w2) -> np.ndarray:
    """Separating-axis test of two oriented rectangles (full lengths/widths), broadcast."""
    if np.ndim(x2) == 0 and _far_apart(x1, y1, l1, w1, x2, y2, l2, w2):
        return np.False_
    dx, dy = x2 - x1, y2 - y1
    c1, s1, c2, s2 = np.cos(h1), np.sin(h1), np.cos(h2), np.sin(h2)
    a1, b1, a2, b2 = l1 / 2, w1 / 2, l2 / 2, w2 / 2
    sep = np.zeros(np.broadcast(dx, h1, h2).shape, dtype=bool)
    for ux, uy in ((c1, s1), (-s1, c1), (c2, s2), (-s2, c2)):
        proj_d = np.abs(dx * ux + dy * uy)
        r1 = a1 * np.abs(c1 * ux + s1 * uy) + b1 * np.abs(-s1 * ux + c1 * uy)
        r2 = a2 * np.abs(c2 * ux + s2 * uy) + b2 * np.abs(-s2 * ux + c2 * uy)
        sep |= proj_d > r1 + r2
    return ~sep


def _far_apart(x1, y1, l1, w1, x2, y2, l2, w2) -> bool:
    """Two scalar boxes whose centres are farther apart than the sum of their half-diagonals
    (plus a relative margin of 1e-6, far above rounding): they cannot overlap, and the
    separating-axis test would find a gap of at least margin / sqrt(2) on one of its axes, so
    its answer is the same (False). Most vehicle pairs of a scene are tens of metres apart, and
    the full test on scalars took most of the reference rollout's time. NaN falls through."""
    reach = math.hypot(0.5 * l1, 0.5 * w1) + math.hypot(0.5 * l2, 0.5 * w2)
    return math.hypot(x2 - x1, y2 - y1) > reach * (1.0 + 1e-6) + 1e-9


def _events(hit, hit_k, off_k, S):
    """First event per candidate: (stop (M,), rows, (collided, offroad, collision_with))."""
    ev_k = hit_k | off_k
    any_ev = ev_k.any(1)
    stop = np.where(any_ev, ev_k.argmax(1), S)
    rows = np.arange(hit_k.shape[0])
    collided = any_ev & hit_k[rows, stop]
    offroad = any_ev & off_k[rows, stop] & ~collided
    collision_with = np.where(collided, hit[rows, :, stop].argmax(-1) if hit.shape[1] else -1, -1)
    return stop, rows, (collided, offroad, collision_with)


def _assemble(scene, cfg, S, E, Nb, stop, events) -> Rollout:
    """The Rollout of ego arrays E (M, S+1) and neighbour arrays Nb (M, N, S+1)."""
    collided, offroad, collision_with = events
    return Rollout(
        t=np.arange(S + 1) * cfg.dt_s, x=E["x"], y=E["y"], vx=E["v"], heading=E["h"],
        ax_long=E["a"], steer=E["d"], neighbour_x=Nb["x"], neighbour_y=Nb["y"],
        neighbour_v=Nb["v"], neighbour_heading=Nb["h"], neighbour_present=Nb["p"],
        overridden=Nb["o"], neighbour_accel=Nb["acc"],
        collided=collided, offroad=offroad, stop_step=stop.astype(int),
        collision_with=collision_with.astype(int),
        ego_length=float(scene.ego_length), ego_width=float(scene.ego_width),
        neighbour_length=np.asarray(scene.neighbour_length, float),
        neighbour_width=np.asarray(scene.neighbour_width, float))


def _finish(scene, cfg, S, E, Nb, hit, hit_k, off_k) -> Rollout:
    """Stop steps, freezing after the first event, and the Rollout.

    E: ego arrays (M, S+1); Nb: neighbour arrays (M, N, S+1) (may be read-only views)."""
    stop, _rows, events = _events(hit, hit_k, off_k, S)
    E = {k: np.array(v) for k, v in E.items()}
    Nb = {k: np.array(v) for k, v in Nb.items()}
    st = np.flatnonzero(stop < S)
    if st.size:  # freeze the stopped candidates only
        tidx = np.minimum(np.arange(S + 1)[None, :], stop[st, None])      # (m', S+1)
        live = np.arange(S + 1)[None, :] <= stop[st, None]
        for k, a in E.items():
            f = np.take_along_axis(a[st], tidx, 1)
            a[st] = np.where(live, f, 0.0) if k in ("a", "d") else f
        for k, a in Nb.items():
            f = np.take_along_axis(a[st], np.broadcast_to(tidx[:, None, :], a[st].shape), 2)
            a[st] = np.where(live[:, None, :], f, 0.0) if k == "acc" else f
    pres = Nb["p"]
    for k in ("x", "y", "v", "h"):
        Nb[k][~pres] = np.nan
    return _assemble(scene, cfg, S, E, Nb, stop, events)


def rollout_loop(scene: Scene, candidates: Candidates, road: Road,
                 config: EnvironmentConfig | None = None) -> Rollout:
    """Same semantics as :func:`rollout`, written with plain Python loops over candidates,
    steps and vehicles (events checked inside the loop). For the benchmark and one test only."""
    cfg = config or EnvironmentConfig()
    S = _n_steps(scene, candidates, cfg)
    M, N, dt = len(candidates), scene.n_neighbours, cfg.dt_s
    log = _log_arrays(scene, road, S, cfg)
    L_e, W_e = float(scene.ego_length), float(scene.ego_width)
    Lw = cfg.wheelbase_factor * L_e
    nl = [float(v) for v in scene.neighbour_length]
    nw = [float(v) for v in scene.neighbour_width]
    bs = cfg.box_scale
    reactive = cfg.neighbour_mode == "reactive"
    lp_, lx_, ly_, lv_, lh_ = (log[k].tolist() for k in ("p", "x", "y", "vx", "heading"))
    lc_, lhw_ = log["band_c"].tolist(), log["band_hw"].tolist()
    x_lo = float(road.x_starts.min()) if len(road.lanes) else -math.inf
    x_hi = float(road.x_ends.max()) if len(road.lanes) else math.inf

    R = {k: np.zeros((S + 1, M)) for k in ("x", "y", "v", "h", "a", "d")}
    Q = {k: np.zeros((S + 1, M, N)) for k in ("x", "y", "v", "h", "acc")}
    QP = np.zeros((S + 1, M, N), bool)
    QO = np.zeros((S + 1, M, N), bool)
    hit = np.zeros((M, N, S + 1), bool)
    hit_k = np.zeros((M, S + 1), bool)
    off_k = np.zeros((M, S + 1), bool)

    for m in range(M):
        ex, ey, eh, ev = _initial_ego(scene, cfg)
        xr = [float(v) for v in candidates.x[m, :S + 1]]
        yr = [float(v) for v in candidates.y[m, :S + 1]]
        nx = [lx_[i][0] for i in range(N)]
        ny = [ly_[i][0] for i in range(N)]
        nv = [lv_[i][0] for i in range(N)]
        nh = [lh_[i][0] for i in range(N)]
        pres = [lp_[i][0] for i in range(N)]
        ovr = [False] * N
        v0o, co, hwo, acc = [0.0] * N, [0.0] * N, [0.0] * N, [0.0] * N
        rec_acc = [0.0] * N
        a_e = steer = 0.0
        stopped = False

        def record(k):
            R["x"][k, m], R["y"][k, m], R["v"][k, m], R["h"][k, m] = ex, ey, ev, eh
            R["a"][k, m], R["d"][k, m] = a_e, steer
            for i in range(N):
                Q["x"][k, m, i], Q["y"][k, m, i], Q["v"][k, m, i] = nx[i], ny[i], nv[i]
                Q["h"][k, m, i], Q["acc"][k, m, i] = nh[i], rec_acc[i]
                QP[k, m, i], QO[k, m, i] = pres[i], ovr[i]

        record(0)
        for k in range(1, S + 1):
            if stopped:  # frozen: repeat the stop state, no accelerations
                a_e = steer = 0.0
                rec_acc = [0.0] * N
                record(k)
                continue
            vs = max(ev, cfg.min_speed_mps)
            v_lat = cfg.k_lateral_1ps * (yr[k] - ey)
            h_ref = min(max(math.asin(min(max(v_lat / vs, -1.0), 1.0)),
                            -cfg.heading_ref_max_rad), cfg.heading_ref_max_rad)
            hdot = cfg.k_heading_1ps * float(_wrap(h_ref - eh))
            steer = min(max(math.atan(Lw * hdot / vs), -cfg.steer_max_rad), cfg.steer_max_rad)
            a_e = cfg.k_speed_1ps * ((xr[k] - xr[k - 1]) / dt - ev)
            if ev > cfg.ego_v_max_mps:
                a_e = min(a_e, cfg.ego_v_max_mps - ev)
            ex, ey, eh, ev = (ex + ev * math.cos(eh) * dt, ey + ev * math.sin(eh) * dt,
                              eh + ev * math.tan(steer) / Lw * dt, ev + a_e * dt)
            bc, bhw = [0.0] * N, [0.0] * N
            for i in range(N):
                lp = lp_[i][k]
                if ovr[i]:
                    v_new = max(nv[i] + acc[i] * dt, 0.0)
                    rec_acc[i] = (v_new - nv[i]) / dt
                    nx[i] = nx[i] + nv[i] * dt
                    nv[i] = v_new
                    if cfg.overridden_lateral == "log" and lp:
                        ny[i], nh[i], bc[i], bhw[i] = ly_[i][k], lh_[i][k], lc_[i][k], lhw_[i][k]
                    else:
                        nh[i], bc[i], bhw[i] = 0.0, co[i], hwo[i]
                else:
                    rec_acc[i] = 0.0
                    nx[i], ny[i], nv[i], nh[i] = lx_[i][k], ly_[i][k], lv_[i][k], lh_[i][k]
                    bc[i], bhw[i] = lc_[i][k], lhw_[i][k]
                pres[i] = ovr[i] or lp
            if reactive:
                ovr_prev = list(ovr)
                leaders = []
                for i in range(N):  # leader search: ego (index -1) or neighbour j
                    best, bj = math.inf, None
                    d = ex - nx[i]
                    if d > 0 and abs(ey - bc[i]) <= bhw[i]:
                        best, bj = d, -1
                    for j in range(N):
                        if not pres[j]:
                            continue
                        d = nx[j] - nx[i]
                        if d > 0 and abs(ny[j] - bc[i]) <= bhw[i] and d < best:
                            best, bj = d, j
                    if bj is None:
                        leaders.append((math.inf, 0.0, False))
                    elif bj == -1:
                        leaders.append((best - (L_e + nl[i]) / 2, ev * math.cos(eh), True))
                    else:
                        leaders.append((best - (nl[bj] + nl[i]) / 2, nv[bj], ovr_prev[bj]))
                for i in range(N):
                    gap, vl, special = leaders[i]
                    if (not ovr[i]) and lp_[i][k] and special and math.isfinite(gap) and \
                            gap < float(idm_desired_gap(nv[i], vl, cfg.idm)):
                        ovr[i], pres[i] = True, True
                        v0o[i], co[i], hwo[i] = nv[i], bc[i], bhw[i]
                for i in range(N):
                    if ovr[i]:
                        gap, vl, _ = leaders[i]
                        des = lv_[i][k] if (cfg.idm_v0 == "log" and lp_[i][k]) else v0o[i]
                        acc[i] = float(idm_acceleration(nv[i], des, gap, vl, cfg.idm))
                    else:
                        acc[i] = 0.0
            record(k)
            # events at state k
            for i in range(N):
                if not pres[i]:
                    continue
                if bool(_boxes_overlap(ex, ey, eh, bs * L_e, bs * W_e,
                                       nx[i], ny[i], nh[i], bs * nl[i], bs * nw[i])):
                    hit[m, i, k] = True
                    hit_k[m, k] = True
            if len(road.lanes):
                off_k[m, k] = not bool(road.on_road(min(max(ex, x_lo), x_hi), ey))
            stopped = hit_k[m, k] or off_k[m, k]
    return _finish(scene, cfg, S, {k: v.T for k, v in R.items()},
                   dict(x=np.moveaxis(Q["x"], 0, -1), y=np.moveaxis(Q["y"], 0, -1),
                        v=np.moveaxis(Q["v"], 0, -1), h=np.moveaxis(Q["h"], 0, -1),
                        acc=np.moveaxis(Q["acc"], 0, -1), p=np.moveaxis(QP, 0, -1),
                        o=np.moveaxis(QO, 0, -1)), hit, hit_k, off_k)
