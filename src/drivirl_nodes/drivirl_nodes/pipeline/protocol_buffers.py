"""Feature buffers of the protocol: every scene's candidates and the human, rolled out in the
variant's environment, featurized, cached on disk by a content hash, and the validity filter."""
from __future__ import annotations

import functools
import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from drivirl_nodes import core
from drivirl_nodes.core.environment import EnvironmentConfig, Rollout, rollout
from drivirl_nodes.core.feature_registry import variant_features
from drivirl_nodes.core.features import COLLISION, FEATURE_NAMES, compute_features
from drivirl_nodes.core.forecasting import scene_with_forecast
from drivirl_nodes.core.irl import FeatureBuffer
from drivirl_nodes.core.reward import plain_data
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.sampler import Candidates, sample_candidates
from drivirl_nodes.core.types import Scene
from drivirl_nodes.pipeline.protocol_config import (
    CACHE_VERSION,
    ProtocolConfig,
    all_variants,
    rollout_kind,
    scene_rng,
    stable_int,
)


# ---- buffers ----------------------------------------------------------------------------------
@dataclass
class ProtocolBuffer(FeatureBuffer):
    """A FeatureBuffer that also carries each entry's ADE [m] (S, M) for top-1 ADE."""

    ade: np.ndarray | None = None

    def _with(self, base: FeatureBuffer, ade: np.ndarray | None) -> ProtocolBuffer:
        return ProtocolBuffer(base.features, base.mask, base.human_index, base.fde,
                              base.feature_names, base.scene_ids, ade)

    def select(self, scenes: np.ndarray) -> ProtocolBuffer:
        idx = np.arange(self.n_scenes)[scenes]
        return self._with(FeatureBuffer.select(self, idx),
                          None if self.ade is None else self.ade[idx])

    def select_features(self, names: Sequence[str]) -> ProtocolBuffer:
        return self._with(FeatureBuffer.select_features(self, names), self.ade)

    @classmethod
    def concatenate(cls, buffers: Sequence[FeatureBuffer]) -> ProtocolBuffer:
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
    def empty(cls, feature_names: Sequence[str]) -> ProtocolBuffer:
        K = len(feature_names)
        return cls(np.zeros((0, 1, K)), np.zeros((0, 1), bool), np.zeros(0, int),
                   np.zeros((0, 1)), tuple(feature_names), (), np.zeros((0, 1)))


def variant_names(variant: str) -> tuple[str, ...]:
    """The features a variant scores (the feature registry's ``variants``), in weight order;
    a subset of its rollout kind's features, with the collision flag (the validity filter)."""
    known = all_variants()
    if variant not in known:
        raise ValueError(f"unknown variant {variant!r} (expected one of {known})")
    names = variant_features(variant)
    kind = rollout_kind(variant)
    outside = [n for n in names if n not in variant_features(kind)] if kind != variant else []
    if outside or COLLISION not in names:
        raise ValueError(f"variant {variant!r}: features {outside or names} are not a subset of "
                         f"its {kind!r} rollouts' features with {COLLISION!r}")
    return names


def variant_environment(config: ProtocolConfig, variant: str) -> EnvironmentConfig:
    """The environment model of a variant (no_reactive: pure log replay)."""
    if rollout_kind(variant) == "no_reactive":
        return replace(config.environment, neighbour_mode="log")
    return config.environment


def variant_scene(scene: Scene, road: Road, config: ProtocolConfig, variant: str) -> Scene:
    """The scene a variant rolls out in (forecast: neighbours replaced by the forecast)."""
    if rollout_kind(variant) == "forecast":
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


def scene_candidates(scene: Scene, road: Road, config: ProtocolConfig,
                     rng: np.random.Generator | None = None) -> Candidates:
    """The sampled candidates plus the human polynomial (last) of one scene. They depend on the
    ego's logged state, the road and the scene's seeded rng only, not on the neighbours, so one
    set serves every rollout kind (a forecast scene keeps the ego's log)."""
    if rng is None:
        rng = scene_rng(config, scene)
    return sample_candidates(scene, road, config.sampling, rng, human=True)


def scene_entries(scene: Scene, road: Road, config: ProtocolConfig, variant: str = "proposed",
                  rng: np.random.Generator | None = None,
                  candidates: Candidates | None = None) -> dict:
    """The entries of one scene: sampled candidates plus the human polynomial (last), all rolled
    out in the variant's environment.

    ``candidates``: the scene's ``scene_candidates`` when already sampled (shared by the rollout
    kinds of one buffer build); else sampled here with ``rng`` (default: the scene's seed).
    Returns features (M+1, K) raw, fde and ade (M+1,) [m], human_index (= M), candidates,
    rollout, scene (the one rolled out in), feature_names, valid_demo (the human rollout did not
    crash/leave the road and its FDE <= max_demo_fde_m).
    """
    cands = scene_candidates(scene, road, config, rng) if candidates is None else candidates
    return rolled_entries(variant_scene(scene, road, config, variant), cands, road, config,
                          variant)


def rolled_entries(sc: Scene, cands: Candidates, road: Road, config: ProtocolConfig,
                   variant: str) -> dict:
    """``scene_entries`` of candidates in the scene the variant rolls out in (``variant_scene``)."""
    names = variant_names(variant)
    env = variant_environment(config, variant)
    ro = rollout(sc, cands, road, env, neighbours=False)
    feats = compute_features(ro, sc, road, env, names)
    fde, ade = _errors(ro, sc, config)
    h = len(cands) - 1
    valid = bool(~ro.terminated[h] and np.isfinite(fde[h]) and fde[h] <= config.max_demo_fde_m)
    return {"features": feats, "fde": fde, "ade": ade, "human_index": h, "candidates": cands,
            "rollout": ro, "scene": sc, "feature_names": names, "valid_demo": valid}


def _scene_digest(h: hashlib._Hash, scene: Scene) -> None:
    h.update(scene.scene_id.encode())
    for f in fields(scene):
        v = getattr(scene, f.name)
        if isinstance(v, np.ndarray):
            h.update(np.ascontiguousarray(v).tobytes())
        else:
            h.update(repr(v).encode())


def code_digest(paths: Sequence[Path]) -> str:
    """Hash of the files' names and bytes (sorted by name): the code a buffer came from."""
    h = hashlib.sha1()
    for p in sorted(paths, key=lambda p: p.name):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def method_digest() -> str:
    """``code_digest`` of the method layer (every ``core`` module: candidates, environment,
    forecasting, features) and of this module: a ``--cache-dir`` kept across code versions
    must not serve buffers an older method computed (it did: the key held only data and
    config). Read once per process."""
    return code_digest([*Path(core.__file__).parent.glob("*.py"), Path(__file__)])


def buffer_key(scenes: Sequence[Scene], config: ProtocolConfig, variant: str) -> str:
    """Hash of (the method's code, scene ids + arrays, the buffer-relevant config, rollout
    kind and its features)."""
    h = hashlib.sha1(CACHE_VERSION.encode())
    h.update(method_digest().encode())
    relevant = {"sampling": config.sampling, "environment": variant_environment(config, variant),
                "seed": config.seed, "fde_at": config.fde_at, "kind": rollout_kind(variant),
                "features": variant_names(rollout_kind(variant)),
                "forecast_model": config.forecast_model, "max_fde": config.max_demo_fde_m}
    h.update(json.dumps(plain_data(relevant), sort_keys=True, default=str).encode())
    for s in scenes:
        _scene_digest(h, s)
    return h.hexdigest()


def stack_entries(scenes: Sequence[Scene], entries: list[dict],
                  names: tuple[str, ...] = FEATURE_NAMES) -> ProtocolBuffer:
    """One buffer (all the kind's features, human included) from each scene's entries."""
    if not scenes:
        return ProtocolBuffer.empty(names)
    base = FeatureBuffer.stack([e["features"] for e in entries],
                               [e["human_index"] for e in entries],
                               [e["fde"] for e in entries], names,
                               [s.scene_id for s in scenes])
    M = base.features.shape[1]
    ade = np.stack([np.pad(np.asarray(e["ade"], float), (0, M - len(e["ade"])),
                           constant_values=np.nan) for e in entries])
    return ProtocolBuffer(base.features, base.mask, base.human_index, base.fde,
                          base.feature_names, base.scene_ids, ade)


def _build_kinds(scenes: Sequence[Scene], road: Road, config: ProtocolConfig,
                 kinds: Sequence[str]) -> dict[str, ProtocolBuffer]:
    """Buffers of all 8 features, human included, for several rollout kinds at once: each
    scene's candidates are sampled once and rolled out in every kind."""
    entries: dict[str, list[dict]] = {k: [] for k in kinds}
    for s in scenes:                     # scenes are independent; rollouts vectorized inside
        cands = scene_candidates(s, road, config)
        for kind in kinds:
            sc = variant_scene(s, road, config, kind)
            entries[kind].append(rolled_entries(sc, cands, road, config, kind))
    return {kind: stack_entries(scenes, entries[kind], variant_names(kind)) for kind in kinds}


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
    tmp = path.with_name(path.stem + f".tmp{stable_int(time.time_ns())}.npz")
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


def build_buffers(scenes: Sequence[Scene], road: Road, config: ProtocolConfig,
                  kinds: Sequence[str], cache_dir: str | Path | None = None
                  ) -> dict[str, ProtocolBuffer]:
    """Rollout kind -> full buffer (all 8 features, human included) of ``scenes``; the kinds
    not cached yet are built together (``_build_kinds``). Cached on disk
    (``<cache_dir>/<hash>.npz``) by :func:`buffer_key` when ``cache_dir`` is given."""
    out: dict[str, ProtocolBuffer] = {}
    paths: dict[str, Path] = {}
    for kind in kinds:
        if cache_dir is not None and scenes:
            paths[kind] = Path(cache_dir) / f"{buffer_key(scenes, config, kind)}.npz"
            if paths[kind].exists():
                cached = _load_cached(paths[kind])
                if cached is not None:
                    out[kind] = cached
    missing = [k for k in kinds if k not in out]
    if missing:
        for kind, buf in _build_kinds(scenes, road, config, missing).items():
            if kind in paths:
                _save_cached(buf, paths[kind])
            out[kind] = buf
    return {k: out[k] for k in kinds}


def variant_buffer(full: ProtocolBuffer, variant: str, include_human: bool = True
                   ) -> ProtocolBuffer:
    """A kind's full buffer reduced to ``variant``'s features (and without the human)."""
    names = variant_names(variant)
    buf = full if names == full.feature_names else full.select_features(names)
    return buf if include_human else _strip_human(buf)


def build_buffer(scenes: Sequence[Scene], road: Road, config: ProtocolConfig,
                 variant: str = "proposed", include_human: bool = True,
                 cache_dir: str | Path | None = None) -> ProtocolBuffer:
    """Feature buffer of ``scenes`` for ``variant`` (features of that variant only).

    Cached on disk by rollout kind when ``cache_dir`` is given (see ``build_buffers``);
    no_interaction shares the proposed cache entry.
    """
    kind = rollout_kind(variant)
    full = build_buffers(scenes, road, config, [kind], cache_dir)[kind]
    return variant_buffer(full, variant, include_human)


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
