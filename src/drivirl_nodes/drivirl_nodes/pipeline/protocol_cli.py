"""``drivirl.py protocol``: the paper's protocol from source files or bags, tables printed.

    python3 ros2_ws/drivirl.py protocol --data DIR [--mode paper|clean] [--workers N]
    python3 ros2_ws/drivirl.py protocol --source FILE --location us-101
    python3 ros2_ws/drivirl.py protocol --calibrate-mobil --data DIR
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from drivirl_nodes.core.baselines import calibrated_mobil
from drivirl_nodes.core.reward import save_weights
from drivirl_nodes.core.smoothing import Smoothing
from drivirl_nodes.pipeline import learning_curve as lc
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_config as PC
from drivirl_nodes.pipeline.baseline_eval import calibrate, calibration_grid
from drivirl_nodes.pipeline.cli_guard import guarded_cli
from drivirl_nodes.pipeline.cluster import parallel_map
from drivirl_nodes.pipeline.population_report import population_report
from drivirl_nodes.pipeline.protocol import eligible_drivers, round_robin, run_protocol
from drivirl_nodes.pipeline.protocol_config import (
    VARIANTS,
    ProtocolConfig,
    all_variants,
    driver_key,
)
from drivirl_nodes.pipeline.sources import (
    ALL,
    data_names,
    data_sources,
    resolve_sources,
    source_group,
)
from drivirl_nodes.pipeline.tables import format_tables


def main(argv: Sequence[str] | None = None) -> int:
    """python -m drivirl_nodes.pipeline.protocol --data DIR [--mode paper|clean] ... (prints tables)."""
    ap = argparse.ArgumentParser(prog="python -m drivirl_nodes.pipeline.protocol",
                                 description="Run the paper's IRL protocol on real data.")
    ap.add_argument("--data", default=None, help="data directory ($DRIVIRL_DATA layout)")
    ap.add_argument("--mode", choices=("paper", "clean"), default="clean")
    ap.add_argument("--source", nargs="+", default=[ALL],
                    help=f"{' | '.join(data_names())} (from --data), or any files, directories "
                         "and bags of a registered source kind, several at once")
    ap.add_argument("--smoothing", choices=[m.value for m in Smoothing], default=None,
                    help="state filter: causal (default in clean mode: nothing at t0 from the "
                         "future) or centred (the reference's, default in paper mode)")
    ap.add_argument("--location", default=None,
                    help="road of --source files whose name does not say it (us-101, i-80)")
    ap.add_argument("--drivers", nargs="*", default=None,
                    help="driver keys '<location>:<id>' or vehicle ids (default: all eligible)")
    ap.add_argument("--min-scenes", type=int, default=None,
                    help="minimum scenes per evaluated driver, all sources (default: per source)")
    ap.add_argument("--max-drivers", type=int, default=None,
                    help="evaluate at most N drivers (round-robin over sources, no pool-only)")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=all_variants(),
                    help="default: the paper's four; 'extended' adds the driving feature set "
                         "(and any variant a registered feature names)")
    ap.add_argument("--workers", type=int, default=1,
                    help="Dask LocalCluster worker processes for the driver jobs (1 = serial)")
    ap.add_argument("--scheduler", default="", help="address of a running Dask scheduler")
    ap.add_argument("--cache-dir", default=None, help="feature buffer cache directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write tables.md, rows.csv and weights here")
    ap.add_argument("--types", action="store_true",
                    help="also the population model: driver types, each driver's posterior "
                         "with forgetting, against general per source")
    ap.add_argument("--online", action="store_true",
                    help="--types and the online evaluation: HL of window k+1 with the "
                         "weights from windows 1..k, against general")
    ap.add_argument("--calibrate-mobil", action="store_true",
                    help="only print the MOBIL calibration grid on the clean training windows")
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--calibrate-mobil" in argv:
        argv.remove("--calibrate-mobil")
        return calibrate_mobil_main(argv)
    a = ap.parse_args(argv)

    t0 = time.perf_counter()
    smoothing = a.smoothing or ("centred" if a.mode == "paper" else "causal")
    sources = [s.pair for s in resolve_sources(a.source, a.data, a.location, smoothing)]
    t_load = time.perf_counter() - t0
    kw: dict[str, Any] = {"seed": a.seed}
    if a.min_scenes is not None:
        kw.update(min_scenes=a.min_scenes, min_scenes_short=a.min_scenes)
    config = (ProtocolConfig.paper if a.mode == "paper" else ProtocolConfig.clean)(**kw)
    config = replace(config, irl=replace(config.irl, seed=a.seed))
    drivers = a.drivers
    if drivers is None and a.max_drivers is not None:
        ev, _ = eligible_drivers(sources, config)
        drivers = [driver_key(sources[si][0], vid) for si, vid in round_robin(ev, a.max_drivers)]

    if a.workers > 1 or a.scheduler:
        # Parallel drivers on Dask distributed (a LocalCluster, or a running scheduler);
        # imported here so the core itself stays free of the engine.
        with parallel_map(a.scheduler or "local", a.workers, progress=True) as map_fn:
            res = run_protocol(sources, config, drivers, a.variants, map_fn=map_fn,
                               cache_dir=a.cache_dir)
            n_workers = map_fn.n_workers
    else:
        res = run_protocol(sources, config, drivers, a.variants, cache_dir=a.cache_dir)
        n_workers = 1
    curve = lc.learning_curve(res)
    text = format_tables(res) + "\n" + lc.format_curve(curve, f"{config.mode} mode")
    tm = res.timing
    text += (f"\nTiming: load {t_load:.1f} s, protocol {tm['total_s']:.1f} s "
             f"({tm['n_eval_drivers']} evaluated + {tm['n_pool_drivers']} pool-only drivers, "
             f"{n_workers} worker(s), per-driver job time summed {tm['job_seconds_sum']:.1f} s).\n")
    if a.types or a.online:
        text += "\n" + population_report(res, sources, online=a.online, cache_dir=a.cache_dir,
                                          out_dir=a.out)
    print(text)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "tables.md").write_text(text)
        if curve:
            lc.plot_curve(curve, out / "learning_curve.png", f"{config.mode} mode")
        res.rows.to_csv(out / "rows.csv", index=False)
        for v, w in res.general.items():
            save_weights(w, out / "weights" / v / "general.yaml")
        for d, ws in res.personalized.items():
            for v, w in ws.items():
                save_weights(w, out / "weights" / v / f"{d.replace(':', '_')}.yaml")
    return 0


@guarded_cli("protocol stopped, nothing written")     # --out is written only at the end
def cli(argv: list[str] | None = None) -> int:
    """``main`` with bad input (wrong --data, unknown --drivers, unreadable data) as one line."""
    return main(argv)


def calibrate_mobil_main(argv: Sequence[str] | None = None) -> int:
    """Print the calibration grid on the clean protocol's training windows (never test)."""
    ap = argparse.ArgumentParser(description="Calibrate MOBIL's keep-lane bias on training "
                                 "windows (clean protocol split) of I-80 and CommonRoad.")
    ap.add_argument("--data", required=True)
    ap.add_argument("--biases", type=float, nargs="+",
                    default=[0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.5, 2.0, 3.0])
    ap.add_argument("--right-biases", type=float, nargs="+", default=[0.0, 0.3])
    a = ap.parse_args(argv)
    sources = [s.pair for s in data_sources(a.data)]
    config = PC.ProtocolConfig.clean()
    ev, _ = P.eligible_drivers(sources, config)
    train = [(s, sources[si][1]) for si, vid in ev
             for s in P.driver_split(sources[si][0], sources[si][1], vid, config)[0]]
    base = replace(calibrated_mobil(), keep_lane_bias=0.0, keep_right_bias=0.0)
    grid = calibration_grid(base, a.biases, a.right_biases)
    step = P.baseline_step(config)
    by_src: dict[str, list] = {}
    for s, r in train:
        by_src.setdefault(source_group(s.location), []).append((s, r))
    print(f"training windows: {len(train)} "
          + ", ".join(f"{k} {len(v)}" for k, v in sorted(by_src.items())))
    df = calibrate(train, grid, step)
    print(df.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    best = df.iloc[0]
    for k, v in sorted(by_src.items()):
        m = replace(base, keep_lane_bias=best.keep_lane_bias,
                    keep_right_bias=best.keep_right_bias)
        one = calibrate(v, [m], step).iloc[0]
        print(f"{k}: chosen setting rate {one.rate:.3f} vs human {one.human_rate:.3f}, "
              f"train FDE {one.fde_mean:.3f} m")
    print(f"chosen: keep_lane_bias {best.keep_lane_bias}, keep_right_bias "
          f"{best.keep_right_bias} (rate {best.rate:.3f} vs human {best.human_rate:.3f})")
    return 0




if __name__ == "__main__":
    # run the package module (not __main__) so Dask workers can unpickle its functions
    from drivirl_nodes.pipeline import protocol_cli as _cli
    sys.exit(_cli.cli())
