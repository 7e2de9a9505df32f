#!/usr/bin/env python3
"""Evaluation report on held-out scenes: reports/<name>/report.md + PNG figures + metrics.json.

    python3 ros2_ws/drivirl.py report --bag bags/mybag --name mybag
    python3 ros2_ws/drivirl.py report --data $DRIVIRL_DATA --name i80 --modes clean paper

Sources: recorded bags (tracks from /traffic, road from /road) and/or source files read
directly. For each protocol mode (clean, paper) the protocol is run (personalized, general and
the ablations, drivers on Dask), and the report gives Fig. 7(b), Tables 1-3 beside the paper's
numbers, training curves, the HL box plot and candidate plots for a few drivers.
Run through ros2_ws/drivirl.py, which provides the environment.
"""
from __future__ import annotations

import argparse
import sys
from datetime import datetime
from pathlib import Path

from drivirl_nodes.pipeline import report, training
from drivirl_nodes.pipeline.cli_guard import CliGuard
from drivirl_nodes.pipeline.outputs import atomic_dir, replaces
from drivirl_nodes.ros import launch


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="drivirl.py report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", action="append", default=[], help="a recorded bag (repeatable)")
    ap.add_argument("--data", action="append", default=[], help="a source file/dir read directly")
    ap.add_argument("--name", default="", help="report name: reports/<name>/ (default report_<date>)")
    ap.add_argument("--out", default="", help="report directory (overrides reports/<name>)")
    ap.add_argument("--location", default="")
    ap.add_argument("--modes", nargs="+", default=["clean", "paper"], choices=("clean", "paper"))
    ap.add_argument("--drivers", nargs="*", default=[])
    ap.add_argument("--min-scenes", type=int, default=0)
    ap.add_argument("--variants", nargs="*", default=[])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-train", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=0)
    ap.add_argument("--scheduler", default="local")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--cache-dir", default="")
    ap.add_argument("--weights-out", default="", help="also write the weights here (<mode>/...)")
    ap.add_argument("--force", action="store_true",
                    help="replace weights files already in --weights-out")
    ap.add_argument("--candidate-drivers", type=int, default=3)
    ap.add_argument("--allow-gaps", action="store_true",
                    help="use bags that lost or duplicated /traffic frames")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


def main(argv: list[str]) -> int:
    a = parse(argv)
    name = a.name or datetime.now().strftime("report_%Y%m%d_%H%M%S")
    out = Path(a.out or launch.ROOT / "reports" / name)
    with CliGuard("stopped; no report or weights written") as cmd:
        cmd.stage = "loading the sources"
        wdirs = {mode: launch.weights_out_dir(f"{a.weights_out}/{mode}", name, a.force)
                 for mode in a.modes} if a.weights_out else {}
        sources, labels = training.load_sources(a.bag, a.data, a.location or None,
                                                allow_gaps=a.allow_gaps)
        runs = {}
        for mode in a.modes:
            cmd.stage = f"training ({mode} mode)"
            runs[mode], cfg = training.train_cli(sources, labels, mode, a)
            if mode in wdirs:
                with atomic_dir(wdirs[mode], keep_existing=True) as tmp:
                    training.write_weights(runs[mode].result, tmp,
                                           training.run_summary(runs[mode], cfg))
        cmd.stage = "writing the report"
        replaced = replaces(out)
        with atomic_dir(out) as tmp:             # the report appears whole or not at all
            path = report.write_report(runs, tmp, name, "drivirl.py report " + " ".join(argv),
                                       a.candidate_drivers)
        path = out / Path(path).name
        for mode, run in runs.items():
            f7 = run.result.tables.get("fig7") if run.result.tables else None
            if f7 is not None and len(f7):
                print(f"[drivirl] {mode}: human likeness on held-out scenes [m] (Fig. 7):\n"
                      + f7.to_string(index=False, float_format=lambda v: f"{v:.3f}"), flush=True)
        n = {m: len(r.result.personalized) for m, r in runs.items()}
        print(f"[drivirl] report of {len(sources)} source(s) ({'; '.join(labels)}), "
              f"{', '.join(f'{m} mode {k} drivers' for m, k in n.items())}: {path}{replaced}",
              flush=True)
        return 0
    return cmd.exit_code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
