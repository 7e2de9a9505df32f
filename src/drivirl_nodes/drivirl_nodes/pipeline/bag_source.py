"""Bags as a traffic source: tracks rebuilt from ``/traffic`` alone (``bagio.read_traffic`` +
``bagio.tracks_from_snapshots``; no access to the original NGSIM file), the road from the bag's
latched ``/road`` (``conversions.road_from_msg``) or ``core.road.load_road(location)``. A bag
whose writer was killed is recovered first (``bagio.recover_bag``: complete chunks only); a
closed-loop recording is refused (its ego is simulated). Every problem is one ``DataError`` line.
The source registry (``pipeline.sources``) reads bags through :func:`load_bag`.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from rosbags.rosbag2 import Reader

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.core.road import Road, load_road
from drivirl_nodes.core.types import TrackSet
from drivirl_nodes.io import bagcheck, bagio
from drivirl_nodes.io.conversions import road_from_msg

ROAD_TOPIC = "/road"
TRAFFIC_TOPIC = "/traffic"


# ---- bags ------------------------------------------------------------------------------------
@dataclass
class BagData:
    """Tracks and road rebuilt from one recorded bag."""

    path: Path                    # the bag as given
    readable_path: Path           # itself, or its recovery (``<path>.recovered``)
    tracks: TrackSet
    road: Road
    road_from: str                # '/road' (the bag's latched topic) or 'location:<name>'
    truncated: bool               # the writer died; only its complete chunks were read
    counts: dict[str, int] = field(default_factory=dict)   # messages per topic
    integrity: bagcheck.TrafficIntegrity | None = None   # of /traffic
    source_key: tuple = ()        # bagcheck.source_key: location, time base, frame range

    @property
    def source(self) -> tuple[TrackSet, Road]:
        return self.tracks, self.road


def _one_line(exc: BaseException | str) -> str:
    return " ".join(str(exc).split())


def _bag_road(reader, path: Path):
    """Last RoadDescription on /road, or None when the bag has no /road topic."""
    conns = [c for c in reader.connections if c.topic == ROAD_TOPIC]
    if not conns:
        return None
    if any(c.msgtype != "drivirl_msgs/msg/RoadDescription" for c in conns):
        raise DataError(f"{ROAD_TOPIC} carries {conns[0].msgtype}, expected "
                        "drivirl_msgs/msg/RoadDescription", path=str(path))
    last = None
    for conn, _t, raw in reader.messages(connections=conns):
        last = reader.deserialize(raw, conn.msgtype)
    if last is None:
        return None
    try:
        return road_from_msg(last)
    except ValueError as exc:
        raise DataError(f"bad {ROAD_TOPIC} message: {_one_line(exc)}", path=str(path)) from None


def _listed_connections(path: Path) -> list[tuple[str, str]]:
    """(topic, msgtype) of every connection the bag lists, without decoding anything."""
    try:
        with Reader(path) as r:
            return [(c.topic, c.msgtype) for c in r.connections]
    except Exception:
        return []


def _unknown_types(listed: list[tuple[str, str]], store) -> list[tuple[str, str]]:
    known = set(store.fielddefs)
    return [(topic, t) for topic, t in listed if t not in known]


CLOSED_LOOP_BAG_KEY = "drivirl.closed_loop_ego"   # bag custom data: the simulated ego's id


def closed_loop_ego(bag_dir: Path) -> str | None:
    """The simulated ego of a closed-loop recording (its metadata's custom data), else None."""
    meta = Path(bag_dir) / "metadata.yaml"
    if not meta.is_file():
        return None
    try:
        doc = yaml.safe_load(meta.read_text()) or {}
    except yaml.YAMLError:
        return None                       # the reader reports a broken metadata file
    custom = (doc.get("rosbag2_bagfile_information") or {}).get("custom_data") or {}
    value = custom.get(CLOSED_LOOP_BAG_KEY)
    return None if value is None else str(value)


def is_bag(path: Path) -> bool:
    """A rosbag2 directory (metadata.yaml or MCAP files) or one .mcap file."""
    return (path.is_dir() and ((path / "metadata.yaml").exists() or any(path.glob("*.mcap")))) \
        or path.suffix == ".mcap"


def load_bag(path: str | Path, location: str | None = None,
             traffic_topic: str = TRAFFIC_TOPIC, allow_gaps: bool = False) -> BagData:
    """TrackSet + Road from one bag directory (rosbag2, MCAP). DataError (one line) on bad bags:
    damaged chunks, snapshots of several sources, and (unless ``allow_gaps``) lost or duplicated
    /traffic frames. The frame counts are printed to stderr either way.

    ``location`` overrides the road: ``load_road(location)`` instead of the bag's ``/road``.
    """
    p = Path(path)
    if not p.exists():
        raise DataError("bag not found", path=str(p))
    if p.is_dir() and not (p / "metadata.yaml").exists() and not any(p.glob("*.mcap")):
        raise DataError("not a bag: no metadata.yaml and no .mcap file", path=str(p))
    try:
        readable = bagio.readable_bag(p)
    except DataError as exc:
        raise DataError(getattr(exc, "reason", str(exc)), path=str(p)) from None
    except Exception as exc:  # the mcap/rosbags stack raises many types on broken files
        raise DataError(f"cannot recover bag: {_one_line(exc)}", path=str(p)) from None
    truncated = Path(readable) != p
    sim_ego = closed_loop_ego(Path(readable))
    if sim_ego is not None:
        raise DataError(f"closed-loop recording (ego {sim_ego} was simulated, not driven by its "
                        "human): not training data; record an open-loop replay instead",
                        path=str(p))
    listed = _listed_connections(Path(readable))
    unknown = _unknown_types(listed, bagio.make_typestore())
    try:
        reader = bagio.open_reader(readable)
    except DataError as exc:
        if unknown:
            what = ", ".join(f"{t} on {topic}" for topic, t in unknown)
            raise DataError(f"unknown message type(s) {what}: neither ROS 2 Jazzy nor "
                            "drivirl_msgs, and the bag's embedded definition cannot be used",
                            path=str(p)) from None
        raise DataError(_one_line(getattr(exc, "reason", exc)), path=str(p)) from None
    try:
        counts = {c.topic: int(c.msgcount) for c in reader.connections}
        if not reader.connections or sum(counts.values()) == 0:
            raise DataError("bag is empty: no messages", path=str(p))
        road = None if location else _bag_road(reader, p)
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"cannot read bag: {_one_line(exc)}", path=str(p)) from None
    finally:
        reader.close()
    try:
        traffic = bagio.read_traffic(readable, traffic_topic)
    except DataError as exc:
        raise DataError(getattr(exc, "reason", str(exc)), path=str(p)) from None
    except Exception as exc:
        raise DataError(f"cannot decode {traffic_topic}: {_one_line(exc)}", path=str(p)) from None
    snaps = traffic.snapshots
    if not snaps:
        raise DataError(f"bag has no {traffic_topic} messages", path=str(p))
    print(f"[drivirl] bag {p}: {traffic.integrity.summary()}", file=sys.stderr, flush=True)
    if traffic.integrity.lossy and not allow_gaps:
        raise bagcheck.gaps_error(p, traffic.integrity)
    tracks = bagio.tracks_from_snapshots(snaps, source=str(p))
    if road is not None:
        road_from = ROAD_TOPIC
    else:
        name = location or tracks.location
        try:
            road = load_road(name)
        except Exception as exc:
            raise DataError(f"bag has no {ROAD_TOPIC} and no road description for location "
                            f"{name!r}: {_one_line(exc)}", path=str(p)) from None
        road_from = f"location:{name}"
    return BagData(p, Path(readable), tracks, road, road_from, truncated, counts,
                   traffic.integrity, bagcheck.source_key(snaps))
