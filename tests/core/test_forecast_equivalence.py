"""The compiled IDM + MOBIL forecaster equals the NumPy reference on a sweep of real scenes.

Every clean-mode scene of the real I-80 minute and of every third CommonRoad US-101 scenario
(hundreds of scenes), in four settings in turn: the neighbours forecast with the ego at
constant velocity (MOBIL paper; MOBIL calibrated, with the lane-kind rules), the neighbours
alone at v0 = 15 m/s, and the ego forecast among its logged neighbours (fixed traffic with
presence gaps, the IDM+MOBIL baseline). Every tenth scene also runs with no neighbour at all.
States agree to 1e-9, lane-change counts exactly; the test asserts that the sweep saw lane
changes in each setting, vehicles starting in HOV, auxiliary and on-ramp lanes, and the
no-neighbour case.
"""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core import forecasting
from drivirl_nodes.core.forecasting import (
    forecast_idm_mobil,
    mobil_targets,
    scene_with_forecast,
)
from drivirl_nodes.core.idm import PAPER_MOBIL, load_mobil
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.scenes import drivers_with_scenes, extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from tests.core.test_kernel_equivalence import sweep_scenes
from tests.reference.forecasting_ref import (
    SETTINGS,
    forecast_idm_mobil_ref,
    forecast_inputs,
    mobil_targets_ref,
)

CALIBRATED = load_mobil("calibrated")


def test_compiled_forecast_equals_reference_on_real_sweep(i80_path, commonroad_paths,
                                                         commonroad_read):
    seen = dict.fromkeys(SETTINGS, 0)
    kinds_seen = {"hov": 0, "auxiliary": 0, "on_ramp": 0, "alone": 0, "absent fixed": 0}
    n_runs = 0
    sweep = sweep_scenes(i80_path, commonroad_paths, commonroad_read)
    for n, (sc, road) in enumerate(sweep):
        setting = n % len(SETTINGS)
        for alone in (False, True) if n % 10 == 0 else (False,):
            args, kw = forecast_inputs(sc, setting, alone)
            a = forecast_idm_mobil(*args, road, **kw)
            what = f"{sc.scene_id} setting {SETTINGS[setting]!r}{' alone' if alone else ''}"
            if len(args[0]) == 0 and "fixed" not in kw:   # nobody: the reference cannot run
                assert a.x.shape == a.y.shape == a.vx.shape == (0, sc.steps + 1), what
                kinds_seen["alone"] += 1
                continue
            b = forecast_idm_mobil_ref(*args, road, **kw)
            for name in ("x", "y", "vx", "vy"):
                np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9,
                                           err_msg=f"{what}: {name}")
            np.testing.assert_array_equal(a.lane_changes, b.lane_changes, err_msg=what)
            np.testing.assert_array_equal(a.ids, b.ids, err_msg=what)
            if setting == 0 and not alone:    # the package's scene path is the same forecast
                out = scene_with_forecast(sc, road)
                np.testing.assert_array_equal(out.neighbour_x, a.x, err_msg=what)
            np.testing.assert_array_equal(a.lane_index, road.lane_index(a.x, a.y), err_msg=what)
            idx = road.lane_index(a.x[:, 0], a.y[:, 0])
            kinds = road.kinds[idx[idx >= 0]]
            for k in ("hov", "auxiliary", "on_ramp"):
                kinds_seen[k] += int(np.sum(kinds == k))
            kinds_seen["alone"] += int(a.x.shape[0] == 0 or (alone and setting == 3))
            if setting == 3 and not alone:
                kinds_seen["absent fixed"] += int(not sc.neighbour_present.all())
            seen[SETTINGS[setting]] += int(a.lane_changes.sum())
            n_runs += 1
    print(f"{n_runs} forecasts compared; lane changes by setting: {seen}; cases: {kinds_seen}")
    assert n_runs >= 400
    assert all(v > 0 for v in seen.values()), seen
    assert all(v > 0 for v in kinds_seen.values()), kinds_seen


def test_compiled_lane_targets_equal_reference_on_real_roads(i80_path, commonroad_paths,
                                                           commonroad_read):
    """MOBIL's targets (lane adjacency and the per-kind rules) exactly as the NumPy version, on
    a grid over each real road, with and without HOV permission."""
    roads = [load_road(load_tracks(i80_path).location)]
    roads += [commonroad_read(p)[1] for p in list(commonroad_paths)[::6]]
    kinds = set()
    for road in roads:
        kinds |= set(road.kinds)
        lo = min(ln.x_start_m for ln in road.lanes) - 5.0
        hi = max(ln.x_end_m for ln in road.lanes) + 5.0
        yl = road.centres.min() - road.widths.max()
        yh = road.centres.max() + road.widths.max()
        x, y = np.meshgrid(np.linspace(lo, hi, 157), np.linspace(yl, yh, 61))
        for mobil in (PAPER_MOBIL, CALIBRATED):
            for hov in (None, True, x > (lo + hi) / 2):
                got = mobil_targets(road, x, y, mobil, hov)
                want = mobil_targets_ref(road, x, y, mobil, hov)
                for g, w in zip(got, want):
                    assert g.shape == w.shape
                    np.testing.assert_array_equal(g, w, err_msg=road.name)
    assert {"hov", "auxiliary", "on_ramp"} <= kinds, kinds


def test_walk_along_sorted_population_equals_scan(i80_path, monkeypatch):
    """The leader/follower walk along the population sorted by x (``core.forecast_leaders``)
    finds the very vehicles the all-pairs scan finds: the same forecast to the bit, on
    paper-mode I-80 scenes (tens of simulated vehicles, lane changes) in the neighbours'
    settings, the walk forced for everyone and the scan forced for everyone."""
    tracks = load_tracks(i80_path)
    road = load_road(tracks.location)
    n_runs = changes = 0
    for v in drivers_with_scenes(tracks, 1, mode="paper"):
        for sc in extract_scenes(tracks, v, mode="paper")[:2]:
            setting = n_runs % 3             # the neighbours forecast (setting 3: one vehicle)
            args, kw = forecast_inputs(sc, setting)
            out = []
            for scan_up_to in (0, 10 ** 9):
                monkeypatch.setattr(forecasting, "SCAN_UP_TO", scan_up_to)
                out.append(forecast_idm_mobil(*args, road, **kw))
            a, b = out
            for name in ("x", "y", "vx", "vy", "lane_changes", "lane_index"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name),
                                              err_msg=f"{sc.scene_id}: {name}")
            n_runs += len(args[0]) > 4
            changes += int(a.lane_changes.sum())
    assert n_runs >= 100 and changes > 0, (n_runs, changes)
