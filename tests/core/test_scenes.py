"""Scene extraction on the real I-80 minute: shapes, masks, neighbours, paper vs clean overlap."""
from __future__ import annotations

import copy
import gc
from pathlib import Path

import numpy as np
import pytest

from drivirl_nodes.core import scenes as S
from drivirl_nodes.core.road import Road, load_road
from drivirl_nodes.core.scenes import (
    drivers_with_scenes,
    extract_scenes,
    overlap_count,
    scene_at,
    scene_starts,
    scenes_overlap,
    split_scenes,
)
from drivirl_nodes.core.tracks import load_tracks, tracks_from_arrays
from drivirl_nodes.core.types import TrackSet


def _road(name: str) -> Road:
    return load_road(name)          # config/roads/<name>.yaml


@pytest.fixture(scope="module")
def tracks(i80_path: Path) -> TrackSet:
    return load_tracks(i80_path)


@pytest.fixture(scope="module")
def road() -> Road:
    return _road("i-80")


@pytest.fixture(scope="module")
def ego(tracks: TrackSet, road: Road) -> int:
    """The I-80 vehicle with the longest pass."""
    ids = drivers_with_scenes(tracks, 5, mode="clean")
    return max(ids, key=lambda v: len(tracks.rows_of(v)))


def test_paper_starts_follow_linspace(tracks: TrackSet, ego: int) -> None:
    frames = tracks.frame[tracks.rows_of(ego)]
    n = len(frames)
    starts = scene_starts(tracks, ego, "paper")
    expected = np.unique(np.linspace(10, n - 1 - 60, 50).astype(int)) + frames[0]
    assert np.array_equal(starts, expected)
    assert len(starts) == 50        # the longest I-80 pass has > 120 frames
    assert np.all(starts + 50 <= frames[-1])


def test_scene_shapes_and_masks(tracks: TrackSet, road: Road, ego: int) -> None:
    scenes = extract_scenes(tracks, ego, mode="clean")
    assert len(scenes) >= 5
    for s in scenes:
        assert s.steps == 50 and s.ego_x.shape == (51,) and s.ego_lane.shape == (51,)
        n = s.n_neighbours
        for a in (s.neighbour_x, s.neighbour_y, s.neighbour_vx, s.neighbour_vy,
                  s.neighbour_present, s.neighbour_lane):
            assert a.shape == (n, 51)
        assert s.neighbour_length.shape == (n,) and np.isfinite(s.neighbour_length).all()
        assert ego not in s.neighbour_ids
        assert np.array_equal(np.isfinite(s.neighbour_x), s.neighbour_present)
        assert np.array_equal(np.isfinite(s.neighbour_vy), s.neighbour_present)
        assert (s.neighbour_lane[~s.neighbour_present] == 0).all()
        assert s.neighbour_present.any(axis=1).all()
        assert s.scene_id == f"i-80:{ego}:{s.frame0}"
        assert s.t0_s == pytest.approx(tracks.t0_s + 0.1 * s.frame0)
        r = tracks.rows_of(ego)
        i0 = np.searchsorted(tracks.frame[r], s.frame0)
        assert np.array_equal(s.ego_x, tracks.x[r][i0:i0 + 51])
        assert np.array_equal(s.ego_vx, tracks.vx[r][i0:i0 + 51])


def test_neighbours_are_exactly_those_within_range(tracks: TrackSet, road: Road, ego: int) -> None:
    """Brute force over every vehicle: present at a window frame and |dx| <= range there."""
    for rng_m in (15.24, 50.0):
        for s in extract_scenes(tracks, ego, mode="clean", neighbour_range_m=rng_m):
            want = []
            for vid in tracks.vehicle_ids():
                if vid == ego:
                    continue
                r = tracks.rows_of(vid)
                k = tracks.frame[r] - s.frame0
                inside = (k >= 0) & (k <= 50)
                if np.any(np.abs(tracks.x[r][inside] - s.ego_x[k[inside]]) <= rng_m):
                    want.append(vid)
            assert list(s.neighbour_ids) == want
            # and a present neighbour's row equals the track at that frame
            if s.n_neighbours:
                j = 0
                r = tracks.rows_of(int(s.neighbour_ids[j]))
                k = tracks.frame[r] - s.frame0
                inside = (k >= 0) & (k <= 50)
                assert np.array_equal(s.neighbour_x[j, k[inside]], tracks.x[r][inside])
                assert s.neighbour_present[j].sum() == inside.sum()


def test_more_range_more_neighbours(tracks: TrackSet, road: Road, ego: int) -> None:
    near = extract_scenes(tracks, ego, mode="clean", neighbour_range_m=15.24)
    far = extract_scenes(tracks, ego, mode="clean", neighbour_range_m=50.0)
    for a, b in zip(near, far):
        assert set(a.neighbour_ids) <= set(b.neighbour_ids)
    assert sum(s.n_neighbours for s in far) > sum(s.n_neighbours for s in near)


def test_paper_overlaps_clean_does_not(tracks: TrackSet, road: Road, ego: int) -> None:
    paper = extract_scenes(tracks, ego, mode="paper")
    clean = extract_scenes(tracks, ego, mode="clean")
    assert any(scenes_overlap(a, b) for a, b in zip(paper, paper[1:]))
    frames = np.concatenate([np.arange(s.frame0, s.frame0 + 51) for s in clean])
    assert len(frames) == len(np.unique(frames))           # no frame shared by two scenes
    assert np.all(np.diff([s.frame0 for s in clean]) == 51)
    # ego track of clean scenes: 51 consecutive frames each
    starts = scene_starts(tracks, ego, "clean")
    assert [s.frame0 for s in clean] == list(starts)


def test_split_paper_and_clean(tracks: TrackSet, road: Road, ego: int) -> None:
    paper = extract_scenes(tracks, ego, mode="paper")
    tr, te = split_scenes(paper, "paper", n_train=35, seed=1)
    assert (len(tr), len(te)) == (35, 15)
    assert {s.scene_id for s in tr}.isdisjoint({s.scene_id for s in te})
    tr2, te2 = split_scenes(paper, "paper", n_train=35, seed=1)
    assert [s.scene_id for s in tr2] == [s.scene_id for s in tr]
    tr3, _ = split_scenes(paper, "paper", n_train=35, seed=2)
    assert [s.scene_id for s in tr3] != [s.scene_id for s in tr]
    assert overlap_count(tr, te) > 0                       # method §4.2: paper test windows overlap
    # the clean split of the same overlapping scenes keeps test disjoint from every train window
    ctr, cte = split_scenes(paper, "clean", n_train=35, seed=1)
    assert len(cte) > 0 and overlap_count(ctr, cte) == 0
    clean = extract_scenes(tracks, ego, mode="clean")
    ctr, cte = split_scenes(clean, "clean", n_train=3, seed=0)
    assert len(ctr) == 3 and len(cte) == len(clean) - 3 and overlap_count(ctr, cte) == 0


def test_scene_at_matches_extract(tracks: TrackSet, road: Road, ego: int) -> None:
    s = extract_scenes(tracks, ego, mode="paper")[7]
    t = scene_at(tracks, ego, s.frame0)
    assert t.scene_id == s.scene_id
    assert np.array_equal(t.neighbour_ids, s.neighbour_ids)
    assert np.array_equal(t.neighbour_present, s.neighbour_present)
    assert np.allclose(t.neighbour_x, s.neighbour_x, equal_nan=True)


def test_drivers_with_scenes_counts(tracks: TrackSet, road: Road) -> None:
    for mode, k in (("clean", 3), ("paper", 20)):
        ids = drivers_with_scenes(tracks, k, mode)
        assert ids == sorted(ids) and len(ids) > 0
        for vid in tracks.vehicle_ids():
            n = len(scene_starts(tracks, int(vid), mode))
            assert (n >= k) == (int(vid) in ids)


def test_scene_without_neighbours_is_valid() -> None:
    n = 80
    ts = tracks_from_arrays("test", 0.0, np.concatenate([np.arange(n), np.arange(n)]),
                            np.repeat([1, 2], n),
                            np.concatenate([np.arange(n) * 2.0, 500 + np.arange(n) * 2.0]),
                            np.full(2 * n, -1.8), 4.5, 1.8)
    s = scene_at(ts, 1, 10)
    assert s.n_neighbours == 0
    assert s.neighbour_x.shape == (0, 51) and s.neighbour_present.shape == (0, 51)
    assert s.neighbour_length.shape == (0,)
    assert scene_at(ts, 1, 10, neighbour_range_m=600.0).n_neighbours == 1


def test_short_pass_and_gaps() -> None:
    """Paper starts clip to short passes; no window spans a gap in the ego track."""
    frames = np.concatenate([np.arange(0, 70), np.arange(100, 230)])
    ts = tracks_from_arrays("test", 0.0, frames, np.full(len(frames), 3),
                            frames * 1.0, np.zeros(len(frames)), 4.5, 1.8)
    for mode in ("paper", "clean"):
        for f0 in scene_starts(ts, 3, mode):
            assert np.isin(np.arange(f0, f0 + 51), frames).all()
    assert list(scene_starts(ts, 3, "clean")) == [0, 100, 151]
    short = tracks_from_arrays("t", 0.0, np.arange(60), np.full(60, 1), np.arange(60.0),
                               np.zeros(60), 4.5, 1.8)
    st = scene_starts(short, 1, "paper")
    assert len(st) == 10 and st[0] == 0 and st[-1] == 9   # linspace(0, 9, 50), de-duplicated
    assert len(scene_starts(short, 1, "clean")) == 1
    with pytest.raises(ValueError, match="mode"):
        scene_starts(short, 1, "fancy")


def test_us101_road_file() -> None:
    road = _road("us-101")
    assert road.name == "us-101" and road.length_m == 640.0
    assert list(road.lane_ids) == [1, 2, 3, 4, 5, 6, 7, 8]
    assert np.allclose(road.centres[:6], -(np.arange(1, 7) - 0.5) * 3.6576)
    # auxiliary lane 6 only between the ramps, ramps not drivable, right of lane 6 (more -y)
    assert road.lane_index(100.0, -20.1) == 4 and road.lane_index(300.0, -20.1) == 5
    assert list(road.drivable) == [True] * 6 + [False, False]
    assert road.on_road(160.0, -21.0) and road.on_road(450.0, -25.0)
    assert not road.on_road(300.0, -23.0)
    assert road.centres[6] < road.centres[5] and road.centres[7] < road.centres[5]


def test_i80_road_matches_the_data(tracks: TrackSet) -> None:
    road = _road("i-80")
    for lane_id, c in zip(road.lane_ids, road.centres):
        ys = tracks.y[tracks.lane == lane_id]
        assert abs(np.median(ys) - c) < 0.3
    # bands leave no gap between neighbouring lanes 1-6
    lo = road.centres - road.widths / 2
    hi = road.centres + road.widths / 2
    assert np.all(hi[1:] >= lo[:-1])
    ok = (tracks.lane >= 1) & (tracks.lane <= 6)
    assert road.on_road(tracks.x[ok], tracks.y[ok]).mean() > 0.99


def test_frame_index_sorted_once_per_trackset_and_dropped_with_it(tracks: TrackSet,
                                                                  ego: int) -> None:
    """The frame index is built once per TrackSet object (a full period re-sorted per driver
    cost more than the driver's scenes), rebuilt when the frame array is replaced, and dropped
    when the TrackSet dies; scenes from a cached index equal those from a fresh copy."""

    idx = S._FrameIndex.of(tracks)
    assert S._FrameIndex.of(tracks) is idx
    other = copy.deepcopy(tracks)
    before = S._FrameIndex.of(other)
    assert before is not idx
    other.frame = other.frame.copy()          # a replaced frame array: indexed again
    again = S._FrameIndex.of(other)
    assert again is not before and S._FrameIndex.of(other) is again
    assert np.array_equal(again.order, idx.order)
    a, b = extract_scenes(tracks, ego, mode="paper"), extract_scenes(other, ego, mode="paper")
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert np.array_equal(x.neighbour_ids, y.neighbour_ids)
        assert np.array_equal(x.neighbour_x, y.neighbour_x, equal_nan=True)
        assert np.array_equal(x.neighbour_present, y.neighbour_present)
    key = id(other)
    assert key in S._INDEX_CACHE
    del other, b
    gc.collect()
    assert key not in S._INDEX_CACHE
