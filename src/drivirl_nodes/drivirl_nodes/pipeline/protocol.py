"""The paper's evaluation protocol (Sec. IV-V; reference-method §1.7, §5) as one function call.

Per driver (one ego pass of one data source): scenes -> train/test split -> feature buffers from
the rolled-out candidates plus the human polynomial rolled out in the same environment ->
validity filter on the training demonstrations (crash or FDE > ``max_demo_fde_m``; drop counts
reported, P6) -> personalized max-ent fit. The general reward is fitted on the pooled training
buffers of all drivers and evaluated on exactly each driver's personalized test scenes (P3 fix).
Metrics are averaged per driver, then over drivers.

Variants (paper Tables 1-3):

* ``proposed``: reactive environment (log replay + IDM override);
* ``no_interaction``: the proposed buffers without the 'interaction' feature;
* ``no_reactive``: neighbours always replay their logs (``neighbour_mode='log'``), so the
  interaction feature is identically 0 (its scale is guarded by epsilon, P5);
* ``forecast``: neighbours replaced by an IDM+MOBIL forecast from their initial states
  (``scene_with_forecast``), reactive environment on top. Table 3 also tests the ``proposed``
  weights (learned with log replay) in this forecast environment.

Two modes (DESIGN.md §7): ``paper`` (reference sampling: 30 candidates, N(0, 0.2 m) lateral
noise from a per-scene seeded rng; EnvironmentConfig.paper(): 49 steps; 50 overlapping starts
and a random 35/15 split; FDE at the last executed step) and ``clean`` (up to 33 candidates into
available lanes only, no noise; 50 steps; disjoint windows with a blocked split; FDE at the
horizon, so a crash is not rewarded by an early, small FDE, P10).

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

import argparse
import hashlib
import json
import sys
import time
import zlib
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import pandas as pd

from drivirl_nodes.core.baselines import BASELINE_NAMES
from drivirl_nodes.pipeline.baseline_eval import (baseline_row, baseline_tables,
                                                  evaluate_baselines, format_baseline_table)
from drivirl_nodes.core.environment import EnvironmentConfig, Rollout, rollout
from drivirl_nodes.core.errors import ConfigError, DataError, DrivirlError
from drivirl_nodes.core.features import COLLISION, FEATURE_NAMES, INTERACTION, compute_features
from drivirl_nodes.core.forecasting import scene_with_forecast
from drivirl_nodes.core.irl import FeatureBuffer, IRLConfig, Optimizer, fit_maxent
from drivirl_nodes.core.metrics import demo_log_likelihood, human_likeness, mean_std_ci, paired_t_test
from drivirl_nodes.core.reward import RewardWeights, normalize, plain_data, probabilities
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.sampler import SamplingConfig, concat_candidates, human_candidate, sample_candidates
from drivirl_nodes.core.scenes import extract_scenes, overlap_count, scene_starts, split_scenes
from drivirl_nodes.core.types import HORIZON_STEPS, Scene, TrackSet
from drivirl_nodes.pipeline.personalization import ShrinkageConfig, StrengthChoice, \
    choose_strength, cv_priors, shrunk_fit

VARIANTS = ("proposed", "no_interaction", "no_reactive", "forecast")
# which rollouts a variant's buffer comes from (no_interaction reuses the proposed rollouts)
ROLLOUT_KIND = {"proposed": "proposed", "no_interaction": "proposed",
                "no_reactive": "no_reactive", "forecast": "forecast"}
BASELINES = BASELINE_NAMES
CACHE_VERSION = "protocol-buffer-v1"

# the paper's published numbers (reference-method.md §7)
PAPER_FIG7 = {"personalized": 2.066, "general": 2.681, "idm_mobil": 4.504,
              "constant_velocity": 4.986}
PAPER_TABLE1 = {"proposed": (1.572, -2.062, 2.066), "no_interaction": (1.708, -2.145, 2.199),
                "no_reactive": (1.533, -2.016, 2.145)}
PAPER_TABLE2 = {"proposed": (2.231, -2.411, 2.681), "no_interaction": (2.473, -2.474, 3.410),
                "no_reactive": (2.161, -2.381, 3.174)}
PAPER_TABLE3 = {"proposed_personalized": (None, None, 2.316),
                "proposed_general": (None, None, 2.722),
                "forecast_personalized": (1.938, -2.181, 2.354),
                "forecast_general": (2.266, -2.429, 3.158)}


# ---- configuration ----------------------------------------------------------------------------
class ProtocolMode(StrEnum):
    """Scene starts and split: the paper's overlapping starts or disjoint windows (DESIGN §7)."""

    PAPER = "paper"
    CLEAN = "clean"


class ErrorAt(StrEnum):
    """Where an entry's FDE is taken: the horizon (clean, P10) or the last executed step."""

    HORIZON = "horizon"
    STOP = "stop"


@dataclass(frozen=True)
class ProtocolConfig:
    """Everything that defines one protocol run (see module doc for the two presets)."""

    mode: ProtocolMode = ProtocolMode.CLEAN
    sampling: SamplingConfig = field(default_factory=SamplingConfig.clean)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    irl: IRLConfig = field(default_factory=IRLConfig)
    shrinkage: ShrinkageConfig = field(default_factory=ShrinkageConfig)
    n_train: int = 35
    min_scenes: int = 10                    # NGSIM sources
    min_scenes_short: int = 3               # CommonRoad snippets (3-17 s)
    general_min_scenes: int | None = 1      # pool-only drivers for the general fit; None = off
    neighbour_range_m: float = 50.0
    seed: int = 0
    max_demo_fde_m: float = 2.5             # training validity filter (reference §2.3, P6)
    hl_k: int = 3
    n_paper_scenes: int = 50
    short_start_spacing_s: float | None = 1.0   # paper mode, CommonRoad: starts >= 1 s apart
    fde_at: ErrorAt = ErrorAt.HORIZON       # 'horizon' (clean, P10) | 'stop' (reference)
    forecast_model: str = "idm_mobil"
    scene_steps: int = HORIZON_STEPS

    def __post_init__(self) -> None:
        for name, enum in (("mode", ProtocolMode), ("fde_at", ErrorAt)):
            try:
                object.__setattr__(self, name, enum(getattr(self, name)))
            except ValueError:
                raise ValueError(f"{name} must be one of {[e.value for e in enum]}, "
                                 f"not {getattr(self, name)!r}") from None

    @classmethod
    def paper(cls, **kw) -> "ProtocolConfig":
        """Closest to the published protocol: reference sampling (30 candidates, 0.2 m noise,
        seeded per scene), EnvironmentConfig.paper(), 50 overlapping starts, random split."""
        base = dict(mode="paper", sampling=SamplingConfig.paper_code(),
                    environment=EnvironmentConfig.paper(), min_scenes=10, min_scenes_short=10,
                    fde_at=ErrorAt.STOP)
        base.update(kw)
        return cls(**base)

    @classmethod
    def clean(cls, **kw) -> "ProtocolConfig":
        """The fixes: up to 33 candidates into available lanes only, no noise, disjoint
        windows with a blocked split, FDE at the horizon, the exact (L-BFGS) fit."""
        base = dict(mode="clean", sampling=SamplingConfig.clean(),
                    environment=EnvironmentConfig(), min_scenes=5, min_scenes_short=3,
                    fde_at=ErrorAt.HORIZON, irl=IRLConfig(optimizer=Optimizer.LBFGS))
        base.update(kw)
        return cls(**base)

    def min_scenes_for(self, tracks: TrackSet) -> int:
        """The per-driver minimum for a source (CommonRoad snippets use ``min_scenes_short``)."""
        return self.min_scenes_short if is_short_source(tracks) else self.min_scenes


def is_short_source(tracks: TrackSet) -> bool:
    """True for CommonRoad snippet sources (few scenes per driver)."""
    return str(tracks.location).startswith("commonroad")


def config_dict(config: ProtocolConfig) -> dict:
    """The config as plain JSON-able data."""
    return plain_data(config)


def _stable_int(*parts: Any) -> int:
    """A stable (process-independent) 32-bit integer of strings/ints."""
    return zlib.crc32("|".join(str(p) for p in parts).encode())


def driver_key(tracks: TrackSet, ego_id: int) -> str:
    """Unique driver id across sources: '<location>:<vehicle id>'."""
    return f"{tracks.location}:{int(ego_id)}"


def scene_rng(config: ProtocolConfig, scene: Scene) -> np.random.Generator:
    """The seeded rng of one scene (candidate noise), from the config seed and the scene id."""
    return np.random.default_rng([int(config.seed), _stable_int(scene.scene_id)])


# ---- buffers ----------------------------------------------------------------------------------
@dataclass
class ProtocolBuffer(FeatureBuffer):
    """A FeatureBuffer that also carries each entry's ADE [m] (S, M) for top-1 ADE."""

    ade: np.ndarray | None = None

    def _with(self, base: FeatureBuffer, ade: np.ndarray | None) -> "ProtocolBuffer":
        return ProtocolBuffer(base.features, base.mask, base.human_index, base.fde,
                              base.feature_names, base.scene_ids, ade)

    def select(self, scenes: np.ndarray) -> "ProtocolBuffer":
        idx = np.arange(self.n_scenes)[scenes]
        return self._with(FeatureBuffer.select(self, idx),
                          None if self.ade is None else self.ade[idx])

    def select_features(self, names: Sequence[str]) -> "ProtocolBuffer":
        return self._with(FeatureBuffer.select_features(self, names), self.ade)

    @classmethod
    def concatenate(cls, buffers: Sequence[FeatureBuffer]) -> "ProtocolBuffer":
        base = FeatureBuffer.concatenate(list(buffers))
        M = base.features.shape[1]
        ades = [getattr(b, "ade", None) for b in buffers]
        ade = None
        if all(a is not None for a in ades):
            ade = np.concatenate([np.pad(a, [(0, 0), (0, M - a.shape[1])], constant_values=np.nan)
                                  for a in ades])
        return ProtocolBuffer(base.features, base.mask, base.human_index, base.fde,
                              base.feature_names, base.scene_ids, ade)

    @classmethod
    def empty(cls, feature_names: Sequence[str]) -> "ProtocolBuffer":
        K = len(feature_names)
        return cls(np.zeros((0, 1, K)), np.zeros((0, 1), bool), np.zeros(0, int),
                   np.zeros((0, 1)), tuple(feature_names), (), np.zeros((0, 1)))


def _variant_names(variant: str) -> tuple[str, ...]:
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r} (expected one of {VARIANTS})")
    if variant == "no_interaction":
        return tuple(n for n in FEATURE_NAMES if n != INTERACTION)
    return tuple(FEATURE_NAMES)


def variant_environment(config: ProtocolConfig, variant: str) -> EnvironmentConfig:
    """The environment model of a variant (no_reactive: pure log replay)."""
    if ROLLOUT_KIND[variant] == "no_reactive":
        return replace(config.environment, neighbour_mode="log")
    return config.environment


def variant_scene(scene: Scene, road: Road, config: ProtocolConfig, variant: str) -> Scene:
    """The scene a variant rolls out in (forecast: neighbours replaced by the forecast)."""
    if ROLLOUT_KIND[variant] == "forecast":
        return scene_with_forecast(scene, road, config.forecast_model)
    return scene


def _errors(ro: Rollout, scene: Scene, config: ProtocolConfig) -> tuple[np.ndarray, np.ndarray]:
    """(FDE, ADE) [m] per entry: at the last executed step ('stop') or at the horizon."""
    S = ro.steps
    d = np.hypot(ro.x - scene.ego_x[None, :S + 1], ro.y - scene.ego_y[None, :S + 1])  # (M, S+1)
    M = ro.n_candidates
    if config.fde_at == "stop":
        fde = d[np.arange(M), ro.stop_step]
        mask = ro.executed.copy()
    else:
        fde = d[:, S]
        mask = np.ones_like(d, bool)
    mask[:, 0] = False
    ade = np.where(mask, d, 0.0).sum(1) / np.maximum(mask.sum(1), 1)
    return fde, ade


def scene_entries(scene: Scene, road: Road, config: ProtocolConfig, variant: str = "proposed",
                  rng: np.random.Generator | None = None) -> dict:
    """The entries of one scene: sampled candidates plus the human polynomial (last), all rolled
    out in the variant's environment.

    Returns features (M+1, K) raw, fde and ade (M+1,) [m], human_index (= M), candidates,
    rollout, scene (the one rolled out in), feature_names, valid_demo (the human rollout did not
    crash/leave the road and its FDE <= max_demo_fde_m).
    """
    names = _variant_names(variant)
    if rng is None:
        rng = scene_rng(config, scene)
    env = variant_environment(config, variant)
    sc = variant_scene(scene, road, config, variant)
    cands = concat_candidates(sample_candidates(sc, road, config.sampling, rng),
                              human_candidate(sc, config.sampling))
    ro = rollout(sc, cands, road, env)
    feats = compute_features(ro, sc, road, env, names)
    fde, ade = _errors(ro, sc, config)
    h = len(cands) - 1
    valid = bool(~ro.terminated[h] and np.isfinite(fde[h]) and fde[h] <= config.max_demo_fde_m)
    return {"features": feats, "fde": fde, "ade": ade, "human_index": h, "candidates": cands,
            "rollout": ro, "scene": sc, "feature_names": names, "valid_demo": valid}


def _scene_digest(h: "hashlib._Hash", scene: Scene) -> None:
    h.update(scene.scene_id.encode())
    for f in fields(scene):
        v = getattr(scene, f.name)
        if isinstance(v, np.ndarray):
            h.update(np.ascontiguousarray(v).tobytes())
        else:
            h.update(repr(v).encode())


def buffer_key(scenes: Sequence[Scene], config: ProtocolConfig, variant: str) -> str:
    """Hash of (scene ids + arrays, the buffer-relevant config, rollout kind)."""
    h = hashlib.sha1(CACHE_VERSION.encode())
    relevant = {"sampling": config.sampling, "environment": variant_environment(config, variant),
                "seed": config.seed, "fde_at": config.fde_at, "kind": ROLLOUT_KIND[variant],
                "forecast_model": config.forecast_model, "max_fde": config.max_demo_fde_m}
    h.update(json.dumps(plain_data(relevant), sort_keys=True, default=str).encode())
    for s in scenes:
        _scene_digest(h, s)
    return h.hexdigest()


def _build_full(scenes: Sequence[Scene], road: Road, config: ProtocolConfig, kind: str
                ) -> ProtocolBuffer:
    """Buffer of all 8 features, human included, for one rollout kind."""
    feats, fdes, ades, hidx = [], [], [], []
    for s in scenes:                     # scenes are independent; rollouts vectorized inside
        e = scene_entries(s, road, config, kind)
        feats.append(e["features"])
        fdes.append(e["fde"])
        ades.append(e["ade"])
        hidx.append(e["human_index"])
    if not scenes:
        return ProtocolBuffer.empty(FEATURE_NAMES)
    base = FeatureBuffer.stack(feats, hidx, fdes, FEATURE_NAMES, [s.scene_id for s in scenes])
    M = base.features.shape[1]
    ade = np.stack([np.pad(np.asarray(a, float), (0, M - len(a)), constant_values=np.nan)
                    for a in ades])
    return ProtocolBuffer(base.features, base.mask, base.human_index, base.fde,
                          base.feature_names, base.scene_ids, ade)


def _load_cached(path: Path) -> ProtocolBuffer | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return ProtocolBuffer(z["features"], z["mask"], z["human_index"], z["fde"],
                                  tuple(str(s) for s in z["feature_names"]),
                                  tuple(str(s) for s in z["scene_ids"]), z["ade"])
    except (OSError, KeyError, ValueError):
        return None


def _save_cached(buf: ProtocolBuffer, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + f".tmp{_stable_int(time.time_ns())}.npz")
    np.savez_compressed(tmp, features=buf.features, mask=buf.mask, human_index=buf.human_index,
                        fde=buf.fde, feature_names=np.array(buf.feature_names),
                        scene_ids=np.array(buf.scene_ids, dtype=str), ade=buf.ade)
    tmp.replace(path)                    # atomic: parallel workers never read a partial file


def _strip_human(buf: ProtocolBuffer) -> ProtocolBuffer:
    """The same buffer without the human entries (human_index -1)."""
    keep = buf.mask.copy()
    has = buf.human_index >= 0
    keep[np.flatnonzero(has), buf.human_index[has]] = False
    feats = [buf.features[s][keep[s]] for s in range(buf.n_scenes)]
    fde = [buf.fde[s][keep[s]] for s in range(buf.n_scenes)]
    ade = [buf.ade[s][keep[s]] for s in range(buf.n_scenes)] if buf.ade is not None else None
    if buf.n_scenes == 0:
        return buf
    base = FeatureBuffer.stack(feats, [-1] * buf.n_scenes, fde, buf.feature_names, buf.scene_ids)
    M = base.features.shape[1]
    A = None if ade is None else np.stack(
        [np.pad(a, (0, M - len(a)), constant_values=np.nan) for a in ade])
    return ProtocolBuffer(base.features, base.mask, base.human_index, base.fde,
                          base.feature_names, base.scene_ids, A)


def build_buffer(scenes: Sequence[Scene], road: Road, config: ProtocolConfig,
                 variant: str = "proposed", include_human: bool = True,
                 cache_dir: str | Path | None = None) -> ProtocolBuffer:
    """Feature buffer of ``scenes`` for ``variant`` (features of that variant only).

    Cached on disk (``<cache_dir>/<hash>.npz``) by :func:`buffer_key` when ``cache_dir`` is given;
    no_interaction shares the proposed cache entry.
    """
    names = _variant_names(variant)
    kind = ROLLOUT_KIND[variant]
    full = None
    path = None
    if cache_dir is not None and scenes:
        path = Path(cache_dir) / f"{buffer_key(scenes, config, kind)}.npz"
        if path.exists():
            full = _load_cached(path)
    if full is None:
        full = _build_full(scenes, road, config, kind)
        if path is not None:
            _save_cached(full, path)
    buf = full if names == full.feature_names else full.select_features(names)
    return buf if include_human else _strip_human(buf)


def valid_demos(buffer: FeatureBuffer, config: ProtocolConfig) -> np.ndarray:
    """(S,) bool: the human entry did not crash/leave the road and its FDE <= max_demo_fde_m."""
    S = buffer.n_scenes
    if S == 0:
        return np.zeros(0, bool)
    h = buffer.human_index
    if np.any(h < 0):
        raise ValueError("valid_demos needs a human entry in every scene")
    ci = buffer.feature_names.index(COLLISION)
    crashed = buffer.features[np.arange(S), h, ci] > 0
    fde = buffer.fde[np.arange(S), h]
    return ~crashed & np.isfinite(fde) & (fde <= config.max_demo_fde_m)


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


def driver_scenes(tracks: TrackSet, road: Road, ego_id: int, config: ProtocolConfig) -> list[Scene]:
    """All scenes of one driver in the config's mode."""
    return extract_scenes(tracks, road, int(ego_id), mode=config.mode, steps=config.scene_steps,
                          n_paper=n_paper_starts(tracks, ego_id, config),
                          neighbour_range_m=config.neighbour_range_m)


def driver_split(tracks: TrackSet, road: Road, ego_id: int, config: ProtocolConfig
                 ) -> tuple[list[Scene], list[Scene]]:
    """(train, test) scenes of one driver; the split seed is derived from the config seed and
    the driver key (independent of the order drivers are processed in)."""
    scenes = driver_scenes(tracks, road, ego_id, config)
    seed = _stable_int(config.seed, driver_key(tracks, ego_id))
    return split_scenes(scenes, config.mode, config.n_train, seed=seed)


def evaluate(weights: RewardWeights, buffer: FeatureBuffer, k: int = 3) -> dict:
    """Per-scene metrics of ``weights`` on ``buffer`` (arrays (S,)) and their means.

    hl: min FDE of the top-k among the generated candidates (human excluded, the test protocol);
    hl_with_human: the same ranking all entries incl. the human (training HL as the paper, P8);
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
    cols = [buffer.feature_names.index(n) for n in weights.feature_names]
    r = normalize(buffer.features[..., cols], weights.feature_scales) @ weights.weights
    m_all = buffer.mask
    has_h = buffer.human_index >= 0
    m_gen = m_all.copy()
    m_gen[np.flatnonzero(has_h), buffer.human_index[has_h]] = False
    p_all = probabilities(r, mask=m_all)
    p_gen = probabilities(r, mask=m_gen)
    out["hl"] = np.asarray(human_likeness(buffer.fde, p_gen, k=k, mask=m_gen), float)
    out["hl_with_human"] = np.asarray(human_likeness(buffer.fde, p_all, k=k, mask=m_all), float)
    out["top1_fde"] = np.asarray(human_likeness(buffer.fde, p_gen, k=1, mask=m_gen), float)
    ade = getattr(buffer, "ade", None)
    out["top1_ade"] = (np.asarray(human_likeness(ade, p_gen, k=1, mask=m_gen), float)
                       if ade is not None else np.full(S, np.nan))
    ll = np.full(S, np.nan)
    if has_h.any():
        ll[has_h] = demo_log_likelihood(p_all[has_h], buffer.human_index[has_h])
    out["log_likelihood"] = ll
    for n in ("hl", "hl_with_human", "top1_fde", "top1_ade", "log_likelihood"):
        v = out[n]
        out[n + "_mean"] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
    return out


def _baseline_step(config: ProtocolConfig) -> int | None:
    n = config.environment.n_steps
    return None if n is None else min(int(n), config.scene_steps)


def _irl_for(config: ProtocolConfig) -> IRLConfig:
    """IRL config with the protocol's hl_k; its seed is kept (same init for every driver, so a
    fit does not depend on the order drivers are processed in)."""
    return replace(config.irl, hl_k=config.hl_k)


@dataclass
class DriverResult:
    """One driver's personalized fit for one variant."""

    driver_id: str
    weights: RewardWeights | None
    history: dict
    train_metrics: dict
    test_metrics: dict
    n_train: int
    n_test: int
    n_dropped: int
    variant: str = "proposed"
    train_buffer: FeatureBuffer | None = None   # after the validity filter
    test_buffer: FeatureBuffer | None = None


def _fit(buffer: FeatureBuffer, config: ProtocolConfig, driver_id: str
         ) -> tuple[RewardWeights | None, dict]:
    if buffer.n_scenes == 0:
        return None, {}
    return fit_maxent(buffer, _irl_for(config), driver_id=driver_id)


def fit_driver(tracks: TrackSet, road: Road, ego_id: int, config: ProtocolConfig,
               variant: str = "proposed", cache_dir: str | Path | None = None) -> DriverResult:
    """Split, build buffers, filter the training demos, fit and evaluate one driver."""
    key = driver_key(tracks, ego_id)
    train, test = driver_split(tracks, road, ego_id, config)
    tr = build_buffer(train, road, config, variant, cache_dir=cache_dir)
    te = build_buffer(test, road, config, variant, cache_dir=cache_dir)
    ok = valid_demos(tr, config)
    tr_kept = tr.select(ok)
    w, hist = _fit(tr_kept, config, key)
    empty = {"n_scenes": 0}
    return DriverResult(key, w, hist,
                        evaluate(w, tr_kept, config.hl_k) if w is not None else empty,
                        evaluate(w, te, config.hl_k) if w is not None else empty,
                        int(ok.sum()), len(test), int((~ok).sum()), variant, tr_kept, te)


def fit_general(driver_train_buffers: Sequence[FeatureBuffer], config: ProtocolConfig
                ) -> RewardWeights:
    """One reward fitted on the pooled (already filtered) training buffers of many drivers."""
    bufs = [b for b in driver_train_buffers if b.n_scenes > 0]
    if not bufs:
        raise ValueError("no training scenes to pool for the general fit")
    pooled = ProtocolBuffer.concatenate(bufs)
    w, _ = fit_maxent(pooled, _irl_for(config), driver_id="general")
    return w


# ---- the whole protocol -----------------------------------------------------------------------
@dataclass
class ProtocolResult:
    """Everything a report needs: rows per evaluated driver, weights, buffers and tables."""

    rows: pd.DataFrame
    general: dict[str, RewardWeights]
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


def _driver_job(job: tuple) -> dict:
    """One driver's work (module level, picklable for process pools and Dask)."""
    key, role, tracks, road, ego_id, config, variants, cache_dir = job
    t0 = time.perf_counter()
    kinds = sorted({ROLLOUT_KIND[v] for v in variants}, key=list(ROLLOUT_KIND.values()).index)
    if role == "eval":
        train, test = driver_split(tracks, road, ego_id, config)
    else:                                   # pool-only: every scene trains the general model
        train, test = driver_scenes(tracks, road, ego_id, config), []
    out = {"key": key, "role": role, "location": tracks.location, "ego_id": int(ego_id),
           "n_scenes": len(train) + len(test), "n_train_scenes": len(train),
           "n_test": len(test), "overlap": overlap_count(train, test),
           "train": {}, "test": {}, "valid": {}, "test_valid": {}, "personalized": {},
           "history": {}}
    for kind in kinds:
        tr = build_buffer(train, road, config, kind, cache_dir=cache_dir)
        ok = valid_demos(tr, config)
        out["valid"][kind] = ok
        out["train"][kind] = tr.select(ok)
        if role == "eval":
            te = build_buffer(test, road, config, kind, cache_dir=cache_dir)
            out["test"][kind] = te
            out["test_valid"][kind] = valid_demos(te, config)
    for v in variants:
        kind = ROLLOUT_KIND[v]
        names = _variant_names(v)
        out["train"].setdefault(v, out["train"][kind].select_features(names))
        if role == "eval":
            out["test"].setdefault(v, out["test"][kind].select_features(names))
            w, hist = _fit(out["train"][v], config, key)
            out["personalized"][v] = w
            out["history"][v] = hist
    if role == "eval":
        out["baselines"] = evaluate_baselines(test, road, _baseline_step(config))
        out["baselines_train"] = evaluate_baselines(train, road, _baseline_step(config),
                                                    names=())      # the humans' rate only
    out["seconds"] = time.perf_counter() - t0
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


def _resolve_drivers(sources, drivers) -> list[tuple[int, int]]:
    out = []
    for d in drivers:
        hit = False
        for si, (tracks, _road) in enumerate(sources):
            ids = tracks.vehicle_ids()
            if isinstance(d, str) and ":" in d:
                loc, _, vid = d.rpartition(":")
                if loc == tracks.location and int(vid) in ids:
                    out.append((si, int(vid)))
                    hit = True
            elif int(d) in ids:
                out.append((si, int(d)))
                hit = True
        if not hit:
            raise ConfigError(f"driver {d!r} is in none of the sources", field="drivers")
    return out


def source_summary(tracks: TrackSet) -> dict:
    """What the data note says about one source: file, road, vehicles, time span, sampling."""
    t = tracks.t0_s + tracks.frame * tracks.dt_s
    return {"location": tracks.location, "source": tracks.source,
            "n_vehicles": int(len(tracks.vehicle_ids())), "synthetic": bool(tracks.synthetic),
            "t_start_s": float(t.min()) if len(t) else float("nan"),
            "t_end_s": float(t.max()) if len(t) else float("nan"), "dt_s": float(tracks.dt_s)}


def _shrink(evals: list, results: list, general: dict[str, RewardWeights],
            config: ProtocolConfig
            ) -> tuple[dict[str, dict[str, RewardWeights]], dict[str, StrengthChoice]]:
    """Shrunk personalized weights of every evaluated driver and variant, with the prior
    strength chosen by cross-validation over the drivers' training scenes only (the CV priors
    are general fits without the held-out driver's group)."""
    shrunk: dict[str, dict[str, RewardWeights]] = {r["key"]: {} for r in evals}
    strengths: dict[str, StrengthChoice] = {}
    irl = _irl_for(config)
    for v, g in general.items():
        trains = {r["key"]: r["train"][v] for r in evals}
        priors = cv_priors(trains, [r["train"][v] for r in results],
                           [r["key"] for r in results], lambda b: fit_general(b, config),
                           config.shrinkage.prior_groups)
        strengths[v] = choose_strength(trains, priors, irl, config.shrinkage)
        for key, buf in trains.items():
            shrunk[key][v] = shrunk_fit(buf, g, strengths[v].strength, irl, key)[0]
    return shrunk, strengths


def _nanmean(v) -> float:
    v = np.asarray(v, float)
    return float(np.nanmean(v)) if v.size and np.isfinite(v).any() else float("nan")


def _gather(results: Iterable) -> list:
    """Results of a mapper; Dask-style futures are resolved."""
    return [r.result() if callable(getattr(r, "result", None)) else r for r in results]


def run_protocol(sources: Sequence[tuple[TrackSet, Road]], config: ProtocolConfig,
                 drivers: Sequence[int | str] | None = None,
                 variants: Sequence[str] = VARIANTS, map_fn: Callable = map,
                 cache_dir: str | Path | None = None) -> ProtocolResult:
    """Run the whole protocol on ``sources`` (each a TrackSet and its Road).

    drivers: None = every driver with enough scenes (per source, see ProtocolConfig) plus the
    pool-only drivers; else driver keys '<location>:<id>' or bare vehicle ids (all sources), each
    evaluated if it has at least 2 scenes. ``map_fn(fn, jobs)`` runs the per-driver jobs (e.g. a
    process pool's map, or a Dask client's map; futures are gathered); results do not depend on it.
    Jobs are tuples (driver key, role, tracks, road, ego id, config, variants, cache_dir) for the
    module-level ``_driver_job``; with Dask pass ``pure=False`` or scatter the TrackSets first.
    """
    t_start = time.perf_counter()
    variants = tuple(dict.fromkeys(["proposed", *variants]))
    for v in variants:
        _variant_names(v)
    if drivers is None:
        ev, pool = eligible_drivers(sources, config)
    else:
        ev, pool = _resolve_drivers(sources, drivers), []
    jobs = [(driver_key(sources[si][0], vid), role, sources[si][0], sources[si][1], vid, config,
             variants, cache_dir) for role, lst in (("eval", ev), ("pool", pool)) for si, vid in lst]
    results = _gather(map_fn(_driver_job, jobs))
    t_jobs = time.perf_counter() - t_start
    evals = [r for r in results if r["role"] == "eval" and r["n_train_scenes"] > 0
             and r["n_test"] > 0]

    general: dict[str, RewardWeights] = {}
    pool_n: dict[str, int] = {}
    for v in variants:
        bufs = [r["train"][v] for r in results if r["train"][v].n_scenes > 0]
        pool_n[v] = int(sum(b.n_scenes for b in bufs))
        if bufs:
            general[v] = fit_general(bufs, config)

    shrunk, strengths = _shrink(evals, results, general, config)
    k = config.hl_k
    rows, personalized, buffers, baselines = [], {}, {}, {}
    for r in evals:
        key = r["key"]
        row: dict[str, Any] = {"driver": key, "location": r["location"], "ego_id": r["ego_id"],
                               "n_scenes": r["n_scenes"], "n_train_scenes": r["n_train_scenes"],
                               "n_test": r["n_test"], "test_overlapping_train": r["overlap"]}
        for kind, ok in r["valid"].items():
            row[f"n_train_{kind}"] = int(ok.sum())
            row[f"n_dropped_{kind}"] = int((~ok).sum())
        personalized[key] = {v: w for v, w in r["personalized"].items() if w is not None}
        buffers[key] = {v: {"train": r["train"][v], "test": r["test"][v]} for v in variants}
        baselines[key] = r["baselines"].fde_m
        for v in variants:
            tv = r["test_valid"][ROLLOUT_KIND[v]]
            for model, w in (("personalized", r["personalized"].get(v)),
                             ("shrunk", shrunk[key].get(v)), ("general", general.get(v))):
                p = f"{model}_{v}"
                tr_m = evaluate(w, r["train"][v], k) if w is not None else None
                te_m = evaluate(w, r["test"][v], k) if w is not None else None
                row[f"{p}_hl_train"] = tr_m["hl_with_human_mean"] if tr_m else np.nan
                row[f"{p}_hl_train_no_human"] = tr_m["hl_mean"] if tr_m else np.nan
                row[f"{p}_ll_train"] = tr_m["log_likelihood_mean"] if tr_m else np.nan
                row[f"{p}_hl_test"] = te_m["hl_mean"] if te_m else np.nan
                row[f"{p}_hl_test_valid"] = (_nanmean(te_m["hl"][tv]) if te_m and tv.any()
                                             else np.nan)
                row[f"{p}_top1_fde_test"] = te_m["top1_fde_mean"] if te_m else np.nan
                row[f"{p}_top1_ade_test"] = te_m["top1_ade_mean"] if te_m else np.nan
                row[f"{p}_ll_test"] = te_m["log_likelihood_mean"] if te_m else np.nan
        if "forecast" in variants:           # Table 3: proposed weights tested with forecasting
            for model, w in (("personalized", r["personalized"].get("proposed")),
                             ("general", general.get("proposed"))):
                te_m = evaluate(w, r["test"]["forecast"], k) if w is not None else None
                row[f"{model}_proposed_hl_test_forecast"] = te_m["hl_mean"] if te_m else np.nan
        for v in variants:
            w = shrunk[key].get(v)
            row[f"shrunk_{v}_strength"] = w.summary.get("prior_strength", np.nan) if w else np.nan
        row.update(baseline_row(r["baselines"]))
        row["human_lc_train"] = int(r["baselines_train"].lane_change["human"].sum())
        rows.append(row)
    df = pd.DataFrame(rows)
    if len(df):
        df = df.sort_values("driver", kind="stable").reset_index(drop=True)
    result = ProtocolResult(
        rows=df, general=general, personalized=personalized, shrunk=shrunk, strengths=strengths,
        tables={}, buffers=buffers,
        baselines=baselines, config=config, variants=variants,
        sources=[source_summary(t) for t, _ in sources],
        pool=pool_n)
    result.tables = make_tables(df, variants)
    n_pool = sum(1 for r in results if r["role"] == "pool")
    result.timing = {"jobs_s": t_jobs, "total_s": time.perf_counter() - t_start,
                     "n_jobs": len(jobs), "n_eval_drivers": len(evals), "n_pool_drivers": n_pool,
                     "job_seconds_sum": float(sum(r["seconds"] for r in results))}
    return result


# ---- tables -----------------------------------------------------------------------------------
def _col(df: pd.DataFrame, name: str) -> np.ndarray:
    return df[name].to_numpy(float) if name in df else np.full(len(df), np.nan)


def _stat_row(label: str, values: np.ndarray, paper: float | None) -> dict:
    s = mean_std_ci(values)
    return {"method": label, "n_drivers": s["n"], "mean": s["mean"], "std": s["std"],
            "ci_low": s["ci_low"], "ci_high": s["ci_high"],
            "paper": np.nan if paper is None else paper}


# headline methods: (label, row column, paper value); all compared on the same drivers
HEADLINE = (("personalized (plain)", "personalized_proposed_hl_test", PAPER_FIG7["personalized"]),
            ("personalized (shrunk)", "shrunk_proposed_hl_test", None),
            ("general", "general_proposed_hl_test", PAPER_FIG7["general"]),
            ("idm", "idm_hl_test", None),
            ("idm_mobil", "idm_mobil_hl_test", PAPER_FIG7["idm_mobil"]),
            ("idm_mobil_calibrated", "idm_mobil_calibrated_hl_test", None),
            ("constant_velocity", "constant_velocity_hl_test", PAPER_FIG7["constant_velocity"]))


def common_drivers(df: pd.DataFrame) -> np.ndarray:
    """(n,) bool: drivers with a finite test HL for every headline method (one driver set)."""
    ok = np.ones(len(df), bool)
    for _, col, _ in HEADLINE:
        ok &= np.isfinite(_col(df, col))
    return ok


@dataclass(frozen=True)
class PairedComparison:
    """A paired t-test of method a against method b over the same drivers, with its direction."""

    a: str
    b: str
    n: int
    mean_diff_m: float           # mean over drivers of HL(a) - HL(b) [m]
    t: float
    p: float

    @property
    def statement(self) -> str:
        if not np.isfinite(self.p):
            if self.n >= 2 and self.mean_diff_m == 0.0:
                return (f"{self.a} identical to {self.b} on all {self.n} drivers (the "
                        "cross-validated prior strength keeps the general weights)")
            return f"{self.a} vs {self.b}: not testable ({self.n} drivers)"
        word = "worse" if self.mean_diff_m > 0 else "better"
        sig = "significant at 0.05" if self.p < 0.05 else "not significant at 0.05"
        return (f"{self.a} {word} than {self.b} by {abs(self.mean_diff_m):.3f} m "
                f"(paired t-test over {self.n} drivers: t = {self.t:.2f}, p = {self.p:.2g}, {sig})")


def compare(df: pd.DataFrame, a: str, b: str) -> PairedComparison:
    """Paired comparison of two headline methods (by label) on the common drivers."""
    cols = {label: col for label, col, _ in HEADLINE}
    ok = common_drivers(df)
    x, y = _col(df, cols[a])[ok], _col(df, cols[b])[ok]
    if ok.sum() < 2 or np.allclose(x, y):
        d = float(np.mean(x - y)) if ok.any() else float("nan")
        return PairedComparison(a, b, int(ok.sum()), d, float("nan"), float("nan"))
    tt = paired_t_test(x, y)
    return PairedComparison(a, b, tt["n"], tt["mean_diff"], tt["t"], tt["p"])


def make_tables(rows: pd.DataFrame, variants: Sequence[str] = VARIANTS) -> dict[str, pd.DataFrame]:
    """The paper's Fig. 7 (plain and shrunk personalized, general, baselines, on the same
    drivers) and Tables 1-3 from the per-driver rows (mean over drivers)."""
    df = rows
    ok = common_drivers(df)
    f7 = pd.DataFrame([_stat_row(label, _col(df, col)[ok], paper)
                       for label, col, paper in HEADLINE])
    tests = [compare(df, a, "general") for a in ("personalized (plain)", "personalized (shrunk)")]
    pad = [np.nan] * (len(HEADLINE) - 3)
    f7["t_vs_general"] = [tests[0].t, tests[1].t, np.nan, *pad]
    f7["p_vs_general"] = [tests[0].p, tests[1].p, np.nan, *pad]
    f7["diff_vs_general"] = [tests[0].mean_diff_m, tests[1].mean_diff_m, 0.0, *pad]
    df = df[ok].reset_index(drop=True)        # Tables 1-3 on the same drivers as Fig. 7
    cv = _col(rows, "constant_velocity_hl_test")[ok]
    with np.errstate(divide="ignore", invalid="ignore"):      # identical pairs: p is NaN
        f7["p_vs_cv"] = [paired_t_test(_col(rows, col)[ok], cv)["p"]
                         if label.startswith("idm") and np.isfinite(cv).sum() >= 2 else np.nan
                         for label, col, _ in HEADLINE]

    def table(model: str, paper: dict) -> pd.DataFrame:
        out = []
        for v in ("proposed", "no_interaction", "no_reactive"):
            p = f"{model}_{v}"
            pub = paper[v]
            out.append({"method": v,
                        "hl_train": _nanmean(_col(df, f"{p}_hl_train")),
                        "hl_train_no_human": _nanmean(_col(df, f"{p}_hl_train_no_human")),
                        "ll_train": _nanmean(_col(df, f"{p}_ll_train")),
                        "hl_test": _nanmean(_col(df, f"{p}_hl_test")),
                        "hl_test_valid_demos": _nanmean(_col(df, f"{p}_hl_test_valid")),
                        "n_drivers": int(np.isfinite(_col(df, f"{p}_hl_test")).sum()),
                        "paper_hl_train": pub[0], "paper_ll_train": pub[1],
                        "paper_hl_test": pub[2]})
        return pd.DataFrame(out)

    t3 = []
    for model in ("personalized", "general"):
        c = _col(df, f"{model}_proposed_hl_test_forecast")
        pub = PAPER_TABLE3[f"proposed_{model}"]
        t3.append({"method": f"proposed ({model}), learned on log replay, tested with forecasting",
                   "hl_train": np.nan, "hl_train_no_human": np.nan, "ll_train": np.nan,
                   "hl_test": _nanmean(c), "n_drivers": int(np.isfinite(c).sum()),
                   "paper_hl_train": np.nan, "paper_ll_train": np.nan, "paper_hl_test": pub[2]})
    for model in ("personalized", "general"):
        p = f"{model}_forecast"
        pub = PAPER_TABLE3[f"forecast_{model}"]
        t3.append({"method": f"w/ forecasting model ({model}), learned and tested with forecasting",
                   "hl_train": _nanmean(_col(df, f"{p}_hl_train")),
                   "hl_train_no_human": _nanmean(_col(df, f"{p}_hl_train_no_human")),
                   "ll_train": _nanmean(_col(df, f"{p}_ll_train")),
                   "hl_test": _nanmean(_col(df, f"{p}_hl_test")),
                   "n_drivers": int(np.isfinite(_col(df, f"{p}_hl_test")).sum()),
                   "paper_hl_train": pub[0], "paper_ll_train": pub[1], "paper_hl_test": pub[2]})
    return {"fig7": f7, "table1": table("personalized", PAPER_TABLE1),
            "table1_shrunk": table("shrunk", PAPER_TABLE1),
            "table2": table("general", PAPER_TABLE2), "table3": pd.DataFrame(t3),
            "baselines": baseline_tables(df) if "n_test" in df else pd.DataFrame()}


def _f(v: Any, nd: int = 3) -> str:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    return "–" if not np.isfinite(x) else f"{x:.{nd}f}"


def data_note(result: "ProtocolResult") -> str:
    """The data actually used, generated from the run's sources (not a fixed text)."""
    parts = []
    by_loc: dict[str, list[dict]] = {}
    for src in result.sources:
        loc = "commonroad" if str(src["location"]).startswith("commonroad") else src["location"]
        by_loc.setdefault(loc, []).append(src)
    for loc, srcs in by_loc.items():
        span = sum(s_["t_end_s"] - s_["t_start_s"] for s_ in srcs)
        names = sorted({Path(str(s_["source"]).split(";")[0]).name or "?" for s_ in srcs})
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        syn = " (synthetic)" if any(s_["synthetic"] for s_ in srcs) else ""
        parts.append(f"{loc}{syn}: {len(srcs)} source(s) ({shown}), "
                     f"{sum(s_['n_vehicles'] for s_ in srcs)} vehicles, "
                     f"{span:.1f} s of data in total (t = {min(s_['t_start_s'] for s_ in srcs):.1f}"
                     f" .. {max(s_['t_end_s'] for s_ in srcs):.1f} s), "
                     f"grid {srcs[0]['dt_s']:.2f} s")
    return ("Data used: " + "; ".join(parts) + ". The paper used 100 full US-101 07:50-08:05 "
            "passes (50-70 s at 10 Hz); where the data differ, the paper columns are the published "
            "values (reference-method.md §7) and not directly comparable.")


def uniform_log_likelihood(result: "ProtocolResult") -> float:
    """Mean log P(human) of a uniform policy over the actual training partitions (-log M)."""
    vals = [-np.log(b["train"].mask[s].sum()) for d in result.buffers.values()
            for b in (d.get("proposed", {}),) if "train" in b
            for s in range(b["train"].n_scenes)]
    return float(np.mean(vals)) if vals else float("nan")


def warnings_for(result: "ProtocolResult") -> list[str]:
    """What a user must be told about this run (printed on the console and in the report)."""
    out = []
    rows = result.rows
    if not len(rows):
        return ["no driver could be evaluated (too few scenes per driver)"]
    n_all, n_ok = len(rows), int(common_drivers(rows).sum())
    if n_ok < n_all:
        out.append(f"{n_all - n_ok} of {n_all} evaluated drivers lack a method's test HL (e.g. no "
                   "valid training demo for the plain personalized fit) and are left out of the "
                   "comparison, for every method")
    med = float(np.median(rows["n_train_proposed"])) if "n_train_proposed" in rows else np.nan
    for c in (compare(rows, "personalized (plain)", "general"),
              compare(rows, "personalized (shrunk)", "general")):
        if np.isfinite(c.p) and c.mean_diff_m > 0 and c.p < 0.05:
            out.append(f"{c.a} worse than general (p = {c.p:.2g}): too few scenes per driver "
                       f"(median {med:.0f} valid training scenes); use the shrunk or general model")
    return out


def format_tables(result: ProtocolResult) -> str:
    """Markdown tables in the paper's form, with the paper's published numbers beside ours."""
    t = result.tables
    cfg = result.config
    rows = result.rows
    lines = [f"# drivirl protocol: mode `{cfg.mode}`", ""]
    n_eval = len(rows)
    locs = rows["location"].map(lambda s: "commonroad" if str(s).startswith("commonroad") else s) \
        if n_eval else pd.Series([], dtype=str)
    lines.append(f"Evaluated drivers: {n_eval} ({', '.join(f'{k}: {v}' for k, v in locs.value_counts().sort_index().items())}); "
                 f"general pool (training scenes after the validity filter): "
                 + ", ".join(f"{v} {n}" for v, n in result.pool.items()) + ".")
    if n_eval:
        drop = {c[len('n_dropped_'):]: int(rows[c].sum()) for c in rows if c.startswith("n_dropped_")}
        lines.append(f"Training demos dropped by the validity filter (crash or FDE > "
                     f"{cfg.max_demo_fde_m} m, evaluated drivers): "
                     + ", ".join(f"{k} {v}" for k, v in drop.items())
                     + f"; test scenes sharing a frame with a training scene: "
                     f"{int(rows['test_overlapping_train'].sum())} of {int(rows['n_test'].sum())}.")
    ok = common_drivers(rows) if n_eval else np.zeros(0, bool)
    lines += ["", "## Fig. 7: human likeness on test scenes [m] (mean over drivers of per-driver "
              f"means; the same {int(ok.sum())} drivers for every method)", "",
              "| method | drivers | mean | std | 95% CI | vs general | p vs CV (paired) | "
              "paper mean |",
              "|---|---|---|---|---|---|---|---|"]
    for _, r in t["fig7"].iterrows():
        d = r["diff_vs_general"]
        vs = "–" if not np.isfinite(d) or r["method"] == "general" else \
            f"{d:+.3f} m (p = {_f(r['p_vs_general'], 4)})"
        lines.append(f"| {r['method']} | {r['n_drivers']} | {_f(r['mean'])} | {_f(r['std'])} | "
                     f"[{_f(r['ci_low'])}, {_f(r['ci_high'])}] | {vs} | {_f(r.get('p_vs_cv'), 4)} | "
                     f"{_f(r['paper'])} |")
    if n_eval:
        for a_ in ("personalized (plain)", "personalized (shrunk)"):
            lines.append(f"\n{compare(rows, a_, 'general').statement} (paper: personalized "
                         "better, p < 0.001).")
        for v, ch in result.strengths.items():
            lines.append(f"\nShrinkage prior strength ({v}): {ch.strength:g}, chosen by blocked "
                         f"{result.config.shrinkage.max_folds}-fold CV over {ch.n_drivers} drivers' "
                         f"training scenes ({ch.n_folds} folds); held-out HL per strength: "
                         + ", ".join(f"{g:g}: {_f(h)}" for g, h in
                                     zip(ch.strengths, ch.cv_human_likeness_m)) + " m.")
    warn = warnings_for(result)
    if warn:
        lines += ["", "**Warnings:**", ""] + [f"- {w}" for w in warn]
    head = ("| method | HL train (with human, P8) | HL train (no human) | LL train | HL test | "
            "HL test (valid demos) | drivers | paper HL train | paper LL train | paper HL test |")
    sep = "|---|---|---|---|---|---|---|---|---|---|"
    for name, title in (("table1", "Table 1: personalized (plain)"),
                        ("table1_shrunk", "Table 1b: personalized (shrunk to the general prior)"),
                        ("table2", "Table 2: general")):
        lines += ["", f"## {title}", "", head, sep]
        for _, r in t[name].iterrows():
            lines.append(f"| {r['method']} | {_f(r['hl_train'])} | {_f(r['hl_train_no_human'])} | "
                         f"{_f(r['ll_train'])} | {_f(r['hl_test'])} | {_f(r['hl_test_valid_demos'])} | "
                         f"{r['n_drivers']} | {_f(r['paper_hl_train'])} | {_f(r['paper_ll_train'])} | "
                         f"{_f(r['paper_hl_test'])} |")
    lines += ["", "## Table 3: with the IDM+MOBIL forecasting model instead of log replay", "",
              "| method | HL train (with human) | HL train (no human) | LL train | HL test | drivers | "
              "paper HL train | paper LL train | paper HL test |",
              "|---|---|---|---|---|---|---|---|---|"]
    for _, r in t["table3"].iterrows():
        lines.append(f"| {r['method']} | {_f(r['hl_train'])} | {_f(r['hl_train_no_human'])} | "
                     f"{_f(r['ll_train'])} | {_f(r['hl_test'])} | {r['n_drivers']} | "
                     f"{_f(r['paper_hl_train'])} | {_f(r['paper_ll_train'])} | {_f(r['paper_hl_test'])} |")
    if len(t.get("baselines", ())):
        lines += format_baseline_table(t["baselines"])
    lines += ["", "Notes: HL = min FDE [m] over the top-3 candidates; the test HL ranks the generated "
              "candidates only; training HL is given with the human rollout among the ranked entries "
              "(paper parity, P8) and without it. LL = mean log P(human) with the human in the partition "
              f"(uniform over this run's partitions: {_f(uniform_log_likelihood(result), 2)}). FDE taken at the {'last executed step' if cfg.fde_at == 'stop' else 'horizon'}. "
              "General weights are fitted on the pooled training scenes (incl. pool-only drivers) and "
              "evaluated on each driver's personalized test scenes (P3 fix); its train columns are "
              "averaged over the evaluated drivers' own training scenes.", "", data_note(result), ""]
    return "\n".join(lines)


# ---- CLI --------------------------------------------------------------------------------------
def load_sources(data: str | Path, which: str = "all") -> list[tuple[TrackSet, Road]]:
    """(TrackSet, Road) of the I-80 file and/or each CommonRoad scenario of a data directory."""
    from drivirl_nodes.pipeline.datasets import commonroad_files, data_dir, i80_file
    root = data_dir(data)
    if root is None:
        raise DataError("data directory not found", path=str(data))
    out: list[tuple[TrackSet, Road]] = []
    if which in ("i80", "all") and i80_file(root).exists():
        from drivirl_nodes.pipeline.sources import load_source
        src = load_source(i80_file(root))
        out.append((src.tracks, src.road))
    if which in ("commonroad", "all"):
        from drivirl_nodes.core.commonroad import read_commonroad
        for p in commonroad_files(root):
            out.append(read_commonroad(p))
    if not out:
        raise DataError(f"no {which} data in the directory", path=str(root))
    return out


def _is_bag(path: Path) -> bool:
    return (path.is_dir() and ((path / "metadata.yaml").exists() or any(path.glob("*.mcap")))) \
        or path.suffix == ".mcap"


def cli_sources(data: str | None, which: Sequence[str], location: str | None
                ) -> list[tuple[TrackSet, Road]]:
    """Sources of the CLI: shared-data selections (i80 | commonroad | all, from ``data``) and
    any files / directories / bags, each loaded by the replay's loaders."""
    from drivirl_nodes.pipeline import training
    out: list[tuple[TrackSet, Road]] = []
    for item in which:
        if item in ("i80", "commonroad", "all"):
            if data is None:
                raise ConfigError(f"--source {item} needs --data", field="data")
            out += load_sources(data, item)
            continue
        p = Path(item).expanduser()
        if not p.exists():
            raise DataError("source not found", path=str(p))
        bags, files = ([p], []) if _is_bag(p) else ([], [p])
        out += training.load_sources(bags, files, location)[0]
    return out


def _round_robin(ev: list[tuple[int, int]], n: int) -> list[tuple[int, int]]:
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


def main(argv: Sequence[str] | None = None) -> int:
    """python -m drivirl_nodes.pipeline.protocol --data DIR [--mode paper|clean] ... (prints tables)."""
    ap = argparse.ArgumentParser(prog="python -m drivirl_nodes.pipeline.protocol",
                                 description="Run the paper's IRL protocol on real data.")
    ap.add_argument("--data", default=None, help="data directory ($DRIVIRL_DATA layout)")
    ap.add_argument("--mode", choices=("paper", "clean"), default="clean")
    ap.add_argument("--source", nargs="+", default=["all"],
                    help="i80 | commonroad | all (from --data), or any files, directories and "
                         "bags the replay accepts, several at once")
    ap.add_argument("--location", default=None,
                    help="road of --source files whose name does not say it (us-101, i-80)")
    ap.add_argument("--drivers", nargs="*", default=None,
                    help="driver keys '<location>:<id>' or vehicle ids (default: all eligible)")
    ap.add_argument("--min-scenes", type=int, default=None,
                    help="minimum scenes per evaluated driver, all sources (default: per source)")
    ap.add_argument("--max-drivers", type=int, default=None,
                    help="evaluate at most N drivers (round-robin over sources, no pool-only)")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--workers", type=int, default=1,
                    help="Dask LocalCluster worker processes for the driver jobs (1 = serial)")
    ap.add_argument("--scheduler", default="", help="address of a running Dask scheduler")
    ap.add_argument("--cache-dir", default=None, help="feature buffer cache directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write tables.md, rows.csv and weights here")
    ap.add_argument("--calibrate-mobil", action="store_true",
                    help="only print the MOBIL calibration grid on the clean training windows")
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--calibrate-mobil" in argv:
        from drivirl_nodes.pipeline import baseline_eval
        argv.remove("--calibrate-mobil")
        return baseline_eval.main(argv)
    a = ap.parse_args(argv)

    t0 = time.perf_counter()
    sources = cli_sources(a.data, a.source, a.location)
    t_load = time.perf_counter() - t0
    kw: dict[str, Any] = {"seed": a.seed}
    if a.min_scenes is not None:
        kw.update(min_scenes=a.min_scenes, min_scenes_short=a.min_scenes)
    config = (ProtocolConfig.paper if a.mode == "paper" else ProtocolConfig.clean)(**kw)
    config = replace(config, irl=replace(config.irl, seed=a.seed))
    drivers = a.drivers
    if drivers is None and a.max_drivers is not None:
        ev, _ = eligible_drivers(sources, config)
        drivers = [driver_key(sources[si][0], vid) for si, vid in _round_robin(ev, a.max_drivers)]

    if a.workers > 1 or a.scheduler:
        # Parallel drivers on Dask distributed (a LocalCluster, or a running scheduler);
        # imported here so the core itself stays free of the engine.
        from drivirl_nodes.pipeline.training import parallel_map
        with parallel_map(a.scheduler or "local", a.workers, progress=False) as map_fn:
            res = run_protocol(sources, config, drivers, a.variants, map_fn=map_fn,
                               cache_dir=a.cache_dir)
    else:
        res = run_protocol(sources, config, drivers, a.variants, cache_dir=a.cache_dir)
    from drivirl_nodes.pipeline import learning_curve as lc
    curve = lc.learning_curve(res)
    text = format_tables(res) + "\n" + lc.format_curve(curve, f"{config.mode} mode")
    tm = res.timing
    text += (f"\nTiming: load {t_load:.1f} s, protocol {tm['total_s']:.1f} s "
             f"({tm['n_eval_drivers']} evaluated + {tm['n_pool_drivers']} pool-only drivers, "
             f"{a.workers} worker(s), per-driver job time summed {tm['job_seconds_sum']:.1f} s).\n")
    print(text)
    if a.out:
        from drivirl_nodes.core.reward import save_weights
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


def cli(argv: list[str] | None = None) -> int:
    """``main`` with bad input (wrong --data, unknown --drivers, unreadable data) as one line."""
    try:
        return main(argv)
    except DrivirlError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    # run the package module (not __main__) so Dask workers can unpickle its functions
    from drivirl_nodes.pipeline import protocol as _protocol
    sys.exit(_protocol.cli())
