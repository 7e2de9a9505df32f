"""The message contract: TrafficSnapshot.x, y are vehicle centres, also for NGSIM sources,
whose rows give the front centre (real replay -> recorder -> bag on the I-80 minute)."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.core import synthetic
from drivirl_nodes.core.forecasting import mobil_targets
from drivirl_nodes.core.idm import load_mobil
from drivirl_nodes.core.ngsim import read_ngsim
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.tracks import FT_TO_M
from drivirl_nodes.io import bagio
from drivirl_nodes.io import conversions as cv
from tests.ros.helpers import replay_and_record


def _front_minus_centre(bag, raw) -> tuple[np.ndarray, np.ndarray]:
    """(Local_Y [m] - TrafficSnapshot.x, length [m]) for every raw row found in the bag."""
    got = bagio.tracks_from_snapshots(bagio.read_snapshots(bag))
    t_ms = np.round((got.t0_s + got.frame * got.dt_s) * 1000).astype(np.int64)
    both = raw.merge(pd.DataFrame({"Vehicle_ID": got.vehicle_id, "Global_Time": t_ms,
                                   "x": got.x, "length": got.length}),
                     on=["Vehicle_ID", "Global_Time"])
    assert len(both) > 0.95 * len(raw)
    return (both["Local_Y"].to_numpy() * FT_TO_M - both["x"].to_numpy(),
            both["length"].to_numpy())


def test_replayed_front_referenced_rows_become_centres(tmp_path):
    """Raw NGSIM rows (front centres: the synthetic writer's) -> replay -> bag: x is the centre,
    L/2 behind Local_Y (fit d = a + b L over the rows)."""
    path = synthetic.write_ngsim_txt(synthetic.generate_traffic(seed=2, duration_s=20.0),
                                     tmp_path / "us101_synthetic.txt")
    bag, rep = replay_and_record(tmp_path, str(path), extra={"location": "us-101"})
    assert rep.returncode == 0, rep.stderr
    d, length = _front_minus_centre(bag, read_ngsim(path, "us-101"))
    b, a = np.polyfit(length, d, 1)
    assert abs(b - 0.5) < 0.02 and abs(a) < 0.05
    assert np.median(np.abs(d - length / 2)) < 0.02


def test_replayed_i80_positions_are_the_files_centres(i80_bag, i80_path):
    """The smoothed I-80 minute's Local_Y is the centre (front reading: trucks overlap their
    leaders, core/tracks.reference_check): the bag carries it unshifted, whatever the length.
    The bag: the run's shared I-80 recording (tests/conftest.py ``i80_bag``: the same replay
    at rate 0 into a recorder, checked to succeed there)."""
    d, length = _front_minus_centre(i80_bag, read_ngsim(i80_path, "i-80"))
    assert np.ptp(length) > 10.0                   # cars and long trucks: a slope would show
    b, a = np.polyfit(length, d, 1)
    assert abs(b) < 0.01 and abs(a) < 0.05


def test_lane_kinds_travel_in_road_description():
    """RoadDescription.kind carries 'hov' (a string per band, no .msg change): the reading side
    (forecaster) applies the HOV rule to the road it receives."""
    road = load_road("i-80")
    back = cv.road_from_msg(cv.road_to_msg(road))
    assert list(back.kinds) == list(road.kinds) and back.kinds[0] == "hov"
    y2 = road.centres[1]                                    # a driver in lane 2
    left, right, _ = mobil_targets(back, np.array([100.0]), np.array([y2]),
                                   load_mobil("calibrated"))
    assert np.isnan(left[0]) and right[0] == pytest.approx(road.centres[2])
    left_p, _, _ = mobil_targets(back, np.array([100.0]), np.array([y2]), load_mobil("paper"))
    assert left_p[0] == pytest.approx(road.centres[0])      # the paper's MOBIL: lane 1 open
