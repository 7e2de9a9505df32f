"""Malformed and absurd input to the real forecaster and planner processes over DDS: every bad
message is refused with a warning naming topic and field, the nodes live on, later good frames
are still planned, and nothing non-finite is ever published."""
from __future__ import annotations

import subprocess
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_msgs.msg import (  # noqa: E402
    CandidateSet,
    RewardWeights,
    RoadDescription,
    TrafficForecast,
    TrafficSnapshot,
    Trajectory,
)
from rclpy.node import Node  # noqa: E402

from drivirl_nodes.core.reward import save_weights  # noqa: E402
from drivirl_nodes.io import conversions as cv  # noqa: E402
from drivirl_nodes.pipeline import online, sources  # noqa: E402
from drivirl_nodes.ros import launch  # noqa: E402
from drivirl_nodes.ros.nodes import common  # noqa: E402
from tests.ros.helpers import spinning, wait_for  # noqa: E402

EGO = 1
PERIOD = 10          # frames (1 s)
N_FRAMES = 140


@pytest.fixture(scope="module")
def src(i80_path):
    return sources.load_source(i80_path)


# ---- the one validation of received messages, in process -----------------------------------
def _snapshot_msg(src, frame: int) -> TrafficSnapshot:
    return cv.snapshot_to_msg(cv.snapshots_from_tracks(src.tracks)[frame])


@pytest.mark.parametrize("field,mutate,words", [
    ("x", lambda m: setattr(m, "x", m.x[:-1]), "elements, id has"),
    ("lane", lambda m: setattr(m, "lane", m.lane[:-2]), "elements, id has"),
    ("vx", lambda m: m.vx.__setitem__(0, float("nan")), "non-finite"),
    ("y", lambda m: m.y.__setitem__(1, float("-inf")), "non-finite"),
    ("ax", lambda m: m.ax.__setitem__(0, 1e300), "beyond"),
    ("length", lambda m: m.length.__setitem__(0, -4.0), "below 0"),
    ("id", lambda m: m.id.__setitem__(1, m.id[0]), "duplicate id"),
    ("frame", lambda m: setattr(m, "frame", -3), "negative frame"),
])
def test_snapshot_validation_names_the_field(src, field, mutate, words):
    msg = _snapshot_msg(src, 20)
    mutate(msg)
    with pytest.raises(cv.MessageError) as info:
        cv.snapshot_from_msg(msg)
    assert info.value.field == field and words in str(info.value), str(info.value)
    assert "\n" not in str(info.value)


def test_forecast_and_weights_validation(src):
    fc = cv.forecast_to_msg(1.0, EGO, "idm_mobil", 0.1, [2, 3], [4.0, 4.0], [2.0, 2.0],
                            np.zeros((2, 51)), np.zeros((2, 51)), np.ones((2, 51)))
    assert cv.forecast_from_msg(fc).x.shape == (2, 51)
    fc.vx[7] = float("nan")
    with pytest.raises(cv.MessageError, match="'vx'"):
        cv.forecast_from_msg(fc)
    w = online.fit_quick_weights(src.tracks, src.road, EGO, max_scenes=3, epochs=5)
    msg = cv.weights_to_msg(w)
    msg.feature_scales = msg.feature_scales[:-1]
    with pytest.raises(cv.MessageError, match="'feature_scales'"):
        cv.weights_from_msg(msg)


# ---- real nodes ------------------------------------------------------------------------------
class Probe(Node):
    """Publishes /road, /traffic and /reward_weights; records everything the nodes publish."""

    def __init__(self):
        super().__init__("drivirl_test_malformed")
        self.lock = threading.Lock()
        self.cands, self.plans, self.forecasts = [], [], []
        q = common.stream_qos(1000)
        self.create_subscription(CandidateSet, common.TOPIC_CANDIDATES, self._keep(self.cands), q)
        self.create_subscription(Trajectory, common.TOPIC_PLAN, self._keep(self.plans), q)
        self.create_subscription(TrafficForecast, common.TOPIC_FORECAST,
                                 self._keep(self.forecasts), q)
        self.pub_road = self.create_publisher(RoadDescription, common.TOPIC_ROAD,
                                              common.latched_qos())
        self.pub_t = self.create_publisher(TrafficSnapshot, common.TOPIC_TRAFFIC, q)
        self.pub_w = self.create_publisher(RewardWeights, common.TOPIC_WEIGHTS,
                                           common.latched_qos(depth=100))

    def _keep(self, store):
        def cb(msg):
            with self.lock:
                store.append(msg)
        return cb


@pytest.fixture
def probe():
    with spinning(Probe) as node:
        yield node


def _finite(values) -> bool:
    return bool(np.all(np.isfinite(cv.from_array(values))))


def _bad_weights(w):
    """(message, field the warning must name): 7 of 8 features, +-1e308 weights, 1e-300 scales."""
    k = len(w.feature_names)
    seven = replace(w, feature_names=w.feature_names[:-1], weights=w.weights[:-1],
                    feature_scales=w.feature_scales[:-1])
    huge = replace(w, weights=np.where(np.arange(k) % 2 == 0, 1e308, -1e308))
    tiny = replace(w, feature_scales=np.full(k, 1e-300))
    return [(cv.weights_to_msg(seven), "'feature_names'"), (cv.weights_to_msg(huge),
            "'weights[0]'"), (cv.weights_to_msg(tiny), "'feature_scales[0]'")]


def _stream(probe, src, w) -> dict[int, str]:
    """Publish the I-80 frames 0..N_FRAMES-1 at 2x real time with bad messages in between;
    returns what was done at which frame."""
    snaps = cv.snapshots_from_tracks(src.tracks)
    done = {}
    for f in range(N_FRAMES):
        msg = cv.snapshot_to_msg(snaps[f])
        if f == 20:                                  # array lengths differ (crashed the forecaster)
            msg.x = msg.x[:-1]
            done[f] = "short x"
        elif f == 30:                                # NaN velocity of the ego
            i = int(np.flatnonzero(snaps[f].id == EGO)[0])
            msg.vx[i] = float("nan")
            done[f] = "nan ego vx"
        probe.pub_t.publish(msg)
        if f == 45:                                  # one snapshot far ahead: frame + 100000
            far = cv.snapshot_to_msg(replace(snaps[f], frame=f + 100_000,
                                             t_s=snaps[f].t_s + 10_000.0))
            probe.pub_t.publish(far)
            done[f] = "far ahead"
        if f == 70:
            for m, _ in _bad_weights(w):
                probe.pub_w.publish(m)
            done[f] = "bad weights"
        time.sleep(0.05)
    return done


def test_nodes_refuse_bad_input_and_keep_planning(tmp_path, probe, src):
    w = online.fit_quick_weights(src.tracks, src.road, EGO, max_scenes=4, epochs=20)
    save_weights(w, tmp_path / f"{EGO}.yaml")
    logs, procs = {}, {}
    try:
        for name, params in {"planner": {"ego_ids": [EGO], "environment_mode": "forecast",
                                         "weights_dir": str(tmp_path), "markers_hz": 0.0},
                             "forecaster": {"ego_ids": [EGO]}}.items():
            logs[name] = tmp_path / f"{name}.log"
            procs[name] = launch.start(name, params, stdout=open(logs[name], "w"),
                                       stderr=subprocess.STDOUT)
        probe.pub_road.publish(cv.road_to_msg(src.road))
        assert wait_for(lambda: probe.count_subscribers(common.TOPIC_TRAFFIC) >= 2
                        and probe.count_subscribers(common.TOPIC_FORECAST) >= 2
                        and probe.count_publishers(common.TOPIC_CANDIDATES) >= 1, 40.0), \
            "nodes did not come up: " + "".join(p.read_text() for p in logs.values())
        time.sleep(1.0)
        _stream(probe, src, w)
        n_expected = len([f for f in range(0, N_FRAMES, PERIOD) if f not in (20, 30)])
        wait_for(lambda: len(probe.cands) >= n_expected, 90.0)
        time.sleep(1.0)
        alive = {n: p.poll() is None for n, p in procs.items()}
    finally:
        launch.stop(list(procs.values()))
    text = {n: p.read_text() for n, p in logs.items()}
    assert all(alive.values()), (alive, text)
    assert "Traceback" not in text["planner"] + text["forecaster"], text
    for name in ("planner", "forecaster"):
        log = text[name]
        assert "ignored malformed /traffic message" in log and "'x'" in log, (name, log[-3000:])
        assert "field 'vx': non-finite" in log, (name, log[-3000:])
        assert "far-ahead" in log and "frame 100045" in log, (name, log[-3000:])
    for _, field in _bad_weights(w):
        assert "ignored weights message" in text["planner"] and field in text["planner"], field

    t0 = src.tracks.t0_s
    f0s = [int(round((cv.seconds_from_stamp(m.header.stamp) - t0) / 0.1)) for m in probe.cands]
    assert f0s == [f for f in range(0, N_FRAMES, PERIOD) if f not in (20, 30)]   # resumed
    for m in probe.cands:         # every published value is finite; the old weights stay
        for k in ("probabilities", "rewards", "features", "x", "y", "target_vx", "target_y",
                  "weights", "feature_scales"):
            assert _finite(getattr(m, k)), k
        assert np.allclose(cv.from_array(m.weights), w.weights)
        assert abs(cv.from_array(m.probabilities).sum() - 1.0) < 1e-9
    assert len(probe.plans) == len(probe.cands)
    for m in probe.plans:
        assert all(_finite(getattr(m, k)) for k in ("x", "y", "vx", "vy", "ax", "ay"))
    for m in probe.forecasts:
        assert all(_finite(getattr(m, k)) for k in ("x", "y", "vx", "length", "width"))


def test_planner_refuses_out_of_range_weight_files(tmp_path, src):
    w = online.fit_quick_weights(src.tracks, src.road, EGO, max_scenes=3, epochs=5)
    cases = {"huge": (replace(w, weights=np.full(len(w.weights), -1e308)), "'weights[0]'"),
             "tiny": (replace(w, feature_scales=np.full(len(w.weights), 1e-300)),
                      "'feature_scales[0]'")}
    for name, (bad, field) in cases.items():
        save_weights(bad, tmp_path / name / f"{EGO}.yaml")
        res = subprocess.run(launch.node_command("planner", {
            "ego_ids": [EGO], "weights_dir": str(tmp_path / name)}), capture_output=True,
            text=True, timeout=60)
        lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        assert res.returncode == 2 and len(lines) == 1, res.stderr[-2000:]
        assert field in lines[0] and "usable range" in lines[0] and "Traceback" not in res.stderr
