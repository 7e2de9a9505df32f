"""The paper's evaluation protocol (Sec. IV-V; docs/method.md §4, §12, §13) as one function call.

Per driver (one ego pass of one data source): scenes -> train/test split -> feature buffers from
the rolled-out candidates plus the human polynomial rolled out in the same environment ->
validity filter on the training demonstrations (crash or FDE > ``max_demo_fde_m``; drop counts
reported, method §6.2) -> personalized max-ent fit. The general reward is fitted on the pooled
training buffers of all drivers and evaluated on exactly each driver's personalized test scenes
(method §4.5).
Metrics are averaged per driver, then over drivers.

Variants (paper Tables 1-3):

* ``proposed``: reactive environment (log replay + IDM override);
* ``no_interaction``: the proposed buffers without the 'interaction' feature;
* ``no_reactive``: neighbours always replay their logs (``neighbour_mode='log'``), so the
  interaction feature is identically 0 (its scale is guarded by epsilon, method §11.1);
* ``forecast``: neighbours replaced by an IDM+MOBIL forecast from their initial states
  (``scene_with_forecast``), reactive environment on top. Table 3 also tests the ``proposed``
  weights (learned with log replay) in this forecast environment.

Two modes (docs/method.md §15): ``paper`` (reference sampling: 30 candidates, N(0, 0.2 m) lateral
noise from a per-scene seeded rng; EnvironmentConfig.paper(): 49 steps; 50 overlapping starts
and a random 35/15 split; FDE at the last executed step) and ``clean`` (up to 33 candidates into
available lanes only, no noise; 50 steps; disjoint windows with a blocked split; FDE at the
horizon, so a crash is not rewarded by an early, small FDE, method §7.1).

Minimum scenes per driver (decided per source): the I-80 file is a 60 s window, so a pass holds
at most 11 disjoint 5.1 s windows; CommonRoad US-101 snippets last 3-17 s (1-3 disjoint windows,
the reference's paper-mode linspace would put starts ~1 frame apart there, so paper mode caps
their count to starts >= ``short_start_spacing_s`` = 1 s apart, the paper's spacing on a 60 s
pass). ``min_scenes`` applies to NGSIM sources and
``min_scenes_short`` to CommonRoad ones (paper 10/10, clean 5/3). Drivers with at least
``general_min_scenes`` but fewer than their minimum are *pool-only*: all their scenes (validity
filtered) join the general training pool, they are not evaluated.

Everything here is pure and deterministic for ``ProtocolConfig.seed``: the split seed, the
per-scene noise rng and the IRL init are derived from the seed and stable ids (CRC32), never from
the order of work, so ``run_protocol(map_fn=...)`` gives identical results for any mapper.
"""
from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.irl import FeatureBuffer, IRLConfig, evaluate_weights, fit_maxent
from drivirl_nodes.core.irl import fit_general as irl_fit_general
from drivirl_nodes.core.metrics import demo_log_likelihood, human_likeness
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.scenes import extract_scenes, overlap_count, scene_starts, split_scenes
from drivirl_nodes.core.smoothing import Smoothing
from drivirl_nodes.core.types import Scene, TrackSet
from drivirl_nodes.pipeline.baseline_eval import baseline_scores, evaluate_baselines
from drivirl_nodes.pipeline.personalization import (
    AdamSelection,
    CVCurve,
    PriorKind,
    StrengthChoice,
    cv_curve,
    cv_priors,
    final_choice,
    select_adam,
    shrunk_fit,
    strength_from_curves,
)
from drivirl_nodes.pipeline.protocol_buffers import (
    build_buffers,
    valid_demos,
    variant_buffer,
    variant_names,
)
from drivirl_nodes.pipeline.protocol_config import (
    REFERENCE_META,
    VARIANTS,
    ProtocolConfig,
    ProtocolMode,
    driver_key,
    is_short_source,
    rollout_kind,
    rollout_kinds,
    stable_int,
)
from drivirl_nodes.pipeline.results import (
    DemoCounts,
    DriverJobResult,
    DriverRow,
    LearnedScores,
    rows_frame,
)
from drivirl_nodes.pipeline.tables import make_tables, nanmean


# ---- split, fit, evaluate -------------------------------------------------------------------
def n_paper_starts(tracks: TrackSet, ego_id: int, config: ProtocolConfig) -> int:
    """Number of paper-mode starts for a driver: ``n_paper_scenes``, except on short sources
    (CommonRoad) where the reference's linspace would put starts ~1 frame apart; there the count
    is capped so that starts are at least ``short_start_spacing_s`` apart (the paper's ~1 s)."""
    n = config.n_paper_scenes
    if config.short_start_spacing_s is None or not is_short_source(tracks):
        return n
    rows = int(tracks.rows_of(int(ego_id)).shape[0])
    lo, hi = 10, rows - 1 - (config.scene_steps + 10)     # scenes.scene_starts' paper range
    if hi < lo:
        lo, hi = 0, rows - 1 - config.scene_steps
    if hi < lo:
        return n
    step = max(1, int(round(config.short_start_spacing_s / tracks.dt_s)))
    return int(min(n, (hi - lo) // step + 1))


def ego_history_samples(tracks: TrackSet, ego_id: int, frame0: int) -> int:
    """Samples of the ego's contiguous run up to and including ``frame0``."""
    frames = tracks.frame[tracks.rows_of(int(ego_id))]
    i = int(np.searchsorted(frames, frame0))
    gaps = np.flatnonzero(np.diff(frames[:i + 1]) != 1)
    return i + 1 - (int(gaps[-1]) + 1 if gaps.size else 0)


def history_needed(tracks: TrackSet) -> int:
    """Samples of ego history before t0 a state estimate at t0 needs: the causal filter's full
    window (before it the initial state is a guess), 1 for centred smoothing."""
    if tracks.meta.get("smoothing") == Smoothing.CAUSAL:
        return int(tracks.meta.get("smoothing_window_samples", 21))
    return 1


def driver_scenes(tracks: TrackSet, road: Road, ego_id: int, config: ProtocolConfig) -> list[Scene]:
    """All scenes of one driver in the config's mode. With causal smoothing a scene needs the
    filter's full window of ego history before t0 (else its initial state is a guess)."""
    scenes = extract_scenes(tracks, int(ego_id), mode=config.mode,
                            steps=config.scene_steps,
                            n_paper=n_paper_starts(tracks, ego_id, config),
                            neighbour_range_m=config.neighbour_range_m)
    need = history_needed(tracks)
    if need > 1:
        scenes = [s for s in scenes if ego_history_samples(tracks, ego_id, s.frame0) >= need]
    return scenes


def driver_split(tracks: TrackSet, road: Road, ego_id: int, config: ProtocolConfig
                 ) -> tuple[list[Scene], list[Scene]]:
    """(train, test) scenes of one driver; the split seed is derived from the config seed and
    the driver key (independent of the order drivers are processed in)."""
    scenes = driver_scenes(tracks, road, ego_id, config)
    seed = stable_int(config.seed, driver_key(tracks, ego_id))
    return split_scenes(scenes, config.mode, config.n_train, seed=seed)


def evaluate(weights: RewardWeights, buffer: FeatureBuffer, k: int = 3) -> dict:
    """Per-scene metrics of ``weights`` on ``buffer`` (arrays (S,)) and their means.

    hl: min FDE of the top-k among the generated candidates (human excluded, the test protocol);
    hl_with_human: the same ranking all entries incl. the human (training HL as the paper,
    method §13.2);
    top1_fde / top1_ade (human excluded); log_likelihood: log P(human) with the human in the
    partition (NaN without a human entry). ``<name>_mean``: nan-mean over scenes.
    """
    S = buffer.n_scenes
    out: dict[str, Any] = {"n_scenes": S}
    if S == 0:
        for n in ("hl", "hl_with_human", "top1_fde", "top1_ade", "log_likelihood"):
            out[n] = np.zeros(0)
            out[n + "_mean"] = float("nan")
        return out
    gen = evaluate_weights(buffer, weights, k=k, include_human=False)   # the one softmax/HL
    every = evaluate_weights(buffer, weights, k=k, include_human=True)
    out["hl"] = np.asarray(gen["human_likeness"], float)
    out["hl_with_human"] = np.asarray(every["human_likeness"], float)
    out["top1_fde"] = np.asarray(gen["top1_fde"], float)
    ade = getattr(buffer, "ade", None)
    out["top1_ade"] = (np.asarray(human_likeness(ade, gen["probabilities"], k=1,
                                                 mask=gen["mask"]), float)
                       if ade is not None else np.full(S, np.nan))
    has_h = buffer.human_index >= 0
    ll = np.full(S, np.nan)
    if has_h.any():
        ll[has_h] = demo_log_likelihood(every["probabilities"][has_h], buffer.human_index[has_h])
    out["log_likelihood"] = ll
    for n in ("hl", "hl_with_human", "top1_fde", "top1_ade", "log_likelihood"):
        v = out[n]
        out[n + "_mean"] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
    return out


def baseline_step(config: ProtocolConfig) -> int | None:
    n = config.environment.n_steps
    return None if n is None else min(int(n), config.scene_steps)


def irl_for(config: ProtocolConfig) -> IRLConfig:
    """IRL config with the protocol's hl_k; its seed is kept (same init for every driver, so a
    fit does not depend on the order drivers are processed in)."""
    return replace(config.irl, hl_k=config.hl_k)


def fit_personalized(buffer: FeatureBuffer, config: ProtocolConfig, driver_id: str
                     ) -> tuple[RewardWeights | None, dict]:
    """A driver's plain personalized fit on its training buffer, with its history (None, {}
    without training scenes)."""
    if buffer.n_scenes == 0:
        return None, {}
    return fit_maxent(buffer, irl_for(config), driver_id=driver_id)


def fit_general_with_history(driver_train_buffers: Sequence[FeatureBuffer],
                             config: ProtocolConfig) -> tuple[RewardWeights, dict]:
    """One reward fitted on the pooled (already filtered) training buffers of many drivers,
    with its training history."""
    return irl_fit_general(list(driver_train_buffers), irl_for(config), driver_id="general")


def fit_general(driver_train_buffers: Sequence[FeatureBuffer], config: ProtocolConfig
                ) -> RewardWeights:
    """The general weights alone (see ``fit_general_with_history``)."""
    return fit_general_with_history(driver_train_buffers, config)[0]


# ---- the whole protocol -----------------------------------------------------------------------
@dataclass
class ProtocolResult:
    """Everything a report needs: a typed row per evaluated driver, weights, buffers, tables."""

    drivers: tuple[DriverRow, ...]                            # evaluated drivers, by key
    general: dict[str, RewardWeights]
    general_history: dict[str, dict]                          # variant -> training history
    personalized: dict[str, dict[str, RewardWeights]]
    shrunk: dict[str, dict[str, RewardWeights]]               # driver -> variant -> MAP weights
    strengths: dict[str, StrengthChoice]                      # variant -> CV-chosen prior
    tables: dict[str, pd.DataFrame]
    buffers: dict[str, dict[str, dict[str, FeatureBuffer]]]   # driver -> variant -> train/test
    baselines: dict[str, dict[str, np.ndarray]]               # driver -> baseline -> FDE (test)
    config: ProtocolConfig
    variants: tuple[str, ...]
    sources: list[dict]
    pool: dict[str, int]                                      # variant -> pooled train scenes
    timing: dict[str, float] = field(default_factory=dict)    # not part of the results proper
    adam_selection: AdamSelection | None = None               # paper mode: the paper's grid
    # pool-only drivers' (validity-filtered) training buffers: driver -> variant -> buffer
    # (the population models are fitted on the general model's pool)
    pool_train: dict[str, dict[str, FeatureBuffer]] = field(default_factory=dict)

    @functools.cached_property
    def rows(self) -> pd.DataFrame:
        """The rows as a DataFrame (``results.rows_frame``: rows.csv, pandas analysis)."""
        return rows_frame(self.drivers)


@dataclass(frozen=True)
class DriverJob:
    """One driver's job, without its data: the source (TrackSet, Road) is passed beside it, so a
    cluster mapper can send each source to a worker once instead of with every job."""

    key: str                      # driver key '<location>:<id>'
    role: str                     # 'eval' (split, fitted, evaluated) | 'pool' (general pool only)
    source: int                   # index of the source in run_protocol's ``sources``
    ego_id: int
    config: ProtocolConfig
    variants: tuple[str, ...]
    cache_dir: str | Path | None = None


def _driver_job(job: DriverJob, source: tuple[TrackSet, Road]) -> DriverJobResult:
    """One driver's work (module level, picklable for process pools and Dask)."""
    key, role, ego_id, config, variants, cache_dir = (job.key, job.role, job.ego_id, job.config,
                                                      job.variants, job.cache_dir)
    tracks, road = source
    t0 = time.perf_counter()
    kinds = rollout_kinds(variants)
    if role == "eval":
        train, test = driver_split(tracks, road, ego_id, config)
    else:                                   # pool-only: every scene trains the general model
        train, test = driver_scenes(tracks, road, ego_id, config), []
    out = DriverJobResult(key, role, tracks.location, int(ego_id), len(train) + len(test),
                          len(train), len(test), overlap_count(train, test))
    train_full = build_buffers(train, road, config, kinds, cache_dir)
    test_full = build_buffers(test, road, config, kinds, cache_dir) if role == "eval" else {}
    for kind in kinds:
        tr = variant_buffer(train_full[kind], kind)
        ok = valid_demos(tr, config)
        out.valid[kind] = ok
        out.train[kind] = tr.select(ok)
        if role == "eval":
            te = variant_buffer(test_full[kind], kind)
            out.test[kind] = te
            out.test_valid[kind] = valid_demos(te, config)
    for v in variants:
        kind = rollout_kind(v)
        names = variant_names(v)
        out.train.setdefault(v, out.train[kind].select_features(names))
        if role == "eval":
            out.test.setdefault(v, out.test[kind].select_features(names))
            w, hist = fit_personalized(out.train[v], config, key)
            out.personalized[v] = w
            out.history[v] = hist
    if role == "eval":
        out.baselines = evaluate_baselines(test, road, baseline_step(config))
        out.baselines_train = evaluate_baselines(train, road, baseline_step(config),
                                                 names=())      # the humans' rate only
    out.seconds = time.perf_counter() - t0
    return out


def eligible_drivers(sources: Sequence[tuple[TrackSet, Road]], config: ProtocolConfig
                     ) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """([(source index, ego id)] evaluated, [(source index, ego id)] pool-only), by scene count."""
    ev, pool = [], []
    for si, (tracks, _road) in enumerate(sources):
        need = config.min_scenes_for(tracks)
        vids, first = np.unique(tracks.vehicle_id, return_index=True)
        counts = np.diff(np.append(first, len(tracks)))
        for vid in vids[counts >= config.scene_steps + 1]:
            n = scene_starts(tracks, int(vid), config.mode, config.scene_steps,
                             n_paper_starts(tracks, int(vid), config)).shape[0]
            if n >= max(need, 2):
                ev.append((si, int(vid)))
            elif config.general_min_scenes is not None and n >= max(config.general_min_scenes, 1):
                pool.append((si, int(vid)))
    return ev, pool


def locate_drivers(sources, drivers) -> tuple[list[tuple[int, int]], list]:
    """([(source index, ego id)] of the drivers (vehicle ids or '<location>:<id>'), the
    drivers in none of the sources)."""
    out, missing = [], []
    ids = [set(tracks.vehicle_ids().tolist()) for tracks, _road in sources]   # once per source
    for d in drivers:
        hit = False
        loc, _, vid = d.rpartition(":") if isinstance(d, str) and ":" in d else (None, "", d)
        try:
            vid = int(vid)
        except (TypeError, ValueError):        # not a vehicle id: in no source
            vid = None
        for si, (tracks, _road) in enumerate(sources):
            if vid is not None and (loc is None or loc == tracks.location) and vid in ids[si]:
                out.append((si, vid))
                hit = True
        if not hit:
            missing.append(d)
    return out, missing


def resolve_drivers(sources, drivers) -> list[tuple[int, int]]:
    """``locate_drivers``; ConfigError for the first driver in none of the sources."""
    out, missing = locate_drivers(sources, drivers)
    if missing:
        raise ConfigError(f"driver {missing[0]!r} is in none of the sources", field="drivers")
    return out


def source_summary(tracks: TrackSet) -> dict:
    """What the data note says about one source: file, road, vehicles, time span, sampling."""
    t = tracks.t0_s + tracks.frame * tracks.dt_s
    return {"location": tracks.location, "source": tracks.source,
            "n_vehicles": int(len(tracks.vehicle_ids())), "synthetic": bool(tracks.synthetic),
            "t_start_s": float(t.min()) if len(t) else float("nan"),
            "t_end_s": float(t.max()) if len(t) else float("nan"), "dt_s": float(tracks.dt_s),
            "smoothing": str(tracks.meta.get("smoothing", "centred"))}


@dataclass(frozen=True)
class DriverTrain:
    """One evaluated driver's (validity-filtered) training buffers per variant: the data of its
    second and third jobs (CV curves, shrunk fits)."""

    key: str
    train: dict[str, FeatureBuffer]


@dataclass(frozen=True)
class RefineShared:
    """What every driver's second job needs, the same for all drivers (a cluster mapper sends
    it to each worker once): the (selected) config, whether the personalized fits are redone
    with it (paper mode's selected Adam schedule), and each variant's CV priors."""

    config: ProtocolConfig
    refit: bool
    variants: tuple[str, ...]
    priors: dict[str, dict[str, RewardWeights]]         # variant -> driver key -> CV prior
    precisions: dict[str, dict[str, np.ndarray]] | None  # hierarchical prior only


@dataclass
class DriverRefined:
    """A driver's second job: personalized refits (paper mode) and its CV curve per variant."""

    key: str
    personalized: dict[str, RewardWeights | None] = field(default_factory=dict)
    history: dict[str, dict] = field(default_factory=dict)
    curves: dict[str, CVCurve | None] = field(default_factory=dict)


def _driver_refine(job: DriverTrain, shared: RefineShared) -> DriverRefined:
    """The per-driver work between the general fits and the strength choice (picklable)."""
    out = DriverRefined(job.key)
    config = shared.config
    if shared.refit:                         # the personalized fits with the selected schedule
        for v in shared.variants:
            out.personalized[v], out.history[v] = fit_personalized(job.train[v], config, job.key)
    irl = irl_for(config)
    for v, priors in shared.priors.items():
        prec = None if shared.precisions is None else shared.precisions[v]
        if job.key in priors and (prec is None or job.key in prec):
            out.curves[v] = cv_curve(job.key, job.train[v], priors[job.key], irl,
                                     config.shrinkage, None if prec is None else prec[job.key])
    return out


@dataclass(frozen=True)
class ShrunkShared:
    """What every driver's shrunk fits need: each variant's general weights and chosen prior
    strength, and the IRL settings."""

    general: dict[str, RewardWeights]
    strength: dict[str, float | np.ndarray]
    irl: IRLConfig


def _driver_shrunk(job: DriverTrain, shared: ShrunkShared) -> dict[str, RewardWeights]:
    """A driver's shrunk (MAP) weights per variant (picklable)."""
    return {v: shrunk_fit(job.train[v], g, shared.strength[v], shared.irl, job.key)[0]
            for v, g in shared.general.items()}


def _shrink(evals: list, results: list, general: dict[str, RewardWeights],
            config: ProtocolConfig, refit: bool, variants: tuple[str, ...], map_fn: Callable
            ) -> tuple[dict[str, dict[str, RewardWeights]], dict[str, StrengthChoice]]:
    """Shrunk personalized weights of every evaluated driver and variant, with the prior
    strength chosen by cross-validation over the drivers' training scenes only (the CV priors
    are general fits without the held-out driver's group). The per-driver work (paper mode's
    personalized refits, the CV curves, the shrunk fits) runs through ``map_fn``; the priors
    and the choice here. ``refit``: redo the personalized fits with ``config`` (into evals)."""
    shrunk: dict[str, dict[str, RewardWeights]] = {r.key: {} for r in evals}
    strengths: dict[str, StrengthChoice] = {}
    irl = irl_for(config)
    sh = config.shrinkage
    hier = sh.prior is PriorKind.HIERARCHICAL
    priors, precisions = {}, {} if hier else None
    for v in general:
        trains = {r.key: r.train[v] for r in evals}
        priors[v], prec = cv_priors(trains, [r.train[v] for r in results],
                                    [r.key for r in results], lambda b: fit_general(b, config),
                                    sh.prior_groups, irl if hier else None, sh.min_train_scenes)
        if hier:
            precisions[v] = prec
    jobs = [DriverTrain(r.key, {v: r.train[v] for v in variants}) for r in evals]
    shared = RefineShared(config, refit, variants, priors, precisions)
    refined = {d.key: d for d in gather(map_fn(_driver_refine, jobs, [shared] * len(jobs)))}
    for r in evals:
        if refit:
            r.personalized.update(refined[r.key].personalized)
            r.history.update(refined[r.key].history)
    for v, g in general.items():
        curves = [refined[k].curves.get(v) for k in sorted(refined)]
        choice = strength_from_curves([c for c in curves if c is not None], sh)
        strengths[v] = final_choice(choice, {r.key: r.train[v] for r in evals}, g, irl, sh)
    fin = ShrunkShared(general, {v: c.prior_strength for v, c in strengths.items()}, irl)
    for job, fits in zip(jobs, gather(map_fn(_driver_shrunk, jobs, [fin] * len(jobs)))):
        shrunk[job.key].update(fits)
    return shrunk, strengths


def gather(results: Iterable) -> list:
    """Results of a mapper; Dask-style futures are resolved."""
    return [r.result() if callable(getattr(r, "result", None)) else r for r in results]


def learned_scores(w: RewardWeights | None, train: FeatureBuffer, test: FeatureBuffer,
                   test_valid: np.ndarray, k: int) -> LearnedScores:
    """A learned model's scores on one driver's buffers (all NaN without weights)."""
    if w is None:
        return LearnedScores.missing()
    tr, te = evaluate(w, train, k), evaluate(w, test, k)
    return LearnedScores(tr["hl_with_human_mean"], tr["hl_mean"], tr["log_likelihood_mean"],
                         te["hl_mean"], nanmean(te["hl"][test_valid]) if test_valid.any()
                         else np.nan, te["top1_fde_mean"], te["top1_ade_mean"],
                         te["log_likelihood_mean"])


def driver_row(r: DriverJobResult, variants: Sequence[str], shrunk: dict[str, RewardWeights],
               general: dict[str, RewardWeights], k: int) -> DriverRow:
    """One evaluated driver's row: its counts, every learned model on every variant, Table 3's
    proposed weights in the forecast environment, the shrunk prior strengths, the baselines."""
    learned = {(model, v): learned_scores(w, r.train[v], r.test[v],
                                          r.test_valid[rollout_kind(v)], k)
               for v in variants
               for model, w in (("personalized", r.personalized.get(v)),
                                ("shrunk", shrunk.get(v)), ("general", general.get(v)))}
    forecast = {}
    if "forecast" in variants:           # Table 3: proposed weights tested with forecasting
        for model, w in (("personalized", r.personalized.get("proposed")),
                         ("general", general.get("proposed"))):
            forecast[model] = evaluate(w, r.test["forecast"], k)["hl_mean"] if w is not None \
                else np.nan
    strength = {v: shrunk[v].summary.get("prior_strength", np.nan) if shrunk.get(v) else np.nan
                for v in variants}
    scores, human = baseline_scores(r.baselines)
    return DriverRow(r.key, r.location, r.ego_id, r.n_scenes, r.n_train_scenes, r.n_test,
                     r.overlap, {kind: DemoCounts(int(ok.sum()), int((~ok).sum()))
                                 for kind, ok in r.valid.items()},
                     learned, forecast, strength, scores, human,
                     int(r.baselines_train.lane_change["human"].sum()))


def run_protocol(sources: Sequence[tuple[TrackSet, Road]], config: ProtocolConfig,
                 drivers: Sequence[int | str] | None = None,
                 variants: Sequence[str] = VARIANTS, map_fn: Callable = map,
                 cache_dir: str | Path | None = None) -> ProtocolResult:
    """Run the whole protocol on ``sources`` (each a TrackSet and its Road).

    drivers: None = every driver with enough scenes (per source, see ProtocolConfig) plus the
    pool-only drivers; else driver keys '<location>:<id>' or bare vehicle ids (all sources), each
    evaluated if it has at least 2 scenes. ``map_fn(fn, jobs, job_sources)`` runs the per-driver
    jobs like the builtin ``map`` (e.g. a process pool's map, or ``pipeline.cluster.DaskMap``;
    futures are gathered); results do not depend on it. ``jobs`` are ``DriverJob``s and
    ``job_sources`` repeats each job's (TrackSet, Road) object, for the module-level
    ``_driver_job``; a cluster mapper sends each distinct source once.
    """
    t_start = time.perf_counter()
    variants = tuple(dict.fromkeys(["proposed", *variants]))
    for v in variants:
        variant_names(v)
    if drivers is None:
        ev, pool = eligible_drivers(sources, config)
    else:
        ev, pool = resolve_drivers(sources, drivers), []
    jobs = [DriverJob(driver_key(sources[si][0], vid), role, si, int(vid), config, variants,
                      cache_dir) for role, lst in (("eval", ev), ("pool", pool)) for si, vid in lst]
    results = gather(map_fn(_driver_job, jobs, [sources[j.source] for j in jobs]))
    t_jobs = time.perf_counter() - t_start
    evals = [r for r in results if r.evaluated]
    selection = None
    if config.select_hyperparameters and config.mode is ProtocolMode.PAPER and evals:
        selection = select_adam({r.key: r.train["proposed"] for r in evals}, irl_for(config))
        config = replace(config, irl=replace(config.irl, l2=selection.l2, lr=selection.lr,
                                             epochs=selection.epochs))
        # the personalized fits with the selected schedule: redone in _shrink's driver jobs

    general: dict[str, RewardWeights] = {}
    general_history: dict[str, dict] = {}
    pool_n: dict[str, int] = {}
    for v in variants:
        bufs = [r.train[v] for r in results if r.train[v].n_scenes > 0]
        pool_n[v] = int(sum(b.n_scenes for b in bufs))
        if bufs:
            general[v], general_history[v] = fit_general_with_history(bufs, config)

    t_shrink = time.perf_counter()
    shrunk, strengths = _shrink(evals, results, general, config, selection is not None,
                                variants, map_fn)
    t_shrink = time.perf_counter() - t_shrink
    personalized, buffers, baselines = {}, {}, {}
    for r in evals:
        personalized[r.key] = {v: w for v, w in r.personalized.items() if w is not None}
        buffers[r.key] = {v: {"train": r.train[v], "test": r.test[v]} for v in variants}
        baselines[r.key] = r.baselines.fde_m
    rows = sorted((driver_row(r, variants, shrunk[r.key], general, config.hl_k) for r in evals),
                  key=lambda row: row.driver)
    result = ProtocolResult(
        drivers=tuple(rows), general=general, general_history=general_history,
        personalized=personalized, shrunk=shrunk, strengths=strengths,
        tables={}, buffers=buffers,
        baselines=baselines, config=config, variants=variants,
        sources=[{**source_summary(t), **{k: t.meta[k] for k in REFERENCE_META if k in t.meta}}
                 for t, _ in sources],
        pool=pool_n, adam_selection=selection,
        pool_train={r.key: dict(r.train) for r in results if r.role == "pool"})
    result.tables = make_tables(result.drivers, variants)
    n_pool = sum(1 for r in results if r.role == "pool")
    result.timing = {"jobs_s": t_jobs, "shrink_s": t_shrink,
                     "total_s": time.perf_counter() - t_start,
                     "n_jobs": len(jobs), "n_eval_drivers": len(evals), "n_pool_drivers": n_pool,
                     "job_seconds_sum": float(sum(r.seconds for r in results))}
    return result


# ---- tables -----------------------------------------------------------------------------------


def round_robin(ev: list[tuple[int, int]], n: int) -> list[tuple[int, int]]:
    by_src: dict[int, list[int]] = {}
    for si, vid in ev:
        by_src.setdefault(si, []).append(vid)
    out, i = [], 0
    while len(out) < n and any(i < len(v) for v in by_src.values()):
        for si in sorted(by_src):
            if i < len(by_src[si]) and len(out) < n:
                out.append((si, by_src[si][i]))
        i += 1
    return out
