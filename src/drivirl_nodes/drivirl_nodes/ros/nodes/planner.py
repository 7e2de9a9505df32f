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
egos without personalized weights). Closed loop: from ``<weights_dir>/driving/`` (the driving
weights ``train`` writes; ``pipeline.planning.closed_loop_weights_path``) when it exists, any
registered feature set; the log says which file drives, a warning when it is not driving weights.
Closed loop, /reward_weights (``train --publish``): driving weights are taken, the ego's own
first; paper ones never replace them (``pipeline.planning.closed_loop_offer``, one line). With
``closed_loop_weights_wait_s`` > 0 no world start is answered before driving weights came (at
most that long; then what it has drives, or exit 2 with none). Open loop ignores driving weights.

Receiving runs in an executor thread (callbacks only buffer); planning runs in the main thread,
so the node always knows the newest sim time and can tell a late plan (deadline miss). When to
plan (cycle readiness, deadlines, the snapshot buffer both threads share) is
``pipeline.scheduler``; this node converts messages, calls it and the core, and publishes.

Closed loop (``closed_loop: true``, one ego; ``drivirl.py online --closed-loop``): no /traffic
or /forecast; per ``/closed_loop/world_start`` from the replay (the simulated ego, the
overridden neighbours' carried state, the neighbours observed now; their logged window only
for the oracle) the planner asks the driver
model ``closed_loop_driver`` (any closed-loop model of ``core.drivers``; empty: the reward driver
of the loaded weights) for the period's reference, and answers on ``/planner/reference``
(ClosedLoopReference: the world start's stamp, the chosen candidate's index and probability),
with the candidates on /markers. Settings that differ from the replay's (``planner_digest``)
stop the node (exit 2).

The modes are ``pipeline.planning`` strategies; parameters become configs through
``pipeline.planner_settings``; /diagnostics content is ``io.diagnostics``.
"""
from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from drivirl_msgs.msg import (
    CandidateSet,
    ClosedLoopReference,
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

from drivirl_nodes.core.errors import ConfigError, DataError
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.io import diagnostics as diag
from drivirl_nodes.io import markers
from drivirl_nodes.paths import WEIGHTS_DIR
from drivirl_nodes.pipeline import online
from drivirl_nodes.pipeline.planner_settings import PlannerSettings
from drivirl_nodes.pipeline.planning import (
    AUTO_DRIVER,
    ClosedLoopStrategy,
    EgoState,
    OpenLoopStrategy,
    PlanOutput,
    WeightsWait,
    WorldStartRequest,
    checked_weights,
    closed_loop_weights_note,
    fitted_for_driving,
    offer_weights,
    road_named,
    scored_names,
    swap_weights,
    topic_source,
    warm_up,
    weights_targets,
)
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


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("drivirl_planner")
        p = self.declare_parameter
        self.ego_ids = [int(v) for v in p("ego_ids", [0]).value if int(v) != 0]
        self.period_s = float(p("period_s", 1.0).value)
        self.mode = str(p("environment_mode", "forecast").value).replace("-", "_")
        wdir = str(p("weights_dir", "").value)
        self.weights_dir = Path(wdir) if wdir else WEIGHTS_DIR
        self.settings = PlannerSettings(
            str(p("sampling", "clean").value), str(p("environment", "clean").value),
            temperature=float(p("temperature", 1.0).value),
            horizon_s=float(p("horizon_s", 5.0).value),
            speed_offsets_mps=tuple(float(v) for v in p("speed_offsets_mps", [0.0]).value),
            lateral_noise_std_m=float(p("lateral_noise_std_m", -1.0).value),
            neighbour_range_m=float(p("neighbour_range_m", 50.0).value))
        self.top_k = int(p("hl_top_k", 3).value)
        self.skip_late = bool(p("skip_late_cycles", False).value)
        self.status_period_s = float(p("status_period_s", 1.0).value)
        location = str(p("location", "").value)
        self.section_x_max_m = float(p("section_x_max_m", 0.0).value)
        self.markers_hz = float(p("markers_hz", 2.0).value)
        self.next_marker = 0.0
        self.markers_due: PlanOutput | None = None   # the output to draw on /markers
        self.closed_loop = bool(p("closed_loop", False).value)
        cl_selection = str(p("closed_loop_selection", "most_probable").value)
        cl_seed = int(p("closed_loop_seed", 0).value)
        cl_driver = str(p("closed_loop_driver", AUTO_DRIVER).value)
        self.weights_wait_s = float(p("closed_loop_weights_wait_s", 0.0).value)

        if self.mode not in MODES:
            raise ConfigError(f"unknown environment_mode {self.mode!r} (forecast | log_replay)",
                              path="planner parameters", field="environment_mode")
        self.sampling = self.settings.sampling_config()
        self.env = self.settings.environment_config()
        # kernels compiled/loaded now, not at the 1st plan
        self.get_logger().info(warm_up(driving=self.closed_loop))
        self.steps = self.sampling.steps
        self.period = online.period_frames(self.period_s)
        self.deadline_s = float(p("deadline_s", 0.0).value) or self.period_s

        if not self.ego_ids:
            raise ConfigError("no ego vehicle ids", path="planner parameters", field="ego_ids")
        self.egos = {e: EgoState(e) for e in self.ego_ids}
        wait = self.closed_loop and self.weights_wait_s > 0
        for st in self.egos.values():
            try:
                st.load_file_weights(self.weights_dir, cl_driver if self.closed_loop else None)
            except ConfigError:
                if not wait:
                    raise
                self.get_logger().info(f"ego {st.ego}: no weights in {self.weights_dir}; "
                                       f"waits up to {self.weights_wait_s:g} s for "
                                       f"{common.TOPIC_WEIGHTS}")
                continue
            if self.closed_loop:
                warn, line = closed_loop_weights_note(st.weights, st.weights_source, cl_driver)
                (self.get_logger().warning if warn else self.get_logger().info)(
                    f"ego {st.ego} {line}")

        road = road_named(location) if location else None
        self.sched = PlanningScheduler(
            SchedulerConfig(EnvironmentSource(self.mode), self.period, self.steps, self.deadline_s,
                            self.skip_late, self.section_x_max_m),
            self.ego_ids, road)
        self.open_loop = OpenLoopStrategy(self.sampling, self.env, self.settings.temperature,
                                          self.settings.neighbour_range_m, road)
        self.lock = threading.Condition()       # wakes the main loop; guards pending_weights
        # set (with the lock) by the callbacks that may make work: a wake-up that comes while
        # the main loop is busy is kept, not lost (it used to wait out the 0.1 s timeout)
        self.woken = False
        self.pending_weights: list = []
        self.malformed = 0                      # received messages refused by validation
        self.warn_throttle = online.WarningThrottle(1.0)
        self.t_last_status = 0.0

        qos = common.stream_qos()
        self.pub_cands = self.create_publisher(CandidateSet, common.TOPIC_CANDIDATES, qos)
        self.pub_plan = self.create_publisher(Trajectory, common.TOPIC_PLAN, qos)
        self.pub_markers = self.create_publisher(MarkerArray, common.TOPIC_MARKERS, common.stream_qos(10))
        self.pub_diag = self.create_publisher(diag.DiagnosticArray, common.TOPIC_DIAGNOSTICS, qos)
        self.create_subscription(RoadDescription, common.TOPIC_ROAD, self.on_road, common.latched_qos())
        # depth > 1: the trainer latches per driver its paper, driving and shrunk driving
        # weights plus the two general sets (125 for the I-80 minute's 41 drivers)
        self.create_subscription(RewardWeights, common.TOPIC_WEIGHTS, self.on_weights,
                                 common.latched_qos(depth=1000))
        if self.closed_loop:
            self._init_closed_loop(cl_selection, cl_seed, cl_driver, road)
        elif self.mode == "forecast":
            self.create_subscription(TrafficForecast, common.TOPIC_FORECAST, self.on_forecast,
                                     common.forecast_qos(1000))
        if not self.closed_loop:
            self.create_subscription(TrafficSnapshot, common.TOPIC_TRAFFIC, self.on_traffic,
                                     common.stream_qos(1000))
        s = self.settings
        self.get_logger().info(
            f"planning egos {self.ego_ids} every {self.period_s:g} s "
            f"({'closed loop, driver ' + (cl_driver or 'reward') if self.closed_loop else self.mode}"
            f", {s.sampling} sampling, {s.environment} environment, T={s.temperature:g}); "
            "weights: " + ", ".join(f"{e}: {st.weights_source or 'from ' + common.TOPIC_WEIGHTS}"
                                    for e, st in self.egos.items()))

    # ---- closed loop -------------------------------------------------------------------------
    def _init_closed_loop(self, selection: str, seed: int, driver: str, road) -> None:
        if len(self.ego_ids) != 1:
            raise ConfigError(f"closed loop drives one ego, got {self.ego_ids}",
                              path="planner parameters", field="ego_ids")
        cfg = self.settings.closed_loop_config(period_s=self.period_s, selection=selection,
                                               seed=seed)
        self.cl = ClosedLoopStrategy(cfg, driver, road)
        self.cl_digest = self.cl.digest
        self.cl_pending: list = []
        self.cl_last_stamp: int | None = None       # the stamp answered last
        # answer no world start before driving weights came (closed_loop_weights_wait_s)
        self.cl_wait = WeightsWait(time.monotonic() + self.weights_wait_s, self.weights_wait_s
                                   ) if self.weights_wait_s > 0 else WeightsWait(None, 0.0)
        # latched, depth 1: a replay matched late still gets the answer; a replay of a later
        # run never gets more than the last one (its stamps are the periods' frames)
        self.pub_reference = self.create_publisher(ClosedLoopReference, common.TOPIC_REFERENCE,
                                                   common.latched_qos())
        self.create_subscription(WorldStart, common.TOPIC_WORLD_START, self.on_world_start,
                                 common.latched_qos())

    def on_world_start(self, msg: WorldStart) -> None:
        with self.lock:
            self.cl_pending.append(msg)
            self._wake()

    def _closed_loop_step(self) -> None:
        """Each pending world start -> the reference of that period on /planner/reference."""
        if self.sched.road is None or not self._closed_loop_weights_ready():
            return
        self.cl.road = self.sched.road
        with self.lock:
            pending, self.cl_pending = self.cl_pending, []
        for msg in pending:
            t0 = time.monotonic()
            key = cv.stamp_ns(msg.header.stamp)
            if key == self.cl_last_stamp:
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
            if self.cl.gap(start.period):
                self.get_logger().error(f"closed loop: period {start.period} after "
                                        f"{self.cl.last_period}: a sampled selection will "
                                        "differ from the offline run")
            try:
                out = self.cl.plan(WorldStartRequest(start, log), st.weights, st.personalized)
            except (DataError, ValueError, IndexError, ArithmeticError) as exc:
                self.get_logger().error(f"ego {start.ego_id}: cannot plan closed-loop period "
                                        f"{start.period}: {exc}")
                continue
            bad = out.first_nonfinite()
            if bad is not None:
                st.refused += 1      # never publish NaN: the replay stops loudly on its timeout
                self.get_logger().error(f"ego {start.ego_id}: closed-loop period {start.period}:"
                                        f" non-finite {bad} not published")
                continue
            self.pub_reference.publish(cv.reference_to_msg(msg.header.stamp, start.ego_id,
                                                           out.dt_s, out.x, out.y, out.chosen,
                                                           out.probability))
            self.cl_last_stamp = key
            st.plans += 1
            st.latencies_ms.append((time.monotonic() - t0) * 1e3)
            t_s = cv.seconds_from_stamp(msg.header.stamp)
            self._due_markers(out, t_s)
            kv = diag.closed_loop_values(st.ego, t_s, start.period, st.plans, st.latencies_ms,
                                         st.refused, self.malformed, st.weights.driver_id,
                                         out.driver, out.chosen, out.probability)
            self._publish_diag(f"drivirl_planner: status ego {st.ego}", kv,
                               cv.stamp_from_seconds(t_s))

    def _closed_loop_weights_ready(self) -> bool:
        """False while waiting for driving weights (``closed_loop_weights_wait_s``)."""
        lines = self.cl_wait.ready(self.egos, time.monotonic(), self.weights_dir)
        for line in lines or ():
            self.get_logger().warning(line)
        return lines is not None

    # ---- weights -----------------------------------------------------------------------------
    def on_weights(self, msg: RewardWeights) -> None:
        with self.lock:
            self.pending_weights.append(msg)
            self._wake()

    def _apply_weights(self, msg: RewardWeights) -> None:
        src = f"/reward_weights (driver {msg.driver_id!r})"
        try:
            w = cv.weights_from_msg(msg)
            if not self.closed_loop and fitted_for_driving(w):
                if weights_targets(self.egos, w):   # open loop scores the paper's eight
                    self.get_logger().info(f"{topic_source(w)}: driving weights, not for "
                                           "the open-loop planner; ignored")
                return
            w = checked_weights(w, src, scored_names(self.cl.driver if self.closed_loop
                                                     else None))
        except (ConfigError, ValueError) as exc:
            self.get_logger().error(f"ignored weights message: {exc}")
            return
        src = topic_source(w)
        if self.closed_loop:
            self._offer_weights(w, src)
            return
        targets = weights_targets(self.egos, w)
        if not targets:
            self.get_logger().debug(f"weights for driver {w.driver_id!r}: not an ego here, ignored")
            return
        swap_weights(targets, w, src)
        for st in targets:
            self.get_logger().info(f"ego {st.ego}: weights swapped to {src}")

    def _offer_weights(self, w, src: str) -> None:
        """Closed loop: received weights taken or refused per ego, one line each."""
        lines = offer_weights(self.egos, w, src, self.cl.driver)
        for warn, line in lines:     # one call site per severity (rclpy's loggers insist)
            if warn:
                self.get_logger().warning(line)
            else:
                self.get_logger().info(line)
        if not lines:
            self.get_logger().debug(f"{src}: not for an ego or driver here, ignored")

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
        fc = fc.received(time.monotonic())   # for the cycle's forecast_wait_ms diagnostic
        self.sched.add_forecast(fc.ego_id, cv.stamp_ns(msg.header.stamp), fc)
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
        self.open_loop.road = road
        try:
            out = self.open_loop.plan(c, st.weights, st.personalized)
        except (DataError, KeyError, ValueError, IndexError, ArithmeticError) as exc:
            self.get_logger().warning(f"ego {c.ego}: cannot plan t0={c.t0_s:.1f} s: {exc}")
            return
        res = out.result
        compute_ms = (time.monotonic() - t_start) * 1e3
        compute_cpu_ms = (time.thread_time() - cpu_start) * 1e3
        bad = out.first_nonfinite()
        if bad is not None:      # never publish NaN/inf: the cycle is refused, loudly
            st.refused += 1
            self.get_logger().warning(f"ego {c.ego}: plan t0={c.t0_s:.1f} s not published: "
                                      f"non-finite values in field {bad!r} (weights "
                                      f"{st.weights_source})", throttle_duration_sec=1.0)
            return
        stamp = cv.stamp_from_seconds(c.t0_s)
        traj = cv.trajectory_to_msg(c.ego, c.t0_s, out.dt_s, **res.plan_arrays())
        traj.header.stamp = stamp
        self.pub_plan.publish(traj)    # first: everything else of the cycle comes after it
        now, now_unix = time.monotonic(), time.time()   # the plan is out: the end of the latency
        r, w = res.rollout, res.weights
        msg = cv.candidates_to_msg(c.t0_s, c.ego, w.driver_id, res.temperature, out.dt_s,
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
        self._due_markers(out, c.t0_s)
        st.plans += 1
        st.misses += int(late)
        st.latencies_ms.append(latency_ms)
        st.compute_ms.append(compute_ms)
        if late:
            self.get_logger().warning(f"ego {c.ego}: plan t0={c.t0_s:.1f} s missed its deadline "
                                      f"(sim time already {sim_now:.1f} s)")
        if c.tracks is not None:   # log_replay: the scene holds the logged future already
            self._report_hl(c, res, out.scene)
        else:
            self.sched.await_future(c, res, res.scene)
        wait = (c.forecast.rx_wall_s - c.trigger_wall_s) * 1e3 if c.forecast is not None \
            else float("nan")
        kv = diag.cycle_values(c.ego, c.frame0, c.t0_ns, sim_now, self.mode, st.plans, st.misses,
                               latency_ms, compute_ms, st.latencies_ms, late,
                               len(res.probabilities), wait, timing, st.last_hl,
                               st.weights.driver_id)
        self._publish_diag(f"drivirl_planner: cycle ego {c.ego}", kv, stamp,
                           diag.WARN if late else diag.OK, "deadline missed" if late else "ok")

    @staticmethod
    def _ready_wall(c: Cycle) -> float:
        """When the cycle's last input arrived [monotonic s]: its forecast (forecast mode) or
        the snapshot that completed its scene (log_replay)."""
        if c.forecast is None:
            return c.trigger_wall_s
        return max(c.forecast.rx_wall_s, c.rx_wall_s)   # a forecast may beat its snapshot

    def _report_hl(self, c: Cycle, res, logged) -> None:
        st = self.egos[c.ego]
        hl, _ = online.plan_human_likeness(res, logged, self.top_k)
        st.last_hl = hl
        st.hls.append(hl)
        self.get_logger().info(f"ego {c.ego} t0={c.t0_s:.1f} s (frame {c.frame0}): human likeness "
                               f"{hl:.3f} m (top-{self.top_k} min FDE, {len(res.probabilities)} "
                               f"candidates, weights {res.weights.driver_id})")
        kv = {**diag.human_likeness_values(c.ego, c.frame0, c.t0_ns, hl, self.top_k,
                                           res.weights.driver_id),
              **online.weights_diag(res.weights)}
        self._publish_diag(f"drivirl_planner: human likeness ego {c.ego}", kv,
                           cv.stamp_from_seconds(c.t0_s))

    # ---- outputs -----------------------------------------------------------------------------
    def _publish_diag(self, name: str, values: dict, stamp, level=diag.OK,
                      message: str = "") -> None:
        self.pub_diag.publish(diag.array(stamp, [diag.status(name, values, level, message)]))

    def publish_status(self) -> None:
        self.t_last_status = time.monotonic()
        sim_now = self.sched.latest_t_s
        if sim_now is None:
            return
        statuses = []
        for st in self.egos.values():
            prog = self.sched.egos[st.ego]
            state = "done" if prog.done else ("planning" if prog.seen else "waiting")
            kv = diag.status_values(st.ego, sim_now, st.plans, st.misses, st.latencies_ms,
                                    st.last_hl, st.hls, self.sched.stale_snapshots,
                                    self.malformed, st.refused, state)
            statuses.append(diag.status(f"drivirl_planner: status ego {st.ego}", kv,
                                        diag.OK if prog.seen or prog.done else diag.WARN, state))
        self.pub_diag.publish(diag.array(cv.stamp_from_seconds(sim_now), statuses))

    def _due_markers(self, out: PlanOutput, t0_s: float) -> None:
        """Keep ``out`` for /markers, at most ``markers_hz`` (wall clock: markers are costly)."""
        now = time.monotonic()
        if self.markers_hz > 0 and now >= self.next_marker:
            self.markers_due = out
            self.next_marker = now + 1.0 / self.markers_hz
        self.markers_t0_s = t0_s

    def _publish_markers(self) -> None:
        """The last drawn cycle on /markers, unless a cycle is ready: building the markers takes
        longer than a plan (thousands of message objects), so it never delays one."""
        if self.markers_due is None or (not self.closed_loop and self.sched.has_ready()):
            return
        out, self.markers_due = self.markers_due, None
        sc = out.scene
        self.pub_markers.publish(markers.plan_markers(
            out.ego_id, cv.stamp_from_seconds(self.markers_t0_s), out.candidates_x,
            out.candidates_y, out.probabilities, out.x, out.y, float(sc.ego_x[0]),
            float(sc.ego_y[0]), float(sc.ego_length), float(sc.ego_width)))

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
