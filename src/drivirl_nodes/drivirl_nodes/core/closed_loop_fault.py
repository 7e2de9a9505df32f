"""Who caused a contact: the closed loop's at-fault rule (in the spirit of nuPlan's; method §16.6).

A contact is the first step at which the ego's box overlaps a neighbour's. Whether the ego
caused it is decided from the two vehicles at the contact and one reaction time before it
(``FaultConfig.reaction_s``, 1 s), in this order:

1. ``entered``: the partner's first logged frame is less than a reaction time before the contact
   (it entered the section inside the gap: nobody could have reacted) - not the ego's fault;
2. ``stopped_ego``: the ego stands (|speed| below ``stopped_speed_mps``; nuPlan's speed is a
   magnitude: a reversing ego does not stand) - not the ego's fault;
3. both stayed in one lane over the window (ego and partner centres in the same lane at its
   start and at the contact): ``front`` if the partner's centre is ahead of the ego's along the
   ego's direction of motion (its heading, reversed while it reverses) - the ego ran into a
   vehicle in its lane, **at fault**; else ``rear``, the partner hit the ego from behind - not
   the ego's fault;
4. otherwise a lateral conflict (one of them changed lanes, or they touch across a lane line):
   whoever moved more towards the other over the window caused it: ``ego_lane_change`` (the ego
   changed lanes or swerved into the partner, **at fault**) or ``cut_in`` (the partner cut in or
   drifted into the ego - not the ego's fault; a log-replayed vehicle does not react to the ego).
   A tie (neither moved ``tie_m`` more) is the ego's fault when its footprint leaves its lane
   band at the contact (nuPlan's lateral rule: not fully in one lane), else the partner's.

Lanes are the road's lane bands by centre position (``Road.lane_index``). A run continues after
a contact that is not the ego's fault (the partner leaves the world); an at-fault contact or
leaving the road ends it. SI units, road frame.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from .road import Road


class ContactKind(enum.StrEnum):
    """How a contact came about (see the module docstring for the rule)."""

    ENTERED = "entered"
    STOPPED_EGO = "stopped_ego"
    REAR = "rear"
    CUT_IN = "cut_in"
    FRONT = "front"
    EGO_LANE_CHANGE = "ego_lane_change"

    @property
    def at_fault(self) -> bool:
        return self in (ContactKind.FRONT, ContactKind.EGO_LANE_CHANGE)


@dataclass(frozen=True)
class FaultConfig:
    """The rule's numbers: the reaction time a driver is granted [s], the speed below which
    the ego counts as standing [m/s] (nuPlan's 0.05 m/s), and how much more one of the two
    must have moved towards the other to be the one who did [m] (less is a tie)."""

    reaction_s: float = 1.0
    stopped_speed_mps: float = 0.05
    tie_m: float = 0.1

    def __post_init__(self) -> None:
        if not (self.reaction_s > 0 and self.stopped_speed_mps >= 0 and self.tie_m >= 0):
            raise ValueError("reaction_s must be > 0, stopped_speed_mps and tie_m >= 0")


@dataclass(frozen=True)
class ContactState:
    """The two vehicles at a contact and one reaction time before it (``*_before``; a partner
    not in the world then has NaN there: it counts as not having moved). ``partner_age_s``:
    time since the partner's first logged frame."""

    ego_x_m: float
    ego_y_m: float
    ego_heading_rad: float
    ego_speed_mps: float
    ego_x_before_m: float
    ego_y_before_m: float
    partner_x_m: float
    partner_y_m: float
    partner_x_before_m: float
    partner_y_before_m: float
    partner_age_s: float
    ego_length_m: float = 4.5
    ego_width_m: float = 1.8


@dataclass(frozen=True)
class Contact:
    """One attributed contact of a run: the step, the partner's id, its kind."""

    step: int
    partner: int
    kind: ContactKind

    @property
    def at_fault(self) -> bool:
        return self.kind.at_fault


def footprint_corners(x, y, heading, length_m: float, width_m: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4) x and y [m] of the corners of boxes centred at (x, y) with the heading [rad]
    (front left, front right, rear right, rear left)."""
    x, y, h = (np.asarray(a, float)[..., None] for a in (x, y, heading))
    lon = np.array([1.0, 1.0, -1.0, -1.0]) * length_m / 2
    lat = np.array([1.0, -1.0, -1.0, 1.0]) * width_m / 2
    c, s = np.cos(h), np.sin(h)
    return x + lon * c - lat * s, y + lon * s + lat * c


def _lane(road: Road, x: float, y: float) -> int:
    if not road.lanes or not (math.isfinite(x) and math.isfinite(y)):
        return -1
    return int(road.lane_index(np.array([x]), np.array([y]))[0])


def attribute(s: ContactState, road: Road, config: FaultConfig | None = None) -> ContactKind:
    """The kind of a contact (the rule of the module docstring)."""
    cfg = config or FaultConfig()
    if s.partner_age_s < cfg.reaction_s:
        return ContactKind.ENTERED
    if abs(s.ego_speed_mps) < cfg.stopped_speed_mps:
        return ContactKind.STOPPED_EGO
    px0 = s.partner_x_m if not math.isfinite(s.partner_x_before_m) else s.partner_x_before_m
    py0 = s.partner_y_m if not math.isfinite(s.partner_y_before_m) else s.partner_y_before_m
    lanes = {_lane(road, s.ego_x_m, s.ego_y_m), _lane(road, s.ego_x_before_m, s.ego_y_before_m),
             _lane(road, s.partner_x_m, s.partner_y_m), _lane(road, px0, py0)}
    if len(lanes) == 1 and -1 not in lanes:
        ahead = math.copysign(1.0, s.ego_speed_mps) * (
            (s.partner_x_m - s.ego_x_m) * math.cos(s.ego_heading_rad)
            + (s.partner_y_m - s.ego_y_m) * math.sin(s.ego_heading_rad))
        return ContactKind.FRONT if ahead > 0 else ContactKind.REAR
    gap0 = py0 - s.ego_y_before_m              # the partner's side of the ego, before
    side = math.copysign(1.0, gap0 if gap0 != 0 else s.partner_y_m - s.ego_y_m)
    ego_towards = side * (s.ego_y_m - s.ego_y_before_m)
    partner_towards = -side * (s.partner_y_m - py0)
    diff = ego_towards - partner_towards
    if diff > cfg.tie_m or (diff >= -cfg.tie_m and _leaves_lane(s, road)):
        return ContactKind.EGO_LANE_CHANGE
    return ContactKind.CUT_IN


def _leaves_lane(s: ContactState, road: Road) -> bool:
    """The ego's footprint is not inside the band of the lane its centre is in."""
    q = _lane(road, s.ego_x_m, s.ego_y_m)
    if q < 0:
        return True
    _cx, cy = footprint_corners(s.ego_x_m, s.ego_y_m, s.ego_heading_rad, s.ego_length_m,
                                s.ego_width_m)
    return bool(np.any(np.abs(cy - road.centres[q]) > road.widths[q] / 2))
