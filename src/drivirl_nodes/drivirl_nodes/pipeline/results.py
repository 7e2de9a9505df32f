"""Typed hand-offs between a driver job and the protocol / training code (no string keys)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivirl_nodes.core.irl import FeatureBuffer
from drivirl_nodes.core.reward import RewardWeights


@dataclass
class DriverJobResult:
    """One driver's work: its buffers per rollout kind / variant, validity masks, personalized
    (plain) fits with their training histories, and the baselines on its scenes."""

    key: str                                  # '<location>:<vehicle id>'
    role: str                                 # 'eval' | 'pool' (pool-only: general fit only)
    location: str
    ego_id: int
    n_scenes: int
    n_train_scenes: int
    n_test: int
    overlap: int                              # test scenes sharing a frame with a train scene
    train: dict[str, FeatureBuffer] = field(default_factory=dict)    # validity-filtered
    test: dict[str, FeatureBuffer] = field(default_factory=dict)
    valid: dict[str, np.ndarray] = field(default_factory=dict)       # per rollout kind
    test_valid: dict[str, np.ndarray] = field(default_factory=dict)
    personalized: dict[str, RewardWeights | None] = field(default_factory=dict)
    history: dict[str, dict] = field(default_factory=dict)           # per variant
    baselines: Any = None                     # baseline_eval result on the test scenes
    baselines_train: Any = None               # the humans' lane changes on training scenes
    seconds: float = 0.0

    @property
    def evaluated(self) -> bool:
        """An evaluated driver with training and test scenes."""
        return self.role == "eval" and self.n_train_scenes > 0 and self.n_test > 0


@dataclass(frozen=True)
class RowKey:
    """One column of the protocol's per-driver rows, built in one place: ``<model>[_<variant>]
    _<metric>[_<split>][_<qualifier>]`` (``personalized_proposed_hl_test``,
    ``constant_velocity_hl_test``, ``human_lc_train``). Writers and readers of the rows
    (protocol, tables, report, training) name columns with it, never with format strings."""

    model: str                     # a driver model's name, or 'human'
    metric: str                    # 'hl', 'll', 'lc', 'hov_entries', 'top1_fde', 'strength', ...
    split: str = "test"            # 'train' | 'test' | '' (a per-driver setting)
    variant: str = ""              # the protocol variant of a learned model ('' for baselines)
    qualifier: str = ""            # 'no_human' | 'valid' | 'forecast' | ''

    def __str__(self) -> str:
        return "_".join(p for p in (self.model, self.variant, self.metric, self.split,
                                    self.qualifier) if p)


def col(model: str, metric: str, split: str = "test", variant: str = "",
        qualifier: str = "") -> str:
    """The column name of a :class:`RowKey`."""
    return str(RowKey(model, metric, split, variant, qualifier))
