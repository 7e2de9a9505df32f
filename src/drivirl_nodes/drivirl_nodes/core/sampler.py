"""Polynomial trajectory sampler (paper Sec. III-B, IV-A; docs/method.md §5).

A candidate is a *reference* trajectory: a longitudinal quartic x(t) from the ego's initial
state to a target speed, and a lateral quintic y(t) to a target lateral position, both over the
horizon T. The environment model (``core.environment``) tracks it with the ego controller; the
polynomial itself is never the executed trajectory.

Road frame: x along travel, y to the LEFT (REP-103). Lateral decisions: -1 right lane, 0 keep,
+1 left lane. Candidate order: lateral-major (left, keep, right, as the reference), target
speeds ascending within each lateral decision.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields
from enum import StrEnum

import numpy as np

from . import polynomial_kernels
from .road import Road
from .types import DT_S, Scene

LATERAL_ORDER = (1, 0, -1)  # left, keep, right


class HumanEnd(StrEnum):
    """Which logged end quantity the demonstration's quartic matches (its one free
    longitudinal parameter is the target speed; the end position is free otherwise)."""

    SPEED = "speed"          # the reference: target speed = the logged end speed
    POSITION = "position"    # the target speed whose quartic reaches the logged end position


def _default_offsets() -> np.ndarray:
    return np.arange(-5.0, 5.5, 1.0)  # the paper's [v-5, v+5] at 1 m/s: 11 speeds


@dataclass
class SamplingConfig:
    """Sampling space of the planner.

    speed_offsets_mps: target speeds are v0 + offsets, clipped at 0 (duplicates after clipping
    are dropped when ``dedupe_speeds``). ``paper_code_speeds`` replaces that by the reference's
    ``linspace(max(v0-5, 0), v0+5, 10)`` (10 speeds, method §5.1). Lateral targets: the current
    y (keep) plus the left/right lane centres that exist (clean, method §5.2);
    ``all_lateral=True`` always samples three, a missing lane at own lane centre +/- own lane width
    (reference: off-road). Gaussian noise of ``lateral_noise_std_m`` is added to every sampled
    lateral target (reference 0.2 m, method §5.3), from a seeded rng. End derivatives a_xe = v_ye =
    a_ye = 0.

    ``human_end``: how the demonstration is expressed as a candidate (``_human_target``). With
    the logged end speed (the reference) the quartic's end position is off by
    (a0 error) T^2 / 12 for an error in the initial acceleration (2.1 m per m/s^2 at T = 5 s):
    from causal states (a0 error ~1.3 m/s^2 RMS) 46 % of the I-80 training demonstrations
    missed the log by more than the 2.5 m validity filter, 30 % from centred states. Matching
    the end position instead puts the demonstration's reference where the human got to.
    """

    horizon_s: float = 5.0
    dt_s: float = DT_S
    speed_offsets_mps: np.ndarray = field(default_factory=_default_offsets)
    paper_code_speeds: bool = False
    n_paper_speeds: int = 10
    dedupe_speeds: bool = True
    all_lateral: bool = False
    lateral_noise_std_m: float = 0.0
    seed: int = 0
    axe_mps2: float = 0.0
    vye_mps: float = 0.0
    aye_mps2: float = 0.0
    human_end: HumanEnd = HumanEnd.POSITION
    # driving only (None: the paper's keep target, the current y): the keep target is the
    # nearest y at which the ego's full footprint lies inside its lane band with this much
    # clearance to each edge [m] (a wide vehicle standing at its lane's edge straddles the
    # line, and in a lateral contact an ego in two lanes is the one at fault)
    keep_in_lane_margin_m: float | None = None
    # driving only: the keep target is also at most this far from the centre of the ego's
    # lane [m] (0: the centre, a lane-keeping driver): an ego that began a pass, or ended a
    # given-up lane change, far off its lane's centre otherwise stayed there for the whole
    # pass, nearer the vehicles passing on that side (the stop, car-following and fallback
    # profiles aim at the centre)
    keep_within_m: float | None = None
    # driving only: the reference never runs backward (x held at its running maximum, speed
    # and acceleration 0 while held). A quartic to a low target speed from a hard-braking
    # start (a0 = -8 m/s^2 after the fallback) dips below zero speed, and the tracking
    # controller, whose speed reference is the reference's dx/dt, then reversed the ego
    forward_only: bool = False

    def __post_init__(self) -> None:
        for name in ("keep_in_lane_margin_m", "keep_within_m"):
            v = getattr(self, name)
            if v is not None and not v >= 0:
                raise ValueError(f"{name} must be >= 0 or None")
        try:
            self.human_end = HumanEnd(self.human_end)
        except ValueError:
            raise ValueError(f"human_end must be one of {[e.value for e in HumanEnd]}, "
                             f"not {self.human_end!r}") from None

    @property
    def steps(self) -> int:
        return int(round(self.horizon_s / self.dt_s))

    @classmethod
    def clean(cls, **kw) -> SamplingConfig:
        """Our planner default: 11 speeds, only available lanes, no noise (up to 33 candidates)."""
        return cls(**kw)

    @classmethod
    def driving(cls, **kw) -> SamplingConfig:
        """The clean sampling of a driving planner (closed loop): the keep target inside the
        lane on the ego's footprint, 0.2 m from each edge (the safety layer's lateral margin),
        and at most ``closed_loop_metrics.OFF_CENTRE_M`` (0.5 m) from the lane's centre;
        references that never run backward."""
        return cls(**{"keep_in_lane_margin_m": 0.2, "keep_within_m": 0.5, "forward_only": True,
                      **kw})

    @classmethod
    def paper_code(cls, **kw) -> SamplingConfig:
        """The reference code: 10 speeds, always 3 lateral targets, N(0, 0.2 m) noise (30),
        the demonstration to the logged end speed."""
        base = dict(paper_code_speeds=True, all_lateral=True, lateral_noise_std_m=0.2,
                    human_end=HumanEnd.SPEED)
        base.update(kw)
        return cls(**base)


@dataclass
class Candidates:
    """M reference trajectories sampled at t (S+1,), coefficients in ascending powers of t."""

    target_vx: np.ndarray   # (M,) m/s
    target_y: np.ndarray    # (M,) m (noise included)
    lateral: np.ndarray     # (M,) int8: -1 right, 0 keep, +1 left
    t: np.ndarray           # (S+1,) s
    x: np.ndarray           # (M, S+1) m
    y: np.ndarray           # (M, S+1) m
    vx: np.ndarray          # (M, S+1) m/s
    vy: np.ndarray          # (M, S+1) m/s
    ax: np.ndarray          # (M, S+1) m/s^2
    ay: np.ndarray          # (M, S+1) m/s^2
    coeff_x: np.ndarray     # (M, 5)
    coeff_y: np.ndarray     # (M, 6)
    is_human: np.ndarray | None = None  # (M,) bool; False for sampled candidates

    def __post_init__(self) -> None:
        if self.is_human is None:
            self.is_human = np.zeros(self.target_vx.shape[0], dtype=bool)

    def __len__(self) -> int:
        return int(self.target_vx.shape[0])

    @property
    def steps(self) -> int:
        return int(self.t.shape[0]) - 1

    def subset(self, idx: np.ndarray) -> Candidates:
        """The candidates at ``idx`` (index array or bool mask)."""
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v if f.name == "t" else v[idx]
        return Candidates(**kw)


# ---- polynomials ---------------------------------------------------------------------------
def _rows(*args) -> list[np.ndarray]:
    """The arguments broadcast to (M,) contiguous float arrays (all scalars: M = 1)."""
    return [np.ascontiguousarray(a, dtype=np.float64).ravel()
            for a in np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, float)) for a in args))]


def quartic_longitudinal(x0, vx0, ax0, vxe, axe, T) -> np.ndarray:
    """(M, 5) coefficients of x(t) with x(0)=x0, x'(0)=vx0, x''(0)=ax0, x'(T)=vxe, x''(T)=axe.

    All arguments broadcast to (M,). End position is free (``polynomial_kernels.quartic``,
    the one closed form)."""
    rows = _rows(x0, vx0, ax0, vxe, axe, T)
    out = np.empty((rows[0].size, 5))
    polynomial_kernels.quartics(*rows, out)
    return out


def quintic_lateral(y0, vy0, ay0, ye, vye, aye, T) -> np.ndarray:
    """(M, 6) coefficients of y(t) matching position/velocity/acceleration at 0 and T
    (``polynomial_kernels.quintic``); arguments broadcast to (M,)."""
    rows = _rows(y0, vy0, ay0, ye, vye, aye, T)
    out = np.empty((rows[0].size, 6))
    polynomial_kernels.quintics(*rows, out)
    return out


def poly_basis(t: np.ndarray, n: int, order: int) -> np.ndarray:
    """(n, S) values of d^order/dt^order t^p at t, p = 0..n-1."""
    powers = np.arange(n)
    fac = np.ones(n)
    for j in range(order):
        fac = fac * np.maximum(powers - j, 0)
    expo = np.maximum(powers - order, 0)
    return fac[:, None] * np.asarray(t, float)[None, :] ** expo[:, None]


def poly_eval(coeff: np.ndarray, t: np.ndarray, order: int = 0) -> np.ndarray:
    """Evaluate the ``order``-th derivative of the polynomials (M, n) at times t (S,) -> (M, S)."""
    return coeff @ poly_basis(t, coeff.shape[1], order)


@functools.lru_cache(maxsize=16)
def _time_grid(steps: int, dt_s: float) -> np.ndarray:
    """The sample times (S+1,) s (once per grid; read-only, shared by every candidate set)."""
    t = np.arange(steps + 1) * dt_s
    t.flags.writeable = False
    return t


def _start_ends(scene: Scene, config: SamplingConfig) -> tuple[np.ndarray, np.ndarray]:
    """The ego's start state (6,) x, vx, ax, y, vy, ay at index 0 and the end derivatives (3,)
    a_xe, v_ye, a_ye, as ``polynomial_kernels.candidate_polynomials`` reads them."""
    start = np.array((scene.ego_x[0], scene.ego_vx[0], scene.ego_ax[0], scene.ego_y[0],
                      scene.ego_vy[0], scene.ego_ay[0]), dtype=np.float64)
    ends = np.array((config.axe_mps2, config.vye_mps, config.aye_mps2), dtype=np.float64)
    return start, ends


def _build(scene: Scene, target_vx: np.ndarray, target_y: np.ndarray, lateral: np.ndarray,
           is_human: np.ndarray, config: SamplingConfig) -> Candidates:
    """The candidates from the ego's initial state (index 0) to the targets (M,): coefficients
    and samples in one compiled call (each sampled quantity a contiguous (M, S+1) block). The
    target arrays become the Candidates' fields as they are (no copies)."""
    t = time_grid(config)
    M = target_vx.shape[0]
    start, ends = _start_ends(scene, config)
    cx, cy = np.empty((M, 5)), np.empty((M, 6))
    px, py = np.empty((3, M, t.shape[0])), np.empty((3, M, t.shape[0]))
    polynomial_kernels.candidate_polynomials(start, ends, float(config.horizon_s), target_vx,
                                             target_y, t, cx, cy, px, py)
    return Candidates(
        target_vx=target_vx, target_y=target_y, lateral=lateral, t=t, x=px[0], y=py[0],
        vx=px[1], vy=py[1], ax=px[2], ay=py[2], coeff_x=cx, coeff_y=cy, is_human=is_human)


def time_grid(config: SamplingConfig) -> np.ndarray:
    """The candidates' sample times (S+1,) s (read-only, shared)."""
    return _time_grid(config.steps, float(config.dt_s))


def samples_into(scene: Scene, target_vx: np.ndarray, target_y: np.ndarray,
                 config: SamplingConfig, P: np.ndarray, cx: np.ndarray, cy: np.ndarray) -> None:
    """``sample_candidates``' samples of the targets (M,) written into the first M rows of a
    larger candidate set: x, vx, ax, y, vy, ay into P[0..5, :M] (P (6, >= M, S+1)), the
    coefficients into cx[:M], cy[:M] (the same compiled call and bits as ``_build``; a
    proposer that appends rows of its own allocates once, ``core.driving_candidates``)."""
    start, ends = _start_ends(scene, config)
    polynomial_kernels.candidate_polynomials(start, ends, float(config.horizon_s), target_vx,
                                             target_y, time_grid(config), cx, cy, P[0:3],
                                             P[3:6])
    if config.forward_only:
        M = target_vx.shape[0]
        _hold_backward(P[0, :M], P[1, :M], P[2, :M])


def target_speeds(v0: float, config: SamplingConfig) -> list[float]:
    """Target longitudinal speeds [m/s] for an initial speed v0, ascending, all >= 0 (Python
    floats: a handful per scene, cheaper as a list than as NumPy calls)."""
    if config.paper_code_speeds:
        return np.linspace(max(v0 - 5.0, 0.0), v0 + 5.0, config.n_paper_speeds).tolist()
    v = [max(v0 + o, 0.0) for o in np.asarray(config.speed_offsets_mps, float).tolist()]
    return sorted(set(v)) if config.dedupe_speeds else sorted(v)


def keep_in_lane(scene: Scene, road: Road, margin_m: float, within_m: float = math.inf
                 ) -> float:
    """The y [m] nearest the ego's current one at which its footprint (width ``ego_width``)
    lies inside its lane band with ``margin_m`` to each edge and its centre at most
    ``within_m`` from the lane's; the lane centre when it cannot fit; the current y off every
    lane."""
    x0, y0 = float(scene.ego_x[0]), float(scene.ego_y[0])
    idx = int(road.lane_index(x0, y0))
    if idx < 0:
        return y0
    c, w = float(road.centres[idx]), float(road.widths[idx])
    room = min(max(0.0, (w - float(scene.ego_width)) / 2 - margin_m), within_m)
    return min(max(y0, c - room), c + room)


def lateral_targets(scene: Scene, road: Road, config: SamplingConfig
                    ) -> tuple[list[float], list[int]]:
    """(targets y [m], decisions -1/0/+1) in the order left, keep, right; unavailable lanes
    dropped unless ``all_lateral`` (then own centre +/- own width, as the reference)."""
    x0, y0 = float(scene.ego_x[0]), float(scene.ego_y[0])
    left, right = road.adjacent_centres(x0, y0)
    if config.all_lateral and (math.isnan(left) or math.isnan(right)):
        idx = int(road.lane_index(x0, y0))
        c = float(road.centres[idx]) if idx >= 0 else y0
        w = float(road.widths[idx]) if idx >= 0 else float(np.median(road.widths))
        left = c + w if math.isnan(left) else left
        right = c - w if math.isnan(right) else right
    keep = y0 if config.keep_in_lane_margin_m is None and config.keep_within_m is None else \
        keep_in_lane(scene, road, config.keep_in_lane_margin_m or 0.0,
                     math.inf if config.keep_within_m is None else config.keep_within_m)
    ys, decs = [], []
    for dec, yy in zip(LATERAL_ORDER, (left, keep, right)):
        if not math.isnan(yy):
            ys.append(yy)
            decs.append(dec)
    return ys, decs


def _speed_reaching(scene: Scene, k: int, config: SamplingConfig) -> float:
    """The target speed [m/s] whose quartic (the ego's initial state, end acceleration
    ``axe_mps2`` at T) passes the logged x at step k. x(t) is linear in the target speed:
    x(t) = x0 + v0 t + a0 t^2 / 2 + dv (t^3 / T^2 - t^4 / (2 T^3))
    + da (t^4 / (4 T^2) - t^3 / (3 T)), dv = v_e - v0 - a0 T, da = a_e - a0."""
    T, t = float(config.horizon_s), k * float(config.dt_s)
    x0, v0, a0 = float(scene.ego_x[0]), float(scene.ego_vx[0]), float(scene.ego_ax[0])
    da = float(config.axe_mps2) - a0
    rest = float(scene.ego_x[k]) - x0 - v0 * t - a0 * t * t / 2 \
        - da * (t ** 4 / (4 * T * T) - t ** 3 / (3 * T))
    return v0 + a0 * T + rest / (t ** 3 / (T * T) - t ** 4 / (2 * T ** 3))


def _human_target(scene: Scene, config: SamplingConfig) -> tuple[float, float, int]:
    """(v_xe [m/s], y_e [m], lateral decision) of the demonstration at min(T, scene end): y_e
    the logged y there; v_xe the logged (smoothed) speed there (``HumanEnd.SPEED``, method
    §2.5) or the speed whose quartic reaches the logged x there (``HumanEnd.POSITION``); a
    lateral decision once |y_e - y_0| >= 1 m."""
    k = min(config.steps, scene.steps)
    ye = float(scene.ego_y[k])
    vxe = float(scene.ego_vx[k]) if config.human_end is HumanEnd.SPEED or k == 0 \
        else _speed_reaching(scene, k, config)
    y0 = float(scene.ego_y[0])
    return vxe, ye, 0 if abs(ye - y0) < 1.0 else (1 if ye > y0 else -1)


def sampled_targets(scene: Scene, road: Road, config: SamplingConfig,
                    rng: np.random.Generator | None = None, human: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sample_candidates``' targets: ((2, M) rows target_vx, target_y (noise drawn from
    ``rng`` included), lateral decisions (M,) int8, is_human (M,) bool)."""
    if rng is None and config.lateral_noise_std_m > 0:
        rng = np.random.default_rng(config.seed)
    speeds = target_speeds(float(scene.ego_vx[0]), config)
    ys, decs = lateral_targets(scene, road, config)
    n = len(speeds) * len(ys)
    tv = speeds * len(ys)                               # lateral-major, speeds ascending
    ty = [yy for yy in ys for _ in speeds]
    lat = [d for d in decs for _ in speeds]
    if human:
        vxe, ye, dec = _human_target(scene, config)
        tv.append(vxe)
        ty.append(ye)
        lat.append(dec)
    targets = np.array((tv, ty), dtype=np.float64)      # (2, M): rows target_vx, target_y
    if config.lateral_noise_std_m > 0:
        targets[1, :n] += rng.normal(0.0, config.lateral_noise_std_m, size=n)
    is_human = np.zeros(len(tv), dtype=bool)
    is_human[n:] = True
    return targets, np.array(lat, dtype=np.int8), is_human


def sample_candidates(scene: Scene, road: Road, config: SamplingConfig | None = None,
                      rng: np.random.Generator | None = None, human: bool = False
                      ) -> Candidates:
    """All candidates of a scene from the ego's initial state (x, vx, ax, y, vy, ay at index 0);
    ``human``: the human polynomial (``human_candidate``) appended last, in the same compiled
    call (the training buffers' and the benchmark's candidate set)."""
    config = config or SamplingConfig()
    targets, lateral, is_human = sampled_targets(scene, road, config, rng, human)
    c = _build(scene, targets[0], targets[1], lateral, is_human, config)
    if config.forward_only:
        hold_backward(c)
    return c


def hold_backward(c: Candidates) -> None:
    """In place: each reference's x held at its running maximum where it would run backward
    (speed and acceleration 0 there and where its speed is negative); a reference that never
    does is unchanged."""
    _hold_backward(c.x, c.vx, c.ax)


def _hold_backward(x: np.ndarray, vx: np.ndarray, ax: np.ndarray) -> None:
    run_max = np.maximum.accumulate(x, axis=1)
    held = (x < run_max) | (vx < 0.0)
    if held.any():
        x[...] = run_max
        vx[held] = 0.0
        ax[held] = 0.0


def human_candidate(scene: Scene, config: SamplingConfig | None = None) -> Candidates:
    """The demonstration re-expressed as a polynomial (M=1), from the same start state to the
    logged end at T: y_e = ego_y[S_T], and v_xe the logged end speed or the speed that reaches
    the logged end position (``SamplingConfig.human_end``); end derivatives as the sampled
    candidates. No noise."""
    config = config or SamplingConfig()
    vxe, ye, dec = _human_target(scene, config)
    return _build(scene, np.array((vxe,)), np.array((ye,)), np.array((dec,), dtype=np.int8),
                  np.ones(1, dtype=bool), config)
