"""Learning the driver while they drive, live: ``drivirl.py online --ego N --adapt`` (replay with
causal states, the trainer in online mode, the planner, the recorder over real DDS) publishes a
weights version per completed window of the ego; every version in the bag equals the offline
computation over the same recording (``online_adapt.offline_versions``) to 1e-9, and every plan
used one whole published version, the versions in plan order never going back.

Real node processes started by the real start script, real MCAP bag, real I-80 rows; the run is
bounded by a timeout."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

from drivirl_nodes.core.features import FEATURE_NAMES  # noqa: E402
from drivirl_nodes.core.population import DriverTypes  # noqa: E402
from drivirl_nodes.core.reward import RewardWeights  # noqa: E402
from drivirl_nodes.core.scenes import scene_starts  # noqa: E402
from drivirl_nodes.io import bagio  # noqa: E402
from drivirl_nodes.io import conversions as cv  # noqa: E402
from drivirl_nodes.pipeline import online_adapt, training  # noqa: E402
from drivirl_nodes.pipeline import protocol as P  # noqa: E402
from drivirl_nodes.pipeline import protocol_buffers as PB  # noqa: E402
from drivirl_nodes.pipeline.population_eval import online_driver, population_of  # noqa: E402
from drivirl_nodes.pipeline.sources import load_source, select  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCALES = np.array([300.0, 50.0, 10.0, 200.0, 20.0, 20.0, 1.0, 20.0])
# two hand-set types (not fitted on anything): a calm one and a brisk one
TYPES = np.array([[0.2, -1.0, -2.0, -0.5, -3.0, -1.0, -10.0, -1.0],
                  [2.0, -0.2, -1.0, -2.0, -0.5, -0.2, -10.0, -0.3]])
GENERAL = np.array([1.0, -0.6, -1.5, -1.0, -1.5, -0.6, -10.0, -0.6])    # hand-set as well


DURATION_S = 30.0       # the replayed part of the I-80 minute


def _ego(i80_path) -> int:
    """The first vehicle with >= 3 clean windows in the replayed part whose last window ends
    >= 4 s before the replay does (its last version is published before the run stops)."""
    t = select(load_source(i80_path).tracks, duration_s=DURATION_S)
    end = int(t.frame.max())
    for vid in t.vehicle_ids():
        f0 = scene_starts(t, int(vid), "clean")
        if f0.shape[0] >= 3 and f0[-1] + 50 <= end - 40:
            return int(vid)
    pytest.fail("no I-80 ego with 3 windows ending 4 s before the replay")


def _bag_weights(bag: Path):
    reader = bagio.open_reader(bagio.readable_bag(bag))
    try:
        def topic(name):
            conns = [c for c in reader.connections if c.topic == name]
            return [reader.deserialize(raw, c.msgtype) for c, _t, raw in
                    reader.messages(connections=conns)]
        msgs, diags, curve = topic("/reward_weights"), topic("/diagnostics"), \
            topic("/online_curve")
    finally:
        reader.close()
    return [cv.weights_from_msg(m) for m in msgs], diags, curve


def test_online_adapt_versions_equal_offline_and_plans_swap_whole_versions(tmp_path, i80_path):
    ego = _ego(i80_path)
    model = DriverTypes(TYPES, np.log([0.5, 0.5]), FEATURE_NAMES, SCALES)
    pop = online_adapt.save_population(model, 0.7, tmp_path / "population.yaml",
                                       general=GENERAL)
    res = subprocess.run(
        [sys.executable, str(ROOT / "ros2_ws" / "start_online.py"), "--source", str(i80_path),
         "--ego", str(ego), "--adapt", "--population", str(pop), "--mode", "log-replay",
         "--rate", "4", "--duration", str(DURATION_S), "--bags-dir", str(tmp_path),
         "--bag", "run"],
        capture_output=True, text=True, timeout=600)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-4000:]
    assert "Traceback" not in out and "gap(s)" not in out, out[-4000:]
    live, diags, curve = _bag_weights(tmp_path / "run")
    mine = [w for w in live if w.driver_id == str(ego)]
    bd = training.load_bag(tmp_path / "run")
    off = online_adapt.offline_versions(bd.tracks, bd.road, ego, model, 0.7,
                                        training.make_config("clean"))
    print(f"ego {ego}: {len(mine)} versions in the bag, {len(off)} offline "
          f"({len(off) - 1} windows, {off[-1].valid} valid)")
    assert len(off) >= 4 and [int(w.summary["version"]) for w in mine] == list(range(len(off)))
    dev = max(float(np.max(np.abs(w.weights - o.weights.weights))) for w, o in zip(mine, off))
    print(f"max |live - offline| over {len(mine)} versions: {dev:.3e}")
    assert dev <= 1e-9
    assert [int(w.summary["windows"]) for w in mine] == [o.windows for o in off]
    assert len({tuple(np.round(o.weights.weights, 12)) for o in off}) >= 2   # it moved
    # and they are the online protocol's trace (protocol --online): weights before window k
    cfg = training.make_config("clean")
    full = PB.build_buffer(P.driver_scenes(bd.tracks, bd.road, ego, cfg), bd.road, cfg)
    pop_space = population_of(RewardWeights("general", FEATURE_NAMES, TYPES[0], SCALES),
                              cfg.irl.fixed_weights, cfg.irl.l2)
    general = DriverTypes(GENERAL[None], np.zeros(1), FEATURE_NAMES, SCALES)
    trace = online_driver(f"i-80:{ego}", full, PB.valid_demos(full, cfg), model, general,
                          pop_space, 0.7, cfg.hl_k, P.evaluate)
    dev_p = max(float(np.max(np.abs(w.weights - t))) for w, t in zip(mine, trace.weights))
    print(f"max |live - online protocol| over {len(trace.weights)} versions: {dev_p:.3e}")
    assert len(trace.weights) == len(mine) - 1 and dev_p <= 1e-9
    # the online curve on /online_curve: one point per window, the offline numbers
    pts = [m for m in curve if m.driver_id == str(ego)]
    off_c = online_adapt.offline_curve(bd.tracks, bd.road, ego, model, 0.7,
                                       online_adapt.load_general(pop), cfg)
    print("online curve (windows seen, HL online, HL general): "
          + ", ".join(f"({m.windows_seen}, {m.hl_online_m:.3f}, {m.hl_general_m:.3f})"
                      for m in pts))
    assert [m.windows_seen for m in pts] == list(range(len(off) - 1)) == \
        [c.windows_seen for c in off_c]
    assert [m.weights_version for m in pts] == [m.windows_seen for m in pts]
    live_c = np.array([[m.hl_online_m, m.hl_general_m] for m in pts])
    dev_c = max(float(np.max(np.abs(live_c - [[c.hl_online_m, c.hl_general_m] for c in off_c]))),
                float(np.max(np.abs(live_c - np.c_[trace.hl_online, trace.hl_general]))))
    print(f"max |live - offline| over {len(pts)} curve points: {dev_c:.3e}")
    assert dev_c <= 1e-9 and np.all(np.isfinite(live_c))
    assert [m.valid_demo for m in pts] == [c.valid_demo for c in off_c] == trace.valid.tolist()
    assert not np.allclose(live_c[:, 0], live_c[:, 1])    # the two models differ somewhere
    # every plan used one whole version; versions in plan order never go back
    used = []
    for arr in diags:
        for st in arr.status:
            if st.name == f"drivirl_planner: human likeness ego {ego}":
                kv = {k.key: k.value for k in st.values}
                w = np.array([float(x) for x in kv["weights"].split(",")])
                hit = [i for i, o in enumerate(off) if np.array_equal(w, o.weights.weights)]
                assert hit, f"a plan with weights of no published version: {w}"
                used.append(int(kv["weights_version"]))
    print(f"plans per version: {np.bincount(used).tolist()}")
    assert used and used == sorted(used) and len(set(used)) >= 2
