"""The plug-in points from outside the package: a toy data format, a toy driver model and a toy
feature, registered from this test module, run through ``protocol`` and ``closedloop`` like the
built-in ones (one registration each, no other file touched)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivirl_nodes.core import drivers, feature_registry
from drivirl_nodes.core.closed_loop import PlanningView, Reference
from drivirl_nodes.core.environment import rollout
from drivirl_nodes.core.features import compute_features, scene_context, step_features
from drivirl_nodes.core.reward import load_weights
from drivirl_nodes.core.road import Lane, Road
from drivirl_nodes.core.sampler import sample_candidates
from drivirl_nodes.core.smoothing import Smoothing
from drivirl_nodes.core.tracks import tracks_from_arrays
from drivirl_nodes.core.types import Scene, TrackSet
from drivirl_nodes.pipeline import closed_loop_cli, protocol_cli, sources
from drivirl_nodes.pipeline.protocol import driver_scenes
from drivirl_nodes.pipeline.protocol_buffers import variant_names
from drivirl_nodes.pipeline.protocol_config import ProtocolConfig
from tests.md_tables import parse_md_table

LANE_W_M = 3.66
SPEEDS_MPS = (22.0, 26.0)            # per lane
DURATION_S = 40.0


def read_toy(path: Path | None, location: str | None, smoothing: Smoothing, seed: int
             ) -> tuple[TrackSet, Road]:
    """A '.toy' file: one line 'vehicles_per_lane gap_m'; two lanes of steady traffic whose
    speeds wave by 1 m/s (the toy format's reader)."""
    n, gap = (float(v) for v in Path(path).read_text().split())
    t = np.arange(int(DURATION_S / 0.1)) * 0.1
    rows = []
    for lane, v in enumerate(SPEEDS_MPS):
        for k in range(int(n)):
            vid = 100 * (lane + 1) + k
            x = 20.0 + k * gap + v * t + np.sin(0.3 * t + k) / 0.3
            rows.append((np.full(t.size, vid), np.arange(t.size), x,
                         np.full(t.size, -lane * LANE_W_M), np.full(t.size, lane + 1)))
    vid, frame, x, y, ln = (np.concatenate(c) for c in zip(*rows))
    road = Road(f"toy:{Path(path).stem}", 2500.0,
                tuple(Lane(k + 1, -k * LANE_W_M, LANE_W_M, 0.0, 2500.0) for k in range(2)))
    tracks = tracks_from_arrays(road.name, 0.0, frame, vid, x, y, 4.5, 1.8, lane=ln,
                                source=str(path), smooth=True if smoothing is Smoothing.CENTRED
                                else smoothing.value)
    return tracks, road


def predict_slow(scene: Scene, road: Road, **settings) -> tuple[np.ndarray, np.ndarray]:
    """The toy model: 90 % of the ego's speed, in its lane."""
    t = np.arange(scene.steps + 1) * scene.dt_s
    return scene.ego_x[0] + 0.9 * scene.ego_vx[0] * t, np.full(t.size, scene.ego_y[0])


class SlowDriver:
    name = "toy_slow"

    def __init__(self, name: str, weights=None) -> None:
        self.name = name

    def reference(self, view: PlanningView, rng: np.random.Generator) -> Reference:
        x, y = predict_slow(view.scene, view.road)
        return Reference(x, y)


LATERAL_CALLS: list[int] = []       # candidates per call of the toy feature


def lateral_travel(cols: feature_registry.StepColumns, context) -> np.ndarray:
    """The toy feature: how far the ego is from its start's lateral position [m]."""
    LATERAL_CALLS.append(cols.y_m.shape[0])
    return np.abs(cols.y_m - cols.y_m[:, :1])


TOY_FEATURE = feature_registry.FeatureSpec(
    "lateral_travel", "|y - y at step 0| of the executed ego (>= 0)", "m",
    step_values=lateral_travel, variants=frozenset({"toy_lateral"}))


@pytest.fixture(scope="module")
def plugins():
    kind = sources.register_source_kind(sources.SourceKind(
        "toy", "toy traffic", read_toy, suffixes=(".toy",), location_pattern=r"toy:.+",
        group_by_location=False))
    model = drivers.register_driver(drivers.DriverModel(
        "toy_slow", "toy (90 % speed)", "toy", predict=predict_slow, closed_loop=SlowDriver))
    feature = feature_registry.register_feature(TOY_FEATURE)
    yield kind, model, feature
    sources.unregister_source_kind("toy")
    drivers.unregister_driver("toy_slow")
    feature_registry.unregister_feature("lateral_travel")


@pytest.fixture(scope="module")
def toy_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("toy") / "two_lanes.toy"
    p.write_text("4 35\n")
    return p


def test_a_registered_format_is_a_source_everywhere(plugins, toy_file) -> None:
    src = sources.load_source(toy_file)
    assert src.kind.name == "toy" and src.group == "toy" and src.label.startswith("toy traffic")
    assert len(src.tracks.vehicle_ids()) == 8 and src.road.name == "toy:two_lanes"
    assert [s.label for s in sources.resolve_sources([str(toy_file)])] == [src.label]


def test_protocol_runs_the_toy_source_and_the_toy_baseline(plugins, toy_file, tmp_path,
                                                            capsys) -> None:
    rc = protocol_cli.cli(["--source", str(toy_file), "--mode", "clean", "--max-drivers", "3",
                           "--variants", "proposed", "--workers", "1", "--out", str(tmp_path)])
    assert rc == 0
    text = (tmp_path / "tables.md").read_text()
    fig7 = {r[0]: r for r in parse_md_table(text, "## Fig. 7")}
    assert float(fig7["toy (90 % speed)"][2]) > 0.0       # its mean FDE on the test windows
    assert "toy: 3" in text                                # evaluated drivers by source group
    base = parse_md_table(text, "## Baselines by source")
    assert {r[0] for r in base} == {"toy", "all"}
    assert {r[1] for r in base} >= {"toy (90 % speed)", "constant velocity"}


def test_closedloop_drives_the_toy_source_with_the_toy_driver(plugins, toy_file, tmp_path,
                                                               capsys) -> None:
    rc = closed_loop_cli.cli(["--source", str(toy_file), "--max-egos", "2", "--drivers",
                              "general", "toy_slow", "constant_velocity", "--workers", "1",
                              "--max-duration-s", "10", "--out", str(tmp_path)])
    assert rc == 0, capsys.readouterr().err
    md = (tmp_path / "closed_loop.md").read_text()
    assert "toy (90 % speed)" in md and "constant velocity" in md
    # the toy driver keeps 90 % of the start speed: it progresses less than constant velocity
    m = json.loads((tmp_path / "closed_loop_metrics.json").read_text())
    assert m["drivers"] == ["general", "toy_slow", "constant_velocity"] and len(m["egos"]) == 2
    slow, cv = (np.array(m["values"][d]["progress_ratio"]) for d in ("toy_slow",
                                                                      "constant_velocity"))
    assert np.all(slow < cv)


def test_a_registered_feature_is_scored_like_the_builtin_ones(plugins, toy_file) -> None:
    names = variant_names("toy_lateral")
    assert names == (*feature_registry.FEATURE_NAMES, "lateral_travel")
    src = sources.load_source(toy_file)
    sc = driver_scenes(src.tracks, src.road, 100, ProtocolConfig.clean())[0]
    ro = rollout(sc, sample_candidates(sc, src.road, human=True), src.road)
    f = compute_features(ro, sc, src.road, names=names)
    live = ro.executed & (np.arange(ro.steps + 1) > 0)
    expect = np.where(live, np.abs(ro.y - ro.y[:, :1]), 0.0).sum(1)
    assert np.allclose(f[:, -1], expect, rtol=1e-12, atol=0) and expect.max() > 1.0  # lane changes
    assert np.array_equal(f[:, :-1], compute_features(ro, sc, src.road))   # the eight unchanged
    ctx = scene_context(sc, src.road)
    per_step = step_features(ro, sc, src.road, names=names, context=ctx)
    assert np.array_equal(per_step.sum(1)[:, -1], f[:, -1])
    # with a derived feature that has no compiled twin, the extended ones come from their
    # step_values (NumPy): the same per-step values as the compiled pass, sums to rounding
    drive = feature_registry.DRIVING_FEATURE_NAMES
    both = step_features(ro, sc, src.road, names=(*drive, "lateral_travel"), context=ctx)
    assert np.array_equal(both[:, :, :-1], step_features(ro, sc, src.road, names=drive,
                                                         context=ctx))
    assert np.allclose(compute_features(ro, sc, src.road, names=(*drive, "lateral_travel"),
                                        context=ctx)[:, :-1],
                       compute_features(ro, sc, src.road, names=drive, context=ctx),
                       rtol=1e-12, atol=1e-12)


def test_protocol_fits_a_variant_with_the_toy_feature(plugins, toy_file, tmp_path) -> None:
    rc = protocol_cli.cli(["--source", str(toy_file), "--mode", "clean", "--max-drivers", "2",
                           "--variants", "proposed", "toy_lateral", "--workers", "1",
                           "--out", str(tmp_path)])
    assert rc == 0
    text = (tmp_path / "tables.md").read_text()
    t1 = {r[0]: r for r in parse_md_table(text, "## Table 1: personalized")}
    assert float(t1["toy_lateral"][4]) > 0.0 and t1["toy_lateral"][6] == "2"  # HL test, drivers
    g = load_weights(tmp_path / "weights" / "toy_lateral" / "general.yaml")
    assert g.feature_names[-1] == "lateral_travel" and np.isfinite(g.weights).all()


def test_closedloop_drives_with_the_toy_feature_set(plugins, toy_file, tmp_path, capsys) -> None:
    LATERAL_CALLS.clear()
    rc = closed_loop_cli.cli(["--source", str(toy_file), "--max-egos", "1", "--drivers",
                              "general", "--features", "toy_lateral", "--workers", "1",
                              "--max-duration-s", "5", "--out", str(tmp_path)])
    assert rc == 0, capsys.readouterr().err
    m = json.loads((tmp_path / "closed_loop_metrics.json").read_text())
    assert m["drivers"] == ["general"] and len(m["egos"]) == 1
    assert np.isfinite(m["values"]["general"]["progress_ratio"]).all()
    # fitted on the toy set (one call per scene of the ego), then the planner scored its
    # candidates with it (the calls beyond the scenes)
    src = sources.load_source(toy_file)
    ego = int(str(m["egos"][0]).rpartition(":")[2])
    n_scenes = len(driver_scenes(src.tracks, src.road, ego, ProtocolConfig.clean()))
    assert m["args"]["features"] == "toy_lateral" and len(LATERAL_CALLS) > n_scenes
