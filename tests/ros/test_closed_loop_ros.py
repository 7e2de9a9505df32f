"""The live ROS closed loop: replay (closed-loop mode) + planner over DDS drive the ego exactly
as ``core.closed_loop.simulate`` does offline; the recorded bag is marked and train/report refuse
it (closed-loop recordings are not human demonstrations); a missing or mismatched planner stops
the replay loudly instead of letting it continue on the log.

Real node processes started by the real ``drivirl.py online --closed-loop`` command, real DDS,
real MCAP bag, real I-80 rows; every process is bounded by a timeout."""
from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_msgs.msg import WorldStart  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402

from drivirl_nodes.core.closed_loop import (  # noqa: E402
    ClosedLoopConfig,
    ClosedLoopSim,
    Reference,
    planner_digest,
    planning_view,
    simulate,
)
from drivirl_nodes.core.closed_loop_drivers import (  # noqa: E402
    PREFERRED_HEADWAY_KEY,
    IdmMobilDriver,
    RewardDriver,
)
from drivirl_nodes.core.drivers import make_driver  # noqa: E402
from drivirl_nodes.core.errors import DataError  # noqa: E402
from drivirl_nodes.core.feature_registry import DRIVING_FEATURE_NAMES  # noqa: E402
from drivirl_nodes.core.features import FEATURE_NAMES  # noqa: E402
from drivirl_nodes.core.reward import RewardWeights, load_weights, save_weights  # noqa: E402
from drivirl_nodes.io import bagio  # noqa: E402
from drivirl_nodes.io import conversions as cv  # noqa: E402
from drivirl_nodes.pipeline import training  # noqa: E402
from drivirl_nodes.pipeline.planning import (  # noqa: E402
    FITTED_FOR_DRIVING,
    FITTED_FOR_KEY,
    ClosedLoopStrategy,
    reads_neighbour_future,
)
from drivirl_nodes.pipeline.sources import load_source, select  # noqa: E402
from drivirl_nodes.ros import launch  # noqa: E402
from drivirl_nodes.ros.nodes import common  # noqa: E402
from tests.ros.helpers import write_messages  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MAX_DURATION_S = 6.0     # six re-plans: bounded, and long enough for the world to carry over
# hand-set weights (not fitted on anything): progress, comfort, a strong aversion to risk
HAND = RewardWeights("hand", FEATURE_NAMES,
                     np.array([0.2, -1.0, -2.0, -0.5, -3.0, -1.0, -10.0, -1.0]),
                     np.array([300.0, 50.0, 10.0, 200.0, 20.0, 20.0, 1.0, 20.0]))
# hand-set driving weights (the extended set, costs <= 0, a preferred headway, marked as
# `train` marks its driving weights): what `online --closed-loop` drives with when the weights
# directory has a driving/ beside the paper's files
DRIVE = RewardWeights("hand-driving", DRIVING_FEATURE_NAMES,
                      np.array([0.2, -1.0, -2.0, -0.5, -3.0, -1.0, -10.0, -1.0,
                                -1.0, -1.0, -0.5, -1.0]),
                      np.array([300.0, 50.0, 10.0, 200.0, 20.0, 20.0, 1.0, 20.0,
                                200.0, 6.0, 160.0, 20.0]),
                      {FITTED_FOR_KEY: FITTED_FOR_DRIVING, PREFERRED_HEADWAY_KEY: 1.7})


@pytest.fixture(scope="module")
def case(i80_path):
    """(source, tracks, ego): the first vehicle (id order) with an 8 s pass whose offline 6 s
    run with the driving weights makes a neighbour react before the last re-plan, without an
    event (so the world's carry-over between periods is exercised, live and offline)."""
    src = load_source(i80_path)
    tracks = select(src.tracks)
    cfg = ClosedLoopConfig(max_duration_s=MAX_DURATION_S, record_neighbours=True)
    last_replan = round(MAX_DURATION_S / tracks.dt_s) - cfg.period_steps
    for vid in tracks.vehicle_ids():
        f = tracks.frame[tracks.rows_of(int(vid))]
        if f.size < 80 or np.any(np.diff(f[:80]) != 1):
            continue
        run = simulate(tracks, src.road, int(vid), RewardDriver("personalized", DRIVE), cfg)
        if (run.collision_step < 0 and run.offroad_step < 0
                and run.neighbours.overridden[last_replan].any()):
            return src, tracks, int(vid)
    pytest.fail("no I-80 ego makes a neighbour react before its last re-plan in 6 s")


def _bag(path: Path, i80_path: Path, custom: dict | None) -> Path:
    src = load_source(i80_path)
    tracks = select(src.tracks, duration_s=2.0)
    items = [("/road", "drivirl_msgs/msg/RoadDescription", 1, cv.road_to_msg(src.road))]
    for i, s in enumerate(cv.snapshots_from_tracks(tracks)):
        items.append(("/traffic", "drivirl_msgs/msg/TrafficSnapshot", 2 + i,
                      cv.snapshot_to_msg(s)))
    return write_messages(path, items, custom_data=custom)


def test_train_and_report_refuse_closed_loop_bags(tmp_path, i80_path):
    open_loop = _bag(tmp_path / "open", i80_path, {"drivirl.recorder": "test"})
    closed = _bag(tmp_path / "closed", i80_path, {training.CLOSED_LOOP_BAG_KEY: "54"})
    assert len(training.load_bag(open_loop).tracks) > 0          # the same bag, unmarked, loads
    with pytest.raises(DataError) as ei:
        training.load_bag(closed)
    msg = str(ei.value)
    assert "closed-loop recording (ego 54" in msg and "\n" not in msg and str(closed) in msg
    for script in ("start_training.py", "start_report.py"):
        res = subprocess.run([sys.executable, str(ROOT / "ros2_ws" / script), "--bag",
                              str(closed), "--scheduler", "serial"],
                             capture_output=True, text=True, timeout=120)
        last = res.stderr.strip().splitlines()[-1]
        assert res.returncode == 2 and last.startswith("error: "), res.stderr
        assert "closed-loop recording" in last and "Traceback" not in res.stderr


def test_online_closed_loop_equals_offline_and_its_bag_is_refused(tmp_path, i80_path, case):
    src, tracks, ego = case
    # a training run's layout: the paper's weights, and driving/ beside them (which drives)
    save_weights(HAND, tmp_path / f"{ego}.yaml")
    save_weights(DRIVE, tmp_path / "driving" / f"{ego}.yaml")
    weights = load_weights(tmp_path / "driving" / f"{ego}.yaml")
    t0 = time.monotonic()
    res = subprocess.run(
        [sys.executable, str(ROOT / "ros2_ws" / "start_online.py"), "--source", str(i80_path),
         "--ego", str(ego), "--closed-loop", "--max-duration", str(MAX_DURATION_S), "--rate", "0",
         "--weights-dir", str(tmp_path), "--bags-dir", str(tmp_path), "--bag", "run",
         "--reference-timeout", "90"], capture_output=True, text=True, timeout=400)
    wall = time.monotonic() - t0
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-4000:]
    assert "CLOSED LOOP: ego" in out and "closed loop ended" in out and "Traceback" not in out
    # the start line says which weights file drives: the driving one, not the paper's
    assert f"[drivirl] ego {ego} drives with driving weights {tmp_path / 'driving'}/{ego}.yaml " \
        f"(12 features, costs <= 0, preferred headway 1.70 s)" in res.stdout, res.stdout[-3000:]
    assert "NOT fitted for driving" not in out

    # the simulated ego of the bag == the core simulator, same ego, weights and start
    off = simulate(tracks, src.road, ego, RewardDriver("personalized", weights),
                   ClosedLoopConfig(max_duration_s=MAX_DURATION_S, record_neighbours=True))
    assert off.steps == round(MAX_DURATION_S / tracks.dt_s) and off.collision_step < 0
    snaps = bagio.read_snapshots(tmp_path / "run")
    by_frame = {s.frame: s for s in snaps}
    frames = off.frame0 + np.arange(off.steps + 1)
    assert sorted(by_frame) == frames.tolist()          # every simulated frame, nothing else
    xy = np.array([[by_frame[f].x[list(by_frame[f].id).index(ego)],
                    by_frame[f].y[list(by_frame[f].id).index(ego)]] for f in frames])
    dev = np.hypot(xy[:, 0] - off.x_m, xy[:, 1] - off.y_m)
    print(f"online == offline: ego {ego}, {off.steps} steps, {len(off.chosen)} periods, "
          f"max |d| = {dev.max():.3e} m, {len(off.overridden_ids)} neighbours reacted; "
          f"{wall:.0f} s wall")
    assert dev.max() <= 1e-6
    # online --closed-loop ends saying how the drive went (issue 22): the same run's numbers
    said = re.search(rf"^\[drivirl\] closed loop, ego {ego}: ([0-9.]+) s driven in "
                     rf"{len(off.chosen)} planning periods \(no event\); ADE to the human "
                     rf"([0-9.]+) m", res.stdout, re.M)
    assert said, res.stdout[-3000:]
    offline_dev = np.hypot(off.x_m - off.human_x_m, off.y_m - off.human_y_m)
    assert float(said.group(1)) == pytest.approx(off.steps * tracks.dt_s, abs=0.05)
    assert float(said.group(2)) == pytest.approx(offline_dev.mean(), abs=0.006)
    # and it is the *simulated* ego, not the log: it has left the human's path
    human = np.hypot(xy[:, 0] - off.human_x_m, xy[:, 1] - off.human_y_m)
    assert human[-1] > 1e-3 and human[0] == 0.0
    # the neighbours in the bag are the offline ones: logged, or where overridden simulated
    nb, reacted = off.neighbours, 0
    for k, f in enumerate(frames):
        s = by_frame[f]
        pos = {int(v): i for i, v in enumerate(s.id)}
        for vid, x, y, o in zip(nb.ids[k], nb.x_m[k], nb.y_m[k], nb.overridden[k]):
            assert abs(s.x[pos[int(vid)]] - x) <= 1e-6 and abs(s.y[pos[int(vid)]] - y) <= 1e-6
            reacted += int(o)
    print(f"{reacted} overridden neighbour states checked")
    assert reacted > 0
    # the bag holds the loop's exchange: one world start per re-plan (the carried-over world in
    # it) and one reference answering each
    reader = bagio.open_reader(tmp_path / "run")
    try:
        got = {}
        for conn, _t, raw in reader.messages(connections=[
                c for c in reader.connections if c.topic in (common.TOPIC_WORLD_START,
                                                             common.TOPIC_REFERENCE,
                                                             common.TOPIC_DIAGNOSTICS)]):
            got.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    finally:
        reader.close()
    starts = [cv.world_start_from_msg(m)[0] for m in got[common.TOPIC_WORLD_START]]
    assert [s.period for s in starts] == list(range(len(off.chosen))), out[-3000:]
    assert sum(len(s.overridden) for s in starts) > 0          # carried over live, too
    assert sorted(cv.stamp_ns(m.header.stamp) for m in got[common.TOPIC_REFERENCE]) == \
        sorted(cv.stamp_ns(m.header.stamp) for m in got[common.TOPIC_WORLD_START])
    # each reference says which candidate the reward driver chose: the offline run's choices
    refs = sorted(got[common.TOPIC_REFERENCE], key=lambda m: cv.stamp_ns(m.header.stamp))
    assert [int(m.chosen) for m in refs] == off.chosen.tolist() and min(off.chosen) >= 0
    # every period was planned with the driving weights (the planner's own status says so)
    used = [{k.key: k.value for k in st.values}.get("weights_driver_id")
            for m in got[common.TOPIC_DIAGNOSTICS] for st in m.status
            if st.name == f"drivirl_planner: status ego {ego}"]
    assert len(used) >= len(off.chosen) and set(used) == {DRIVE.driver_id}, used
    assert "chosen candidate" in out
    assert bagio.custom_data(tmp_path / "run")[training.CLOSED_LOOP_BAG_KEY] == str(ego)

    # the bag is marked as a closed-loop recording: train refuses it, one line, exit 2
    with pytest.raises(DataError, match=f"closed-loop recording \\(ego {ego}"):
        training.load_bag(tmp_path / "run")
    tr = subprocess.run([sys.executable, str(ROOT / "ros2_ws" / "start_training.py"), "--bag",
                         str(tmp_path / "run"), "--scheduler", "serial"],
                        capture_output=True, text=True, timeout=120)
    last = tr.stderr.strip().splitlines()[-1]
    assert tr.returncode == 2 and "closed-loop recording" in last, tr.stderr


def _replay(ego: int, i80_path, **extra) -> dict:
    params = {"source": str(i80_path), "rate": 0.0, "closed_loop_ego": ego,
              "closed_loop_max_duration_s": 3.0, "markers_hz": 0.0}
    params.update(extra)
    return params


def test_closed_loop_replay_without_planner_stops_loudly(i80_path, case):
    ego = case[2]
    res = subprocess.run(launch.node_command("replay", _replay(ego, i80_path, wait_timeout_s=3.0)),
                         capture_output=True, text=True, timeout=120)
    last = res.stderr.strip().splitlines()[-1]
    assert res.returncode == 3 and last.startswith("error: closed loop: no planner"), res.stderr


def test_mismatched_planner_stops_both_never_continues_on_the_log(tmp_path, i80_path, case):
    ego = case[2]
    save_weights(HAND, tmp_path / f"{ego}.yaml")
    planner = launch.start("planner", {"ego_ids": [ego], "closed_loop": True,
                                       "temperature": 2.0, "weights_dir": str(tmp_path)},
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        rep = subprocess.run(launch.node_command("replay", _replay(
            ego, i80_path, wait_timeout_s=60.0, closed_loop_reference_timeout_s=5.0)),
            capture_output=True, text=True, timeout=180)
        p_rc = planner.wait(timeout=60)
    finally:
        launch.stop([planner])
    p_out = planner.stdout.read().decode()
    assert p_rc == 2 and "closed-loop settings differ" in p_out, p_out[-3000:]
    assert f"ego {ego} drives with {tmp_path / f'{ego}.yaml'}: paper weights, NOT fitted " \
        "for driving" in p_out         # no driving/: the planner says what drives, one line
    last = rep.stderr.strip().splitlines()[-1]
    assert rep.returncode == 3 and "no /planner/reference for period 0" in last, rep.stderr
    assert "after 0 frames" in last


def test_world_start_round_trip_plans_on_the_same_scene_and_refuses_nan(case):
    """What the planner rebuilds from a WorldStart is the loop's own planning view, bit for bit,
    also with overridden neighbours carried over; a non-finite field is refused by name."""
    src, tracks, ego = case
    cfg = ClosedLoopConfig(max_duration_s=MAX_DURATION_S)
    sim = ClosedLoopSim(tracks, src.road, ego, cfg)
    tracks = sim.tracks       # the rows the stepper drives (body headings): what the node sends
    driver = RewardDriver("personalized", HAND)
    rng = np.random.default_rng(0)
    carried = 0
    while not sim.done:
        view, start = sim.view(), sim.period_start()
        rows = sim.window_rows()
        rows = rows[np.isin(tracks.vehicle_id[rows], view.scene.neighbour_ids)]
        raw = serialize_message(cv.world_start_to_msg(start, tracks, rows, planner_digest(cfg)))
        got, log = cv.world_start_from_msg(deserialize_message(raw, WorldStart))
        assert got == start
        remote = planning_view(log, np.arange(len(log)), got, src.road, cfg)
        assert (remote.desired_speed_mps, remote.headway_s) == \
            (view.desired_speed_mps, view.headway_s)          # the run's traits cross too
        for name in ("neighbour_ids", "neighbour_x", "neighbour_y", "neighbour_vx",
                     "neighbour_vy", "neighbour_present", "neighbour_lane", "neighbour_length",
                     "neighbour_width", "ego_x", "ego_vx", "ego_vy"):
            a, b = getattr(view.scene, name), getattr(remote.scene, name)
            assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), name
        for name in ("overridden", "x_m", "v_mps", "accel_mps2", "hold_centre_m"):
            assert np.array_equal(getattr(view.start, name), getattr(remote.start, name)), name
        carried += len(start.overridden)
        # what an honest driver is sent (the rows logged now): the same plan as on the window
        now = sim.window_rows(log_window=False)
        now = now[np.isin(tracks.vehicle_id[now], view.scene.neighbour_ids)]
        assert (tracks.frame[now] == start.frame).all() and len(now) < len(rows)
        got, log = cv.world_start_from_msg(deserialize_message(serialize_message(
            cv.world_start_to_msg(start, tracks, now, planner_digest(cfg))), WorldStart))
        honest = planning_view(log, np.arange(len(log)), got, src.road, cfg)
        for drv in (driver, IdmMobilDriver()):
            a, b = (drv.reference(v, np.random.default_rng(start.period)) for v in (view, honest))
            assert np.array_equal(a.x_m, b.x_m) and np.array_equal(a.y_m, b.y_m), drv.name
        ref = driver.reference(view, rng)
        sim.advance(Reference(ref.x_m, ref.y_m))
    print(f"{carried} carried-over neighbour states crossed CDR")
    assert carried > 0
    bad = cv.world_start_to_msg(start, tracks, rows, "x")
    bad.ego_speed = float("nan")
    with pytest.raises(cv.MessageError, match="'ego_speed'"):
        cv.world_start_from_msg(bad)


def test_only_the_oracle_is_sent_the_logged_window():
    """The replay's digest says whether it sends the neighbours' logged window: a planner whose
    driver reads it (the oracle) and a replay that does not send it refuse each other."""
    cfg = ClosedLoopConfig(max_duration_s=MAX_DURATION_S)
    assert [reads_neighbour_future(d) for d in ("", "general", "idm_mobil", "oracle")] == \
        [False, False, False, True]
    assert ClosedLoopStrategy(cfg, "oracle").digest == planner_digest(cfg, log_window=True)
    assert ClosedLoopStrategy(cfg).digest == planner_digest(cfg) != planner_digest(cfg, True)


@pytest.mark.parametrize("driver", ["idm_mobil", "constant_velocity"])
def test_online_closed_loop_with_a_baseline_driver(tmp_path, i80_path, case, driver):
    """Any closed-loop model of the driver registry drives live (``--driver``), equal to its
    offline run; its references carry no candidate (chosen -1)."""
    src, tracks, ego = case
    save_weights(HAND, tmp_path / f"{ego}.yaml")
    res = subprocess.run(
        [sys.executable, str(ROOT / "ros2_ws" / "start_online.py"), "--source", str(i80_path),
         "--ego", str(ego), "--closed-loop", "--driver", driver, "--max-duration",
         str(MAX_DURATION_S), "--rate", "0", "--weights-dir", str(tmp_path), "--bags-dir",
         str(tmp_path), "--bag", "run", "--reference-timeout", "90"],
        capture_output=True, text=True, timeout=400)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-4000:]
    off = simulate(tracks, src.road, ego, make_driver(driver),
                   ClosedLoopConfig(max_duration_s=MAX_DURATION_S))
    by_frame = {s.frame: s for s in bagio.read_snapshots(tmp_path / "run")}
    frames = off.frame0 + np.arange(off.steps + 1)
    xy = np.array([[by_frame[f].x[list(by_frame[f].id).index(ego)],
                    by_frame[f].y[list(by_frame[f].id).index(ego)]] for f in frames])
    assert np.hypot(xy[:, 0] - off.x_m, xy[:, 1] - off.y_m).max() <= 1e-6
    assert f"driver {driver}" in out and off.chosen.tolist() == [-1] * len(off.chosen)
