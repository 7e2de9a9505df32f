"""The two data structures every part of the core shares: TrackSet and Scene.

Frame and units everywhere: road frame, x along the direction of travel [m], y to the left [m]
(REP-103), SI units (m, s, m/s, m/s^2). Times are seconds since the Unix epoch (NGSIM
Global_Time / 1000) or since the scenario start (CommonRoad, synthetic).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DT_S = 0.1          # the one time grid of drivirl [s]
HORIZON_STEPS = 50  # 5 s planning horizon at DT_S
PASS_ID_OFFSET = 100_000    # vehicle_id = id + PASS_ID_OFFSET * k for the k-th pass of one NGSIM id
LANE_WIDTH_M = 3.6576  # 12 ft, the lane width of US-101 and I-80 (and of a road without lanes)


@dataclass
class TrackSet:
    """Cleaned, smoothed tracks on one 0.1 s grid, in long format (one row per vehicle and frame).

    Rows are sorted by (vehicle_id, frame). ``frame`` counts DT_S steps from ``t0_s``: the time of
    a row is ``t0_s + frame * dt_s``. ``vehicle_id`` is unique per pass: the dataset id for a
    vehicle's first pass, ``id + 100000 * k`` for its k-th reused pass; ``original_id`` keeps the
    dataset id. Every array has shape (R,).
    """

    location: str                 # road name: 'us-101', 'i-80', 'commonroad:<scenario id>', ...
    t0_s: float
    frame: np.ndarray             # int64
    vehicle_id: np.ndarray        # int64
    original_id: np.ndarray       # int64
    x: np.ndarray                 # m
    y: np.ndarray                 # m (left positive)
    vx: np.ndarray                # m/s
    vy: np.ndarray                # m/s
    ax: np.ndarray                # m/s^2
    ay: np.ndarray                # m/s^2
    lane: np.ndarray              # int16 dataset lane id, 0 = unknown
    length: np.ndarray            # m
    width: np.ndarray             # m
    dt_s: float = DT_S
    source: str = ""              # file(s) the tracks came from
    synthetic: bool = False       # True for drivirl's generated default traffic
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.frame.max()) + 1 if len(self) else 0

    def vehicle_ids(self) -> np.ndarray:
        return np.unique(self.vehicle_id)

    def rows_of(self, vehicle_id: int) -> np.ndarray:
        """Row indices of one vehicle, in frame order."""
        lo = np.searchsorted(self.vehicle_id, vehicle_id, side="left")
        hi = np.searchsorted(self.vehicle_id, vehicle_id, side="right")
        return np.arange(lo, hi)

    def by_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(order, frames, starts): rows sorted by frame, the distinct frames and their offsets.

        Rows of frame ``frames[i]`` are ``order[starts[i]:starts[i+1]]`` (starts has len+1).
        """
        order = np.lexsort((self.vehicle_id, self.frame))
        f = self.frame[order]
        frames, first = np.unique(f, return_index=True)
        return order, frames, np.append(first, len(f))


@dataclass
class Scene:
    """One planning problem: an ego vehicle and its neighbours over one 5 s window.

    Index 0 of every time axis is the scene start; ``steps`` more samples follow at ``dt_s``
    (so time axes have ``steps + 1`` samples). Logged ego states are the demonstration (smoothed
    log). Neighbour arrays are NaN where ``neighbour_present`` is False.
    """

    scene_id: str
    location: str
    ego_id: int
    frame0: int                   # TrackSet frame of the scene start
    t0_s: float                   # time of the scene start
    ego_length: float             # m
    ego_width: float              # m
    ego_x: np.ndarray             # (steps+1,) m
    ego_y: np.ndarray
    ego_vx: np.ndarray            # m/s
    ego_vy: np.ndarray
    ego_ax: np.ndarray            # m/s^2
    ego_ay: np.ndarray
    ego_lane: np.ndarray          # (steps+1,) int
    neighbour_ids: np.ndarray     # (N,) int64
    neighbour_x: np.ndarray       # (N, steps+1) m
    neighbour_y: np.ndarray
    neighbour_vx: np.ndarray      # m/s
    neighbour_vy: np.ndarray
    neighbour_present: np.ndarray  # (N, steps+1) bool
    neighbour_lane: np.ndarray    # (N, steps+1) int
    neighbour_length: np.ndarray  # (N,) m
    neighbour_width: np.ndarray   # (N,) m
    dt_s: float = DT_S
    # (N,) m/s^2: each neighbour's estimated longitudinal acceleration at step 0 (the closed
    # loop's planning scene fills it, for a planner predicting from the state now); None: unknown
    neighbour_ax0: np.ndarray | None = None
    # m/s: the 85th percentile of the ego's logged speed over the 10 s before the scene start
    # (its own past: the driver's desired speed); NaN with less than 1 s of past
    ego_past_speed_mps: float = float("nan")
    # the ego's own past before the scene start (``core.traits.past_traits``): its median time
    # headway [s] while following and for how long [s]; its speed while unconstrained [m/s]
    # and for how long [s]. NaN / 0 without such a past
    ego_past_headway_s: float = float("nan")
    ego_past_following_s: float = 0.0
    ego_past_free_speed_mps: float = float("nan")
    ego_past_free_s: float = 0.0

    @property
    def steps(self) -> int:
        return int(self.ego_x.shape[0]) - 1

    @property
    def n_neighbours(self) -> int:
        return int(self.neighbour_ids.shape[0])
