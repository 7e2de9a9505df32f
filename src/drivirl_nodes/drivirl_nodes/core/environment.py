"""Interactive environment model (paper Sec. III-C; reference §3), vectorized over candidates.

Every candidate of a scene is rolled out at once: arrays are (M,) for the ego, (M, N) for the
neighbours; the only Python loop is over the time steps.

Ego: the reference trajectory of a candidate is tracked by a *cascaded proportional controller*
on the time-indexed reference (the paper calls it "pure pursuit"; it has no look-ahead and no
longitudinal position feedback, P21): lateral v_cmd = K_lat (y_ref,k - y) -> heading reference
arcsin(v_cmd / v) clipped to +/- pi/4 -> heading rate K_h (h_ref - h) -> steering
arctan(L hdot / v) clipped to +/- pi/3; longitudinal a = K_v (v_ref - v) with v_ref the speed of
the reference positions. A kinematic bicycle without slip (explicit Euler: position, heading,
then speed), wheelbase = ``wheelbase_factor`` x vehicle length (reference: the length itself).

Neighbours (``neighbour_mode='reactive'``): replay their log (position from the log, speed =
logged vx) until *overridden*. Step k (state k-1 -> k): the ego moves; overridden neighbours
move by IDM with the acceleration computed at state k-1; the others take log row k. Then at
state k every neighbour V finds its leader F: the nearest present vehicle ahead (centre x larger)
whose centre lies in V's lane band (|y_F - c_V| <= w/2 + margin, c_V the centre of V's nearest
lane, searched on the continuous road: P12). A replaying, logged-present V becomes overridden
(latched) when F is the ego or an already-overridden neighbour (overridden before step k; a chain
therefore advances by at least one step per link) and the bumper gap is below the IDM desired
gap s*(V, F). Overridden vehicles keep their lateral position and their lane band
(``overridden_lateral='hold'``) or follow the logged y, and stay present after their log ends.
IDM desired speed v0: the logged speed at the current step where the log continues, else the
speed at override (``idm_v0='log'``; the reference uses the speed at override: 'at_override').
``neighbour_mode='log'``: pure replay, nobody reacts. A forecast is a Scene whose neighbour
arrays hold the forecast, so 'reactive' works on forecasts too. Absent neighbours take no part.

Events: collision = overlap of oriented boxes (``box_scale`` x L by ``box_scale`` x W; separating
axis test) between the ego and a present neighbour; off-road = ego centre outside every lane band
(x clamped to the road's x range, so reaching the road's end is not off-road). Only the ego is
checked (neighbour-neighbour contacts are not events). From the first event (``stop_step``) on,
the candidate is frozen: every state array keeps its stop-step value and accelerations are 0.
Collision checks run after the time loop on the whole trajectory; this gives the same result as
stopping inside the loop, because nothing before an event depends on it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.signal import lfilter

from .idm import ENV_IDM, IDMParams, idm_acceleration, idm_desired_gap
from .road import Road
from .sampler import Candidates
from .types import DT_S, LANE_WIDTH_M, Scene

NEIGHBOUR_MODES = ("reactive", "log")


@dataclass
class EnvironmentConfig:
    """Environment-model parameters (SI). Defaults: our clean mode."""

    dt_s: float = DT_S
    n_steps: int | None = None          # simulated steps; None = all of the candidates' horizon
    k_lateral_1ps: float = 5.0          # lateral position gain [1/s]
    heading_ref_max_rad: float = math.pi / 4
    k_heading_1ps: float = 10.0         # heading gain [1/s]
    steer_max_rad: float = math.pi / 3
    k_speed_1ps: float = 5.0            # speed gain [1/s]
    ego_v_max_mps: float = 30.0
    wheelbase_factor: float = 1.0       # wheelbase = factor x ego length (reference 1.0)
    initial_heading: str = "velocity"   # 'velocity': atan2(vy0, vx0); 'zero': reference (P9)
    idm: IDMParams = field(default_factory=lambda: ENV_IDM)
    idm_v0: str = "log"                 # 'log' | 'at_override' (reference)
    overridden_lateral: str = "hold"    # 'hold' | 'log'
    box_scale: float = 0.9              # collision boxes 0.9 L x 0.9 W
    lane_margin_m: float = 1.0          # lane-band membership margin
    neighbour_mode: str = "reactive"    # 'reactive' | 'log'
    min_speed_mps: float = 0.01         # speed floor in the controller's divisions

    def __post_init__(self) -> None:
        if self.neighbour_mode not in NEIGHBOUR_MODES:
            raise ValueError(f"neighbour_mode must be one of {NEIGHBOUR_MODES}")
        if self.idm_v0 not in ("log", "at_override"):
            raise ValueError("idm_v0 must be 'log' or 'at_override'")
        if self.overridden_lateral not in ("hold", "log"):
            raise ValueError("overridden_lateral must be 'hold' or 'log'")
        if self.initial_heading not in ("velocity", "zero"):
            raise ValueError("initial_heading must be 'velocity' or 'zero'")

    @classmethod
    def paper(cls, **kw) -> "EnvironmentConfig":
        """Closest to the published numbers (they came from the reference code): 49 steps
        (4.9 s, P10), heading 0 at the start (P9), IDM tau 0.5 s as in the code (the paper's
        text says 1 s, P13) and v0 = speed at override."""
        base = dict(n_steps=49, initial_heading="zero", idm=replace(ENV_IDM, tau=0.5),
                    idm_v0="at_override")
        base.update(kw)
        return cls(**base)


@dataclass
class Rollout:
    """The executed trajectories of M candidates with N neighbours over S steps (S+1 samples).

    Ego arrays (M, S+1); neighbour arrays (M, N, S+1), NaN where a neighbour is not present.
    After ``stop_step`` every array holds its stop-step value (accelerations 0).
    """

    t: np.ndarray                 # (S+1,) s
    x: np.ndarray                 # ego x [m]
    y: np.ndarray                 # ego y [m]
    vx: np.ndarray                # ego speed along its heading [m/s]
    heading: np.ndarray           # ego heading [rad], from +x towards +y (left)
    ax_long: np.ndarray           # ego commanded acceleration during step k-1 -> k [m/s^2]; [:, 0] = 0
    steer: np.ndarray             # ego steering angle during step k-1 -> k [rad]
    neighbour_x: np.ndarray       # (M, N, S+1) m
    neighbour_y: np.ndarray
    neighbour_v: np.ndarray       # m/s (logged vx while replaying)
    neighbour_heading: np.ndarray  # rad
    neighbour_present: np.ndarray  # (M, N, S+1) bool: logged present or overridden
    overridden: np.ndarray        # (M, N, S+1) bool (latched)
    neighbour_accel: np.ndarray   # (M, N, S+1) IDM accel of overridden vehicles during k-1 -> k
    collided: np.ndarray          # (M,) bool: box overlap with a neighbour
    offroad: np.ndarray           # (M,) bool
    stop_step: np.ndarray         # (M,) int: first event step, or S
    collision_with: np.ndarray    # (M,) int: neighbour index hit first, -1 none
    ego_length: float
    ego_width: float
    neighbour_length: np.ndarray  # (N,)
    neighbour_width: np.ndarray

    @property
    def steps(self) -> int:
        return int(self.t.shape[0]) - 1

    @property
    def n_candidates(self) -> int:
        return int(self.x.shape[0])

    @property
    def terminated(self) -> np.ndarray:
        """(M,) bool: collision or off-road."""
        return self.collided | self.offroad

    @property
    def executed(self) -> np.ndarray:
        """(M, S+1) bool: steps 0..stop_step."""
        return np.arange(self.steps + 1)[None, :] <= self.stop_step[:, None]

    @property
    def override_step(self) -> np.ndarray:
        """(M, N) int: first step a neighbour is overridden, -1 if never."""
        any_ = self.overridden.any(-1)
        return np.where(any_, self.overridden.argmax(-1), -1)


# ---- helpers shared by both implementations ---------------------------------------------------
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
        c, w = ly, np.full_like(ly, LANE_WIDTH_M)
    return dict(p=p, x=lx, y=ly, vx=lvx, heading=np.arctan2(lvy, lvx),
                band_c=c, band_hw=w / 2.0 + config.lane_margin_m)


def _initial_ego(scene: Scene, config: EnvironmentConfig) -> tuple[float, float, float, float]:
    vx0, vy0 = float(scene.ego_vx[0]), float(scene.ego_vy[0])
    if config.initial_heading == "zero":
        return float(scene.ego_x[0]), float(scene.ego_y[0]), 0.0, vx0
    return float(scene.ego_x[0]), float(scene.ego_y[0]), math.atan2(vy0, vx0), math.hypot(vx0, vy0)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _clip_x_to_road(road: Road, x: np.ndarray) -> np.ndarray:
    if not len(road.lanes):
        return x
    return np.clip(x, road.x_starts.min(), road.x_ends.max())


def _boxes_overlap(x1, y1, h1, l1, w1, x2, y2, h2, l2, w2) -> np.ndarray:
    """Separating-axis test of two oriented rectangles (full lengths/widths), broadcast."""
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


# ---- the vectorized rollout -------------------------------------------------------------------
def _ego_rollout(scene: Scene, candidates: Candidates, cfg: EnvironmentConfig, S: int) -> dict:
    """Ego states of all candidates, time-major (S+1, M). The ego reacts to nobody, so it is
    rolled out on its own, before the neighbours (loop over time steps only).

    Fast form of :func:`_ego_rollout_general`: without the speed cap the speed is a linear
    recurrence of the reference speeds alone (one filter call), x follows from the headings by a
    cumulative sum, and tan(arctan(.)) cancels, so a step is ~15 operations on (M,) arrays.
    Where the speed cap or the heading wrap could matter, the general form is used instead."""
    M, dt = len(candidates), cfg.dt_s
    Lw = cfg.wheelbase_factor * float(scene.ego_length)
    x0, y0, h0, v0 = _initial_ego(scene, cfg)
    kv, vmax = cfg.k_speed_1ps, cfg.ego_v_max_mps
    vref = np.ascontiguousarray((np.diff(candidates.x[:, :S + 1], axis=1) / dt).T)  # (S, M)
    R = {k: np.empty((S + 1, M)) for k in ("x", "y", "v", "h", "a", "d")}
    V = R["v"]
    V[0] = v0
    if S:  # v_k = v_{k-1} + dt kv (vref_{k-1} - v_{k-1})
        c = dt * kv
        V[1:] = lfilter([c], [1.0, c - 1.0], vref, axis=0,
                        zi=np.full((1, M), (1.0 - c) * v0))[0]
    if S and float(V[:-1].max()) > vmax:
        return _ego_rollout_general(scene, candidates, cfg, S)
    A, D, X, Y, H = R["a"], R["d"], R["x"], R["y"], R["h"]
    A[0], D[0], X[0], Y[0], H[0] = 0.0, 0.0, x0, y0, h0
    np.subtract(vref, V[:-1], out=A[1:])
    A[1:] *= kv
    vs = np.maximum(V[:-1], cfg.min_speed_mps)                                    # (S, M)
    g_lat = cfg.k_lateral_1ps / vs
    g_h = cfg.k_heading_1ps / vs
    evdt = V[:-1] * dt
    yr = np.ascontiguousarray(candidates.y[:, :S + 1].T)                          # (S+1, M)
    shm = math.sin(cfg.heading_ref_max_rad)   # clip before arcsin == clip of the reference
    tsl = math.tan(cfg.steer_max_rad) / Lw    # tan(steer) / L clipped <=> steer clipped
    U = D                                     # holds tan(steer) / L until the end
    q, t = np.empty(M), np.empty(M)
    mx, mn, sub, mul, add = np.maximum, np.minimum, np.subtract, np.multiply, np.add
    for k in range(1, S + 1):
        ey, eh, u = Y[k - 1], H[k - 1], U[k]
        sub(yr[k], ey, out=q)
        q *= g_lat[k - 1]
        mx(q, -shm, out=q)
        mn(q, shm, out=q)
        np.arcsin(q, out=q)                   # heading reference
        q -= eh
        mul(q, g_h[k - 1], out=u)             # heading rate / speed
        mx(u, -tsl, out=u)
        mn(u, tsl, out=u)
        mul(u, evdt[k - 1], out=t)
        add(eh, t, out=H[k])
        np.sin(eh, out=t)
        t *= evdt[k - 1]
        add(ey, t, out=Y[k])
    if S and float(np.abs(H[:-1]).max()) + cfg.heading_ref_max_rad >= math.pi - 1e-6:
        return _ego_rollout_general(scene, candidates, cfg, S)  # the wrap would have acted
    X[1:] = np.cos(H[:-1]) * evdt
    np.cumsum(X, axis=0, out=X)
    U[1:] *= Lw
    np.arctan(U[1:], out=U[1:])
    return R


def _ego_rollout_general(scene: Scene, candidates: Candidates, cfg: EnvironmentConfig,
                         S: int) -> dict:
    """The ego controller step by step, with the speed cap and the heading wrap."""
    M, dt = len(candidates), cfg.dt_s
    Lw = cfg.wheelbase_factor * float(scene.ego_length)
    yr = np.ascontiguousarray(candidates.y[:, :S + 1].T)                          # (S+1, M)
    vref = np.ascontiguousarray((np.diff(candidates.x[:, :S + 1], axis=1) / dt).T)  # (S, M)
    R = {k: np.empty((S + 1, M)) for k in ("x", "y", "v", "h", "a", "d")}
    x0, y0, h0, v0 = _initial_ego(scene, cfg)
    for key, val in (("x", x0), ("y", y0), ("h", h0), ("v", v0), ("a", 0.0), ("d", 0.0)):
        R[key][0] = val
    X, Y, H, V, A, D = (R[k] for k in ("x", "y", "h", "v", "a", "d"))
    klat, kh, kv, vmin, vmax = (cfg.k_lateral_1ps, cfg.k_heading_1ps, cfg.k_speed_1ps,
                                cfg.min_speed_mps, cfg.ego_v_max_mps)
    hmax, smax, two_pi = cfg.heading_ref_max_rad, cfg.steer_max_rad, 2 * np.pi
    vs, q, t = np.empty(M), np.empty(M), np.empty(M)
    for k in range(1, S + 1):
        ex, ey, eh, ev = X[k - 1], Y[k - 1], H[k - 1], V[k - 1]
        np.maximum(ev, vmin, out=vs)
        np.subtract(yr[k], ey, out=q)
        q *= klat
        q /= vs
        np.maximum(q, -1.0, out=q)
        np.minimum(q, 1.0, out=q)
        np.arcsin(q, out=q)
        np.maximum(q, -hmax, out=q)
        np.minimum(q, hmax, out=q)                  # heading reference
        q -= eh                                     # wrap to [-pi, pi)
        q += np.pi
        np.remainder(q, two_pi, out=q)
        q -= np.pi
        q *= kh                                     # heading rate
        st = D[k]
        np.multiply(q, Lw, out=st)
        st /= vs
        np.arctan(st, out=st)
        np.maximum(st, -smax, out=st)
        np.minimum(st, smax, out=st)
        a = A[k]
        np.subtract(vref[k - 1], ev, out=a)
        a *= kv
        if ev.max() > vmax:
            a[:] = np.where(ev > vmax, np.minimum(a, vmax - ev), a)
        np.cos(eh, out=t)                           # explicit Euler: position, heading, speed
        t *= ev
        t *= dt
        np.add(ex, t, out=X[k])
        np.sin(eh, out=t)
        t *= ev
        t *= dt
        np.add(ey, t, out=Y[k])
        np.tan(st, out=t)
        np.multiply(ev, t, out=t)
        t /= Lw
        t *= dt
        np.add(eh, t, out=H[k])
        np.multiply(a, dt, out=t)
        np.add(ev, t, out=V[k])
    return R


def _log_hits(EX, EY, EH, log_x, log_y, log_h, L_e, W_e, nl, nw, bs) -> np.ndarray:
    """Box overlaps (M, N, S+1) of the ego with the *logged* neighbour states (N, S+1), NaN where
    absent; step 0 never. Only (neighbour, step) pairs within reach of some candidate's ego
    (envelope over the candidates) are compared, and only centres within reach get the
    separating-axis test."""
    M, S1 = EX.shape
    N = log_x.shape[0]
    hit = np.zeros((M, N, S1), bool)
    reach = bs * (math.hypot(L_e, W_e) + np.hypot(nl, nw)) / 2                    # (N,)
    r = reach[:, None]
    rel = (log_x > EX.min(0) - r) & (log_x < EX.max(0) + r) & \
        (log_y > EY.min(0) - r) & (log_y < EY.max(0) + r)                         # (N, S+1)
    rel[:, 0] = False
    ir, kr = np.nonzero(rel)
    if ir.size == 0:
        return hit
    lx, ly, rr = log_x[ir, kr], log_y[ir, kr], reach[ir]
    near = (np.abs(lx - EX[:, kr]) < rr) & (np.abs(ly - EY[:, kr]) < rr)          # (M, K)
    mi, q = np.nonzero(near)
    if mi.size:
        i, k = ir[q], kr[q]
        hit[mi, i, k] = _boxes_overlap(EX[mi, k], EY[mi, k], EH[mi, k], bs * L_e, bs * W_e,
                                       lx[q], ly[q], log_h[i, k], bs * nl[i], bs * nw[i])
    return hit


def _ego_gate(EX, EY, EVX, LX, LC, LHW, LV, LP, L_e, nl, p_idm) -> np.ndarray:
    """(S+1, M, N) bool: the ego is ahead of a logged-present neighbour in its lane band with a
    bumper gap below s*(neighbour, ego) (a necessary condition of an override by the ego).
    Step 0 excluded. A cheap (step, neighbour) prefilter on the candidates' envelope first."""
    S1, M = EX.shape
    N = LX.shape[1]
    sqab2 = 2.0 * math.sqrt(p_idm.a_max * p_idm.b)
    vl_lo, vl_hi = float(EVX.min()), float(EVX.max())
    dyn = np.maximum(LV * (LV - vl_lo), LV * (LV - vl_hi)) / sqab2             # max over v_lead
    reach = p_idm.s0 + np.maximum(LV * p_idm.tau + dyn, 0.0) + (L_e + nl[None, :]) / 2 + 1e-6
    eps = 1e-6
    rel = LP & (LC - LHW - eps <= EY.max(1)[:, None]) & (LC + LHW + eps >= EY.min(1)[:, None]) \
        & (LX < EX.max(1)[:, None]) & (LX + reach > EX.min(1)[:, None])
    rel[0] = False
    gate = np.zeros((S1, M, N), bool)
    kr, ir = np.nonzero(rel)
    if kr.size == 0:
        return gate
    de = EX[kr] - LX[kr, ir][:, None]                                            # (K, M)
    ok = (de > 0.0) & (np.abs(EY[kr] - LC[kr, ir][:, None]) <= LHW[kr, ir][:, None])
    a, m = np.nonzero(ok)
    k, i = kr[a], ir[a]
    close = (de[a, m] - (L_e + nl[i]) / 2) < idm_desired_gap(LV[k, i], EVX[k, m], p_idm)
    gate[k[close], m[close], i[close]] = True
    return gate


class _Pairs:
    """Overridden (candidate, neighbour) pairs: growable flat arrays plus per-step histories.

    f rows (the follower fields of a pair, current): band centre, band half-width, length,
    desired speed, x, v, y; hold: band at override; des (S+1, cap): desired speed per step;
    hist (S+1, 3, cap): x, v, y per step (from the override step on); hh (S+1, cap): heading."""

    NAMES = ("m", "i", "kov", "f", "hold", "accdt", "des", "hist", "hh")

    def __init__(self, cap: int, S: int):
        self.m, self.i, self.kov = (np.zeros(cap, np.intp) for _ in range(3))
        self.f, self.hold = np.zeros((7, cap)), np.zeros((2, cap))
        self.accdt = np.zeros(cap)
        self.des, self.hist, self.hh = np.zeros((S + 1, cap)), np.zeros((S + 1, 3, cap)), \
            np.zeros((S + 1, cap))

    def reserve(self, n: int) -> None:
        cap = self.m.size
        if n <= cap:
            return
        new = max(2 * cap, n)

        def grow(a):
            out = np.zeros(a.shape[:-1] + (new,), a.dtype)
            out[..., :cap] = a
            return out
        for name in self.NAMES:
            setattr(self, name, grow(getattr(self, name)))


def _reactive_neighbours(scene: Scene, log: dict, R: dict, cfg: EnvironmentConfig, S: int,
                         XVY: np.ndarray, Nb: dict, hit: np.ndarray, off_k: np.ndarray) -> int:
    """The reactive model, in place: XVY (3, M, N, S+1) (x, v, y) and the Nb arrays hold the log
    on entry (NaN where absent), hit the ego's box overlaps with the log; the overridden pairs'
    states are written over them (hits of those: by the caller). Returns the last step run.

    Every (candidate, neighbour) pair that is never overridden replays its log, so only the
    overridden pairs are simulated (flat arrays). At step k the leader search runs only for the
    overridden pairs and for the *candidate followers*: replaying, logged-present neighbours
    with the ego or an overridden vehicle ahead in their band and close enough to be possibly
    within the IDM desired gap (a necessary condition of an override); no other neighbour can
    be overridden at step k. Steps before the first possible override are skipped, and the loop
    ends once every candidate has certainly had its first event (off-road, or a collision with a
    vehicle that was still replaying then): nothing after it is kept.

    The leader search of a step is one argmin over the followers' vehicles at state k, the ego
    as column 0 (so it wins ties) and the neighbours as columns 1..N; the override test and the
    IDM accelerations share one desired-gap evaluation.
    """
    _, M, N, _ = XVY.shape
    dt, p_idm = cfg.dt_s, cfg.idm
    L_e = float(scene.ego_length)
    nl = np.asarray(scene.neighbour_length, float)
    LX, LY, LV, LH, LC, LHW = (np.ascontiguousarray(log[k].T) for k in
                               ("x", "y", "vx", "heading", "band_c", "band_hw"))  # (S+1, N)
    LP = np.ascontiguousarray(log["p"].T)
    # per step, per neighbour: the follower fields (c, hw, length, desired speed, x, v, y)
    LOG7 = np.stack([LC, LHW, np.broadcast_to(nl, LX.shape), LV, LX, LV, LY], axis=1)
    LXn = np.where(LP, LX, np.nan)                                                # (S+1, N)
    EX, EY = R["x"], R["y"]                                                        # (S+1, M)
    EVX = R["v"] * np.cos(R["h"])                    # ego speed along x: its IDM leader speed
    gate = _ego_gate(EX, EY, EVX, LX, LC, LHW, LV, LP, L_e, nl, p_idm)
    gate_any = gate.any((1, 2))
    if not gate_any.any():
        return S
    # first event of each candidate with every neighbour replaying (S+1: none)
    ev = off_k | hit.any(1)
    k_ev = np.where(ev.any(1), ev.argmax(1), S + 1)
    k_check = int(k_ev.max()) + 1                    # all those events are before this step
    # bound of s*(v, v_lead) over v_lead >= 0 (overridden speeds are >= 0) plus the largest
    # half-length sum: farther behind an overridden vehicle, a neighbour cannot be overridden
    sqab2 = 2.0 * math.sqrt(p_idm.a_max * p_idm.b)
    reach_u = p_idm.s0 + np.maximum(LV * p_idm.tau + LV * np.maximum(LV, 0.0) / sqab2, 0.0) \
        + (nl[None, :] + nl.max()) / 2                                            # (S+1, N)
    reach_u[LV < 0.0] = np.inf                       # (the bound needs v >= 0)
    # the state at step k of every vehicle of every candidate: column 0 the ego, 1.. neighbours
    ST = np.empty((3, M, N + 1))                     # x, v, y
    E3 = np.stack([EX, EVX, EY], axis=1)                                          # (S+1, 3, M)
    L3 = np.stack([LXn, np.where(LP, LV, np.nan), np.where(LP, LY, np.nan)], axis=1)
    Lcol = np.concatenate([[L_e], nl])               # lengths of the columns

    lat_log = cfg.overridden_lateral == "log"
    v0_log = cfg.idm_v0 == "log"
    tau, s0, a_max, a_clip, delta = p_idm.tau, p_idm.s0, p_idm.a_max, p_idm.a_clip, p_idm.delta
    floor = p_idm.floor_dynamic_term
    OVRx = np.zeros((M, N + 1), bool)                # overridden as of the previous step
    OVRx[:, 0] = True                                # (the ego counts as a special leader)
    NOVR = np.ones((M, N), bool)
    pr = _Pairs(min(M * N, 4 * M + 16), S)
    P = 0
    k_last = S
    mx, mn, sub = np.maximum, np.minimum, np.subtract
    for k in range(1, S + 1):
        if k == k_check:  # every candidate stopped before k if its event was with a replayer
            trusted = np.ones((M, N), bool)
            trusted[pr.m[:P], pr.i[:P]] = pr.kov[:P] >= k_ev[pr.m[:P]]
            rows = np.arange(M)
            ke = np.minimum(k_ev, S)
            if np.all(off_k[rows, ke] | (hit[rows, :, ke] & trusted).any(1)):
                k_last = k - 1
                break
        if P == 0 and not gate_any[k]:
            continue
        L7 = LOG7[k]
        ST[:, :, 0] = E3[k]
        ST[:, :, 1:] = L3[k][:, None, :]
        if P:  # IDM step of the overridden pairs (acceleration from state k-1)
            m_, i_, pf = pr.m[:P], pr.i[:P], pr.f[:, :P]
            xvy = pf[4:]
            t = pf[5] * dt
            pf[4] += t
            pf[5] += pr.accdt[:P]
            mx(pf[5], 0.0, out=pf[5])
            pf[3] = pr.des[k, :P]
            if lat_log:
                lp_p = LP[k, i_]
                pf[6] = np.where(lp_p, LY[k, i_], pf[6])
                pr.hh[k, :P] = np.where(lp_p, LH[k, i_], 0.0)
                pf[:2] = np.where(lp_p, L7[:2, i_], pr.hold[:, :P])
            pr.hist[k, :, :P] = xvy
            ST[:, m_, i_ + 1] = xvy
            # replaying neighbours behind an overridden vehicle, in band, within reach
            dq = pf[4][:, None] - LXn[k]                                          # (P, N)
            ok = np.abs(pf[6][:, None] - L7[0]) <= L7[1]
            ok &= dq > 0.0
            ok &= dq < reach_u[k]
            qq, ii = np.nonzero(ok)
            cand = gate[k].copy()
            cand[m_[qq], ii] = True
            cand &= NOVR
            mc, ic = np.nonzero(cand)
            mf = np.concatenate([m_, mc])
            FM = np.concatenate([pf[:6], L7[:6, ic]], axis=1)
        else:
            mc, ic = np.nonzero(gate[k])
            if mc.size == 0:
                continue
            mf = mc
            FM = L7[:6, ic]
        fc, fhw, fl, fdes, fx, fv = FM
        # leader search at state k (absent vehicles are NaN; the follower itself has dn = 0)
        G = ST[:, mf]                                                           # (3, F, N+1)
        dn = sub(G[0], fx[:, None])
        band = sub(G[2], fc[:, None])
        np.abs(band, out=band)
        okb = band <= fhw[:, None]
        okb &= dn > 0.0
        dn[~okb] = np.inf
        j = dn.argmin(1)
        F = mf.size
        rows = np.arange(F)
        dmin = dn[rows, j]
        gap = dmin - (Lcol[j] + fl) / 2                                          # inf: no leader
        v_lead = G[1][rows, j]
        # one desired gap for the override test and the IDM
        dyn = fv * tau + fv * (fv - v_lead) / sqab2
        if floor:
            mx(dyn, 0.0, out=dyn)
        sstar = dyn + s0
        # new overrides among the candidates (special = ego or overridden before step k)
        nn = np.flatnonzero(OVRx[mc, j[P:]] & (gap[P:] < sstar[P:]))
        n_new = nn.size
        if n_new:
            mn_, in_ = mc[nn], ic[nn]
            pr.reserve(P + n_new)
            sl = slice(P, P + n_new)
            pr.m[sl], pr.i[sl], pr.kov[sl] = mn_, in_, k
            pr.f[:, sl] = L7[:, in_]
            pr.hold[:, sl] = L7[:2, in_]
            v0 = L7[3, in_]
            pr.des[:, sl] = np.where(LP[:, in_], LV[:, in_], v0) if v0_log else v0
            pr.hist[k, :, sl] = L7[4:, in_]
            OVRx[mn_, in_ + 1] = True
            NOVR[mn_, in_] = False
            if (v0 < 0.0).any():  # the IDM takes max(v, 0) (the override test does not)
                vp = mx(fv, 0.0)
                dyn = vp * tau + vp * (vp - v_lead) / sqab2
                if floor:
                    mx(dyn, 0.0, out=dyn)
                sstar = dyn + s0
                fv = vp
        # IDM accelerations of the followers (kept for the overridden pairs), for k -> k+1
        r = fv / mx(fdes, 0.1)
        if delta == 4.0:
            r *= r
            r *= r
        else:
            r = r ** delta
        qv = sstar / mx(gap, 0.01)
        qv *= qv
        acc = sub(1.0, r, out=r)
        acc -= qv
        acc *= a_max
        mx(acc, -a_clip, out=acc)
        mn(acc, a_clip, out=acc)
        acc *= dt
        pr.accdt[:P] = acc[:P]
        if n_new:
            pr.accdt[P:P + n_new] = acc[P + nn]
            P += n_new
    if P == 0:
        return k_last
    # overridden (and present) from kov on; simulated states after kov (at kov: the log)
    m_, i_, t = pr.m[:P], pr.i[:P], np.arange(S + 1)
    on = t[None, :] >= pr.kov[:P, None]                                          # (P, S+1)
    sim = (t[None, :] > pr.kov[:P, None]) & (t[None, :] <= k_last)
    Nb["o"][m_, i_] = on
    Nb["p"][m_, i_] |= on
    hist = np.moveaxis(pr.hist[:, :, :P], 0, -1)                                  # (3, P, S+1)
    XVY[:, m_, i_] = np.where(sim, hist, XVY[:, m_, i_])
    ha = np.zeros((P, S + 1))
    ha[:, 1:] = np.diff(hist[1], axis=1) / dt
    Nb["acc"][m_, i_] = np.where(sim, ha, Nb["acc"][m_, i_])
    if lat_log:
        Nb["h"][m_, i_] = np.where(sim, pr.hh[:, :P].T, Nb["h"][m_, i_])
    else:
        Nb["h"][m_, i_] = np.where(sim, 0.0, Nb["h"][m_, i_])
    return k_last


def rollout(scene: Scene, candidates: Candidates, road: Road,
            config: EnvironmentConfig | None = None) -> Rollout:
    """Roll out all candidates in the environment model at once (loop over time steps only).

    Exact speed-ups (same outputs as :func:`rollout_loop`): the ego is rolled out first (it
    reacts to nobody); the neighbour arrays start as the log and only the overridden
    (candidate, neighbour) pairs are simulated, with a leader search per step only for those
    pairs and for the neighbours that could be overridden at that step; steps before the first
    possible override are skipped and the loop stops once every candidate has had its first
    event (see ``_reactive_neighbours``). Collisions with replaying vehicles are checked on the
    log, those with overridden vehicles on their simulated states.
    """
    cfg = config or EnvironmentConfig()
    S = _n_steps(scene, candidates, cfg)
    M, N = len(candidates), scene.n_neighbours
    log = _log_arrays(scene, road, S, cfg)
    L_e, W_e = float(scene.ego_length), float(scene.ego_width)
    nl = np.asarray(scene.neighbour_length, float)
    nw = np.asarray(scene.neighbour_width, float)
    R = _ego_rollout(scene, candidates, cfg, S)
    EX, EY, EH = R["x"].T, R["y"].T, R["h"].T                                     # (M, S+1)
    off_k = ~road.on_road(_clip_x_to_road(road, EX), EY) if len(road.lanes) \
        else np.zeros(EX.shape, bool)
    off_k[:, 0] = False
    reactive = cfg.neighbour_mode == "reactive" and N > 0
    shape = (M, N, S + 1)
    tpl = lambda a: np.broadcast_to(a, shape).copy() if reactive else np.broadcast_to(a, shape)
    nan_log = {k: np.where(log["p"], log[k], np.nan) for k in ("x", "y", "vx", "heading")}
    if reactive:  # x, v, y in one block (the simulation reads them together)
        XVY = np.empty((3,) + shape)
        for row, src in enumerate(("x", "vx", "y")):
            XVY[row] = nan_log[src]
        Nb = {"x": XVY[0], "v": XVY[1], "y": XVY[2]}
    else:
        Nb = {k: tpl(nan_log[src]) for k, src in (("x", "x"), ("y", "y"), ("v", "vx"))}
    Nb["h"] = tpl(nan_log["heading"])
    Nb["p"] = tpl(log["p"])
    Nb["o"] = np.zeros(shape, bool)
    Nb["acc"] = np.zeros(shape)
    bs = cfg.box_scale
    hit = _log_hits(EX, EY, EH, nan_log["x"], nan_log["y"], nan_log["heading"], L_e, W_e, nl, nw,
                    bs)
    if reactive:
        k_last = _reactive_neighbours(scene, log, R, cfg, S, XVY, Nb, hit, off_k)
        o = Nb["o"].copy()
        o[..., k_last + 1:] = False
        mi, ni = np.nonzero(o.any(2))              # re-check the overridden pairs' simulated states
        if mi.size:
            t = np.arange(S + 1)
            kov = o[mi, ni].argmax(1)
            sim = (t[None, :] > kov[:, None]) & (t[None, :] <= k_last)
            pm, pk = np.nonzero(sim)
            m2, n2 = mi[pm], ni[pm]
            hit[m2, n2, pk] = _boxes_overlap(
                EX[m2, pk], EY[m2, pk], EH[m2, pk], bs * L_e, bs * W_e, Nb["x"][m2, n2, pk],
                Nb["y"][m2, n2, pk], Nb["h"][m2, n2, pk], bs * nl[n2], bs * nw[n2])
    return _finish_fast(scene, cfg, S, {k: v.T for k, v in R.items()}, Nb, hit, hit.any(1),
                        off_k)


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


def _finish_fast(scene, cfg, S, E, Nb, hit, hit_k, off_k) -> Rollout:
    """:func:`_finish` for :func:`rollout`: the same stop steps and freezing, in place, on arrays
    that are NaN where absent already (E: (M, S+1) views, Nb: (M, N, S+1), maybe read-only)."""
    stop, rows, events = _events(hit, hit_k, off_k, S)
    E = {k: np.array(v) for k, v in E.items()}
    Nb = {k: (v if v.flags.writeable else v.copy()) for k, v in Nb.items()}
    if (stop < S).any():  # freeze: after the stop step, the stop-step values (accelerations 0)
        after = np.arange(S + 1)[None, :] > stop[:, None]                          # (M, S+1)
        for k, a in E.items():
            np.copyto(a, 0.0 if k in ("a", "d") else a[rows, stop][:, None], where=after)
        after = after[:, None, :]
        for k, a in Nb.items():
            np.copyto(a, 0.0 if k == "acc" else a[rows, :, stop][:, :, None], where=after)
    return _assemble(scene, cfg, S, E, Nb, stop, events)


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


# ---- the straightforward reference implementation ---------------------------------------------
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


# ---- synthetic scenes (tests, benchmark) -------------------------------------------------------
def constant_velocity_scene(ego: tuple[float, float, float], neighbours=(), *,
                            steps: int = 50, dt_s: float = DT_S, ego_size=(4.5, 1.8),
                            size=(4.5, 1.8), scene_id: str = "synthetic") -> Scene:
    """A Scene whose vehicles all drive straight at constant speed.

    ego: (x0, y0, vx) [m, m, m/s]; neighbours: iterable of (x0, y0, vx) or
    (x0, y0, vx, first_step, last_step) (present on steps first..last inclusive).
    """
    t = np.arange(steps + 1) * dt_s
    ex0, ey0, evx = ego
    rows = [tuple(n) + (0, steps)[len(n) - 3:] if len(n) == 3 else tuple(n) for n in neighbours]
    N = len(rows)
    nx = np.full((N, steps + 1), np.nan)
    ny, nvx, nvy = nx.copy(), nx.copy(), nx.copy()
    pres = np.zeros((N, steps + 1), bool)
    for i, (x0, y0, vx, a, b) in enumerate(rows):
        pres[i, int(a):int(b) + 1] = True
        nx[i] = np.where(pres[i], x0 + vx * t, np.nan)
        ny[i] = np.where(pres[i], y0, np.nan)
        nvx[i] = np.where(pres[i], vx, np.nan)
        nvy[i] = np.where(pres[i], 0.0, np.nan)
    z = np.zeros(steps + 1)
    return Scene(scene_id=scene_id, location="synthetic", ego_id=0, frame0=0, t0_s=0.0,
                 ego_length=float(ego_size[0]), ego_width=float(ego_size[1]),
                 ego_x=ex0 + evx * t, ego_y=ey0 + z, ego_vx=evx + z, ego_vy=z.copy(),
                 ego_ax=z.copy(), ego_ay=z.copy(), ego_lane=np.zeros(steps + 1, int),
                 neighbour_ids=np.arange(1, N + 1, dtype=np.int64), neighbour_x=nx,
                 neighbour_y=ny, neighbour_vx=nvx, neighbour_vy=nvy, neighbour_present=pres,
                 neighbour_lane=np.where(pres, 1, 0), neighbour_length=np.full(N, float(size[0])),
                 neighbour_width=np.full(N, float(size[1])), dt_s=dt_s)
