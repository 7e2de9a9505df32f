"""Recorder node: records chosen topics to ``bags/<name>/`` (rosbag2 directory, MCAP, version 9).

Raw (CDR) subscriptions, no re-serialization; the offered QoS of each topic goes into the bag.
Topics are discovered as their publishers appear. On Ctrl-C or SIGTERM the node stops taking
new work, drains what DDS has already delivered, and closes the bag (metadata.yaml written).
After a kill -9 every closed chunk (at most ~1 s old) is on disk: ``bagio.recover_bag``.

No loss by construction: reliable topics are subscribed KEEP_ALL (a reliable ack only means the
sample reached our history; KEEP_LAST would let DDS evict what we have not taken yet), and once
/traffic is recorded the node publishes ``/recorder/written`` (std_msgs/Int64: the last /traffic
frame written to the bag), which the replay uses as its flow control. Loss stays visible: /traffic
frame continuity (expected/written/missing/duplicated, and the replay's published count from its
latched ``/replay/status``) goes into the bag's custom data (``drivirl.traffic.*``).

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
from std_msgs.msg import Int64, String

from drivirl_nodes.io import bagcheck, bagio
from drivirl_nodes.ros.nodes import common

DEFAULT_TOPICS = [common.TOPIC_CLOCK, common.TOPIC_TRAFFIC, common.TOPIC_ROAD, common.TOPIC_FORECAST,
                  common.TOPIC_CANDIDATES, common.TOPIC_PLAN, common.TOPIC_MARKERS,
                  common.TOPIC_WEIGHTS, common.TOPIC_DIAGNOSTICS, common.TOPIC_ONLINE_CURVE]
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
        self.bag = bagio.BagWriter(self.path, custom_data=meta)   # DataError if it exists
        self.subs = {}
        self._has_stamp = {}
        self.last_stamp_ns = None   # latest stamp of a stamped message (sim time during replay)
        self.last_rx = time.monotonic()
        self.frames = bagcheck.FrameContinuity()
        self.replay_status: dict[str, str] = {}
        self.pub_written = None          # created with the /traffic subscription
        self._acked = None
        self.create_subscription(String, common.TOPIC_REPLAY_STATUS, self.on_replay_status,
                                 common.latched_qos())
        self.create_timer(common.ACK_PERIOD_S, lambda: self._ack(force=True))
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
            # reliable: KEEP_ALL, so nothing DDS has acknowledged can be evicted before we
            # take it; best effort: KEEP_LAST (loss is the publisher's choice there)
            qos = QoSProfile(history=HistoryPolicy.KEEP_ALL if reliable else HistoryPolicy.KEEP_LAST,
                             depth=self.depth,
                             reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
            self.bag.add_topic(topic, msgtype, offered)
            self._has_stamp[topic] = stamp_offset(cls)
            self.subs[topic] = self.create_subscription(
                cls, topic, lambda raw, t=topic: self.on_message(t, raw), qos, raw=True)
            if topic == common.TOPIC_TRAFFIC and self.pub_written is None:
                self.pub_written = self.create_publisher(Int64, common.TOPIC_RECORDER_WRITTEN,
                                                         common.stream_qos(10))
            self.get_logger().info(f"recording {topic} [{msgtype}]")

    def on_replay_status(self, msg: String) -> None:
        """The replay's 'key=value ...' status (latched): its published frame count at the end
        (saved at once, so a recovery after a kill -9 still knows it)."""
        self.replay_status.update(kv.split("=", 1) for kv in msg.data.split() if "=" in kv)
        if "published" in self.replay_status and not self.bag.closed:
            self.bag.set_custom_data(bagcheck.PUBLISHED_KEY, self.replay_status["published"],
                                     save=True)

    def _ack(self, force: bool = False) -> None:
        """Publish the last /traffic frame written (every ACK_EVERY frames, and on the timer)."""
        last = self.frames.last
        if self.pub_written is None or last is None or last == self._acked:
            return
        if force or self._acked is None or last - self._acked >= common.ACK_EVERY_FRAMES:
            self.pub_written.publish(Int64(data=int(last)))
            self._acked = last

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
        msg = self.bag.write(topic, t_ns, raw)
        self.last_rx = time.monotonic()
        if topic == common.TOPIC_TRAFFIC and hasattr(msg, "frame"):
            self.frames.add(msg.frame)
            self._ack()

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
        self._ack(force=True)
        self.close()

    def close(self) -> None:
        if not self.bag.closed:
            for k, v in self.frames.custom_data().items():
                self.bag.set_custom_data(k, v)
            if "published" in self.replay_status:
                self.bag.set_custom_data(bagcheck.PUBLISHED_KEY, self.replay_status["published"])
            self.bag.close()
            total = sum(self.bag.counts.values())
            counts = ", ".join(f"{t}: {n}" for t, n in self.bag.counts.items())
            print(f"[recorder] bag closed: {self.path} ({total} messages; {counts})", flush=True)
            if self.frames.written:
                info = bagcheck.integrity(None, bagio.custom_data(self.path))
                lost = "LOST DATA: " if info.lossy else ""
                print(f"[recorder] {lost}{info.summary()}", flush=True)


def main(args=None) -> int:
    return common.run(RecorderNode, args, signal_handlers=False)


if __name__ == "__main__":
    sys.exit(main())
