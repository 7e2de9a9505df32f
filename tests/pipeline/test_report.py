"""Report plumbing on real I-80 data (no ROS): tables in report.md are the protocol's numbers,
figures are real PNGs, weights files round-trip, the table parser and formatter agree."""
from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest

from drivirl_nodes.core.reward import load_weights
from drivirl_nodes.pipeline import report, training
from drivirl_nodes.pipeline.sources import load_source
from tests.md_tables import parse_md_table


@pytest.fixture(scope="module")
def run(i80_path):
    src = load_source(i80_path)
    cfg = training.make_config("clean", seed=1)
    return training.train([(src.tracks, src.road)], cfg, [1, 2, 5], scheduler="serial",
                          progress=False, labels=[src.label])


def test_fmt_and_table_roundtrip():
    assert report.fmt(1.23456) == "1.235" and report.fmt(float("nan")) == "-"
    assert report.fmt(None) == "-"
    md = "## T\n\n" + report.md_table(["a", "b"], [["x", 1.0], ["y", np.nan]]) + "\n\nafter"
    assert parse_md_table(md, "## T") == [["x", "1.000"], ["y", "-"]]


def test_report_tables_match_result(run, tmp_path):
    md = report.write_report({"clean": run}, tmp_path, "unit", n_candidate_drivers=1)
    text = md.read_text()
    res = run.result
    f7 = res.tables["fig7"].set_index("method")
    rows = {r[0]: r for r in parse_md_table(text, "Fig. 7")}
    for m in ("personalized (plain)", "personalized (shrunk)", "general",
              "IDM+MOBIL (paper parameters)", "constant velocity"):
        assert rows[m][2] == report.fmt(f7.loc[m, "mean"]), m
    # per-driver means -> the table's mean (mean over drivers)
    assert f7.loc["personalized (plain)", "mean"] == pytest.approx(
        res.rows["personalized_proposed_hl_test"].mean(), abs=1e-12)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    got = {r["method"]: r["mean"] for r in metrics["modes"]["clean"]["tables"]["fig7"]}
    assert got["general"] == pytest.approx(f7.loc["general", "mean"], abs=1e-12)
    t1 = {r[0]: r for r in parse_md_table(text, "Table 1")}
    assert set(t1) == {"proposed", "no_interaction", "no_reactive"}
    assert "2.066" in text and "i-80" in text.lower()


def test_figures_are_pngs(run, tmp_path):
    report.write_report({"clean": run}, tmp_path, "unit", n_candidate_drivers=2)
    names = json.loads((tmp_path / "metrics.json").read_text())["modes"]["clean"]["figures"]
    assert "training_curves_clean.png" in names and "hl_boxplot_clean.png" in names
    assert sum(n.startswith("candidates_clean_") for n in names) == 2
    for n in names:
        img = mpimg.imread(tmp_path / n)
        assert img.ndim == 3 and img.shape[0] > 200 and img.std() > 0.01, n
    # the general training history is the one of run_protocol's general fit (no refit)
    assert "general" in run.histories["proposed"]
    h = run.histories["proposed"]["general"]
    g = run.result.general["proposed"]
    irl = run.result.config.irl
    n_points = irl.epochs if irl.optimizer == "adam" else g.summary["iterations"] + 1
    assert len(h["log_likelihood"]) == n_points
    np.testing.assert_array_equal(h["theta"][-1] if irl.optimizer == "lbfgs" else g.weights,
                                  g.weights)
    assert "learning_curve_clean.png" in names


def test_write_weights_roundtrip(run, tmp_path):
    paths = training.write_weights(run.result, tmp_path, {"mode": "clean"})
    assert len(paths) == 4 * 4
    for key, ws in run.result.personalized.items():
        w = load_weights(tmp_path / f"{key.rpartition(':')[2]}.yaml")
        assert np.array_equal(w.weights, ws["proposed"].weights)
        assert w.summary["driver_key"] == key and w.summary["variant"] == "proposed"
    g = load_weights(tmp_path / "forecast" / "general.yaml")
    assert np.array_equal(g.weights, run.result.general["forecast"].weights)
