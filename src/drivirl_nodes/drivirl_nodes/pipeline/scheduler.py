"""When the online planner plans: cycle readiness, deadlines and the snapshot buffer, ROS-free.

The planner node receives /traffic, /forecast and /road in an executor thread and plans in its
main thread. Everything both threads touch lives here, behind one lock, so no buffer read races
a write: the receiving side calls :meth:`PlanningScheduler.add_snapshot`,
:meth:`~PlanningScheduler.add_forecast` and :meth:`~PlanningScheduler.set_road`; the planning side
calls :meth:`~PlanningScheduler.step` (new frames -> new cycles; cycles whose inputs are complete
-> ready), plans the ready cycles, reports each with :meth:`~PlanningScheduler.deadline_missed`
and :meth:`~PlanningScheduler.await_future`, and collects the plans whose logged future has
arrived with :meth:`~PlanningScheduler.arrived_futures` (the human likeness).

Cycles start at source frames that are multiples of the period (sim time, 0.1 s grid). In
``log_replay`` a cycle is ready once the ``steps`` frames of its scene have arrived; in
``forecast`` once the forecast stamped with its t0 has. What the node should log is returned as
typed :class:`Event` values, never printed here.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from drivirl_nodes.core.road import Road
from drivirl_nodes.core.types import Scene, TrackSet
from drivirl_nodes.io.conversions import Forecast, Snapshot, ns_from_seconds
from drivirl_nodes.pipeline import online

FORECAST_KEEP_S = 30.0        # forecasts older than this (sim time) are forgotten
MISSING_EGO_WARN_PERIOD_S = 10.0


class EnvironmentSource(Enum):
    """Where the neighbours' futures of a cycle come from."""

    FORECAST = "forecast"        # /forecast, stamped with the cycle's t0
    LOG_REPLAY = "log_replay"    # the logged future: the offline core.scenes.scene_at scene


@dataclass(frozen=True)
class SchedulerConfig:
    """period_frames: frames between cycle starts; steps: horizon [frames of 0.1 s];
    deadline_s: sim time a cycle may take after it became ready; section_x_max_m: end of the
    road section [m] (0 = the road's length); skip_late: plan only the newest ready cycle of an
    ego when several are ready (the older ones count as deadline misses)."""

    mode: EnvironmentSource
    period_frames: int
    steps: int
    deadline_s: float
    skip_late: bool = False
    section_x_max_m: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.mode, EnvironmentSource):
            raise ValueError(f"mode must be an EnvironmentSource, got {self.mode!r}")
        if self.period_frames < 1 or self.steps < 1:
            raise ValueError(f"period_frames and steps must be >= 1, got {self.period_frames}, "
                             f"{self.steps}")
        if not self.deadline_s > 0 or self.section_x_max_m < 0:
            raise ValueError(f"deadline_s must be > 0 and section_x_max_m >= 0, got "
                             f"{self.deadline_s}, {self.section_x_max_m}")

    @property
    def keep_frames(self) -> int:
        """Frames the snapshot buffer keeps: a scene, the cycles in flight, some slack."""
        return self.steps + 4 * self.period_frames + 100

    @property
    def forecast_grace_frames(self) -> int:
        """A cycle whose forecast has not come this many frames after its t0 is dropped."""
        return 2 * self.period_frames + 50


@dataclass
class Cycle:
    """One planning cycle of one ego. Times: *_wall_s monotonic wall clock, *_t_s sim time."""

    ego: int
    frame0: int
    t0_s: float
    rx_wall_s: float                    # when the t0 snapshot arrived
    sent_unix_s: float = float("nan")   # when the t0 snapshot was published (DDS source
                                        # timestamp, system clock; nan: unknown)
    trigger_wall_s: float = 0.0         # when the cycle became ready
    trigger_sent_unix_s: float = float("nan")   # when the snapshot that made it ready was
                                                # published (system clock)
    trigger_t_s: float = 0.0            # the sim time that made it ready
    forecast: Forecast | None = None    # forecast mode: the neighbours' futures
    snapshot: Snapshot | None = None    # forecast mode: the t0 snapshot
    tracks: TrackSet | None = None      # log_replay mode: the received frames of the scene

    @property
    def t0_ns(self) -> int:
        """The stamp of the cycle (and of the forecast it waits for), as conversions rounds it."""
        return ns_from_seconds(self.t0_s)


class EventKind(Enum):
    EGO_WAITING = "ego not in /traffic yet"
    EGO_LEFT = "ego left the road section"
    NO_ROAD = "no road yet"
    CYCLE_INCOMPLETE_LOG = "cycle dropped: the ego has no complete logged scene"
    CYCLE_NO_FORECAST = "cycle dropped: no forecast (deadline missed)"
    CYCLE_SKIPPED_LATE = "cycle skipped: a newer one is ready"
    CYCLE_EVICTED = "cycle dropped: its frames left the buffer before it was planned"
    NO_LOGGED_FUTURE = "no human likeness: the ego has no complete logged future"
    RESYNC = "the /traffic time line moved: pending cycles and plans dropped"


@dataclass(frozen=True)
class Event:
    """Something the node reports; ``miss`` events count as deadline misses of the ego."""

    kind: EventKind
    ego: int = 0
    frame: int = 0
    t_s: float = float("nan")
    plans: int = 0                      # EGO_LEFT: plans made for the ego
    detail: str = ""                    # RESYNC: what the frame filter saw, what was dropped

    @property
    def miss(self) -> bool:
        return self.kind in (EventKind.CYCLE_NO_FORECAST, EventKind.CYCLE_SKIPPED_LATE,
                             EventKind.CYCLE_EVICTED)


@dataclass
class EgoProgress:
    seen: bool = False
    done: bool = False
    plans: int = 0
    last_warn_t_s: float = -1e18


@dataclass(frozen=True)
class Step:
    """What one :meth:`PlanningScheduler.step` found: cycles to plan now, events to report."""

    ready: list[Cycle]
    events: list[Event] = field(default_factory=list)
    road: Road | None = None            # the road to plan the ready cycles on


class PlanningScheduler:
    """Cycle readiness, deadlines and the snapshot buffer of the online planner (thread-safe)."""

    def __init__(self, config: SchedulerConfig, egos: list[int], road: Road | None = None):
        self.config = config
        self.road = road
        self.egos = {int(e): EgoProgress() for e in egos}
        self.stale_snapshots = 0
        self._buffer = online.SnapshotBuffer(keep_frames=config.keep_frames)
        self._lock = threading.Lock()
        self._events: list[Event] = []        # found while receiving, reported by step()
        self._rx_wall: dict[int, tuple[float, float]] = {}   # frame -> (rx wall, sent unix)
        self._forecasts: dict[tuple[int, int], Forecast] = {}
        self._pending: list[Cycle] = []
        self._awaiting: list[tuple[Cycle, object, Scene]] = []
        self._resyncs_seen = 0

    # ---- receiving side (any thread) ---------------------------------------------------------
    def add_snapshot(self, snap, rx_wall_s: float,
                     sent_unix_s: float = float("nan")) -> str | None:
        """Buffer one /traffic snapshot and open the cycles starting at it; None, or why it was
        ignored (stale, duplicate). Cycles open here, not in step(), so a planning thread that
        falls behind the buffer still accounts for every cycle (CYCLE_EVICTED). ``sent_unix_s``:
        when the publisher sent it (system clock), the start of the end-to-end latency."""
        with self._lock:
            why = self._buffer.add(snap)
            if why is not None:
                self.stale_snapshots += 1
                return why
            if self._buffer.resyncs != self._resyncs_seen:   # a new time line: the old
                self._resyncs_seen = self._buffer.resyncs    # cycles can never complete
                detail = (f"{self._buffer.last_resync}: dropped {len(self._pending)} pending "
                          f"cycles and {len(self._awaiting)} awaiting human likeness")
                self._pending, self._awaiting = [], []
                self._forecasts.clear()
                self._rx_wall.clear()
                self._events.append(Event(EventKind.RESYNC, 0, int(snap.frame),
                                          float(snap.t_s), detail=detail))
            self._cycles_of_frame(snap, rx_wall_s, sent_unix_s, self._events)
            self._rx_wall[int(snap.frame)] = (rx_wall_s, sent_unix_s)
            for f in [f for f in self._rx_wall if f < snap.frame - self.config.keep_frames]:
                del self._rx_wall[f]
            return None

    def add_forecast(self, ego: int, stamp_ns: int, forecast: Forecast) -> None:
        with self._lock:
            self._forecasts[(int(ego), int(stamp_ns))] = forecast

    def set_road(self, road: Road) -> None:
        with self._lock:
            self.road = road

    @property
    def latest_t_s(self) -> float | None:
        """The newest sim time received."""
        with self._lock:
            return self._buffer.latest_t_s

    # ---- planning side (one thread) ----------------------------------------------------------
    def step(self, now_wall_s: float) -> Step:
        """New frames -> new cycles; cycles with complete inputs -> ``ready`` (t0 order)."""
        with self._lock:
            events, self._events = self._events, []
            if self.road is None:
                if self._pending:
                    events.append(Event(EventKind.NO_ROAD))
                return Step([], events)
            ready = self._ready_cycles(now_wall_s, events)
            road = self.road
        if self.config.skip_late and len(ready) > 1:
            latest = {c.ego: c for c in ready}
            events += [Event(EventKind.CYCLE_SKIPPED_LATE, c.ego, c.frame0, c.t0_s)
                       for c in ready if latest[c.ego] is not c]
            ready = list(latest.values())
        return Step(ready, events, road)

    def has_ready(self) -> bool:
        """Whether a pending cycle has its inputs now (step() would return it): the planner
        then defers work that can wait, such as markers."""
        with self._lock:
            latest = self._buffer.latest_frame
            return any(self._has_inputs(c, latest) for c in self._pending)

    def deadline_missed(self, cycle: Cycle) -> tuple[bool, float | None]:
        """Whether sim time reached the cycle's deadline before its plan was out, and the sim
        time now. Counts the plan for the ego."""
        with self._lock:
            latest = self._buffer.latest_t_s
            self.egos[cycle.ego].plans += 1
        late = latest is not None and latest >= cycle.trigger_t_s + self.config.deadline_s - 1e-6
        return late, latest

    def await_future(self, cycle: Cycle, plan: online.PlanResult, scene: Scene) -> None:
        """Keep a plan until the ego's logged future over ``scene`` has arrived."""
        with self._lock:
            self._awaiting.append((cycle, plan, scene))

    def arrived_futures(self) -> tuple[list[tuple[Cycle, object, Scene]], list[Event]]:
        """(cycle, plan, scene with the ego's logged future) of the plans now complete."""
        done, events, keep = [], [], []
        with self._lock:
            latest = self._buffer.latest_frame
            for c, plan, scene in self._awaiting:
                if latest is None or latest < c.frame0 + scene.steps:
                    keep.append((c, plan, scene))
                    continue
                logged = online.with_logged_ego(scene, self._buffer)
                if logged is None:
                    events.append(Event(EventKind.NO_LOGGED_FUTURE, c.ego, c.frame0, c.t0_s))
                else:
                    done.append((c, plan, logged))
            self._awaiting = keep
        return done, events

    # ---- internals (under the lock) ----------------------------------------------------------
    def _cycles_of_frame(self, snap, rx: float, sent: float, events: list[Event]) -> None:
        frame = int(snap.frame)
        x_max = self.config.section_x_max_m or (
            self.road.length_m if self.road is not None else np.inf)
        for ego, st in self.egos.items():
            if st.done:
                continue
            hit = np.flatnonzero(np.asarray(snap.id) == ego)
            present = hit.size > 0 and snap.x[int(hit[0])] <= x_max
            if present:
                st.seen = True
                if online.is_cycle_frame(frame, self.config.period_frames):
                    self._pending.append(Cycle(ego, frame, float(snap.t_s), rx, sent))
            elif st.seen:
                st.done = True
                events.append(Event(EventKind.EGO_LEFT, ego, frame, float(snap.t_s), st.plans))
            elif snap.t_s - st.last_warn_t_s >= MISSING_EGO_WARN_PERIOD_S:
                st.last_warn_t_s = float(snap.t_s)
                events.append(Event(EventKind.EGO_WAITING, ego, frame, float(snap.t_s)))

    def _has_inputs(self, c: Cycle, latest: int | None) -> bool:
        """The cycle's inputs have arrived: its whole log window (log_replay) or its forecast;
        the one readiness rule of step() and has_ready()."""
        if self.config.mode is EnvironmentSource.LOG_REPLAY:
            return latest is not None and latest >= c.frame0 + self.config.steps
        return (c.ego, c.t0_ns) in self._forecasts

    def _ready_cycles(self, now_wall_s: float, events: list[Event]) -> list[Cycle]:
        ready, keep = [], []
        latest = self._buffer.latest_frame
        for c in self._pending:
            if self._buffer.get(c.frame0) is None:
                events.append(Event(EventKind.CYCLE_EVICTED, c.ego, c.frame0, c.t0_s))
                continue
            if self.config.mode is EnvironmentSource.LOG_REPLAY:
                f_end = c.frame0 + self.config.steps
                if not self._has_inputs(c, latest):
                    keep.append(c)
                elif not self._buffer.vehicle_present(c.ego, c.frame0, f_end):
                    events.append(Event(EventKind.CYCLE_INCOMPLETE_LOG, c.ego, c.frame0, c.t0_s))
                else:
                    c.trigger_wall_s, c.trigger_sent_unix_s = self._rx_wall.get(
                        f_end, (now_wall_s, float("nan")))
                    c.trigger_t_s = float(self._buffer.get(f_end).t_s)
                    c.tracks = self._buffer.tracks(c.frame0, f_end)
                    ready.append(c)
                continue
            if not self._has_inputs(c, latest):
                if latest is not None and latest - c.frame0 > self.config.forecast_grace_frames:
                    events.append(Event(EventKind.CYCLE_NO_FORECAST, c.ego, c.frame0, c.t0_s))
                else:
                    keep.append(c)
                continue
            c.forecast = self._forecasts.pop((c.ego, c.t0_ns))
            c.snapshot = self._buffer.get(c.frame0)
            c.trigger_wall_s, c.trigger_t_s = c.rx_wall_s, c.t0_s
            c.trigger_sent_unix_s = c.sent_unix_s
            ready.append(c)
        self._pending = keep
        if latest is not None:   # forget forecasts nobody will use
            oldest_ns = ns_from_seconds(self._buffer.latest_t_s - FORECAST_KEEP_S)
            for k in [k for k in self._forecasts if k[1] < oldest_ns]:
                del self._forecasts[k]
        return ready
