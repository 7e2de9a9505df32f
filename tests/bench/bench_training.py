"""Training benchmark (a script, not a test): python3 ros2_ws/drivirl.py bench training

Per driver: buffer build (sample + roll out the candidates and the human polynomial for every
train/test scene, in each rollout kind: proposed, no_reactive (both the compiled environment
model) and forecast (the IDM/MOBIL forecaster, not compiled yet, + the environment model)) and
the max-ent fits (4 variants); then the general fit on the pooled buffers. Prints seconds per
driver, split by rollout kind, and the total. Needs the real data ($DRIVIRL_DATA).

--full-period: a full-period-size file (tests/bench/tiled_ngsim.py: the I-80 minute at 10 Hz,
tiled to 15 min x 4 lane copies, ~1.2 M rows) trained with ``pipeline.training.train`` on a
Dask LocalCluster with 1 and with 2 workers: ``--fp-drivers`` evaluated drivers (0 = all, with
the pool-only drivers) per run; with a subset, the time for all drivers is extrapolated
(labelled as such).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

from drivirl_nodes.core.reward import RewardWeights  # noqa: E402
from drivirl_nodes.pipeline import protocol as P  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=os.environ.get("DRIVIRL_DATA",
                                                     str(ROOT.parent / "shared" / "data" / "ngsim")))
    ap.add_argument("--mode", choices=("paper", "clean"), default="paper")
    ap.add_argument("--source", choices=("i80", "commonroad", "all"), default="i80")
    ap.add_argument("--drivers", type=int, default=5, help="number of drivers to time")
    ap.add_argument("--full-period", action="store_true", help="also the tiled full-period file")
    ap.add_argument("--fp-drivers", type=int, default=40, help="drivers per full-period run")
    ap.add_argument("--fp-workers", type=int, nargs="+", default=[1, 2])
    a = ap.parse_args(argv)
    if a.full_period:
        full_period(a)

    from drivirl_nodes.pipeline.protocol_cli import load_sources
    sources = load_sources(a.data, a.source)
    config = P.ProtocolConfig.paper() if a.mode == "paper" else P.ProtocolConfig.clean()
    ev, _ = P.eligible_drivers(sources, config)
    ev = ev[:a.drivers]
    print(f"mode {a.mode}, source {a.source}: timing {len(ev)} drivers")
    print(f"{'driver':<28} {'scenes':>6} {'buffers s':>10} {'fits s':>8} {'s/scene':>8}   "
          f"buffers by kind: proposed / no_reactive / forecast [s]")
    t_all = time.perf_counter()
    pooled = {v: [] for v in P.VARIANTS}
    per_driver, kinds_all = [], []
    for si, vid in ev:
        tracks, road = sources[si]
        t0 = time.perf_counter()
        train, test = P.driver_split(tracks, road, vid, config)
        bufs, t_kind = {}, {}
        for kind in ("proposed", "no_reactive", "forecast"):
            tk = time.perf_counter()
            tr = P.build_buffer(train, road, config, kind)
            bufs[kind] = (tr.select(P.valid_demos(tr, config)),
                          P.build_buffer(test, road, config, kind))
            t_kind[kind] = time.perf_counter() - tk
        t1 = time.perf_counter()
        for v in P.VARIANTS:
            tr = bufs[P.ROLLOUT_KIND[v]][0].select_features(P._variant_names(v))
            pooled[v].append(tr)
            if tr.n_scenes:
                w, _ = P.fit_maxent(tr, config.irl, driver_id=P.driver_key(tracks, vid))
                assert isinstance(w, RewardWeights)
        t2 = time.perf_counter()
        n = len(train) + len(test)
        per_driver.append(t2 - t0)
        print(f"{P.driver_key(tracks, vid):<28} {n:>6} {t1 - t0:>10.2f} {t2 - t1:>8.3f} "
              f"{(t1 - t0) / max(n, 1):>8.3f}   " + " / ".join(f"{t_kind[k]:.3f}" for k in t_kind))
        kinds_all.append([t_kind[k] for k in t_kind] + [t2 - t1])
    t3 = time.perf_counter()
    for v in P.VARIANTS:
        P.fit_general(pooled[v], config)
    t_gen = time.perf_counter() - t3
    total = time.perf_counter() - t_all
    print(f"per driver (buffers + fits): mean {np.mean(per_driver):.2f} s, "
          f"median {np.median(per_driver):.2f} s; general fits {t_gen:.2f} s; total {total:.1f} s")
    med = np.median(np.array(kinds_all), axis=0)
    print(f"per driver, median: proposed {med[0]:.3f} s + no_reactive {med[1]:.3f} s "
          f"(the compiled environment model) + forecast {med[2]:.3f} s (forecaster + model) "
          f"+ fits {med[3]:.3f} s")
    return 0


def full_period(a) -> None:
    """All drivers of a full-period-size file on Dask, 1 vs 2 workers (or a measured part)."""
    sys.path.insert(0, str(ROOT))
    from drivirl_nodes.core.road import load_road
    from drivirl_nodes.core.tracks import load_tracks
    from drivirl_nodes.pipeline import training
    from tests.bench.tiled_ngsim import build_tiled_file
    t0 = time.perf_counter()
    info = build_tiled_file()
    tracks, road = load_tracks(info.path, location="i-80"), load_road(info.road_path)
    t_load = time.perf_counter() - t0
    config = P.ProtocolConfig.paper() if a.mode == "paper" else P.ProtocolConfig.clean()
    ev, pool = P.eligible_drivers([(tracks, road)], config)
    n_all = len(ev) + len(pool)
    print(f"\nfull-period file: {info.rows} rows, {info.vehicles} vehicles, "
          f"{info.vehicles_per_frame:.0f} vehicles/frame (built/loaded in {t_load:.1f} s); "
          f"mode {a.mode}: {len(ev)} evaluated + {len(pool)} pool-only drivers = {n_all}")
    subset = None if a.fp_drivers <= 0 else [P.driver_key(tracks, v) for _, v in
                                             ev[:a.fp_drivers]]
    n_run = n_all if subset is None else len(subset)
    for w in a.fp_workers:
        t1 = time.perf_counter()
        run = training.train([(tracks, road)], config, drivers=subset, n_workers=w,
                             progress=False)
        dt = time.perf_counter() - t1
        ok = len(run.result.rows)            # evaluated drivers with a result row
        line = (f"  {w} worker(s): {n_run} drivers in {dt:.1f} s ({dt / n_run:.3f} s/driver, "
                f"{ok} evaluated-driver rows)")
        if subset is not None:
            line += (f"; EXTRAPOLATED to all {n_all} drivers: {dt / n_run * n_all / 60:.1f} min "
                     f"(measured part: {n_run} drivers)")
        print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())
