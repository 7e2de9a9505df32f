"""Replay node: publishes a traffic source as /traffic (TrafficSnapshot per 0.1 s frame), /clock
and /markers.

Parameters (config/replay.yaml): source ('' = embedded synthetic default), location, start_offset_s,
duration_s (0 = to the end), vehicle_ids ([] = all), rate (1.0 real time, >1 faster, 0 = as fast
as the subscribers acknowledge), loop, passes (with loop; 0 = endless), wait_for_subscribers,
markers_hz (wall-clock cap), marker_ego_ids (drawn as egos), synthetic_seed, progress_period_s,
ack_window (frames), stall_timeout_s.

Flow control, so nothing is lost at any rate: when a recorder is attached (``/recorder/written``
has a publisher) the replay never runs more than ``ack_window`` frames ahead of the last frame
the recorder has written to its bag; rate 0 means "as fast as the recorder writes". Without a
recorder, rate 0 waits for the DDS acks of every subscriber each ``queue_depth / 2`` messages.
A recorder that stops acknowledging for ``stall_timeout_s`` stops the replay loudly (exit 3,
``RecorderLost``) instead of publishing into the void. The latched ``/replay/status`` tells the
recorder how many frames were published, so the bag records it.

Closed loop (``closed_loop_ego`` != 0, ``drivirl.py online --closed-loop``): the replay owns a
``core.closed_loop.ClosedLoopSim`` of that ego and runs it in lockstep with the planner: per
period it publishes ``/closed_loop/world_start`` (the simulated ego, the overridden neighbours'
carried state, the neighbours observed now: their logged window only with
``closed_loop_log_window``, for a driver that reads it, the oracle), waits for the planner's
reference on ``/planner/reference`` (same stamp; ``closed_loop_reference_timeout_s`` without
one, or a malformed one: exit 3, never a silent fall-back to the log), executes it and publishes the
period's frames on /traffic and /clock with the *simulated* ego and reacting neighbours. The
logged ego is never published. Parameters ``closed_loop_*`` (period_s, max_duration_s,
temperature, selection, seed, sampling, environment, neighbour_range_m) must match the
planner's (checked through ``planner_digest``).
"""
from __future__ import annotations

import dataclasses
import signal
import sys
import time

import numpy as np
import rclpy
from drivirl_msgs.msg import ClosedLoopReference, RoadDescription, TrafficSnapshot, WorldStart
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Int64, String
from visualization_msgs.msg import MarkerArray

from drivirl_nodes.core.closed_loop import ClosedLoopSim, Reference, planner_digest
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.road import load_road
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.io import markers
from drivirl_nodes.pipeline import sources
from drivirl_nodes.pipeline.planner_settings import PlannerSettings
from drivirl_nodes.ros.nodes import common


class RecorderLost(RuntimeError):
    """The attached recorder stopped acknowledging: the replay stops rather than lose frames."""


class ClosedLoopStopped(RuntimeError):
    """Closed loop: no (valid) reference from the planner in time, or a non-finite simulated
    state; the run stops rather than continue on the log or publish NaN."""


class ReplayNode(Node):
    """Streams one source; ``run()`` is the publishing loop (returns at the end unless loop)."""

    def __init__(self) -> None:
        super().__init__("drivirl_replay")
        p = self.declare_parameter
        self.source_path = p("source", "").value
        self.location = p("location", "").value
        self.start_offset_s = float(p("start_offset_s", 0.0).value)
        self.duration_s = float(p("duration_s", 0.0).value)
        self.vehicle_ids = [int(v) for v in p("vehicle_ids", [0]).value if int(v) != 0]
        self.rate = float(p("rate", 1.0).value)
        if not self.rate >= 0:  # also NaN; a negative rate would stream without flow control
            raise ConfigError(f"rate must be >= 0 (0 = as fast as acknowledged), got {self.rate:g}")
        self.loop = bool(p("loop", False).value)
        self.passes = int(p("passes", 0).value)    # with loop: stop after this many (0 = never)
        self.wait_for_subscribers = int(p("wait_for_subscribers", 0).value)
        self.wait_timeout_s = float(p("wait_timeout_s", 30.0).value)
        self.markers_hz = float(p("markers_hz", 10.0).value)
        self.marker_ego_ids = [int(v) for v in p("marker_ego_ids", [0]).value if int(v) != 0]
        self.seed = int(p("synthetic_seed", 0).value)
        self.progress_period_s = float(p("progress_period_s", 5.0).value)
        self.queue_depth = int(p("queue_depth", 1000).value)
        self.dds_ack_window = max(1, self.queue_depth // 2)
        self.ack_window = int(p("ack_window", 100).value)
        self.stall_timeout_s = float(p("stall_timeout_s", 10.0).value)
        if not 1 <= self.ack_window < self.queue_depth:
            raise ConfigError(f"ack_window must be in 1..queue_depth-1 ({self.queue_depth - 1}), "
                              f"got {self.ack_window}")

        self.smoothing = sources.parse_smoothing(p("smoothing", "centred").value)
        road_file = self.location if self.location.endswith((".yaml", ".yml")) else ""
        src = sources.load_source(self.source_path or None,
                                  None if road_file else (self.location or None),
                                  seed=self.seed, smoothing=self.smoothing)
        if road_file:   # a road description file (e.g. the tiled benchmark file's road)
            src = dataclasses.replace(src, road=load_road(road_file))
        tracks = sources.select(src.tracks, start_offset_s=self.start_offset_s,
                                duration_s=self.duration_s, vehicle_ids=self.vehicle_ids or None)
        self.road = src.road
        self.label = src.label
        self.snapshots = cv.snapshots_from_tracks(tracks)
        self.messages = [cv.snapshot_to_msg(s) for s in self.snapshots]
        self.dt_s = tracks.dt_s
        qos = common.stream_qos(self.queue_depth)
        self.pub_traffic = self.create_publisher(TrafficSnapshot, common.TOPIC_TRAFFIC, qos)
        self.pub_clock = self.create_publisher(Clock, common.TOPIC_CLOCK, qos)
        self.pub_status = self.create_publisher(String, common.TOPIC_REPLAY_STATUS,
                                                common.latched_qos())
        self.written = None          # last frame the recorder wrote to its bag
        self.recorder_attached = False
        self.create_subscription(Int64, common.TOPIC_RECORDER_WRITTEN, self._on_written,
                                 common.stream_qos(10))
        self.pub_markers = self.create_publisher(MarkerArray, common.TOPIC_MARKERS, common.stream_qos(10))
        self.pub_road = self.create_publisher(RoadDescription, common.TOPIC_ROAD, common.latched_qos())
        t0 = self.snapshots[0].t_s if self.snapshots else 0.0
        self.pub_road.publish(cv.road_to_msg(self.road, t0))
        n_veh = len(np.unique(tracks.vehicle_id))
        tag = "SYNTHETIC traffic (not NGSIM)" if src.synthetic else "real traffic"
        self.get_logger().info(
            f"replaying {tag}: {self.label}; {len(self.messages)} frames, {n_veh} vehicles, "
            f"{len(self.messages) * self.dt_s:.1f} s at rate {self.rate:g}")
        self.published = 0
        self.tracks = tracks
        self.sim = None
        ego = int(p("closed_loop_ego", 0).value)
        if ego:
            self._init_closed_loop(ego)

    def _init_closed_loop(self, ego: int) -> None:
        p = self.declare_parameter
        settings = PlannerSettings(
            str(p("closed_loop_sampling", "clean").value),
            str(p("closed_loop_environment", "clean").value),
            temperature=float(p("closed_loop_temperature", 1.0).value),
            neighbour_range_m=float(p("closed_loop_neighbour_range_m", 50.0).value))
        cfg = settings.closed_loop_config(
            period_s=float(p("closed_loop_period_s", 1.0).value),
            max_duration_s=float(p("closed_loop_max_duration_s", 70.0).value),
            selection=str(p("closed_loop_selection", "most_probable").value),
            seed=int(p("closed_loop_seed", 0).value))
        self.reference_timeout_s = float(p("closed_loop_reference_timeout_s", 60.0).value)
        if ego not in set(np.unique(self.tracks.vehicle_id).tolist()):
            raise ConfigError(f"closed-loop ego {ego} is not in the replayed window of "
                              f"{self.label}", field="closed_loop_ego")
        self.sim = ClosedLoopSim(self.tracks, self.road, ego, cfg, driver="ros")
        # the neighbours' logged future goes out only to a driver that reads it (the oracle)
        self.log_window = bool(p("closed_loop_log_window", False).value)
        self.digest = planner_digest(cfg, self.log_window)
        self.references: dict[int, ClosedLoopReference] = {}
        self.pub_world = self.create_publisher(WorldStart, common.TOPIC_WORLD_START,
                                               common.latched_qos())
        self.create_subscription(ClosedLoopReference, common.TOPIC_REFERENCE, self._on_reference,
                                 common.latched_qos(depth=10))
        self.get_logger().info(
            f"CLOSED LOOP: ego {ego} is driven by the planner from frame {self.sim.f0} for "
            f"{self.sim.T * self.dt_s:.1f} s (period {cfg.period_s:g} s, settings "
            f"{self.digest}); its logged states are not published")

    def _on_reference(self, msg: ClosedLoopReference) -> None:
        self.references[cv.stamp_ns(msg.header.stamp)] = msg

    # ---- loop --------------------------------------------------------------------------------
    def _wait_for_subscribers(self) -> None:
        if self.wait_for_subscribers <= 0:
            return
        t_end = time.monotonic() + self.wait_timeout_s
        while self.pub_traffic.get_subscription_count() < self.wait_for_subscribers:
            self._check_stop()
            if time.monotonic() > t_end:
                self.get_logger().warning(
                    f"only {self.pub_traffic.get_subscription_count()} of "
                    f"{self.wait_for_subscribers} subscribers after {self.wait_timeout_s} s; starting")
                return
            rclpy.spin_once(self, timeout_sec=0.05)
        time.sleep(0.3)  # let reliable matching settle both ways

    def _on_written(self, msg: Int64) -> None:
        self.written = int(msg.data)

    def _written(self) -> int:
        """Last frame the recorder wrote; before its first ack, the frame before the stream."""
        if self.written is not None:
            return self.written
        if self.sim is not None:                   # closed loop: the stream starts at the run's
            return self.sim.f0 - 1
        return (self.messages[0].frame - 1) if self.messages else -1

    def _check_recorder(self) -> None:
        if not self.recorder_attached and self.count_publishers(common.TOPIC_RECORDER_WRITTEN):
            self.recorder_attached = True
            self.get_logger().info("recorder attached: pacing by the frames it has written "
                                   f"(window {self.ack_window} frames)")

    def _wait_written(self, frame: int, window: int) -> float:
        """Block until the recorder has written ``frame - window``; returns the s waited.
        RecorderLost when it makes no progress for ``stall_timeout_s``."""
        rclpy.spin_once(self, timeout_sec=0.0)
        if self._written() >= frame - window:
            return 0.0
        t0 = last_progress = time.monotonic()
        seen = self.written
        while self._written() < frame - window:
            self._check_stop()
            rclpy.spin_once(self, timeout_sec=0.02)
            now = time.monotonic()
            if self.written != seen:
                seen, last_progress = self.written, now
            elif now - last_progress > self.stall_timeout_s:
                alive = self.count_publishers(common.TOPIC_RECORDER_WRITTEN) > 0
                raise RecorderLost(
                    f"the recorder {'stopped acknowledging' if alive else 'is gone'}: no frame "
                    f"written for {self.stall_timeout_s:g} s (last written frame "
                    f"{self.written}, {self.published} published); replay stopped, the bag is "
                    "incomplete")
        return time.monotonic() - t0

    def _dds_acked(self) -> None:
        """Rate 0 without a recorder: every subscriber's DDS ack, checked."""
        if not self.pub_traffic.wait_for_all_acked(rclpy.duration.Duration(seconds=10.0)):
            self.get_logger().warning(
                f"/traffic not acknowledged by every subscriber within 10 s after "
                f"{self.published} frames: a subscriber is slow or gone; it may lose frames")

    def _status(self, state: str) -> None:
        last = self.messages[-1].frame if self.messages else -1
        extra = getattr(self, "closed_loop_summary", "")
        self.pub_status.publish(String(data=f"state={state} published={self.published} "
                                            f"last_frame={last}" + (f" {extra}" if extra else "")))

    def _on_signal(self, _sig, _frame) -> None:
        self.stop_requested = True

    def _check_stop(self) -> None:
        """SIGINT/SIGTERM while streaming: a flag, turned into KeyboardInterrupt here, in our
        own loop (raised from the handler it could land in a finalizer, which swallows it)."""
        if self.stop_requested:
            raise KeyboardInterrupt

    def run(self) -> None:
        self.stop_requested = False
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)
        self._wait_for_subscribers()
        self._check_recorder()
        self._status("started")
        if self.sim is not None:
            self._run_closed_loop()
            self._finish(self.sim.f0 + self.sim.k)
            return
        n_pass = 0
        while True:
            self._play_once(n_pass)
            if not self.loop:
                break
            n_pass += 1
            if self.passes and n_pass >= self.passes:
                break
        self.get_logger().info(f"streaming ended: {self.published} snapshots published")
        self._finish(self.messages[-1].frame if self.messages else None)

    def close(self) -> None:
        """On the way out (Ctrl-C or SIGTERM included): the final published count on the
        latched status, so the recorder's bag says how many frames were sent."""
        if getattr(self, "_finished", False) or not hasattr(self, "pub_status"):
            return
        self._status("stopped")
        self.pub_status.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))

    def _finish(self, last_frame: int | None) -> None:
        """Status 'finished', then wait until the recorder has written ``last_frame``."""
        self._status("finished")
        if self.recorder_attached and last_frame is not None:
            self._wait_written(last_frame, 0)
            self.get_logger().info(f"recorder wrote every frame (up to {self.written})")
        self.pub_traffic.wait_for_all_acked(rclpy.duration.Duration(seconds=10.0))
        self.pub_status.wait_for_all_acked(rclpy.duration.Duration(seconds=5.0))
        self._finished = True
        self.get_logger().info(f"replay finished: {self.published} snapshots published")

    def _sleep_spinning(self, until: float) -> None:
        """Wait until the monotonic time ``until`` while serving the node's callbacks (its
        parameter services answer while it streams)."""
        while True:
            self._check_stop()
            left = until - time.monotonic()
            if left <= 0:
                return
            rclpy.spin_once(self, timeout_sec=min(left, 0.1))

    def _pace(self, i: int, frame: int, t_start: float, period: float) -> float:
        """Wait for the wall clock (fixed rate) and for the recorder (window); s held back.
        The node's callbacks (parameter services) are served meanwhile, or every 50 frames
        when it does not wait at all."""
        self._check_stop()
        if period:
            self._sleep_spinning(t_start + i * period)
        elif i % 50 == 0:
            rclpy.spin_once(self, timeout_sec=0.0)
        if self.recorder_attached:
            return self._wait_written(frame, self.ack_window)
        if self.rate == 0 and self.published and self.published % self.dds_ack_window == 0:
            self._dds_acked()
        return 0.0

    def _play_once(self, n_pass: int = 0) -> None:
        """One pass over the frames. Looped passes continue time and frame numbers (each pass
        shifted by the window's length), so /clock never jumps back and consumers that reject
        stale frames keep working."""
        period = self.dt_s / self.rate if self.rate > 0 else 0.0
        if n_pass and self.messages:
            span = self.snapshots[-1].frame - self.snapshots[0].frame + 1
            for s, msg in zip(self.snapshots, self.messages):
                msg.frame = s.frame + n_pass * span
                msg.header.stamp = cv.stamp_from_seconds(s.t_s + n_pass * span * self.dt_s)
        self.get_logger().info("streaming started")
        t_start = time.monotonic()
        next_marker = 0.0
        next_log = t_start + self.progress_period_s
        next_check = t_start + 1.0
        held = 0.0
        n = len(self.messages)
        for i, msg in enumerate(self.messages):
            held += self._pace(i, msg.frame, t_start, period)
            stamp = msg.header.stamp
            self.pub_clock.publish(Clock(clock=stamp))
            self.pub_traffic.publish(msg)
            self.published += 1
            now = time.monotonic()
            if now >= next_check:
                self._check_recorder()
                next_check = now + 1.0
            if self.markers_hz > 0 and now >= next_marker:
                self.pub_markers.publish(markers.traffic_markers(
                    self.snapshots[i], self.road, stamp, self.marker_ego_ids))
                next_marker = now + 1.0 / self.markers_hz
            if now >= next_log:
                el = now - t_start
                slow = f"; held back {held:.1f} s by the recorder" if period and held > 0.5 else ""
                self.get_logger().info(
                    f"frame {i + 1}/{n} sim t={(i + 1) * self.dt_s:.1f} s, "
                    f"{(i + 1) / el:.0f} frames/s ({(i + 1) * self.dt_s / el:.1f}x real time)"
                    + slow)
                next_log = now + self.progress_period_s

    # ---- closed loop -------------------------------------------------------------------------
    def _wait_for_planner(self) -> None:
        """The planner's world-start subscription and reference publisher must be matched, and
        an attached recorder's subscriptions of both topics too, so that the bag holds every
        world start and reference (both are latched with depth 1: a late reader gets only the
        last one)."""
        t_end = time.monotonic() + self.wait_timeout_s
        self._check_recorder()
        rec = int(self.recorder_attached)
        while not (self.pub_world.get_subscription_count() >= 1 + rec
                   and self.count_publishers(common.TOPIC_REFERENCE) >= 1
                   and self.count_subscribers(common.TOPIC_REFERENCE) >= 1 + rec):
            self._check_stop()
            if time.monotonic() > t_end:
                raise ClosedLoopStopped(
                    f"no planner in closed-loop mode after {self.wait_timeout_s:g} s (no "
                    f"subscriber of {common.TOPIC_WORLD_START} or publisher of "
                    f"{common.TOPIC_REFERENCE}); nothing published")
            rclpy.spin_once(self, timeout_sec=0.05)

    def _await_reference(self, stamp_ns: int, what: str) -> dict:
        """The planner's reference for the period stamped ``stamp_ns`` (validated)."""
        t_end = time.monotonic() + self.reference_timeout_s
        while stamp_ns not in self.references:
            self._check_stop()
            if time.monotonic() > t_end:
                alive = self.count_publishers(common.TOPIC_REFERENCE) > 0
                raise ClosedLoopStopped(
                    f"no /planner/reference for {what} within {self.reference_timeout_s:g} s "
                    f"(planner {'alive but silent' if alive else 'gone'}); closed loop stopped "
                    f"after {self.published} frames, not continued on the log")
            rclpy.spin_once(self, timeout_sec=0.02)
        msg = self.references.pop(stamp_ns)
        try:
            ref = cv.reference_from_msg(msg, self.sim.cfg.sampling.steps)
        except ValueError as exc:
            raise ClosedLoopStopped(f"malformed /planner/reference for {what}: {exc}") from None
        if ref["vehicle_id"] != self.sim.world.ego_id:
            raise ClosedLoopStopped(f"/planner/reference for {what} is for vehicle "
                                    f"{ref['vehicle_id']}, not ego {self.sim.world.ego_id}")
        return ref

    def _run_closed_loop(self) -> None:
        sim, t = self.sim, self.sim.tracks     # the rows the stepper drives (body headings)
        first = self.snapshots[0].frame
        self._wait_for_planner()
        self.get_logger().info("closed loop started")
        t_start = time.monotonic()
        next_log, next_marker = t_start + self.progress_period_s, 0.0
        frame_period = self.dt_s / self.rate if self.rate > 0 else 0.0
        while not sim.done:
            view, start = sim.view(), sim.period_start()
            rows = sim.window_rows(self.log_window)
            rows = rows[np.isin(t.vehicle_id[rows], view.scene.neighbour_ids)]
            msg = cv.world_start_to_msg(start, t, rows, self.digest)
            self.pub_world.publish(msg)
            what = f"period {start.period} (frame {start.frame})"
            ref = self._await_reference(cv.stamp_ns(msg.header.stamp), what)
            steps = sim.advance(Reference(ref["x"], ref["y"], ref["chosen"], ref["probability"]))
            t_period = time.monotonic()
            for j, frame in enumerate(steps.frames):
                self._pace(j, int(frame), t_period, frame_period)
                snap = cv.simulated_snapshot(self.snapshots[int(frame) - first], sim.world.ego_id,
                                             sim.world.ego_length, sim.world.ego_width, steps, j)
                for name in cv.SNAPSHOT_FLOAT_FIELDS:      # never publish NaN
                    try:
                        cv.check_values("simulated TrafficSnapshot", name, getattr(snap, name))
                    except ValueError as exc:
                        raise ClosedLoopStopped(f"frame {int(frame)}: {exc}; stopped") from None
                out = cv.snapshot_to_msg(snap)
                self.pub_clock.publish(Clock(clock=out.header.stamp))
                self.pub_traffic.publish(out)
                self.published += 1
                if self.markers_hz > 0 and time.monotonic() >= next_marker:
                    self.pub_markers.publish(markers.traffic_markers(
                        snap, self.road, out.header.stamp, self.marker_ego_ids))
                    next_marker = time.monotonic() + 1.0 / self.markers_hz
            self._check_recorder()
            now = time.monotonic()
            if now >= next_log:
                self.get_logger().info(f"closed loop: frame {sim.k}/{sim.T} sim t="
                                       f"{sim.k * self.dt_s:.1f} s, "
                                       f"{sim.k * self.dt_s / (now - t_start):.1f}x real time")
                next_log = now + self.progress_period_s
        run = sim.result()
        dev = np.hypot(run.x_m - run.human_x_m, run.y_m - run.human_y_m)
        event = (f"collision with vehicle {run.collision_with}" if run.collision_step >= 0
                 else "off road" if run.offroad_step >= 0 else "no event")
        kind = ("collision" if run.collision_step >= 0 else "off_road" if run.offroad_step >= 0
                else "no_event")
        self.closed_loop_summary = (
            f"driven_s={run.steps * self.dt_s:.1f} periods={len(run.chosen)} event={kind} "
            f"ade_m={dev.mean():.2f} fde_m={dev[-1]:.2f} reacted={len(run.overridden_ids)}")
        self.get_logger().info(
            f"closed loop ended: {run.steps * self.dt_s:.1f} s simulated in {len(run.chosen)} "
            f"periods ({event}); ADE to the human {dev.mean():.2f} m, FDE {dev[-1]:.2f} m; "
            f"{len(run.overridden_ids)} neighbours reacted; chosen candidate per period "
            f"{run.chosen.tolist()} (-1: a driver without candidates)")


def main(args=None) -> int:
    try:
        # no rclpy signal handlers: on Ctrl-C/SIGTERM the context stays up for ``close``
        return common.run(ReplayNode, args, signal_handlers=False)
    except ClosedLoopStopped as exc:
        print(f"error: closed loop: {exc}", file=sys.stderr, flush=True)
        return 3
    except RecorderLost as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 3


if __name__ == "__main__":
    sys.exit(main())
