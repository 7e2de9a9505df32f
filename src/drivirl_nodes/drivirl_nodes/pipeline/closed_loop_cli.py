"""``drivirl.py closedloop``: fit the drivers, let each drive its ego's pass, report the metrics.

Per ego (a driver of the protocol with enough scenes): personalized (plain), personalized
(shrunk to the general prior) and general driving weights are fitted on the driver's
*training* scenes by ``pipeline.driving_weights.fit_driving`` (clean mode, extended features,
costs bounded at 0, each personal model's preferred headway; the general fit pools the
selected egos' training scenes; ``train`` writes the same fit to ``<out>/driving/``);
IDM+MOBIL and constant velocity need no fit. Each of the five drivers then drives the ego in
closed loop (``core.closed_loop.simulate``) from the start of the ego's logged pass
(``--start pass``, default) or from its first test scene (``--start test``) to the end of the
pass. Runs of all egos go to Dask through ``pipeline.training.parallel_map`` (one task per
ego, all five drivers; each worker loads a source file once). Results do not depend on the
mapper: every run's randomness comes from its seed and stable ids.
"""
from __future__ import annotations

import argparse
import enum
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from drivirl_nodes.core.closed_loop import (
    ClosedLoopConfig,
    ClosedLoopRun,
    Selection,
    simulate,
    trace_of,
)
from drivirl_nodes.core.closed_loop_drivers import RewardDriver
from drivirl_nodes.core.closed_loop_metrics import compute
from drivirl_nodes.core.drivers import (
    closed_loop_names,
    default_closed_loop_names,
    driver_model,
    make_driver,
)
from drivirl_nodes.core.errors import DataError
from drivirl_nodes.core.feature_registry import named_variants
from drivirl_nodes.core.planner import DrivingConfig
from drivirl_nodes.core.prediction import Prediction
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.safety import SafetyConfig, SafetyMode
from drivirl_nodes.core.smoothing import Smoothing
from drivirl_nodes.core.types import TrackSet
from drivirl_nodes.paths import REPORTS_DIR
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline.cli_guard import guarded_cli
from drivirl_nodes.pipeline.closed_loop_report import summary_paragraph, write_report
from drivirl_nodes.pipeline.driving_weights import DrivingDir, fit_driving, read_driving_weights
from drivirl_nodes.pipeline.outputs import atomic_dir, replaces
from drivirl_nodes.pipeline.personal_validation import ValidationConfig
from drivirl_nodes.pipeline.planner_settings import PlannerSettings
from drivirl_nodes.pipeline.planning import SHRUNK_SUBDIR, VALIDATED_SUBDIR
from drivirl_nodes.pipeline.protocol import gather
from drivirl_nodes.pipeline.protocol_config import driver_key
from drivirl_nodes.pipeline.sources import ALL, SourceSpec, data_names, load_spec, resolve_sources
from drivirl_nodes.pipeline.training import make_driving_config, parallel_map


class StartAt(str, enum.Enum):
    """Where a closed-loop run starts: the ego's first logged frame, or its first test scene."""

    PASS = "pass"
    TEST = "test"


@dataclass(frozen=True)
class EgoJob:
    """One ego's closed-loop runs: its source file, start frame and the drivers to run."""

    key: str
    source: SourceSpec
    ego_id: int
    frame0: int
    drivers: tuple[tuple[str, RewardWeights | None], ...]
    config: ClosedLoopConfig
    driving: DrivingConfig = DrivingConfig()


@dataclass(frozen=True)
class EgoResult:
    """The runs of one ego (one per driver, in the job's order) and their metrics."""

    key: str
    location: str
    ego_id: int
    frame0: int
    runs: tuple[ClosedLoopRun, ...]
    metrics: tuple[dict[str, float], ...]     # the registry's values, one per run
    seconds: float


# ---- the runs ----------------------------------------------------------------------------------
def with_driving(driver, driving: DrivingConfig | None):
    """A reward driver with the CLI's planner stages (``driving``), when it drives with the
    default ones (a model registered with its own, e.g. the oracle, keeps them)."""
    if driving is not None and isinstance(driver, RewardDriver) and \
            driver.driving == DrivingConfig():
        return replace(driver, driving=driving)
    return driver


def run_ego(job: EgoJob) -> EgoResult:
    """Every driver of the job drives the ego once (module level: Dask pickles it)."""
    t0 = time.perf_counter()
    tracks, road = load_spec(job.source).pair
    runs = tuple(simulate(tracks, road, job.ego_id,
                          with_driving(make_driver(n, w, tracks), job.driving), job.config,
                          job.frame0) for n, w in job.drivers)
    metrics = tuple(compute(trace_of(r, road)) for r in runs)
    return EgoResult(job.key, tracks.location, job.ego_id, job.frame0, runs, metrics,
                     time.perf_counter() - t0)


def run_jobs(jobs: Sequence[EgoJob], map_fn: Callable = map) -> list[EgoResult]:
    """All jobs through a mapper (serial ``map`` or ``training.parallel_map``'s)."""
    return list(gather(map_fn(run_ego, list(jobs))))


def pass_start(tracks: TrackSet, ego_id: int) -> int:
    """The frame a ``--start pass`` run starts at: the first with the history its ego state
    estimate needs (``protocol.history_needed``, as the clean protocol's scenes): the ego's
    first logged frame, with causal smoothing the one with the filter's window behind it."""
    frames = tracks.frame[tracks.rows_of(int(ego_id))]
    return int(frames[min(P.history_needed(tracks), len(frames)) - 1])


# ---- fitting the reward drivers --------------------------------------------------------------
@dataclass(frozen=True)
class FittedEgo:
    """An ego with its source file, start frame and fitted weights."""

    key: str
    source: SourceSpec
    ego_id: int
    frame0: int
    weights: dict


def fit_egos(sources: list[tuple[TrackSet, Road]], specs: list[SourceSpec], egos: list | None,
             max_egos: int | None, start: StartAt, seed: int, map_fn: Callable = map,
             min_scenes: int | None = None, variant: str = "extended",
             validated: bool = False) -> list[FittedEgo]:
    """Personalized, shrunk and general driving weights of the selected egos
    (``driving_weights.fit_driving``: the fit ``train`` writes to ``<out>/driving/``), and
    each ego's start frame. ``min_scenes``: scenes an ego needs (every source; default the
    protocol's per-source minimum); ``validated``: also the closed-loop validated model's."""
    fit = fit_driving(sources, make_driving_config(seed, min_scenes), egos, max_egos, variant,
                      map_fn, validation=ValidationConfig() if validated else None)
    out = []
    for r in fit.drivers:
        tracks = sources[r.source][0]
        frame0 = r.test_frame0 if start == StartAt.TEST else pass_start(tracks, r.ego_id)
        w = {"personalized": r.personalized, "shrunk": r.shrunk, "general": fit.general,
             "validated": r.validated}
        out.append(FittedEgo(r.key, specs[r.source], r.ego_id, frame0, w))
    return out


def egos_from_weights(dirw: DrivingDir, sources: list[tuple[TrackSet, Road]],
                      specs: list[SourceSpec], egos: list | None, max_egos: int | None,
                      start: StartAt) -> tuple[list[FittedEgo], list[str]]:
    """The egos a weights directory drives (``--weights``, no fit): ``egos``, else every driver
    with a personal driving file whose key is in the sources (round-robin to ``max_egos``),
    each with the weights read back and its start frame (``--start test``: the first test
    scene of the split its weights were fitted on, from the file). Also the file keys that are
    in none of the sources (not run; said in one line)."""
    files = sorted({k for by_key in dirw.personal.values() for k in by_key})
    chosen, outside = (P.resolve_drivers(sources, egos), []) if egos else \
        P.locate_drivers(sources, files)
    if max_egos:
        chosen = P.round_robin(chosen, max_egos)
    if not chosen:
        some = ", ".join(files[:5]) + (" ..." if len(files) > 5 else "")
        raise DataError(f"no driver of {dirw.path} is in the selected data"
                        + (f" (its drivers: {some})" if files else
                           " (it has no personal driving weights; give --egos)"))
    out = []
    for si, vid in chosen:
        tracks = sources[si][0]
        key = driver_key(tracks, vid)
        frame0 = dirw.test_frame0(key) if start == StartAt.TEST else pass_start(tracks, vid)
        if frame0 is None:
            raise DataError(f"--start test: no file of {dirw.path} says where {key}'s test "
                            "scenes start (test_frame0); use --start pass")
        w = {"personalized": dirw.personal.get("", {}).get(key),
             "shrunk": dirw.personal.get(SHRUNK_SUBDIR, {}).get(key),
             "validated": dirw.personal.get(VALIDATED_SUBDIR, {}).get(key),
             "general": dirw.general}
        out.append(FittedEgo(key, specs[si], int(vid), int(frame0), w))
    return out, outside


def without_weights(fitted: Sequence[FittedEgo], drivers: Sequence[str]) -> list[str]:
    """Egos lacking the weights of a requested reward driver (e.g. no valid training
    demonstration for the personalized fit): they are not run, and the report says so."""
    return [f.key for f in fitted
            if any(driver_model(d).weights_key is not None
                   and f.weights.get(driver_model(d).weights_key) is None for d in drivers)]


def jobs_for(fitted: list[FittedEgo], drivers: Sequence[str], config: ClosedLoopConfig,
             driving: DrivingConfig | None = None) -> list[EgoJob]:
    skip = set(without_weights(fitted, drivers))
    return [EgoJob(f.key, f.source, f.ego_id, f.frame0,
                   tuple((d, f.weights.get(driver_model(d).weights_key)) for d in drivers),
                   config, driving or DrivingConfig())
            for f in fitted if f.key not in skip]


def timelapse_run(results: Sequence[EgoResult], fitted: Sequence[FittedEgo],
                  config: ClosedLoopConfig, driving: DrivingConfig | None = None
                  ) -> ClosedLoopRun | None:
    """The run with the most reacting neighbours (a reward driver's if any), simulated again
    with every step's neighbours recorded: runs are deterministic, so it is the same run."""
    best = None
    for r in results:
        for run in r.runs:
            score = (driver_model(run.driver).needs_weights, len(run.overridden_ids))
            if best is None or score > best[0]:
                best = (score, r, run.driver)
    if best is None:
        return None
    _score, r, name = best
    f = next(f for f in fitted if f.key == r.key)
    tracks, road = load_spec(f.source).pair
    return simulate(tracks, road, r.ego_id, with_driving(
                        make_driver(name, f.weights.get(driver_model(name).weights_key),
                                    tracks), driving),
                    replace(config, record_neighbours=True), r.frame0)


# ---- CLI ---------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """argparse with bad input as one line and exit 2 (no usage dump)."""

    def error(self, message: str):
        print(f"error: {message}", file=sys.stderr, flush=True)
        raise SystemExit(2)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = _Parser(prog="drivirl.py closedloop",
                 description="Closed-loop evaluation: learned and baseline drivers drive the "
                             "ego's pass among reacting neighbours.")
    ap.add_argument("--data", default=None, help="data directory ($DRIVIRL_DATA layout)")
    ap.add_argument("--source", nargs="+", default=[ALL],
                    help=f"{' | '.join(data_names())} (from --data), or any files, directories "
                         "and bags of a registered source kind, several at once")
    ap.add_argument("--location", default=None,
                    help="road of --source files whose name does not say it (us-101, i-80)")
    ap.add_argument("--egos", nargs="*", default=None,
                    help="driver keys '<location>:<id>' or vehicle ids (default: all eligible)")
    ap.add_argument("--max-egos", type=int, default=None, help="at most N egos (round-robin)")
    ap.add_argument("--min-scenes", type=int, default=None,
                    help="scenes an ego needs for the fits, every source (default: the "
                         "protocol's clean minimum, 5 for NGSIM and 3 for CommonRoad)")
    names = closed_loop_names()
    ap.add_argument("--drivers", nargs="+", default=list(default_closed_loop_names()),
                    choices=names, help="closed-loop driver models (core.drivers registry; "
                    "default: all but those on request only, e.g. validated)")
    ap.add_argument("--weights", default=None, metavar="DIR",
                    help="drive with the driving weights of a training run (DIR/driving/, as "
                         "`drivirl.py train` writes them) instead of fitting them; egos: --egos, "
                         "else the drivers with a personal file there")
    ap.add_argument("--name", default="closed_loop", help="reports/<name>/closed_loop.md")
    ap.add_argument("--out", default=None, help="report directory (default reports/<name>)")
    ap.add_argument("--start", choices=[s.value for s in StartAt], default="pass")
    ap.add_argument("--smoothing", choices=[m.value for m in Smoothing],
                    default=Smoothing.CENTRED.value,
                    help="the world's tracks: centred (default; the planner observes the "
                         "world's present state, nothing of its future) or causal (every "
                         "state from the log up to then; a pass starts after the filter's "
                         "window); docs/method.md 2.4")
    ap.add_argument("--selection", choices=[s.value for s in Selection],
                    default="most_probable")
    ap.add_argument("--period-s", type=float, default=1.0)
    ap.add_argument("--max-duration-s", type=float, default=70.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--features", choices=("paper", *named_variants()), default="extended",
                    help="reward features of the learned drivers: the paper's eight plus the "
                         "desired-speed / flow / headway ones (extended, default), the eight, "
                         "or the feature set of a variant a registered feature names")
    ap.add_argument("--prediction", choices=[p.value for p in Prediction], default="idm_mobil",
                    help="how the learned planner predicts the neighbours (oracle: their "
                         "logged future, an upper bound only)")
    ap.add_argument("--safety", choices=[m.value for m in SafetyMode], default="exclude",
                    help="the planner's safety layer before the reward")
    ap.add_argument("--paper-planner", action="store_true",
                    help="the paper's planner: oracle log window, its candidates only, no "
                         "safety layer (overrides --prediction/--safety)")
    ap.add_argument("--workers", type=int, default=2,
                    help="Dask LocalCluster workers (1 = serial)")
    ap.add_argument("--scheduler", default="", help="address of a running Dask scheduler")
    a = ap.parse_args(argv)
    if a.max_egos is not None and a.max_egos < 1:
        ap.error("--max-egos must be >= 1")
    if not (a.period_s > 0 and a.max_duration_s > 0):
        ap.error("--period-s and --max-duration-s must be > 0")
    if a.workers < 1:
        ap.error("--workers must be >= 1")
    if a.min_scenes is not None and a.min_scenes < 2:
        ap.error("--min-scenes must be >= 2 (one training and one test scene)")
    return a


def main(argv: Sequence[str] | None = None) -> int:
    a = parse_args(argv)
    t0 = time.perf_counter()
    resolved = resolve_sources(a.source, a.data, a.location, a.smoothing)
    sources = [s.pair for s in resolved]
    t_load = time.perf_counter() - t0
    # the planner node's and the closed-loop replay's defaults, through the same helper
    cfg = PlannerSettings().closed_loop_config(period_s=a.period_s,
                                               max_duration_s=a.max_duration_s,
                                               selection=a.selection, seed=a.seed)
    driving = DrivingConfig.paper() if a.paper_planner else DrivingConfig(
        prediction=a.prediction, safety=SafetyConfig(mode=a.safety))
    sched = a.scheduler or ("local" if a.workers > 1 else "serial")
    with parallel_map(sched, a.workers, progress=True) as map_fn:
        t1 = time.perf_counter()
        if a.weights:
            fitted, outside = egos_from_weights(read_driving_weights(a.weights), sources,
                                                [s.spec for s in resolved], a.egos,
                                                a.max_egos, StartAt(a.start))
            print(f"[drivirl] {len(fitted)} egos drive with the driving weights of "
                  f"{a.weights} (no fit)" + (f"; {len(outside)} of its drivers are in none "
                                             "of the sources, not run" if outside else ""),
                  flush=True)
        else:
            fitted = fit_egos(sources, [s.spec for s in resolved], a.egos, a.max_egos,
                              StartAt(a.start), a.seed, map_fn, a.min_scenes,
                              "proposed" if a.features == "paper" else a.features,
                              validated="validated" in a.drivers)
        t_fit = time.perf_counter() - t1
        t2 = time.perf_counter()
        results = run_jobs(jobs_for(fitted, a.drivers, cfg, driving), map_fn)
        t_run = time.perf_counter() - t2
    out = Path(a.out) if a.out else REPORTS_DIR / a.name
    timing = {"load_s": t_load, "fit_s": t_fit, "closed_loop_s": t_run, "workers": a.workers,
              "skipped_without_weights": without_weights(fitted, a.drivers)}
    if not results:
        raise DataError("no ego has the weights of every requested reward driver")
    source_of = {f.key: f.source for f in fitted}
    replaced = replaces(out)
    with atomic_dir(out) as tmp:          # the report appears whole or not at all
        path = write_report(results, tmp, cfg, tuple(a.drivers), vars(a), timing,
                            timelapse_run(results, fitted, cfg, driving),
                            road_of=lambda r: load_spec(source_of[r.key]).pair[1])
    path = out / Path(path).name
    print(summary_paragraph(results, tuple(a.drivers), time.perf_counter() - t0))
    print(f"closed-loop report: {path}{replaced}")
    return 0


@guarded_cli("closed loop stopped, no report written")   # the report appears only whole
def cli(argv: Sequence[str] | None = None) -> int:
    """``main`` with bad input (wrong --data, unknown --egos, unreadable data) as one line."""
    return main(argv)


if __name__ == "__main__":
    from drivirl_nodes.pipeline import closed_loop_cli as _cl
    sys.exit(_cl.cli())
