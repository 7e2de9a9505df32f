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
so the node always knows the newest sim time and can tell a late plan (deadline miss).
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
from geometry_msgs.msg import Point
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from drivirl_nodes.io import conversions as cv
from drivirl_nodes.ros import launch
from drivirl_nodes.pipeline import online
from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.core.errors import ConfigError, DataError
from drivirl_nodes.core.features import FEATURE_NAMES, warm_up
from drivirl_nodes.core.reward import load_weights, resolve_weights_path
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig
from drivirl_nodes.ros.nodes import common
from drivirl_msgs.msg import (CandidateSet, RewardWeights, RoadDescription, TrafficForecast,
                              TrafficSnapshot, Trajectory)

MODES = ("forecast", "log_replay")
HOW_TO_GET_WEIGHTS = ("train them with `python3 ros2_ws/drivirl.py train` (writes "
                      "config/weights/<id>.yaml and general.yaml), or quick-start with "
                      "`python3 ros2_ws/drivirl.py online --ego ID --fit-weights`")


@dataclass
class Cycle:
    ego: int
    frame0: int
    t0_s: float
    stamp: object              # builtin_interfaces/Time of the ego state
    rx_wall: float             # wall time the t0 snapshot arrived
    trigger_wall: float = 0.0  # wall time the cycle became ready
    trigger_t_s: float = 0.0   # sim time that made it ready
    forecast: dict | None = None


@dataclass
class EgoState:
    ego: int
    weights: object = None
    weights_source: str = ""
    personalized: bool = False
    seen: bool = False
    done: bool = False
    last_warn_t: float = -1e18
    plans: int = 0
    misses: int = 0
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
        self.weights_dir = Path(wdir) if wdir else launch.CONFIG / "weights"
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

        self.road = load_road(location) if location else None
        self.buffer = online.SnapshotBuffer(keep_frames=self.steps + 4 * self.period + 100)
        self.lock = threading.Condition()
        self.new_frames: deque = deque()        # (frame, rx_wall)
        self.rx_wall: dict[int, float] = {}
        self.forecasts: dict[tuple[int, int], tuple[dict, float]] = {}
        self.pending: list[Cycle] = []          # waiting for their inputs
        self.awaiting_hl: list = []             # (Cycle, PlanResult) waiting for the ego's future
        self.pending_weights: deque = deque()
        self.stale_warnings = 0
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
        if self.mode == "forecast":
            self.create_subscription(TrafficForecast, common.TOPIC_FORECAST, self.on_forecast,
                                     common.stream_qos(1000))
        self.create_subscription(TrafficSnapshot, common.TOPIC_TRAFFIC, self.on_traffic,
                                 common.stream_qos(1000))
        self.get_logger().info(
            f"planning egos {self.ego_ids} every {self.period_s:g} s ({self.mode}, {space} sampling, "
            f"{env_mode} environment, T={self.temperature:g}); weights: " +
            ", ".join(f"{e}: {s.weights_source}" for e, s in self.egos.items()))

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
            self.lock.notify()

    def _apply_weights(self, msg: RewardWeights) -> None:
        src = f"/reward_weights (driver {msg.driver_id!r})"
        try:
            w = online.check_weights(cv.weights_from_msg(msg), src)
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
    def on_road(self, msg: RoadDescription) -> None:
        road = cv.road_from_msg(msg)
        with self.lock:
            self.road = road
            self.lock.notify()
        self.get_logger().info(f"road {road.name}: {len(road.lanes)} lane bands")

    def on_traffic(self, msg: TrafficSnapshot) -> None:
        now = time.monotonic()
        try:
            snap = cv.snapshot_from_msg(msg)
        except ValueError as exc:
            self.get_logger().warning(f"ignored malformed /traffic snapshot: {exc}")
            return
        with self.lock:
            why = self.buffer.add(snap)
            if why is None:
                self.new_frames.append((snap.frame, now))
                self.rx_wall[snap.frame] = now
                self.lock.notify()
        if why is not None:
            self.stale_warnings += 1
            self.get_logger().warning(f"ignored {why}")

    def on_forecast(self, msg: TrafficForecast) -> None:
        try:
            fc = cv.forecast_from_msg(msg)
        except ValueError as exc:
            self.get_logger().warning(f"ignored malformed /forecast: {exc}")
            return
        with self.lock:
            self.forecasts[(fc["ego_id"], cv.stamp_ns(msg.header.stamp))] = (fc, time.monotonic())
            self.lock.notify()

    # ---- main loop ---------------------------------------------------------------------------
    def run(self) -> None:
        ex = SingleThreadedExecutor()
        ex.add_node(self)
        def spin_quietly() -> None:
            try:
                ex.spin()
            except Exception:  # noqa: BLE001 - shutdown (Ctrl-C) ends the executor
                pass
        spin = threading.Thread(target=spin_quietly, daemon=True)
        spin.start()
        try:
            while rclpy.ok():
                with self.lock:
                    self.lock.wait(timeout=0.1)
                    weights = list(self.pending_weights)
                    self.pending_weights.clear()
                for msg in weights:
                    self._apply_weights(msg)
                self.step()
                if time.monotonic() - self.t_last_status > self.status_period_s:
                    self.publish_status()
        finally:
            ex.shutdown(timeout_sec=1.0)
            spin.join(timeout=2.0)

    def step(self) -> None:
        """New frames -> new cycles; ready cycles -> plans; arrived futures -> human likeness."""
        with self.lock:
            frames = list(self.new_frames)
            self.new_frames.clear()
            road = self.road
        for frame, rx in frames:
            self._on_new_frame(frame, rx)
        if road is None:
            if self.pending:
                self.get_logger().warning("no /road yet (and no location parameter): waiting",
                                          throttle_duration_sec=5.0)
            return
        ready = self._ready_cycles()
        if self.skip_late and len(ready) > 1:
            latest = {}
            for c in ready:
                latest[c.ego] = c
            for c in ready:
                if latest[c.ego] is not c:
                    self.egos[c.ego].misses += 1
                    self.get_logger().warning(f"ego {c.ego}: skipped late cycle t0={c.t0_s:.1f} s")
            ready = list(latest.values())
        for c in ready:
            self._plan(c, road)
        self._human_likeness()

    def _on_new_frame(self, frame: int, rx: float) -> None:
        snap = self.buffer.get(frame)
        if snap is None:
            return
        for st in self.egos.values():
            if st.done:
                continue
            present = online.ego_in_snapshot(snap, st.ego)
            x_max = self.section_x_max_m or (self.road.length_m if self.road is not None else np.inf)
            if present:
                i = int(np.flatnonzero(snap.id == st.ego)[0])
                if snap.x[i] > x_max:   # beyond the end of the road section
                    present = False
            if present:
                st.seen = True
                if online.is_cycle_frame(frame, self.period):
                    self.pending.append(Cycle(st.ego, frame, snap.t_s, cv.stamp_from_seconds(snap.t_s), rx))
            elif st.seen:
                st.done = True
                self.get_logger().info(f"ego {st.ego} left the road section at t={snap.t_s:.1f} s "
                                       f"(frame {frame}): stops planning for it after "
                                       f"{st.plans} plans")
            elif snap.t_s - st.last_warn_t >= 10.0:
                st.last_warn_t = snap.t_s
                self.get_logger().warning(f"ego {st.ego} is not in /traffic (frame {frame}, "
                                          f"t={snap.t_s:.1f} s); waiting for it")

    def _ready_cycles(self) -> list[Cycle]:
        ready, keep = [], []
        latest = self.buffer.latest_frame
        for c in self.pending:
            if self.mode == "log_replay":
                f_end = c.frame0 + self.steps
                if latest is None or latest < f_end:
                    keep.append(c)
                    continue
                if not self.buffer.vehicle_present(c.ego, c.frame0, f_end):
                    self.get_logger().info(f"ego {c.ego}: no complete 5 s log from t0={c.t0_s:.1f} s "
                                           f"(left the road section); cycle dropped")
                    continue
                c.trigger_wall = self.rx_wall.get(f_end, time.monotonic())
                c.trigger_t_s = self.buffer.get(f_end).t_s
                ready.append(c)
            else:
                key = (c.ego, cv.stamp_ns(c.stamp))
                with self.lock:
                    got = self.forecasts.pop(key, None)
                if got is None:
                    if latest is not None and latest - c.frame0 > 2 * self.period + 50:
                        self.egos[c.ego].misses += 1
                        self.get_logger().warning(f"ego {c.ego}: no forecast for t0={c.t0_s:.1f} s; "
                                                  f"cycle dropped (deadline missed)")
                        continue
                    keep.append(c)
                    continue
                c.forecast = got[0]
                c.trigger_wall = c.rx_wall
                c.trigger_t_s = c.t0_s
                ready.append(c)
        self.pending = keep
        if latest is not None:   # forget forecasts nobody will use (older than 30 s)
            horizon_ns = int(round((self.buffer.latest_t_s - 30.0) * 1e9))
            with self.lock:
                for k in [k for k in self.forecasts if k[1] < horizon_ns]:
                    del self.forecasts[k]
        return ready

    # ---- planning ----------------------------------------------------------------------------
    def _plan(self, c: Cycle, road) -> None:
        st = self.egos[c.ego]
        t_start = time.monotonic()
        try:
            if self.mode == "log_replay":
                scene = online.log_replay_scene(self.buffer, road, c.ego, c.frame0, self.steps,
                                                self.range_m)
            else:
                scene = online.forecast_scene(self.buffer.get(c.frame0), c.ego, c.forecast, road)
            res = online.plan_scene(scene, road, st.weights, self.sampling, self.env, self.temperature)
        except (DataError, KeyError, ValueError) as exc:
            self.get_logger().warning(f"ego {c.ego}: cannot plan t0={c.t0_s:.1f} s: {exc}")
            return
        compute_ms = (time.monotonic() - t_start) * 1e3
        r = res.rollout
        w = res.weights
        msg = cv.candidates_to_msg(c.t0_s, c.ego, w.driver_id, res.temperature, scene.dt_s,
                                   res.feature_names, w.feature_scales, w.weights, res.features,
                                   res.rewards, res.probabilities, res.candidates.target_vx,
                                   res.candidates.target_y, res.candidates.lateral, r.x, r.y)
        msg.header.stamp = c.stamp
        plan = res.plan_arrays()
        traj = cv.trajectory_to_msg(c.ego, c.t0_s, scene.dt_s, **plan)
        traj.header.stamp = c.stamp
        self.pub_cands.publish(msg)
        self.pub_plan.publish(traj)
        now = time.monotonic()
        if self.markers_hz > 0 and now >= self.next_marker:   # wall-clock cap: markers are costly
            self.pub_markers.publish(self._markers(c, res, plan))
            self.next_marker = now + 1.0 / self.markers_hz
        latency_ms = (now - c.trigger_wall) * 1e3
        late = self.buffer.latest_t_s is not None and \
            self.buffer.latest_t_s >= c.trigger_t_s + self.deadline_s - 1e-6
        st.plans += 1
        st.misses += int(late)
        st.latencies_ms.append(latency_ms)
        st.compute_ms.append(compute_ms)
        if late:
            self.get_logger().warning(f"ego {c.ego}: plan t0={c.t0_s:.1f} s missed its deadline "
                                      f"(sim time already {self.buffer.latest_t_s:.1f} s)")
        if self.mode == "log_replay":
            self._report_hl(c, res, scene)
        else:
            self.awaiting_hl.append((c, res))
        self._publish_cycle_diag(c, st, latency_ms, compute_ms, late, len(res.probabilities))

    def _human_likeness(self) -> None:
        keep = []
        latest = self.buffer.latest_frame
        for c, res in self.awaiting_hl:
            if latest is None or latest < c.frame0 + res.scene.steps:
                keep.append((c, res))
                continue
            logged = online.with_logged_ego(res.scene, self.buffer)
            if logged is None:
                self.get_logger().info(f"ego {c.ego}: no complete logged future from "
                                       f"t0={c.t0_s:.1f} s; no human likeness")
                continue
            self._report_hl(c, res, logged)
        self.awaiting_hl = keep

    def _report_hl(self, c: Cycle, res, logged) -> None:
        st = self.egos[c.ego]
        hl, _ = online.plan_human_likeness(res, logged, self.top_k)
        st.last_hl = hl
        st.hls.append(hl)
        self.get_logger().info(f"ego {c.ego} t0={c.t0_s:.1f} s (frame {c.frame0}): human likeness "
                               f"{hl:.3f} m (top-{self.top_k} min FDE, {len(res.probabilities)} "
                               f"candidates, weights {res.weights.driver_id})")
        kv = {"ego_id": str(c.ego), "frame0": str(c.frame0), "t0_ns": str(cv.stamp_ns(c.stamp)),
              "human_likeness_m": repr(hl), "top_k": str(self.top_k),
              "weights_driver_id": str(res.weights.driver_id)}
        self._publish_diag(f"drivirl_planner: human likeness ego {c.ego}", kv, c.stamp)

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
                            late: bool, m: int) -> None:
        lat = np.asarray(st.latencies_ms)
        kv = {"ego_id": str(c.ego), "frame0": str(c.frame0), "t0_ns": str(cv.stamp_ns(c.stamp)),
              "sim_time_s": f"{self.buffer.latest_t_s:.3f}", "mode": self.mode,
              "plans": str(st.plans), "deadline_misses": str(st.misses),
              "latency_ms": f"{latency_ms:.3f}", "compute_ms": f"{compute_ms:.3f}",
              "latency_median_ms": f"{np.median(lat):.3f}",
              "latency_p95_ms": f"{np.percentile(lat, 95):.3f}",
              "deadline_missed": str(late).lower(), "candidates": str(m),
              "human_likeness_last_m": repr(st.last_hl), "weights_driver_id": str(st.weights.driver_id)}
        self._publish_diag(f"drivirl_planner: cycle ego {c.ego}", kv, c.stamp,
                           DiagnosticStatus.WARN if late else DiagnosticStatus.OK,
                           "deadline missed" if late else "ok")

    def publish_status(self) -> None:
        self.t_last_status = time.monotonic()
        if self.buffer.latest_t_s is None:
            return
        arr = DiagnosticArray()
        arr.header.stamp = cv.stamp_from_seconds(self.buffer.latest_t_s)
        for st in self.egos.values():
            lat = np.asarray(st.latencies_ms)
            kv = {"ego_id": str(st.ego), "sim_time_s": f"{self.buffer.latest_t_s:.3f}",
                  "plans": str(st.plans), "deadline_misses": str(st.misses),
                  "latency_median_ms": f"{np.median(lat):.3f}" if lat.size else "nan",
                  "latency_p95_ms": f"{np.percentile(lat, 95):.3f}" if lat.size else "nan",
                  "human_likeness_last_m": repr(st.last_hl),
                  "human_likeness_mean_m": repr(float(np.mean(st.hls))) if st.hls else "nan",
                  "stale_snapshots": str(self.stale_warnings),
                  "state": "done" if st.done else ("planning" if st.seen else "waiting")}
            arr.status.append(DiagnosticStatus(
                level=DiagnosticStatus.OK if st.seen or st.done else DiagnosticStatus.WARN,
                name=f"drivirl_planner: status ego {st.ego}", hardware_id="drivirl",
                message=kv["state"], values=[KeyValue(key=k, value=v) for k, v in kv.items()]))
        self.pub_diag.publish(arr)

    def _markers(self, c: Cycle, res, plan: dict) -> MarkerArray:
        r = res.rollout
        p = res.probabilities
        rel = p / max(float(p.max()), 1e-12)
        out = [Marker(action=Marker.DELETEALL, ns=f"planner_{c.ego}")]
        base = 0
        for j in range(r.n_candidates):
            m = Marker(type=Marker.LINE_STRIP, action=Marker.ADD, ns=f"planner_{c.ego}", id=base + j)
            m.header.frame_id = cv.ROAD_FRAME
            m.header.stamp = c.stamp
            m.scale.x = 0.15
            m.color = ColorRGBA(r=float(rel[j]), g=0.2, b=float(1.0 - rel[j]), a=0.3 + 0.7 * float(rel[j]))
            m.points = [Point(x=float(a), y=float(b)) for a, b in zip(r.x[j], r.y[j])]
            out.append(m)
        pl = Marker(type=Marker.LINE_STRIP, action=Marker.ADD, ns=f"planner_{c.ego}", id=base + 900)
        pl.header.frame_id, pl.header.stamp = cv.ROAD_FRAME, c.stamp
        pl.scale.x = 0.5
        pl.color = ColorRGBA(r=0.1, g=1.0, b=0.1, a=1.0)
        pl.points = [Point(x=float(a), y=float(b)) for a, b in zip(plan["x"], plan["y"])]
        ego = Marker(type=Marker.CUBE, action=Marker.ADD, ns=f"planner_{c.ego}", id=base + 901)
        ego.header = pl.header
        sc = res.scene
        ego.pose.position.x, ego.pose.position.y = float(sc.ego_x[0]), float(sc.ego_y[0])
        ego.pose.orientation.w = 1.0
        ego.scale.x, ego.scale.y, ego.scale.z = float(sc.ego_length), float(sc.ego_width), 1.5
        ego.color = ColorRGBA(r=1.0, g=0.6, b=0.0, a=1.0)
        return MarkerArray(markers=out + [pl, ego])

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
