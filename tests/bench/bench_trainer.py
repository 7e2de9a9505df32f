"""Trainer benchmark (a script, not a test): python3 ros2_ws/drivirl.py bench trainer [--mode clean|paper]

Per-driver cost (scene split + feature buffers of all four variants + personalized fits +
evaluation, i.e. one protocol job) and total wall time of training every driver in the data
(the I-80 file: evaluated + pool-only drivers, general fits included), 1 process vs a Dask
LocalCluster on all cores. Checks that both give identical weights.

  --mode clean|paper|both (default both)   --workers N (default: all cores)
  --max-drivers N   only the first N evaluated drivers (no pool-only ones; quick look)
  --scheduler tcp://host:port   the parallel run on a running Dask scheduler instead
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from drivirl_nodes.pipeline import (
    datasets,
    protocol,
    training,
)
from drivirl_nodes.pipeline.sources import load_source


def weights_of(result) -> dict:
    out = {("general", v): w.weights for v, w in result.general.items()}
    out.update({(d, v): w.weights for d, ws in result.personalized.items() for v, w in ws.items()})
    return out


def bench(mode: str, sources, workers: int, max_drivers: int | None,
          scheduler: str = "local") -> None:
    cfg = training.make_config(mode)
    drivers = None
    if max_drivers:
        ev, _ = protocol.eligible_drivers(sources, cfg)
        drivers = [vid for _, vid in ev[:max_drivers]]
    res = {}
    par = f"Dask {workers} workers" if scheduler == "local" else f"Dask {scheduler}"
    for label, sched, n in (("1 process", "serial", 1), (par, scheduler, workers)):
        t0 = time.perf_counter()
        run = training.train(sources, cfg, drivers, scheduler=sched, n_workers=n, progress=False)
        wall = time.perf_counter() - t0
        tm = run.result.timing
        res[label] = run
        print(f"  {label:16s} wall {wall:7.1f} s | jobs {tm['n_jobs']} "
              f"({tm['n_eval_drivers']} evaluated, {tm['n_pool_drivers']} pool-only) | per-driver job "
              f"{tm['job_seconds_sum'] / max(tm['n_jobs'], 1):.2f} s mean (sum {tm['job_seconds_sum']:.1f} s) "
              f"| after jobs (general fits, tables) {tm['total_s'] - tm['jobs_s']:.1f} s", flush=True)
    a, b = (weights_of(r.result) for r in res.values())
    same = set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)
    print(f"  identical weights (serial vs Dask): {same}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=("clean", "paper", "both"), default="both")
    ap.add_argument("--workers", type=int, default=training.available_cores())
    ap.add_argument("--max-drivers", type=int, default=None)
    ap.add_argument("--scheduler", default="local",
                    help="local (a LocalCluster of --workers) or a scheduler tcp://host:port")
    a = ap.parse_args()
    root = datasets.data_dir()
    if root is None:
        sys.exit("set DRIVIRL_DATA to the shared data directory")
    src = load_source(datasets.i80_file(root))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
          f"({training.available_cores()} available); data: {src.label}, "
          f"{len(src.tracks.vehicle_ids())} vehicles")
    for mode in (("clean", "paper") if a.mode == "both" else (a.mode,)):
        print(f"\nmode {mode}:")
        bench(mode, [(src.tracks, src.road)], a.workers, a.max_drivers, a.scheduler)


if __name__ == "__main__":
    main()
