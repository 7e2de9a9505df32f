"""Offline training orchestration (no rclpy node): bags/files -> TrackSet + Road -> protocol ->
weights files. Used by the trainer node, ``ros2_ws/start_training.py`` and the report.

- ``load_sources(bags, data)``: bags (``pipeline.bag_source.load_bag``) and source files of any
  registered kind (``pipeline.sources``), a recording given twice used once.
- ``train(sources, config, ...)``: ``pipeline.protocol.run_protocol`` with the drivers mapped
  by ``pipeline.cluster.parallel_map`` (a ``LocalCluster`` on the available cores by default, a
  running scheduler by address, or ``'serial'``), with a tqdm progress bar over drivers. Each
  driver's fit is a pure function of (tracks, road, driver, config), so the parallel result
  equals the serial one.
- ``write_weights(result, out_dir)``: ``<out>/<driver>.yaml`` + ``<out>/general.yaml`` (proposed
  variant) and ``<out>/<variant>/...`` for the ablations (``core.reward.save_weights``).
- ``train(..., driving=make_driving_config(seed, ...))`` also fits the driving weights
  (``pipeline.driving_weights``: the fit ``closedloop`` evaluates; clean mode, extended
  features, costs bounded at 0, preferred headways) on the same mapper after the protocol;
  ``write_run`` writes them to ``<out>/driving/`` beside the paper's files, which stay as
  ``write_weights`` writes them.
- ``published_weights(paths, out_dir)``: what the trainer node latches on /reward_weights, the
  files of the run as written: the driving weights (own, shrunk marked ``personal_model:
  shrunk``, general), then the paper's (own, general last).
"""
from __future__ import annotations

import pickle
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.core.reward import RewardWeights, load_weights, save_weights
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.types import TrackSet
from drivirl_nodes.pipeline import protocol, protocol_config
from drivirl_nodes.pipeline.bag_source import CLOSED_LOOP_BAG_KEY, BagData, load_bag  # noqa: F401 (API)
from drivirl_nodes.pipeline.cluster import available_cores, parallel_map  # noqa: F401 (API)
from drivirl_nodes.pipeline.driving_weights import (
    DrivingFit,
    driving_config,
    fit_driving,
    write_driving_weights,
)
from drivirl_nodes.pipeline.personal_validation import ValidationConfig
from drivirl_nodes.pipeline.planning import (
    DRIVING_SUBDIR,
    PERSONAL_MODEL_KEY,
    SHRUNK_MODEL,
    SHRUNK_SUBDIR,
    VALIDATED_SUBDIR,
)
from drivirl_nodes.pipeline.protocol import ProtocolResult
from drivirl_nodes.pipeline.protocol_config import ProtocolConfig
from drivirl_nodes.pipeline.results import DriverJobResult
from drivirl_nodes.pipeline.sources import load_source


# ---- sources ---------------------------------------------------------------------------------
def load_sources(bags: Sequence[str | Path] = (), data: Sequence[str | Path] = (),
                 location: str | None = None, allow_gaps: bool = False,
                 ) -> tuple[list[tuple[TrackSet, Road]], list[str]]:
    """(sources, labels) from bags and/or source files (``pipeline.sources.load_source``).

    Bags holding the same recording (same location, time base and frames) are used once;
    bags whose frames of one source overlap otherwise are refused (DataError, one line)."""
    out, labels = [], []
    seen: dict[tuple, Path] = {}
    for b in bags:
        bd = load_bag(b, location, allow_gaps=allow_gaps)
        if _duplicate_bag(bd, seen):
            continue
        out.append(bd.source)
        labels.append(f"bag {bd.path}" + (" (truncated, recovered)" if bd.truncated else "")
                      + f"; road from {bd.road_from}")
    for d in data:
        src = load_source(d, location)
        out.append((src.tracks, src.road))
        labels.append(src.label)
    if not out:
        raise DataError("no input: give at least one bag or data source")
    return out, labels


def _duplicate_bag(bd: BagData, seen: dict[tuple, Path]) -> bool:
    """True (and a note) when ``bd`` repeats a bag already loaded; DataError on a partial
    overlap of the same source (its drivers would count twice)."""
    loc, base, f0, f1 = bd.source_key[:4]
    for key, other in seen.items():
        loc2, base2, g0, g1 = key[:4]
        if (loc, base) != (loc2, base2) or f1 < g0 or g1 < f0:
            continue
        if key == bd.source_key:
            print(f"[drivirl] bag {bd.path} holds the same recording as {other} ({loc}, frames "
                  f"{f0}-{f1}); used once", file=sys.stderr, flush=True)
            return True
        raise DataError(f"bag overlaps {other}: the same source ({loc}) in frames "
                        f"{max(f0, g0)}-{min(f1, g1)}; give each recording once", path=str(bd.path))
    seen[bd.source_key] = bd.path
    return False


# ---- training ------------------------------------------------------------------------------------
@dataclass
class TrainingRun:
    """A protocol run plus what the report needs beyond the ProtocolResult."""

    result: ProtocolResult
    histories: dict[str, dict[str, dict]]           # variant -> driver key | 'general' -> history
    sources: list[tuple[TrackSet, Road]]
    labels: list[str]
    scheduler: str
    n_workers: int
    seconds: float
    driving: DrivingFit | None = None               # the driving weights (train(driving=...))
    driving_seconds: float = 0.0


def train(sources: list[tuple[TrackSet, Road]], config, drivers=None, variants=None,
          scheduler: str | None = "local", n_workers: int | None = None, progress: bool = True,
          cache_dir: str | Path | None = None, labels: list[str] | None = None,
          driving: ProtocolConfig | None = None,
          validation: ValidationConfig | None = None) -> TrainingRun:
    """``core.protocol.run_protocol`` with the per-driver jobs on Dask (see ``parallel_map``).

    drivers: None = every driver with at least ``config.min_scenes`` scenes (plus pool-only
    drivers for the general fit); else vehicle ids or keys '<location>:<id>'.
    driving: a ``driving_weights.driving_config``: also fit the driving weights of the same
    drivers (every one with enough scenes under it when ``drivers`` is None) with it.
    """
    variants = tuple(dict.fromkeys(["proposed", *(variants or protocol_config.VARIANTS)]))
    jobs_out: list = []                   # results.DriverJobResult (the first of its maps)
    t0 = time.perf_counter()
    with parallel_map(scheduler, n_workers, progress) as fn_map:
        def capturing(fn, *iterables):
            res = list(fn_map(fn, *iterables))
            jobs_out.extend(r for r in res if isinstance(r, DriverJobResult))
            return res
        result = protocol.run_protocol(sources, config, drivers=drivers, variants=variants,
                                       map_fn=capturing, cache_dir=cache_dir)
        t1 = time.perf_counter()
        fit = None if driving is None else fit_driving(sources, driving, drivers,
                                                       map_fn=fn_map, cache_dir=cache_dir,
                                                       validation=validation)
        t_driving = time.perf_counter() - t1
    histories: dict[str, dict[str, dict]] = {v: {} for v in variants}
    for r in jobs_out:                       # results.DriverJobResult: typed fields
        for v, h in r.history.items():
            if h:
                histories[v][r.key] = h
    for v, h in result.general_history.items():
        histories.setdefault(v, {})["general"] = h
    serial = scheduler in (None, "", "serial")
    return TrainingRun(result, histories, list(sources), list(labels or []),
                       "serial" if serial else str(scheduler), fn_map.n_workers,
                       time.perf_counter() - t0, fit, t_driving)


def _driver_sort(key: str) -> tuple:
    loc, _, vid = str(key).rpartition(":")
    return (loc, int(vid)) if vid.lstrip("-").isdigit() else (loc, 0)


def weight_file_names(result) -> dict[str, str]:
    """Driver key -> file stem: the vehicle id when unique over the run, else '<location>_<id>'."""
    return file_stems(list(result.personalized))


def file_stems(keys: Sequence[str]) -> dict[str, str]:
    """``weight_file_names`` of driver keys."""
    keys = list(keys)
    ids = [k.rpartition(":")[2] for k in keys]
    unique = len(set(ids)) == len(ids)
    return {k: (i if unique else k.replace(":", "_").replace("/", "_")) for k, i in zip(keys, ids)}


def write_weights(result, out_dir: str | Path, run_summary: dict | None = None) -> list[Path]:
    """Weights files of a ProtocolResult: proposed in ``out_dir`` (``<driver>.yaml`` and
    ``general.yaml``), each ablation in ``out_dir/<variant>/``; ``run_summary`` (sources, mode,
    seed, ...) is merged into every file's summary. Returns the paths written."""
    out = Path(out_dir)
    stems = weight_file_names(result)
    rows = {r.driver: r for r in result.drivers}
    written = []
    for variant in result.variants:
        d = out if variant == "proposed" else out / variant
        items = []
        for key in sorted(result.personalized, key=_driver_sort):
            w = result.personalized[key].get(variant)
            if w is None:
                continue
            extra = {"driver_key": key, "training_scenes": int(w.summary.get("scenes", 0)),
                     "training_log_likelihood": float(w.summary.get("log_likelihood", np.nan))}
            if key in rows:
                r = rows[key]
                extra.update(test_scenes=r.n_test, test_human_likeness=float(
                    r.scores("personalized", variant).hl_test_m))
            items.append((stems[key], w, extra))
        g = result.general.get(variant)
        if g is not None:
            items.append(("general", g, {
                "training_scenes": int(g.summary.get("scenes", 0)),
                "training_log_likelihood": float(g.summary.get("log_likelihood", np.nan)),
                "drivers_evaluated": len(result.drivers)}))
        for name, w, extra in items:
            summary = {**(w.summary or {}), **extra, "variant": variant, **(run_summary or {})}
            written.append(save_weights(replace(w, summary=summary), d / f"{name}.yaml"))
    return written


def write_run(run: TrainingRun, out_dir: str | Path, run_summary: dict | None = None
              ) -> list[Path]:
    """``write_weights`` of the run's protocol result, then its driving weights (if fitted) in
    ``<out_dir>/driving/`` under the same file stems (``<driver>.yaml``, ``general.yaml``,
    ``shrunk/``). Returns the paths written."""
    paths = write_weights(run.result, out_dir, run_summary)
    if run.driving is not None:
        stems = file_stems(dict.fromkeys([*run.result.personalized,
                                          *(r.key for r in run.driving.drivers)]))
        paths += write_driving_weights(run.driving, out_dir, stems, run_summary)
    return paths


def published_weights(paths: Sequence[Path], out_dir: str | Path) -> list[RewardWeights]:
    """The weights the trainer publishes, read back from the files ``write_run`` wrote (so a
    planner fed from the topic drives with exactly what a planner reading the directory does):
    ``driving/<id>.yaml``, ``driving/shrunk/<id>.yaml`` (their summary marked
    ``PERSONAL_MODEL_KEY: shrunk``: a message has no directory), ``driving/validated/<id>.yaml``
    (with ``--validated``; its summary's strength says what it is), ``driving/general.yaml``, then
    the paper's ``<id>.yaml`` and ``general.yaml`` last (a depth-1 subscriber gets those). The
    ablations are not published."""
    out = Path(out_dir)
    groups = []
    for path in map(Path, paths):
        rel = path.relative_to(out)
        general = rel.name == "general.yaml"
        group = {(DRIVING_SUBDIR,): 3 if general else 0, (DRIVING_SUBDIR, SHRUNK_SUBDIR): 1,
                 (DRIVING_SUBDIR, VALIDATED_SUBDIR): 2, (): 5 if general else 4
                 }.get(rel.parts[:-1])
        if group is not None:                             # None: an ablation
            groups.append((group, path))
    msgs = []
    for _group, path in sorted(groups, key=lambda g: g[0]):    # stable: drivers in file order
        w = load_weights(path)
        if path.parent.name == SHRUNK_SUBDIR:
            w = replace(w, summary={**w.summary, PERSONAL_MODEL_KEY: SHRUNK_MODEL})
        msgs.append(w)
    return msgs


def save_run(run: TrainingRun, path: str | Path) -> Path:
    """Pickle a TrainingRun (the report reuses a training run instead of recomputing it)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as fh:
        pickle.dump(run, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return p


def load_run(path: str | Path) -> TrainingRun:
    with open(path, "rb") as fh:
        return pickle.load(fh)


def parse_drivers(values: Iterable) -> list | None:
    """Driver ids/keys from CLI/parameter values; empty or [0] -> None (all eligible drivers)."""
    out = []
    for v in values:
        s = str(v).strip()
        if s in ("", "0"):
            continue
        out.append(int(s) if s.lstrip("-").isdigit() else s)
    return out or None


def make_config(mode: str = "clean", seed: int = 0, min_scenes: int | None = None,
                n_train: int | None = None, epochs: int | None = None):
    """ProtocolConfig preset ('paper' | 'clean') with the run's seed (split, noise, IRL init)."""
    if mode not in ("paper", "clean"):
        raise ValueError(f"mode must be 'paper' or 'clean', not {mode!r}")
    kw: dict = {"seed": int(seed)}
    if min_scenes is not None and min_scenes > 0:
        kw.update(min_scenes=int(min_scenes), min_scenes_short=int(min_scenes))
    if n_train is not None and n_train > 0:
        kw["n_train"] = int(n_train)
    cfg = (ProtocolConfig.paper if mode == "paper" else ProtocolConfig.clean)(**kw)
    irl = replace(cfg.irl, seed=int(seed), **({"epochs": int(epochs)} if epochs else {}))
    return replace(cfg, irl=irl)


def make_driving_config(seed: int = 0, min_scenes: int | None = None,
                        n_train: int | None = None, epochs: int | None = None) -> ProtocolConfig:
    """The driving weights' config (``driving_weights.driving_config``): ``make_config``'s
    clean preset with the same options, the cost features bounded at 0."""
    return driving_config(make_config("clean", seed, min_scenes, n_train, epochs))


def train_cli(sources, labels, mode: str, a, driving: bool = False, validated: bool = False
              ) -> tuple[TrainingRun, object]:
    """One training run of the startup scripts from their shared command-line options ``a``
    (seed, min_scenes, n_train, epochs, drivers, variants, scheduler, workers, no_progress,
    cache_dir); ``driving``: with the driving weights (clean mode, the same options);
    ``validated``: with the closed-loop validated personal model among them. Returns
    the run and its ProtocolConfig."""
    cfg = make_config(mode, a.seed, a.min_scenes or None, a.n_train or None, a.epochs or None)
    dcfg = make_driving_config(a.seed, a.min_scenes or None, a.n_train or None,
                               a.epochs or None) if driving else None
    run = train(sources, cfg, parse_drivers(a.drivers), a.variants or None, a.scheduler,
                a.workers or None, not a.no_progress, a.cache_dir or None, labels, dcfg,
                ValidationConfig() if driving and validated else None)
    return run, cfg


def run_summary(run: TrainingRun, config) -> dict:
    """What goes into every weights file's summary about the run."""
    return {"mode": config.mode, "seed": int(config.seed), "sources": list(run.labels),
            "scheduler": run.scheduler, "workers": int(run.n_workers)}
