"""Planning-cycle benchmark (a script, not a test): python3 ros2_ws/drivirl.py bench planning_cycle

One cycle = sample 33 candidates + the human polynomial, reactive rollout (50 steps, IDM
override chain) with >= 20 neighbours, features, linear reward and a log-sum-exp softmax.
Prints per-stage and total median / p95 ms over the cycles, for a dense synthetic 5-lane scene
(25 neighbours) and, when $DRIVIRL_DATA holds the data, for two real I-80 scenes: the densest,
the one with the most neighbours among those with >= 33 sampled candidates (three lateral
targets), and a
representative one, the scene with the most neighbours (>= 20) among those where the human
candidate neither collides nor leaves the road; the machine.

Beside the compiled cycle, in the same run: the former NumPy cycle (environment.py and
features.py of commit NUMPY_COMMIT, loaded from git history into temporary modules; only
here), and the Python loop reference (tests/reference). First-call times: the first cycle of
this process (numba's on-disk cache loaded, or compiled when cold), and a cold compile of the
kernels (``warm_up()``) in a subprocess with an empty NUMBA_CACHE_DIR.

  --synthetic   only the synthetic scene;   --real   only the real scene (data required)
  --buffer      also: build the feature buffer of one real I-80 driver (35 paper-mode scenes,
                the driver with the most paper-mode scenes) and fit max-ent IRL on it
"""
from __future__ import annotations

import argparse
import gc
import os
import platform
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

from drivirl_nodes.core.driving_candidates import (
    DrivingCandidatesConfig,
    concat_candidates,
    driving_candidates,
)
from drivirl_nodes.core.environment import EnvironmentConfig, constant_velocity_scene, rollout
from drivirl_nodes.core.features import (
    DRIVING_FEATURE_NAMES,
    FEATURE_NAMES,
    FeatureContext,
    compute_features,
    final_displacement_error,
    lane_flow_speed,
)
from drivirl_nodes.core.planner import DrivingConfig, boltzmann, desired_speed, plan
from drivirl_nodes.core.prediction import predicted_scene
from drivirl_nodes.core.reward import RewardWeights, rewards
from drivirl_nodes.core.road import road_from_dict
from drivirl_nodes.core.safety import SafetyConfig, assess
from drivirl_nodes.core.sampler import (
    SamplingConfig,
    human_candidate,
    sample_candidates,
)
from tests.reference import planner_ref, planner_staged
from tests.reference.environment_ref import rollout_loop

ROOT = Path(__file__).resolve().parents[2]

W = 3.6576
STAGES = ("sample", "rollout", "features", "scoring", "total", "total CPU")  # CPU: thread time
NUMPY_COMMIT = "c3a8ed6"     # the last commit with the NumPy rollout and features
CORE = "src/drivirl_nodes/drivirl_nodes/core"


def load_numpy_cycle():
    """(rollout, compute_features, EnvironmentConfig) of the former NumPy implementation, from
    git history into temporary modules; None when git or the commit is not available."""
    mods = {}
    for name in ("environment", "features"):
        try:
            src = subprocess.run(
                ["git", "-C", str(ROOT), "show", f"{NUMPY_COMMIT}:{CORE}/{name}.py"],
                capture_output=True, text=True, check=True).stdout
        except (OSError, subprocess.CalledProcessError) as exc:
            print(f"(NumPy cycle of {NUMPY_COMMIT} unavailable: {exc})")
            return None
        full = f"drivirl_nodes.core._numpy_{name}"
        mod = types.ModuleType(full)
        mod.__package__ = "drivirl_nodes.core"
        sys.modules[full] = mod
        exec(compile(src.replace("from .environment import", "from ._numpy_environment import"),
                     f"<{NUMPY_COMMIT}:{name}.py>", "exec"), mod.__dict__)
        mods[name] = mod
    return (mods["environment"].rollout, mods["features"].compute_features,
            mods["environment"].EnvironmentConfig)


def cold_compile_seconds() -> str:
    """warm_up() in a fresh interpreter with an empty numba cache: the cold start-up cost."""
    code = ("import time; t = time.perf_counter(); "
            "from drivirl_nodes.core import features; t1 = time.perf_counter(); "
            "w = features.warm_up(); print(f'import {t1 - t:.2f} s, {w}')")
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, NUMBA_CACHE_DIR=d)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=600)
    return (out.stdout.strip() or out.stderr.strip()[-300:])


def load_average() -> str:
    return ", ".join(f"{v:.2f}" for v in os.getloadavg())


def summary(results: list[dict]) -> None:
    """One line per scene: compiled vs NumPy total median (wall and CPU) of this run, and the
    fastest cycle of each (on a loaded shared machine the least disturbed figure)."""
    print(f"\nsummary (median ms per cycle, this run; load average {load_average()}):")
    for r in results:
        old = (f"; NumPy {r['numpy_median_ms']:.3f} (CPU {r['numpy_cpu_median_ms']:.3f}, "
               f"fastest {r['numpy_min_ms']:.3f}) = "
               f"{r['numpy_median_ms'] / r['total_median_ms']:.1f}x" if "numpy_median_ms" in r
               else "")
        print(f"  {r['label']:16s} compiled {r['total_median_ms']:.3f} (CPU "
              f"{r['cpu_median_ms']:.3f}, fastest {r['total_min_ms']:.3f}){old}")
        if "driving_cpu_median_ms" in r:
            cpu = r["driving_cpu_median_ms"]
            numpy_cpu = (f"; NumPy paper cycle CPU {r['numpy_cpu_median_ms']:.3f} = "
                         f"{r['numpy_cpu_median_ms'] / cpu:.1f}x" if "numpy_cpu_median_ms" in r
                         else "")
            print(f"  {'':16s} driving plan() CPU {cpu:.3f} (wall {r['driving_median_ms']:.3f}; "
                  f"reference CPU {r['driving_ref_cpu_median_ms']:.3f} = "
                  f"{r['driving_ref_cpu_median_ms'] / cpu:.2f}x{numpy_cpu})")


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
    load = load_average()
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
    from drivirl_nodes.core import tracks
    from drivirl_nodes.core.road import load_road
    from drivirl_nodes.pipeline import datasets
    root = datasets.data_dir()
    if root is None:
        return None
    try:
        path = datasets.i80_file(root)
    except Exception as exc:
        print(f"(I-80 data unavailable: {type(exc).__name__}: {exc})")
        return None
    return tracks.load_tracks(path), load_road("i-80")


def paper_scenes(trs, road) -> dict[int, list]:
    """Paper-mode scenes of every I-80 driver that has at least one."""
    from drivirl_nodes.core import scenes
    return {v: scenes.extract_scenes(trs, v, mode="paper")
            for v in scenes.drivers_with_scenes(trs, 1, mode="paper")}


def densest(by_driver: dict[int, list], road, min_candidates: int = 33):
    """The real scene with the most neighbours among those with at least min_candidates sampled
    candidates (three lateral targets; ties: the earliest driver / start); without such a scene,
    the one with the most neighbours."""
    best = best_any = None
    scfg = SamplingConfig()
    for ss in by_driver.values():
        for s in ss:
            if best_any is None or s.n_neighbours > best_any.n_neighbours:
                best_any = s
            if (best is None or s.n_neighbours > best.n_neighbours) and \
                    len(sample_candidates(s, road, scfg)) >= min_candidates:
                best = s
    return best or best_any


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


def planner_rollout(scene, candidates, road, config):
    """The rollout as the planner and the training buffers call it (no neighbour records)."""
    return rollout(scene, candidates, road, config, neighbours=False)


def make_cycle(scene, road, impl):
    """One planning cycle with the implementation (rollout, compute_features, config class):
    returns ((candidates, rollout, P), per-stage seconds)."""
    roll, feats, env_cls = impl
    scfg, ecfg = SamplingConfig(), env_cls()
    weights = np.array([0.1, -0.2, -0.3, -0.05, -1.0, -1.0, -10.0, -0.5])[:len(FEATURE_NAMES)]
    weights = weights / np.array([800, 60, 30, 900, 40, 40, 1, 50])  # rough feature scales

    def cycle():
        c0 = time.thread_time()
        t0 = time.perf_counter()
        c = sample_candidates(scene, road, scfg, human=True)
        t1 = time.perf_counter()
        r = roll(scene, c, road, ecfg)
        t2 = time.perf_counter()
        f = feats(r, scene, road, ecfg)
        t3 = time.perf_counter()
        z = f @ weights
        p = np.exp(z - (z.max() + np.log(np.exp(z - z.max()).sum())))
        t4 = time.perf_counter()
        return (c, r, p, f), (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0, time.thread_time() - c0)
    return cycle


def time_cycles(cycle, cycles: int) -> np.ndarray:
    for _ in range(10):
        cycle()
    return np.array([cycle()[1] for _ in range(cycles)]) * 1e3                 # (cycles, 6) ms


def bench_scene(scene, road, what: str, cycles: int, loop_runs: int, numpy_impl,
                label: str = "synthetic") -> dict:
    compiled = make_cycle(scene, road, (planner_rollout, compute_features, EnvironmentConfig))
    t0 = time.perf_counter()
    (c, r, p, f), _ = compiled()
    first_ms = (time.perf_counter() - t0) * 1e3
    present0 = int(scene.neighbour_present[:, 0].sum())
    rn = rollout(scene, c, road, EnvironmentConfig())       # with the neighbours, to describe
    print(f"\nscene: {what}; candidates M={len(c)} (sampled + human), neighbours "
          f"N={scene.n_neighbours} ({present0} present at t0), steps={r.steps}")
    print(f"  overridden in >=1 candidate: {int(rn.overridden.any((0, 2)).sum())} vehicles; "
          f"overridden (candidate, vehicle) pairs: {int(rn.overridden[..., -1].sum())}; "
          f"candidates with an override: {int(rn.overridden.any((1, 2)).sum())}; "
          f"terminated: {int(r.terminated.sum())} (human: {bool(r.terminated[-1])}, stop step "
          f"{int(r.stop_step[-1])}); P(human)={p[-1]:.3f}")
    T = time_cycles(compiled, cycles)
    print(f"  compiled cycle over {cycles} cycles [ms] (first cycle of this scene "
          f"{first_ms:.2f} ms; load average {load_average()}):")
    for i, name in enumerate(STAGES):
        print(f"    {name:9s} {stats(T[:, i])}")
    out = {"label": label, "total_median_ms": float(np.median(T[:, 4])),
           "cpu_median_ms": float(np.median(T[:, 5])), "total_min_ms": float(T[:, 4].min())}
    print("    (CPU: this thread's CPU time; wall minus CPU is time the shared machine gave to "
          "other processes)")
    if numpy_impl is not None:
        old = make_cycle(scene, road, numpy_impl)
        (_, r_old, _, f_old), _ = old()
        dev = float(np.abs(f_old - f).max())
        Tn = time_cycles(old, max(cycles // 3, 50))
        out["numpy_median_ms"] = float(np.median(Tn[:, 4]))
        out["numpy_cpu_median_ms"] = float(np.median(Tn[:, 5]))
        out["numpy_min_ms"] = float(Tn[:, 4].min())
        print(f"  NumPy cycle ({NUMPY_COMMIT}) over {len(Tn)} cycles [ms]: rollout "
              f"{stats(Tn[:, 1])}, features {stats(Tn[:, 2])}, total {stats(Tn[:, 4])}, "
              f"total CPU {stats(Tn[:, 5])}")
        ratio = out["numpy_median_ms"] / out["total_median_ms"]
        print(f"  -> compiled / NumPy total median: {out['total_median_ms']:.3f} / "
              f"{out['numpy_median_ms']:.3f} ms = 1/{ratio:.1f}; max |feature difference| "
              f"{dev:.2e}")
    out.update(bench_driving(scene, road, cycles, out.get("numpy_median_ms"),
                             out["cpu_median_ms"]))
    if loop_runs:
        tl = []
        for _ in range(loop_runs):
            t0 = time.perf_counter()
            rollout_loop(scene, c, road, EnvironmentConfig())
            tl.append((time.perf_counter() - t0) * 1e3)
        print(f"  Python loop reference rollout (same candidates): median {np.median(tl):.1f} ms "
              f"over {loop_runs} runs")
    return out


DRIVING_STAGES = ("predict", "propose", "rollout", "safety", "score", "total", "total CPU")


def bench_driving(scene, road, cycles: int, numpy_ms: float | None,
                  paper_cpu_ms: float | None = None) -> dict:
    """The driving planner's cycle (core.planner.plan: honest IDM+MOBIL prediction, the
    paper's candidates + stop / IDM / IDM+MOBIL ones, the rollout, the safety layer, the
    12-feature reward), per stage and as plan() runs it, beside its straightforward form
    (tests/reference/planner_ref.plan, the cycle before its cost was cut) and the compiled
    paper cycle, called in turn in the same rounds (their ratios hold on a loaded
    machine), and the same cycle stage by stage (tests/reference/planner_staged.plan: plan()
    before its stages were fused into compiled calls): wall and CPU (process) time, and
    whether plan() and the reference chose the same candidate."""
    names = DRIVING_FEATURE_NAMES
    w = RewardWeights("bench", names, np.array([5.6, -0.8, -8.0, -4.7, -2.6, 1.3, -10.0, -3.7,
                                                -4.4, -1.6, -2.4, -8.1]),
                      np.array([680, 57, 72, 127, 17, 8, 1, 231, 379, 11, 254, 21], float))
    scfg, ecfg, dcfg = SamplingConfig(), EnvironmentConfig.driving(), DrivingConfig()
    v0 = float(scene.ego_vx[0])

    def staged():
        c0 = time.process_time()
        t0 = time.perf_counter()
        pred, start = predicted_scene(scene, None, road)
        t1 = time.perf_counter()
        c = sample_candidates(scene, road, scfg)
        v_des = desired_speed(v0, scene, road)
        c = concat_candidates(c, driving_candidates(scene, pred, road, c.t, v_des,
                                                    DrivingCandidatesConfig()))
        t2 = time.perf_counter()
        r = rollout(pred, c, road, ecfg, start, neighbours=False)
        t3 = time.perf_counter()
        sa = assess(r, road, SafetyConfig(), pred)
        t4 = time.perf_counter()
        f = compute_features(r, pred, road, ecfg, names,
                             FeatureContext(v_des, lane_flow_speed(pred, road)))
        z = rewards(f, w)
        p = boltzmann(z[sa.allowed], 1.0) if sa.allowed.any() else z
        t5 = time.perf_counter()
        return (len(c), sa, p), (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0,
                                 time.process_time() - c0)

    def timed(fns, n):
        """CPU and wall time [ms] of each of ``fns`` over n rounds, called in turn within each
        round (the reference every other round): on a shared machine each sees the same
        disturbance, so their ratios hold where sequential blocks of cycles do not."""
        rng = [np.random.default_rng(0) for _ in fns]
        for _ in range(10):
            for f, r in zip(fns, rng):
                f(r)
        wall, cpu = [[] for _ in fns], [[] for _ in fns]
        for i in range(n):
            for j, (f, r) in enumerate(zip(fns, rng)):
                if j == 1 and i % 2:
                    continue
                c0, t0 = time.process_time(), time.perf_counter()
                f(r)
                wall[j].append(time.perf_counter() - t0)
                cpu[j].append(time.process_time() - c0)
        return [(np.array(w) * 1e3, np.array(c) * 1e3) for w, c in zip(wall, cpu)]

    # the planner node freezes its start-up heap before it plans (ros.nodes.common
    # .freeze_start_up_heap); so does the bench, or the collector's passes over the loaded
    # I-80 scenes land in the timed cycles and no node pays them
    gc.collect()
    gc.freeze()
    (m, sa, _), _ = staged()
    for _ in range(10):
        staged()
    T = np.array([staged()[1] for _ in range(cycles)]) * 1e3
    a = plan(scene, None, road, w, scfg, ecfg, dcfg, np.random.default_rng(0), v0)
    b = planner_ref.plan(scene, None, road, w, scfg, ecfg, dcfg, np.random.default_rng(0), v0)
    paper = make_cycle(scene, road, (planner_rollout, compute_features, EnvironmentConfig))
    (tp, cp), (tr, cr), (_, cc), (_, cs) = timed(
        (lambda r: plan(scene, None, road, w, scfg, ecfg, dcfg, r, v0),
         lambda r: planner_ref.plan(scene, None, road, w, scfg, ecfg, dcfg, r, v0),
         lambda r: paper(),
         lambda r: planner_staged.plan(scene, None, road, w, scfg, ecfg, dcfg, r, v0)), cycles)
    print(f"  driving cycle (M={m} candidates, safety tier {sa.tier}, {int(sa.allowed.sum())} "
          f"allowed) over {cycles} cycles [ms] (load average {load_average()}):")
    for i, name in enumerate(DRIVING_STAGES):
        print(f"    {name:9s} {stats(T[:, i])}")
    med, cpu = float(np.median(tp)), float(np.median(cp))
    print(f"    plan()    {stats(tp)}; CPU {stats(cp)}; fastest CPU {cp.min():.3f}")
    print(f"    reference {stats(tr)}; CPU {stats(cr)}; fastest CPU {cr.min():.3f} "
          f"(tests/reference/planner_ref.plan, {len(tr)} cycles)")
    print(f"    paper cycle CPU {stats(cc)}; fastest CPU {cc.min():.3f} (the compiled paper "
          f"cycle above; plan(), the reference and this called in turn, {cycles} rounds)")
    print(f"    staged    CPU {stats(cs)}; fastest CPU {cs.min():.3f} (the same cycle stage by "
          f"stage through the public stage functions, tests/reference/planner_staged.plan: "
          f"plan() before its stages were fused)")
    same = np.array_equal(a.x_m, b.x_m) and np.array_equal(a.y_m, b.y_m)
    print(f"  -> plan() chose candidate {a.chosen} (tier {a.tier}), the reference {b.chosen} "
          f"(tier {b.tier}); same trajectory: {same}")
    print(f"  -> plan() / reference median CPU: {cpu:.3f} / {np.median(cr):.3f} ms = "
          f"1/{np.median(cr) / cpu:.2f}")
    print(f"  -> plan() / the staged cycle median CPU, called in turn: {cpu:.3f} / "
          f"{np.median(cs):.3f} ms = {cpu / np.median(cs):.2f}x")
    print(f"  -> plan() / the compiled paper cycle median CPU, called in turn: {cpu:.3f} / "
          f"{np.median(cc):.3f} ms = {cpu / np.median(cc):.2f}x (fastest "
          f"{cp.min() / cc.min():.2f}x)")
    if paper_cpu_ms is not None:
        print(f"  -> plan() / the compiled paper cycle median CPU of its own block above: "
              f"{cpu:.3f} / {paper_cpu_ms:.3f} ms = {cpu / paper_cpu_ms:.2f}x")
    if numpy_ms is not None:
        print(f"  -> plan() / the former NumPy paper cycle median: {med:.3f} / "
              f"{numpy_ms:.3f} ms = 1/{numpy_ms / med:.1f}")
    return {"driving_median_ms": med, "driving_cpu_median_ms": cpu,
            "driving_ref_cpu_median_ms": float(np.median(cr))}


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
        c = sample_candidates(s, road, scfg, np.random.default_rng(i), human=True)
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
    ap.add_argument("--loop-runs", type=int, default=1, help="Python loop reference runs")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-compile subprocess")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--real", action="store_true", help="only the real I-80 scene")
    g.add_argument("--synthetic", action="store_true", help="only the synthetic scene")
    ap.add_argument("--buffer", action="store_true", help="also the feature buffer + IRL fit")
    args = ap.parse_args()
    if args.cycles < 200:
        print("(note: fewer than 200 cycles)")
    print(machine())
    from drivirl_nodes.core.features import warm_up
    print(f"warm_up() at start (as the planner node does): {warm_up()}")
    sc0, road0, _ = synthetic()
    first = make_cycle(sc0, road0, (planner_rollout, compute_features, EnvironmentConfig))
    t0 = time.perf_counter()
    first()
    print(f"first cycle after warm_up(): {(time.perf_counter() - t0) * 1e3:.2f} ms "
          f"(compare with the synthetic scene's median below)")
    if not args.no_cold:
        print(f"cold start (empty NUMBA_CACHE_DIR, fresh interpreter): {cold_compile_seconds()}")
    numpy_impl = load_numpy_cycle()
    results = []
    if not args.real:
        results.append(bench_scene(*synthetic(), args.cycles, args.loop_runs, numpy_impl))
    if args.synthetic and not args.buffer:
        summary(results)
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
        sc = densest(by_driver, road)
        if sc.n_neighbours < 20:
            print(f"(the densest real scene has only {sc.n_neighbours} neighbours)")
        results.append(bench_scene(sc, road, f"I-80 {sc.scene_id} (ego {sc.ego_id}, frame "
                                   f"{sc.frame0}, the most neighbours with >= 33 sampled "
                                   f"candidates)", args.cycles,
                                   args.loop_runs, numpy_impl, "densest"))
        rep = representative(by_driver, road)
        if rep is None:
            print("\n(no real scene with >= 20 neighbours where the human candidate survives)")
        else:
            results.append(bench_scene(
                rep, road, f"I-80 {rep.scene_id} (ego {rep.ego_id}, frame {rep.frame0}, "
                f"representative: the most neighbours where the human does not crash)",
                args.cycles, args.loop_runs, numpy_impl, "representative"))
    summary(results)
    if args.buffer:
        bench_buffer(trs, road, by_driver)


if __name__ == "__main__":
    main()
