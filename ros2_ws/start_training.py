#!/usr/bin/env python3
"""Learn reward weights offline from recorded bags (and optionally record them first + report).

    python3 ros2_ws/drivirl.py train --bag bags/mybag [--bag ...] [--mode clean|paper]
    python3 ros2_ws/drivirl.py train --data $DRIVIRL_DATA --name i80    # record + train + report
    python3 ros2_ws/drivirl.py train --bag bags/mybag --publish                # as a node: latched /reward_weights

Tracks and scenes are rebuilt from the bag's /traffic alone (road from its latched /road), the
drivers are selected (--drivers ids, or all with at least --min-scenes scenes), and the
personalized weights per driver, the general weights and the ablations are fitted, the drivers
in parallel on Dask (--scheduler local = a LocalCluster on all cores; serial; or a scheduler
address tcp://host:8786). Weights go to --out (default runs/<name>/weights; a directory that
holds weights already, e.g. config/weights, only with --force): <driver>.yaml, general.yaml,
and <variant>/ for the ablations (the paper's protocol), and driving/ (unless --no-driving):
the weights the closed-loop planner drives with (clean mode, extended features, costs bounded
at 0, each driver's preferred headway; the fit `closedloop` evaluates), which
`online --closed-loop --weights <out>` picks. The headline numbers are printed at the end.
With --data the source is first replayed and recorded into bags/<name> (real DDS, the
recorder node), then trained from that bag, and the evaluation report is written to
reports/<name>/ (--report-modes, default both).
Run through ros2_ws/drivirl.py, which provides the environment.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from datetime import datetime
from pathlib import Path

from drivirl_nodes.core.errors import DrivirlError
from drivirl_nodes.io import bagio
from drivirl_nodes.pipeline import report, sources, training
from drivirl_nodes.pipeline.cli_guard import CliGuard
from drivirl_nodes.pipeline.outputs import atomic_dir, replaces
from drivirl_nodes.ros import launch


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="drivirl.py train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", action="append", default=[], help="a recorded bag (repeatable)")
    ap.add_argument("--data", action="append", default=[],
                    help="record this source into a bag first, then train from the bag, then report")
    ap.add_argument("--name", default="", help="bag/report name (default train_<date>)")
    ap.add_argument("--location", default="", help="road override (default: the bag's /road)")
    ap.add_argument("--mode", choices=("clean", "paper"), default="clean")
    ap.add_argument("--drivers", nargs="*", default=[], help="vehicle ids (default: all with --min-scenes)")
    ap.add_argument("--min-scenes", type=int, default=0, help="0 = the mode's default (clean 5, paper 10)")
    ap.add_argument("--variants", nargs="*", default=[])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-train", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=0)
    ap.add_argument("--out", default="", help="weights directory (default runs/<name>/weights; "
                    "the planner reads it with `online --weights DIR`)")
    ap.add_argument("--force", action="store_true",
                    help="replace the weights files already in --out (e.g. config/weights) and, "
                         "with --data, an existing bags/<name> (once the new one is recorded)")
    ap.add_argument("--scheduler", default="local", help="local | serial | tcp://host:8786")
    ap.add_argument("--workers", type=int, default=0, help="LocalCluster workers (0 = all cores)")
    ap.add_argument("--cache-dir", default="")
    ap.add_argument("--publish", action="store_true",
                    help="run as the trainer node: publish latched /reward_weights until Ctrl-C")
    ap.add_argument("--report-modes", nargs="*", default=["clean", "paper"],
                    help="modes of the report written after --data (none: no report)")
    ap.add_argument("--allow-gaps", action="store_true",
                    help="train on --bag bags that lost or duplicated /traffic frames")
    ap.add_argument("--driving", action=argparse.BooleanOptionalAction, default=True,
                    help="also fit the driving weights into <out>/driving/ (default; "
                         "--no-driving: the paper's weights only)")
    ap.add_argument("--validated", action="store_true",
                    help="also the closed-loop validated personal model, driving/validated/ "
                         "(about as long again as the driving fit)")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


def check_source(source: str) -> None:
    """Read ``source`` as the replay node will (its default parameters), so a missing,
    unreadable or malformed one is the reader's one line (exit 2) before the recorder and
    replay processes start (~3 s of CPU and wall for nothing); a good one is read again by
    the replay node (the I-80 minute: ~0.1 s)."""
    sources.load_source(source)


def record(source: str, final: Path, tmp: Path, force: bool) -> Path:
    """Replay ``source`` and record it (two node processes over DDS) under the temporary name
    ``tmp``; only a complete recording becomes ``final`` (an old bag of that name is replaced
    only then, and only with ``force``: a bag another run made under that name meanwhile is
    never replaced). A failed or interrupted one is removed: no empty or partial bag stays."""
    try:
        rec = launch.start("recorder", {"bag_name": tmp.name, "bags_dir": str(tmp.parent),
                                        "metadata": [f"drivirl.source={source}"]},
                           stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        try:
            rep = subprocess.run(launch.node_command("replay", {
                "source": str(source), "rate": 0.0, "wait_for_subscribers": 1,
                "markers_hz": 2.0}), capture_output=True, text=True, timeout=600,
                start_new_session=True)
        finally:
            launch.stop([rec])
        if rep.returncode != 0:
            last = (rep.stderr.strip().splitlines() or [f"exit code {rep.returncode}"])[-1]
            raise DrivirlError(f"replay of {source} failed: {last.removeprefix('error: ')}")
        info = bagio.read_traffic(tmp).integrity
        print(f"[drivirl] recorded {source} -> {final}: {info.summary()}", flush=True)
        if info.lossy or not info.recorded or info.published is None:
            what = info.summary() if info.lossy else "the recorder's counts are missing"
            raise DrivirlError(f"recording of {source} is not complete ({what}); not training "
                               f"on it{'' if not final.exists() else f', {final} left as it was'}")
        return launch.finish_bag(tmp, final, force)
    except BaseException:
        launch.drop_bag(tmp, final)
        raise


def headline(run, out: str) -> None:
    """The numbers a user wants at the end: human likeness on the test scenes (Fig. 7)."""
    f7 = run.result.tables.get("fig7") if run.result.tables else None
    if f7 is not None and len(f7):
        print("[drivirl] human likeness on held-out scenes [m] (Fig. 7):\n"
              + f7.to_string(index=False, float_format=lambda v: f"{v:.3f}"), flush=True)
    print(f"[drivirl] plan with them: python3 ros2_ws/drivirl.py online --weights {out} "
          f"--ego ID", flush=True)
    if run.driving is not None:
        print(f"[drivirl] drive with them: python3 ros2_ws/drivirl.py online --closed-loop "
              f"--weights {out} --ego ID ({len(run.driving.drivers)} drivers' driving weights "
              f"in {out}/driving, {run.driving_seconds:.1f} s)", flush=True)


def main(argv: list[str]) -> int:
    argv = launch.split_ros_args(argv)
    a = parse(argv)
    name = a.name or datetime.now().strftime("train_%Y%m%d_%H%M%S")
    with CliGuard("stopped; nothing half-written left (no new bag, weights or report)") as cmd:
        cmd.stage = "starting"
        targets = [launch.bag_target("", name if i == 0 else f"{name}_{i}", a.force,
                                     always_temp=True) for i in range(len(a.data))]
        out = str(launch.weights_out_dir(a.out, name, a.force))
        bags = list(a.bag)
        for src in a.data:
            cmd.stage = f"reading {src}"
            check_source(src)
        for src, (final, tmp) in zip(a.data, targets):
            cmd.stage = f"recording {src}"
            bags.append(record(src, final, tmp, a.force))
        if not bags:
            print("error: give --bag (recorded bags) or --data (record first)", file=sys.stderr)
            return 2
        if a.publish:
            proc = launch.start("trainer", {
                "bags": [str(b) for b in bags], "location": a.location,
                "drivers": [str(d) for d in a.drivers] or [""], "min_scenes": a.min_scenes,
                "mode": a.mode, "variants": a.variants or [""], "seed": a.seed,
                "n_train": a.n_train, "epochs": a.epochs, "out_dir": out,
                "scheduler": a.scheduler, "n_workers": a.workers, "cache_dir": a.cache_dir,
                "linger_s": -1.0, "progress": not a.no_progress, "driving": a.driving,
                "validated": a.validated})
            with CliGuard("trainer stopped", newline=False) as node:
                try:
                    return proc.wait()
                finally:
                    launch.stop([proc])
            return node.exit_code
        cmd.stage = "loading the bags"
        sources, labels = training.load_sources(bags, (), a.location or None,
                                                allow_gaps=a.allow_gaps)
        cmd.stage = f"training ({a.mode} mode)"
        run, config = training.train_cli(sources, labels, a.mode, a, driving=a.driving,
                                             validated=a.validated)
        cmd.stage = f"writing the weights to {out}"
        with atomic_dir(out, keep_existing=True) as tmp:     # appears whole or not at all
            paths = training.write_run(run, tmp, training.run_summary(run, config))
        kinds = "personalized, general, ablations" + (", driving" if run.driving else "")
        summary = (f"[drivirl] {len(run.result.personalized)} drivers, {a.mode} mode, "
                   f"{run.seconds:.1f} s on {run.n_workers} worker(s); {len(paths)} weights "
                   f"files ({kinds}) in {out}, trained from "
                   f"{', '.join(str(b) for b in bags)}")
        headline(run, out)
        if a.data and a.report_modes:
            runs = {}
            for mode in a.report_modes:
                cmd.stage = f"training for the report ({mode} mode)"
                runs[mode] = run if mode == a.mode else training.train_cli(sources, labels, mode, a)[0]
            cmd.stage = "writing the report"
            final = launch.ROOT / "reports" / name
            replaced = replaces(final)
            with atomic_dir(final) as tmp:
                path = report.write_report(runs, tmp, name, "drivirl.py train " + " ".join(argv))
            path = final / Path(path).name
            summary += f"; report {path}{replaced}"
        print(summary, flush=True)
        return 0
    return cmd.exit_code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
