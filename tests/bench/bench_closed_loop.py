"""Closed-loop benchmark: python3 ros2_ws/drivirl.py bench closed_loop [--workers 2]

1. One ego (the longest pass of the I-80 minute) driven by each driver model: simulated seconds
   per wall second (goal >= 100x real time with the compiled cycle), median of ``--repeats``
   runs after a warm-up, and where a reward driver's period goes (planning scene, planning:
   sample + roll out + features + rewards, execution).
2. Every ego of the I-80 minute (every vehicle with >= 2 s logged) driven by a reward driver on
   a Dask LocalCluster of ``--workers`` processes: throughput, and whether the Dask results are
   bit-identical to the serial ones (``--no-serial`` skips the serial pass).
Hand weights (general-like signs, by feature name: ``hand_weights``) drive the reward model:
the cost does not depend on them.
Needs the real data ($DRIVIRL_DATA; default: the directory .ci/run uses).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from drivirl_nodes.core import closed_loop as CL
from drivirl_nodes.core.closed_loop_drivers import RewardDriver
from drivirl_nodes.core.drivers import make_driver
from drivirl_nodes.core.feature_registry import EXTENDED_VARIANT, variant_features
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.pipeline import closed_loop_cli as CLI
from drivirl_nodes.pipeline.sources import data_sources
from drivirl_nodes.pipeline.training import parallel_map

ROOT = Path(__file__).resolve().parents[2]

# hand weights and scales by feature name (general-like signs; the bench_planning_cycle ones)
HAND_BY_NAME = {"speed": (5.6, 680.0), "abs_ax": (-0.8, 57.0), "abs_ay": (-8.0, 72.0),
                "abs_jerk_x": (-4.7, 127.0), "front_risk": (-2.6, 17.0),
                "rear_risk": (1.3, 8.0), "collision": (-10.0, 1.0), "interaction": (-3.7, 231.0),
                "speed_shortfall": (-4.4, 379.0), "speed_shortfall_end": (-1.6, 11.0),
                "flow_speed_deviation": (-2.4, 254.0), "headway_shortfall": (-8.1, 21.0)}
NO_HAND_WEIGHT = (0.0, 1.0)      # a feature registered later: computed (it costs), not steering


def hand_weights(variant: str = EXTENDED_VARIANT) -> RewardWeights:
    """Hand weights of the learned drivers' default feature set (closedloop --features
    extended), read from the feature registry when called: the paper's eight, the
    traffic-relative ones, and any feature registered for the variant (weight 0)."""
    names = variant_features(variant)
    w, scale = zip(*(HAND_BY_NAME.get(n, NO_HAND_WEIGHT) for n in names))
    return RewardWeights("hand", names, np.array(w, float), np.array(scale, float))


def _timed_period_parts(tracks, road, ego: int, cfg: CL.ClosedLoopConfig) -> dict[str, float]:
    """Wall seconds per part of a reward driver's periods over one pass (the stepper, timed)."""
    sim = CL.ClosedLoopSim(tracks, road, ego, cfg, driver="general")
    drv, rng = RewardDriver("general", hand_weights()), np.random.default_rng(0)
    parts = {"scene": 0.0, "plan": 0.0, "execute": 0.0}
    while not sim.done:
        t0 = time.perf_counter()
        view = sim.view()
        t1 = time.perf_counter()
        ref = drv.reference(view, rng)
        t2 = time.perf_counter()
        sim.advance(ref)
        parts["execute"] += time.perf_counter() - t2
        parts["scene"] += t1 - t0
        parts["plan"] += t2 - t1
    parts["periods"] = sim.k / cfg.period_steps
    return parts


def one_ego(tracks, road, ego: int, repeats: int) -> None:
    cfg = CL.ClosedLoopConfig()
    print(f"one ego: {tracks.location}:{ego} (load average "
          f"{', '.join(f'{v:.2f}' for v in os.getloadavg())})")
    print(f"{'driver':<18} {'sim s':>7} {'wall s':>8} {'x real time':>12} {'CPU s':>7} "
          f"{'x real time (CPU)':>18}")
    for name in ("general", "idm_mobil", "constant_velocity"):
        drv = make_driver(name, hand_weights())
        CL.simulate(tracks, road, ego, drv, cfg)                 # warm-up (compile / cache)
        walls, cpus = [], []
        for _ in range(repeats):
            c0, t0 = time.process_time(), time.perf_counter()
            run = CL.simulate(tracks, road, ego, drv, cfg)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        sim = run.steps * run.dt_s
        w, c = float(np.median(walls)), float(np.median(cpus))
        print(f"{name:<18} {sim:>7.1f} {w:>8.3f} {sim / w:>12.0f} {c:>7.3f} {sim / c:>18.0f}")
    p = _timed_period_parts(tracks, road, ego, cfg)
    n = max(p.pop("periods"), 1)
    print("reward driver per period [ms]: " + ", ".join(f"{k} {v / n * 1e3:.2f}"
                                                          for k, v in p.items()))


def all_egos(spec, tracks, workers: int, serial: bool) -> None:
    vids, first = np.unique(tracks.vehicle_id, return_index=True)
    counts = np.diff(np.append(first, len(tracks)))
    egos = [int(v) for v in vids[counts >= 21]]
    cfg = CL.ClosedLoopConfig()
    jobs = [CLI.EgoJob(f"{tracks.location}:{v}", spec, v, int(tracks.frame[tracks.rows_of(v)][0]),
                       (("general", hand_weights()),), cfg) for v in egos]
    with parallel_map("local", workers, progress=False) as map_fn:
        map_fn(CLI.run_ego, jobs[:workers])                     # workers load + compile
        t0 = time.perf_counter()
        dask = CLI.run_jobs(jobs, map_fn)
        wall = time.perf_counter() - t0
    sim = sum(r.runs[0].steps * r.runs[0].dt_s for r in dask)
    print(f"all egos of {tracks.location}: {len(jobs)} egos, {sim:.0f} simulated s in "
          f"{wall:.1f} s wall on {workers} Dask workers: {sim / wall:.0f}x real time "
          f"(job seconds summed {sum(r.seconds for r in dask):.1f})")
    if serial:
        t0 = time.perf_counter()
        ser = CLI.run_jobs(jobs)
        wall_s = time.perf_counter() - t0
        same = all(np.array_equal(a.runs[0].x_m, b.runs[0].x_m) and
                   np.array_equal(a.runs[0].y_m, b.runs[0].y_m) and
                   np.array_equal(a.runs[0].chosen, b.runs[0].chosen) for a, b in zip(dask, ser))
        print(f"serial: {wall_s:.1f} s wall ({sim / wall_s:.0f}x); Dask == serial bit for bit: "
              f"{same}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_data = str(ROOT.parent / "shared" / "data" / "ngsim")
    ap.add_argument("--data", default=os.environ.get("DRIVIRL_DATA", default_data))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-serial", action="store_true")
    ap.add_argument("--skip-all", action="store_true", help="only the one-ego part")
    a = ap.parse_args(argv)
    src = data_sources(a.data, "i80")[0]
    tracks, road = src.pair
    vids, first = np.unique(tracks.vehicle_id, return_index=True)
    ego = int(vids[np.argmax(np.diff(np.append(first, len(tracks))))])
    one_ego(tracks, road, ego, a.repeats)
    if not a.skip_all:
        all_egos(src.spec, tracks, a.workers, not a.no_serial)
    return 0


if __name__ == "__main__":
    sys.exit(main())
