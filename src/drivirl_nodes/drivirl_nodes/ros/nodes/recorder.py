"""Recorder node: records chosen topics to ``bags/<name>/`` (rosbag2 directory, MCAP, version 9).

Raw (CDR) subscriptions, no re-serialization; the offered QoS of each topic goes into the bag.
Topics are discovered as their publishers appear. On Ctrl-C or SIGTERM the node stops taking
new work, drains what DDS has already delivered, and closes the bag (metadata.yaml written).
After a kill -9 every closed chunk (at most ~1 s old) is on disk: ``bagio.recover_bag``.

Parameters (config/recorder.yaml): bag_name ('' = drivirl_<date>), bags_dir, topics,
all_topics, queue_depth, metadata (list of "key=value" written as custom data), drain_s.
"""
from __future__ import annotations

import importlib
import signal
import sys
import time
from datetime import datetime
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from drivirl_nodes.io import bagio
from drivirl_nodes.ros.nodes import common

DEFAULT_TOPICS = [common.TOPIC_CLOCK, common.TOPIC_TRAFFIC, common.TOPIC_ROAD, common.TOPIC_FORECAST,
                  common.TOPIC_CANDIDATES, common.TOPIC_PLAN, common.TOPIC_MARKERS,
                  common.TOPIC_WEIGHTS, common.TOPIC_DIAGNOSTICS]
from drivirl_nodes.paths import BAGS_DIR  # noqa: E402


def message_class(msgtype: str):
    """'pkg/msg/Type' -> the rclpy message class."""
    pkg, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def stamp_offset(cls) -> bool:
    """True when the message starts with a Header or a Time (its stamp is the first 8 bytes)."""
    fields = list(cls.get_fields_and_field_types().values())
    return bool(fields) and fields[0] in ("std_msgs/Header", "builtin_interfaces/Time")


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("drivirl_recorder")
        self.stopping = False
        # Catch SIGINT/SIGTERM before the bag file exists: a stop during start-up then still
        # closes a complete (empty) bag instead of leaving an unreadable stub.
        signal.signal(signal.SIGINT, self._on_signal)
        signal.signal(signal.SIGTERM, self._on_signal)
        p = self.declare_parameter
        name = p("bag_name", "").value or datetime.now().strftime("drivirl_%Y%m%d_%H%M%S")
        bags_dir = Path(p("bags_dir", "").value or BAGS_DIR)
        self.topics = list(p("topics", DEFAULT_TOPICS).value)
        self.all_topics = bool(p("all_topics", False).value)
        self.depth = int(p("queue_depth", 1000).value)
        self.drain_s = float(p("drain_s", 1.0).value)
        meta = dict(kv.split("=", 1) for kv in p("metadata", [""]).value if "=" in kv)
        meta.setdefault("drivirl.recorder", "drivirl_recorder")
        self.path = bags_dir / name
        self.bag = bagio.BagWriter(self.path, custom_data=meta)
        self.subs = {}
        self._has_stamp = {}
        self.last_stamp_ns = None   # latest stamp of a stamped message (sim time during replay)
        self.last_rx = time.monotonic()
        self.discover()
        self.create_timer(0.2, self.discover)
        self.get_logger().info(f"recording to {self.path} ({'all topics' if self.all_topics else ', '.join(self.topics)})")

    def discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subs or not (self.all_topics or topic in self.topics):
                continue
            if topic.startswith("/rosout") or topic.startswith("/parameter_events"):
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue  # only subscribers so far: wait for a publisher to learn its QoS
            msgtype = types[0]
            try:
                cls = message_class(msgtype)
            except (ImportError, AttributeError, ValueError):
                self.get_logger().warning(f"cannot record {topic}: unknown type {msgtype}")
                self.subs[topic] = None
                continue
            offered = [i.qos_profile for i in infos]
            latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                             for q in offered)
            reliable = bool(offered) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.depth,
                             reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
            self.bag.add_topic(topic, msgtype, offered)
            self._has_stamp[topic] = stamp_offset(cls)
            self.subs[topic] = self.create_subscription(
                cls, topic, lambda raw, t=topic: self.on_message(t, raw), qos, raw=True)
            self.get_logger().info(f"recording {topic} [{msgtype}]")

    def on_message(self, topic: str, raw: bytes) -> None:
        """Log time = the message's own stamp (Header/Time first), else the latest such stamp
        seen on any topic (so unstamped /markers stay on the replay's time line), else the
        node clock."""
        if self.bag.closed:
            return
        if self._has_stamp[topic] and len(raw) >= 12:
            sec = int.from_bytes(raw[4:8], "little" if raw[1] else "big", signed=True)
            nsec = int.from_bytes(raw[8:12], "little" if raw[1] else "big")
            t_ns = sec * 1_000_000_000 + nsec
            self.last_stamp_ns = t_ns
        elif self.last_stamp_ns is not None:
            t_ns = self.last_stamp_ns
        else:
            t_ns = self.get_clock().now().nanoseconds
        self.bag.write(topic, t_ns, raw)
        self.last_rx = time.monotonic()

    def _on_signal(self, _sig, _frm) -> None:
        self.stopping = True

    def run(self) -> None:
        """Spin until SIGINT/SIGTERM, then drain delivered messages and close the bag."""
        while not self.stopping and rclpy.ok():
            rclpy.spin_once(self, timeout_sec=0.1)
        t_end = time.monotonic() + 10.0
        self.last_rx = time.monotonic()
        while time.monotonic() - self.last_rx < self.drain_s and time.monotonic() < t_end:
            rclpy.spin_once(self, timeout_sec=0.05)
        self.close()

    def close(self) -> None:
        if not self.bag.closed:
            self.bag.close()
            total = sum(self.bag.counts.values())
            counts = ", ".join(f"{t}: {n}" for t, n in self.bag.counts.items())
            print(f"[recorder] bag closed: {self.path} ({total} messages; {counts})", flush=True)


def main(args=None) -> int:
    return common.run(RecorderNode, args, signal_handlers=False)


if __name__ == "__main__":
    sys.exit(main())
