"""Replay -> recorder -> bag on real NGSIM-derived rows: the bag holds exactly the cleaned tracks."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from drivirl_nodes.io import bagio
from drivirl_nodes.pipeline import sources
from tests.ros.helpers import replay_and_record


def _mcap_positions(bag):
    out = {}
    with open(next(bag.glob("*.mcap")), "rb") as fh:
        for _s, ch, _m, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/traffic"]):
            out[msg.frame] = (np.asarray(msg.id), np.asarray(msg.x), np.asarray(msg.y))
    return out


def _check_bag_equals_tracks(bag, tracks):
    snaps = bagio.read_snapshots(bag)                       # rosbags AnyReader
    order, frames, starts = tracks.by_frame()
    n_frames = int(frames[-1] - frames[0] + 1)
    assert len(snaps) == n_frames, "one TrafficSnapshot per frame"
    rebuilt = bagio.tracks_from_snapshots(snaps)
    assert len(rebuilt) == len(tracks)
    key = lambda t: np.lexsort((t.frame, t.vehicle_id))  # noqa: E731
    a, b = key(tracks), key(rebuilt)
    assert np.array_equal(tracks.vehicle_id[a], rebuilt.vehicle_id[b])
    assert np.array_equal(tracks.frame[a], rebuilt.frame[b])
    for name in ("x", "y", "vx", "vy"):
        assert np.max(np.abs(getattr(tracks, name)[a] - getattr(rebuilt, name)[b])) <= 1e-6, name
    via_mcap = _mcap_positions(bag)                         # mcap_ros2, independent decoder
    assert len(via_mcap) == n_frames
    for i, f in enumerate(frames):
        rows = order[starts[i]:starts[i + 1]]
        ids, x, y = via_mcap[int(f)]
        assert np.array_equal(ids, tracks.vehicle_id[rows])
        assert np.max(np.abs(x - tracks.x[rows])) <= 1e-6 and np.max(np.abs(y - tracks.y[rows])) <= 1e-6


def test_i80_replay_record_matches_reader(i80_bag, i80_path):
    """The run's shared I-80 bag (tests/conftest.py: replay -> recorder at rate 0, the bag the
    training and integrity tests use) holds exactly the reader's tracks."""
    _check_bag_equals_tracks(i80_bag, sources.load_source(i80_path).tracks)


COMMONROAD_CHOSEN = 9     # every third of the 27 scenarios (each test is process start-up bound)


@pytest.mark.parametrize("k", range(COMMONROAD_CHOSEN))
def test_commonroad_replay_record_matches_reader(tmp_path, commonroad_paths, k):
    """One scenario per test, so the parallel test run spreads the nine over its workers."""
    chosen = commonroad_paths[::3]
    assert len(chosen) == COMMONROAD_CHOSEN, [p.name for p in commonroad_paths]
    bag, rep = replay_and_record(tmp_path, str(chosen[k]))
    assert rep.returncode == 0, rep.stderr
    _check_bag_equals_tracks(bag, sources.load_source(chosen[k]).tracks)
