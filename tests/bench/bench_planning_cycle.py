"""Planning-cycle benchmark (a script, not a test): python tests/bench/bench_planning_cycle.py

One cycle = sample 33 candidates + the human polynomial, reactive rollout (50 steps, IDM
override chain) with >= 20 neighbours, features, linear reward and a log-sum-exp softmax.
Prints per-stage and total median / p95 ms over the cycles, for a dense synthetic 5-lane scene
(25 neighbours) and, when $DRIVIRL_DATA holds the data, for two real I-80 scenes: the one with
the most neighbours (degenerate: every candidate, the human included, may crash at once) and a
representative one, the scene with the most neighbours (>= 20) among those where the human
candidate neither collides nor leaves the road; the speed-up over the loop implementation, and
the machine.

  --synthetic   only the synthetic scene;   --real   only the real scene (data required)
  --buffer      also: build the feature buffer of one real I-80 driver (35 paper-mode scenes,
                the driver with the most paper-mode scenes) and fit max-ent IRL on it
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np


from drivirl_nodes.core.environment import (EnvironmentConfig, constant_velocity_scene,  # noqa: E402
                                            rollout, rollout_loop)
from drivirl_nodes.core.features import (FEATURE_NAMES, compute_features,  # noqa: E402
                                         final_displacement_error)
from drivirl_nodes.core.road import road_from_dict  # noqa: E402
from drivirl_nodes.core.sampler import (SamplingConfig, concat_candidates,  # noqa: E402
                                        human_candidate, sample_candidates)

W = 3.6576
STAGES = ("sample", "rollout", "features", "scoring", "total")


def machine() -> str:
    model = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    return (f"machine: nproc {usable} (os.cpu_count {os.cpu_count()}), CPU {model}; "
            f"load average {load}; numpy {np.__version__}, Python {platform.python_version()}")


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


def load_i80():
    """(tracks, road) of the I-80 file, or None when $DRIVIRL_DATA does not hold it."""
    from drivirl_nodes.pipeline import datasets
    from drivirl_nodes.core import tracks
    from drivirl_nodes.core.road import load_road
    root = datasets.data_dir()
    if root is None:
        return None
    try:
        path = datasets.i80_file(root)
    except Exception as exc:  # noqa: BLE001 - report and go on with the synthetic scene
        print(f"(I-80 data unavailable: {type(exc).__name__}: {exc})")
        return None
    return tracks.load_tracks(path), load_road("i-80")


def paper_scenes(trs, road) -> dict[int, list]:
    """Paper-mode scenes of every I-80 driver that has at least one."""
    from drivirl_nodes.core import scenes
    return {v: scenes.extract_scenes(trs, v, mode="paper")
            for v in scenes.drivers_with_scenes(trs, 1, mode="paper")}


def densest(by_driver: dict[int, list]):
    """The real scene with the most neighbours (ties: the earliest driver / start)."""
    best = None
    for v, ss in by_driver.items():
        for s in ss:
            if best is None or s.n_neighbours > best.n_neighbours:
                best = s
    return best


def representative(by_driver: dict[int, list], road, min_neighbours: int = 20):
    """The real scene with the most neighbours (>= min_neighbours) whose human candidate is not
    terminated (no collision, not off-road) in the benchmark's environment; None if there is none."""
    scfg, ecfg = SamplingConfig(), EnvironmentConfig()
    order = sorted((s for ss in by_driver.values() for s in ss), key=lambda s: -s.n_neighbours)
    for s in order:
        if s.n_neighbours < min_neighbours:
            return None
        if not rollout(s, human_candidate(s, scfg), road, ecfg).terminated[0]:
            return s
    return None


def stats(a: np.ndarray) -> str:
    return f"median {np.median(a):7.3f}  p95 {np.percentile(a, 95):7.3f}"


def bench_scene(scene, road, what: str, cycles: int, loop_runs: int) -> dict:
    scfg, ecfg = SamplingConfig(), EnvironmentConfig()
    weights = np.array([0.1, -0.2, -0.3, -0.05, -1.0, -1.0, -10.0, -0.5])[:len(FEATURE_NAMES)]
    weights = weights / np.array([800, 60, 30, 900, 40, 40, 1, 50])  # rough feature scales

    def cycle():
        t0 = time.perf_counter()
        c = concat_candidates(sample_candidates(scene, road, scfg), human_candidate(scene, scfg))
        t1 = time.perf_counter()
        r = rollout(scene, c, road, ecfg)
        t2 = time.perf_counter()
        f = compute_features(r, scene, road, ecfg)
        t3 = time.perf_counter()
        z = f @ weights
        p = np.exp(z - (z.max() + np.log(np.exp(z - z.max()).sum())))
        t4 = time.perf_counter()
        return (c, r, p), (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)

    (c, r, p), _ = cycle()
    present0 = int(scene.neighbour_present[:, 0].sum())
    print(f"\nscene: {what}; candidates M={len(c)} (sampled + human), neighbours "
          f"N={scene.n_neighbours} ({present0} present at t0), steps={r.steps}")
    print(f"  overridden in >=1 candidate: {int(r.overridden.any((0, 2)).sum())} vehicles; "
          f"overridden (candidate, vehicle) pairs: {int(r.overridden[..., -1].sum())}; "
          f"candidates with an override: {int(r.overridden.any((1, 2)).sum())}; "
          f"terminated: {int(r.terminated.sum())} (human: {bool(r.terminated[-1])}, stop step "
          f"{int(r.stop_step[-1])}); P(human)={p[-1]:.3f}")
    for _ in range(10):
        cycle()
    T = np.array([cycle()[1] for _ in range(cycles)]) * 1e3                  # (cycles, 5) ms
    print(f"  planning cycle over {cycles} cycles [ms]:")
    for i, name in enumerate(STAGES):
        print(f"    {name:9s} {stats(T[:, i])}")
    tl = []
    for _ in range(loop_runs):
        t0 = time.perf_counter()
        rollout_loop(scene, c, road, ecfg)
        tl.append((time.perf_counter() - t0) * 1e3)
    ratio = np.median(tl) / np.median(T[:, 1])
    print(f"  rollout_loop (same candidates): median {np.median(tl):.1f} ms over {loop_runs} runs "
          f"-> vectorized rollout / loop = 1/{ratio:.0f} ({ratio:.0f}x faster)")
    return {"total_median_ms": float(np.median(T[:, 4])), "loop_ratio": float(ratio)}


def bench_buffer(trs, road, by_driver: dict[int, list], n_scenes: int = 35) -> None:
    """Feature buffer of the I-80 driver with the most paper-mode scenes (ties: the longest
    pass), n_scenes training scenes (paper split), then the max-ent fit."""
    from drivirl_nodes.core.irl import FeatureBuffer, IRLConfig, fit_maxent
    from drivirl_nodes.core.scenes import split_scenes
    ids, counts = np.unique(trs.vehicle_id, return_counts=True)
    length = dict(zip(ids.tolist(), counts.tolist()))
    ego = max(by_driver, key=lambda v: (len(by_driver[v]), length.get(v, 0), -v))
    train, _ = split_scenes(by_driver[ego], mode="paper", n_train=n_scenes, seed=0)
    scfg, ecfg = SamplingConfig.paper_code(), EnvironmentConfig.paper()
    t0 = time.perf_counter()
    feats, fdes, hidx = [], [], []
    for i, s in enumerate(train):                 # scenes are independent; rollouts vectorized
        c = concat_candidates(sample_candidates(s, road, scfg, np.random.default_rng(i)),
                              human_candidate(s, scfg))
        r = rollout(s, c, road, ecfg)
        feats.append(compute_features(r, s, road, ecfg))
        fdes.append(final_displacement_error(r, s))
        hidx.append(len(c) - 1)
    buf = FeatureBuffer.stack(feats, hidx, fdes, FEATURE_NAMES, [s.scene_id for s in train])
    t1 = time.perf_counter()
    weights, hist = fit_maxent(buf, IRLConfig())
    t2 = time.perf_counter()
    print(f"\nbuffer: I-80 driver {ego} ({len(by_driver[ego])} paper-mode scenes, "
          f"{len(train)} used), buffer {buf.features.shape} (scenes, entries, features), "
          f"mean neighbours {np.mean([s.n_neighbours for s in train]):.1f}")
    print(f"  build {t1 - t0:.2f} s ({(t1 - t0) / len(train) * 1e3:.1f} ms/scene), "
          f"fit_maxent ({IRLConfig().epochs} epochs) {t2 - t1:.2f} s, total {t2 - t0:.2f} s "
          f"(target <= 5 s); final mean log P(human) {hist['final']['log_likelihood']:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--loop-runs", type=int, default=3)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--real", action="store_true", help="only the real I-80 scene")
    g.add_argument("--synthetic", action="store_true", help="only the synthetic scene")
    ap.add_argument("--buffer", action="store_true", help="also the feature buffer + IRL fit")
    args = ap.parse_args()
    if args.cycles < 200:
        print("(note: fewer than 200 cycles)")
    print(machine())
    if not args.real:
        bench_scene(*synthetic(), args.cycles, args.loop_runs)
    if args.synthetic and not args.buffer:
        return
    t0 = time.perf_counter()
    data = load_i80()
    if data is None:
        if args.real or args.buffer:
            sys.exit("real I-80 data not found: set DRIVIRL_DATA")
        print("\n(real I-80 scene skipped: DRIVIRL_DATA not set)")
        return
    trs, road = data
    by_driver = paper_scenes(trs, road)
    print(f"\n(I-80: {len(trs)} rows, {len(by_driver)} drivers with paper-mode scenes; loading "
          f"and extracting took {time.perf_counter() - t0:.1f} s)")
    if not args.synthetic:
        sc = densest(by_driver)
        if sc.n_neighbours < 20:
            print(f"(the densest real scene has only {sc.n_neighbours} neighbours)")
        bench_scene(sc, road, f"I-80 {sc.scene_id} (ego {sc.ego_id}, frame {sc.frame0}, the "
                    f"most neighbours)", args.cycles, args.loop_runs)
        rep = representative(by_driver, road)
        if rep is None:
            print("\n(no real scene with >= 20 neighbours where the human candidate survives)")
        else:
            bench_scene(rep, road, f"I-80 {rep.scene_id} (ego {rep.ego_id}, frame {rep.frame0}, "
                        f"representative: the most neighbours where the human does not crash)",
                        args.cycles, args.loop_runs)
    if args.buffer:
        bench_buffer(trs, road, by_driver)


if __name__ == "__main__":
    main()
