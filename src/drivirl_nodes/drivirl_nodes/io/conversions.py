"""Conversions between core arrays and drivirl_msgs / standard messages (the shell's only glue).

Arrays cross the boundary as ``array.array`` built from raw bytes (fast: no per-element Python
checks) and come back as zero-copy ``numpy.frombuffer`` views.
"""
from __future__ import annotations

import array
from dataclasses import dataclass, replace

import numpy as np
import yaml
from builtin_interfaces.msg import Time
from drivirl_msgs.msg import (
    CandidateSet,
    ClosedLoopReference,
    OnlineCurvePoint,
    RewardWeights,
    RoadDescription,
    TrafficForecast,
    TrafficSnapshot,
    Trajectory,
    WorldStart,
)

from drivirl_nodes.core.closed_loop import OVERRIDDEN_FIELDS, Overridden, PeriodStart
from drivirl_nodes.core.reward import RewardWeights as CoreWeights
from drivirl_nodes.core.reward import plain_data
from drivirl_nodes.core.road import Lane, Road
from drivirl_nodes.core.types import TrackSet

ROAD_FRAME = "road"

# Bounds of a usable received value (far beyond any real road; they keep every later product
# finite). A message outside them is refused as a whole, never partly used.
MAX_ABS_POSITION_M = 1e7
MAX_ABS_SPEED_MPS = 1e3
MAX_ABS_ACCEL_MPS2 = 1e4
MAX_SIZE_M = 1e3
_SNAPSHOT_BOUNDS = {"x": MAX_ABS_POSITION_M, "y": MAX_ABS_POSITION_M, "vx": MAX_ABS_SPEED_MPS,
                    "vy": MAX_ABS_SPEED_MPS, "ax": MAX_ABS_ACCEL_MPS2, "ay": MAX_ABS_ACCEL_MPS2,
                    "length": MAX_SIZE_M, "width": MAX_SIZE_M}


class MessageError(ValueError):
    """A received message that cannot be used; names the message type and the field."""

    def __init__(self, msg_type: str, field: str, reason: str) -> None:
        self.msg_type, self.field, self.reason = msg_type, field, reason
        super().__init__(f"{msg_type} field {field!r}: {reason}")


def check_values(msg_type: str, field: str, values: np.ndarray, bound: float | None = None,
                 minimum: float | None = None) -> np.ndarray:
    """The one check of received numbers: finite, |v| <= bound, v >= minimum (MessageError
    naming the field and the first bad index)."""
    v = np.asarray(values, dtype=float)
    bad = ~np.isfinite(v)
    what = "non-finite"
    if not bad.any() and bound is not None:
        bad, what = np.abs(v) > bound, f"beyond +-{bound:g}"
    if not bad.any() and minimum is not None:
        bad, what = v < minimum, f"below {minimum:g}"
    if bad.any():
        i = int(np.flatnonzero(bad.ravel())[0])
        raise MessageError(msg_type, field, f"{what} value {float(v.ravel()[i])!r} at index {i}")
    return values


def check_ids(msg_type: str, ids: np.ndarray) -> np.ndarray:
    """Vehicle ids: unique (two rows of one vehicle would mix two states) and >= 0."""
    if ids.size and (ids.min() < 0 or np.unique(ids).size != ids.size):
        dup = ids[np.flatnonzero(np.diff(np.sort(ids)) == 0)]
        why = f"duplicate id {int(dup[0])}" if dup.size else f"negative id {int(ids.min())}"
        raise MessageError(msg_type, "id", why)
    return ids
_TYPECODES = {np.float64: "d", np.int64: "q", np.int32: "i", np.int16: "h", np.int8: "b",
              np.uint32: "I"}


def to_array(values: np.ndarray, dtype: type = np.float64) -> array.array:
    """numpy -> array.array of the message field's type, without per-element checks."""
    out = array.array(_TYPECODES[dtype])
    out.frombytes(np.ascontiguousarray(values, dtype=dtype).tobytes())
    return out


def from_array(values, dtype: type = np.float64) -> np.ndarray:
    """A message sequence field -> numpy array (a copy: safe after the message is gone)."""
    if isinstance(values, array.array):
        return np.frombuffer(values, dtype=dtype).copy()
    return np.asarray(values, dtype=dtype)


STAMP_RESOLUTION_NS = 1_000      # what a float64 of epoch seconds holds (its step: ~0.24 us)


def stamp_from_seconds(t_s: float) -> Time:
    """Seconds since the epoch -> builtin_interfaces/Time, rounded to the microsecond: the
    nanosecond digits of a float64 epoch time are rounding noise (1113433136.1 s would be
    stamped ...100000143 ns, and 300 frames would last 29.900000129 s in ``bag info``); so
    stamps, log times and durations are whole microseconds, and seconds -> stamp -> seconds
    -> stamp gives the same stamp."""
    return stamp_from_ns(ns_from_seconds(t_s))


def ns_from_seconds(t_s: float) -> int:
    """Seconds since the epoch -> the integer nanoseconds of its stamp (whole microseconds,
    as ``stamp_from_seconds`` rounds it): the one rounding every stamp key is built with."""
    return round(t_s * (1e9 / STAMP_RESOLUTION_NS)) * STAMP_RESOLUTION_NS


def stamp_from_ns(t_ns: int) -> Time:
    """Integer nanoseconds since the epoch (a bag's log time) -> builtin_interfaces/Time."""
    ns = int(t_ns)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def seconds_from_stamp(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def stamp_ns(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


# ---- TrafficSnapshot ------------------------------------------------------------------------------
@dataclass
class Snapshot:
    """One frame of traffic as arrays (core side of TrafficSnapshot)."""

    t_s: float
    frame: int
    location: str
    synthetic: bool
    id: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    length: np.ndarray
    width: np.ndarray
    lane: np.ndarray


SNAPSHOT_FLOAT_FIELDS = ("x", "y", "vx", "vy", "ax", "ay", "length", "width")


def snapshot_to_msg(s: Snapshot) -> TrafficSnapshot:
    msg = TrafficSnapshot()
    msg.header.stamp = stamp_from_seconds(s.t_s)
    msg.header.frame_id = ROAD_FRAME
    msg.frame = int(s.frame)
    msg.location = s.location
    msg.synthetic = bool(s.synthetic)
    msg.id = to_array(s.id, np.int64)
    for name in SNAPSHOT_FLOAT_FIELDS:
        setattr(msg, name, to_array(getattr(s, name)))
    msg.lane = to_array(s.lane, np.int16)
    return msg


def snapshot_from_msg(msg) -> Snapshot:
    """TrafficSnapshot (rclpy or rosbags-decoded object) -> Snapshot, validated: equal array
    lengths, unique ids, finite values within bounds, a frame >= 0 and a stamp >= 0
    (MessageError naming the field otherwise)."""
    kind = "TrafficSnapshot"
    ids = check_ids(kind, from_array(msg.id, np.int64))
    n = len(ids)
    fields = {name: from_array(getattr(msg, name)) for name in SNAPSHOT_FLOAT_FIELDS}
    lane = from_array(msg.lane, np.int16)
    for name, arr in [*fields.items(), ("lane", lane)]:
        if arr.shape[0] != n:
            raise MessageError(kind, name, f"{arr.shape[0]} elements, id has {n}")
    for name, arr in fields.items():
        check_values(kind, name, arr, _SNAPSHOT_BOUNDS[name],
                     0.0 if name in ("length", "width") else None)
    if int(msg.frame) < 0:
        raise MessageError(kind, "frame", f"negative frame {int(msg.frame)}")
    if int(msg.header.stamp.sec) < 0:
        raise MessageError(kind, "header.stamp", f"negative time {int(msg.header.stamp.sec)} s")
    return Snapshot(seconds_from_stamp(msg.header.stamp), int(msg.frame), str(msg.location),
                    bool(msg.synthetic), ids, lane=lane, **fields)


def snapshots_from_tracks(tracks) -> list[Snapshot]:
    """Every frame of a core TrackSet as a Snapshot, in time order (frames with no vehicle included)."""
    order, frames, starts = tracks.by_frame()
    out = []
    first = int(frames[0]) if len(frames) else 0
    last = int(frames[-1]) if len(frames) else -1
    pos = {int(f): i for i, f in enumerate(frames)}
    empty = np.zeros(0)
    for f in range(first, last + 1):
        i = pos.get(f)
        rows = order[starts[i]:starts[i + 1]] if i is not None else np.zeros(0, dtype=int)
        pick = (lambda a: a[rows]) if len(rows) else (lambda a: empty.astype(a.dtype))
        out.append(Snapshot(
            t_s=tracks.t0_s + f * tracks.dt_s, frame=f, location=tracks.location,
            synthetic=bool(tracks.synthetic), id=pick(tracks.vehicle_id), x=pick(tracks.x),
            y=pick(tracks.y), vx=pick(tracks.vx), vy=pick(tracks.vy), ax=pick(tracks.ax),
            ay=pick(tracks.ay), length=pick(tracks.length), width=pick(tracks.width),
            lane=pick(tracks.lane).astype(np.int16)))
    return out


# ---- Trajectory -----------------------------------------------------------------------------------
def trajectory_to_msg(vehicle_id: int, t0_s: float, dt_s: float, x, y, vx=None, vy=None, ax=None,
                      ay=None) -> Trajectory:
    msg = Trajectory()
    msg.header.stamp = stamp_from_seconds(t0_s)
    msg.header.frame_id = ROAD_FRAME
    msg.vehicle_id = int(vehicle_id)
    msg.dt = float(dt_s)
    n = len(x)
    for name, arr in (("x", x), ("y", y), ("vx", vx), ("vy", vy), ("ax", ax), ("ay", ay)):
        setattr(msg, name, to_array(np.zeros(n) if arr is None else arr))
    return msg


# ---- TrafficForecast ------------------------------------------------------------------------------
def forecast_to_msg(t0_s: float, ego_id: int, model: str, dt_s: float, ids, length, width,
                    x: np.ndarray, y: np.ndarray, vx: np.ndarray) -> TrafficForecast:
    """x, y, vx: (N, steps) arrays, flattened vehicle-major."""
    msg = TrafficForecast()
    msg.header.stamp = stamp_from_seconds(t0_s)
    msg.header.frame_id = ROAD_FRAME
    msg.ego_id = int(ego_id)
    msg.model = model
    msg.dt = float(dt_s)
    msg.steps = int(x.shape[1]) if x.ndim == 2 else 0
    msg.id = to_array(ids, np.int64)
    msg.length = to_array(length)
    msg.width = to_array(width)
    msg.x, msg.y, msg.vx = (to_array(np.asarray(a).ravel()) for a in (x, y, vx))
    return msg


@dataclass(frozen=True)
class Forecast:
    """A decoded TrafficForecast: N vehicles' futures (N, steps) [m, m/s] from ``t0_s``, by
    ``model``; ``rx_wall_s``: when the planner received it (monotonic s; NaN: not set)."""

    t0_s: float
    ego_id: int
    model: str
    dt_s: float
    steps: int
    id: np.ndarray
    length: np.ndarray
    width: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    rx_wall_s: float = float("nan")

    def received(self, wall_s: float) -> Forecast:
        return replace(self, rx_wall_s=float(wall_s))


def forecast_from_msg(msg) -> Forecast:
    """TrafficForecast -> Forecast with x, y, vx shaped (N, steps); validated like a
    snapshot (sizes, unique ids, finite values within bounds, steps >= 1, dt > 0)."""
    kind = "TrafficForecast"
    ids = check_ids(kind, from_array(msg.id, np.int64))
    n, steps = len(ids), int(msg.steps)
    if steps < 1:
        raise MessageError(kind, "steps", f"{steps} steps")
    check_values(kind, "dt", np.array([msg.dt]), 10.0, 1e-6)
    out = {"t0_s": seconds_from_stamp(msg.header.stamp), "ego_id": int(msg.ego_id),
           "model": str(msg.model), "dt_s": float(msg.dt), "steps": steps, "id": ids,
           "length": from_array(msg.length), "width": from_array(msg.width)}
    bounds = {"x": MAX_ABS_POSITION_M, "y": MAX_ABS_POSITION_M, "vx": MAX_ABS_SPEED_MPS}
    for name in ("x", "y", "vx"):
        arr = from_array(getattr(msg, name))
        if arr.shape[0] != n * steps:
            raise MessageError(kind, name, f"{arr.shape[0]} elements, expected {n} vehicles "
                               f"x {steps} steps")
        out[name] = check_values(kind, name, arr, bounds[name]).reshape(n, steps)
    for name in ("length", "width"):
        if out[name].shape[0] != n:
            raise MessageError(kind, name, f"{out[name].shape[0]} elements, id has {n}")
        check_values(kind, name, out[name], MAX_SIZE_M, 0.0)
    return Forecast(**out)


# ---- RewardWeights --------------------------------------------------------------------------------
def weights_to_msg(w, t_s: float = 0.0) -> RewardWeights:
    """core.reward.RewardWeights -> RewardWeights message."""
    msg = RewardWeights()
    msg.header.stamp = stamp_from_seconds(t_s)
    msg.driver_id = str(w.driver_id)
    msg.feature_names = list(w.feature_names)
    msg.weights = to_array(w.weights)
    msg.feature_scales = to_array(w.feature_scales)
    summary = dict(w.summary or {})
    msg.training_scenes = int(summary.get("training_scenes", 0) or 0)
    msg.training_log_likelihood = float(summary.get("training_log_likelihood", 0.0) or 0.0)
    msg.summary_yaml = yaml.safe_dump(plain_data(summary), sort_keys=True)
    return msg


def weights_from_msg(msg):
    """RewardWeights message -> core.reward.RewardWeights (sizes checked here; values and
    feature names by ``core.reward.validate_weights``)."""
    names = tuple(str(n) for n in msg.feature_names)
    w, s = from_array(msg.weights), from_array(msg.feature_scales)
    if not (len(names) == len(w) == len(s)):
        field = "weights" if len(w) != len(names) else "feature_scales"
        raise MessageError("RewardWeights", field, f"{len(names)} feature names, {len(w)} "
                           f"weights, {len(s)} scales")
    try:
        summary = yaml.safe_load(msg.summary_yaml) if msg.summary_yaml else {}
    except yaml.YAMLError as exc:
        raise MessageError("RewardWeights", "summary_yaml", f"invalid YAML ({exc})") from None
    if not isinstance(summary, (dict, type(None))):
        raise MessageError("RewardWeights", "summary_yaml", "not a mapping")
    return CoreWeights(driver_id=str(msg.driver_id), feature_names=names, weights=w,
                       feature_scales=s, summary=summary or {})


# ---- CandidateSet ---------------------------------------------------------------------------------
def candidates_to_msg(t0_s: float, ego_id: int, weights_driver_id: str, temperature: float,
                      dt_s: float, feature_names, feature_scales, weights, features: np.ndarray,
                      rewards, probabilities, target_vx, target_y, lateral, x: np.ndarray,
                      y: np.ndarray) -> CandidateSet:
    """features (M, K); x, y (M, steps) executed paths."""
    msg = CandidateSet()
    msg.header.stamp = stamp_from_seconds(t0_s)
    msg.header.frame_id = ROAD_FRAME
    msg.ego_id = int(ego_id)
    msg.weights_driver_id = str(weights_driver_id)
    msg.temperature = float(temperature)
    msg.dt = float(dt_s)
    msg.steps = int(x.shape[1])
    msg.feature_names = list(feature_names)
    msg.feature_scales = to_array(feature_scales)
    msg.weights = to_array(weights)
    msg.features = to_array(np.asarray(features).ravel())
    msg.rewards = to_array(rewards)
    msg.probabilities = to_array(probabilities)
    msg.target_vx = to_array(target_vx)
    msg.target_y = to_array(target_y)
    msg.lateral = to_array(lateral, np.int8)
    msg.x = to_array(np.asarray(x).ravel())
    msg.y = to_array(np.asarray(y).ravel())
    msg.chosen = int(np.argmax(probabilities)) if len(probabilities) else 0
    return msg


def candidates_from_msg(msg) -> dict:
    m, k, steps = len(msg.probabilities), len(msg.feature_names), int(msg.steps)
    return {"t0_s": seconds_from_stamp(msg.header.stamp), "ego_id": int(msg.ego_id),
            "weights_driver_id": str(msg.weights_driver_id), "feature_names": list(msg.feature_names),
            "features": from_array(msg.features).reshape(m, k),
            "rewards": from_array(msg.rewards), "probabilities": from_array(msg.probabilities),
            "target_vx": from_array(msg.target_vx), "target_y": from_array(msg.target_y),
            "lateral": from_array(msg.lateral, np.int8),
            "x": from_array(msg.x).reshape(m, steps), "y": from_array(msg.y).reshape(m, steps),
            "chosen": int(msg.chosen)}


# ---- RoadDescription ------------------------------------------------------------------------------
def road_to_msg(road, t_s: float = 0.0) -> RoadDescription:
    """core.road.Road -> RoadDescription."""
    msg = RoadDescription()
    msg.header.stamp = stamp_from_seconds(t_s)
    msg.header.frame_id = ROAD_FRAME
    msg.name = road.name
    msg.length = float(road.length_m)
    msg.lane_id = to_array(road.lane_ids, np.int32)
    msg.y_centre = to_array(road.centres)
    msg.width = to_array(road.widths)
    msg.x_start = to_array(road.x_starts)
    msg.x_end = to_array(road.x_ends)
    msg.kind = [ln.kind for ln in road.lanes]
    return msg


def road_from_msg(msg):
    """RoadDescription (rclpy or rosbags object) -> core.road.Road."""
    ids = from_array(msg.lane_id, np.int32)
    cols = [from_array(getattr(msg, k)) for k in ("y_centre", "width", "x_start", "x_end")]
    kinds = list(msg.kind)
    if any(len(c) != len(ids) for c in cols) or len(kinds) != len(ids):
        raise MessageError("RoadDescription", "lane_id", "arrays differ in length")
    for name, c in zip(("y_centre", "width", "x_start", "x_end"), cols):
        check_values("RoadDescription", name, c, MAX_ABS_POSITION_M)
    check_values("RoadDescription", "length", np.array([msg.length]), MAX_ABS_POSITION_M, 0.0)
    lanes = tuple(Lane(int(i), float(c), float(w), float(a), float(b), str(k))
                  for i, c, w, a, b, k in zip(ids, *cols, kinds))
    return Road(str(msg.name), float(msg.length), lanes)


# ---- WorldStart (closed loop: replay -> planner) ------------------------------------------------
_OVERRIDDEN_BOUNDS = {"x": MAX_ABS_POSITION_M, "y": MAX_ABS_POSITION_M, "v": MAX_ABS_SPEED_MPS,
                      "heading": 10.0, "accel": MAX_ABS_ACCEL_MPS2, "v0": MAX_ABS_SPEED_MPS,
                      "hold_centre": MAX_ABS_POSITION_M, "hold_half_width": MAX_SIZE_M,
                      "band_centre": MAX_ABS_POSITION_M, "band_half_width": MAX_SIZE_M,
                      "length": MAX_SIZE_M, "width": MAX_SIZE_M}
_EGO_BOUNDS = {"ego_x": MAX_ABS_POSITION_M, "ego_y": MAX_ABS_POSITION_M, "ego_heading": 10.0,
               "ego_speed": MAX_ABS_SPEED_MPS, "ego_ax": MAX_ABS_ACCEL_MPS2,
               "ego_ay": MAX_ABS_ACCEL_MPS2, "ego_length": MAX_SIZE_M, "ego_width": MAX_SIZE_M,
               "ego_start_speed": MAX_ABS_SPEED_MPS, "ego_desired_speed": MAX_ABS_SPEED_MPS,
               "ego_headway": 60.0}


def world_start_to_msg(start, log, rows: np.ndarray, digest: str) -> WorldStart:
    """core.closed_loop.PeriodStart and the log rows ``rows`` of TrackSet ``log`` (the
    neighbours' window the planning scene reads) -> WorldStart; stamp = the period's frame."""
    msg = WorldStart()
    msg.header.stamp = stamp_from_seconds(log.t0_s + start.frame * log.dt_s)
    msg.header.frame_id = ROAD_FRAME
    msg.period, msg.frame = int(start.period), int(start.frame)
    msg.location, msg.config_digest, msg.ego_id = str(start.location), digest, int(start.ego_id)
    for name, v in zip(("ego_x", "ego_y", "ego_heading", "ego_speed", "ego_ax", "ego_ay"),
                       start.ego):
        setattr(msg, name, float(v))
    msg.ego_length, msg.ego_width = float(start.ego_length_m), float(start.ego_width_m)
    msg.ego_start_speed = float(start.v_start_mps)
    msg.ego_desired_speed = float(start.desired_speed_mps)
    msg.ego_headway = float(start.headway_s)
    ids = sorted(start.overridden)
    msg.id = to_array(np.array(ids, np.int64), np.int64)
    for f in OVERRIDDEN_FIELDS:
        setattr(msg, f, to_array(np.array([getattr(start.overridden[i], f) for i in ids], float)))
    rows = np.asarray(rows, np.int64)
    msg.log_frame = to_array(log.frame[rows], np.uint32)
    msg.log_id = to_array(log.vehicle_id[rows], np.int64)
    for name in SNAPSHOT_FLOAT_FIELDS:
        setattr(msg, f"log_{name}", to_array(getattr(log, name)[rows]))
    msg.log_lane = to_array(log.lane[rows], np.int16)
    return msg


def world_start_from_msg(msg, dt_s: float = 0.1):
    """WorldStart -> (core.closed_loop.PeriodStart, the log window as a core TrackSet),
    validated: equal array lengths, unique overridden ids >= 0, finite values within bounds,
    sizes > 0 (MessageError naming the field otherwise). Rows keep their order."""
    kind = "WorldStart"
    ego = {}
    for name, bound in _EGO_BOUNDS.items():
        v = np.array([getattr(msg, name)], float)
        check_values(kind, name, v, bound, 1e-3 if name in ("ego_length", "ego_width") else None)
        ego[name] = float(v[0])
    ids = check_ids(kind, from_array(msg.id, np.int64))
    cols = {}
    for f in OVERRIDDEN_FIELDS:
        arr = from_array(getattr(msg, f))
        if arr.shape[0] != ids.size:
            raise MessageError(kind, f, f"{arr.shape[0]} elements, id has {ids.size}")
        cols[f] = check_values(kind, f, arr, _OVERRIDDEN_BOUNDS[f],
                               1e-3 if f in ("length", "width") else None)
    overridden = {int(i): Overridden(**{f: float(cols[f][j]) for f in OVERRIDDEN_FIELDS})
                  for j, i in enumerate(ids)}
    frame = from_array(msg.log_frame, np.uint32).astype(np.int64)
    vid = from_array(msg.log_id, np.int64)
    n = frame.size
    log = {name: from_array(getattr(msg, f"log_{name}")) for name in SNAPSHOT_FLOAT_FIELDS}
    lane = from_array(msg.log_lane, np.int16)
    for name, arr in [("log_id", vid), *((f"log_{k}", v) for k, v in log.items()),
                      ("log_lane", lane)]:
        if arr.shape[0] != n:
            raise MessageError(kind, name, f"{arr.shape[0]} elements, log_frame has {n}")
    for name, arr in log.items():
        check_values(kind, f"log_{name}", arr, _SNAPSHOT_BOUNDS[name],
                     0.0 if name in ("length", "width") else None)
    if n and (vid.min() < 0 or np.unique(np.stack([vid, frame]), axis=1).shape[1] != n):
        raise MessageError(kind, "log_id", "negative id or two rows of one vehicle in a frame")
    t_s = seconds_from_stamp(msg.header.stamp)
    check_values(kind, "header.stamp", np.array([t_s]), None, 0.0)
    start = PeriodStart(int(msg.period), int(msg.frame), str(msg.location), int(msg.ego_id),
                        tuple(ego[k] for k in ("ego_x", "ego_y", "ego_heading", "ego_speed",
                                               "ego_ax", "ego_ay")),
                        ego["ego_length"], ego["ego_width"], ego["ego_start_speed"], overridden,
                        ego["ego_desired_speed"], ego["ego_headway"])
    tracks = TrackSet(location=str(msg.location), t0_s=t_s - int(msg.frame) * dt_s, frame=frame,
                      vehicle_id=vid, original_id=vid.copy(), lane=lane, dt_s=dt_s, **log)
    return start, tracks


def reference_to_msg(stamp, ego_id: int, dt_s: float, x, y, chosen: int = -1,
                     probability: float = float("nan")) -> ClosedLoopReference:
    """A closed-loop driver's reference for the period stamped ``stamp`` (/planner/reference)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    traj = trajectory_to_msg(ego_id, 0.0, dt_s, x, y, np.gradient(x, dt_s), np.gradient(y, dt_s))
    traj.header.stamp = stamp
    msg = ClosedLoopReference(trajectory=traj, chosen=int(chosen), probability=float(probability))
    msg.header.stamp = stamp
    msg.header.frame_id = ROAD_FRAME
    return msg


def reference_from_msg(msg, steps: int) -> dict:
    """A closed-loop reference (ClosedLoopReference on /planner/reference) -> dict(t_ns,
    vehicle_id, x, y, chosen, probability), validated: ``steps + 1`` finite samples within
    bounds, a candidate index >= -1."""
    kind = "ClosedLoopReference"
    traj = msg.trajectory
    x, y = from_array(traj.x), from_array(traj.y)
    for name, arr in (("x", x), ("y", y)):
        if arr.shape[0] != steps + 1:
            raise MessageError(kind, name, f"{arr.shape[0]} samples, the horizon has {steps + 1}")
        check_values(kind, name, arr, MAX_ABS_POSITION_M)
    if int(msg.chosen) < -1:
        raise MessageError(kind, "chosen", f"candidate index {int(msg.chosen)}")
    return {"t_ns": stamp_ns(msg.header.stamp), "vehicle_id": int(traj.vehicle_id), "x": x,
            "y": y, "chosen": int(msg.chosen), "probability": float(msg.probability)}


def curve_point_to_msg(stamp, driver_id: str, windows_seen: int, seconds_observed: float,
                       weights_version: int, hl_online_m: float, hl_general_m: float,
                       valid_demo: bool) -> OnlineCurvePoint:
    """One point of the online curve (/online_curve); refuses non-finite values (a node never
    publishes NaN)."""
    vals = np.array([seconds_observed, hl_online_m, hl_general_m], float)
    check_values("OnlineCurvePoint", "hl_online_m/hl_general_m/seconds_observed", vals, None, 0.0)
    msg = OnlineCurvePoint(driver_id=str(driver_id), windows_seen=int(windows_seen),
                           seconds_observed=float(seconds_observed),
                           weights_version=int(weights_version), hl_online_m=float(hl_online_m),
                           hl_general_m=float(hl_general_m), valid_demo=bool(valid_demo))
    msg.header.stamp = stamp
    msg.header.frame_id = ROAD_FRAME
    return msg


def simulated_snapshot(log: Snapshot, ego_id: int, ego_length_m: float, ego_width_m: float,
                       steps, j: int) -> Snapshot:
    """The closed loop's world at step ``j`` of a ``core.closed_loop.PeriodSteps``: the log
    frame with the simulated ego and the overridden neighbours' simulated states (those no
    longer logged are appended), everyone else as logged."""
    cols = {n: np.array(getattr(log, n), float) for n in SNAPSHOT_FLOAT_FIELDS}
    ids, lane = np.array(log.id, np.int64), np.array(log.lane, np.int16)
    o = np.flatnonzero(steps.overridden[:, j])
    add = [int(i) for i in steps.neighbour_ids[o] if i not in set(ids.tolist())]
    add += [] if ego_id in set(ids.tolist()) else [int(ego_id)]
    if add:
        ids = np.concatenate([ids, np.array(add, np.int64)])
        lane = np.concatenate([lane, np.zeros(len(add), np.int16)])
        cols = {n: np.concatenate([c, np.zeros(len(add))]) for n, c in cols.items()}
    pos = {int(v): i for i, v in enumerate(ids)}
    for i in o:
        r = pos[int(steps.neighbour_ids[i])]
        a, h = steps.neighbour_accel_mps2[i, j], np.arctan2(steps.neighbour_vy_mps[i, j],
                                                           steps.neighbour_vx_mps[i, j])
        for n, v in (("x", steps.neighbour_x_m[i, j]), ("y", steps.neighbour_y_m[i, j]),
                     ("vx", steps.neighbour_vx_mps[i, j]), ("vy", steps.neighbour_vy_mps[i, j]),
                     ("ax", a * np.cos(h)), ("ay", a * np.sin(h)),
                     ("length", steps.neighbour_length_m[i]),
                     ("width", steps.neighbour_width_m[i])):
            cols[n][r] = v
    r = pos[int(ego_id)]
    for n, v in (("x", steps.ego_x_m[j]), ("y", steps.ego_y_m[j]), ("vx", steps.ego_vx_mps[j]),
                 ("vy", steps.ego_vy_mps[j]), ("ax", steps.ego_ax_mps2[j]),
                 ("ay", steps.ego_ay_mps2[j]), ("length", ego_length_m),
                 ("width", ego_width_m)):
        cols[n][r] = v
    return Snapshot(t_s=log.t_s, frame=log.frame, location=log.location, synthetic=log.synthetic,
                    id=ids, lane=lane, **cols)
