"""Planning-cycle benchmark (a script, not a test): python tests/bench/bench_planning_cycle.py

One cycle = sample 33 candidates + the human polynomial, reactive rollout (50 steps, IDM
override chain) with >= 20 neighbours, features, linear reward and a log-sum-exp softmax.
Prints median / p95 ms over the cycles and the speed-up over the loop implementation.
Uses a real I-80 scene when core.scenes/core.ngsim exist and DRIVIRL_DATA is set, else a
dense synthetic 5-lane scene (25 neighbours).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "src" / "drivirl_nodes"))

from drivirl_nodes.core.environment import (EnvironmentConfig, constant_velocity_scene,  # noqa: E402
                                            rollout, rollout_loop)
from drivirl_nodes.core.features import FEATURE_NAMES, compute_features  # noqa: E402
from drivirl_nodes.core.road import road_from_dict  # noqa: E402
from drivirl_nodes.core.sampler import (SamplingConfig, concat_candidates,  # noqa: E402
                                        human_candidate, sample_candidates)

W = 3.6576


def synthetic(seed: int = 1):
    road = road_from_dict(dict(name="bench5", length_m=1000.0, lanes=[
        dict(id=i + 1, y_centre_m=-i * W, width_m=W, x_start_m=0.0, x_end_m=1000.0)
        for i in range(5)]))
    rng = np.random.default_rng(seed)
    nb = []
    for lane in range(5):
        for q in range(5):
            x0 = 110 + q * 22 + rng.uniform(-4, 4)
            if lane == 2 and abs(x0 - 160) < 10:
                x0 += 20
            nb.append((x0, -lane * W + rng.uniform(-0.3, 0.3), 12 + rng.uniform(-2, 2)))
    return constant_velocity_scene((160.0, -2 * W, 12.0), nb), road, "synthetic 5-lane"


def real_scene():
    """A dense I-80 scene if the data and the scene extraction exist, else None."""
    try:
        from drivirl_nodes.core import datasets, ngsim, scenes  # noqa: F401
        from drivirl_nodes.core.road import load_road
        root = datasets.data_dir()
        if root is None:
            return None
        tracks = ngsim.load_tracks(datasets.i80_file(root))
        road = load_road("i-80")
        ids, counts = np.unique(tracks.vehicle_id, return_counts=True)
        ego = int(ids[np.argmax(counts)])
        rows = tracks.rows_of(ego)
        frame0 = int(tracks.frame[rows[len(rows) // 2]])
        return scenes.scene_at(tracks, road, ego, frame0), road, f"I-80 ego {ego}"
    except Exception as exc:  # the real path is optional
        print(f"(real scene unavailable: {type(exc).__name__}: {exc})")
        return None


def cycle(scene, road, scfg, ecfg, weights):
    c = concat_candidates(sample_candidates(scene, road, scfg), human_candidate(scene, scfg))
    r = rollout(scene, c, road, ecfg)
    f = compute_features(r, scene, road, ecfg)
    z = f @ weights
    logp = z - (z.max() + np.log(np.exp(z - z.max()).sum()))
    return c, r, f, np.exp(logp)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--loop-runs", type=int, default=3)
    ap.add_argument("--real", action="store_true", help="try a real I-80 scene first")
    args = ap.parse_args()
    got = real_scene() if args.real else None
    scene, road, what = got if got is not None else synthetic()
    scfg, ecfg = SamplingConfig(), EnvironmentConfig()
    weights = np.array([0.1, -0.2, -0.3, -0.05, -1.0, -1.0, -10.0, -0.5])[:len(FEATURE_NAMES)]
    weights = weights / np.array([800, 60, 30, 900, 40, 40, 1, 50])  # rough feature scales
    c, r, f, p = cycle(scene, road, scfg, ecfg, weights)
    present0 = int(scene.neighbour_present[:, 0].sum())
    print(f"scene: {what}; candidates M={len(c)} (33 + human), neighbours N={scene.n_neighbours} "
          f"({present0} present at t0), steps={r.steps}")
    print(f"overridden in >=1 candidate: {int(r.overridden.any((0, 2)).sum())} vehicles; "
          f"candidates with an override: {int(r.overridden.any((1, 2)).sum())}; "
          f"terminated: {int(r.terminated.sum())}; P(human)={p[-1]:.3f}")
    for _ in range(10):
        cycle(scene, road, scfg, ecfg, weights)
    ts, tr = [], []
    for _ in range(args.cycles):
        t0 = time.perf_counter()
        cc = concat_candidates(sample_candidates(scene, road, scfg), human_candidate(scene, scfg))
        t1 = time.perf_counter()
        rr = rollout(scene, cc, road, ecfg)
        t2 = time.perf_counter()
        ff = compute_features(rr, scene, road, ecfg)
        z = ff @ weights
        _ = np.exp(z - (z.max() + np.log(np.exp(z - z.max()).sum())))
        t3 = time.perf_counter()
        ts.append((t3 - t0) * 1e3)
        tr.append(((t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3))
    ts, tr = np.array(ts), np.array(tr)
    print(f"planning cycle over {args.cycles} cycles: median {np.median(ts):.2f} ms, "
          f"p95 {np.percentile(ts, 95):.2f} ms")
    print(f"  of which (median) sample {np.median(tr[:, 0]):.2f} ms, rollout "
          f"{np.median(tr[:, 1]):.2f} ms, features+scoring {np.median(tr[:, 2]):.2f} ms")
    tl = []
    for _ in range(args.loop_runs):
        t0 = time.perf_counter()
        rollout_loop(scene, c, road, ecfg)
        tl.append((time.perf_counter() - t0) * 1e3)
    print(f"rollout_loop (same candidates): median {np.median(tl):.1f} ms over {args.loop_runs} "
          f"runs -> vectorized rollout is {np.median(tl) / np.median(tr[:, 1]):.0f}x faster")


if __name__ == "__main__":
    main()
