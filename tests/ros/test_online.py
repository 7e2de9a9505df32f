"""Online open-loop planning on real I-80 traffic: replay -> (forecaster) -> planner over DDS.

Real node processes; the test itself is a ROS node that listens to the planner, hot-swaps the
weights on /reward_weights and injects a stale /traffic snapshot. The online results are
checked against the core run offline on the same scenes with the same weights.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

import yaml  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from drivirl_msgs.msg import (  # noqa: E402
    CandidateSet,
    RewardWeights,
    TrafficForecast,
    TrafficSnapshot,
    Trajectory,
)
from rclpy.node import Node  # noqa: E402

from drivirl_nodes.core import metrics, scenes  # noqa: E402
from drivirl_nodes.core.environment import EnvironmentConfig, rollout  # noqa: E402
from drivirl_nodes.core.features import compute_features, final_displacement_error  # noqa: E402
from drivirl_nodes.core.reward import probabilities, rewards, save_weights  # noqa: E402
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates  # noqa: E402
from drivirl_nodes.io import bagio  # noqa: E402
from drivirl_nodes.io import conversions as cv  # noqa: E402
from drivirl_nodes.pipeline import (
    online,
    sources,
)
from drivirl_nodes.ros import launch  # noqa: E402
from drivirl_nodes.ros.nodes import common  # noqa: E402
from tests.ros.helpers import spinning, wait_for  # noqa: E402

PERIOD = 10          # frames (1 s)
STEPS = 50
ABSENT_EGO = 424242
# The planner must keep up with every cycle: in forecast mode a cycle whose forecast has not
# come within 2 periods + 50 frames of sim time is dropped, in log-replay mode one whose frames
# left the snapshot buffer (190 frames). At 10x that is 0.7 s / 1.9 s of wall time, and on a
# loaded 2-core machine (load 11-15: a parallel test run beside other work) forecaster and
# planner fell behind and cycles were dropped; at 2x it is 3.5 s / 9.5 s.
RATE = 2.0
X_MAX = 200.0        # end of the road section [m] for the planner


@pytest.fixture(scope="module")
def src(i80_path):
    return sources.load_source(i80_path)


def _frames_of(tracks, vid):
    return tracks.frame[tracks.rows_of(vid)]


def _pick_egos(tracks, x_max):
    """(A, B): A a long track that stays inside the section x <= x_max; B present from the
    start that leaves the section half way (every track of the 60 s file runs to its end, so
    the section is cut at x_max)."""
    best_a, best_b = None, None
    for vid in tracks.vehicle_ids():
        r = tracks.rows_of(int(vid))
        x, f = tracks.x[r], tracks.frame[r]
        if x.max() <= x_max and (best_a is None or len(r) > best_a[1]):
            best_a = (int(vid), len(r))
        out = np.flatnonzero(x > x_max)
        if f[0] <= 60 and out.size and 150 <= f[out[0]] <= 560 and best_b is None:
            best_b = (int(vid), int(f[out[0]]))
    assert best_a and best_b and best_a[1] > 300, (best_a, best_b)
    return best_a[0], best_b[0], best_b[1]


def _write_weights(tmp_path, src, ego):
    w = online.fit_quick_weights(src.tracks, src.road, ego, max_scenes=8, epochs=100)
    save_weights(w, tmp_path / f"{ego}.yaml")
    save_weights(replace(w, driver_id="general"), tmp_path / "general.yaml")
    return w


class Listener(Node):
    """The test's own node: records the planner's outputs, publishes weights and traffic."""

    def __init__(self):
        super().__init__("drivirl_test_online")
        self.cands, self.plans, self.diags, self.forecasts = [], [], [], []
        self.lock = threading.Lock()
        q = common.stream_qos(1000)
        self.create_subscription(CandidateSet, common.TOPIC_CANDIDATES, self._on(self.cands, self._cands), q)
        self.create_subscription(Trajectory, common.TOPIC_PLAN, self._on(self.plans, lambda m: m), q)
        self.create_subscription(DiagnosticArray, common.TOPIC_DIAGNOSTICS, self._on(self.diags, self._diag), q)
        self.create_subscription(TrafficForecast, common.TOPIC_FORECAST, self._on(self.forecasts, cv.forecast_from_msg), q)
        self.pub_w = self.create_publisher(RewardWeights, common.TOPIC_WEIGHTS, common.latched_qos())
        self.pub_t = self.create_publisher(TrafficSnapshot, common.TOPIC_TRAFFIC, common.stream_qos(10))
        # the last output of a cycle (the planner's status diagnostics come every second of wall
        # time whatever it does: not an output, or the quiet wait after the replay never ends)
        self.last_rx = time.monotonic()

    @staticmethod
    def _cands(msg):
        return {**cv.candidates_from_msg(msg), "weights": cv.from_array(msg.weights),
                "feature_scales": cv.from_array(msg.feature_scales)}

    @staticmethod
    def _diag(msg):
        return [(s.name, {kv.key: kv.value for kv in s.values}) for s in msg.status]

    def _on(self, store, conv):
        def cb(msg):
            item = conv(msg)
            with self.lock:
                store.append(item)
                if store is not self.diags or any(": status ego " not in name for name, _ in item):
                    self.last_rx = time.monotonic()
        return cb

    def hl_entries(self, ego):
        with self.lock:
            return [kv for d in self.diags for name, kv in d
                    if name == f"drivirl_planner: human likeness ego {ego}"]


@pytest.fixture
def listener():
    with spinning(Listener) as node:
        yield node


def _run(tmp_path, listener, src_path, nodes, during=None, timeout_s=150.0, duration_s=0.0):
    """Start the node processes, then the replay (its first ``duration_s``, 0: all); call
    during(t) while it runs; stop all."""
    procs, logs = {}, {}
    try:
        for name, params in nodes.items():
            logs[name] = tmp_path / f"{name}.log"
            procs[name] = launch.start(name, params, stdout=open(logs[name], "w"), stderr=subprocess.STDOUT)
        assert wait_for(lambda: listener.count_publishers(common.TOPIC_CANDIDATES) >= 1
                        and listener.count_subscribers(common.TOPIC_TRAFFIC) >= len(nodes)
                        and (("forecaster" not in nodes) or listener.count_subscribers(common.TOPIC_FORECAST) >= 2),
                        40.0), "nodes did not come up: " + "".join(p.read_text() for p in logs.values())
        time.sleep(0.5)
        rep = launch.start("replay", {"source": src_path, "rate": RATE, "wait_for_subscribers": len(nodes),
                                      "markers_hz": 1.0, "duration_s": duration_s},
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        t_end = time.monotonic() + timeout_s
        while rep.poll() is None and time.monotonic() < t_end:
            if during:
                during()
            time.sleep(0.05)
        assert rep.poll() == 0, rep.stderr.read().decode()[-2000:]
        assert wait_for(lambda: time.monotonic() - listener.last_rx > 2.0, 20.0), \
            "the nodes kept publishing cycle outputs 20 s after the replay ended"
        alive = {n: p.poll() is None for n, p in procs.items()}
    finally:
        launch.stop(list(procs.values()))
    return {n: logs[n].read_text() for n in logs}, alive


def _offline(src, ego, frame0, weights, scene=None):
    """The core, offline: candidates, rollout, features, probabilities, HL of one scene."""
    sc = scene or scenes.scene_at(src.tracks, ego, frame0, STEPS, 50.0)
    env = EnvironmentConfig()
    c = sample_candidates(sc, src.road, SamplingConfig())
    ro = rollout(sc, c, src.road, env)
    f = compute_features(ro, sc, src.road, env, weights.feature_names)
    p = probabilities(rewards(f, weights), 1.0)
    return p, ro


def test_online_log_replay_equals_offline(tmp_path, listener, src, i80_path):
    tracks = src.tracks
    ego_a, ego_b, b_leaves = _pick_egos(tracks, X_MAX)
    w_old = _write_weights(tmp_path, src, ego_a)
    w_new = replace(w_old, weights=w_old.weights * np.where(np.arange(len(w_old.weights)) == 0, -3.0, 0.5),
                    summary={"note": "hot swap"})
    w_new.weights[w_old.feature_names.index("collision")] = -10.0
    state = {"swapped_after": None, "stale_after": None}
    stale = cv.snapshot_to_msg(cv.snapshots_from_tracks(tracks)[5])

    def during():
        n = sum(c["ego_id"] == ego_a for c in list(listener.cands))
        if state["swapped_after"] is None and n >= 10:
            state["swapped_after"] = n
            listener.pub_w.publish(cv.weights_to_msg(w_new))
        if state["stale_after"] is None and n >= 20:
            state["stale_after"] = n
            listener.pub_t.publish(stale)

    logs, alive = _run(tmp_path, listener, str(i80_path), {"planner": {
        "ego_ids": [ego_a, ego_b, ABSENT_EGO], "environment_mode": "log_replay",
        "weights_dir": str(tmp_path), "period_s": 1.0, "section_x_max_m": X_MAX}}, during)
    log = logs["planner"]
    assert alive["planner"], log[-3000:]

    # one CandidateSet per planning period: exactly the cycles with a complete 5 s window
    def expected(vid, until=10**9):
        f = set(_frames_of(tracks, vid).tolist())
        return [k for k in sorted(f) if k % PERIOD == 0 and k < until
                and all(k + j in f for j in range(STEPS + 1))]
    by_ego = {}
    for cs in listener.cands:
        frame0 = int(round((cs["t0_s"] - tracks.t0_s) / tracks.dt_s))
        by_ego.setdefault(cs["ego_id"], []).append((frame0, cs))
    got_a = [f for f, _ in by_ego[ego_a]]
    assert got_a == expected(ego_a)
    assert [f for f, _ in by_ego.get(ego_b, [])] == expected(ego_b, b_leaves)  # stops on leaving
    assert f"ego {ego_b} left the road section" in log
    assert ABSENT_EGO not in by_ego and f"ego {ABSENT_EGO} is not in /traffic" in log
    assert "ignored stale/out-of-order snapshot frame 5" in log
    assert state["stale_after"] is not None and len(got_a) > state["stale_after"] + 5  # kept running

    # probabilities sum to 1; the plan starts at the ego's current state
    plans = {(int(m.vehicle_id), cv.stamp_ns(m.header.stamp)): m for m in listener.plans}
    for ego, items in by_ego.items():
        for frame0, cs in items:
            assert abs(cs["probabilities"].sum() - 1.0) < 1e-9
            row = tracks.rows_of(ego)[np.searchsorted(_frames_of(tracks, ego), frame0)]
            m = plans[(ego, cv.stamp_ns(cv.stamp_from_seconds(cs["t0_s"])))]
            assert abs(m.x[0] - tracks.x[row]) < 1e-6 and abs(m.y[0] - tracks.y[row]) < 1e-6
            assert abs(m.vx[0] - tracks.vx[row]) < 1e-6
            assert np.allclose(cs["x"][:, 0], tracks.x[row]) and cs["chosen"] == int(np.argmax(cs["probabilities"]))

    # hot swap: the old weights, then from some cycle on the new ones, with other probabilities
    uses_new = [bool(np.allclose(cs["weights"], w_new.weights)) for _, cs in by_ego[ego_a]]
    assert all(np.allclose(cs["weights"], w_old.weights) for _, cs in by_ego[ego_a] if not
               np.allclose(cs["weights"], w_new.weights))
    assert not uses_new[0] and uses_new[-1]
    k = uses_new.index(True)
    assert all(uses_new[k:]) and not any(uses_new[:k])
    assert k <= state["swapped_after"] + 3          # the cycles after the swap
    f_k, cs_k = by_ego[ego_a][k]
    p_old = probabilities(rewards(cs_k["features"], w_old), 1.0)
    assert np.max(np.abs(p_old - cs_k["probabilities"])) > 1e-3

    # human likeness online == offline core on the same scenes with the same weights (1e-6 m)
    hl = {int(e["frame0"]): e for e in listener.hl_entries(ego_a)}
    assert sorted(hl) == got_a
    for idx, (frame0, cs) in enumerate(by_ego[ego_a]):
        w = w_new if uses_new[idx] else w_old
        p, ro = _offline(src, ego_a, frame0, w)
        sc = scenes.scene_at(tracks, ego_a, frame0, STEPS, 50.0)
        hl_off = metrics.human_likeness(final_displacement_error(ro, sc), p, k=3)
        assert np.max(np.abs(p - cs["probabilities"])) < 1e-9
        assert abs(float(hl[frame0]["human_likeness_m"]) - hl_off) <= 1e-6, frame0
    print(f"log-replay: {len(got_a)} cycles ego {ego_a}, {len(by_ego.get(ego_b, []))} ego {ego_b}; "
          f"mean HL {np.mean([float(e['human_likeness_m']) for e in hl.values()]):.3f} m")


# forecast mode replays the first half minute (30 cycles of ego 1, 25 with their human
# likeness): every cycle is checked as in log-replay mode, whose test needs the whole minute
FORECAST_WINDOW_S = 30.0


def test_online_forecast_mode(tmp_path, listener, src, i80_path):
    tracks = sources.select(src.tracks, duration_s=FORECAST_WINDOW_S)   # what the replay plays
    ego = 1
    w = _write_weights(tmp_path, src, ego)
    snaps = cv.snapshots_from_tracks(tracks)
    stale = cv.snapshot_to_msg(snaps[3])
    sent = {}

    def during():
        if "stale" not in sent and len(listener.cands) >= 15:
            sent["stale"] = len(listener.cands)
            listener.pub_t.publish(stale)

    logs, alive = _run(tmp_path, listener, str(i80_path), {
        "planner": {"ego_ids": [ego], "environment_mode": "forecast", "weights_dir": str(tmp_path)},
        "forecaster": {"ego_ids": [ego], "model": "idm_mobil"}}, during,
        duration_s=FORECAST_WINDOW_S)
    assert all(alive.values()), logs
    for name in ("planner", "forecaster"):
        assert "stale/out-of-order /traffic snapshot frame 3" in logs[name] or \
            "stale/out-of-order snapshot frame 3" in logs[name], name
    frames = _frames_of(tracks, ego)
    expect = [int(f) for f in frames if f % PERIOD == 0]
    f0s = [int(round((c["t0_s"] - tracks.t0_s) / tracks.dt_s)) for c in listener.cands]
    assert f0s == expect
    fcs = {int(round((f.t0_s - tracks.t0_s) / tracks.dt_s)): f for f in listener.forecasts}
    assert sorted(fcs) == expect
    assert all(f.model == "idm_mobil" and f.steps == STEPS + 1 for f in fcs.values())
    hl = {int(e["frame0"]): float(e["human_likeness_m"]) for e in listener.hl_entries(ego)}
    assert sorted(hl) == [f for f in expect if f + STEPS <= frames[-1]]
    for f0, cs in zip(f0s, listener.cands):
        assert abs(cs["probabilities"].sum() - 1.0) < 1e-9
        snap = snaps[f0]
        i = int(np.flatnonzero(snap.id == ego)[0])
        assert np.allclose(cs["x"][:, 0], snap.x[i], atol=1e-9) and np.allclose(cs["y"][:, 0], snap.y[i], atol=1e-9)
    for f0 in expect[::5]:    # the forecast is the core's; the plan and its HL are the core's on it
        sc = online.forecast_neighbours(snaps[f0], ego, src.road, "idm_mobil", 50.0, STEPS)
        fc = fcs[f0]
        assert np.array_equal(fc.id, sc.neighbour_ids)
        assert np.max(np.abs(fc.x - sc.neighbour_x), initial=0) < 1e-9
        psc = online.forecast_scene(snaps[f0], ego, fc, src.road)
        p, ro = _offline(src, ego, f0, w, scene=psc)
        assert np.max(np.abs(p - listener.cands[f0s.index(f0)]["probabilities"])) < 1e-9
        if f0 in hl:
            logged = scenes.scene_at(tracks, ego, f0, STEPS, 50.0)
            hl_off = metrics.human_likeness(final_displacement_error(ro, logged), p, k=3)
            assert abs(hl[f0] - hl_off) <= 1e-6
    print(f"forecast mode: {len(f0s)} cycles, mean HL {np.mean(list(hl.values())):.3f} m")


def _planner_error(tmp_path, weights_dir, ego=1) -> subprocess.CompletedProcess:
    cmd = launch.node_command("planner", {"ego_ids": [ego], "weights_dir": str(weights_dir)})
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def test_bad_weights_files_clear_errors(tmp_path, src):
    w = online.fit_quick_weights(src.tracks, src.road, 1, max_scenes=4, epochs=20)
    good = tmp_path / "good"
    save_weights(w, good / "1.yaml")
    doc = yaml.safe_load((good / "1.yaml").read_text())
    cases = {}
    bad = dict(doc, weights=doc["weights"][:-1])                      # malformed: one value short
    cases["short"] = (bad, "'weights'")
    bad = dict(doc, feature_names=doc["feature_names"][:-1], weights=doc["weights"][:-1],
               feature_scales=doc["feature_scales"][:-1])              # mismatched feature set
    cases["mismatch"] = (bad, "'feature_names'")
    bad = dict(doc, feature_scales=[0.0] + doc["feature_scales"][1:])
    cases["scale"] = (bad, "'feature_scales[0]'")
    for name, (content, field) in cases.items():
        d = tmp_path / name
        d.mkdir()
        (d / "1.yaml").write_text(yaml.safe_dump(content))
        res = _planner_error(tmp_path, d)
        assert res.returncode == 2, (name, res.stderr[-1500:])
        line = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        assert line and str(d / "1.yaml") in line[0] and field in line[0], (name, res.stderr[-1500:])
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "1.yaml").write_text("weights: [1, 2\n")
    res = _planner_error(tmp_path, tmp_path / "broken")
    assert res.returncode == 2 and "invalid YAML" in res.stderr and "broken/1.yaml" in res.stderr
    res = _planner_error(tmp_path, tmp_path / "empty_dir_missing")
    assert res.returncode == 2 and "no weights for ego 1" in res.stderr and "drivirl.py train" in res.stderr


# ---- supervision of the `online` command: dead nodes, SIGTERM, double Ctrl-C ------------------
BOOTSTRAP = launch.ROOT / "ros2_ws" / "drivirl.py"
NODE_MODULE = "drivirl_nodes.ros.nodes."


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        tree.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    return tree


def _nodes_under(pid: int) -> dict[str, int]:
    """{node name: pid} of the node processes below ``pid``."""
    tree, out, todo = _children(), {}, [pid]
    while todo:
        for c in tree.get(todo.pop(), []):
            todo.append(c)
            try:
                cmd = Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            for part in cmd:   # `-m drivirl_nodes.ros.nodes.<node>` or the installed entry point
                if part.startswith(NODE_MODULE.encode()):
                    out[part.decode()[len(NODE_MODULE):]] = c
                elif b"/lib/drivirl_nodes/" in part:
                    out[part.decode().rsplit("/", 1)[1]] = c
    return out


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.fixture(scope="module")
def online_weights(tmp_path_factory, src):
    d = tmp_path_factory.mktemp("online_weights")
    save_weights(online.fit_quick_weights(src.tracks, src.road, 1, max_scenes=4, epochs=20),
                 d / "1.yaml")
    return d


def _online(tmp_path, i80_path, weights_dir) -> tuple[subprocess.Popen, Path]:
    """`drivirl.py online` as a user starts it (default domain selection)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("ROS_DOMAIN_ID", "DRIVIRL_DOMAIN_CLAIM")}
    log = tmp_path / "online.log"
    proc = subprocess.Popen([sys.executable, str(BOOTSTRAP), "online", "--data", str(i80_path),
                             "--ego", "1", "--rate", "2", "--duration", "40", "--weights-dir",
                             str(weights_dir), "--bags-dir", str(tmp_path), "--bag", "run"],
                            env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT)
    # streaming, and planning: the planner logs a cycle's human likeness once the cycle's
    # 5 s (frame 0: 51 frames streamed, 2.5 s at rate 2; the replay's first progress line,
    # waited for before, comes 5 s after the start)
    ok = wait_for(lambda: re.search(r"\(frame \d+\): human likeness", log.read_text())
                  or proc.poll() is not None, 120)
    assert ok and proc.poll() is None, log.read_text()[-3000:]
    return proc, log


def _ended(proc, log, nodes: dict[str, int], timeout_s: float = 60.0) -> str:
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("online did not stop: " + log.read_text()[-3000:])
    text = log.read_text()
    assert wait_for(lambda: not any(_running(p) for p in nodes.values()), 10.0), \
        ({n: _running(p) for n, p in nodes.items()}, text[-3000:])
    assert "Traceback" not in text, text[-5000:]
    return text


def _bag_ok(bag: Path) -> None:
    snaps = bagio.read_snapshots(bag)
    assert len(snaps) > 10 and all(s.location == "i-80" for s in snaps)


def test_online_reports_a_dead_node_and_stops(tmp_path, i80_path, online_weights):
    proc, log = _online(tmp_path, i80_path, online_weights)
    nodes = _nodes_under(proc.pid)
    assert set(nodes) == {"recorder", "planner", "forecaster", "replay"}, nodes
    os.kill(nodes["planner"], signal.SIGKILL)
    text = _ended(proc, log, nodes)
    assert proc.returncode != 0
    assert "node planner ended (killed by SIGKILL) while the run was going on" in text, text[-3000:]
    _bag_ok(tmp_path / "run")


@pytest.mark.parametrize("target", ["bootstrap pid", "script process group"])
def test_sigterm_stops_every_node_and_closes_the_bag(tmp_path, i80_path, online_weights, target):
    proc, log = _online(tmp_path, i80_path, online_weights)
    nodes = _nodes_under(proc.pid)
    assert len(nodes) == 4, nodes
    if target == "bootstrap pid":
        os.kill(proc.pid, signal.SIGTERM)
    else:   # the startup script is the bootstrap's only child, in a group of its own
        script = _children()[proc.pid][0]
        os.killpg(os.getpgid(script), signal.SIGTERM)
    text = _ended(proc, log, nodes)
    assert proc.returncode == 128 + signal.SIGTERM, text[-3000:]
    assert "SIGTERM: stopping every node" in text and "bag closed" in text
    _bag_ok(tmp_path / "run")


def test_double_ctrl_c_ends_cleanly(tmp_path, i80_path, online_weights):
    proc, log = _online(tmp_path, i80_path, online_weights)
    nodes = _nodes_under(proc.pid)
    os.kill(proc.pid, signal.SIGINT)      # a terminal Ctrl-C reaches only the bootstrap
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGINT)
    text = _ended(proc, log, nodes)
    assert proc.returncode == 128 + signal.SIGINT, text[-3000:]
    assert "SIGINT again: already stopping" in text and "bag closed" in text
    _bag_ok(tmp_path / "run")
