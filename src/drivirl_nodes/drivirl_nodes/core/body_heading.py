"""The heading of a logged vehicle's box in the closed loop: the chord of its own path over its
own length, not the direction of its velocity.

NGSIM positions weave sideways (measurement noise of the video tracking). The direction of a
velocity estimated from them swings with it: a 20.6 m bus in the shared I-80 pass drove at
5 m/s with a lateral velocity of -1.0 and then +1.0 m/s, a velocity heading of -13° and then
+12° in two seconds, which swung its front corner 2 m into the next lane, where the ego and
the human's own log (the simulator's floor) were hit by it. A rigid vehicle's rear follows the
track of its front, so its body points from where it was one vehicle length back along its
path to where it is now: the chord over its length. For a car at speed that is the velocity's
direction within a degree; for a long vehicle it averages the weave out. Causal: only the
vehicle's past rows are read. Until a vehicle has driven its own length since it was first
logged, the chord from its first row (the longest one it has); until it has moved
``MIN_CHORD_M``, the reader's rule for the velocity's direction
(``tracks.reference_heading``: faded to the road's direction below 2 m/s, clipped to 0.3 rad),
so a vehicle first seen in the middle of a lane change points where it goes.
"""
from __future__ import annotations

import weakref
from dataclasses import replace

import numpy as np

from .tracks import reference_heading
from .types import TrackSet

MIN_CHORD_M = 0.5      # a shorter chord's direction is the noise of the positions


def body_heading(tracks: TrackSet) -> np.ndarray:
    """(R,) heading [rad] of every row: the chord from the vehicle's position one vehicle
    length back along its logged path (rows sorted by vehicle, then frame); see the module
    docstring for a vehicle's first metres."""
    x, y, vid = tracks.x, tracks.y, tracks.vehicle_id
    n = x.size
    if n == 0:
        return np.zeros(0)
    first = np.ones(n, bool)
    first[1:] = vid[1:] != vid[:-1]
    step = np.zeros(n)
    step[1:] = np.hypot(np.diff(x), np.diff(y))
    step[first] = 0.0
    group = np.cumsum(first) - 1
    start = np.flatnonzero(first)[group]                      # the row's vehicle's first row
    s = np.cumsum(step)
    s = s - s[start]                                          # path length since the first row
    key = s + group * (s.max() + 1.0e6)                       # increasing across vehicles
    back = np.searchsorted(key, key - np.asarray(tracks.length, float), side="right") - 1
    back = np.where(back >= start, back, start)         # not yet its own length: its first row
    dx, dy = x - x[back], y - y[back]
    return np.where(np.hypot(dx, dy) >= MIN_CHORD_M, np.arctan2(dy, dx),
                    reference_heading(tracks.vx, tracks.vy))


# the last sources turned (weak reference to the source tracks, the turned ones): every
# closed-loop run of a job (one per driver and ego) starts from the same source tracks
_TURNED: list[tuple[weakref.ref, TrackSet]] = []
_KEEP = 4


def with_body_heading(tracks: TrackSet) -> TrackSet:
    """``tracks`` with each row's velocity turned onto its body heading (``body_heading``),
    its speed kept: what the closed loop's boxes and the planner's state of a vehicle read.
    Computed once per source tracks object (the same object in, the same tracks out)."""
    for ref, turned in _TURNED:
        if ref() is tracks:
            return turned
    h = body_heading(tracks)
    speed = np.hypot(tracks.vx, tracks.vy)
    turned = replace(tracks, vx=speed * np.cos(h), vy=speed * np.sin(h))
    _TURNED[:] = [(weakref.ref(tracks), turned), *[e for e in _TURNED if e[0]() is not None]]
    del _TURNED[_KEEP:]
    return turned
