"""The message contract: TrafficSnapshot.x, y are vehicle centres, also for NGSIM sources,
whose rows give the front centre (real replay -> recorder -> bag on the I-80 minute)."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.core.ngsim import read_ngsim  # noqa: E402
from drivirl_nodes.core.tracks import FT_TO_M  # noqa: E402
from drivirl_nodes.io import bagio  # noqa: E402
from tests.ros.helpers import replay_and_record  # noqa: E402


def test_replayed_i80_positions_are_centres(tmp_path, i80_path):
    bag, rep = replay_and_record(tmp_path, str(i80_path))
    assert rep.returncode == 0, rep.stderr
    got = bagio.tracks_from_snapshots(bagio.read_snapshots(bag))
    raw = read_ngsim(i80_path, "i-80")
    t_ms = np.round((got.t0_s + got.frame * got.dt_s) * 1000).astype(np.int64)
    both = raw.merge(pd.DataFrame({"Vehicle_ID": got.vehicle_id, "Global_Time": t_ms,
                                   "x": got.x, "length": got.length}),
                     on=["Vehicle_ID", "Global_Time"])
    assert len(both) == len(raw)
    # front (file) minus centre (message) grows with the length as L/2: fit d = a + b L
    d = both["Local_Y"].to_numpy() * FT_TO_M - both["x"].to_numpy()
    length = both["length"].to_numpy()
    assert np.ptp(length) > 10.0                   # cars and long trucks: the slope is sharp
    b, a = np.polyfit(length, d, 1)
    assert abs(b - 0.5) < 0.01 and abs(a) < 0.05
    assert np.median(np.abs(d - length / 2)) < 0.05


def test_lane_kinds_travel_in_road_description():
    """RoadDescription.kind carries 'hov' (a string per band, no .msg change): the reading side
    (forecaster) applies the HOV rule to the road it receives."""
    from drivirl_nodes.core.forecasting import mobil_targets
    from drivirl_nodes.core.idm import load_mobil
    from drivirl_nodes.core.road import load_road
    from drivirl_nodes.io import conversions as cv

    road = load_road("i-80")
    back = cv.road_from_msg(cv.road_to_msg(road))
    assert list(back.kinds) == list(road.kinds) and back.kinds[0] == "hov"
    y2 = road.centres[1]                                    # a driver in lane 2
    left, right, _ = mobil_targets(back, np.array([100.0]), np.array([y2]),
                                   load_mobil("calibrated"))
    assert np.isnan(left[0]) and right[0] == pytest.approx(road.centres[2])
    left_p, _, _ = mobil_targets(back, np.array([100.0]), np.array([y2]), load_mobil("paper"))
    assert left_p[0] == pytest.approx(road.centres[0])      # the paper's MOBIL: lane 1 open
