"""The closed loop's results: one simulated pass on the DT grid (``ClosedLoopRun``), the
world over one executed period (``PeriodSteps``, what the live loop publishes), the per-step
recorder that fills a run, and the run as the metrics registry reads it (``trace_of``)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .closed_loop_fault import Contact
from .closed_loop_metrics import ClosedLoopTrace, extra_braking, leader_gap
from .environment import Rollout
from .road import Road
from .types import Scene


@dataclass(frozen=True)
class NeighbourFrames:
    """Every simulated step's neighbours (``record_neighbours``): per step k, ids and states."""

    ids: tuple[np.ndarray, ...]
    x_m: tuple[np.ndarray, ...]
    y_m: tuple[np.ndarray, ...]
    v_mps: tuple[np.ndarray, ...]
    overridden: tuple[np.ndarray, ...]
    length_m: tuple[np.ndarray, ...]
    width_m: tuple[np.ndarray, ...]


@dataclass(frozen=True)
class ClosedLoopRun:
    """One simulated pass on the DT grid: T+1 samples from the start frame (step 0 = start).

    The ego's simulated centre, speed along its heading, heading, commanded acceleration and
    steering; the human's log over the same frames (``pass_human_*``: over the whole logged
    pass, also after an event that ended the run); per step the bumper gap and closing speed to
    the leader in the ego's lane and the neighbours' extra braking; events, every attributed
    contact and the re-plans. ``collision_*`` describe the contact that ended the run (the
    ego's fault), -1 / NaN if none did."""

    driver: str
    location: str
    ego_id: int
    frame0: int
    dt_s: float
    x_m: np.ndarray
    y_m: np.ndarray
    speed_mps: np.ndarray
    heading_rad: np.ndarray
    accel_mps2: np.ndarray
    steer_rad: np.ndarray
    human_x_m: np.ndarray
    human_y_m: np.ndarray
    human_vx_mps: np.ndarray
    gap_front_m: np.ndarray
    closing_speed_mps: np.ndarray
    neighbour_brake_mps2: np.ndarray
    collision_step: int
    offroad_step: int
    collision_with: int                 # vehicle id, -1 none
    collision_dx_m: float               # partner centre x - ego centre x at the hit (NaN none)
    chosen: np.ndarray                  # (n_periods,) candidate index per re-plan (-1: none)
    overridden_ids: tuple[int, ...]     # every neighbour overridden during the run
    retired: int
    ego_length_m: float
    ego_width_m: float
    neighbours: NeighbourFrames | None = None
    contacts: tuple[Contact, ...] = ()
    pass_human_x_m: np.ndarray | None = None
    pass_human_y_m: np.ndarray | None = None
    pass_human_vx_mps: np.ndarray | None = None
    fallbacks: int = 0                  # re-plans the emergency fallback drove

    @property
    def steps(self) -> int:
        return int(self.x_m.shape[0]) - 1

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(self.steps + 1) * self.dt_s

    @property
    def sim_vx_mps(self) -> np.ndarray:
        return self.speed_mps * np.cos(self.heading_rad)




@dataclass(frozen=True)
class PeriodSteps:
    """The simulated world over one executed period, per new step (what the live loop
    publishes frame by frame): the ego, and the scene's neighbours (NaN where absent)."""

    frames: np.ndarray                  # (n,) source frames
    ego_x_m: np.ndarray                 # (n,)
    ego_y_m: np.ndarray
    ego_vx_mps: np.ndarray
    ego_vy_mps: np.ndarray
    ego_ax_mps2: np.ndarray             # finite difference of the velocity
    ego_ay_mps2: np.ndarray
    neighbour_ids: np.ndarray           # (N,)
    neighbour_x_m: np.ndarray           # (N, n)
    neighbour_y_m: np.ndarray
    neighbour_vx_mps: np.ndarray
    neighbour_vy_mps: np.ndarray
    neighbour_accel_mps2: np.ndarray    # (N, n) IDM acceleration of overridden ones (0 else)
    overridden: np.ndarray              # (N, n) bool
    neighbour_length_m: np.ndarray      # (N,)
    neighbour_width_m: np.ndarray


class Recorder:
    """The run's per-step arrays, filled period by period, and the neighbours' positions of
    the recent periods (what the at-fault rule looks back on)."""

    def __init__(self, n: int, record_neighbours: bool) -> None:
        self.recent: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.ego = np.full((6, n), np.nan)        # x, y, speed, heading, accel, steer
        self.gap, self.closing = np.full(n, np.inf), np.full(n, np.nan)
        self.brake = np.zeros(n)
        self.nb: dict[str, list] | None = \
            {f: [] for f in NeighbourFrames.__dataclass_fields__} if record_neighbours else None

    def period(self, k0: int, ro: Rollout, scene: Scene, road: Road, upto: int) -> None:
        """Steps 0..upto of a period's rollout at global steps k0..k0+upto (step 0 only at the
        run's start: later it repeats the previous period's last step)."""
        a = 0 if k0 == 0 else 1
        sl, g = slice(a, upto + 1), slice(k0 + a, k0 + upto + 1)
        for f, arr in enumerate((ro.x, ro.y, ro.vx, ro.heading, ro.ax_long, ro.steer)):
            self.ego[f, g] = arr[0, sl]
        vx = ro.vx[0] * np.cos(ro.heading[0])
        gap, closing = leader_gap(ro.x[0], ro.y[0], vx, ro.ego_length, road,
                                  ro.neighbour_x[0], ro.neighbour_y[0], ro.neighbour_v[0],
                                  ro.neighbour_present[0], ro.neighbour_length)
        self.gap[g], self.closing[g] = gap[sl], closing[sl]
        before = np.zeros_like(ro.overridden[0])
        before[:, 1:] = ro.overridden[0][:, :-1]
        brake = extra_braking(before, ro.neighbour_accel[0], scene.neighbour_vx[:, :ro.steps + 1],
                              scene.neighbour_present[:, :ro.steps + 1], scene.dt_s)
        self.brake[g] = brake[sl]
        if self.nb is not None:
            for k in range(a, upto + 1):
                p = ro.neighbour_present[0, :, k]
                for f, arr in (("x_m", ro.neighbour_x), ("y_m", ro.neighbour_y),
                               ("v_mps", ro.neighbour_v), ("overridden", ro.overridden)):
                    self.nb[f].append(arr[0, p, k].copy())
                self.nb["ids"].append(scene.neighbour_ids[p].copy())
                self.nb["length_m"].append(scene.neighbour_length[p].copy())
                self.nb["width_m"].append(scene.neighbour_width[p].copy())

    def remember(self, k0: int, ids: np.ndarray, ro: Rollout, upto: int, back_steps: int
                 ) -> None:
        """The neighbours' positions over steps k0..k0+upto of a period; periods that end
        more than ``back_steps`` before this one's end are dropped."""
        self.recent.append((k0, k0 + upto, ids, ro.neighbour_x[0], ro.neighbour_y[0]))
        while self.recent[0][1] < k0 + upto - back_steps:
            del self.recent[0]

    def neighbour_at(self, vehicle_id: int, step: int) -> tuple[float, float]:
        """(x, y) [m] of a neighbour at a global step of a remembered period; NaN where it was
        not in the world then or the step is older than what is remembered."""
        for k0, k1, ids, x, y in reversed(self.recent):
            if k0 <= step <= k1:
                j = np.flatnonzero(ids == vehicle_id)
                if j.size and np.isfinite(x[j[0], step - k0]):
                    return float(x[j[0], step - k0]), float(y[j[0], step - k0])
                break
        return float("nan"), float("nan")


def road_lane_ids(road: Road, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Lane id of each position (0 off the lanes)."""
    if not road.lanes:
        return np.zeros(np.shape(x), int)
    idx = np.asarray(road.lane_index(np.asarray(x), np.asarray(y)))
    return np.where(idx >= 0, road.lane_ids[np.clip(idx, 0, None)], 0).astype(int)


def trace_of(run: ClosedLoopRun, road: Road) -> ClosedLoopTrace:
    """The run as the metrics registry reads it. Both accelerations are the finite difference
    of the speed along x (one definition for the model and the human); lanes from the road;
    the human over the whole logged pass beside it (the run may have ended before)."""
    sim_vx = run.sim_vx_mps
    grad = lambda v: np.gradient(v, run.dt_s) if v.size > 1 else np.zeros_like(v)  # noqa: E731
    return ClosedLoopTrace(
        sim_x=run.x_m, sim_y=run.y_m, sim_vx=sim_vx, sim_ax=grad(sim_vx),
        sim_lane=road_lane_ids(road, run.x_m, run.y_m), human_x=run.human_x_m,
        human_y=run.human_y_m, human_vx=run.human_vx_mps, human_ax=grad(run.human_vx_mps),
        human_lane=road_lane_ids(road, run.human_x_m, run.human_y_m),
        collision_step=run.collision_step, offroad_step=run.offroad_step,
        gap_front_m=run.gap_front_m, closing_speed_mps=run.closing_speed_mps,
        neighbour_brake_mps2=run.neighbour_brake_mps2, dt_s=run.dt_s,
        sim_heading=run.heading_rad, sim_speed=run.speed_mps, pass_human_x=run.pass_human_x_m,
        pass_human_y=run.pass_human_y_m, contacts=run.contacts, ego_length_m=run.ego_length_m,
        ego_width_m=run.ego_width_m, road=road, fallbacks=run.fallbacks)
