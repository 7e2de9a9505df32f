"""/markers for Foxglove's 3D panel and RViz, built in this one place from core arrays.

Vehicles are boxes (heading from the velocity) with their id as text, the ego(s) in a distinct
colour; lanes are their edge lines; a plan cycle shows every candidate path coloured by its
probability (dark blue = unlikely, yellow = most likely) and the plan highlighted. Every array
starts with a DELETEALL of its own namespaces (namespace-scoped in RViz 2 and Foxglove), so
vehicles that left and the previous cycle's candidates disappear. Frame ``road``, metres.
No rclpy at import (message classes only).
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from drivirl_nodes.io.conversions import ROAD_FRAME, Snapshot

NS_VEHICLES = "vehicles"
NS_IDS = "vehicle_ids"
NS_LANES = "lanes"
VEHICLE_HEIGHT_M = 1.5
TEXT_HEIGHT_M = 1.2
_OTHER = ColorRGBA(r=0.25, g=0.6, b=1.0, a=0.9)
_EGO = ColorRGBA(r=1.0, g=0.55, b=0.0, a=1.0)
_PLAN = ColorRGBA(r=0.1, g=1.0, b=0.2, a=1.0)
_LANE = ColorRGBA(r=0.8, g=0.8, b=0.8, a=1.0)
_WHITE = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
# viridis at 0, 1/3, 2/3, 1: readable on Foxglove's dark and light backgrounds
_VIRIDIS = np.array([[0.267, 0.005, 0.329], [0.190, 0.407, 0.556], [0.208, 0.719, 0.473],
                     [0.993, 0.906, 0.144]])


def probability_colour(rel: float) -> ColorRGBA:
    """Colour of a candidate whose probability is ``rel`` times the most likely one's."""
    rel = float(np.clip(rel, 0.0, 1.0))
    pos = rel * (len(_VIRIDIS) - 1)
    i = min(int(pos), len(_VIRIDIS) - 2)
    r, g, b = _VIRIDIS[i] + (pos - i) * (_VIRIDIS[i + 1] - _VIRIDIS[i])
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=0.35 + 0.65 * rel)


def _marker(kind: int, ns: str, mid: int, stamp) -> Marker:
    m = Marker(type=kind, action=Marker.ADD, ns=ns, id=int(mid))
    m.header.frame_id = ROAD_FRAME
    m.header.stamp = stamp
    m.pose.orientation.w = 1.0
    return m


def _delete_all(ns: str, stamp) -> Marker:
    m = _marker(Marker.CUBE, ns, 0, stamp)
    m.action = Marker.DELETEALL
    return m


def _box(ns: str, mid: int, stamp, x: float, y: float, yaw: float, length: float,
         width: float, colour: ColorRGBA) -> Marker:
    m = _marker(Marker.CUBE, ns, mid, stamp)
    m.pose.position.x, m.pose.position.y = float(x), float(y)
    m.pose.position.z = VEHICLE_HEIGHT_M / 2
    m.pose.orientation.z, m.pose.orientation.w = float(np.sin(yaw / 2)), float(np.cos(yaw / 2))
    m.scale.x, m.scale.y, m.scale.z = float(length), float(width), VEHICLE_HEIGHT_M
    m.color = colour
    return m


def _text(ns: str, mid: int, stamp, x: float, y: float, text: str, colour=_WHITE) -> Marker:
    m = _marker(Marker.TEXT_VIEW_FACING, ns, mid, stamp)
    m.pose.position.x, m.pose.position.y = float(x), float(y)
    m.pose.position.z = VEHICLE_HEIGHT_M + 0.8
    m.scale.z = TEXT_HEIGHT_M
    m.color = colour
    m.text = text
    return m


def _line(kind: int, ns: str, mid: int, stamp, xs, ys, width_m: float, colour) -> Marker:
    m = _marker(kind, ns, mid, stamp)
    m.scale.x = float(width_m)
    m.color = colour
    m.points = [Point(x=float(a), y=float(b), z=0.05) for a, b in zip(xs, ys)]
    return m


def lane_markers(road, stamp) -> list[Marker]:
    """Lane edges of a core.road.Road as one LINE_LIST."""
    xs, ys = [], []
    for ln in road.lanes:
        for edge in (ln.y_centre_m - ln.width_m / 2, ln.y_centre_m + ln.width_m / 2):
            xs += [ln.x_start_m, ln.x_end_m]
            ys += [edge, edge]
    return [_delete_all(NS_LANES, stamp),
            _line(Marker.LINE_LIST, NS_LANES, 0, stamp, xs, ys, 0.12, _LANE)]


def traffic_markers(s: Snapshot, road, stamp, ego_ids: Iterable[int] = ()) -> MarkerArray:
    """One frame: every vehicle a box + id text (egos in orange), and the lanes."""
    egos = {int(e) for e in ego_ids}
    out = [_delete_all(NS_VEHICLES, stamp), _delete_all(NS_IDS, stamp)]
    yaw = np.arctan2(s.vy, np.maximum(s.vx, 1e-3))
    for i, vid in enumerate(s.id.tolist()):
        ego = vid in egos
        out.append(_box(NS_VEHICLES, vid, stamp, s.x[i], s.y[i], yaw[i], s.length[i],
                        s.width[i], _EGO if ego else _OTHER))
        out.append(_text(NS_IDS, vid, stamp, s.x[i], s.y[i],
                         f"ego {vid}" if ego else str(vid), _EGO if ego else _WHITE))
    if road is not None:
        out += lane_markers(road, stamp)
    return MarkerArray(markers=out)


def plan_markers(ego_id: int, stamp, cand_x: np.ndarray, cand_y: np.ndarray,
                 probabilities: np.ndarray, plan_x, plan_y, ego_x: float, ego_y: float,
                 ego_length_m: float, ego_width_m: float) -> MarkerArray:
    """One planning cycle of one ego: candidates (M, steps) coloured by probability, the most
    probable one's probability as text at its end, the plan, the ego box."""
    ns = f"planner_{ego_id}"
    p = np.asarray(probabilities, dtype=float)
    rel = p / max(float(p.max()), 1e-12) if p.size else p
    out = [_delete_all(ns, stamp)]
    for j in np.argsort(rel):          # most likely drawn last (on top)
        out.append(_line(Marker.LINE_STRIP, ns, int(j), stamp, cand_x[j], cand_y[j], 0.15,
                         probability_colour(rel[j])))
    out.append(_line(Marker.LINE_STRIP, ns, 900, stamp, plan_x, plan_y, 0.5, _PLAN))
    if p.size:
        best = int(np.argmax(p))
        out.append(_text(ns, 902, stamp, cand_x[best][-1], cand_y[best][-1],
                         f"p={p[best]:.2f}", _PLAN))
    out.append(_box(ns, 901, stamp, ego_x, ego_y, 0.0, ego_length_m, ego_width_m, _EGO))
    return MarkerArray(markers=out)
