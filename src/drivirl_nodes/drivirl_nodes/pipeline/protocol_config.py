"""The protocol's configuration: modes, variants, the frozen ProtocolConfig and the stable ids
its seeds derive from (one place; ``pipeline.protocol`` re-exports them)."""
from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.core.feature_registry import (
    EXTENDED_VARIANT,  # noqa: F401  (re-exported)
    named_variants,
)
from drivirl_nodes.core.irl import IRLConfig, Optimizer
from drivirl_nodes.core.reward import plain_data
from drivirl_nodes.core.sampler import SamplingConfig
from drivirl_nodes.core.types import HORIZON_STEPS, Scene, TrackSet
from drivirl_nodes.pipeline.personalization import ShrinkageConfig
from drivirl_nodes.pipeline.sources import short_scenes

# the paper's four variants (Tables 1-3): each a rollout environment (no_interaction reuses the
# proposed rollouts without the interaction feature); the default of every command
VARIANTS = ("proposed", "no_interaction", "no_reactive", "forecast")
# which rollouts a paper variant's buffer comes from; any other variant is a feature set named
# by the feature registry (the driving set ``extended``, or a registered one), rolled out as
# ``proposed`` into its own buffer (``rollout_kind``); the paper's tables never include them
ROLLOUT_KIND = {"proposed": "proposed", "no_interaction": "proposed",
                "no_reactive": "no_reactive", "forecast": "forecast"}


def all_variants() -> tuple[str, ...]:
    """The paper's four, then every variant the registered features name (``extended``, ...)."""
    return VARIANTS + tuple(v for v in named_variants() if v not in VARIANTS)


def rollout_kind(variant: str) -> str:
    """The buffer (rollout environment and feature set) a variant's features come from."""
    return ROLLOUT_KIND.get(variant, variant)


def rollout_kinds(variants: Sequence[str]) -> tuple[str, ...]:
    """The distinct rollout kinds of ``variants``, in ``all_variants`` order."""
    return tuple(dict.fromkeys(rollout_kind(v) for v in all_variants() if v in variants))


REFERENCE_META = ("reference_point", "leader_pairs", "overlaps_if_front", "overlaps_if_centre")
CACHE_VERSION = "protocol-buffer-v1"


# ---- configuration ----------------------------------------------------------------------------
class ProtocolMode(StrEnum):
    """Scene starts and split: the paper's overlapping starts or disjoint windows (method §4.2)."""

    PAPER = "paper"
    CLEAN = "clean"


class ErrorAt(StrEnum):
    """Where an entry's FDE is taken: the horizon (clean, method §7.1) or the last executed step."""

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
    max_demo_fde_m: float = 2.5             # training validity filter (method §6.2)
    hl_k: int = 3
    n_paper_scenes: int = 50
    short_start_spacing_s: float | None = 1.0   # paper mode, CommonRoad: starts >= 1 s apart
    fde_at: ErrorAt = ErrorAt.HORIZON       # 'horizon' (clean, method §7.1) | 'stop' (reference)
    forecast_model: str = "idm_mobil"
    scene_steps: int = HORIZON_STEPS
    # the paper's own selection of (l2, lr, epochs) by training log-likelihood of 10 drivers
    # (Sec. IV-C; personalization.select_adam), run before the fits; paper mode only
    select_hyperparameters: bool = False

    def __post_init__(self) -> None:
        for name, enum in (("mode", ProtocolMode), ("fde_at", ErrorAt)):
            try:
                object.__setattr__(self, name, enum(getattr(self, name)))
            except ValueError:
                raise ValueError(f"{name} must be one of {[e.value for e in enum]}, "
                                 f"not {getattr(self, name)!r}") from None

    @classmethod
    def paper(cls, **kw) -> ProtocolConfig:
        """Closest to the published protocol: reference sampling (30 candidates, 0.2 m noise,
        seeded per scene), EnvironmentConfig.paper(), 50 overlapping starts, random split."""
        base = dict(mode="paper", sampling=SamplingConfig.paper_code(),
                    environment=EnvironmentConfig.paper(), min_scenes=10, min_scenes_short=10,
                    fde_at=ErrorAt.STOP, select_hyperparameters=True)
        base.update(kw)
        return cls(**base)

    @classmethod
    def clean(cls, **kw) -> ProtocolConfig:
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
    """True when the tracks' source kind has few scenes per driver (CommonRoad snippets)."""
    return short_scenes(tracks)


def config_dict(config: ProtocolConfig) -> dict:
    """The config as plain JSON-able data."""
    return plain_data(config)


def stable_int(*parts: Any) -> int:
    """A stable (process-independent) 32-bit integer of strings/ints."""
    return zlib.crc32("|".join(str(p) for p in parts).encode())


def driver_key(tracks: TrackSet, ego_id: int) -> str:
    """Unique driver id across sources: '<location>:<vehicle id>'."""
    return f"{tracks.location}:{int(ego_id)}"


def scene_rng(config: ProtocolConfig, scene: Scene) -> np.random.Generator:
    """The seeded rng of one scene (candidate noise), from the config seed and the scene id."""
    return np.random.default_rng([int(config.seed), stable_int(scene.scene_id)])
