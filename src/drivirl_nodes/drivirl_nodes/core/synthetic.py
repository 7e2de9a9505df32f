"""The built-in default traffic: a few minutes of generated multi-lane traffic on the US-101 layout.

Used when the user gives no data. It is **synthetic** (``SYNTHETIC_LABEL``), not NGSIM, but it
is written in the raw NGSIM 18-column per-period format (feet, ft/s, ms) so that it goes through
exactly the same reader and cleaning as real data.

Model (10 Hz, one Python loop over time steps, array operations over vehicles):

* vehicles enter the main lanes at x = 0 at a flow rate (shifted-exponential headways) and the
  auxiliary lane at its upstream end (the on-ramp traffic); they leave at the end of their lane
  (the road end, or the end of the auxiliary lane = the off-ramp);
* car following by the IDM (``core.idm.idm_acceleration``) with per-driver parameters (desired
  speed, a, b, time gap, s0) drawn from a seeded RNG; a vehicle changing lanes follows the
  tighter of its leaders in the old and the new lane;
* lane changes by MOBIL (``core.idm.mobil_decide``, the one MOBIL of the forecaster and the
  baseline, targets from ``core.forecasting.mobil_targets``) with per-driver parameters and a
  route bias (through traffic
  leaves the auxiliary lane, exiting traffic moves into it); a change runs over 3-4 s with a
  quintic (minimum-jerk) lateral profile; simultaneous changes into one gap are resolved.

Frame: road frame (x along travel, y left, m); the simulated x, y are vehicle centres. Output
columns follow NGSIM: (Local_X, Local_Y) is the **front centre**, L/2 ahead of the centre along
the heading (``core.tracks.reference_heading``, the reader's own rule, so reading the file back
gives the centres again), Local_X = -y (lateral from the left edge, ft), v_Vel the
speed, v_Acc the longitudinal acceleration, Lane_ID the lane the centre is in, Preceding /
Following the next vehicle ahead/behind with the same Lane_ID, Space_Headway front to front
(ft), Time_Headway = Space_Headway / v_Vel (s; 0 without a leader).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from drivirl_nodes.paths import CACHE_DIR

from .forecasting import mobil_targets
from .idm import (
    PAPER_MOBIL,
    IDMParams,
    MOBILParams,
    idm_acceleration,
    mobil_decide,
    neighbours_in_lanes,
)
from .road import Road, load_road
from .tracks import reference_heading
from .types import DT_S

SYNTHETIC_LABEL = "synthetic (drivirl generated, not NGSIM)"
FT = 0.3048                          # m per ft (exact)
EPOCH_MS = 1118846980000             # Global_Time of frame 1 [ms] (a US-101 morning, for realism)
GLOBAL_X0_FT = 6451000.0             # Global_X/Y offsets [ft]: plausible State Plane values
GLOBAL_Y0_FT = 1872000.0
NGSIM_COLUMNS: tuple[str, ...] = (
    "Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
    "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc", "Lane_ID",
    "Preceding", "Following", "Space_Headway", "Time_Headway",
)
_FMT = ["%d", "%d", "%d", "%d", "%.3f", "%.3f", "%.3f", "%.3f", "%.2f", "%.2f", "%d", "%.2f",
        "%.2f", "%d", "%d", "%d", "%.2f", "%.2f"]


@dataclass(frozen=True)
class TrafficConfig:
    """Knobs of the generator (SI)."""

    flow_veh_h_lane: float = 1600.0     # main-lane inflow per lane [veh/h]
    ramp_flow_veh_h: float = 450.0      # inflow into each auxiliary lane [veh/h]
    warmup_s: float = 60.0              # simulated before recording starts, so the road is full
    min_headway_s: float = 1.0          # smallest entry headway [s]
    exit_share: float = 0.12            # share of main-lane drivers heading for the off-ramp
    ramp_exit_share: float = 0.3        # share of on-ramp drivers staying in the aux lane
    route_bias: float = 0.6             # MOBIL bias towards the route lane [m/s^2]
    lc_cooldown_s: float = 4.0          # no new decision this long after a lane change
    a_emergency: float = 8.0            # IDM output clip [m/s^2]


# ---- drivers --------------------------------------------------------------------------------
@dataclass
class _Drivers:
    """Per-driver constants (N,), drawn once from the seeded RNG."""

    t_arrive: np.ndarray   # s
    entry: np.ndarray      # entry index
    v0: np.ndarray         # desired speed [m/s]
    a: np.ndarray          # IDM a_max [m/s^2]
    b: np.ndarray          # IDM b [m/s^2]
    tau: np.ndarray        # IDM time gap [s]
    s0: np.ndarray         # IDM s0 [m]
    polite: np.ndarray     # MOBIL politeness
    thresh: np.ndarray     # MOBIL threshold [m/s^2]
    t_lc: np.ndarray       # lane-change duration [s]
    exits: np.ndarray      # bool: heads for the auxiliary lane / off-ramp
    length: np.ndarray     # m
    width: np.ndarray      # m

    def idm(self, i: np.ndarray, a_clip: float) -> IDMParams:
        """IDMParams with per-driver array fields for the drivers ``i``."""
        return IDMParams(a_max=self.a[i], b=self.b[i], tau=self.tau[i], s0=self.s0[i],
                         a_clip=a_clip)


def _draw_drivers(rng: np.random.Generator, entry_flows: np.ndarray, entry_is_ramp: np.ndarray,
                  t_total: float, cfg: TrafficConfig) -> _Drivers:
    times, entries = [], []
    for e, q in enumerate(entry_flows):
        mean_h = 3600.0 / q
        n = int(t_total / mean_h * 1.5) + 10
        h = cfg.min_headway_s + rng.exponential(max(mean_h - cfg.min_headway_s, 0.1), n)
        t = np.cumsum(h) - h[0] * rng.uniform()
        t = t[t < t_total]
        times.append(t)
        entries.append(np.full(t.shape, e))
    t_arr = np.concatenate(times)
    ent = np.concatenate(entries)
    order = np.lexsort((ent, t_arr))
    t_arr, ent = t_arr[order], ent[order]
    n = t_arr.shape[0]
    ramp = entry_is_ramp[ent]
    return _Drivers(
        t_arrive=t_arr, entry=ent,
        v0=np.clip(rng.normal(28.0, 3.0, n), 20.0, 34.0),
        a=rng.uniform(1.0, 2.0, n), b=rng.uniform(1.5, 2.5, n),
        tau=rng.uniform(1.0, 1.7, n), s0=rng.uniform(1.5, 2.5, n),
        polite=rng.uniform(0.0, 0.5, n), thresh=rng.uniform(0.1, 0.3, n),
        t_lc=rng.uniform(3.0, 4.0, n),
        exits=np.where(ramp, rng.uniform(size=n) < cfg.ramp_exit_share,
                       rng.uniform(size=n) < cfg.exit_share),
        length=np.clip(rng.normal(4.7, 0.4, n), 3.8, 6.0),
        width=np.clip(rng.normal(1.85, 0.1, n), 1.6, 2.1),
    )


def _quintic(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk profile h(s) and dh/ds on s in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2


# ---- MOBIL: core.idm.mobil_decide with per-driver parameters --------------------------------
def _mobil(x, y, v, length, lc_y, cand, own_y, sides, lane_w, drv, gid, route_bonus, cfg):
    """Best lane change of each candidate: (direction +1/-1/0, target y, margin).

    Population arrays are over active vehicles (P,); ``cand`` indexes the deciding ones;
    ``sides`` = (left_y, right_y) for them (NaN = no lane); ``route_bonus`` (Q, 2) is the side
    bias. Every vehicle (followers too) uses its own IDM; each decider its own politeness,
    threshold and b_safe, and a minimum gap of s0 + 0.3 s * v ahead and 2 m + 0.3 s * v behind.
    """
    g = gid[cand]
    mobil = MOBILParams(politeness=drv.polite[g], a_threshold=drv.thresh[g], b_safe=drv.b[g])
    min_gaps = (drv.s0[g] + 0.3 * v[cand], 2.0 + 0.3 * v[cand])
    d = mobil_decide(x, y, v, drv.v0[gid], length, cand, own_y, sides[0], sides[1], lane_w,
                     drv.idm(gid, cfg.a_emergency), mobil, also_in_lane_y=lc_y,
                     side_bias=route_bonus, min_gaps=min_gaps)
    score = np.where(d.safe, np.nan_to_num(d.margin, nan=-np.inf), -np.inf).max(axis=1)
    return d.direction, d.target_y, score


def _resolve_conflicts(x, from_y, to_y, score, lane_w, dx_m=40.0):
    """Keep one of several simultaneous changes that touch a common lane within dx_m."""
    near = np.abs(x[:, None] - x[None, :]) < dx_m
    tol = 0.25 * lane_w
    share = ((np.abs(to_y[:, None] - to_y[None, :]) < tol)
             | (np.abs(to_y[:, None] - from_y[None, :]) < tol)
             | (np.abs(from_y[:, None] - to_y[None, :]) < tol))
    idx = np.arange(x.shape[0])
    better = (score[None, :] > score[:, None]) | ((score[None, :] == score[:, None])
                                                   & (idx[None, :] < idx[:, None]))
    beaten = (near & share & better & (idx[None, :] != idx[:, None])).any(axis=1)
    return ~beaten


# ---- simulation -----------------------------------------------------------------------------
def generate_traffic(seed: int = 0, duration_s: float = 180.0, road: Road | None = None,
                     config: TrafficConfig = TrafficConfig()) -> pd.DataFrame:
    """Simulate ``duration_s`` seconds of traffic (after a warm-up) and return the raw NGSIM
    18-column records (feet, ft/s, ms), sorted by (Vehicle_ID, Frame_ID). Deterministic per seed.
    """
    road = load_road("us-101") if road is None else road
    cfg = config
    rng = np.random.default_rng(seed)
    drivable = [ln for ln in road.lanes if ln.kind in ("main", "auxiliary")]
    lane_w = float(np.median([ln.width_m for ln in drivable]))
    entry_y = np.array([ln.y_centre_m for ln in drivable])
    entry_x = np.array([ln.x_start_m for ln in drivable])
    entry_ramp = np.array([ln.kind == "auxiliary" for ln in drivable])
    entry_q = np.where(entry_ramp, cfg.ramp_flow_veh_h, cfg.flow_veh_h_lane)
    aux_y = entry_y[entry_ramp]

    n_warm = int(round(cfg.warmup_s / DT_S))
    n_rec = int(round(duration_s / DT_S))
    n_steps = n_warm + n_rec
    drv = _draw_drivers(rng, entry_q, entry_ramp, n_steps * DT_S, cfg)
    n_all = drv.t_arrive.shape[0]
    n_entry = entry_y.shape[0]
    queue = [np.flatnonzero(drv.entry == e) for e in range(n_entry)]
    qlen = np.array([len(q) for q in queue])
    qmat = np.full((n_entry, max(qlen.max(), 1) + 1), -1)
    for e, q in enumerate(queue):
        qmat[e, :len(q)] = q
    ptr = np.zeros(n_entry, int)

    # state over all drivers (N,); only ``alive`` ones are simulated
    x = np.zeros(n_all)
    v = np.zeros(n_all)
    y_from = np.zeros(n_all)
    y_to = np.zeros(n_all)
    lc_t0 = np.full(n_all, -np.inf)
    lc_end = np.full(n_all, -np.inf)
    alive = np.zeros(n_all, bool)
    rec: list[tuple[np.ndarray, ...]] = []
    n_lc = 0

    for k in range(n_steps):
        t = k * DT_S
        # -- 1. entries: the head of each entry queue, when due and when there is room
        act = np.flatnonzero(alive)
        y_now = _lateral(y_from[act], y_to[act], lc_t0[act], drv.t_lc[act], t)[0]
        head = qmat[np.arange(n_entry), ptr]
        hs = np.clip(head, 0, None)
        due = (head >= 0) & (drv.t_arrive[hs] <= t)
        if due.any() and act.size:
            in_band = ((np.abs(y_now[None, :] - entry_y[:, None]) <= lane_w / 2)
                       | (np.abs(y_to[act][None, :] - entry_y[:, None]) <= lane_w / 2))
            rear = x[act][None, :] - drv.length[act][None, :] / 2
            rel = np.where(in_band & (x[act][None, :] >= entry_x[:, None] - 15.0),
                           rear - entry_x[:, None], np.inf)
            j = np.argmin(rel, axis=1)
            gap = rel[np.arange(n_entry), j] - drv.length[hs]          # rear spawned at entry
            v_lead = np.where(np.isfinite(gap), v[act][j], np.inf)
        else:
            gap = np.full(n_entry, np.inf)
            v_lead = np.full(n_entry, np.inf)
        v_in = np.minimum(drv.v0[hs], v_lead)
        need = drv.s0[hs] + 0.6 * drv.tau[hs] * v_in
        v_in = np.where(gap < need, np.maximum(gap - drv.s0[hs], 0.0) / (0.6 * drv.tau[hs]), v_in)
        go = due & (gap > drv.s0[hs]) & (v_in >= np.minimum(5.0, 0.5 * v_lead))
        new = head[go]
        if new.size:
            e = np.flatnonzero(go)
            x[new] = entry_x[e] + drv.length[new] / 2
            v[new] = v_in[go]
            y_from[new] = y_to[new] = entry_y[e]
            alive[new] = True
            ptr[e] += 1

        act = np.flatnonzero(alive)
        if act.size == 0:
            continue
        xa, va, la = x[act], v[act], drv.length[act]
        ya, vya = _lateral(y_from[act], y_to[act], lc_t0[act], drv.t_lc[act], t)
        in_lc = t < lc_end[act]
        lc_y = np.where(in_lc, y_to[act], np.nan)
        q = np.arange(act.size)

        # -- 2. car following: the tighter of the leaders in the old and the new lane
        p_idm = drv.idm(act, cfg.a_emergency)
        n_from = neighbours_in_lanes(xa, ya, la, y_from[act], lane_w, query=q, also_in_lane_y=lc_y)
        n_to = neighbours_in_lanes(xa, ya, la, y_to[act], lane_w, query=q, also_in_lane_y=lc_y)

        def v_l(i: np.ndarray) -> np.ndarray:
            return np.where(i >= 0, va[np.clip(i, 0, None)], 0.0)
        a_from = idm_acceleration(va, drv.v0[act], n_from.lead_gap, v_l(n_from.leader_idx), p_idm)
        a_to = idm_acceleration(va, drv.v0[act], n_to.lead_gap, v_l(n_to.leader_idx), p_idm)
        a_cmd = np.where(in_lc, np.minimum(a_from, a_to), a_from)

        # -- 3. lane-change decisions (MOBIL) for vehicles free to decide
        free = (~in_lc) & (t >= lc_end[act] + cfg.lc_cooldown_s) & (xa > 20.0) \
            & (xa < road.length_m - 60.0)
        cand = np.flatnonzero(free)
        if cand.size:
            xc = xa[cand]
            horizon = xc + va[cand] * drv.t_lc[act][cand] + 20.0
            left0, right0, _ = mobil_targets(road, xc, ya[cand], PAPER_MOBIL)
            left1, right1, _ = mobil_targets(road, horizon, ya[cand], PAPER_MOBIL)
            left = np.where(np.abs(left0 - left1) < 0.25 * lane_w, left0, np.nan)
            right = np.where(np.abs(right0 - right1) < 0.25 * lane_w, right0, np.nan)
            own_y = y_to[act][cand]
            bonus = _route_bonus(own_y, left, right, aux_y, drv.exits[act][cand], lane_w,
                                 cfg.route_bias)
            direction, target, score = _mobil(xa, ya, va, la, lc_y, cand, own_y, (left, right),
                                              lane_w, drv, act, bonus, cfg)
            go = direction != 0
            if go.any():
                gi = np.flatnonzero(go)
                keep = _resolve_conflicts(xc[gi], own_y[gi], target[gi], score[gi], lane_w)
                start = act[cand[gi[keep]]]
                y_from[start] = y_to[start]
                y_to[start] = target[gi[keep]]
                lc_t0[start] = t
                lc_end[start] = t + drv.t_lc[start]
                n_lc += start.size

        # -- 4. record this step's state (before integration), then integrate
        if k >= n_warm:
            rec.append((act.copy(), np.full(act.size, k - n_warm, np.int64), xa.copy(), ya.copy(),
                        va.copy(), vya.copy(), a_cmd.copy()))
        v_new = np.maximum(va + a_cmd * DT_S, 0.0)
        x[act] = xa + 0.5 * (va + v_new) * DT_S
        v[act] = v_new
        done = t + DT_S >= lc_end[act]
        fin = act[done & np.isfinite(lc_end[act]) & (lc_t0[act] > -np.inf)]
        y_from[fin] = y_to[fin]

        # -- 5. exits: front past the end of the lane it is in (road end or off-ramp)
        y_next = _lateral(y_from[act], y_to[act], lc_t0[act], drv.t_lc[act], t + DT_S)[0]
        front = x[act] + drv.length[act] / 2          # NGSIM Local_Y (= TrackSet x) is the front
        gone = ~_on_drivable(road, front, y_next) | (front >= road.length_m)
        alive[act[gone]] = False

    return _to_ngsim(rec, drv, road, n_lc, seed)


def _lateral(y_from, y_to, t0, t_lc, t):
    """Lateral position [m] and speed [m/s] on the quintic lane-change profile at time t."""
    s = np.where(np.isfinite(t0), (t - t0) / t_lc, 1.0)
    h, dh = _quintic(s)
    inside = (s > 0) & (s < 1)
    return y_from + (y_to - y_from) * h, np.where(inside, (y_to - y_from) * dh / t_lc, 0.0)


def _on_drivable(road: Road, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True where (x, y) lies in a drivable (main/auxiliary) lane band."""
    return (road.inside(x, y) & road.drivable).any(axis=-1)


def _route_bonus(own_y, left, right, aux_y, exits, lane_w, bias):
    """(Q, 2) MOBIL bias for [left, right]: through traffic leaves the aux lane, exiting
    traffic moves right towards it."""
    def is_aux(yv):
        return (np.abs(yv[:, None] - aux_y[None, :]) < 0.25 * lane_w).any(axis=1) \
            if aux_y.size else np.zeros(yv.shape, bool)

    own_aux, right_aux = is_aux(own_y), is_aux(np.nan_to_num(right, nan=1e9))
    b_left = np.where(exits, -bias, np.where(own_aux, bias, 0.0))
    b_right = np.where(exits, bias, np.where(right_aux, -bias, 0.0))
    return np.stack([b_left, b_right], axis=1)


# ---- output ---------------------------------------------------------------------------------
def _to_ngsim(rec, drv: _Drivers, road: Road, n_lc: int, seed: int) -> pd.DataFrame:
    """Recorded states -> NGSIM 18-column DataFrame (feet, ms), with neighbours and headways."""
    gid, step, x, y, vx, vy, a = (np.concatenate(c) for c in zip(*rec))
    # vehicle ids 1..n in order of first appearance in the recording
    first_seen = np.unique(gid, return_index=True)
    order_first = first_seen[0][np.argsort(first_seen[1], kind="stable")]
    id_map = np.zeros(drv.t_arrive.shape[0], np.int64)
    id_map[order_first] = np.arange(1, order_first.size + 1)
    vid = id_map[gid]
    length, width = drv.length[gid], drv.width[gid]
    idx = road.lane_index(x, y)
    lane = np.where(idx >= 0, road.lane_ids[np.clip(idx, 0, None)], 0)
    psi = reference_heading(vx, vy)
    front = x + 0.5 * length * np.cos(psi)
    front_y = y + 0.5 * length * np.sin(psi)

    # Preceding/Following: neighbours in (frame, lane) order of the front position
    o = np.lexsort((front, lane, step))
    same = np.zeros(o.size, bool)
    same[:-1] = (step[o][1:] == step[o][:-1]) & (lane[o][1:] == lane[o][:-1])
    pre = np.zeros(o.size, np.int64)
    fol = np.zeros(o.size, np.int64)
    pre[o[:-1][same[:-1]]] = vid[o[1:][same[:-1]]]
    fol[o[1:][same[:-1]]] = vid[o[:-1][same[:-1]]]
    sp = np.zeros(o.size)
    sp[o[:-1][same[:-1]]] = front[o[1:][same[:-1]]] - front[o[:-1][same[:-1]]]
    speed = np.hypot(vx, vy)
    th = np.where(pre > 0, np.where(speed > 0.01, sp / np.maximum(speed, 0.01), 9999.99), 0.0)

    _, inv, counts = np.unique(vid, return_inverse=True, return_counts=True)
    df = pd.DataFrame({
        "Vehicle_ID": vid, "Frame_ID": step + 1, "Total_Frames": counts[inv].astype(np.int64),
        "Global_Time": EPOCH_MS + step * int(round(DT_S * 1000)),
        "Local_X": -front_y / FT, "Local_Y": front / FT,
        "Global_X": GLOBAL_X0_FT - front_y / FT, "Global_Y": GLOBAL_Y0_FT + front / FT,
        "v_Length": length / FT, "v_Width": width / FT, "v_Class": np.full(vid.size, 2, np.int64),
        "v_Vel": speed / FT, "v_Acc": a / FT, "Lane_ID": lane.astype(np.int64),
        "Preceding": pre, "Following": fol, "Space_Headway": sp / FT, "Time_Headway": th,
    }, columns=list(NGSIM_COLUMNS))
    df = df.sort_values(["Vehicle_ID", "Frame_ID"], kind="stable").reset_index(drop=True)
    df.attrs.update(label=SYNTHETIC_LABEL, seed=seed, lane_changes=n_lc)
    return df


def write_ngsim_txt(df: pd.DataFrame, path: str | Path) -> Path:
    """Write records as a whitespace-separated NGSIM per-period .txt (no header, 18 columns)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # this process's own temporary file: concurrent writers (parallel tests, two runs on a
    # fresh cache) never write into one file, and a reader sees the old file or the whole new one
    tmp = path.with_suffix(f"{path.suffix}.{os.getpid()}.tmp")
    np.savetxt(tmp, df[list(NGSIM_COLUMNS)].to_numpy(dtype=float), fmt=_FMT, delimiter=" ")
    tmp.replace(path)
    return path


def default_source(cache_dir: str | Path | None = None, seed: int = 0,
                   duration_s: float = 180.0) -> Path:
    """The default synthetic US-101 file, generated once and cached by seed and duration.

    Written to ``<cache_dir>/us101_synthetic_seed<seed>.txt`` (default cache dir
    ``ros2_ws/.cache/synthetic``; a non-default duration adds ``_<duration>s`` to the name).
    """

    cache = Path(cache_dir) if cache_dir is not None else CACHE_DIR / "synthetic"
    suffix = "" if duration_s == 180.0 else f"_{duration_s:g}s"
    path = cache / f"us101_synthetic_seed{seed}{suffix}.txt"
    if not path.exists():
        write_ngsim_txt(generate_traffic(seed=seed, duration_s=duration_s), path)
    return path
