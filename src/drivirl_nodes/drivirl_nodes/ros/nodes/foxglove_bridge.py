"""Foxglove bridge node: the live ROS graph on a Foxglove WebSocket server (``foxglove-sdk``).

Every drivirl topic is advertised with its full ROS 2 message definition (``ros2msg`` schema,
``cdr`` encoding, the text rosbag2 embeds: ``bagio.message_definition``) and the raw CDR bytes
received on a raw rclpy subscription are forwarded unchanged, so the Foxglove app decodes them
as it decodes a bag. Log time = the message's own stamp (Header/Time first), else the latest
such stamp (sim time, as the recorder does). /clock also drives the server time.

Clients cannot slow the graph: the bridge's subscriptions are best-effort keep-last (never
acknowledged, so a reliable publisher waiting for acks never waits for the bridge; latched
topics excepted, which publish once), and the SDK queues at most ``message_backlog`` messages
per client, dropping the oldest for a slow client.

Parameters (config/foxglove_bridge.yaml): host (127.0.0.1), port (8765; 0 = any free port),
topics, all_topics, queue_depth, message_backlog, discovery_period_s, rematch_after_s.

A subscription that has matched none of the publishers the graph shows for ``rematch_after_s``
is created again, with a warning, so a lost DDS endpoint match cannot leave a channel silently
empty. (The empty channels CI saw came from foxglove-sdk instead: a client subscription racing
the SDK's asynchronous registration of its sink. Hence a latched message goes to a new
subscriber ``RELATCH_DELAY_S`` after it subscribed, not at once.)
"""
from __future__ import annotations

import sys
import threading
import time

import foxglove
from foxglove import Channel, Schema
from foxglove.websocket import Capability
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.io import bagio
from drivirl_nodes.ros.nodes import common
from drivirl_nodes.ros.nodes.recorder import DEFAULT_TOPICS, message_class, stamp_offset

RELATCH_DELAY_S = 0.5   # a new subscriber's latched message goes out this long after it subscribed
STOP_TIMEOUT_S = 2.0    # how long close() waits for the clients' graceful close


def cdr_stamp_ns(raw: bytes) -> int:
    """The stamp at the start of a CDR message (Header or Time first), in ns since the epoch."""
    order = "little" if raw[1] else "big"
    sec = int.from_bytes(raw[4:8], order, signed=True)
    return sec * 1_000_000_000 + int.from_bytes(raw[8:12], order)


class _Subscriptions:
    """Server listener: notes the topics clients subscribe to (called on the server's thread),
    so the node can send latched messages to a client that subscribes after them."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.new_topics: set[str] = set()

    def on_subscribe(self, client, channel) -> None:
        with self.lock:
            self.new_topics.add(channel.topic)

    def on_unsubscribe(self, client, channel) -> None:
        return None

    def take(self) -> set[str]:
        with self.lock:
            out, self.new_topics = self.new_topics, set()
        return out


class FoxgloveBridgeNode(Node):
    """Advertises topics as their publishers appear; forwards raw CDR to WebSocket clients."""

    def __init__(self) -> None:
        super().__init__("drivirl_foxglove_bridge")
        p = self.declare_parameter
        host = str(p("host", "127.0.0.1").value)
        port = int(p("port", 8765).value)
        self.topics = list(p("topics", DEFAULT_TOPICS).value)
        self.all_topics = bool(p("all_topics", False).value)
        self.depth = int(p("queue_depth", 100).value)
        backlog = int(p("message_backlog", 256).value)
        period = float(p("discovery_period_s", 0.2).value)
        self.rematch_after_s = float(p("rematch_after_s", 3.0).value)
        if not 0 <= port <= 65535:
            raise ConfigError(f"port must be in 0..65535, got {port}",
                              path="foxglove_bridge parameters", field="port")
        if backlog < 1 or self.depth < 1:
            raise ConfigError("queue_depth and message_backlog must be >= 1",
                              path="foxglove_bridge parameters", field="message_backlog")
        self.store = bagio.make_typestore()
        self.fx_context = foxglove.Context()
        self.listener = _Subscriptions()
        try:
            self.server = foxglove.start_server(
                name="drivirl", host=host, port=port, context=self.fx_context,
                capabilities=[Capability.Time], supported_encodings=["cdr"],
                message_backlog_size=backlog, server_listener=self.listener)
        except Exception as exc:
            raise ConfigError(f"cannot serve on {host}:{port}: {exc}",
                              path="foxglove_bridge parameters", field="port") from None
        self.channels: dict[str, object] = {}
        self.subs: dict[str, object] = {}
        self._unmatched_since: dict[str, float] = {}     # topic -> monotonic s
        self.rematches: dict[str, int] = {}
        self._relatch_at: dict[str, float] = {}         # topic -> when to log its latched msg
        self._has_stamp: dict[str, bool] = {}
        self._classes: dict[str, type] = {}
        self.last_stamp_ns: int | None = None
        self.forwarded: dict[str, int] = {}
        self.latched: dict[str, tuple[bytes, int]] = {}    # topic -> last (raw, log time)
        self.discover()
        self.create_timer(period, self.discover)
        # the one line a user (and a test) reads to connect; port 0 resolves here
        print(f"[foxglove_bridge] serving ws://{host}:{self.server.port} (Foxglove: Open "
              f"connection -> Foxglove WebSocket)", flush=True)

    def _qos(self, offered) -> QoSProfile:
        """Best-effort volatile, except for latched topics (every publisher transient-local):
        then transient-local, and reliable only if every publisher is (a reliable reader never
        matches a best-effort writer)."""
        latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                         for q in offered)
        reliable = latched and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self.depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)

    def discover(self) -> None:
        """New topics with publishers -> channels + subscriptions; latched messages again for
        topics a client has just subscribed to (the SDK itself keeps no history)."""
        now = time.monotonic()
        for topic in self.listener.take():   # foxglove-sdk calls on_subscribe before the new
            self._relatch_at[topic] = now + RELATCH_DELAY_S   # client's sink is registered
        for topic, due in list(self._relatch_at.items()):
            if due <= now:
                del self._relatch_at[topic]
                if topic in self.latched:
                    raw, t_ns = self.latched[topic]
                    self.channels[topic].log(raw, log_time=t_ns)
        self._rematch()
        for topic, types in self.get_topic_names_and_types():
            if topic in self.subs or not (self.all_topics or topic in self.topics):
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue
            self._subscribe(topic, types[0], infos)

    def _rematch(self) -> None:
        """Subscriptions with publishers on the graph but none matched for rematch_after_s:
        destroyed and created again (new reader, new discovery), loudly."""
        now = time.monotonic()
        for topic, sub in list(self.subs.items()):
            if sub is None or sub.get_publisher_count() > 0:
                self._unmatched_since.pop(topic, None)
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                self._unmatched_since.pop(topic, None)
                continue
            since = self._unmatched_since.setdefault(topic, now)
            if now - since < self.rematch_after_s:
                continue
            self.rematches[topic] = self.rematches.get(topic, 0) + 1
            self.get_logger().warning(
                f"{topic}: {len(infos)} publisher(s) on the graph but none matched for "
                f"{now - since:.1f} s; subscribing again")
            self.destroy_subscription(sub)
            self._unmatched_since.pop(topic, None)
            self._make_subscription(topic, infos)

    def _subscribe(self, topic: str, msgtype: str, infos) -> None:
        """A channel with the topic's full schema and a raw subscription forwarding to it."""
        try:
            cls = message_class(msgtype)
            encoding, text = bagio.message_definition(msgtype, self.store)
        except Exception as exc:
            self.get_logger().warning(f"cannot bridge {topic}: {msgtype}: {exc}")
            self.subs[topic] = None
            return
        self.channels[topic] = Channel(
            topic, message_encoding="cdr", context=self.fx_context,
            schema=Schema(name=msgtype, encoding=encoding, data=text.encode()))
        self._has_stamp[topic] = stamp_offset(cls)
        self._classes[topic] = cls
        self.forwarded[topic] = 0
        self._make_subscription(topic, infos)
        self.get_logger().info(f"bridging {topic} [{msgtype}]")

    def _make_subscription(self, topic: str, infos) -> None:
        qos = self._qos([i.qos_profile for i in infos])
        latched = qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
        self.subs[topic] = self.create_subscription(
            self._classes[topic], topic,
            lambda raw, t=topic, k=latched: self.on_message(t, raw, k), qos, raw=True)

    def on_message(self, topic: str, raw: bytes, latched: bool = False) -> None:
        if self._has_stamp[topic] and len(raw) >= 12:
            t_ns = cdr_stamp_ns(raw)
            self.last_stamp_ns = t_ns
            if topic == common.TOPIC_CLOCK:
                self.server.broadcast_time(t_ns)
        elif self.last_stamp_ns is not None:
            t_ns = self.last_stamp_ns
        else:
            t_ns = self.get_clock().now().nanoseconds
        raw, t_ns = bytes(raw), max(t_ns, 0)
        if latched:
            self.latched[topic] = (raw, t_ns)
        self.channels[topic].log(raw, log_time=t_ns)
        self.forwarded[topic] += 1

    def close(self) -> None:
        # foxglove-sdk's stop() waits for every client's connection to close gracefully: a
        # client that stopped reading never lets its close go out, and the node hung there
        # until its SIGKILL. Bounded: the process ends with the server's remaining tasks.
        stopping = threading.Thread(target=self.server.stop, daemon=True)
        stopping.start()
        stopping.join(STOP_TIMEOUT_S)
        if stopping.is_alive():
            print(f"[foxglove_bridge] a client did not close within {STOP_TIMEOUT_S:g} s "
                  "(not reading); closing without it", flush=True)
        counts = ", ".join(f"{t}: {n}" for t, n in sorted(self.forwarded.items()))
        again = ", ".join(f"{t}: {n}" for t, n in sorted(self.rematches.items()))
        print(f"[foxglove_bridge] stopped; forwarded {counts or 'nothing'}"
              + (f"; subscribed again {again}" if again else ""), flush=True)


def main(args=None) -> int:
    return common.run(FoxgloveBridgeNode, args)


if __name__ == "__main__":
    sys.exit(main())
