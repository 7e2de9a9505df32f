"""Interactive environment model (paper Sec. III-C; docs/method.md §7-§9), compiled.

The rollout is the plain loop over candidates, steps and vehicles in ``core/kernels.py``
(numba); this module holds its configuration, its result and the array plumbing. The simple
Python reference it must equal lives in ``tests/reference/environment_ref.py``.

Ego: the reference trajectory of a candidate is tracked by a *cascaded proportional controller*
on the time-indexed reference (the paper calls it "pure pursuit"; it has no look-ahead and no
longitudinal position feedback, method §7.2): lateral v_cmd = K_lat (y_ref,k - y) -> heading
reference arcsin(v_cmd / v) clipped to +/- pi/4 -> heading rate K_h (h_ref - h) -> steering
arctan(L hdot / v) clipped to +/- pi/3; longitudinal a = K_v (v_ref - v) with v_ref the speed of
the reference positions. A kinematic bicycle without slip (explicit Euler: position, heading,
then speed), wheelbase = ``wheelbase_factor`` x vehicle length (reference: the length itself).

Neighbours (``neighbour_mode='reactive'``): replay their log (position from the log, speed =
logged vx) until *overridden*. Step k (state k-1 -> k): the ego moves; overridden neighbours
move by IDM with the acceleration computed at state k-1; the others take log row k. Then at
state k every neighbour V finds its leader F: the nearest present vehicle ahead (centre x larger)
whose centre lies in V's lane band (|y_F - c_V| <= w/2 + margin, c_V the centre of V's nearest
lane, searched on the continuous road: method §3.3). A replaying, logged-present V becomes
overridden (latched) when F is the ego or an already-overridden neighbour (overridden before step k;
a chain therefore advances by at least one step per link) and the bumper gap is below the IDM
desired gap s*(V, F). Overridden vehicles keep their lateral position and their lane band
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
"""
from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from . import kernel_layout, kernels
from .idm import ENV_IDM, IDMParams
from .kernel_layout import BAD_X, START_ROWS
from .road import Road
from .sampler import Candidates
from .types import DT_S, Scene


class NeighbourMode(str, enum.Enum):
    """How neighbours behave: react to the ego (IDM override chain) or replay their log."""

    REACTIVE = "reactive"
    LOG = "log"


class IdmV0(str, enum.Enum):
    """Desired speed of an overridden vehicle: the logged speed where the log goes on, or the
    speed at override (the reference)."""

    LOG = "log"
    AT_OVERRIDE = "at_override"


class OverriddenLateral(str, enum.Enum):
    """Lateral position of an overridden vehicle: held (with its lane band) or the logged y."""

    HOLD = "hold"
    LOG = "log"


class InitialHeading(str, enum.Enum):
    """Ego heading at step 0: atan2(vy0, vx0), or 0 as the reference (method §2.5)."""

    VELOCITY = "velocity"
    ZERO = "zero"


NEIGHBOUR_MODES = tuple(m.value for m in NeighbourMode)
_ENUM_FIELDS = (("neighbour_mode", NeighbourMode), ("idm_v0", IdmV0),
                ("overridden_lateral", OverriddenLateral), ("initial_heading", InitialHeading))


@dataclass(frozen=True)
class EnvironmentConfig:
    """Environment-model parameters (SI). Defaults: our clean mode. Frozen (a cache key); the
    modes are enums (their string values are accepted and converted once, here)."""

    dt_s: float = DT_S
    n_steps: int | None = None          # simulated steps; None = all of the candidates' horizon
    k_lateral_1ps: float = 5.0          # lateral position gain [1/s]
    heading_ref_max_rad: float = math.pi / 4
    k_heading_1ps: float = 10.0         # heading gain [1/s]
    steer_max_rad: float = math.pi / 3
    k_speed_1ps: float = 5.0            # speed gain [1/s]
    ego_v_max_mps: float = 30.0
    wheelbase_factor: float = 1.0       # wheelbase = factor x ego length (reference 1.0)
    initial_heading: InitialHeading = InitialHeading.VELOCITY
    idm: IDMParams = field(default_factory=lambda: ENV_IDM)
    idm_v0: IdmV0 = IdmV0.LOG
    overridden_lateral: OverriddenLateral = OverriddenLateral.HOLD
    box_scale: float = 0.9              # collision boxes 0.9 L x 0.9 W
    lane_margin_m: float = 1.0          # lane-band membership margin
    neighbour_mode: NeighbourMode = NeighbourMode.REACTIVE
    min_speed_mps: float = 0.01         # speed floor in the controller's divisions
    # > 0: heading reference atan(e_y / max(v / K_lat, this)) [m] instead of arcsin(K_lat e_y /
    # v), so the heading stays small at low speed (driving; 0: the paper's law)
    lateral_lookahead_min_m: float = 0.0

    def __post_init__(self) -> None:
        for name, kind in _ENUM_FIELDS:
            value = getattr(self, name)
            try:
                object.__setattr__(self, name, kind(value))
            except ValueError:
                raise ValueError(f"{name} must be one of {[m.value for m in kind]}, "
                                 f"not {value!r}") from None
        if self.n_steps is not None and int(self.n_steps) < 0:
            raise ValueError(f"n_steps must be >= 0 or None, not {self.n_steps!r}")
        if not (self.dt_s > 0 and self.wheelbase_factor > 0 and self.box_scale > 0):
            raise ValueError("dt_s, wheelbase_factor and box_scale must be > 0")

    @functools.cached_property
    def kernel_params(self) -> kernel_layout.KernelParams:
        """The configuration as the kernels read it (built once per configuration object, kept
        in its __dict__: the frozen fields, its equality and hash, are untouched)."""
        p = self.idm
        return kernel_layout.KernelParams(
            dt=float(self.dt_s), k_lateral=float(self.k_lateral_1ps),
            heading_ref_max=float(self.heading_ref_max_rad), k_heading=float(self.k_heading_1ps),
            steer_max=float(self.steer_max_rad), k_speed=float(self.k_speed_1ps),
            v_max=float(self.ego_v_max_mps), v_min=float(self.min_speed_mps),
            box_scale=float(self.box_scale), lane_margin=float(self.lane_margin_m),
            reactive=self.neighbour_mode == NeighbourMode.REACTIVE,
            v0_from_log=self.idm_v0 == IdmV0.LOG,
            lateral_from_log=self.overridden_lateral == OverriddenLateral.LOG,
            idm_a_max=float(p.a_max), idm_b=float(p.b), idm_tau=float(p.tau),
            idm_s0=float(p.s0), idm_delta=float(p.delta), idm_a_clip=float(p.a_clip),
            idm_floor=bool(p.floor_dynamic_term),
            lookahead_min=float(self.lateral_lookahead_min_m))

    @classmethod
    def driving(cls, **kw) -> EnvironmentConfig:
        """Our clean mode with the low-speed lateral fix (a 5 m minimum look-ahead): what a
        driving planner's controller executes in closed loop."""
        return cls(**{"lateral_lookahead_min_m": 5.0, **kw})

    @classmethod
    def paper(cls, **kw) -> EnvironmentConfig:
        """Closest to the published numbers (they came from the reference code): 49 steps
        (4.9 s, method §7.1), heading 0 at the start (method §2.5), IDM tau 0.5 s as in the
        code (the paper's text says 1 s, method §8.3) and v0 = speed at override."""
        base = dict(n_steps=49, initial_heading=InitialHeading.ZERO,
                    idm=replace(ENV_IDM, tau=0.5), idm_v0=IdmV0.AT_OVERRIDE)
        base.update(kw)
        return cls(**base)


@dataclass
class Rollout:
    """The executed trajectories of M candidates with N neighbours over S steps (S+1 samples).

    Ego arrays (M, S+1); neighbour arrays (M, N, S+1), NaN where a neighbour is not present,
    or None when the rollout did not record them (``rollout(..., neighbours=False)``).
    After ``stop_step`` every array holds its stop-step value (accelerations 0).
    """

    t: np.ndarray                 # (S+1,) s
    x: np.ndarray                 # ego x [m]
    y: np.ndarray                 # ego y [m]
    vx: np.ndarray                # ego speed along its heading [m/s]
    heading: np.ndarray           # ego heading [rad], from +x towards +y (left)
    ax_long: np.ndarray           # ego commanded acceleration during step k-1 -> k [m/s^2]; [:, 0] = 0
    steer: np.ndarray             # ego steering angle during step k-1 -> k [rad]
    neighbour_x: np.ndarray | None       # (M, N, S+1) m
    neighbour_y: np.ndarray | None
    neighbour_v: np.ndarray | None       # m/s (logged vx while replaying)
    neighbour_heading: np.ndarray | None  # rad
    neighbour_present: np.ndarray | None  # (M, N, S+1) bool: logged present or overridden
    overridden: np.ndarray | None        # (M, N, S+1) bool (latched)
    # (M, N, S+1) IDM accel of overridden vehicles during k-1 -> k [m/s^2]
    neighbour_accel: np.ndarray | None
    collided: np.ndarray          # (M,) bool: box overlap with a neighbour
    offroad: np.ndarray           # (M,) bool
    stop_step: np.ndarray         # (M,) int: first event step, or S
    collision_with: np.ndarray    # (M,) int: neighbour index hit first, -1 none
    ego_length: float
    ego_width: float
    neighbour_length: np.ndarray  # (N,)
    neighbour_width: np.ndarray
    # (6, M, N) state at the last executed step that a next rollout starts from: IDM accel,
    # v0 at override, band at override (centre, half-width), band (centre, half-width)
    carry: np.ndarray | None = None
    # (M, S+1, 8) per-step values of the features (core.features), computed by the compiled
    # rollout while it runs (0 outside the executed steps 1..stop_step); dt_s: their time step
    step_features: np.ndarray | None = None
    # (M, 8) the trajectory features: step_features summed over the steps, in the kernel
    features: np.ndarray | None = None
    dt_s: float | None = None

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
        if self.overridden is None:
            raise ValueError("this Rollout did not record its neighbours "
                             "(rollout(..., neighbours=False))")
        any_ = self.overridden.any(-1)
        return np.where(any_, self.overridden.argmax(-1), -1)


# ---- the compiled rollout ---------------------------------------------------------------------
def _n_steps(scene: Scene, candidates: Candidates, config: EnvironmentConfig) -> int:
    s = min(candidates.steps, scene.steps)
    return s if config.n_steps is None else min(int(config.n_steps), s)


def _initial_ego(scene: Scene, config: EnvironmentConfig) -> tuple[float, float, float, float]:
    """(x, y, heading, speed) at step 0 from the logged state."""
    vx0, vy0 = float(scene.ego_vx[0]), float(scene.ego_vy[0])
    if config.initial_heading == InitialHeading.ZERO:
        return float(scene.ego_x[0]), float(scene.ego_y[0]), 0.0, vx0
    return float(scene.ego_x[0]), float(scene.ego_y[0]), math.atan2(vy0, vx0), math.hypot(vx0, vy0)


@functools.lru_cache(maxsize=8)
def _dt_powers(dt_s: float) -> np.ndarray:
    """[1, dt, dt^2, dt^3] of the features' finite differences (once per time step)."""
    return np.array([1.0, dt_s ** 1, dt_s ** 2, dt_s ** 3])


@dataclass(frozen=True)
class WorldStart:
    """A rollout's step 0 taken from a running world instead of the log (the closed loop's
    carry-over): the ego pose and speed, and the neighbours overridden so far with their
    simulated state. Arrays are (N,) in the scene's neighbour order; only entries with
    ``overridden`` True are read. ``accel`` is the IDM acceleration computed at this state
    (applied during the first step), ``v0_mps`` the speed at override, ``hold_*`` the lane band
    held since the override and ``band_*`` the current one (centre [m], half-width incl. the
    margin [m]; equal unless ``overridden_lateral='log'``)."""

    ego_x_m: float
    ego_y_m: float
    ego_heading_rad: float
    ego_speed_mps: float
    overridden: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    v_mps: np.ndarray
    heading_rad: np.ndarray
    accel_mps2: np.ndarray
    v0_mps: np.ndarray
    hold_centre_m: np.ndarray
    hold_half_width_m: np.ndarray
    band_centre_m: np.ndarray
    band_half_width_m: np.ndarray


_NEIGHBOUR_FIELDS = ("x", "y", "vx", "vy")   # the kernel's BAD_X.. BAD_VY, in order


def _start_arrays(start: WorldStart | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(overridden (N,), state (10, N) in START_ROWS order) of a closed loop's world;
    nobody overridden for the open loop."""
    if start is None:
        return np.zeros(n, np.bool_), np.zeros((len(START_ROWS), n))
    o = np.ascontiguousarray(start.overridden, np.bool_)
    if o.shape != (n,):
        raise ValueError(f"WorldStart has {o.shape} overridden flags for {n} neighbours")
    if not o.any():            # the kernel reads the state of overridden vehicles only
        return o, np.zeros((len(START_ROWS), n))
    return o, np.ascontiguousarray(np.stack([
        start.x_m, start.y_m, start.v_mps, start.heading_rad, start.accel_mps2, start.v0_mps,
        start.hold_centre_m, start.hold_half_width_m, start.band_centre_m,
        start.band_half_width_m]).reshape(len(START_ROWS), n), dtype=np.float64)


def rollout(scene: Scene, candidates: Candidates, road: Road,
            config: EnvironmentConfig | None = None, start: WorldStart | None = None, *,
            neighbours: bool = True) -> Rollout:
    """Roll out every candidate of the scene in the environment model (one compiled call).

    ``neighbours`` False: the neighbours' per-candidate states (M x N x S+1, most of the
    rollout's memory traffic) are not recorded and their Rollout fields are None; the ego,
    events, carry and features are the same bits. Scoring candidates (planner, training
    buffers) needs none of them.

    ``start`` (closed loop): begin from a running world's ego and overridden neighbours instead
    of the scene's step 0; None (open loop) is the log's step 0, bit-identical to before.
    Refuses non-finite inputs (present neighbour values, candidates, the initial ego, a
    carried-over vehicle) with a ValueError naming them."""
    cfg = config or EnvironmentConfig()
    job = RolloutJob.of(scene, candidates, road, cfg, start, neighbours)
    job.check(kernels.rollout_all(*job.inputs, job.record, *job.outputs))
    return job.result()


@dataclass(frozen=True)
class RolloutJob:
    """One compiled rollout's arguments (``kernels.rollout_all``'s inputs and outputs, in its
    order), made once for ``rollout`` and for a kernel that runs it with more stages after it
    (``core.planner_kernels``); ``result`` wraps the outputs in a Rollout."""

    scene: Scene
    dt_s: float
    steps: int
    ego_length: float
    ego_width: float
    record: bool
    inputs: tuple
    outputs: tuple

    @classmethod
    def of(cls, scene: Scene, candidates: Candidates, road: Road, cfg: EnvironmentConfig,
           start: WorldStart | None, neighbours: bool,
           pose: tuple[float, float, float, float] | None = None) -> RolloutJob:
        """``pose``: with ``start`` None, the ego's (x, y, heading, speed) at step 0 instead of
        the log's (a world start that overrides nobody, without its arrays)."""
        S = _n_steps(scene, candidates, cfg)
        M, N = len(candidates), scene.n_neighbours
        L_e, W_e = float(scene.ego_length), float(scene.ego_width)
        if start is not None:
            pose = (float(start.ego_x_m), float(start.ego_y_m), float(start.ego_heading_rad),
                    float(start.ego_speed_mps))
        elif pose is None:
            pose = _initial_ego(scene, cfg)
        else:
            pose = tuple(float(v) for v in pose)
        ego0 = pose + (L_e, W_e, float(cfg.wheelbase_factor) * L_e)
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731 - no copy if so
        nb_size = np.empty((3, N))               # lengths, widths, reach (filled by the kernel)
        nb_size[0], nb_size[1] = scene.neighbour_length, scene.neighbour_width
        kept = (M, S + 1) if neighbours else (0, 0)
        outputs = (np.empty((kernel_layout.EGO_ROWS, M, S + 1)),
                   np.empty((5, *kept, N)),       # time-major; Rollout holds (M, N, S+1) views
                   np.empty((2, *kept, N), dtype=np.bool_),
                   np.empty((M, S + 1, kernel_layout.N_FEATURES)),
                   np.empty((M, kernel_layout.N_FEATURES)), np.empty((4, M), dtype=np.int64),
                   np.empty((len(kernel_layout.CARRY_ROWS), M, N)))
        inputs = (cfg.kernel_params, ego0, f64(candidates.x), f64(candidates.y),
                  np.ascontiguousarray(scene.neighbour_present, dtype=np.bool_),
                  f64(scene.neighbour_x), f64(scene.neighbour_y), f64(scene.neighbour_vx),
                  f64(scene.neighbour_vy), nb_size, road.lane_table, road.kernel_shape,
                  *_start_arrays(start, N), _dt_powers(cfg.dt_s))
        return cls(scene, float(cfg.dt_s), S, L_e, W_e, bool(neighbours), inputs, outputs)

    def check(self, status: int) -> None:
        """The kernel's status as the ValueError ``rollout`` documents (OK: nothing)."""
        if status == kernel_layout.OK:
            return
        if status == kernel_layout.BAD_START:
            raise ValueError("WorldStart: non-finite state of an overridden neighbour")
        if status == kernel_layout.BAD_EGO:
            raise ValueError(f"scene {self.scene.scene_id}: non-finite candidate or initial "
                             f"ego state")
        raise ValueError(f"scene {self.scene.scene_id}: non-finite "
                         f"neighbour_{_NEIGHBOUR_FIELDS[status - BAD_X]} where present")

    def result(self) -> Rollout:
        """The Rollout of the outputs (after the kernel ran with status OK)."""
        E, NF, NB, F, FS, ev, carry = self.outputs
        nb_size = self.inputs[9]
        NF, NB = (np.swapaxes(NF, 2, 3), np.swapaxes(NB, 2, 3)) if self.record else \
            ((None,) * 5, (None,) * 2)
        return Rollout(
            t=np.arange(self.steps + 1) * self.dt_s, x=E[0], y=E[1], vx=E[2], heading=E[3],
            ax_long=E[4], steer=E[5], neighbour_x=NF[0], neighbour_y=NF[1], neighbour_v=NF[2],
            neighbour_heading=NF[3], neighbour_accel=NF[4], neighbour_present=NB[0],
            overridden=NB[1], collided=ev[1].astype(bool), offroad=ev[2].astype(bool),
            stop_step=ev[0], collision_with=ev[3], ego_length=self.ego_length,
            ego_width=self.ego_width, neighbour_length=nb_size[0].copy(),
            neighbour_width=nb_size[1].copy(), carry=carry, step_features=F, features=FS,
            dt_s=self.dt_s)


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
