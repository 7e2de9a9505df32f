"""Typed hand-offs between a driver job and the protocol / training code (no string keys), and
the protocol's per-driver result rows (``DriverRow``) with their DataFrame view."""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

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
    ``constant_velocity_hl_test``, ``human_lc_train``; a rollout kind's training demonstrations
    kept and dropped: ``n_train_proposed``, ``n_dropped_proposed``, see :func:`demos_col`).
    Every column of ``DriverRow.record`` is named with it, never with format strings; readers
    read the typed ``DriverRow`` fields, and the DataFrame view is for rows.csv and analysis."""

    model: str                     # a driver model's name, or 'human'
    metric: str                    # 'hl', 'll', 'lc', 'hov_entries', 'top1_fde', 'strength', ...
    split: str = "test"            # 'train' | 'test' | '' (a per-driver setting)
    variant: str = ""              # the protocol variant of a learned model ('' for baselines)
    qualifier: str = ""            # 'no_human' | 'valid' | 'forecast' | a rollout kind | ''

    def __str__(self) -> str:
        return "_".join(p for p in (self.model, self.variant, self.metric, self.split,
                                    self.qualifier) if p)


def col(model: str, metric: str, split: str = "test", variant: str = "",
        qualifier: str = "") -> str:
    """The column name of a :class:`RowKey`."""
    return str(RowKey(model, metric, split, variant, qualifier))


def demos_col(kind: str, dropped: bool = False) -> str:
    """The column of a rollout kind's training demonstrations kept (``n_train_<kind>``) or
    dropped by the validity filter (``n_dropped_<kind>``)."""
    return col("n", "dropped" if dropped else "train", "", qualifier=kind)


# ---- the protocol's rows ----------------------------------------------------------------------
@dataclass(frozen=True)
class LearnedScores:
    """One learned model's weights of one variant on one driver's scenes: means over scenes
    (NaN where the model has no weights). HL [m]: min FDE of the top-3; LL: log P(human)."""

    hl_train_m: float                   # the human among the ranked entries (paper parity)
    hl_train_no_human_m: float
    ll_train: float
    hl_test_m: float                    # generated candidates only (the test protocol)
    hl_test_valid_m: float              # test scenes whose human demonstration is valid
    top1_fde_test_m: float
    top1_ade_test_m: float
    ll_test: float

    @classmethod
    def missing(cls) -> LearnedScores:
        return cls(*(math.nan,) * 8)


@dataclass(frozen=True)
class LaneChanges:
    """Test windows ending in another lane than step 0, and HOV entries (counts)."""

    lane_changes: int
    hov_entries: int


@dataclass(frozen=True)
class BaselineScores:
    """One baseline prediction on one driver's test windows."""

    hl_test_m: float                    # mean FDE [m] (a deterministic prediction: its HL)
    windows: LaneChanges


@dataclass(frozen=True)
class DemoCounts:
    """A rollout kind's training demonstrations kept and dropped by the validity filter."""

    kept: int
    dropped: int


@dataclass(frozen=True)
class DriverRow:
    """One evaluated driver's protocol result (typed; ``record`` is its DataFrame row)."""

    driver: str                                   # '<location>:<vehicle id>'
    location: str
    ego_id: int
    n_scenes: int
    n_train_scenes: int
    n_test: int
    test_overlapping_train: int                   # test scenes sharing a frame with training
    demos: dict[str, DemoCounts]                  # rollout kind -> training demos
    learned: dict[tuple[str, str], LearnedScores]  # (model, variant) -> scores
    # Table 3: the proposed weights (learned with log replay) tested with forecasting
    forecast_hl_test_m: dict[str, float]          # model -> HL [m]
    prior_strength: dict[str, float]              # variant -> the shrunk fit's prior strength
    baselines: dict[str, BaselineScores]          # baseline model -> scores
    human: LaneChanges                            # the humans' test windows
    human_lane_changes_train: int

    def scores(self, model: str, variant: str) -> LearnedScores:
        """The scores of a learned model on a variant (all NaN when it was not run)."""
        return self.learned.get((model, variant)) or LearnedScores.missing()

    def record(self) -> dict[str, Any]:
        """The row of the DataFrame view: one column per value, named by :class:`RowKey`."""
        out: dict[str, Any] = {"driver": self.driver, "location": self.location,
                               "ego_id": self.ego_id, "n_scenes": self.n_scenes,
                               "n_train_scenes": self.n_train_scenes, "n_test": self.n_test,
                               "test_overlapping_train": self.test_overlapping_train}
        for kind, d in self.demos.items():
            out[demos_col(kind)] = d.kept
            out[demos_col(kind, dropped=True)] = d.dropped
        for (model, v), s in self.learned.items():
            out.update({col(model, "hl", "train", v): s.hl_train_m,
                        col(model, "hl", "train", v, "no_human"): s.hl_train_no_human_m,
                        col(model, "ll", "train", v): s.ll_train,
                        col(model, "hl", "test", v): s.hl_test_m,
                        col(model, "hl", "test", v, "valid"): s.hl_test_valid_m,
                        col(model, "top1_fde", "test", v): s.top1_fde_test_m,
                        col(model, "top1_ade", "test", v): s.top1_ade_test_m,
                        col(model, "ll", "test", v): s.ll_test})
        for model, hl in self.forecast_hl_test_m.items():
            out[col(model, "hl", "test", "proposed", "forecast")] = hl
        for v, lam in self.prior_strength.items():
            out[col("shrunk", "strength", "", v)] = lam
        for name, b in self.baselines.items():
            out[col(name, "hl")] = b.hl_test_m
        for name, w in [*((n, b.windows) for n, b in self.baselines.items()),
                        ("human", self.human)]:
            out[col(name, "lc")] = w.lane_changes
            out[col(name, "hov_entries")] = w.hov_entries
        out[col("human", "lc", "train")] = self.human_lane_changes_train
        return out


def rows_frame(rows: Sequence[DriverRow]) -> pd.DataFrame:
    """The rows as a DataFrame (rows.csv, ad-hoc analysis): one column per ``record`` key."""
    return pd.DataFrame([r.record() for r in rows])


def per_driver(rows: Sequence[DriverRow], value: Callable[[DriverRow], float]) -> np.ndarray:
    """(n,) float: ``value`` of every row (e.g. ``lambda r: r.scores(m, v).hl_test_m``)."""
    return np.array([value(r) for r in rows], float)
