"""Offline training orchestration (no rclpy node): bags/files -> TrackSet + Road -> protocol ->
weights files. Used by the trainer node, ``ros2_ws/start_training.py`` and the report.

- ``load_bag(path)``: tracks rebuilt from ``/traffic`` alone (``bagio.read_snapshots`` +
  ``bagio.tracks_from_snapshots``; no access to the original NGSIM file), the road from the bag's
  latched ``/road`` (``conversions.road_from_msg``) or ``core.road.load_road(location)``. A bag
  whose writer was killed is recovered first (``bagio.recover_bag``: complete chunks only).
  Every problem is one ``DataError`` line.
- ``train(sources, config, ...)``: ``core.protocol.run_protocol`` with the drivers mapped over a
  Dask distributed cluster (a ``LocalCluster`` on the available cores by default, an existing
  scheduler by address, or ``'serial'``), with a tqdm progress bar over drivers. Each driver's
  fit is a pure function of (tracks, road, driver, config), so the parallel result equals the
  serial one.
- ``write_weights(result, out_dir)``: ``<out>/<driver>.yaml`` + ``<out>/general.yaml`` (proposed
  variant) and ``<out>/<variant>/...`` for the ablations (``core.reward.save_weights``).
"""
from __future__ import annotations

import contextlib
import os
import pickle
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.core.road import Road, load_road
from drivirl_nodes.core.types import TrackSet

ROAD_TOPIC = "/road"
TRAFFIC_TOPIC = "/traffic"
PKG_PARENT = Path(__file__).resolve().parents[1]   # src/drivirl_nodes (for Dask workers' path)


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

    @property
    def source(self) -> tuple[TrackSet, Road]:
        return self.tracks, self.road


def _one_line(exc: Exception) -> str:
    return " ".join(str(exc).split())


def _bag_road(reader, path: Path):
    """Last RoadDescription on /road, or None when the bag has no /road topic."""
    from drivirl_nodes.conversions import road_from_msg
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
    from rosbags.rosbag2 import Reader
    try:
        with Reader(path) as r:
            return [(c.topic, c.msgtype) for c in r.connections]
    except Exception:
        return []


def _unknown_types(listed: list[tuple[str, str]], store) -> list[tuple[str, str]]:
    known = set(store.fielddefs)
    return [(topic, t) for topic, t in listed if t not in known]


def load_bag(path: str | Path, location: str | None = None,
             traffic_topic: str = TRAFFIC_TOPIC) -> BagData:
    """TrackSet + Road from one bag directory (rosbag2, MCAP). DataError (one line) on bad bags.

    ``location`` overrides the road: ``load_road(location)`` instead of the bag's ``/road``.
    """
    from drivirl_nodes import bagio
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
    listed = _listed_connections(Path(readable))
    unknown = _unknown_types(listed, bagio.make_typestore())
    try:
        reader = bagio.open_reader(readable)
    except DataError as exc:
        if unknown:
            what = ", ".join(f"{t} on {topic}" for topic, t in unknown)
            raise DataError(f"unknown message type(s) {what}: neither ROS 2 Jazzy nor drivirl_msgs, "
                            "and the bag's embedded definition cannot be used", path=str(p)) from None
        raise DataError(_one_line(Exception(getattr(exc, "reason", str(exc)))), path=str(p)) from None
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
        snaps = bagio.read_snapshots(readable, traffic_topic)
    except DataError as exc:
        raise DataError(getattr(exc, "reason", str(exc)), path=str(p)) from None
    except Exception as exc:
        raise DataError(f"cannot decode {traffic_topic}: {_one_line(exc)}", path=str(p)) from None
    if not snaps:
        raise DataError(f"bag has no {traffic_topic} messages", path=str(p))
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
    return BagData(p, Path(readable), tracks, road, road_from, truncated, counts)


def load_sources(bags: Sequence[str | Path] = (), data: Sequence[str | Path] = (),
                 location: str | None = None) -> tuple[list[tuple[TrackSet, Road]], list[str]]:
    """(sources, labels) from bags and/or source files (``core.sources.load_source``)."""
    from drivirl_nodes.core import sources as core_sources
    out, labels = [], []
    for b in bags:
        bd = load_bag(b, location)
        out.append(bd.source)
        labels.append(f"bag {bd.path}" + (" (truncated, recovered)" if bd.truncated else "")
                      + f"; road from {bd.road_from}")
    for d in data:
        src = core_sources.load_source(d, location)
        out.append((src.tracks, src.road))
        labels.append(src.label)
    if not out:
        raise DataError("no input: give at least one bag or data source")
    return out, labels


# ---- parallel map ------------------------------------------------------------------------------
def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="driver", disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, leave=True)


def serial_map(progress: bool = True, desc: str = "drivers") -> Callable:
    """A ``map``-like function (fn, *iterables) -> list, with a tqdm bar."""
    def fn_map(fn, *iterables):
        items = list(zip(*iterables))
        out = []
        with _progress(len(items), desc, progress) as bar:
            for args in items:
                out.append(fn(*args))
                bar.update(1)
        return out
    return fn_map


def dask_map(client, progress: bool = True, desc: str = "drivers") -> Callable:
    """A ``map``-like function over a distributed Client: one task per item, results in input
    order, a tqdm bar advancing as tasks complete; a task's exception is re-raised."""
    from distributed import as_completed

    def fn_map(fn, *iterables):
        cols = [list(it) for it in iterables]
        if not cols or not cols[0]:
            return []
        futures = client.map(fn, *cols, pure=False)
        with _progress(len(futures), desc, progress) as bar:
            for _ in as_completed(futures):
                bar.update(1)
        return client.gather(futures)
    return fn_map


def _worker_env() -> None:
    """Workers import drivirl_nodes by module path: make sure they can (spawned processes)."""
    parts = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if str(PKG_PARENT) not in parts:
        os.environ["PYTHONPATH"] = os.pathsep.join([str(PKG_PARENT), *parts])
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def parallel_map(scheduler: str | None = "local", n_workers: int | None = None,
                 progress: bool = True, desc: str = "drivers") -> Iterator[Callable]:
    """The map function of a training run.

    scheduler: 'serial' (or None/'' with n_workers == 1) -> in this process; 'local' (default)
    -> a Dask ``LocalCluster`` with ``n_workers`` single-threaded worker processes (default: the
    available cores); anything else -> the address of a running Dask scheduler
    (``tcp://host:8786``), to scale out.
    """
    if scheduler in (None, "", "serial") or (scheduler == "local" and n_workers == 1
                                             and False):
        yield serial_map(progress, desc)
        return
    import logging

    from distributed import Client, LocalCluster
    _worker_env()
    if scheduler == "local":
        n = int(n_workers or available_cores())
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    else:
        cluster = None
        client = Client(scheduler)
    try:
        yield dask_map(client, progress, desc)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ---- training ------------------------------------------------------------------------------------
def train(sources: list[tuple[TrackSet, Road]], config, drivers=None, variants=None,
          scheduler: str | None = "local", n_workers: int | None = None, progress: bool = True):
    """``core.protocol.run_protocol`` with the drivers on Dask (see ``parallel_map``)."""
    from drivirl_nodes.core import protocol
    variants = tuple(variants or protocol.VARIANTS)
    with parallel_map(scheduler, n_workers, progress) as fn_map:
        return protocol.run_protocol(sources, config, drivers=drivers, variants=variants,
                                     map_fn=fn_map)


def _variant_weights(result) -> dict[str, tuple[object, dict]]:
    """{variant: (general RewardWeights, {driver: RewardWeights})} from a ProtocolResult."""
    general = getattr(result, "general", None) or getattr(result, "general_weights", {}) or {}
    personal = getattr(result, "personalized", None) or \
        getattr(result, "personalized_weights", {}) or {}
    out = {}
    for variant in set(general) | {v for per in personal.values() for v in
                                    (per if isinstance(per, dict) else {})}:
        out[variant] = (general.get(variant), {})
    # personalized may be {driver: {variant: w}} or {variant: {driver: w}}
    for k, per in personal.items():
        if not isinstance(per, dict):
            continue
        for k2, w in per.items():
            if k in out or k2 not in out and str(k) in out:
                variant, driver = k, k2
            else:
                variant, driver = k2, k
            out.setdefault(variant, (general.get(variant), {}))[1][str(driver)] = w
    return out


def write_weights(result, out_dir: str | Path, run_summary: dict | None = None) -> list[Path]:
    """Weights files of a protocol result: proposed in ``out_dir``, ablations in
    ``out_dir/<variant>/``; ``run_summary`` is merged into every file's summary."""
    from dataclasses import replace

    from drivirl_nodes.core.reward import save_weights
    out = Path(out_dir)
    written = []
    for variant, (general, per_driver) in sorted(_variant_weights(result).items()):
        d = out if variant == "proposed" else out / variant
        items = [(str(k), w) for k, w in sorted(per_driver.items(), key=lambda kv: _driver_key(kv[0]))]
        if general is not None:
            items.append(("general", general))
        for name, w in items:
            summary = {**(w.summary or {}), "variant": variant, **(run_summary or {})}
            written.append(save_weights(replace(w, summary=summary), d / f"{name}.yaml"))
    return written


def _driver_key(d) -> tuple:
    s = str(d)
    return (0, int(s), s) if s.lstrip("-").isdigit() else (1, 0, s)


def save_result(result, path: str | Path) -> Path:
    """Pickle a ProtocolResult (the report reuses a training run's result)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as fh:
        pickle.dump(result, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return p


def load_result(path: str | Path):
    with open(path, "rb") as fh:
        return pickle.load(fh)


def parse_drivers(values: Iterable) -> list[int] | None:
    """Driver ids from CLI/parameter values; empty or [0] -> None (all with min_scenes)."""
    ids = [int(v) for v in values if str(v).strip() not in ("", "0")]
    return ids or None
