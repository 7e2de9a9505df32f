"""The inspection commands ROS users reach for, shaped like their ros2cli / rosbag2 namesakes
(none of which exists as a PyPI wheel), on the live graph and on recorded bags:

    drivirl.py topics                          # names, types, publishers/subscribers, QoS
    drivirl.py echo /traffic [--once] [--field x] [--count N] [--no-arr] [-l 16]
    drivirl.py hz /traffic [--window 100] [--duration S]
    drivirl.py bag info BAG                    # duration, per-topic counts/types, drivirl.* keys
    drivirl.py bag play BAG [--rate R] [--start S] [--topics ...]   # republish with /clock

They look at a live run without claiming its DDS domain (``drivirl.py`` picks the one live run,
or ``--domain N`` / ``--run PID`` / ROS_DOMAIN_ID when there are several).
Subscriptions are best-effort (latched topics: transient local), so looking never slows the
graph. Bad input: exit 2 and one ``error:`` line.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
import yaml
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from drivirl_nodes.pipeline.cli_guard import CliGuard
from drivirl_nodes.ros.nodes.recorder import message_class


def fail(line: str) -> None:
    print(f"error: {line}", file=sys.stderr, flush=True)
    raise SystemExit(2)


# ---- messages as plain data ---------------------------------------------------------------------
def plain(msg, no_arr: bool = False, truncate: int = 0):
    """An rclpy message -> dicts/lists/scalars (arrays as lists), for YAML output. As ``ros2
    topic echo``: ``no_arr`` shows each array as its type and length, ``truncate`` > 0 cuts
    arrays and strings after that many items ('...' marks the cut)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {k: plain(getattr(msg, k), no_arr, truncate)
                for k in msg.get_fields_and_field_types()}
    if hasattr(msg, "tolist") or isinstance(msg, (list, tuple, bytes)):
        if no_arr:
            kind = getattr(getattr(msg, "dtype", None), "name", None) or (
                "uint8" if isinstance(msg, bytes) else
                type(msg[0]).__name__ if len(msg) else "?")
            return f"<sequence type: {kind}, length: {len(msg)}>"
        items = msg.tolist() if hasattr(msg, "tolist") else list(msg)
        items = [plain(v, no_arr, truncate) for v in items]
        return items[:truncate] + ["..."] if truncate and len(items) > truncate else items
    if isinstance(msg, str) and truncate and len(msg) > truncate:
        return msg[:truncate] + "..."
    return msg


def field_of(msg, path: str):
    """``--field a.b`` of a message (one error line naming the field when it does not exist)."""
    value = msg
    for part in path.split("."):
        if not hasattr(value, part):
            fail(f"--field {path}: {type(value).__name__} has no field {part!r}")
        value = getattr(value, part)
    return value


# ---- the live graph -----------------------------------------------------------------------------
ANNOUNCEMENT_PERIOD_S = 3.0   # Fast DDS default participant announcement period


class Graph:
    """One short-lived rclpy node for looking at the graph."""

    def __init__(self, name: str) -> None:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        self.rclpy = rclpy
        self.node = rclpy.create_node(name)

    def spin(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            left = max(0.0, t_end - time.monotonic())
            self.rclpy.spin_once(self.node, timeout_sec=min(0.05, left))

    def settle(self, min_s: float, max_s: float = 12.0,
               quiet_s: float = ANNOUNCEMENT_PERIOD_S + 0.5) -> None:
        """Spin until discovery has settled: at least ``min_s``, then until the graph (topics and
        their publisher/subscriber counts) has not changed for ``quiet_s``, at most ``max_s``.
        A fixed wait could list a graph whose late participants were not discovered yet; a
        participant whose first announcements were lost shows up at its next periodic one, so
        the quiet time spans one announcement period."""
        def snapshot():
            n = self.node
            return tuple((t, n.count_publishers(t), n.count_subscribers(t))
                         for t, _ in sorted(n.get_topic_names_and_types()))
        t0 = time.monotonic()
        self.spin(min_s)
        last, t_same = snapshot(), time.monotonic()
        while time.monotonic() - t0 < max(max_s, min_s) and time.monotonic() - t_same < quiet_s:
            self.spin(0.1)
            now = snapshot()
            if now != last:
                last, t_same = now, time.monotonic()

    def type_of(self, topic: str, wait_s: float) -> str:
        t_end = time.monotonic() + wait_s
        while True:
            types = dict(self.node.get_topic_names_and_types())
            if topic in types and self.node.get_publishers_info_by_topic(topic):
                return types[topic][0]
            if time.monotonic() > t_end:
                fail(f"{topic}: no publisher on ROS_DOMAIN_ID="
                     f"{os.environ.get('ROS_DOMAIN_ID', '0')} after {wait_s:g} s")
            self.spin(0.1)

    def subscribe(self, topic: str, wait_s: float, callback, raw: bool = False):
        """Best-effort keep-last (transient local for latched topics) subscription."""
        msgtype = self.type_of(topic, wait_s)
        offered = [i.qos_profile for i in self.node.get_publishers_info_by_topic(topic)]
        latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE if latched
                         else ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                         else DurabilityPolicy.VOLATILE)
        self.node.create_subscription(message_class(msgtype), topic, callback, qos, raw=raw)
        return msgtype

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def _qos_text(q) -> str:
    """Reliability, durability (history/depth only when DDS discovery reports them)."""
    hist = "" if q.history.name == "UNKNOWN" else f", {q.history.name.lower()} {q.depth}"
    return f"{q.reliability.name.lower()}, {q.durability.name.lower()}{hist}"


def cmd_topics(a) -> int:
    g = Graph("drivirl_inspect_topics")
    try:
        g.settle(a.wait)
        for topic, types in sorted(g.node.get_topic_names_and_types()):
            if not a.all and topic in ("/rosout", "/parameter_events"):
                continue
            pubs = g.node.get_publishers_info_by_topic(topic)
            subs = g.node.get_subscriptions_info_by_topic(topic)
            print(f"{topic} [{', '.join(types)}]  publishers: {len(pubs)}, "
                  f"subscribers: {len(subs)}")
            for kind, infos in (("pub", pubs), ("sub", subs)):
                for i in infos:
                    print(f"    {kind} {i.node_namespace.rstrip('/')}/{i.node_name}: "
                          f"{_qos_text(i.qos_profile)}")
    finally:
        g.close()
    return 0


def cmd_echo(a) -> int:
    g = Graph("drivirl_inspect_echo")
    seen = []

    def on_msg(msg) -> None:
        value = field_of(msg, a.field) if a.field else msg
        print(yaml.safe_dump(plain(value, a.no_arr, a.truncate_length), sort_keys=False,
                             width=100).rstrip(), flush=True)
        print("---", flush=True)
        seen.append(1)
    try:
        g.subscribe(a.topic, a.wait, on_msg)
        limit = 1 if a.once else a.count
        t_end = time.monotonic() + a.timeout if a.timeout > 0 else math.inf
        while (not limit or len(seen) < limit) and time.monotonic() < t_end:
            g.spin(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        g.close()
    if (a.once or a.count) and not seen:
        fail(f"{a.topic}: no message within {a.timeout:g} s")
    return 0


def rate_line(times: list[float]) -> str:
    """`ros2 topic hz` statistics of arrival times [s] (needs two or more)."""
    d = np.diff(np.asarray(times))
    return (f"average rate: {1.0 / d.mean():.3f}\n\tmin: {d.min():.3f}s max: {d.max():.3f}s "
            f"std dev: {d.std():.5f}s window: {len(times)}")


def cmd_hz(a) -> int:
    g = Graph("drivirl_inspect_hz")
    times: list[float] = []
    printed = 0
    try:
        g.subscribe(a.topic, a.wait, lambda _raw: times.append(time.monotonic()), raw=True)
        t_end = time.monotonic() + a.duration if a.duration > 0 else math.inf
        next_print = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            g.spin(0.05)
            del times[:-a.window]
            if time.monotonic() >= next_print:
                next_print += 1.0
                if len(times) >= 2:
                    print(rate_line(times), flush=True)
                    printed += 1
                else:
                    print("no new messages", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        g.close()
    return 0 if printed else 1


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="drivirl.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    t = sub.add_parser("topics", help="topics, types, publishers/subscribers, QoS")
    t.add_argument("--wait", type=float, default=2.0,
                   help="minimum discovery time [s]; then until the graph has been stable for "
                        "one DDS announcement period (<= 12 s)")
    t.add_argument("--all", action="store_true", help="also /rosout, /parameter_events")
    e = sub.add_parser("echo", help="print messages of a topic as YAML")
    e.add_argument("topic")
    e.add_argument("--once", action="store_true")
    e.add_argument("--count", type=int, default=0, help="stop after N messages (0 = Ctrl-C)")
    e.add_argument("--field", default="", help="only this field, e.g. header.stamp or x")
    e.add_argument("--no-arr", action="store_true",
                   help="show arrays as their type and length only (as ros2 topic echo)")
    e.add_argument("--truncate-length", "-l", type=int, default=128,
                   help="cut arrays and strings after N items (0 = never; default 128)")
    e.add_argument("--timeout", type=float, default=0.0, help="give up after S seconds")
    e.add_argument("--wait", type=float, default=10.0, help="wait for a publisher [s]")
    h = sub.add_parser("hz", help="receive rate of a topic")
    h.add_argument("topic")
    h.add_argument("--window", type=int, default=100)
    h.add_argument("--duration", type=float, default=0.0, help="stop after S seconds")
    h.add_argument("--wait", type=float, default=10.0, help="wait for a publisher [s]")
    b = sub.add_parser("bag", help="bag info | bag play")
    bs = b.add_subparsers(dest="bag_command", required=True)
    i = bs.add_parser("info", help="what a bag holds")
    i.add_argument("bag")
    p = bs.add_parser("play", help="republish a bag (with /clock)")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0, help="x recorded speed (0 = no pauses)")
    p.add_argument("--start", type=float, default=0.0, help="skip the first S seconds")
    p.add_argument("--topics", nargs="*", default=[], help="only these topics")
    p.add_argument("--wait-for-subscribers", type=int, default=0,
                   help="wait for N subscribers of /traffic (or the first topic) first")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse(sys.argv[1:] if argv is None else argv)
    run = {"topics": cmd_topics, "echo": cmd_echo, "hz": cmd_hz}.get(a.command)
    with CliGuard(f"{a.command} stopped") as cmd:
        if run is not None:
            return run(a)
        # deferred on purpose: the bag tools load io.conversions (numba, scipy: ~1.2 s of CPU);
        # topics, echo and hz answer without them
        from drivirl_nodes.ros import bagtools

        if a.bag_command == "info":
            return bagtools.print_info(Path(a.bag))
        return bagtools.play(Path(a.bag), rate=a.rate, start_s=a.start, topics=a.topics,
                             wait_for_subscribers=a.wait_for_subscribers)
    return cmd.exit_code


if __name__ == "__main__":
    sys.exit(main())
