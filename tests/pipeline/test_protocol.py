"""The paper's protocol end to end on a small real subset (I-80 + CommonRoad US-101)."""
from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from drivirl_nodes.core import feature_registry
from drivirl_nodes.core.drivers import baseline_fde
from drivirl_nodes.core.features import FEATURE_NAMES
from drivirl_nodes.core.irl import IRLConfig, fit_maxent
from drivirl_nodes.core.metrics import demo_log_likelihood, human_likeness
from drivirl_nodes.core.reward import probabilities
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_buffers as PB
from drivirl_nodes.pipeline import protocol_cli
from drivirl_nodes.pipeline import protocol_config as PC
from drivirl_nodes.pipeline.personalization import shrink_drivers
from drivirl_nodes.pipeline.tables import format_tables
from tests.pipeline.reference_protocol import fit_driver

INTER = FEATURE_NAMES.index("interaction")
COLL = FEATURE_NAMES.index("collision")


def small(cfg: PC.ProtocolConfig) -> PC.ProtocolConfig:
    """Fewer scenes and epochs: the same protocol, test-sized (the paper's schedule selection
    is off: its 27-point grid would replace the 60 epochs; it has its own test below)."""
    return replace(cfg, n_paper_scenes=12, n_train=8, min_scenes_short=3, irl=IRLConfig(epochs=60),
                   select_hyperparameters=False)


@pytest.fixture(scope="module")
def sources(i80_path, commonroad_paths, commonroad_read):
    tracks = load_tracks(i80_path)
    for path in commonroad_paths:            # the first scenario long enough for >= 3 scenes
        cr = commonroad_read(path)
        if cr[0].n_frames >= 110:
            break
    return [(tracks, load_road(tracks.location)), cr]


@pytest.fixture(scope="module")
def paper_cfg():
    return small(PC.ProtocolConfig.paper())


@pytest.fixture(scope="module")
def drivers(sources, paper_cfg):
    ev, _ = P.eligible_drivers(sources, paper_cfg)
    i80 = [vid for si, vid in ev if si == 0]
    cr = [vid for si, vid in ev if si == 1]
    assert len(i80) >= 3 and len(cr) >= 1
    return [PC.driver_key(sources[0][0], v) for v in (i80[0], i80[len(i80) // 2])] + \
        [PC.driver_key(sources[1][0], cr[0])]


@pytest.fixture(scope="module")
def paper_run(sources, paper_cfg, drivers):
    return P.run_protocol(sources, paper_cfg, drivers)


def _finite(x) -> bool:
    return bool(np.all(np.isfinite(np.asarray(x, float))))


def test_tables_have_the_papers_shape_and_are_finite(paper_run, drivers):
    t = paper_run.tables
    assert set(t) == {"fig7", "table1", "table1_shrunk", "table2", "table3", "baselines"}
    bt = t["baselines"]                     # per source and all: rates of baselines and humans
    allr = bt[bt["source"] == "all"].set_index("method")
    assert set(allr.index) >= {"constant_velocity", "idm", "idm_mobil", "idm_mobil_calibrated",
                               "human"}
    rows = paper_run.rows
    assert allr.loc["human", "lane_change_rate"] == pytest.approx(
        rows["human_lc_test"].sum() / rows["n_test"].sum())
    assert allr.loc["constant_velocity", "lane_change_rate"] == 0.0
    assert allr.loc["idm", "lane_change_rate"] == 0.0
    assert list(t["fig7"]["method"]) == ["personalized (plain)", "personalized (shrunk)",
                                         "general", "IDM only", "IDM+MOBIL (paper parameters)",
                                         "IDM+MOBIL (calibrated)", "constant velocity"]
    assert _finite(t["fig7"][["mean", "std", "ci_low", "ci_high"]])
    a, b = (np.array([r.scores(m, "proposed").hl_test_m for r in paper_run.drivers])
            for m in ("personalized", "general"))
    ref = stats.ttest_rel(a, b)            # NaN when the two models tie on every driver
    np.testing.assert_equal(t["fig7"]["p_vs_general"].iloc[0], ref.pvalue)
    for name in ("table1", "table2"):
        assert list(t[name]["method"]) == ["proposed", "no_interaction", "no_reactive"]
        assert _finite(t[name][["hl_train", "hl_train_no_human", "ll_train", "hl_test"]])
        assert (t[name]["ll_train"] < 0).all()
        assert (t[name]["n_drivers"] == len(drivers)).all()
    assert len(t["table3"]) == 4 and _finite(t["table3"]["hl_test"])
    assert _finite(t["table3"]["ll_train"].iloc[2:])
    assert sorted(paper_run.rows["driver"]) == sorted(drivers)
    assert set(paper_run.general) == set(PC.VARIANTS)
    assert all(set(ws) == set(PC.VARIANTS) for ws in paper_run.personalized.values())
    text = format_tables(paper_run)
    for needle in ("Fig. 7", "Table 1", "Table 2", "Table 3", "2.066", "3.158", "i-80",
                   "commonroad", "i80_0400-0415"):
        assert needle in text
    # the uniform LL line comes from the run's own partitions (31 entries in paper mode)
    m = [paper_run.buffers[d]["proposed"]["train"].mask.sum(1) for d in paper_run.rows["driver"]]
    assert f"partitions: {np.mean(-np.log(np.concatenate(m))):.2f})" in text


def _hl(weights, buf, include_human: bool, k: int = 3):
    """Independent recomputation: reward.probabilities + metrics.human_likeness."""
    cols = [list(buf.feature_names).index(n) for n in weights.feature_names]
    r = (buf.features[..., cols] / weights.feature_scales) @ weights.weights
    mask = buf.mask.copy()
    if not include_human:
        mask[np.arange(buf.n_scenes), buf.human_index] = False
    p = probabilities(r, mask=mask)
    return human_likeness(buf.fde, p, k=k, mask=mask), p


def test_table_values_equal_metrics_recomputed_from_weights_and_buffers(paper_run):
    res = paper_run
    per, gen, ll_tr, hl_tr = [], [], [], []
    for d in res.rows["driver"]:
        b = res.buffers[d]["proposed"]
        hl_p, _ = _hl(res.personalized[d]["proposed"], b["test"], include_human=False)
        hl_g, _ = _hl(res.general["proposed"], b["test"], include_human=False)
        hl_t, p_t = _hl(res.personalized[d]["proposed"], b["train"], include_human=True)
        per.append(np.mean(hl_p))
        gen.append(np.mean(hl_g))
        hl_tr.append(np.mean(hl_t))
        ll_tr.append(np.mean(demo_log_likelihood(p_t, b["train"].human_index)))
    f7 = res.tables["fig7"].set_index("method")
    t1 = res.tables["table1"].set_index("method")
    assert f7.loc["personalized (plain)", "mean"] == pytest.approx(np.mean(per), rel=1e-9)
    assert f7.loc["general", "mean"] == pytest.approx(np.mean(gen), rel=1e-9)
    assert f7.loc["personalized (plain)", "std"] == pytest.approx(np.std(per, ddof=1), rel=1e-9)
    assert t1.loc["proposed", "hl_test"] == pytest.approx(np.mean(per), rel=1e-9)
    assert t1.loc["proposed", "hl_train"] == pytest.approx(np.mean(hl_tr), rel=1e-9)
    assert t1.loc["proposed", "ll_train"] == pytest.approx(np.mean(ll_tr), rel=1e-9)
    # no_interaction weights do not use the interaction feature
    w_ni = res.general["no_interaction"]
    assert "interaction" not in w_ni.feature_names and len(w_ni.feature_names) == 7
    hl_ni = [np.mean(_hl(w_ni, res.buffers[d]["no_interaction"]["test"], False)[0])
             for d in res.rows["driver"]]
    assert res.tables["table2"].set_index("method").loc["no_interaction", "hl_test"] == \
        pytest.approx(np.mean(hl_ni), rel=1e-9)


def test_baselines_and_split_recomputed_from_the_scenes(paper_run, sources, paper_cfg):
    cv = []
    for _, row in paper_run.rows.iterrows():
        si = 0 if row["location"] == sources[0][0].location else 1
        tracks, road = sources[si]
        train, test = P.driver_split(tracks, road, int(row["ego_id"]), paper_cfg)
        assert len(test) == row["n_test"] and len(train) == row["n_train_scenes"]
        assert paper_run.buffers[row["driver"]]["proposed"]["test"].scene_ids == \
            tuple(s.scene_id for s in test)
        fde = [baseline_fde(s, road, "constant_velocity", step=49) for s in test]
        assert np.allclose(paper_run.baselines[row["driver"]]["constant_velocity"], fde)
        cv.append(np.mean(fde))
    f7 = paper_run.tables["fig7"].set_index("method")
    assert f7.loc["constant velocity", "mean"] == pytest.approx(np.mean(cv), rel=1e-9)


def test_validity_filter_and_drop_counts(paper_run, paper_cfg):
    for _, row in paper_run.rows.iterrows():
        for kind in ("proposed", "no_reactive", "forecast"):
            tr = paper_run.buffers[row["driver"]][kind]["train"]
            h = tr.human_index
            assert np.all(tr.fde[np.arange(tr.n_scenes), h] <= paper_cfg.max_demo_fde_m)
            assert np.all(tr.features[np.arange(tr.n_scenes), h, COLL] == 0)
            assert row[f"n_train_{kind}"] == tr.n_scenes
            assert row[f"n_train_{kind}"] + row[f"n_dropped_{kind}"] == row["n_train_scenes"]


def test_no_reactive_variant_has_zero_interaction(paper_run):
    prop = [paper_run.buffers[d]["proposed"][s].features[..., INTER]
            for d in paper_run.buffers for s in ("train", "test")]
    norx = [paper_run.buffers[d]["no_reactive"][s].features[..., INTER]
            for d in paper_run.buffers for s in ("train", "test")]
    assert max(float(a.max()) for a in prop) > 0.0     # the feature is alive in the reactive env
    assert all(np.all(a == 0.0) for a in norx)
    for ws in paper_run.personalized.values():
        assert np.all(np.isfinite(ws["no_reactive"].weights))


def test_paper_mode_buffers_hold_30_candidates_plus_human(paper_run):
    for d, vb in paper_run.buffers.items():
        te = vb["proposed"]["test"]
        assert te.features.shape[1] == 31 and te.mask.all()
        assert np.all(te.human_index == 30)


def test_deterministic_and_map_fn_independent(paper_run, sources, paper_cfg, drivers):
    def listcomp_map(fn, *iterables):
        return [fn(*args) for args in reversed(list(zip(*iterables)))][::-1]

    again = P.run_protocol(sources, paper_cfg, drivers, map_fn=listcomp_map)
    pd.testing.assert_frame_equal(paper_run.rows, again.rows, check_exact=True)
    for v, w in paper_run.general.items():
        assert np.array_equal(w.weights, again.general[v].weights)
        assert np.array_equal(w.feature_scales, again.general[v].feature_scales)
    for d, ws in paper_run.personalized.items():
        for v, w in ws.items():
            assert np.array_equal(w.weights, again.personalized[d][v].weights)
    for name in paper_run.tables:
        pd.testing.assert_frame_equal(paper_run.tables[name], again.tables[name], check_exact=True)


def test_clean_mode_runs_with_disjoint_windows_and_pool(sources):
    cfg = replace(PC.ProtocolConfig.clean(), irl=IRLConfig(epochs=60))
    ev, pool = P.eligible_drivers(sources, cfg)
    assert pool, "CommonRoad drivers with few clean scenes join the general pool"
    keys = [PC.driver_key(sources[si][0], vid) for si, vid in ev[:2]]
    res = P.run_protocol(sources, cfg, keys, variants=("proposed", "no_reactive"))
    assert len(res.rows) == 2
    assert (res.rows["test_overlapping_train"] == 0).all()
    assert _finite(res.tables["fig7"]["mean"])
    assert _finite(res.tables["table1"].set_index("method").loc[["proposed", "no_reactive"], "hl_test"])
    # forecast not requested: its table rows are NaN, not errors
    assert not np.isfinite(res.tables["table3"]["hl_test"]).any()
    for d in res.buffers:
        te = res.buffers[d]["proposed"]["test"]
        assert te.features.shape[1] <= 34                  # 11 speeds x available lanes + human
        tr_ids = set(res.buffers[d]["proposed"]["train"].scene_ids)
        assert not tr_ids & set(te.scene_ids)


def test_build_buffer_cache_round_trip(tmp_path, sources, paper_cfg, drivers, monkeypatch):
    tracks, road = sources[0]
    ego = int(drivers[0].rsplit(":", 1)[1])
    train, _ = P.driver_split(tracks, road, ego, paper_cfg)
    scenes = train[:3]
    a = PB.build_buffer(scenes, road, paper_cfg, "proposed", cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1
    b = PB.build_buffer(scenes, road, paper_cfg, "no_interaction", cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 1          # no_interaction reuses proposed
    assert np.array_equal(a.features[..., [i for i in range(8) if i != INTER]], b.features)
    c = PB.build_buffer(scenes, road, paper_cfg, "proposed", cache_dir=tmp_path)
    assert np.array_equal(a.features, c.features) and np.array_equal(a.ade, c.ade)
    PB.build_buffer(scenes, road, paper_cfg, "no_reactive", cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    other = replace(paper_cfg, seed=1)                      # different noise -> different key
    assert PB.buffer_key(scenes, other, "proposed") != PB.buffer_key(scenes, paper_cfg, "proposed")
    # another feature set of the kind is another buffer (a stale cached one was loaded before)
    key = PB.buffer_key(scenes, paper_cfg, "extended")
    feature_registry.register_feature(feature_registry.FeatureSpec(
        "renamed", "a feature joining the extended set", "m",
        step_values=lambda cols, ctx: cols.x_m, variants=frozenset({"extended"})))
    try:
        assert PB.buffer_key(scenes, paper_cfg, "extended") != key
    finally:
        feature_registry.unregister_feature("renamed")
    assert PB.buffer_key(scenes, paper_cfg, "extended") == key
    # another method (any core module's bytes) is another buffer: a cache dir kept across
    # code versions served an older method's buffers
    monkeypatch.setattr(PB, "method_digest", lambda: "another method")
    assert PB.buffer_key(scenes, paper_cfg, "extended") != key
    fresh = PB.build_buffer(scenes, road, paper_cfg, "proposed")
    assert np.array_equal(a.features, fresh.features)
    nh = PB.build_buffer(scenes, road, paper_cfg, "proposed", include_human=False)
    assert np.all(nh.human_index == -1) and nh.features.shape[1] == 30


def test_scene_entries_human_last_and_seeded_noise(sources, paper_cfg, drivers):
    tracks, road = sources[0]
    ego = int(drivers[0].rsplit(":", 1)[1])
    scene = P.driver_scenes(tracks, road, ego, paper_cfg)[0]
    e1 = PB.scene_entries(scene, road, paper_cfg)
    e2 = PB.scene_entries(scene, road, paper_cfg)
    assert e1["human_index"] == len(e1["candidates"]) - 1 == 30
    assert e1["candidates"].is_human[-1] and not e1["candidates"].is_human[:-1].any()
    assert e1["features"].shape == (31, 8) and e1["fde"].shape == (31,)
    assert np.array_equal(e1["features"], e2["features"])
    e3 = PB.scene_entries(scene, road, paper_cfg, rng=np.random.default_rng(99))
    assert not np.allclose(e1["candidates"].target_y[:-1], e3["candidates"].target_y[:-1])
    f = PB.scene_entries(scene, road, paper_cfg, "forecast")
    assert f["scene"].neighbour_present.all()


def test_fit_driver_matches_protocol_row(paper_run, sources, paper_cfg, drivers):
    tracks, road = sources[0]
    key = drivers[0]
    r = fit_driver(tracks, road, int(key.rsplit(":", 1)[1]), paper_cfg)
    row = next(d for d in paper_run.drivers if d.driver == key)
    assert r.driver_id == key and r.n_train == row.demos["proposed"].kept
    assert r.n_dropped == row.demos["proposed"].dropped and r.n_test == row.n_test
    assert np.array_equal(r.weights.weights, paper_run.personalized[key]["proposed"].weights)
    scores = row.scores("personalized", "proposed")
    assert r.test_metrics["hl_mean"] == pytest.approx(scores.hl_test_m)
    assert r.train_metrics["log_likelihood_mean"] == pytest.approx(scores.ll_train)


def test_rows_are_frozen_and_the_dataframe_is_their_view(paper_run):
    first = paper_run.drivers[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.n_test = 0
    assert [d.driver for d in paper_run.drivers] == sorted(d.driver for d in paper_run.drivers)
    view = paper_run.rows.set_index("driver").loc[first.driver]
    s = first.scores("shrunk", "no_reactive")
    assert view["shrunk_no_reactive_top1_ade_test"] == s.top1_ade_test_m
    assert view["constant_velocity_hl_test"] == first.baselines["constant_velocity"].hl_test_m
    assert view["human_lc_test"] == first.human.lane_changes
    assert np.isnan(first.scores("personalized", "not_run").hl_test_m)


def test_cli_prints_tables(ngsim_dir, capsys):
    rc = protocol_cli.main(["--data", str(ngsim_dir), "--source", "i80", "--mode", "clean",
                 "--max-drivers", "1", "--variants", "proposed"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "Fig. 7" in out and "| personalized (plain) | 1 |" in out
    assert "personalized (shrunk)" in out and "causal smoothing" in out


def test_paper_mode_starts_on_short_sources_are_a_second_apart(sources):
    cfg = PC.ProtocolConfig.paper()
    tracks, road = sources[1]
    ev, pool = P.eligible_drivers(sources, replace(cfg, min_scenes_short=3))
    ego = next(vid for si, vid in ev if si == 1)
    frames = [s.frame0 for s in P.driver_scenes(tracks, road, ego, cfg)]
    assert len(frames) >= 3 and np.min(np.diff(frames)) >= 10
    # the I-80 (60 s passes) keeps the reference's 50 starts
    i80_ego = next(vid for si, vid in ev if si == 0)
    assert len(P.driver_scenes(*sources[0], i80_ego, cfg)) == 50


def test_paper_schedule_selection_refits_the_personalized_weights(sources, paper_cfg, drivers):
    """With the paper's selection on, the chosen (l2, lr, epochs) is recorded in the result's
    config and the personalized weights are the fits with it."""
    cfg = replace(paper_cfg, select_hyperparameters=True)
    res = P.run_protocol(sources, cfg, drivers[:3], variants=("proposed",))
    sel = res.adam_selection
    assert sel is not None and len(sel.grid) == 27
    assert (res.config.irl.l2, res.config.irl.lr, res.config.irl.epochs) == \
        (sel.l2, sel.lr, sel.epochs)
    key = res.rows["driver"].iloc[0]
    w, _ = fit_maxent(res.buffers[key]["proposed"]["train"], replace(res.config.irl,
                                                                     hl_k=cfg.hl_k))
    np.testing.assert_array_equal(w.weights, res.personalized[key]["proposed"].weights)
    assert "paper's own selection" in format_tables(res)


def test_shrinkage_work_runs_in_the_mapper_and_equals_shrink_drivers(sources, paper_cfg,
                                                                     drivers):
    """The per-driver shrinkage work (CV curves, shrunk fits) goes through ``map_fn`` (onto the
    workers), one item per evaluated driver, and gives exactly what
    ``personalization.shrink_drivers`` gives in one process."""
    seen = []

    def recording_map(fn, *iterables):
        items = list(zip(*iterables))
        seen.append((fn.__name__, len(items)))
        return [fn(*args) for args in items]

    res = P.run_protocol(sources, paper_cfg, drivers, map_fn=recording_map)
    n = len(res.rows)
    assert n == len(drivers)                 # all evaluated: the pool is their training buffers
    assert seen == [("_driver_job", n), ("_driver_refine", n), ("_driver_shrunk", n)]
    irl = P.irl_for(paper_cfg)
    for v, g in res.general.items():
        trains = {d: res.buffers[d][v]["train"] for d in res.personalized}
        fits, choice = shrink_drivers(trains, list(trains.values()), list(trains), g,
                                      lambda b: P.fit_general(b, paper_cfg), irl,
                                      paper_cfg.shrinkage)
        got = res.strengths[v]
        assert choice.strength == got.strength and choice.n_folds == got.n_folds > 0
        assert np.array_equal(choice.cv_human_likeness_m, got.cv_human_likeness_m,
                              equal_nan=True)
        for d, w in fits.items():
            assert np.array_equal(w.weights, res.shrunk[d][v].weights)


def test_code_digest_follows_the_bytes_of_the_code(tmp_path):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("X = 1\n")
    b.write_text("Y = 2\n")
    d = PB.code_digest([a, b])
    assert PB.code_digest([b, a]) == d                      # order of the listing: same code
    a.write_text("X = 2\n")
    assert PB.code_digest([a, b]) != d
    assert len(PB.method_digest()) == 40 and PB.method_digest() == PB.method_digest()
