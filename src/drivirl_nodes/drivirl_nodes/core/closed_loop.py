"""Closed loop: a driver model drives the ego for a whole pass while the neighbours react.

Open-loop human likeness asks whether the human's 5 s trajectory is among the top candidates.
Here the model drives: every planning period (1 s) the driver sees the *simulated* ego state
and the world now (never the human's future: the ego arrays of the planning scene hold the
simulated state at index 0 and NaN after it), produces a reference trajectory for the horizon,
and the environment model's tracking controller and kinematic bicycle execute it for one period
(``environment.rollout`` with M = 1, the same compiled kernel the planner scores candidates
with). Neighbours replay their log until the IDM override chain latches them; the world carries
over between periods (``environment.WorldStart``): a neighbour overridden in one period stays
overridden, from its simulated state, in the next.

The loop is a stepper, :class:`ClosedLoopSim` (``view()`` -> a driver's reference ->
``advance(ref)`` until ``done``, then ``result()``); :func:`simulate` is that loop in one
process. The ROS replay node runs the same stepper live, with the planner node on the other
side of DDS: it sends each period's :class:`PeriodStart` and the log rows the scene reads, the
planner rebuilds the view with :func:`planning_view` (the function the stepper calls) and
answers with its driver's reference, so online and offline runs are the same to the bit.

Drivers (one protocol, ``reference(view, rng) -> Reference``):

Drivers are in ``core/closed_loop_drivers.py``:

* :class:`RewardDriver` - the paper's planner: sample candidates, roll them out, features,
  rewards, Boltzmann probabilities; the most probable, or a seeded draw, becomes the reference;
* :class:`IdmMobilDriver` - IDM+MOBIL from the ego's simulated state among the neighbours as
  predicted from what is observed now (``core.prediction``, never their logged future),
  v0 = the ego's logged speed at the start of the run;
* :class:`ConstantVelocityDriver` - x0 + vx0 t, y0.

A run ends at the ego's last logged frame (so the human is there to compare with), after
``max_duration_s``, at the first collision the ego caused, or when it leaves the road (the
trace is cut there; the event metrics record it). Every collision is attributed
(``core.closed_loop_fault``); after one that is not the ego's fault (a log-replayed vehicle
entering the section inside the gap, cutting in, hitting the ego from behind) the partner
leaves the world and the run goes on, re-planning from the contact step. Overridden vehicles
farther than ``retire_behind_m`` behind the ego stop being simulated (counted in
``ClosedLoopRun.retired``). Results and the recorder are in ``core.closed_loop_results``. SI
units, road frame (REP-103).
"""
from __future__ import annotations

import enum
import math
import zlib
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from .body_heading import with_body_heading
from .closed_loop_fault import Contact, ContactState, FaultConfig, attribute
from .closed_loop_results import (  # noqa: F401 - re-exported: the loop's results live there
    ClosedLoopRun,
    NeighbourFrames,
    PeriodSteps,
    Recorder,
    road_lane_ids,
    trace_of,
)
from .environment import EnvironmentConfig, Rollout, WorldStart, rollout
from .traits import POPULATION_HEADWAY_S, run_traits
from .errors import DataError
from .prediction import observed_accel, observed_range_m
from .road import Road
from .sampler import Candidates, SamplingConfig
from .types import Scene, TrackSet


class Selection(str, enum.Enum):
    """Which candidate a reward driver executes: the most probable, or a seeded draw."""

    MOST_PROBABLE = "most_probable"
    SAMPLED = "sampled"


@dataclass(frozen=True)
class ClosedLoopConfig:
    """One closed-loop run's settings (SI). Enums accept their string values (converted once)."""

    period_s: float = 1.0               # re-planning period
    max_duration_s: float = 70.0        # longest simulated pass
    selection: Selection = Selection.MOST_PROBABLE
    temperature: float = 1.0
    seed: int = 0
    neighbour_range_m: float = 50.0     # neighbours of a planning scene (x distance)
    retire_behind_m: float = 150.0      # overridden vehicles this far behind stop
    record_neighbours: bool = False     # keep every step's neighbours (figures, tests)
    fault: FaultConfig = field(default_factory=FaultConfig)   # the at-fault rule's numbers
    sampling: SamplingConfig = field(default_factory=SamplingConfig.driving)
    # the clean environment with the low-speed lateral fix (the executing controller drives)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig.driving)

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "selection", Selection(self.selection))
        except ValueError:
            raise ValueError(f"selection must be one of {[s.value for s in Selection]}, "
                             f"not {self.selection!r}") from None
        if not (self.period_s > 0 and self.max_duration_s > 0 and self.temperature > 0):
            raise ValueError("period_s, max_duration_s and temperature must be > 0")

    @property
    def period_steps(self) -> int:
        return max(1, round(self.period_s / self.environment.dt_s))


@dataclass(frozen=True)
class PlanningView:
    """What a driver sees at a re-plan: the scene (simulated ego at index 0 only, neighbours'
    log window), the running world's overridden neighbours, the road and the settings."""

    scene: Scene
    start: WorldStart
    road: Road
    config: ClosedLoopConfig
    v_start_mps: float                 # the ego's speed when the run began
    desired_speed_mps: float = math.nan   # the driver's desired speed, fixed at the run's start
    headway_s: float = POPULATION_HEADWAY_S   # its preferred time headway [s]


@dataclass(frozen=True)
class Reference:
    """A driver's reference trajectory for the horizon (S+1,) [m]; ``chosen``: the candidate
    index of a reward driver (-1 otherwise), ``probability`` its probability (NaN)."""

    x_m: np.ndarray
    y_m: np.ndarray
    chosen: int = -1
    probability: float = float("nan")

    @property
    def fallback(self) -> bool:
        """A reward driver's emergency fallback (``planner.Plan``: a candidate index with no
        probability); also what a remote planner's answer says, without a field of its own."""
        return self.chosen >= 0 and math.isnan(self.probability)


class Driver(Protocol):
    name: str

    def reference(self, view: PlanningView, rng: np.random.Generator) -> Reference: ...


# ---- the world -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Overridden:
    """A neighbour overridden so far: its simulated state (see WorldStart) and its size [m]."""

    x: float
    y: float
    v: float
    heading: float
    accel: float
    v0: float
    hold_centre: float
    hold_half_width: float
    band_centre: float
    band_half_width: float
    length: float
    width: float


OVERRIDDEN_FIELDS = tuple(Overridden.__dataclass_fields__)
_STATE = OVERRIDDEN_FIELDS[:10]
_START = ("x_m", "y_m", "v_mps", "heading_rad", "accel_mps2", "v0_mps", "hold_centre_m",
          "hold_half_width_m", "band_centre_m", "band_half_width_m")
EgoState = tuple[float, float, float, float, float, float]   # x, y, heading, speed, ax, ay
# below this logged speed a heading from the velocity is noise (a standing NGSIM vehicle's
# velocity of ~1e-3 m/s pointed 90 deg across the road, its box turned across the lane ahead):
# such a vehicle is taken as standing along the road (+x), its speed kept
STANDING_HEADING_MPS = 0.5


@dataclass(frozen=True)
class PeriodStart:
    """What a re-plan starts from besides the road and the neighbours' log: the simulated ego,
    the neighbours overridden so far. All a remote planner needs with the log window (the ROS
    closed loop sends it as ``drivirl_msgs/WorldStart``)."""

    period: int                         # re-plan index (0 = the run's start)
    frame: int                          # source frame of the period's first step
    location: str
    ego_id: int
    ego: EgoState                       # m, m, rad, m/s, m/s^2, m/s^2
    ego_length_m: float
    ego_width_m: float
    v_start_mps: float                  # the ego's speed when the run began
    overridden: dict[int, Overridden]
    # the driver's parameters, fixed when the run began from what was known then
    # (``core.traits.run_traits``): desired speed [m/s] (NaN: unknown), preferred THW [s]
    desired_speed_mps: float = math.nan
    headway_s: float = POPULATION_HEADWAY_S


class PassWorld:
    """The log of one source indexed by frame, and one ego's logged pass in it."""

    def __init__(self, tracks: TrackSet, road: Road, ego_id: int) -> None:
        self.tracks, self.road, self.ego_id = tracks, road, int(ego_id)
        self.order = np.argsort(tracks.frame, kind="stable")
        self.frames = tracks.frame[self.order]
        rows = tracks.rows_of(self.ego_id)
        if rows.size < 2:
            raise DataError(f"ego vehicle {ego_id} has {rows.size} rows in {tracks.location!r}; "
                            "a closed-loop pass needs at least 2", path=tracks.source or None)
        self.ego_rows = rows
        self.ego_frames = tracks.frame[rows]
        self.ego_length = float(np.median(tracks.length[rows]))
        self.ego_width = float(np.median(tracks.width[rows]))

    def pass_end(self, frame0: int) -> int:
        """Last frame of the contiguous run of the ego's log that holds frame0."""
        i = int(np.searchsorted(self.ego_frames, frame0))
        if i >= self.ego_frames.size or self.ego_frames[i] != frame0:
            raise DataError(f"ego vehicle {self.ego_id} is not logged at frame {frame0}",
                            path=self.tracks.source or None)
        gaps = np.flatnonzero(np.diff(self.ego_frames[i:]) != 1)
        return int(self.ego_frames[i + gaps[0]]) if gaps.size else int(self.ego_frames[-1])

    def human(self, frame0: int, frame1: int) -> dict[str, np.ndarray]:
        """The ego's logged x, y, vx, vy, ax, ay over frames frame0..frame1."""
        i = int(np.searchsorted(self.ego_frames, frame0))
        r = self.ego_rows[i:i + frame1 - frame0 + 1]
        t = self.tracks
        return {"x": t.x[r], "y": t.y[r], "vx": t.vx[r], "vy": t.vy[r], "ax": t.ax[r],
                "ay": t.ay[r]}

    def frame_rows(self, f0: int, f1: int) -> np.ndarray:
        """Rows of every vehicle logged in frames f0..f1, in frame order."""
        lo = np.searchsorted(self.frames, f0, side="left")
        hi = np.searchsorted(self.frames, f1, side="right")
        return self.order[lo:hi]

    def window_rows(self, f0: int, f1: int) -> np.ndarray:
        """Rows of the neighbours (not the ego) logged in frames f0..f1, in frame order."""
        lo = np.searchsorted(self.frames, f0, side="left")
        hi = np.searchsorted(self.frames, f1, side="right")
        r = self.order[lo:hi]
        return r[self.tracks.vehicle_id[r] != self.ego_id]


# ---- one period: the causal planning scene, the executor ---------------------------------------
def planning_scene(log: TrackSet, rows: np.ndarray, start: PeriodStart, config: ClosedLoopConfig
                   ) -> tuple[Scene, WorldStart]:
    """The scene at ``start.frame``: the simulated ego at index 0 (NaN after: nothing of the
    human's future), the neighbours' log over the horizon (``log`` rows ``rows``, in frame order:
    vehicles within ``neighbour_range_m`` of the ego's constant-velocity path, plus every
    overridden one) and the world's overridden state. The offline loop and the ROS planner call
    this with the same rows, so they plan on the same scene."""
    S, t, dt, frame = config.sampling.steps, log, log.dt_s, int(start.frame)
    ex, ey, eh, ev, eax, eay = start.ego
    overridden = start.overridden
    rows = rows[(t.vehicle_id[rows] != start.ego_id) & (t.frame[rows] >= frame)
                & (t.frame[rows] <= frame + S)]
    k = t.frame[rows] - frame
    near = np.abs(t.x[rows] - (ex + ev * math.cos(eh) * k * dt)) <= config.neighbour_range_m
    # every vehicle observed now within reach is in the scene whatever its logged future does,
    # so what an honest planner predicts from (``prediction.observed_now``, the road's flow)
    # never depends on which vehicles the log brings near later
    now = (k == 0) & (np.abs(t.x[rows] - ex) <= observed_range_m(ev, S * dt))
    ids = np.union1d(np.unique(t.vehicle_id[rows[near | now]]),
                     np.fromiter(overridden, np.int64, len(overridden)))
    rows = rows[np.isin(t.vehicle_id[rows], ids)]
    k = t.frame[rows] - frame
    slot = np.searchsorted(ids, t.vehicle_id[rows])
    shape = (ids.size, S + 1)

    def grid(values: np.ndarray, fill, dtype=float) -> np.ndarray:
        out = np.full(shape, fill, dtype=dtype)
        out[slot, k] = values[rows]
        return out

    present = np.zeros(shape, bool)
    present[slot, k] = True
    length, width = np.full(ids.size, np.nan), np.full(ids.size, np.nan)
    length[slot], width[slot] = t.length[rows], t.width[rows]
    cols = {n: np.zeros(ids.size) for n in _START}
    flag = np.zeros(ids.size, bool)
    for i, vid in enumerate(ids):
        o = overridden.get(int(vid))
        if o is not None:
            flag[i] = True
            length[i], width[i] = o.length, o.width
            for name, attr in zip(_START, _STATE):
                cols[name][i] = getattr(o, attr)
    nvx, nvy = grid(t.vx, np.nan), grid(t.vy, np.nan)
    speed = np.hypot(nvx, nvy)
    standing = present & (speed < STANDING_HEADING_MPS)
    nvx[standing], nvy[standing] = speed[standing], 0.0
    ego_arr = lambda v0: np.concatenate([[v0], np.full(S, np.nan)])
    scene = Scene(
        scene_id=f"{start.location}:{start.ego_id}:{frame}:closed-loop", location=start.location,
        ego_id=int(start.ego_id), frame0=frame, t0_s=t.t0_s + frame * dt,
        ego_length=start.ego_length_m, ego_width=start.ego_width_m, ego_x=ego_arr(ex),
        ego_y=ego_arr(ey), ego_vx=ego_arr(ev * math.cos(eh)), ego_vy=ego_arr(ev * math.sin(eh)),
        ego_ax=ego_arr(eax), ego_ay=ego_arr(eay), ego_lane=np.zeros(S + 1, int),
        neighbour_ids=ids.astype(np.int64), neighbour_x=grid(t.x, np.nan),
        neighbour_y=grid(t.y, np.nan), neighbour_vx=nvx, neighbour_vy=nvy,
        neighbour_present=present,
        neighbour_lane=grid(t.lane, 0, int), neighbour_length=length, neighbour_width=width,
        dt_s=dt, neighbour_ax0=observed_accel(t.ax[rows], k, slot, ids.size, flag,
                                              cols["accel_mps2"]))
    return scene, WorldStart(ex, ey, eh, ev, flag, **cols)


def planning_view(log: TrackSet, rows: np.ndarray, start: PeriodStart, road: Road,
                  config: ClosedLoopConfig) -> PlanningView:
    """The driver's view of a period (``planning_scene``)."""
    scene, world = planning_scene(log, rows, start, config)
    return PlanningView(scene, world, road, config, start.v_start_mps, start.desired_speed_mps,
                        start.headway_s)


def planner_digest(config: ClosedLoopConfig, log_window: bool = False) -> str:
    """A fingerprint of the settings a remote planner must share with the loop (sampling,
    environment, temperature, selection, seed, neighbour range, and whether the neighbours'
    logged window is sent: only a driver that reads it gets it): a mismatch is refused."""
    parts = (config.sampling, config.environment, config.temperature, config.selection.value,
             config.seed, config.neighbour_range_m) + (("log-window",) if log_window else ())
    with np.printoptions(precision=17, threshold=10**6):
        return f"{zlib.crc32(repr(parts).encode()):08x}"


def reference_candidates(ref: Reference, dt_s: float) -> Candidates:
    """A driver's reference as the one candidate the tracking controller executes."""
    x, y = np.asarray(ref.x_m, float)[None, :], np.asarray(ref.y_m, float)[None, :]
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("a driver produced a non-finite reference trajectory")
    vx, vy = np.gradient(x, dt_s, axis=1), np.gradient(y, dt_s, axis=1)
    return Candidates(
        target_vx=vx[:, -1].copy(), target_y=y[:, -1].copy(), lateral=np.zeros(1, np.int8),
        t=np.arange(x.shape[1]) * dt_s, x=x, y=y, vx=vx, vy=vy,
        ax=np.gradient(vx, dt_s, axis=1), ay=np.gradient(vy, dt_s, axis=1),
        coeff_x=np.zeros((1, 5)), coeff_y=np.zeros((1, 6)))


def execute(view: PlanningView, ref: Reference, n_steps: int) -> Rollout:
    """The reference tracked for ``n_steps`` in the world (controller, bicycle, reacting
    neighbours): the environment model's rollout of one candidate, from the world's state."""
    env = replace(view.config.environment, n_steps=int(n_steps))
    return rollout(view.scene, reference_candidates(ref, view.scene.dt_s), view.road, env,
                   view.start)


# ---- the loop ------------------------------------------------------------------------------------
def run_rng(config: ClosedLoopConfig, location: str, ego_id: int, driver: str
            ) -> np.random.Generator:
    """The run's generator from the seed and stable ids (CRC32), not from the order of work."""
    return np.random.default_rng([int(config.seed), zlib.crc32(
        f"{location}:{int(ego_id)}:{driver}".encode())])



def _carry(ro: Rollout, scene: Scene, n: int, ego_x: float, retire_behind_m: float,
           gone: set[int]) -> tuple[dict[int, Overridden], int]:
    """The overridden neighbours after a period (state at step n; not those in ``gone``),
    and how many retired."""
    out, retired = {}, 0
    for i in np.flatnonzero(ro.overridden[0, :, n]):
        if int(scene.neighbour_ids[i]) in gone:
            continue
        c = ro.carry[:, 0, i]
        o = Overridden(float(ro.neighbour_x[0, i, n]), float(ro.neighbour_y[0, i, n]),
                       float(ro.neighbour_v[0, i, n]), float(ro.neighbour_heading[0, i, n]),
                       *(float(v) for v in c), float(scene.neighbour_length[i]),
                       float(scene.neighbour_width[i]))
        if o.x < ego_x - retire_behind_m:
            retired += 1
            continue
        out[int(scene.neighbour_ids[i])] = o
    return out, retired


def _next_ego(ro: Rollout, n: int, dt_s: float) -> EgoState:
    """The ego state after a period; ax, ay from the last step's velocity change."""
    v, h = ro.vx[0], ro.heading[0]
    vx, vy = v * np.cos(h), v * np.sin(h)
    ax, ay = (vx[n] - vx[n - 1]) / dt_s, (vy[n] - vy[n - 1]) / dt_s
    return (float(ro.x[0, n]), float(ro.y[0, n]), float(h[n]), float(v[n]), float(ax),
            float(ay))


class ClosedLoopSim:
    """The closed loop as a stepper: ``view()`` -> a driver's reference -> ``advance(ref)``,
    until ``done``; then ``result()``. ``simulate`` is this loop; the ROS replay node runs the
    same stepper in lockstep with a planner node on the other side of DDS."""

    def __init__(self, tracks: TrackSet, road: Road, ego_id: int,
                 config: ClosedLoopConfig | None = None, frame0: int | None = None,
                 driver: str = "") -> None:
        self.cfg = cfg = config or ClosedLoopConfig()
        tracks = with_body_heading(tracks)       # boxes along their path, not their velocity
        self.tracks, self.road, self.driver = tracks, road, driver
        self.world = world = PassWorld(tracks, road, ego_id)
        self.f0 = f0 = int(world.ego_frames[0]) if frame0 is None else int(frame0)
        self.dt = tracks.dt_s
        f_end = min(world.pass_end(f0), f0 + round(cfg.max_duration_s / self.dt))
        self.T = f_end - f0
        if self.T < 1:
            raise DataError(f"ego vehicle {ego_id} has no logged frame after {f0}",
                            path=tracks.source or None)
        h = self.human = world.human(f0, f_end)
        self.ego: EgoState = (float(h["x"][0]), float(h["y"][0]),
                              math.atan2(h["vy"][0], h["vx"][0]),
                              math.hypot(h["vx"][0], h["vy"][0]), float(h["ax"][0]),
                              float(h["ay"][0]))
        self.v_start = float(math.hypot(h["vx"][0], h["vy"][0]))
        self.traits = run_traits(tracks, ego_id, f0, self.v_start, world.frame_rows)
        self.rec = Recorder(self.T + 1, cfg.record_neighbours)
        self.overridden: dict[int, Overridden] = {}
        self.ever: set[int] = set()
        self.chosen: list[int] = []
        self.fallbacks = 0                    # re-plans the emergency fallback drove
        self.retired = self.k = 0
        self.ended = False
        self.event = (-1, -1, -1, math.nan)   # collision step, off-road step, partner, its dx
        self.contacts: list[Contact] = []
        self.gone: set[int] = set()           # partners of contacts the ego did not cause
        self._view: PlanningView | None = None

    @property
    def done(self) -> bool:
        return self.ended or self.k >= self.T

    def period_start(self) -> PeriodStart:
        return PeriodStart(len(self.chosen), self.f0 + self.k, self.tracks.location,
                           self.world.ego_id, self.ego, self.world.ego_length,
                           self.world.ego_width, self.v_start, dict(self.overridden),
                           self.traits.desired_speed_mps, self.traits.headway_s)

    def window_rows(self, log_window: bool = True) -> np.ndarray:
        """The log rows (of ``tracks``) that the current period's planning scene reads;
        without ``log_window`` only the rows logged now (all an honest driver's plan depends
        on: what a remote planner is sent unless its driver reads the logged future)."""
        f = self.f0 + self.k
        rows = self.world.window_rows(f, f + (self.cfg.sampling.steps if log_window else 0))
        if self.gone:
            rows = rows[~np.isin(self.tracks.vehicle_id[rows], list(self.gone))]
        return rows

    def view(self) -> PlanningView:
        if self._view is None:
            self._view = planning_view(self.tracks, self.window_rows(), self.period_start(),
                                       self.road, self.cfg)
        return self._view

    def advance(self, ref: Reference) -> PeriodSteps:
        """Execute ``ref`` for one period (or up to the run's end, or a contact: one the ego
        did not cause ends the period there, its partner leaves the world, the run goes on)."""
        if self.done:
            raise RuntimeError("the closed-loop run has ended")
        view, k = self.view(), self.k
        scene = view.scene
        self.chosen.append(ref.chosen)
        self.fallbacks += ref.fallback
        n = min(self.cfg.period_steps, self.T - k)
        ro = execute(view, ref, n)
        stop = int(ro.stop_step[0])
        upto = min(stop, n)
        self.rec.period(k, ro, scene, self.road, upto)
        self.rec.remember(k, scene.neighbour_ids, ro, upto,
                          round(self.cfg.fault.reaction_s / self.dt) + 1)
        self.ever.update(int(scene.neighbour_ids[i])
                         for i in np.flatnonzero(ro.overridden[0, :, stop]))
        steps = self._steps(ro, scene, k, upto)
        self._view = None
        if ro.collided[0]:
            contact = self._attribute(ro, scene, k, stop)
            self.contacts.append(contact)
            if not contact.at_fault:
                self.gone.add(contact.partner)
                self._carry_on(ro, scene, k, stop)
                return steps
        if ro.terminated[0]:
            hit = int(ro.collision_with[0])
            self.event = (k + stop if ro.collided[0] else -1, k + stop if ro.offroad[0] else -1,
                          int(scene.neighbour_ids[hit]) if hit >= 0 else -1,
                          float(ro.neighbour_x[0, hit, stop] - ro.x[0, stop]) if hit >= 0
                          else math.nan)
            self.k, self.ended = k + stop, True
            return steps
        self._carry_on(ro, scene, k, n)
        return steps

    def _carry_on(self, ro: Rollout, scene: Scene, k: int, n: int) -> None:
        """The world after step n of the period that began at step k."""
        self.ego = _next_ego(ro, n, self.dt)
        self.overridden, r = _carry(ro, scene, n, self.ego[0], self.cfg.retire_behind_m,
                                    self.gone)
        self.retired += r
        self.k = k + n

    def _attribute(self, ro: Rollout, scene: Scene, k: int, stop: int) -> Contact:
        """The contact at step ``stop`` of the period that began at step k, attributed."""
        hit, c = int(ro.collision_with[0]), k + stop
        pid = int(scene.neighbour_ids[hit])
        before = max(0, c - round(self.cfg.fault.reaction_s / self.dt))
        px0, py0 = self.rec.neighbour_at(pid, before)
        first = int(self.tracks.frame[self.tracks.rows_of(pid)].min())
        state = ContactState(
            ego_x_m=float(ro.x[0, stop]), ego_y_m=float(ro.y[0, stop]),
            ego_heading_rad=float(ro.heading[0, stop]), ego_speed_mps=float(ro.vx[0, stop]),
            ego_x_before_m=float(self.rec.ego[0, before]),
            ego_y_before_m=float(self.rec.ego[1, before]),
            partner_x_m=float(ro.neighbour_x[0, hit, stop]),
            partner_y_m=float(ro.neighbour_y[0, hit, stop]), partner_x_before_m=px0,
            partner_y_before_m=py0, partner_age_s=(self.f0 + c - first) * self.dt,
            ego_length_m=self.world.ego_length, ego_width_m=self.world.ego_width)
        return Contact(c, pid, attribute(state, self.road, self.cfg.fault))

    def _steps(self, ro: Rollout, scene: Scene, k0: int, upto: int) -> PeriodSteps:
        a = 0 if k0 == 0 else 1
        j = np.arange(a, upto + 1)
        v, h = ro.vx[0], ro.heading[0]
        vx, vy = v * np.cos(h), v * np.sin(h)
        prev = np.maximum(j - 1, 0)
        ax, ay = (vx[j] - vx[prev]) / self.dt, (vy[j] - vy[prev]) / self.dt
        if a == 0:                             # the run's first frame: the logged state
            ax[0], ay[0] = self.human["ax"][0], self.human["ay"][0]
        nv, nh = ro.neighbour_v[0][:, j], ro.neighbour_heading[0][:, j]
        return PeriodSteps(
            frames=self.f0 + k0 + j, ego_x_m=ro.x[0, j], ego_y_m=ro.y[0, j], ego_vx_mps=vx[j],
            ego_vy_mps=vy[j], ego_ax_mps2=ax, ego_ay_mps2=ay,
            neighbour_ids=scene.neighbour_ids.copy(), neighbour_x_m=ro.neighbour_x[0][:, j],
            neighbour_y_m=ro.neighbour_y[0][:, j], neighbour_vx_mps=nv * np.cos(nh),
            neighbour_vy_mps=nv * np.sin(nh),
            neighbour_accel_mps2=np.nan_to_num(ro.neighbour_accel[0][:, j]),
            overridden=ro.overridden[0][:, j], neighbour_length_m=scene.neighbour_length.copy(),
            neighbour_width_m=scene.neighbour_width.copy())

    def result(self) -> ClosedLoopRun:
        """The run cut at its last simulated step."""
        n = self.k + 1
        rec, h, w = self.rec, self.human, self.world
        nb = None
        if rec.nb is not None:
            nb = NeighbourFrames(**{f: tuple(v[:n]) for f, v in rec.nb.items()})
        e = rec.ego[:, :n]
        return ClosedLoopRun(
            driver=self.driver, location=self.tracks.location, ego_id=w.ego_id,
            frame0=self.f0, dt_s=self.dt, x_m=e[0], y_m=e[1], speed_mps=e[2],
            heading_rad=e[3], accel_mps2=e[4], steer_rad=e[5], human_x_m=h["x"][:n],
            human_y_m=h["y"][:n], human_vx_mps=h["vx"][:n], gap_front_m=rec.gap[:n],
            closing_speed_mps=rec.closing[:n], neighbour_brake_mps2=rec.brake[:n],
            collision_step=self.event[0], offroad_step=self.event[1],
            collision_with=self.event[2], collision_dx_m=self.event[3],
            chosen=np.asarray(self.chosen, int), overridden_ids=tuple(sorted(self.ever)),
            retired=self.retired, ego_length_m=w.ego_length, ego_width_m=w.ego_width,
            neighbours=nb, contacts=tuple(self.contacts), pass_human_x_m=h["x"],
            pass_human_y_m=h["y"], pass_human_vx_mps=h["vx"], fallbacks=self.fallbacks)


def simulate(tracks: TrackSet, road: Road, ego_id: int, driver: Driver,
             config: ClosedLoopConfig | None = None, frame0: int | None = None) -> ClosedLoopRun:
    """Let ``driver`` drive ego ``ego_id`` from ``frame0`` (default: its first logged frame) to
    the end of its logged pass (or ``max_duration_s``, or the first event that ends a run)."""
    sim = ClosedLoopSim(tracks, road, ego_id, config, frame0, driver.name)
    rng = run_rng(sim.cfg, tracks.location, ego_id, driver.name)
    while not sim.done:
        sim.advance(driver.reference(sim.view(), rng))
    return sim.result()

