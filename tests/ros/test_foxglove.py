"""Live Foxglove bridge: ``replay --foxglove PORT`` / ``online --foxglove PORT`` and real
WebSocket clients speaking the Foxglove WebSocket protocol (the ``websockets`` package).

The client decodes what it receives with ``mcap_ros2``'s decoder from the advertised schema
alone (no drivirl types), and the values must equal the published snapshots. A second client
that subscribes and never reads must not make the recorder lose anything.
"""
from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")
websockets = pytest.importorskip("websockets")

from mcap.records import Schema  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402

from drivirl_nodes.core.reward import save_weights  # noqa: E402
from drivirl_nodes.io import bagio  # noqa: E402
from drivirl_nodes.io import conversions as cv  # noqa: E402
from drivirl_nodes.pipeline import online, sources  # noqa: E402
from drivirl_nodes.ros import launch  # noqa: E402

WS = Path(__file__).resolve().parents[2] / "ros2_ws"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01   # binary opcodes of the server: message data, server time
TIME = 0x02
SUBSCRIBE_AFTER_S = 1.0   # from the last advertisement a client waits for to its subscription


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Received:
    """What one client saw: advertised channels by topic and the binary messages by topic."""

    server_info: dict
    channels: dict[str, dict]
    messages: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)
    times_ns: list[int] = field(default_factory=list)
    texts: list[dict] = field(default_factory=list)     # JSON ops after the subscription

    def decoded(self, topic: str) -> list:
        ch = self.channels[topic]
        assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg", ch
        schema = Schema(id=1, name=ch["schemaName"], encoding=ch["schemaEncoding"],
                        data=ch["schema"].encode())
        decode = DecoderFactory().decoder_for("cdr", schema)
        return [decode(payload) for _, payload in self.messages.get(topic, [])]


async def connect(port: int, timeout_s: float = 60.0, **kw):
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                            max_size=None, **kw)
        except OSError:
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.2)


async def handshake(ws, topics: list[str], timeout_s: float = 60.0) -> Received:
    """serverInfo, then advertisements until every topic is there; subscribes to them."""
    info = json.loads(await asyncio.wait_for(ws.recv(), timeout_s))
    assert info["op"] == "serverInfo", info
    channels: dict[str, dict] = {}
    t_end = time.monotonic() + timeout_s
    while not all(t in channels for t in topics):
        msg = await asyncio.wait_for(ws.recv(), max(0.1, t_end - time.monotonic()))
        if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
            channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})
    # not at once: foxglove-sdk registers a new channel's client sinks asynchronously, and a
    # subscription that races the registration can stay empty (seen in CI: 0 of 601 /traffic
    # frames while the bridge forwarded all 601; cf. foxglove-sdk PR #533). A real app
    # subscribes when a panel asks for a topic, well after the advertisement.
    await asyncio.sleep(SUBSCRIBE_AFTER_S)
    subs = [{"id": i, "channelId": channels[t]["id"]} for i, t in enumerate(topics)]
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
    return Received(info, channels)


def take_binary(rx: Received, topics: list[str], data: bytes) -> None:
    """Message data: opcode u8, subscription id u32, log time u64, payload (little endian);
    time: opcode u8, timestamp u64."""
    if data[0] == TIME:
        rx.times_ns.append(struct.unpack_from("<Q", data, 1)[0])
        return
    op, sub_id, t_ns = struct.unpack_from("<BIQ", data)
    assert op == MESSAGE_DATA, op
    rx.messages.setdefault(topics[sub_id], []).append((t_ns, data[13:]))


async def collect(ws, rx: Received, topics: list[str], done, idle_s: float = 3.0) -> None:
    """Binary messages until ``done()`` and ``idle_s`` without data, or until ``done()`` and
    the server has closed the connection (every message it sent has been read: the client
    raises ConnectionClosed only after them)."""
    t_idle = None
    while True:
        try:
            msg = await asyncio.wait_for(ws.recv(), 0.5)
        except (TimeoutError, websockets.ConnectionClosed) as exc:
            if done() and isinstance(exc, websockets.ConnectionClosed):
                return
            if done():
                t_idle = t_idle or time.monotonic()
                if time.monotonic() - t_idle > idle_s:
                    return
            continue
        if isinstance(msg, bytes):
            take_binary(rx, topics, msg)
        else:
            rx.texts.append(json.loads(msg))


def slow_socket(port: int) -> socket.socket:
    """A connected socket with a tiny receive buffer: a client that never reads fills it fast."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    return s


def start_script(script: str, *args, data: bool = True) -> subprocess.Popen:
    env = dict(os.environ)
    if not data:
        env.pop("DRIVIRL_DATA", None)     # the built-in synthetic default
    return subprocess.Popen([sys.executable, str(WS / script), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env)


def assert_snapshot_equal(msg, s: cv.Snapshot) -> None:
    assert int(msg.frame) == s.frame and msg.location == s.location
    assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == \
        cv.stamp_ns(cv.stamp_from_seconds(s.t_s))
    assert np.array_equal(np.asarray(msg.id, dtype=np.int64), s.id)
    assert np.array_equal(np.asarray(msg.lane, dtype=np.int16), s.lane)
    for name in cv.SNAPSHOT_FLOAT_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(msg, name), dtype=float), getattr(s, name),
                                   rtol=0, atol=1e-9, err_msg=name)


async def _drain(ws) -> int:
    """Message-data frames still readable on a (stalled) client: its backlog, the rest dropped."""
    n = 0
    try:
        while True:
            msg = await asyncio.wait_for(ws.recv(), 2.0)
            n += isinstance(msg, bytes) and msg[0] == MESSAGE_DATA
    except TimeoutError:
        return n
    except websockets.ConnectionClosed as exc:   # the server may drop a hopeless client
        print(f"stalled client closed by the server: {exc}")
        return n


def watch(proc: subprocess.Popen, port: int, topics: list[str], stalled: list[str] | None = None,
          timeout_s: float = 600.0) -> tuple[Received, int, str]:
    """A reading client on ``topics`` (and a client that subscribes to ``stalled`` and never
    reads) until the script ends; returns what the reader got, the stalled client's count and
    the script's output. The script is stopped (SIGINT first) whatever happens."""
    async def session():
        fast = await connect(port)
        rx = await handshake(fast, topics)
        slow = None
        if stalled:
            slow = await connect(port, sock=slow_socket(port), max_queue=1, ping_interval=None)
            await handshake(slow, stalled)
            slow.transport.pause_reading()     # from now on this client never reads
        await collect(fast, rx, topics, done=lambda: proc.poll() is not None)
        n_slow = 0
        if slow is not None:
            slow.transport.resume_reading()
            n_slow = await _drain(slow)
            await slow.close()
        await fast.close()
        return rx, n_slow

    try:
        rx, n_slow = asyncio.run(asyncio.wait_for(session(), timeout_s))
        out, _ = proc.communicate(timeout=120)
    finally:
        launch.stop([proc])   # SIGINT first: the script stops its node processes itself
    assert proc.returncode == 0, out[-3000:]
    return rx, n_slow, out


def _summary(out: str) -> list[str]:
    """The lines of a run that say who published, forwarded and recorded what."""
    return [ln for ln in out.splitlines()
            if "[planner]" in ln or "[foxglove_bridge] stopped" in ln or "WARN" in ln
            or "subscribing again" in ln or "published" in ln or "/traffic frames" in ln
            or "bridging" in ln]


def test_replay_foxglove_live_traffic_decodes_from_the_schema(tmp_path, i80_path):
    port = free_port()
    # rate 5: 12 s of streaming, so a client that subscribes a few seconds late (load) still
    # sees most of it; at rate 20 the whole minute was over in 3 s
    proc = start_script("start_replay.py", "--source", str(i80_path), "--rate", "5",
                        "--foxglove", str(port), "--bags-dir", str(tmp_path), "--bag", "fx")
    rx, _, out = watch(proc, port, ["/traffic", "/road", "/clock", "/markers"])
    print("\n".join(_summary(out)))
    assert rx.server_info["name"] == "drivirl"
    ch = rx.channels["/traffic"]
    assert ch["schemaName"] == "drivirl_msgs/msg/TrafficSnapshot"
    _, definition = bagio.message_definition(ch["schemaName"])
    assert ch["schema"] == definition          # the text rosbag2 embeds, dependencies included
    assert "MSG: std_msgs/Header" in ch["schema"]

    src = sources.load_source(i80_path)
    published = {s.frame: s for s in cv.snapshots_from_tracks(src.tracks)}
    live = rx.decoded("/traffic")
    assert len(live) >= 10, (f"only {len(live)} of {len(published)} frames reached the client",
                             {k: len(v) for k, v in rx.messages.items()}, rx.texts[:5],
                             {t: c["id"] for t, c in rx.channels.items()})
    for msg in live:
        assert_snapshot_equal(msg, published[int(msg.frame)])
    stamps = [t for t, _ in rx.messages["/traffic"]]
    t_first = cv.stamp_ns(cv.stamp_from_seconds(min(s.t_s for s in published.values())))
    assert stamps == sorted(stamps) and min(stamps) >= t_first, "log time = sim time"
    assert rx.times_ns and min(rx.times_ns) >= t_first, "server time follows /clock"
    road = rx.decoded("/road")
    assert len(road) >= 1 and road[0].name == src.road.name   # latched: a late client gets it
    markers = rx.decoded("/markers")
    assert markers and all(m.header.frame_id == "road" for a in markers for m in a.markers)
    recorded = bagio.read_snapshots(tmp_path / "fx")
    assert [s.frame for s in recorded] == sorted(published)
    print(f"client: {len(live)}/{len(published)} /traffic frames, {len(markers)} /markers")


def test_a_stalled_client_costs_the_recorder_nothing(tmp_path):
    """Synthetic default (3 min, ~5 kB per frame: more than the server's socket buffers), so
    the client that never reads really overflows its backlog."""
    port = free_port()
    proc = start_script("start_replay.py", "--rate", "40", "--foxglove", str(port),
                        "--bags-dir", str(tmp_path), "--bag", "stall", data=False)
    rx, n_slow, out = watch(proc, port, ["/traffic"], stalled=["/traffic"])
    print("\n".join(_summary(out)))
    # the bridge stopped by itself on the script's SIGTERM, its stalled client still
    # connected (it used to hang in the SDK's graceful stop until its SIGKILL, 15 s later)
    assert "[foxglove_bridge] stopped; forwarded" in out, out[-3000:]
    published = int(out.split(" snapshots published")[0].rsplit(" ", 1)[1])
    recorded = bagio.read_snapshots(tmp_path / "stall")
    assert published == 1800 and [s.frame for s in recorded] == list(range(1800)), \
        "the recorder lost frames"
    n_fast = len(rx.messages["/traffic"])
    assert n_slow < n_fast - 100, f"the stalled client was not stalled ({n_slow} of {n_fast})"
    print(f"reading client: {n_fast}/{published} frames; stalled client: {n_slow} "
          f"(the rest dropped for it); recorder: {len(recorded)}/{published}")


def _bag_messages(bag: Path, topic: str) -> list:
    reader = bagio.open_reader(bag)
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        return [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(conns)]
    finally:
        reader.close()


def test_online_foxglove_markers_and_plan(tmp_path, i80_path):
    """online --foxglove: /planner/plan live equals the recorded plans; /markers carry the
    traffic boxes and ids, the ego, and candidates coloured by probability. 15 s of streaming at
    2x: the client subscribes while plans are still coming (it may miss the first ones)."""
    src = sources.load_source(i80_path)
    t = src.tracks
    ego = max((int(v) for v in t.vehicle_ids() if t.frame[t.rows_of(int(v))][0] <= 20),
              key=lambda v: len(t.rows_of(v)))
    save_weights(online.fit_quick_weights(t, src.road, ego, max_scenes=8, epochs=100),
                 tmp_path / f"{ego}.yaml")
    port = free_port()
    bag = f"online_fx_{port}"
    proc = start_script("start_online.py", "--source", str(i80_path), "--ego", str(ego),
                        "--mode", "log-replay", "--rate", "2", "--duration", "30",
                        "--weights-dir", str(tmp_path), "--foxglove", str(port), "--bag", bag)
    try:
        rx, _, out = watch(proc, port, ["/planner/plan", "/markers", "/diagnostics"])
        plans = rx.decoded("/planner/plan")
        recorded = {(p.header.stamp.sec, p.header.stamp.nanosec): p
                    for p in _bag_messages(launch.ROOT / "bags" / bag, "/planner/plan")}
    finally:
        shutil.rmtree(launch.ROOT / "bags" / bag, ignore_errors=True)
    got = {k: len(v) for k, v in rx.messages.items()}
    print("\n".join(_summary(out)))
    assert len(plans) >= 3, (got, {t: c["id"] for t, c in rx.channels.items()}, rx.texts[:5])
    for p in plans:
        r = recorded[(p.header.stamp.sec, p.header.stamp.nanosec)]
        assert p.vehicle_id == ego == r.vehicle_id and len(p.x) == len(r.x) > 0
        for name in ("x", "y", "vx", "vy", "ax", "ay"):
            np.testing.assert_allclose(getattr(p, name), getattr(r, name), rtol=0, atol=1e-9)
    arrays = rx.decoded("/markers")
    by_ns: dict[str, list] = {}
    for a in arrays:
        for m in a.markers:
            by_ns.setdefault(m.ns, []).append(m)
    assert {"vehicles", "vehicle_ids", "lanes", f"planner_{ego}"} <= set(by_ns), set(by_ns)
    assert any(m.text == f"ego {ego}" for m in by_ns["vehicle_ids"])
    cands = [m for m in by_ns[f"planner_{ego}"] if m.type == 4 and m.id < 900]  # LINE_STRIP
    colours = {(round(m.color.r, 3), round(m.color.g, 3), round(m.color.b, 3)) for m in cands}
    assert len(cands) > 10 and len(colours) > 3, "candidates coloured by probability"
    assert any(m.id == 900 and m.scale.x >= 0.5 for m in by_ns[f"planner_{ego}"]), "the plan"
    diags = rx.decoded("/diagnostics")
    keys = {kv.key for d in diags for s in d.status for kv in s.values}
    assert {"latency_median_ms", "human_likeness_last_m"} <= keys
    print(f"online: {len(plans)} plans, {len(arrays)} marker arrays, {len(diags)} diagnostics")
