"""Offline trainer on real I-80 data: recorder bag -> trainer -> weights -> report, end to end.

- weights fitted from the bag equal those fitted from the same scenes read from the source file;
- Dask LocalCluster (2 workers) gives exactly the serial result;
- the report's numbers are those recomputed from the saved weights files;
- the trainer node publishes the weights latched on /reward_weights;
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

from drivirl_nodes.core.closed_loop_drivers import PREFERRED_HEADWAY_KEY  # noqa: E402
from drivirl_nodes.core.errors import DataError  # noqa: E402
from drivirl_nodes.core.feature_registry import DRIVING_FEATURE_NAMES  # noqa: E402
from drivirl_nodes.core.features import FEATURE_NAMES  # noqa: E402
from drivirl_nodes.core.planner import DRIVING_COSTS  # noqa: E402
from drivirl_nodes.core.reward import load_weights  # noqa: E402
from drivirl_nodes.core.road import load_road  # noqa: E402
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
from drivirl_nodes.pipeline.planning import fitted_for_driving  # noqa: E402
from drivirl_nodes.pipeline.sources import SourceSpec, load_source  # noqa: E402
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


def test_train_writes_the_driving_weights_closedloop_fits(i80_bag, tmp_path):
    """`train` writes, beside the paper's files, the driving weights (``<out>/driving/``):
    the fit `closedloop` drives with, the same numbers for the same drivers and data
    (extended features, costs <= 0, each personal model's preferred headway)."""
    out = tmp_path / "w"
    res = subprocess.run([sys.executable, str(ROOT / "ros2_ws" / "start_training.py"), "--bag",
                          str(i80_bag), "--drivers", "1", "--variants", "proposed",
                          "--scheduler", "serial", "--no-progress", "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"online --closed-loop --weights {out} --ego ID (1 drivers' driving" in res.stdout
    sources, _labels = training.load_sources([i80_bag])
    fitted = closed_loop_cli.fit_egos(sources, [SourceSpec(str(i80_bag))], [1], None,
                                      closed_loop_cli.StartAt.PASS, seed=0)
    assert [f.ego_id for f in fitted] == [1]
    d = out / "driving"
    for f in fitted:
        for kind, path in (("personalized", d / f"{f.ego_id}.yaml"),
                           ("shrunk", d / "shrunk" / f"{f.ego_id}.yaml"),
                           ("validated", d / "validated" / f"{f.ego_id}.yaml"),
                           ("general", d / "general.yaml")):
            w, want = load_weights(path), f.weights[kind]
            assert w.feature_names == want.feature_names == DRIVING_FEATURE_NAMES, path
            assert np.array_equal(w.weights, want.weights), path
            assert np.array_equal(w.feature_scales, want.feature_scales), path
            assert fitted_for_driving(w) and w.summary["variant"] == "extended"
            costs = [x for n, x in zip(w.feature_names, w.weights) if n in DRIVING_COSTS]
            assert max(costs) <= 0.0 and min(costs) < 0.0, path
            if kind == "validated":         # its strength; general's weights at inf
                assert w.summary[STRENGTH_KEY] == want.summary[STRENGTH_KEY], path
            if kind != "general" and PREFERRED_HEADWAY_KEY in want.summary:
                h = w.summary[PREFERRED_HEADWAY_KEY]
                assert h == want.summary[PREFERRED_HEADWAY_KEY] and 0.5 < h < 4.0, path
            else:
                assert PREFERRED_HEADWAY_KEY not in w.summary     # the run's, when it drives
                assert kind != "validated" or want.summary[STRENGTH_KEY] == "inf", path
    paper = load_weights(out / "1.yaml")     # the paper's file is what it was: 8, unbounded
    assert paper.feature_names == FEATURE_NAMES and not fitted_for_driving(paper)
    assert PREFERRED_HEADWAY_KEY not in paper.summary


def test_trainer_node_publishes_latched_weights(i80_bag, tmp_path):
    out = tmp_path / "w"
    proc = launch.start("trainer", {"bags": [str(i80_bag)], "drivers": ["1", "2"], "mode": "clean",
                                    "variants": ["proposed"], "scheduler": "serial",
                                    "out_dir": str(out), "linger_s": 60.0, "progress": False},
                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("probe_weights", context=ctx)
    got = {}
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
    node.create_subscription(RewardWeights, "/reward_weights",
                             lambda m: got.__setitem__(m.driver_id, weights_from_msg(m)), qos)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    t_end = time.monotonic() + 60
    try:
        while len(got) < 3 and time.monotonic() < t_end and proc.poll() is None:
            ex.spin_once(timeout_sec=0.1)
    finally:
        node.destroy_node()
        rclpy.shutdown(context=ctx)
        launch.stop([proc])
    log = proc.stdout.read()
    assert set(got) == {"i-80:1", "i-80:2", "general"}, log
    for name, key in (("1", "i-80:1"), ("2", "i-80:2"), ("general", "general")):
        w = load_weights(out / f"{name}.yaml")
        assert np.array_equal(w.weights, got[key].weights)
        assert np.array_equal(w.feature_scales, got[key].feature_scales)
    # and, as `train` does, the driving weights beside them (parameter driving, default true)
    assert all(fitted_for_driving(load_weights(out / "driving" / f"{n}.yaml"))
               for n in ("1", "2", "general"))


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
