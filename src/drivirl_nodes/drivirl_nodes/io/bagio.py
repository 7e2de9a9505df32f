"""Bag I/O: rosbag2 directories (metadata.yaml + MCAP) written with ``rosbags``, read back with
``rosbags.highlevel.AnyReader``, recovered after a crash with the ``mcap`` stream reader.

- Full ros2msg definitions (with dependencies) are embedded for every topic, so rosbags,
  mcap_ros2 and Foxglove decode the bag without drivirl.
- Payloads are trimmed to their CDR content (Fast CDR can append uninitialized padding when
  float64 sequences are empty, which rosbags rejects; docs/architecture.md §7).
- Every closed chunk is flushed to the OS, so a ``kill -9`` loses at most the open chunk;
  ``recover_bag`` rebuilds a complete bag from the chunks that made it to disk.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.highlevel import AnyReader
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.core.types import DT_S, PASS_ID_OFFSET, TrackSet
from drivirl_nodes.io import bagcheck
from drivirl_nodes.paths import MSGS_DIR

TRAFFIC_TOPIC = "/traffic"
SNAPSHOT_TYPE = "drivirl_msgs/msg/TrafficSnapshot"
CHUNK_MAX_AGE_S = 1.0  # close (and flush) the open chunk at least this often
# While a bag is written, its custom data (source, smoothing, the replay's published count...)
# also lives in this file of the bag directory, so a recovery after kill -9 keeps it.
CUSTOM_SIDECAR = "drivirl_custom_data.yaml"


def make_typestore():
    """rosbags typestore: ROS 2 Jazzy standard types plus drivirl_msgs from their .msg files."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for f in sorted(MSGS_DIR.glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"drivirl_msgs/msg/{f.stem}"))
    store.register(types)
    return store


def message_definition(msgtype: str, store=None) -> tuple[str, str]:
    """(encoding, text) of a type's full definition with its dependencies, exactly as rosbag2
    embeds it ('ros2msg' or 'ros2idl'): the one place bags and the Foxglove bridge get it from."""
    store = store or make_typestore()
    text, _ = store.generate_msgdef(msgtype, ros_version=2)
    return ("ros2idl" if text.startswith("=" * 80 + "\nIDL: ") else "ros2msg"), text


def decode_cdr(raw: bytes | memoryview, typename: str, store) -> tuple[bytes, object]:
    """(CDR payload without trailing padding beyond 4-byte alignment, decoded rosbags message).
    The decode is needed to find the end anyway; the recorder reads /traffic frames from it."""
    raw = bytes(raw)
    msgdef = store.get_msgdef(typename)
    func = msgdef.deserialize_cdr_le if raw[1] else msgdef.deserialize_cdr_be
    msg, pos = func(raw[4:], 0, msgdef.cls, store)
    end = 4 + pos
    end += (-end) % 4
    return (raw if end >= len(raw) else raw[:end]), msg


def qos_to_rosbags(profile):
    """rclpy QoSProfile -> rosbags Qos (for the bag's offered_qos_profiles)."""
    def dur(d):
        ns = getattr(d, "nanoseconds", 0)
        if ns <= 0 or ns >= 2**63 - 1:
            return QosTime(sec=2147483647, nsec=4294967295)
        return QosTime(sec=ns // 10**9, nsec=ns % 10**9)
    return Qos(history=QosHistory(int(profile.history)), depth=int(profile.depth),
               reliability=QosReliability(int(profile.reliability)),
               durability=QosDurability(int(profile.durability)),
               deadline=dur(profile.deadline), lifespan=dur(profile.lifespan),
               liveliness=QosLiveliness(int(profile.liveliness)),
               liveliness_lease_duration=dur(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


class BagWriter:
    """A rosbag2 (MCAP, version 9) bag directory being written. Context manager.

    ``write`` takes serialized CDR bytes (e.g. from a raw rclpy subscription or
    ``rclpy.serialization.serialize_message``).
    """

    def __init__(self, path: str | Path, custom_data: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise DataError("bag exists already; choose another name", path=str(self.path))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.store = make_typestore()
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.custom: dict[str, str] = {}
        for k, v in (custom_data or {}).items():
            self._writer.set_custom_data(str(k), str(v))
            self.custom[str(k)] = str(v)
        self._writer.open()
        self._save_custom()
        if getattr(self._writer, "storage", None) is not None:
            bagcheck.install_chunk_crcs(self._writer.storage)
        self._connections: dict[str, tuple[object, str]] = {}
        self._chunk_opened = time.monotonic()
        self._chunks_flushed = 0
        self.counts: dict[str, int] = {}
        self.closed = False

    def add_topic(self, topic: str, msgtype: str, qos_profiles=()) -> None:
        """Register a topic; msgtype like 'drivirl_msgs/msg/TrafficSnapshot'. QoS: rclpy profiles."""
        if topic in self._connections:
            return
        offered = [qos_to_rosbags(q) for q in qos_profiles]
        _, msgdef = message_definition(msgtype, self.store)
        conn = self._writer.add_connection(topic, msgtype, msgdef=msgdef,
                                           rihs01=self.store.hash_rihs01(msgtype),
                                           offered_qos_profiles=offered)
        self._connections[topic] = (conn, msgtype)
        self.counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        return topic in self._connections

    def write(self, topic: str, t_ns: int, raw: bytes | memoryview):
        """Write one message; returns it decoded (rosbags class)."""
        conn, msgtype = self._connections[topic]
        data, msg = decode_cdr(raw, msgtype, self.store)
        self._writer.write(conn, int(t_ns), data)
        self.counts[topic] += 1
        self._flush_closed_chunks()
        return msg

    def set_custom_data(self, key: str, value: str, save: bool = False) -> None:
        """Custom data written into metadata.yaml at close (e.g. the recorder's frame counts);
        ``save``: also now into the side file a recovery reads (``CUSTOM_SIDECAR``)."""
        self._writer.set_custom_data(str(key), str(value))
        self.custom[str(key)] = str(value)
        if save:
            self._save_custom()

    def _save_custom(self) -> None:
        """The custom data so far, in ``CUSTOM_SIDECAR`` (written to a temporary name and
        renamed: a kill -9 leaves the previous version or this one, never half of one)."""
        tmp = self.path / f".{CUSTOM_SIDECAR}.tmp"
        tmp.write_text(yaml.safe_dump(self.custom, sort_keys=True))
        os.replace(tmp, self.path / CUSTOM_SIDECAR)

    def _flush_closed_chunks(self, force: bool = False) -> None:
        storage = getattr(self._writer, "storage", None)
        chunks = getattr(storage, "chunks", None)
        if storage is None or chunks is None:
            return
        if (force or time.monotonic() - self._chunk_opened > CHUNK_MAX_AGE_S) and \
                storage.chunk.bio.tell():
            storage.close_chunk()
        if len(chunks) != self._chunks_flushed:
            storage.bio.flush()
            self._chunks_flushed = len(chunks)
            self._chunk_opened = time.monotonic()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._writer.close()
            (self.path / CUSTOM_SIDECAR).unlink(missing_ok=True)   # now in metadata.yaml

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---- reading ---------------------------------------------------------------------------------------
def _mcap_files(path: Path) -> list[Path]:
    return sorted(path.glob("*.mcap")) if path.is_dir() else [path]


def recover_bag(path: str | Path, out: str | Path | None = None) -> Path:
    """Rebuild a complete bag from a bag directory whose writer died (no metadata.yaml).

    Reads the MCAP stream record by record until the first incomplete record, and writes every
    message found into ``out`` (default ``<path>.recovered``). The original is left untouched.
    Returns the path of the readable bag.
    """
    path = Path(path)
    out = Path(out) if out else path.with_name(path.name + ".recovered")
    if (out / "metadata.yaml").exists():
        return out
    files = _mcap_files(path)
    if not files:
        raise DataError("no .mcap file in the bag directory", path=str(path))
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[tuple[int, int, bytes]] = []
    truncated = False
    for f in files:
        with open(f, "rb") as fh:
            try:
                for rec in StreamReader(fh, skip_magic=False, emit_chunks=False,
                                        validate_crcs=True).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        messages.append((rec.channel_id, rec.log_time, bytes(rec.data)))
            except (McapError, EOFError, ValueError, OSError, Exception):  # cut mid-record
                truncated = True
    if not channels:
        raise DataError("bag holds no complete chunk (nothing recoverable)", path=str(path))
    store = make_typestore()
    writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
    for k, v in _sidecar(path).items():          # what the recorder knew (source, counts)
        writer.set_custom_data(k, v)
    writer.set_custom_data("drivirl.recovered_from", str(path))
    writer.set_custom_data("drivirl.truncated", str(truncated).lower())
    messages.sort(key=lambda m: m[1])
    for k, v in _continuity(channels, messages, store).custom_data().items():
        writer.set_custom_data(k, v)
    writer.open()
    bagcheck.install_chunk_crcs(writer.storage)
    conns = {}
    for cid, ch in channels.items():
        sch = schemas[ch.schema_id]
        qos = parse_qos(ch.metadata["offered_qos_profiles"]) \
            if ch.metadata.get("offered_qos_profiles") else ()
        rihs01 = ch.metadata.get("topic_type_hash") or _type_hash(store, sch.name, sch.data.decode())
        conns[cid] = writer.add_connection(ch.topic, sch.name, msgdef=sch.data.decode(),
                                           rihs01=rihs01, offered_qos_profiles=qos)
    for cid, t, data in messages:
        if cid in conns:
            writer.write(conns[cid], t, data)
    writer.close()
    return out


def name_files_after(bag: str | Path, name: str) -> None:
    """A closed bag's files named after ``name`` (``<dir name>.mcap`` -> ``<name>.mcap``, and
    ``metadata.yaml``'s paths): a recording made under a temporary directory name would keep
    ``.<name>.partial-<pid>.mcap`` inside its final directory. Called before the directory is
    moved into place; an unclosed bag (no metadata.yaml) is left as it is."""
    bag = Path(bag)
    meta = bag / "metadata.yaml"
    if not meta.exists():
        return
    doc = yaml.safe_load(meta.read_text())
    info = doc["rosbag2_bagfile_information"]
    renames = {rel: name + rel[len(bag.name):] for rel in info.get("relative_file_paths", [])
               if rel.startswith(bag.name) and rel != name + rel[len(bag.name):]}
    if not renames:
        return
    for old, new in renames.items():
        os.replace(bag / old, bag / new)
    info["relative_file_paths"] = [renames.get(r, r) for r in info["relative_file_paths"]]
    for f in info.get("files") or []:
        f["path"] = renames.get(f.get("path"), f.get("path"))
    tmp = bag / ".metadata.yaml.tmp"
    tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    os.replace(tmp, meta)


def saved_custom_data(path: str | Path) -> dict[str, str]:
    """The custom data of a bag directory, closed (``custom_data``) or still being written /
    left by a dead writer (its side file); {} when there is none."""
    return custom_data(path) or _sidecar(Path(path))


def _sidecar(path: Path) -> dict[str, str]:
    """The custom data a dead writer saved (``CUSTOM_SIDECAR``), {} when none is readable."""
    try:
        data = yaml.safe_load((Path(path) / CUSTOM_SIDECAR).read_text()) or {}
    except (OSError, yaml.YAMLError):
        return {}
    return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}


def _continuity(channels: dict, messages, store) -> bagcheck.FrameContinuity:
    """Frame counts of the /traffic messages that survived (log order)."""
    run = bagcheck.FrameContinuity()
    ids = {cid for cid, ch in channels.items() if ch.topic == TRAFFIC_TOPIC}
    for cid, _t, data in messages:
        if cid in ids:
            try:
                run.add(decode_cdr(data, SNAPSHOT_TYPE, store)[1].frame)
            except Exception:
                break
    return run


def _type_hash(store, msgtype: str, msgdef: str) -> str:
    """RIHS01 hash of a type: from the typestore, else from the bag's own definition text."""
    try:
        return store.hash_rihs01(msgtype)
    except Exception:  # unknown type: learn it from the embedded ros2msg text
        store.register(get_types_from_msg(msgdef, msgtype))
        return store.hash_rihs01(msgtype)


def readable_bag(path: str | Path) -> Path:
    """The path of a readable bag for ``path``: itself, or its recovery when the writer died."""
    path = Path(path)
    if not path.exists():
        raise DataError("bag not found", path=str(path))
    if path.is_dir() and not (path / "metadata.yaml").exists():
        return recover_bag(path)
    return path


def open_reader(path: str | Path):
    """AnyReader over a (possibly recovered) bag, with drivirl types as the default typestore."""
    p = readable_bag(path)
    bagcheck.verify_chunks(p)
    try:
        reader = AnyReader([p], default_typestore=make_typestore())
        reader.open()
    except Exception as exc:  # rosbags raises several types; name the bag
        raise DataError(f"cannot open bag: {exc}", path=str(p)) from None
    return reader


def read_snapshots(path: str | Path, topic: str = TRAFFIC_TOPIC):
    """Every TrafficSnapshot on ``topic`` in a bag, as conversions.Snapshot, in log-time order.

    DataError when the bag has no such topic, or the topic carries another type.
    """
    # deferred on purpose: io.conversions loads the method's core (numba, scipy, ~2 s of CPU);
    # the recorder and the Foxglove bridge import this module to write bags, never to convert
    from drivirl_nodes.io.conversions import snapshot_from_msg

    reader = open_reader(path)
    try:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            have = sorted({c.topic for c in reader.connections}) or ["(no topics)"]
            raise DataError(f"bag has no {topic} topic (topics: {', '.join(have)})", path=str(path))
        bad = [c.msgtype for c in conns if c.msgtype != SNAPSHOT_TYPE]
        if bad:
            raise DataError(f"{topic} carries {bad[0]}, expected {SNAPSHOT_TYPE}", path=str(path))
        out = []
        for conn, _t, raw in reader.messages(connections=conns):
            out.append(snapshot_from_msg(reader.deserialize(raw, conn.msgtype)))
        return out
    finally:
        reader.close()


def tracks_from_snapshots(snapshots, source: str = ""):
    """Rebuild a core TrackSet from TrafficSnapshots alone (no access to the original files).

    The snapshots carry smoothed states already, so no smoothing is applied again.
    """
    if not snapshots:
        raise DataError("no traffic snapshots", path=source or None)
    t0 = snapshots[0].t_s - snapshots[0].frame * DT_S
    sizes = [len(s.id) for s in snapshots]
    rep = lambda vals: np.repeat(np.asarray(vals), sizes)  # noqa: E731
    cat = lambda name: np.concatenate([getattr(s, name) for s in snapshots]) if sum(sizes) else np.zeros(0)  # noqa: E731
    frame = rep([s.frame for s in snapshots]).astype(np.int64)
    vid = cat("id").astype(np.int64)
    order = np.lexsort((frame, vid))
    keep = np.ones(len(order), dtype=bool)   # drop duplicate (vehicle, frame) rows (looped replay)
    keep[1:] = (vid[order][1:] != vid[order][:-1]) | (frame[order][1:] != frame[order][:-1])
    order = order[keep]
    cols = {n: cat(n)[order] for n in ("x", "y", "vx", "vy", "ax", "ay", "length", "width")}
    return TrackSet(location=snapshots[0].location, t0_s=float(t0), frame=frame[order],
                    vehicle_id=vid[order], original_id=vid[order] % PASS_ID_OFFSET,
                    lane=cat("lane")[order].astype(np.int16), source=source,
                    synthetic=bool(snapshots[0].synthetic), **cols)


def custom_data(path: str | Path) -> dict[str, str]:
    """The rosbag2 custom data of a closed bag directory ({} when it has none)."""
    meta = Path(path) / "metadata.yaml"
    if not meta.exists():
        return {}
    with open(meta) as fh:
        info = (yaml.safe_load(fh) or {}).get("rosbag2_bagfile_information", {})
    return {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}


@dataclass(frozen=True)
class TrafficRead:
    """The /traffic snapshots of a bag and their frame counts."""

    snapshots: list
    integrity: bagcheck.TrafficIntegrity
    path: Path                  # the readable bag (itself or its recovery)


def read_traffic(path: str | Path, topic: str = TRAFFIC_TOPIC) -> TrafficRead:
    """Snapshots + frame counts of a bag (recovered first when its writer died). DataError (one
    line) on damaged chunks or snapshots from several sources; gaps are the caller's call."""
    p = readable_bag(path)
    snaps = read_snapshots(p, topic)
    bagcheck.check_single_source(snaps, path)
    data = custom_data(p)
    info = bagcheck.integrity([s.frame for s in snaps], data,
                              truncated=data.get("drivirl.truncated") == "true")
    return TrafficRead(snaps, info, p)
