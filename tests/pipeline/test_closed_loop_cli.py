"""The closedloop command: Dask equals serial, bad input in one line, a small real report."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core import closed_loop_metrics as clm
from drivirl_nodes.core.closed_loop import ClosedLoopConfig
from drivirl_nodes.core.drivers import default_closed_loop_names
from drivirl_nodes.pipeline import closed_loop_cli as CLI
from drivirl_nodes.pipeline.driving_weights import (
    fit_driving,
    read_driving_weights,
    write_driving_weights,
)
from drivirl_nodes.pipeline.sources import SourceSpec, load_spec
from drivirl_nodes.pipeline.training import file_stems, make_driving_config, parallel_map
from tests.core.test_closed_loop import _same, weights
from tests.md_tables import parse_md_table


# ---- the command: Dask = serial, bad input, a small real report ---------------------------------
def test_dask_and_serial_runs_are_identical(i80_path):
    spec = SourceSpec(str(i80_path))
    tracks, _road = load_spec(spec).pair
    cfg = ClosedLoopConfig(selection="sampled", max_duration_s=8.0)
    egos = [int(v) for v in tracks.vehicle_ids()[:4]]
    jobs = [CLI.EgoJob(f"i-80:{v}", spec, v, int(tracks.frame[tracks.rows_of(v)][0]),
                       (("general", weights()), ("constant_velocity", None)), cfg) for v in egos]
    serial = CLI.run_jobs(jobs)
    with parallel_map("local", 2, progress=False) as map_fn:
        dask = CLI.run_jobs(jobs, map_fn)
    assert [r.key for r in dask] == [r.key for r in serial]
    for a, b in zip(dask, serial):
        for ra, rb in zip(a.runs, b.runs):
            _same(ra, rb)
        assert a.metrics == b.metrics


@pytest.mark.parametrize("args, words", [
    (["--data", "/nonexistent/dir"], "data directory not found"),
    (["--data", "{data}", "--drivers", "nobody"], "invalid choice"),
    (["--data", "{data}", "--egos", "i-80:999999999"], "in none of the sources"),
    (["--data", "{data}", "--max-egos", "0"], "--max-egos"),
    (["--data", "{data}", "--source", "i80", "--weights", "/nonexistent"], "no driving/ here"),
])
def test_bad_input_is_one_line_and_exit_2(args, words, ngsim_dir, capsys):
    args = [a.format(data=ngsim_dir) for a in args]
    try:
        rc = CLI.cli([*args, "--source", "i80", "--workers", "1"])
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and words in err[0]


def test_report_on_two_real_egos(ngsim_dir, tmp_path, capsys):
    (tmp_path / "closed_loop.md").write_text("an earlier report")    # replaced, and it says so
    rc = CLI.cli(["--data", str(ngsim_dir), "--source", "i80", "--max-egos", "2",
                  "--workers", "1", "--max-duration-s", "15", "--out", str(tmp_path)])
    assert rc == 0
    md = (tmp_path / "closed_loop.md").read_text()
    n_drivers = len(default_closed_loop_names())         # validated: on request only
    rows = parse_md_table(md, "Every metric per driver model")
    assert len(rows) == len(clm.METRIC_NAMES) and all(len(r) == n_drivers + 1 for r in rows)
    assert all("[" in c and "(n=2)" in c for c in rows[0][1:])      # ADE: mean [CI] (n=2)
    head = parse_md_table(md, "## All sources")
    assert [r[0] for r in head][-2:] == ["human log (floor)", "oracle (upper bound)"]
    assert all(r[-1] == "2" for r in head)                           # two egos each
    paired = parse_md_table(md, "Paired on each ego's ADE")
    assert "personalized (plain) vs constant velocity" in [r[0] for r in paired]
    for png in ("closed_loop_summary.png", "closed_loop_paths.png", "closed_loop_boxes.png",
                "closed_loop_timelapse.png"):
        assert (tmp_path / png).stat().st_size > 10_000
    assert "Closest to the human" in md and "The floor" in md and "Contacts by kind" in md
    out = capsys.readouterr().out
    summary = [ln for ln in out.splitlines() if ln.startswith("[drivirl] closed loop: ")]
    assert len(summary) == 1, out                  # the run ends with one paragraph
    assert f"2 egos x {n_drivers} drivers" in summary[0]
    assert f"closed-loop report: {tmp_path / 'closed_loop.md'} (replaced the one written " in out
    assert all(f"{lbl}: at fault " in summary[0] for lbl in ("general", "human log (floor)"))


def test_a_training_runs_weights_drive_exactly_as_the_fit_they_came_from(i80_path, tmp_path,
                                                                         capsys):
    """closedloop --weights DIR (no fit) on the files train writes = closedloop's own fit."""
    spec = SourceSpec(str(i80_path))
    sources = [load_spec(spec).pair]
    fit = fit_driving(sources, make_driving_config(0), max_drivers=2)
    keys = [r.key for r in fit.drivers]
    write_driving_weights(fit, tmp_path / "w", file_stems(keys))
    start = CLI.StartAt.TEST
    fitted = CLI.fit_egos(sources, [spec], keys, None, start, 0)
    read, outside = CLI.egos_from_weights(read_driving_weights(tmp_path / "w"), sources, [spec],
                                          None, None, start)
    assert sorted(f.key for f in read) == sorted(keys) and outside == []
    by_key = {f.key: f for f in read}
    for f in fitted:
        assert by_key[f.key].frame0 == f.frame0 and by_key[f.key].ego_id == f.ego_id
        for name in ("personalized", "shrunk", "general"):
            a, b = f.weights[name], by_key[f.key].weights[name]
            assert a.feature_names == b.feature_names and list(a.weights) == list(b.weights)
    cfg = ClosedLoopConfig(max_duration_s=10.0)
    drivers = ("personalized", "shrunk", "general")
    ran = [CLI.run_jobs(CLI.jobs_for(sorted(x, key=lambda f: f.key), drivers, cfg))
           for x in (fitted, read)]
    for a, b in zip(*ran):
        for ra, rb in zip(a.runs, b.runs):
            _same(ra, rb)
        assert a.metrics == b.metrics
    rc = CLI.cli(["--source", str(i80_path), "--weights", str(tmp_path / "w"), "--max-egos", "1",
                  "--drivers", "general", "--workers", "1", "--max-duration-s", "5",
                  "--out", str(tmp_path / "r")])
    out = capsys.readouterr().out
    assert rc == 0 and "1 egos drive with the driving weights of " in out
    assert (tmp_path / "r" / "closed_loop.md").is_file()


def test_a_causal_world_starts_a_pass_after_the_filters_window(i80_path):
    """--smoothing causal: the ego's own causal speed estimate needs the filter's window."""
    centred = load_spec(SourceSpec(str(i80_path))).pair[0]
    causal = load_spec(SourceSpec(str(i80_path), smoothing="causal")).pair[0]
    need = int(causal.meta["smoothing_window_samples"])
    ego = int(centred.vehicle_ids()[0])
    frames = centred.frame[centred.rows_of(ego)]
    assert CLI.pass_start(centred, ego) == int(frames[0])
    assert CLI.pass_start(causal, ego) == int(frames[need - 1]) and need == 21
    i = int(np.flatnonzero(causal.frame[causal.rows_of(ego)] == CLI.pass_start(causal, ego))[0])
    assert np.all(np.isfinite(causal.vx[causal.rows_of(ego)][i:]))
