"""Replay node: publishes a traffic source as /traffic (TrafficSnapshot per 0.1 s frame), /clock
and /markers.

Parameters (config/replay.yaml): source ('' = embedded synthetic default), location, start_offset_s,
duration_s (0 = to the end), vehicle_ids ([] = all), rate (1.0 real time, >1 faster, 0 = as fast
as the subscribers acknowledge), loop, wait_for_subscribers, markers_hz (wall-clock cap),
synthetic_seed, progress_period_s.
"""
from __future__ import annotations

import sys
import time

import numpy as np
import rclpy
from geometry_msgs.msg import Point
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from visualization_msgs.msg import Marker, MarkerArray

from drivirl_nodes.io import conversions as cv
from drivirl_nodes.pipeline import smoothed_sources, sources
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.ros.nodes import common
from drivirl_msgs.msg import RoadDescription, TrafficSnapshot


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
        self.wait_for_subscribers = int(p("wait_for_subscribers", 0).value)
        self.wait_timeout_s = float(p("wait_timeout_s", 30.0).value)
        self.markers_hz = float(p("markers_hz", 10.0).value)
        self.seed = int(p("synthetic_seed", 0).value)
        self.progress_period_s = float(p("progress_period_s", 5.0).value)
        self.queue_depth = int(p("queue_depth", 1000).value)
        self.ack_window = max(1, self.queue_depth // 2)

        self.smoothing = smoothed_sources.parse_smoothing(p("smoothing", "centred").value)
        src = smoothed_sources.load(self.source_path or None, self.location or None,
                                    seed=self.seed, smoothing=self.smoothing)
        tracks = sources.select(src.tracks, start_offset_s=self.start_offset_s,
                                duration_s=self.duration_s, vehicle_ids=self.vehicle_ids or None)
        self.road = src.road
        self.label = src.label
        self.snapshots = cv.snapshots_from_tracks(tracks)
        self.messages = [cv.snapshot_to_msg(s) for s in self.snapshots]
        self.dt_s = tracks.dt_s
        qos = common.stream_qos(self.queue_depth)
        self.pub_traffic = self.create_publisher(TrafficSnapshot, common.TOPIC_TRAFFIC, qos)
        self.pub_clock = self.create_publisher(Clock, common.TOPIC_CLOCK, common.stream_qos(10))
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

    # ---- markers -----------------------------------------------------------------------------
    def _markers(self, s: cv.Snapshot, stamp) -> MarkerArray:
        boxes = Marker(type=Marker.LINE_LIST, action=Marker.ADD, ns="vehicles", id=0)
        boxes.header.frame_id = cv.ROAD_FRAME
        boxes.header.stamp = stamp
        boxes.scale.x = 0.2
        boxes.color.r, boxes.color.g, boxes.color.b, boxes.color.a = 0.2, 0.6, 1.0, 1.0
        hl, hw = s.length / 2, s.width / 2
        corners = np.stack([np.stack([s.x + sx * hl, s.y + sy * hw], -1)
                            for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))], 1)  # (n, 4, 2)
        seg = np.stack([corners, np.roll(corners, -1, axis=1)], 2).reshape(-1, 2)
        boxes.points = [Point(x=float(a), y=float(b)) for a, b in seg]
        lanes = Marker(type=Marker.LINE_LIST, action=Marker.ADD, ns="lanes", id=1)
        lanes.header = boxes.header
        lanes.scale.x = 0.1
        lanes.color.r = lanes.color.g = lanes.color.b = 0.8
        lanes.color.a = 1.0
        pts = []
        for ln in self.road.lanes:
            for edge in (ln.y_centre_m - ln.width_m / 2, ln.y_centre_m + ln.width_m / 2):
                pts += [Point(x=ln.x_start_m, y=edge), Point(x=ln.x_end_m, y=edge)]
        lanes.points = pts
        return MarkerArray(markers=[boxes, lanes])

    # ---- loop --------------------------------------------------------------------------------
    def _wait_for_subscribers(self) -> None:
        if self.wait_for_subscribers <= 0:
            return
        t_end = time.monotonic() + self.wait_timeout_s
        while self.pub_traffic.get_subscription_count() < self.wait_for_subscribers:
            if time.monotonic() > t_end:
                self.get_logger().warning(
                    f"only {self.pub_traffic.get_subscription_count()} of "
                    f"{self.wait_for_subscribers} subscribers after {self.wait_timeout_s} s; starting")
                return
            rclpy.spin_once(self, timeout_sec=0.05)
        time.sleep(0.3)  # let reliable matching settle both ways

    def run(self) -> None:
        self._wait_for_subscribers()
        n_pass = 0
        while True:
            self._play_once(n_pass)
            if not self.loop:
                break
            n_pass += 1
        self.get_logger().info(f"streaming ended: {self.published} snapshots published")
        self.pub_traffic.wait_for_all_acked(rclpy.duration.Duration(seconds=10.0))
        self.get_logger().info(f"replay finished: {self.published} snapshots published")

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
        n = len(self.messages)
        for i, msg in enumerate(self.messages):
            if period:
                delay = t_start + i * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            stamp = msg.header.stamp
            self.pub_clock.publish(Clock(clock=stamp))
            self.pub_traffic.publish(msg)
            self.published += 1
            if self.rate == 0 and self.published % self.ack_window == 0:
                # As fast as the subscribers take it: never more unacknowledged messages in
                # flight than half the queue (DDS acks arrive with the writer's heartbeats).
                self.pub_traffic.wait_for_all_acked(rclpy.duration.Duration(seconds=10.0))
            now = time.monotonic()
            if self.markers_hz > 0 and now >= next_marker:
                self.pub_markers.publish(self._markers(self.snapshots[i], stamp))
                next_marker = now + 1.0 / self.markers_hz
            if now >= next_log:
                el = now - t_start
                self.get_logger().info(
                    f"frame {i + 1}/{n} sim t={(i + 1) * self.dt_s:.1f} s, "
                    f"{(i + 1) / el:.0f} frames/s ({(i + 1) * self.dt_s / el:.1f}x real time)")
                next_log = now + self.progress_period_s


def main(args=None) -> int:
    return common.run(ReplayNode, args)


if __name__ == "__main__":
    sys.exit(main())
