"""Planner node: the personalized planner in open loop on replayed traffic.

Every planning period (sim time; cycles start at source frames that are multiples of the
period) and for each ego: the ego state from /traffic, the neighbours' futures from /forecast
(``environment_mode: forecast``) or from the logged future (``log_replay``: the cycle waits until
the 5 s of the scene have arrived and plans on exactly the offline ``core.scenes.scene_at``
scene). Candidates are sampled (core.sampler), rolled out in the reactive environment model
(core.environment), scored (core.features, core.reward) and published: /planner/candidates
(CandidateSet), /planner/plan (most probable Trajectory), /markers. Open loop: nothing is fed
back to the replay. Once the ego's logged future has arrived, the human likeness of the plan
(min FDE over the top-3 candidates) is logged and published on /diagnostics, together with
the planning latency and deadline misses.

Weights: ``<weights_dir>/<ego>.yaml``, else ``general.yaml``, else a clear error; replaced at
run time by /reward_weights messages (latched) whose driver_id is the ego (or ``general`` for
egos without personalized weights).

Receiving runs in an executor thread (callbacks only buffer); planning runs in the main thread,
so the node always knows the newest sim time and can tell a late plan (deadline miss). When to
plan (cycle readiness, deadlines, the snapshot buffer both threads share) is
``pipeline.scheduler``; this node converts messages, calls it and the core, and publishes.

Closed loop (``closed_loop: true``, one ego; ``drivirl.py online --closed-loop``): no /traffic
or /forecast; per ``/closed_loop/world_start`` from the replay (the simulated ego, the
overridden neighbours' carried state, the neighbours' log window) the planner builds the
planning view with ``core.closed_loop.planning_view`` and the reference with the offline loop's
``RewardDriver``, and answers on ``/planner/reference`` (Trajectory, the world start's stamp).
Settings that differ from the replay's (``planner_digest``) stop the node (exit 2).
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from drivirl_msgs.msg import (
    CandidateSet,
    RewardWeights,
    RoadDescription,
    TrafficForecast,
    TrafficSnapshot,
    Trajectory,
    WorldStart,
)
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from visualization_msgs.msg import MarkerArray

from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.core.errors import ConfigError, DataError
from drivirl_nodes.core.features import FEATURE_NAMES, warm_up
from drivirl_nodes.core.reward import load_weights, resolve_weights_path, validate_weights
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig
from drivirl_nodes.core.scenes import scene_at
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.io import markers
from drivirl_nodes.paths import WEIGHTS_DIR
from drivirl_nodes.pipeline import online
from drivirl_nodes.pipeline.scheduler import (
    Cycle,
    EnvironmentSource,
    Event,
    EventKind,
    PlanningScheduler,
    SchedulerConfig,
)
from drivirl_nodes.ros.nodes import common

MODES = tuple(m.value for m in EnvironmentSource)
HOW_TO_GET_WEIGHTS = ("train them with `python3 ros2_ws/drivirl.py train` (writes "
                      "config/weights/<id>.yaml and general.yaml), or quick-start with "
                      "`python3 ros2_ws/drivirl.py online --ego ID --fit-weights`")


@dataclass
class EgoState:
    """Weights and statistics of one ego (when it is planned for: pipeline.scheduler)."""

    ego: int
    weights: object = None
    weights_source: str = ""
    personalized: bool = False
    plans: int = 0
    misses: int = 0
    refused: int = 0           # cycles not published: non-finite outputs
    latencies_ms: deque = field(default_factory=lambda: deque(maxlen=1000))
    compute_ms: deque = field(default_factory=lambda: deque(maxlen=1000))
    last_hl: float = float("nan")
    hls: list = field(default_factory=list)


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("drivirl_planner")
        p = self.declare_parameter
        self.ego_ids = [int(v) for v in p("ego_ids", [0]).value if int(v) != 0]
        self.period_s = float(p("period_s", 1.0).value)
        self.mode = str(p("environment_mode", "forecast").value).replace("-", "_")
        wdir = str(p("weights_dir", "").value)
        self.weights_dir = Path(wdir) if wdir else WEIGHTS_DIR
        self.temperature = float(p("temperature", 1.0).value)
        space = str(p("sampling", "clean").value)
        offsets = [float(v) for v in p("speed_offsets_mps", [0.0]).value]
        noise = float(p("lateral_noise_std_m", -1.0).value)
        env_mode = str(p("environment", "clean").value)
        self.range_m = float(p("neighbour_range_m", 50.0).value)
        self.horizon_s = float(p("horizon_s", 5.0).value)
        self.top_k = int(p("hl_top_k", 3).value)
        self.skip_late = bool(p("skip_late_cycles", False).value)
        self.status_period_s = float(p("status_period_s", 1.0).value)
        location = str(p("location", "").value)
        self.section_x_max_m = float(p("section_x_max_m", 0.0).value)
        self.markers_hz = float(p("markers_hz", 2.0).value)
        self.next_marker = 0.0
        self.markers_due: tuple | None = None   # (cycle, result, plan) to draw on /markers
        self.closed_loop = bool(p("closed_loop", False).value)
        cl_selection = str(p("closed_loop_selection", "most_probable").value)
        cl_seed = int(p("closed_loop_seed", 0).value)

        if not 1e-6 <= self.temperature <= 1e6:   # also NaN: the softmax must stay finite
            raise ConfigError(f"temperature must be in [1e-6, 1e6], got {self.temperature!r}",
                              path="planner parameters", field="temperature")
        if self.mode not in MODES:
            raise ConfigError(f"unknown environment_mode {self.mode!r} (forecast | log_replay)",
                              path="planner parameters", field="environment_mode")
        if space not in ("clean", "paper_code"):
            raise ConfigError(f"unknown sampling {space!r} (clean | paper_code)",
                              path="planner parameters", field="sampling")
        if env_mode not in ("clean", "paper"):
            raise ConfigError(f"unknown environment {env_mode!r} (clean | paper)",
                              path="planner parameters", field="environment")
        skw = {"horizon_s": self.horizon_s}
        if len(offsets) > 1:
            skw["speed_offsets_mps"] = np.asarray(offsets)
        if noise >= 0:
            skw["lateral_noise_std_m"] = noise
        self.sampling = SamplingConfig.clean(**skw) if space == "clean" else SamplingConfig.paper_code(**skw)
        self.env = EnvironmentConfig() if env_mode == "clean" else EnvironmentConfig.paper()
        self.get_logger().info(str(warm_up()))  # kernels compiled/loaded now, not at the 1st plan
        self.steps = self.sampling.steps
        self.period = online.period_frames(self.period_s)
        self.deadline_s = float(p("deadline_s", 0.0).value) or self.period_s

        if not self.ego_ids:
            raise ConfigError("no ego vehicle ids", path="planner parameters", field="ego_ids")
        self.egos = {e: EgoState(e) for e in self.ego_ids}
        for st in self.egos.values():
            self._load_file_weights(st)

        self.sched = PlanningScheduler(
            SchedulerConfig(EnvironmentSource(self.mode), self.period, self.steps, self.deadline_s,
                            self.skip_late, self.section_x_max_m),
            self.ego_ids, load_road(location) if location else None)
        self.lock = threading.Condition()       # wakes the main loop; guards pending_weights
        # set (with the lock) by the callbacks that may make work: a wake-up that comes while
        # the main loop is busy is kept, not lost (it used to wait out the 0.1 s timeout)
        self.woken = False
        self.pending_weights: deque = deque()
        self.malformed = 0                      # received messages refused by validation
        self.warn_throttle = online.WarningThrottle(1.0)
        self.t_last_status = 0.0

        qos = common.stream_qos()
        self.pub_cands = self.create_publisher(CandidateSet, common.TOPIC_CANDIDATES, qos)
        self.pub_plan = self.create_publisher(Trajectory, common.TOPIC_PLAN, qos)
        self.pub_markers = self.create_publisher(MarkerArray, common.TOPIC_MARKERS, common.stream_qos(10))
        self.pub_diag = self.create_publisher(DiagnosticArray, common.TOPIC_DIAGNOSTICS, qos)
        self.create_subscription(RoadDescription, common.TOPIC_ROAD, self.on_road, common.latched_qos())
        # depth > 1: the trainer latches one message per driver plus the general set
        self.create_subscription(RewardWeights, common.TOPIC_WEIGHTS, self.on_weights,
                                 common.latched_qos(depth=100))
        if self.closed_loop:
            self._init_closed_loop(cl_selection, cl_seed)
        elif self.mode == "forecast":
            self.create_subscription(TrafficForecast, common.TOPIC_FORECAST, self.on_forecast,
                                     common.forecast_qos(1000))
        if not self.closed_loop:
            self.create_subscription(TrafficSnapshot, common.TOPIC_TRAFFIC, self.on_traffic,
                                     common.stream_qos(1000))
        self.get_logger().info(
            f"planning egos {self.ego_ids} every {self.period_s:g} s "
            f"({'closed loop' if self.closed_loop else self.mode}, {space} sampling, "
            f"{env_mode} environment, T={self.temperature:g}); weights: " +
            ", ".join(f"{e}: {s.weights_source}" for e, s in self.egos.items()))

    # ---- closed loop -------------------------------------------------------------------------
    def _init_closed_loop(self, selection: str, seed: int) -> None:
        from drivirl_nodes.core.closed_loop import ClosedLoopConfig, planner_digest
        if len(self.ego_ids) != 1:
            raise ConfigError(f"closed loop drives one ego, got {self.ego_ids}",
                              path="planner parameters", field="ego_ids")
        try:
            self.cl_config = ClosedLoopConfig(
                period_s=self.period_s, temperature=self.temperature, selection=selection,
                seed=seed, neighbour_range_m=self.range_m, sampling=self.sampling,
                # clean: the closed loop's controller has the low-speed lateral fix (as
                # closed_loop_cli.live_config on the replay's side)
                environment=EnvironmentConfig.driving() if self.env == EnvironmentConfig()
                else self.env)
        except ValueError as exc:
            raise ConfigError(str(exc), path="planner parameters",
                              field="closed_loop_selection") from None
        self.cl_digest = planner_digest(self.cl_config)
        self.cl_pending: deque = deque()
        self.cl_rng = None
        self.cl_last: tuple[int, int] | None = None       # (stamp ns, period) answered last
        # latched, depth 1: a replay matched late still gets the answer; a replay of a later
        # run never gets more than the last one (its stamps are the periods' frames)
        self.pub_reference = self.create_publisher(Trajectory, common.TOPIC_REFERENCE,
                                                   common.latched_qos())
        self.create_subscription(WorldStart, common.TOPIC_WORLD_START, self.on_world_start,
                                 common.latched_qos())

    def on_world_start(self, msg: WorldStart) -> None:
        with self.lock:
            self.cl_pending.append(msg)
            self._wake()

    def _closed_loop_step(self) -> None:
        """Each pending world start -> the reference of that period on /planner/reference."""
        from drivirl_nodes.core.closed_loop import planning_view, run_rng
        from drivirl_nodes.core.closed_loop_drivers import RewardDriver
        road = self.sched.road
        if road is None:
            return
        with self.lock:
            pending = list(self.cl_pending)
            self.cl_pending.clear()
        for msg in pending:
            t0 = time.monotonic()
            key = cv.stamp_ns(msg.header.stamp)
            if self.cl_last is not None and key == self.cl_last[0]:
                continue                              # the latched sample again
            try:
                start, log = cv.world_start_from_msg(msg)
            except ValueError as exc:
                self._malformed(common.TOPIC_WORLD_START, exc)
                continue
            if msg.config_digest != self.cl_digest:
                raise ConfigError(f"closed-loop settings differ between replay "
                                  f"({msg.config_digest}) and planner ({self.cl_digest}): "
                                  "sampling, environment, temperature, selection, seed and "
                                  "neighbour_range_m must match", path="planner parameters")
            if start.ego_id not in self.egos:
                self.get_logger().warning(f"world start for ego {start.ego_id}, not ours; ignored")
                continue
            st = self.egos[start.ego_id]
            driver = RewardDriver("personalized" if st.personalized else "general", st.weights)
            if start.period == 0 or self.cl_rng is None:
                self.cl_rng = run_rng(self.cl_config, start.location, start.ego_id, driver.name)
            elif self.cl_last is not None and start.period != self.cl_last[1] + 1:
                self.get_logger().error(f"closed loop: period {start.period} after "
                                        f"{self.cl_last[1]}: a sampled selection will differ "
                                        "from the offline run")
            try:
                view = planning_view(log, np.arange(len(log)), start, road, self.cl_config)
                ref = driver.reference(view, self.cl_rng)
            except (DataError, ValueError, IndexError, ArithmeticError) as exc:
                self.get_logger().error(f"ego {start.ego_id}: cannot plan closed-loop period "
                                        f"{start.period}: {exc}")
                continue
            x, y = np.asarray(ref.x_m, float), np.asarray(ref.y_m, float)
            if not (np.isfinite(x).all() and np.isfinite(y).all()):
                st.refused += 1      # never publish NaN: the replay stops loudly on its timeout
                self.get_logger().error(f"ego {start.ego_id}: closed-loop period {start.period}:"
                                        " non-finite reference not published")
                continue
            dt = view.scene.dt_s
            traj = cv.trajectory_to_msg(start.ego_id, 0.0, dt, x, y, np.gradient(x, dt),
                                        np.gradient(y, dt))
            traj.header.stamp = msg.header.stamp
            self.pub_reference.publish(traj)
            self.cl_last = (key, start.period)
            st.plans += 1
            st.latencies_ms.append((time.monotonic() - t0) * 1e3)
            self._closed_loop_status(st, cv.seconds_from_stamp(msg.header.stamp), start.period)

    def _closed_loop_status(self, st: EgoState, t_s: float, period: int) -> None:
        lat = np.asarray(st.latencies_ms)
        kv = {"ego_id": str(st.ego), "sim_time_s": f"{t_s:.3f}", "mode": "closed_loop",
              "period": str(period), "plans": str(st.plans), "deadline_misses": "0",
              "latency_median_ms": f"{np.median(lat):.3f}", "human_likeness_last_m": "nan",
              "refused_plans": str(st.refused), "malformed_messages": str(self.malformed),
              "weights_driver_id": str(st.weights.driver_id), "state": "closed loop"}
        self._publish_diag(f"drivirl_planner: status ego {st.ego}", kv,
                           cv.stamp_from_seconds(t_s))

    # ---- weights -----------------------------------------------------------------------------
    def _load_file_weights(self, st: EgoState) -> None:
        try:
            path = resolve_weights_path(self.weights_dir, st.ego)
        except ConfigError:
            raise ConfigError(f"no weights for ego {st.ego}: neither {st.ego}.yaml nor general.yaml; "
                              f"{HOW_TO_GET_WEIGHTS}", path=str(self.weights_dir)) from None
        st.weights = load_weights(path, expected_names=FEATURE_NAMES)
        st.personalized = path.stem != "general"
        st.weights_source = str(path)

    def on_weights(self, msg: RewardWeights) -> None:
        with self.lock:
            self.pending_weights.append(msg)
            self._wake()

    def _apply_weights(self, msg: RewardWeights) -> None:
        src = f"/reward_weights (driver {msg.driver_id!r})"
        try:
            w = validate_weights(cv.weights_from_msg(msg), src, FEATURE_NAMES)
        except (ConfigError, ValueError) as exc:
            self.get_logger().error(f"ignored weights message: {exc}")
            return
        # A driver id is the vehicle id, optionally qualified by its location ('i-80:54', as the
        # trainer writes it when it pools several sources).
        vid = w.driver_id.rpartition(":")[2]
        targets = [st for st in self.egos.values()
                   if vid == str(st.ego) or (w.driver_id == "general" and not st.personalized)]
        if not targets:
            self.get_logger().info(f"weights for driver {w.driver_id!r}: not an ego here, ignored")
            return
        for st in targets:
            st.weights, st.weights_source = w, src
            st.personalized = w.driver_id != "general"
            self.get_logger().info(f"ego {st.ego}: weights swapped to {src}")

    # ---- callbacks (executor thread: buffer only) ---------------------------------------------
    def _malformed(self, topic: str, exc: Exception) -> None:
        """A refused message: counted, one warning per topic and field and second."""
        self.malformed = common.warn_malformed(self.get_logger(), self.warn_throttle,
                                               self.malformed, topic, exc)

    def on_road(self, msg: RoadDescription) -> None:
        try:
            road = cv.road_from_msg(msg)
        except ValueError as exc:
            self._malformed(common.TOPIC_ROAD, exc)
            return
        self.sched.set_road(road)
        with self.lock:
            self._wake()
        self.get_logger().info(f"road {road.name}: {len(road.lanes)} lane bands")

    def _wake(self) -> None:
        """Wake the main loop (call with the lock held)."""
        self.woken = True
        self.lock.notify()

    def on_traffic(self, msg: TrafficSnapshot, info) -> None:
        now = time.monotonic()
        try:
            snap = cv.snapshot_from_msg(msg)
        except ValueError as exc:
            self._malformed(common.TOPIC_TRAFFIC, exc)
            return
        why = self.sched.add_snapshot(snap, now, common.sent_unix_s(info))
        # wake the main loop only when there is a cycle to plan (a log-replay scene complete, or
        # a forecast that came before its snapshot): not 10 times a (sim) second for nothing
        if why is None:
            if self.sched.has_ready():
                with self.lock:
                    self._wake()
        elif self.warn_throttle.ready(why.partition(" snapshot")[0], now) is not None:
            self.get_logger().warning(f"ignored {why}")

    def on_forecast(self, msg: TrafficForecast) -> None:
        try:
            fc = cv.forecast_from_msg(msg)
        except ValueError as exc:
            self._malformed(common.TOPIC_FORECAST, exc)
            return
        fc["rx_wall_s"] = time.monotonic()   # for the cycle's forecast_wait_ms diagnostic
        self.sched.add_forecast(fc["ego_id"], cv.stamp_ns(msg.header.stamp), fc)
        with self.lock:
            self._wake()

    # ---- main loop ---------------------------------------------------------------------------
    def run(self) -> None:
        ex = SingleThreadedExecutor()
        ex.add_node(self)
        def spin_quietly() -> None:
            try:
                ex.spin()
            except Exception:
                pass
        spin = threading.Thread(target=spin_quietly, daemon=True)
        spin.start()
        try:
            while rclpy.ok():
                with self.lock:
                    self.lock.wait_for(lambda: self.woken, timeout=0.1)
                    self.woken = False
                    weights = list(self.pending_weights)
                    self.pending_weights.clear()
                for msg in weights:
                    self._apply_weights(msg)
                self.step()
                self._publish_markers()
                if time.monotonic() - self.t_last_status > self.status_period_s:
                    self.publish_status()
        finally:
            ex.shutdown(timeout_sec=1.0)
            spin.join(timeout=2.0)

    def step(self) -> None:
        """Ready cycles -> plans; arrived futures -> human likeness (pipeline.scheduler)."""
        if self.closed_loop:
            self._closed_loop_step()
            return
        step = self.sched.step(time.monotonic())
        for ev in step.events:
            self._report(ev)
        for c in step.ready:
            self._plan(c, step.road)
        arrived, events = self.sched.arrived_futures()
        for ev in events:
            self._report(ev)
        for c, res, logged in arrived:
            self._report_hl(c, res, logged)

    def _report(self, ev: Event) -> None:
        """One scheduler event as the log line (and deadline miss) it stands for."""
        log = self.get_logger()
        if ev.miss:
            self.egos[ev.ego].misses += 1
        k = ev.kind
        if k is EventKind.NO_ROAD:
            log.warning("no /road yet (and no location parameter): waiting",
                        throttle_duration_sec=5.0)
        elif k is EventKind.EGO_LEFT:
            log.info(f"ego {ev.ego} left the road section at t={ev.t_s:.1f} s (frame {ev.frame}): "
                     f"stops planning for it after {ev.plans} plans")
        elif k is EventKind.EGO_WAITING:
            log.warning(f"ego {ev.ego} is not in /traffic (frame {ev.frame}, t={ev.t_s:.1f} s); "
                        "waiting for it")
        elif k is EventKind.CYCLE_INCOMPLETE_LOG:
            log.info(f"ego {ev.ego}: no complete 5 s log from t0={ev.t_s:.1f} s "
                     "(left the road section); cycle dropped")
        elif k is EventKind.CYCLE_NO_FORECAST:
            log.warning(f"ego {ev.ego}: no forecast for t0={ev.t_s:.1f} s; "
                        "cycle dropped (deadline missed)")
        elif k is EventKind.CYCLE_SKIPPED_LATE:
            log.warning(f"ego {ev.ego}: skipped late cycle t0={ev.t_s:.1f} s")
        elif k is EventKind.CYCLE_EVICTED:
            log.warning(f"ego {ev.ego}: cycle t0={ev.t_s:.1f} s dropped: planning fell behind "
                        "the snapshot buffer (deadline missed)")
        elif k is EventKind.NO_LOGGED_FUTURE:
            log.info(f"ego {ev.ego}: no complete logged future from t0={ev.t_s:.1f} s; "
                     "no human likeness")
        elif k is EventKind.RESYNC:
            log.warning(f"/traffic {ev.detail}")

    # ---- planning ----------------------------------------------------------------------------
    def _plan(self, c: Cycle, road) -> None:
        st = self.egos[c.ego]
        t_start, cpu_start = time.monotonic(), time.thread_time()
        try:
            if c.tracks is not None:   # log_replay: exactly the offline scene
                scene = scene_at(c.tracks, c.ego, c.frame0, self.steps, self.range_m)
            else:
                if c.snapshot is None:
                    raise KeyError(f"snapshot frame {c.frame0} no longer buffered")
                scene = online.forecast_scene(c.snapshot, c.ego, c.forecast, road)
            res = online.plan_scene(scene, road, st.weights, self.sampling, self.env, self.temperature)
        except (DataError, KeyError, ValueError, IndexError, ArithmeticError) as exc:
            self.get_logger().warning(f"ego {c.ego}: cannot plan t0={c.t0_s:.1f} s: {exc}")
            return
        compute_ms = (time.monotonic() - t_start) * 1e3
        compute_cpu_ms = (time.thread_time() - cpu_start) * 1e3
        bad = res.first_nonfinite()
        if bad is not None:      # never publish NaN/inf: the cycle is refused, loudly
            st.refused += 1
            self.get_logger().warning(f"ego {c.ego}: plan t0={c.t0_s:.1f} s not published: "
                                      f"non-finite values in field {bad!r} (weights "
                                      f"{st.weights_source})", throttle_duration_sec=1.0)
            return
        stamp = cv.stamp_from_seconds(c.t0_s)
        plan = res.plan_arrays()
        traj = cv.trajectory_to_msg(c.ego, c.t0_s, scene.dt_s, **plan)
        traj.header.stamp = stamp
        self.pub_plan.publish(traj)    # first: everything else of the cycle comes after it
        now, now_unix = time.monotonic(), time.time()   # the plan is out: the end of the latency
        r = res.rollout
        w = res.weights
        msg = cv.candidates_to_msg(c.t0_s, c.ego, w.driver_id, res.temperature, scene.dt_s,
                                   res.feature_names, w.feature_scales, w.weights, res.features,
                                   res.rewards, res.probabilities, res.candidates.target_vx,
                                   res.candidates.target_y, res.candidates.lateral, r.x, r.y)
        msg.header.stamp = stamp
        self.pub_cands.publish(msg)
        latency_ms = (now - c.trigger_wall_s) * 1e3
        timing = {"wake_ms": (t_start - self._ready_wall(c)) * 1e3,
                  "publish_ms": (now - t_start) * 1e3 - compute_ms,
                  "compute_cpu_ms": compute_cpu_ms,
                  "latency_from_sent_ms": (now_unix - c.trigger_sent_unix_s) * 1e3}
        late, sim_now = self.sched.deadline_missed(c)
        if self.markers_hz > 0 and now >= self.next_marker:   # wall-clock cap: markers are costly
            self.markers_due = (c, res, plan)                  # built when no cycle is ready
            self.next_marker = now + 1.0 / self.markers_hz
        st.plans += 1
        st.misses += int(late)
        st.latencies_ms.append(latency_ms)
        st.compute_ms.append(compute_ms)
        if late:
            self.get_logger().warning(f"ego {c.ego}: plan t0={c.t0_s:.1f} s missed its deadline "
                                      f"(sim time already {sim_now:.1f} s)")
        if c.tracks is not None:   # log_replay: the scene holds the logged future already
            self._report_hl(c, res, scene)
        else:
            self.sched.await_future(c, res, res.scene)
        self._publish_cycle_diag(c, st, latency_ms, compute_ms, late, len(res.probabilities),
                                 sim_now, timing)

    @staticmethod
    def _ready_wall(c: Cycle) -> float:
        """When the cycle's last input arrived [monotonic s]: its forecast (forecast mode) or
        the snapshot that completed its scene (log_replay)."""
        if c.forecast is None:
            return c.trigger_wall_s
        return max(c.forecast["rx_wall_s"], c.rx_wall_s)   # a forecast may beat its snapshot

    def _report_hl(self, c: Cycle, res, logged) -> None:
        st = self.egos[c.ego]
        hl, _ = online.plan_human_likeness(res, logged, self.top_k)
        st.last_hl = hl
        st.hls.append(hl)
        self.get_logger().info(f"ego {c.ego} t0={c.t0_s:.1f} s (frame {c.frame0}): human likeness "
                               f"{hl:.3f} m (top-{self.top_k} min FDE, {len(res.probabilities)} "
                               f"candidates, weights {res.weights.driver_id})")
        kv = {"ego_id": str(c.ego), "frame0": str(c.frame0), "t0_ns": str(c.t0_ns),
              "human_likeness_m": repr(hl), "top_k": str(self.top_k),
              "weights_driver_id": str(res.weights.driver_id), **online.weights_diag(res.weights)}
        self._publish_diag(f"drivirl_planner: human likeness ego {c.ego}", kv,
                           cv.stamp_from_seconds(c.t0_s))

    # ---- outputs -----------------------------------------------------------------------------
    def _publish_diag(self, name: str, values: dict, stamp, level=DiagnosticStatus.OK,
                      message: str = "") -> None:
        arr = DiagnosticArray()
        arr.header.stamp = stamp
        arr.status = [DiagnosticStatus(level=level, name=name, message=message,
                                       hardware_id="drivirl",
                                       values=[KeyValue(key=k, value=v) for k, v in values.items()])]
        self.pub_diag.publish(arr)

    def _publish_cycle_diag(self, c: Cycle, st: EgoState, latency_ms: float, compute_ms: float,
                            late: bool, m: int, sim_now_s: float, timing: dict) -> None:
        """The cycle's figures. Latency: the cycle's snapshot received -> plan published;
        latency_from_sent_ms: the same from when the replay published that snapshot (DDS source
        timestamp; includes its delivery); its parts: forecast_wait_ms (snapshot -> forecast
        received), wake_ms (last input received -> planning started in the main thread),
        compute_ms (scene + plan; compute_cpu_ms: its CPU time, what it is on an idle machine),
        publish_ms (checks + plan message + publish)."""
        lat = np.asarray(st.latencies_ms)
        kv = {"ego_id": str(c.ego), "frame0": str(c.frame0), "t0_ns": str(c.t0_ns),
              "sim_time_s": f"{sim_now_s:.3f}", "mode": self.mode,
              "plans": str(st.plans), "deadline_misses": str(st.misses),
              "latency_ms": f"{latency_ms:.3f}", "compute_ms": f"{compute_ms:.3f}",
              "latency_median_ms": f"{np.median(lat):.3f}",
              "latency_p95_ms": f"{np.percentile(lat, 95):.3f}",
              "deadline_missed": str(late).lower(), "candidates": str(m),
              "forecast_wait_ms": f"{(c.forecast['rx_wall_s'] - c.trigger_wall_s) * 1e3:.3f}"
              if c.forecast is not None else "nan",
              **{k: f"{v:.3f}" for k, v in timing.items()},
              "human_likeness_last_m": repr(st.last_hl), "weights_driver_id": str(st.weights.driver_id)}
        self._publish_diag(f"drivirl_planner: cycle ego {c.ego}", kv,
                           cv.stamp_from_seconds(c.t0_s),
                           DiagnosticStatus.WARN if late else DiagnosticStatus.OK,
                           "deadline missed" if late else "ok")

    def publish_status(self) -> None:
        self.t_last_status = time.monotonic()
        sim_now = self.sched.latest_t_s
        if sim_now is None:
            return
        arr = DiagnosticArray()
        arr.header.stamp = cv.stamp_from_seconds(sim_now)
        for st in self.egos.values():
            lat = np.asarray(st.latencies_ms)
            prog = self.sched.egos[st.ego]
            kv = {"ego_id": str(st.ego), "sim_time_s": f"{sim_now:.3f}",
                  "plans": str(st.plans), "deadline_misses": str(st.misses),
                  "latency_median_ms": f"{np.median(lat):.3f}" if lat.size else "nan",
                  "latency_p95_ms": f"{np.percentile(lat, 95):.3f}" if lat.size else "nan",
                  "human_likeness_last_m": repr(st.last_hl),
                  "human_likeness_mean_m": repr(float(np.mean(st.hls))) if st.hls else "nan",
                  "stale_snapshots": str(self.sched.stale_snapshots),
                  "malformed_messages": str(self.malformed), "refused_plans": str(st.refused),
                  "state": "done" if prog.done else ("planning" if prog.seen else "waiting")}
            arr.status.append(DiagnosticStatus(
                level=DiagnosticStatus.OK if prog.seen or prog.done else DiagnosticStatus.WARN,
                name=f"drivirl_planner: status ego {st.ego}", hardware_id="drivirl",
                message=kv["state"], values=[KeyValue(key=k, value=v) for k, v in kv.items()]))
        self.pub_diag.publish(arr)

    def _publish_markers(self) -> None:
        """The last drawn cycle on /markers, unless a cycle is ready: building the markers takes
        longer than a plan (thousands of message objects), so it never delays one."""
        if self.markers_due is None or self.sched.has_ready():
            return
        c, res, plan = self.markers_due
        self.markers_due = None
        self.pub_markers.publish(self._markers(c, res, plan))

    def _markers(self, c: Cycle, res, plan: dict) -> MarkerArray:
        sc = res.scene
        return markers.plan_markers(c.ego, cv.stamp_from_seconds(c.t0_s), res.rollout.x,
                                    res.rollout.y, res.probabilities, plan["x"], plan["y"],
                                    float(sc.ego_x[0]), float(sc.ego_y[0]),
                                    float(sc.ego_length), float(sc.ego_width))

    def close(self) -> None:
        for st in self.egos.values():
            lat = np.asarray(st.latencies_ms)
            hl = f"{np.mean(st.hls):.3f} m" if st.hls else "n/a"
            med = f"{np.median(lat):.1f} ms" if lat.size else "n/a"
            print(f"[planner] ego {st.ego}: {st.plans} plans, {st.misses} deadline misses, median "
                  f"latency {med}, mean human likeness {hl}", flush=True)


def main(args=None) -> int:
    return common.run(PlannerNode, args)


if __name__ == "__main__":
    sys.exit(main())
