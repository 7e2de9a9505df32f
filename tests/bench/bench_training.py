"""Training benchmark (a script, not a test): python3 ros2_ws/drivirl.py bench training

Per driver, split by stage: scenes (extraction + split), sampling (the candidates and the human
polynomial, once per scene, shared by the three rollout kinds), forecast (the compiled IDM/MOBIL
forecaster, once per scene), rollouts + features of each kind (proposed, no_reactive: the
compiled environment model on the log; forecast: the model on the forecast), buffer assembly
and the four max-ent fits (the compiled Adam schedule). These are the pieces
``protocol_buffers.build_buffers`` runs, timed one by one; the first driver's buffers are
checked bit-equal to ``build_buffers``. Kernels are compiled (or loaded from numba's cache)
before timing; that cold start is printed separately. Then the general fit on the pooled
buffers. Needs the real data ($DRIVIRL_DATA). Prints the load average beside the figures.

--full-period: a full-period-size file (tests/bench/tiled_ngsim.py: the I-80 minute at 10 Hz,
tiled to 15 min x 4 lane copies, ~1.2 M rows) trained as ``drivirl.py train`` trains it
(``pipeline.training.train``; by default its clean mode and the proposed variant: the
personalized + general weights a user gets) on a Dask LocalCluster with each of
``--fp-workers``: ``--fp-drivers`` evaluated drivers (0 = all, with the pool-only drivers) per
run; with a subset, the time for all drivers is extrapolated (labelled as such). The wall time
counts everything from the cluster's start (workers spawn, import, load the compiled kernels,
fetch the TrackSet) to the last shrunk fit, split into the driver jobs, the shrinkage phase
(CV priors here, CV curves and shrunk fits on the workers) and the rest in this process.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

from drivirl_nodes.core import features, forecasting
from drivirl_nodes.core.irl import fit_maxent
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_buffers as PB
from drivirl_nodes.pipeline import protocol_config as PC
from drivirl_nodes.pipeline import training
from drivirl_nodes.pipeline.sources import data_names, data_sources
from tests.bench.tiled_ngsim import build_tiled_file
from tests.reference import irl_ref

ROOT = Path(__file__).resolve().parents[2]

KINDS = ("proposed", "no_reactive", "forecast")
STAGES = ("scenes", "sampling", "forecast", *(f"roll_{k}" for k in KINDS), "assembly", "fits")


def cpu_s(who: int) -> float:
    """User + system CPU seconds of this process or of its waited-for children."""
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def cold_start(config) -> float:
    """Compile (or load) every kernel the training uses; returns the seconds it took."""
    t0 = time.perf_counter()
    features.warm_up()
    forecasting.warm_up()
    F = np.random.default_rng(0).uniform(0, 1, (3, 4, 8))
    buf = PB.FeatureBuffer.stack(list(F), [3, 3, 3], list(np.ones((3, 4))))
    fit_maxent(buf, P.irl_for(config))
    return time.perf_counter() - t0


def staged_buffers(scenes, road, config, t: dict) -> dict:
    """``build_buffers(scenes, road, config, KINDS)``, its pieces timed into ``t``."""
    entries = {k: [] for k in KINDS}
    for s in scenes:
        t0 = time.perf_counter()
        cands = PB.scene_candidates(s, road, config)
        t["sampling"] += time.perf_counter() - t0
        for kind in KINDS:
            t0 = time.perf_counter()
            sc = PB.variant_scene(s, road, config, kind)
            t1 = time.perf_counter()
            entries[kind].append(PB.rolled_entries(sc, cands, road, config, kind))
            t["forecast"] += t1 - t0
            t[f"roll_{kind}"] += time.perf_counter() - t1
    t0 = time.perf_counter()
    out = {k: PB.stack_entries(scenes, entries[k]) for k in KINDS}
    t["assembly"] += time.perf_counter() - t0
    return out


def reference_fits(pooled: dict, config) -> float:
    """Seconds of the former NumPy Adam fits (tests/reference/irl_ref.py) on the first driver's
    four variant buffers."""
    t0 = time.perf_counter()
    for v in PC.VARIANTS:
        if pooled[v] and pooled[v][0].n_scenes:
            irl_ref.adam_fit(pooled[v][0], P.irl_for(config))
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=os.environ.get("DRIVIRL_DATA",
                                                     str(ROOT.parent / "shared" / "data" / "ngsim")))
    ap.add_argument("--mode", choices=("paper", "clean"), default="paper")
    ap.add_argument("--source", choices=data_names(), default="i80")
    ap.add_argument("--drivers", type=int, default=8, help="number of drivers to time")
    ap.add_argument("--full-period", action="store_true", help="also the tiled full-period file")
    ap.add_argument("--fp-drivers", type=int, default=40, help="drivers per full-period run")
    ap.add_argument("--fp-workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--fp-mode", choices=("paper", "clean"), default="clean",
                    help="mode of the full-period run (drivirl.py train's default: clean)")
    ap.add_argument("--fp-variants", nargs="+", default=["proposed"],
                    help="variants of the full-period run (default: the proposed weights)")
    ap.add_argument("--no-per-driver", action="store_true",
                    help="only the full-period run, not the per-driver figures")
    a = ap.parse_args(argv)
    if a.full_period:
        full_period(a)
    if a.no_per_driver:
        return 0

    sources = [s.pair for s in data_sources(a.data, a.source)]
    config = PC.ProtocolConfig.paper() if a.mode == "paper" else PC.ProtocolConfig.clean()
    print(f"cold start (compile or load every kernel): {cold_start(config):.2f} s; {load()}")
    ev, _ = P.eligible_drivers(sources, config)
    ev = ev[:a.drivers]
    print(f"mode {a.mode}, source {a.source}: timing {len(ev)} drivers; {load()}")
    print(f"{'driver':<14} {'scenes':>6} {'total s':>8}  " + " ".join(f"{s:>14}" for s in STAGES))
    t_all = time.perf_counter()
    pooled = {v: [] for v in PC.VARIANTS}
    rows = []
    for n_d, (si, vid) in enumerate(ev):
        tracks, road = sources[si]
        t = dict.fromkeys(STAGES, 0.0)
        t0 = time.perf_counter()
        train, test = P.driver_split(tracks, road, vid, config)
        t["scenes"] = time.perf_counter() - t0
        tr_full = staged_buffers(train, road, config, t)
        staged_buffers(test, road, config, t)           # the test buffers: timed alike
        if n_d == 0:                      # the pieces are the real build
            ref = PB.build_buffers(train, road, config, KINDS)
            for k in KINDS:
                assert np.array_equal(ref[k].features, tr_full[k].features, equal_nan=True)
                assert np.array_equal(ref[k].fde, tr_full[k].fde, equal_nan=True)
        t0 = time.perf_counter()
        for v in PC.VARIANTS:
            tr = PB.variant_buffer(tr_full[PC.ROLLOUT_KIND[v]], v)
            tr = tr.select(PB.valid_demos(tr, config))
            pooled[v].append(tr)
            if tr.n_scenes:
                w, _ = fit_maxent(tr, P.irl_for(config), driver_id=PC.driver_key(tracks, vid))
                assert isinstance(w, RewardWeights)
        t["fits"] = time.perf_counter() - t0
        if n_d == 0:                      # the former NumPy fits on the same buffers, same run
            fit_ratio = (t["fits"], reference_fits(pooled, config))
        total = sum(t.values())
        rows.append([total] + [t[s] for s in STAGES])
        print(f"{PC.driver_key(tracks, vid):<14} {len(train) + len(test):>6} {total:>8.3f}  "
              + " ".join(f"{t[s]:>14.4f}" for s in STAGES), flush=True)
    t3 = time.perf_counter()
    for v in PC.VARIANTS:
        P.fit_general(pooled[v], config)
    t_gen = time.perf_counter() - t3
    med = np.median(np.array(rows), axis=0)
    if ev:
        print(f"fits of {PC.driver_key(sources[ev[0][0]][0], ev[0][1])}, same run: compiled "
              f"{fit_ratio[0]:.4f} s, former NumPy {fit_ratio[1]:.3f} s "
              f"({fit_ratio[1] / max(fit_ratio[0], 1e-9):.0f}x)")
    print(f"per driver, median: {med[0]:.3f} s = " + " + ".join(
        f"{s} {m:.4f}" for s, m in zip(STAGES, med[1:])))
    print(f"per driver, mean {np.mean([r[0] for r in rows]):.3f} s; general fits (4 variants, "
          f"{sum(b.n_scenes for b in pooled['proposed'])} pooled scenes) {t_gen:.3f} s; "
          f"total {time.perf_counter() - t_all:.1f} s; {load()}")
    return 0


def full_period(a) -> None:
    """All drivers of a full-period-size file on Dask, 1 vs 2 workers (or a measured part)."""
    t0 = time.perf_counter()
    info = build_tiled_file()
    tracks, road = load_tracks(info.path, location="i-80"), load_road(info.road_path)
    t_load = time.perf_counter() - t0
    config = PC.ProtocolConfig.paper() if a.fp_mode == "paper" else PC.ProtocolConfig.clean()
    print(f"cold start (compile or load every kernel, so the workers load them from numba's "
          f"cache): {cold_start(config):.2f} s; {load()}")
    ev, pool = P.eligible_drivers([(tracks, road)], config)
    n_all = len(ev) + len(pool)
    print(f"\nfull-period file: {info.rows} rows, {info.vehicles} vehicles, "
          f"{info.vehicles_per_frame:.0f} vehicles/frame (built/loaded in {t_load:.1f} s); "
          f"mode {a.fp_mode}, variants {' '.join(a.fp_variants)}: {len(ev)} evaluated + "
          f"{len(pool)} pool-only drivers = {n_all}")
    subset = None if a.fp_drivers <= 0 else [PC.driver_key(tracks, v) for _, v in
                                             ev[:a.fp_drivers]]
    n_run = n_all if subset is None else len(subset)
    for w in a.fp_workers:
        t1 = time.perf_counter()
        c0, k0 = cpu_s(resource.RUSAGE_SELF), cpu_s(resource.RUSAGE_CHILDREN)
        run = training.train([(tracks, road)], config, drivers=subset,
                             variants=tuple(a.fp_variants), n_workers=w, progress=False)
        dt = time.perf_counter() - t1
        # the workers are this process's children, waited for when the cluster closes
        here, workers = cpu_s(resource.RUSAGE_SELF) - c0, cpu_s(resource.RUSAGE_CHILDREN) - k0
        ok = len(run.result.rows)            # evaluated drivers with a result row
        tm = run.result.timing
        rest = tm["total_s"] - tm["jobs_s"] - tm["shrink_s"]
        line = (f"  {w} worker(s): {n_run} drivers in {dt:.1f} s ({dt / n_run:.3f} s/driver, "
                f"{ok} evaluated-driver rows, {len(run.result.personalized)} personalized "
                f"weights); cluster start {dt - tm['total_s']:.1f} s, driver jobs "
                f"{tm['jobs_s']:.1f} s, shrinkage (CV + shrunk fits on the workers) "
                f"{tm['shrink_s']:.1f} s, general fits + rows here {rest:.1f} s; CPU: workers "
                f"{workers:.1f} s, this process {here:.1f} s (on {w} idle core(s): about "
                f"workers / {w} + this process = {(workers / w + here) / 60:.1f} min); {load()}")
        if subset is not None:           # the pool-only drivers at an evaluated driver's job
            est = (dt - tm["total_s"] + tm["jobs_s"] / n_run * n_all   # cost: an upper bound
                   + tm["shrink_s"] / n_run * len(ev) + rest)
            line += (f"; EXTRAPOLATED to all {n_all} drivers ({len(ev)} evaluated): "
                     f"{est / 60:.1f} min (measured part: {n_run} evaluated drivers)")
        print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())
