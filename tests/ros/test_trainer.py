"""Offline trainer on real I-80 data: recorder bag -> trainer -> weights -> report, end to end.

- weights fitted from the bag equal those fitted from the same scenes read from the source file;
- Dask LocalCluster (2 workers) gives exactly the serial result;
- the report's numbers are those recomputed from the saved weights files;
- `train --publish` (the trainer node) writes the driving weights closedloop fits beside the
  paper's and latches both on /reward_weights; a closed-loop planner fed from the topic drives
  with the driving ones (equal to the offline run with the file);
- bad bags (kill -9 recorder, no /traffic, unknown type, empty) give one-line DataErrors, and a
  truncated bag still trains on its complete chunks.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_msgs.msg import RewardWeights  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, simulate  # noqa: E402
from drivirl_nodes.core.closed_loop_drivers import PREFERRED_HEADWAY_KEY, RewardDriver  # noqa: E402
from drivirl_nodes.core.errors import DataError  # noqa: E402
from drivirl_nodes.core.feature_registry import DRIVING_FEATURE_NAMES  # noqa: E402
from drivirl_nodes.core.features import FEATURE_NAMES  # noqa: E402
from drivirl_nodes.core.planner import DRIVING_COSTS  # noqa: E402
from drivirl_nodes.core.reward import load_weights, save_weights  # noqa: E402
from drivirl_nodes.core.road import load_road  # noqa: E402
from drivirl_nodes.io import bagio  # noqa: E402
from drivirl_nodes.io import conversions as cv  # noqa: E402
from drivirl_nodes.io.conversions import weights_from_msg  # noqa: E402
from drivirl_nodes.pipeline import (  # noqa: E402
    closed_loop_cli,
    protocol,
    protocol_buffers,
    report,
    training,
)
from drivirl_nodes.pipeline.personal_validation import STRENGTH_KEY  # noqa: E402
from drivirl_nodes.pipeline.planning import fitted_for_driving, is_shrunk  # noqa: E402
from drivirl_nodes.pipeline.sources import SourceSpec, load_source, select  # noqa: E402
from drivirl_nodes.ros import launch  # noqa: E402
from tests.md_tables import parse_md_table
from tests.ros.helpers import write_messages  # noqa: E402

DRIVERS = [1, 2, 4]          # I-80 vehicles with enough scenes in both modes
PAPER_DRIVERS = [1, 2]
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bag_run(i80_bag):
    """Clean-mode training from the bag (serial), shared by several tests."""
    sources, labels = training.load_sources([i80_bag])
    cfg = training.make_config("clean", seed=3)
    return training.train(sources, cfg, DRIVERS, scheduler="serial", progress=False,
                          labels=labels), cfg


def _all_weights(result):
    out = {("general", v): w.weights for v, w in result.general.items()}
    for d, ws in result.personalized.items():
        for v, w in ws.items():
            out[(d, v)] = np.concatenate([w.weights, w.feature_scales])
    return out


def test_bag_weights_equal_source_weights(bag_run, i80_path):
    run, cfg = bag_run
    bag_tracks, bag_road = run.sources[0]
    src = load_source(i80_path)
    direct = training.train([(src.tracks, src.road)], cfg, DRIVERS, scheduler="serial",
                            progress=False)
    a, b = _all_weights(run.result), _all_weights(direct.result)
    assert set(a) == set(b) and len(a) == len(DRIVERS) * 4 + 4
    for k in a:
        assert np.max(np.abs(a[k] - b[k])) <= 1e-9, k
    assert bag_road == src.road          # road from the bag's latched /road


def test_dask_equals_serial(bag_run):
    run, cfg = bag_run
    par = training.train(run.sources, cfg, DRIVERS, scheduler="local", n_workers=2,
                         progress=False)
    assert par.n_workers == 2 and par.scheduler == "local"
    a, b = _all_weights(run.result), _all_weights(par.result)
    assert set(a) == set(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert run.result.rows.equals(par.result.rows)


def test_weights_files_and_report_numbers(bag_run, i80_bag, tmp_path):
    run, cfg = bag_run
    wdir = tmp_path / "weights"
    paths = training.write_weights(run.result, wdir, training.run_summary(run, cfg))
    assert (wdir / "general.yaml").exists() and all((wdir / f"{d}.yaml").exists() for d in DRIVERS)
    assert (wdir / "no_interaction" / "general.yaml").exists()
    assert len(paths) == 4 * (len(DRIVERS) + 1)
    g = load_weights(wdir / "general.yaml")
    assert g.summary["mode"] == "clean" and "bag" in g.summary["sources"][0]
    assert "interaction" not in load_weights(wdir / "no_interaction" / "1.yaml").feature_names

    paper_cfg = training.make_config("paper", seed=3)
    paper = training.train(run.sources, paper_cfg, PAPER_DRIVERS, scheduler="serial",
                           progress=False, labels=run.labels)
    out = tmp_path / "reports" / "e2e"
    md = report.write_report({"clean": run, "paper": paper}, out, "e2e", n_candidate_drivers=2)
    for f in ("report.md", "metrics.json", "drivers_clean.csv", "drivers_paper.csv",
              "training_curves_clean.png", "hl_boxplot_clean.png", "training_curves_paper.png",
              "candidates_clean_i-80_1.png", "candidates_paper_i-80_2.png"):
        assert (out / f).stat().st_size > 0, f

    # recompute the clean-mode numbers from the saved weights files alone
    tracks, road = training.load_bag(i80_bag).source
    pers_test, gen_test, pers_train_hl, pers_train_ll = [], [], [], []
    for d in DRIVERS:
        w = load_weights(wdir / f"{d}.yaml")
        train, test = protocol.driver_split(tracks, road, d, cfg)
        te = protocol_buffers.build_buffer(test, road, cfg, "proposed")
        tr = protocol_buffers.build_buffer(train, road, cfg, "proposed")
        tr = tr.select(protocol_buffers.valid_demos(tr, cfg))
        pers_test.append(protocol.evaluate(w, te, cfg.hl_k)["hl_mean"])
        gen_test.append(protocol.evaluate(g, te, cfg.hl_k)["hl_mean"])
        m = protocol.evaluate(w, tr, cfg.hl_k)
        pers_train_hl.append(m["hl_with_human_mean"])
        pers_train_ll.append(m["log_likelihood_mean"])
    metrics = json.loads((out / "metrics.json").read_text())["modes"]["clean"]["tables"]
    fig7 = {r["method"]: r for r in metrics["fig7"]}
    t1 = {r["method"]: r for r in metrics["table1"]}
    assert fig7["personalized (plain)"]["mean"] == pytest.approx(np.mean(pers_test), abs=1e-9)
    assert fig7["general"]["mean"] == pytest.approx(np.mean(gen_test), abs=1e-9)
    assert t1["proposed"]["hl_train"] == pytest.approx(np.mean(pers_train_hl), abs=1e-9)
    assert t1["proposed"]["ll_train"] == pytest.approx(np.mean(pers_train_ll), abs=1e-9)
    # ... and report.md shows these very numbers
    text = md.read_text()
    clean_part = text.split("## Mode `paper`")[0]
    rows = {r[0]: r for r in parse_md_table(clean_part, "Fig. 7")}
    assert rows["personalized (plain)"][2] == report.fmt(np.mean(pers_test))
    assert rows["general"][2] == report.fmt(np.mean(gen_test))
    t1_rows = {r[0]: r for r in parse_md_table(clean_part, "Table 1")}
    assert t1_rows["proposed"][1] == report.fmt(np.mean(pers_train_hl))
    assert t1_rows["proposed"][3] == report.fmt(np.mean(pers_train_ll))
    assert "2.066" in text and "paired t-test" in text.lower()


def _probe_weights(count: int, timeout_s: float, proc) -> list:
    """The latched /reward_weights as a late subscriber gets them (a real rclpy node)."""
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("probe_weights", context=ctx)
    got = []
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
    node.create_subscription(RewardWeights, "/reward_weights",
                             lambda m: got.append(weights_from_msg(m)), qos)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    t_end = time.monotonic() + timeout_s
    try:
        while len(got) < count and time.monotonic() < t_end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    return got


def test_train_publish_feeds_a_closed_loop_planner_its_driving_weights(i80_bag, i80_path,
                                                                       tmp_path):
    """`train --bag B --publish` (the trainer node) writes, beside the paper's files, the
    driving weights (``<out>/driving/``: the fit `closedloop` drives with, the same numbers for
    the same drivers and data: extended features, costs <= 0, each personal model's preferred
    headway) and latches both kinds on /reward_weights, each message equal to its file; a
    closed-loop planner fed from the topic (``online --closed-loop --weights-topic``, its
    weights directory holding paper weights only) drives with the driving weights, exactly as
    ``simulate`` drives with the file, and refuses the paper ones, one line."""
    out, ego = tmp_path / "w", 1
    trainer = subprocess.Popen(
        [sys.executable, str(ROOT / "ros2_ws" / "start_training.py"), "--bag", str(i80_bag),
         "--drivers", str(ego), "--variants", "proposed", "--scheduler", "serial",
         "--no-progress", "--out", str(out), "--publish", "--validated"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        t_end = time.monotonic() + 300
        lines = []
        for line in trainer.stdout:                  # until it has written and latched
            lines.append(line)
            if line.startswith("[trainer] done") or time.monotonic() > t_end:
                break
        assert "[trainer] done: 6 weight sets (4 driving, 2 paper) latched on " \
            "/reward_weights" in "".join(lines), "".join(lines)[-3000:]
        got = _probe_weights(6, 60, trainer)
        # ... the planner, its directory holding the paper's weights only (they would drive
        # with a warning): it waits for the topic's driving weights before its first plan
        paper_dir = tmp_path / "paper"
        save_weights(load_weights(out / f"{ego}.yaml"), paper_dir / f"{ego}.yaml")
        t0 = time.monotonic()
        run = subprocess.run(
            [sys.executable, str(ROOT / "ros2_ws" / "start_online.py"), "--source",
             str(i80_path), "--ego", str(ego), "--closed-loop", "--max-duration", "4",
             "--rate", "0", "--weights-dir", str(paper_dir), "--weights-topic", "60",
             "--bags-dir", str(tmp_path), "--bag", "run", "--reference-timeout", "90"],
            capture_output=True, text=True, timeout=300)
        wall = time.monotonic() - t0
    finally:
        launch.stop([trainer])
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-4000:]

    # the files: the driving weights are the fit closedloop drives with; the paper's unchanged
    sources, _labels = training.load_sources([i80_bag])
    fitted = closed_loop_cli.fit_egos(sources, [SourceSpec(str(i80_bag))], [ego], None,
                                      closed_loop_cli.StartAt.PASS, seed=0, validated=True)
    assert [f.ego_id for f in fitted] == [ego]
    d = out / "driving"
    for kind, path in (("personalized", d / f"{ego}.yaml"),
                       ("shrunk", d / "shrunk" / f"{ego}.yaml"), ("general", d / "general.yaml"),
                       ("validated", d / "validated" / f"{ego}.yaml")):
        w, want = load_weights(path), fitted[0].weights[kind]
        assert w.feature_names == want.feature_names == DRIVING_FEATURE_NAMES, path
        assert np.array_equal(w.weights, want.weights), path
        assert np.array_equal(w.feature_scales, want.feature_scales), path
        assert fitted_for_driving(w) and w.summary["variant"] == "extended"
        costs = [x for n, x in zip(w.feature_names, w.weights) if n in DRIVING_COSTS]
        assert max(costs) <= 0.0 and min(costs) < 0.0, path
        if kind == "validated":         # its strength; general's weights (no headway) at inf
            assert w.summary[STRENGTH_KEY] == want.summary[STRENGTH_KEY], path
        if kind != "general" and PREFERRED_HEADWAY_KEY in want.summary:
            h = w.summary[PREFERRED_HEADWAY_KEY]
            assert h == want.summary[PREFERRED_HEADWAY_KEY] and 0.5 < h < 4.0, path
        else:
            assert PREFERRED_HEADWAY_KEY not in w.summary     # the run's, when it drives
            assert kind != "validated" or want.summary[STRENGTH_KEY] == "inf", path
    paper = load_weights(out / f"{ego}.yaml")     # the paper's file is what it was: 8, unbounded
    assert paper.feature_names == FEATURE_NAMES and not fitted_for_driving(paper)
    assert PREFERRED_HEADWAY_KEY not in paper.summary

    # the topic: every published set equals its file; driving first, paper general last
    files = [d / f"{ego}.yaml", d / "shrunk" / f"{ego}.yaml", d / "validated" / f"{ego}.yaml",
             d / "general.yaml", out / f"{ego}.yaml", out / "general.yaml"]
    assert len(got) == len(files)
    for w, path in zip(got, files):
        f = load_weights(path)
        assert (w.driver_id, w.feature_names) == (f.driver_id, f.feature_names), path
        assert np.array_equal(w.weights, f.weights), path
        assert np.array_equal(w.feature_scales, f.feature_scales), path
        assert fitted_for_driving(w) == fitted_for_driving(f), path
    assert is_shrunk(got[1]) and not any(is_shrunk(w) for w in got[:1] + got[2:])

    # the planner: it drove with the topic's driving weights, bit for bit the offline run
    # with the driving file, and said so; the paper ones on the topic were refused
    assert f"drives with {paper_dir / f'{ego}.yaml'}: paper weights, NOT fitted" in log
    assert f"ego {ego}: weights swapped; ego {ego} drives with driving weights " \
        f"/reward_weights (driver 'i-80:{ego}' driving) (12 features, costs <= 0, " \
        "preferred headway" in log, log[-4000:]
    assert f"ego {ego}: ignored /reward_weights (driver 'i-80:{ego}'): paper weights, NOT " \
        "fitted for driving; keeps driving weights" in log, log[-4000:]
    src = load_source(i80_path)
    off = simulate(select(src.tracks), src.road, ego,
                   RewardDriver("personalized", load_weights(d / f"{ego}.yaml")),
                   ClosedLoopConfig(max_duration_s=4.0))
    by_frame = {s.frame: s for s in bagio.read_snapshots(tmp_path / "run")}
    frames = off.frame0 + np.arange(off.steps + 1)
    xy = np.array([[by_frame[f].x[list(by_frame[f].id).index(ego)],
                    by_frame[f].y[list(by_frame[f].id).index(ego)]] for f in frames])
    dev = np.hypot(xy[:, 0] - off.x_m, xy[:, 1] - off.y_m)
    print(f"closed loop fed by train --publish: ego {ego}, {off.steps} steps, max |d| = "
          f"{dev.max():.3e} m, {wall:.0f} s wall")
    assert off.steps > 20 and dev.max() <= 1e-6
    human = np.hypot(xy[:, 0] - off.human_x_m, xy[:, 1] - off.human_y_m)
    assert human[-1] > 1e-3           # the simulated ego, not the log


# ---- bad bags ----------------------------------------------------------------------------------
def _truncated_bag(tmp: Path, source: str) -> Path:
    """Recorder + replay (10x real time); the recorder is killed with SIGKILL mid-way."""
    rec = launch.start("recorder", {"bag_name": "trunc", "bags_dir": str(tmp)},
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rep = launch.start("replay", {"source": source, "rate": 10.0, "wait_for_subscribers": 1,
                                  "markers_hz": 2.0},
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bag = tmp / "trunc"
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and not (any(bag.glob("*.mcap")) and
                                            next(bag.glob("*.mcap")).stat().st_size > 600_000):
        time.sleep(0.1)
    rec.send_signal(signal.SIGKILL)
    rec.wait()
    launch.stop([rep])
    assert not (bag / "metadata.yaml").exists()
    return bag


def _unknown_type_bag(path: Path) -> Path:
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    c = w.add_connection("/traffic", "acme_msgs/msg/Blob", msgdef="uint8[] data",
                         rihs01="RIHS01_" + "0" * 64)
    w.write(c, 1, bytes([0, 1, 0, 0, 3, 0, 0, 0, 1, 2, 3, 0]))
    w.close()
    return path


def test_bad_bags_one_line_errors_and_truncated_trains(tmp_path, i80_path, i80_bag):
    trunc = _truncated_bag(tmp_path, str(i80_path))
    bd = training.load_bag(trunc)
    full = training.load_bag(i80_bag)
    assert bd.truncated and bd.readable_path != trunc
    n_frames = len(np.unique(bd.tracks.frame))
    assert 0 < n_frames < len(np.unique(full.tracks.frame))
    # what survived is exactly the head of the full recording
    keep = full.tracks.frame <= bd.tracks.frame.max()
    assert np.array_equal(np.sort(full.tracks.x[keep]), np.sort(bd.tracks.x))
    cfg = training.make_config("clean", min_scenes=2)
    ev, _ = protocol.eligible_drivers([bd.source], cfg)
    assert ev, "the truncated bag still has drivers with scenes"
    run = training.train([bd.source], cfg, [vid for _, vid in ev[:2]], variants=["proposed"],
                         scheduler="serial", progress=False)
    assert run.result.personalized and "proposed" in run.result.general

    write_messages(tmp_path / "notraffic", [
        ("/road", "drivirl_msgs/msg/RoadDescription", 1, cv.road_to_msg(load_road("i-80")))])
    write_messages(tmp_path / "empty", [])
    _unknown_type_bag(tmp_path / "unknown")
    expect = {"notraffic": "no /traffic topic", "empty": "bag is empty",
              "unknown": "unknown message type(s) acme_msgs/msg/Blob on /traffic"}
    for name, phrase in expect.items():
        with pytest.raises(DataError) as ei:
            training.load_bag(tmp_path / name)
        msg = str(ei.value)
        assert phrase in msg and "\n" not in msg and str(tmp_path / name) in msg, msg
    # the command and the node print the same one line and exit 2
    res = subprocess.run([sys.executable, str(ROOT / "ros2_ws" / "start_training.py"),
                          "--bag", str(tmp_path / "empty"), "--scheduler", "serial"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "bag is empty" in res.stderr
    node = subprocess.run(launch.node_command("trainer", {"bags": [str(tmp_path / "unknown")],
                                                          "scheduler": "serial"}),
                          capture_output=True, text=True, timeout=60)
    assert node.returncode == 2, node.stderr
    last = node.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "acme_msgs/msg/Blob" in last
