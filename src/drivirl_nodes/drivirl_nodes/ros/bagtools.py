"""``bag info`` and ``bag play``: a recorded bag described, and republished on the live graph
(so a planner can run on a bag) with /clock, at a chosen rate, from a chosen offset."""
from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import rclpy
import yaml
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from tqdm import tqdm

from drivirl_nodes.io import bagio
from drivirl_nodes.io.conversions import stamp_from_ns
from drivirl_nodes.pipeline.cli_guard import CliGuard
from drivirl_nodes.ros.nodes.recorder import message_class

CLOCK = "/clock"
ACK_WINDOW = 500     # rate 0: never more unacknowledged messages than this in flight


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int
    qos: str


@dataclass(frozen=True)
class BagInfo:
    path: Path
    start_ns: int
    end_ns: int
    topics: tuple[TopicInfo, ...]
    drivirl: dict            # every drivirl.* custom-data key (source, location, loss counters)
    size_bytes: int = 0
    storage_id: str = "mcap"
    ros_distro: str = ""
    files: tuple[str, ...] = ()
    complete: bool = True     # False: no metadata.yaml (being recorded, or its writer died)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9 if self.messages else 0.0

    @property
    def messages(self) -> int:
        return sum(t.count for t in self.topics)


def _qos(conn) -> str:
    qs = getattr(conn.ext, "offered_qos_profiles", None) or []
    if not qs:
        return "-"
    q = qs[0]
    depth = f", depth {q.depth}" if q.depth else ""
    return f"{q.reliability.name.lower()}, {q.durability.name.lower()}{depth}"


def bag_info(path: Path) -> BagInfo:
    """What a bag holds. It only reads: a bag without metadata.yaml (still being recorded, or
    its writer died) is described from its complete chunks, recovered into a temporary
    directory that is removed again, so no ``<bag>.recovered`` appears beside it (one made
    now would be stale once the recording goes on)."""
    path = Path(path)
    if not path.exists():
        raise bagio.DataError("bag not found", path=str(path))
    if not path.is_dir() or (path / "metadata.yaml").exists():
        return _describe(path, path)
    with tempfile.TemporaryDirectory(prefix="drivirl_bag_info_") as tmp:
        return _describe(path, bagio.recover_bag(path, Path(tmp) / path.name))


def _describe(path: Path, readable: Path) -> BagInfo:
    """``bag_info`` of ``path``, read from ``readable`` (itself, or its recovery)."""
    reader = bagio.open_reader(readable)
    try:
        topics = tuple(TopicInfo(c.topic, c.msgtype, c.msgcount, _qos(c))
                       for c in sorted(reader.connections, key=lambda c: c.topic))
        # rosbags' end_time is 1 ns *after* the latest message; ros2 bag info prints the latest
        start, end = reader.start_time, reader.end_time - 1
    finally:
        reader.close()
    meta = yaml.safe_load((readable / "metadata.yaml").read_text()) if readable.is_dir() else {}
    info = (meta or {}).get("rosbag2_bagfile_information", {}) or {}
    custom = info.get("custom_data") or {}
    files = (tuple(str(f) for f in info.get("relative_file_paths") or ()) if readable == path
             else tuple(f.name for f in sorted(path.glob("*.mcap")))) or (path.name,)
    size = sum(f.stat().st_size for f in (path.rglob("*") if path.is_dir() else [path])
               if f.is_file())
    empty = not any(t.count for t in topics)
    return BagInfo(path, 0 if empty else int(start), 0 if empty else int(end), topics,
                   {k: v for k, v in sorted(custom.items()) if k.startswith("drivirl.")},
                   size, str(info.get("storage_identifier") or "mcap"),
                   str(info.get("ros_distro") or ""), files, complete=readable == path)


def _size_text(n: int) -> str:
    """Bytes as ros2 bag info prints them (B, KiB, MiB, GiB)."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{n} B"
        n /= 1024
    return f"{n:.1f} GiB"


def _time_text(t_ns: int) -> str:
    """'Jan 23 2024 14:33:27.123456789 (1706016807.123456789)', UTC, as ros2 bag info."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    when = datetime.fromtimestamp(sec, tz=UTC).strftime("%b %d %Y %H:%M:%S")
    return f"{when}.{nsec:09d} UTC ({sec}.{nsec:09d})"


def print_info(path: Path) -> int:
    """``ros2 bag info``'s layout (files, size, storage id, duration, start/end as dates,
    messages, topics), then the QoS and drivirl's custom data."""
    info = bag_info(path)
    pad = "{:<19}"
    print(pad.format("Files:") + "\n".ljust(20).join(info.files))
    print(pad.format("Bag path:") + str(info.path))
    print(pad.format("Bag size:") + _size_text(info.size_bytes))
    print(pad.format("Storage id:") + info.storage_id)
    if not info.complete:
        print(pad.format("Incomplete:") + "no metadata.yaml (still being recorded, or its "
              "writer died): its complete chunks so far")
    if info.ros_distro:
        print(pad.format("ROS Distro:") + info.ros_distro)
    span = max(0, info.end_ns - info.start_ns) if info.messages else 0    # integer ns
    print(pad.format("Duration:") + f"{span // 1_000_000_000}.{span % 1_000_000_000:09d}s")
    if info.messages:
        print(pad.format("Start:") + _time_text(info.start_ns))
        print(pad.format("End:") + _time_text(info.end_ns))
    else:
        print(pad.format("Start:") + "- (no messages)")
        print(pad.format("End:") + "- (no messages)")
    print(pad.format("Messages:") + str(info.messages))
    print(pad.format("Topic information:"), end="")
    for i, t in enumerate(info.topics):
        print(("" if i == 0 else " " * 19) + f"Topic: {t.topic} | Type: {t.msgtype} | "
              f"Count: {t.count} | Serialization Format: cdr | QoS: {t.qos}")
    if not info.topics:
        print("(none)")
    print("drivirl metadata:" if info.drivirl else "drivirl metadata: (none)")
    for k, v in info.drivirl.items():
        print(f"  {k}: {v}")
    return 0


def _publishers(node, conns):
    pubs = {}
    for c in conns:
        qs = getattr(c.ext, "offered_qos_profiles", None) or []
        latched = bool(qs) and all(q.durability.name == "TRANSIENT_LOCAL" for q in qs)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100 if latched else 1000,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                         else DurabilityPolicy.VOLATILE)
        pubs[c.topic] = node.create_publisher(message_class(c.msgtype), c.topic, qos)
    return pubs


def _wait_for(node, pub, n: int, timeout_s: float = 30.0) -> None:
    t_end = time.monotonic() + timeout_s
    while pub.get_subscription_count() < n and time.monotonic() < t_end:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.3)   # let reliable matching settle both ways


def play(path: Path, *, rate: float = 1.0, start_s: float = 0.0, topics=(),
         wait_for_subscribers: int = 0) -> int:
    """Republish the bag's messages in log-time order with their recorded timing / ``rate``
    (0 = no pauses, flow-controlled by acknowledgements). /clock: the bag's own, else one
    Clock per message at its log time."""
    if not rate >= 0:
        raise bagio.DataError(f"--rate must be >= 0, got {rate:g}", path=str(path))

    reader = bagio.open_reader(path)
    played = [0]               # messages published so far (the interrupted line says how many)
    with CliGuard(lambda: f"bag play stopped after {played[0]} messages") as cmd:
        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("drivirl_bag_play")
        try:
            _publish(reader, node, path, rate, start_s, topics, wait_for_subscribers, played)
        finally:
            reader.close()
            node.destroy_node()
            rclpy.try_shutdown()
    return cmd.exit_code


def _publish(reader, node, path: Path, rate: float, start_s: float, topics,
             wait_for_subscribers: int, played: list[int]) -> None:
    """``play``'s loop; ``played[0]`` counts the messages published."""
    t_wall = time.monotonic()
    conns = [c for c in reader.connections if not topics or c.topic in topics]
    if not conns:
        raise bagio.DataError(f"no topic to play (bag has {len(reader.connections)})",
                              path=str(path))
    pubs = _publishers(node, conns)
    own_clock = CLOCK in pubs
    clock = pubs[CLOCK] if own_clock else node.create_publisher(Clock, CLOCK, 10)
    first = pubs.get("/traffic") or next(iter(pubs.values()))
    if wait_for_subscribers:
        _wait_for(node, first, wait_for_subscribers)
    t0 = reader.start_time + int(start_s * 1e9)
    total = sum(c.msgcount for c in conns) if not start_s else None
    with tqdm(total=total, desc=f"bag play {Path(path).name}", unit="msg", file=sys.stderr,
              dynamic_ncols=True, mininterval=0.5) as bar:
        wall0 = time.monotonic()
        for conn, t_ns, raw in reader.messages(connections=conns, start=t0):
            if rate > 0:
                delay = wall0 + (t_ns - t0) * 1e-9 / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if not own_clock:
                clock.publish(Clock(clock=stamp_from_ns(t_ns)))
            pubs[conn.topic].publish(bytes(raw))
            played[0] += 1
            bar.update(1)
            if rate == 0 and played[0] % ACK_WINDOW == 0:
                first.wait_for_all_acked(Duration(seconds=10.0))
        for p in pubs.values():
            p.wait_for_all_acked(Duration(seconds=10.0))
    span = (reader.end_time - 1 - t0) * 1e-9        # end_time: 1 ns after the last message
    print(f"[bag play] {played[0]} messages of {len(pubs)} topics from {path} "
          f"({span:.1f} s of recording in {time.monotonic() - t_wall:.1f} s wall, rate "
          f"{rate:g}, /clock {'from the bag' if own_clock else 'one per message'})",
          flush=True)
