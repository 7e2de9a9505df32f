"""CommonRoad reader on the 27 NGSIM US-101 scenarios: road frame, lane bands, rigid transform."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from commonroad.common.file_reader import CommonRoadFileReader

from drivirl_nodes.core.commonroad import RoadFrame, read_commonroad, read_commonroad_many
from drivirl_nodes.core.errors import DataError


@pytest.fixture(scope="module")
def scenarios(commonroad_paths, commonroad_read):
    """(path, tracks, road) of every scenario, smoothed (read_commonroad's defaults, read once
    per run: tests/conftest.py commonroad_read)."""
    return [(p, *commonroad_read(p)) for p in commonroad_paths]


def _raw_states(path: Path) -> dict[tuple[int, int], tuple[float, float, float]]:
    """(obstacle id, time step) -> (x, y, orientation) straight from commonroad-io."""

    sc, _ = CommonRoadFileReader(str(path)).open()
    out = {}
    for ob in sc.dynamic_obstacles:
        for s in [ob.initial_state] + list(ob.prediction.trajectory.state_list):
            out[(ob.obstacle_id, s.time_step)] = (float(s.position[0]), float(s.position[1]),
                                                  float(s.orientation))
    return out


def test_every_file_reads(scenarios, commonroad_paths):
    assert len(scenarios) == len(commonroad_paths) == 27
    for p, ts, road in scenarios:
        assert len(ts) > 0 and ts.vehicle_ids().size >= 2, p.name
        assert ts.location == road.name == f"commonroad:{p.stem}"
        assert ts.location.startswith("commonroad:USA_US101-")
        assert np.isfinite(ts.x).all() and np.isfinite(ts.vx).all()
        assert ts.dt_s == pytest.approx(0.1) and ts.source == str(p)


def test_travel_along_x_and_small_lateral_speed(scenarios):
    for p, ts, _ in scenarios:
        assert np.median(ts.vx) > 3.0, p.name
        assert np.median(np.abs(ts.vy)) < 0.5, p.name
        assert np.quantile(np.abs(ts.vy), 0.99) < 2.5, p.name
        # every vehicle moves forward over its track
        first = np.searchsorted(ts.vehicle_id, ts.vehicle_ids(), side="left")
        last = np.searchsorted(ts.vehicle_id, ts.vehicle_ids(), side="right") - 1
        assert (ts.x[last] > ts.x[first]).mean() >= 0.95, p.name


def test_vehicles_inside_lane_bands(scenarios):
    for p, ts, road in scenarios:
        assert road.on_road(ts.x, ts.y).mean() >= 0.99, p.name
        assert (ts.lane > 0).mean() >= 0.99, p.name


def test_lane_count_and_order(scenarios):
    for p, _, road in scenarios:
        ids = np.unique(road.lane_ids)
        assert ids[0] == 1 and np.array_equal(ids, np.arange(1, ids.size + 1)), p.name
        drivable_ids = np.unique(road.lane_ids[road.drivable])
        assert 5 <= drivable_ids.size <= 6, (p.name, drivable_ids)
        assert (road.lane_ids[np.array([ln.kind == "main" for ln in road.lanes])] <= 5).all()
        assert min(ln.x_start_m for ln in road.lanes) == pytest.approx(0.0, abs=1e-9)
        assert road.length_m == pytest.approx(max(ln.x_end_m for ln in road.lanes))
        assert 100.0 < road.length_m < 400.0
        # lane 1 is the leftmost (largest y), ids grow to the right, at every x
        for xq in np.linspace(5.0, road.length_m - 5.0, 9):
            here = [(ln.lane_id, ln.y_centre_m) for ln in road.lanes
                    if ln.x_start_m <= xq <= ln.x_end_m and ln.kind in ("main", "auxiliary")]
            here.sort()
            yc = np.array([c for _, c in here])
            assert (np.diff(yc) < -2.0).all(), (p.name, xq, here)
        # lane widths from the lanelet bounds (plus at most the band tolerance)
        w = road.widths[road.drivable]
        assert (w > 2.8).all() and np.median(w) < 4.5, p.name
        # the left edge of lane 1 is at y ~ 0 (median over its bands; curved maps drift)
        top = np.median([ln.y_centre_m + ln.width_m / 2 for ln in road.lanes if ln.lane_id == 1])
        assert abs(top) < 1.0, p.name


def test_rigid_transform_keeps_file_positions_and_distances(commonroad_paths):
    for path in commonroad_paths[::6]:
        ts, road = read_commonroad(path, smooth=False)
        frame: RoadFrame = ts.meta["road_frame"]
        rot = frame.rotation
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-12)     # no mirror: y stays left
        assert np.allclose(rot @ rot.T, np.eye(2), atol=1e-12)
        raw = _raw_states(path)
        keys = list(zip(ts.vehicle_id.tolist(), ts.frame.tolist()))
        assert set(keys) <= set(raw)
        p_raw = np.array([raw[k][:2] for k in keys])
        p_road = np.column_stack([ts.x, ts.y])
        assert np.abs(frame.apply(p_raw) - p_road).max() < 1e-9
        sel = np.random.default_rng(0).choice(len(keys), size=min(400, len(keys)), replace=False)
        d_raw = np.linalg.norm(p_raw[sel, None] - p_raw[None, sel], axis=-1)
        d_road = np.linalg.norm(p_road[sel, None] - p_road[None, sel], axis=-1)
        assert np.abs(d_raw - d_road).max() < 1e-9
        # headings in the road frame are near 0 (travel along +x), raw ones near -0.72 rad
        psi = np.array([raw[k][2] for k in keys])
        assert np.median(np.abs(frame.heading(psi))) < 0.1
        assert np.median(ts.vx) > 3.0


def test_smoothing_is_optional_and_close_to_file(commonroad_paths):
    path = commonroad_paths[0]
    smooth, _ = read_commonroad(path)
    raw, _ = read_commonroad(path, smooth=False)
    assert not raw.meta["smoothed"] and smooth.meta["smoothed"]
    assert np.array_equal(smooth.vehicle_id, raw.vehicle_id)
    assert not np.array_equal(smooth.x, raw.x)
    assert np.median(np.abs(smooth.x - raw.x)) < 0.1
    # file speeds (smooth=False) agree with the smoothed derivative
    assert np.median(np.abs(smooth.vx - raw.vx)) < 0.5


def test_read_many(commonroad_paths):
    out = read_commonroad_many(commonroad_paths[:2], smooth=False)
    assert [ts.location for ts, _ in out] == [f"commonroad:{p.stem}" for p in commonroad_paths[:2]]


def test_bad_input_names_the_file(tmp_path, commonroad_paths):
    missing = tmp_path / "nope.xml"
    with pytest.raises(DataError) as ei:
        read_commonroad(missing)
    assert str(missing) in str(ei.value)

    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad><lanelet id='1'>")
    with pytest.raises(DataError) as ei:
        read_commonroad(bad)
    assert str(bad) in str(ei.value) and ei.value.path == str(bad)

    cut = tmp_path / "cut.xml"
    text = Path(commonroad_paths[0]).read_text()
    cut.write_text(text[: len(text) // 2])
    with pytest.raises(DataError) as ei:
        read_commonroad(cut)
    assert str(cut) in str(ei.value)
