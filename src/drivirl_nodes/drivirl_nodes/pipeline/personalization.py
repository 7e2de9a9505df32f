"""Personalization that degrades gracefully: shrinkage (hierarchical) max-ent IRL.

A driver's weights are the MAP fit under a Gaussian prior centred on the general (population)
weights, theta_d = argmax sum_s log P(h_s | theta) - l2 |theta|^2 - strength |theta - theta_g|^2,
on the general model's feature scales (so both live in one parameter space). The likelihood is a
sum over the driver's scenes while the prior is not, so one strength shrinks a driver with 3
scenes almost to the general weights and lets one with 35 scenes keep their own.

The strength is chosen on training data only: blocked K-fold cross-validation over each
driver's (validity-filtered) training scenes, pooled over drivers (an empirical-Bayes choice of
one population-level strength), minimizing the mean held-out human likeness. In the CV a
driver's prior is a general fit without that driver's group of drivers (``cv_priors``), so no
held-out scene has been seen by the prior either.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from drivirl_nodes.core.irl import (
    FeatureBuffer,
    IRLConfig,
    Optimizer,
    Prior,
    evaluate_weights,
    fit_maxent,
)
from drivirl_nodes.core.reward import RewardWeights

STRENGTH_GRID = (0.0, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 1e4)


@dataclass(frozen=True)
class ShrinkageConfig:
    """Grid of prior strengths (per squared normalized weight) and the CV folds."""

    strengths: tuple[float, ...] = STRENGTH_GRID
    max_folds: int = 5
    min_train_scenes: int = 2      # a driver takes part in the CV with at least 2 scenes
    prior_groups: int = 5          # CV priors: general fits without one group of drivers each

    def __post_init__(self) -> None:
        if not self.strengths or min(self.strengths) < 0 or self.max_folds < 2 \
                or self.prior_groups < 2:
            raise ValueError("strengths must be >= 0 (non-empty), max_folds, prior_groups >= 2")
        object.__setattr__(self, "strengths", tuple(sorted(float(s) for s in self.strengths)))


@dataclass(frozen=True)
class StrengthChoice:
    """The chosen prior strength and the cross-validation curve it was chosen from."""

    strength: float
    strengths: tuple[float, ...]
    cv_human_likeness_m: tuple[float, ...]     # mean held-out HL [m] per strength
    cv_log_likelihood: tuple[float, ...]       # mean held-out log P(human) per strength
    n_drivers: int
    n_folds: int


def exact_config(irl: IRLConfig) -> IRLConfig:
    """The same fit settings with the exact (L-BFGS) optimizer."""
    return replace(irl, optimizer=Optimizer.LBFGS)


def shrunk_fit(buffer: FeatureBuffer, general: RewardWeights, strength: float, irl: IRLConfig,
               driver_id: str) -> tuple[RewardWeights, dict]:
    """MAP weights of one driver under the prior N(general, 1 / (2 strength)).

    A driver without training scenes gets the general weights themselves (the prior's mode).
    """
    buf = buffer.select_features(general.feature_names) \
        if tuple(buffer.feature_names) != tuple(general.feature_names) else buffer
    if buf.n_scenes == 0:
        summary = {**(general.summary or {}), "scenes": 0, "prior_strength": float(strength),
                   "shrunk_to_general": True}
        return replace(general, driver_id=str(driver_id), summary=summary), {}
    w, hist = fit_maxent(buf, exact_config(irl), scales=general.feature_scales,
                         driver_id=str(driver_id), prior=Prior(general.weights, float(strength)))
    return w, hist


def _folds(n: int, max_folds: int) -> list[np.ndarray]:
    """Blocked folds over a driver's scenes in time order (neighbouring scenes stay together)."""
    return [f for f in np.array_split(np.arange(n), min(n, max_folds)) if f.size]


def choose_strength(train_buffers: Mapping[str, FeatureBuffer],
                    priors: Mapping[str, RewardWeights], irl: IRLConfig,
                    config: ShrinkageConfig = ShrinkageConfig()) -> StrengthChoice:
    """One prior strength for all drivers, by blocked K-fold CV over their training scenes.

    priors: driver key -> the general weights to shrink towards in that driver's CV, fitted
    without that driver's scenes (see ``cv_priors``), so the held-out folds are unseen.
    """
    grid = config.strengths
    quiet = replace(irl, record_history=False)
    per_driver_hl, per_driver_ll, n_folds = [], [], 0
    for key in sorted(train_buffers):
        buf = train_buffers[key]
        if buf.n_scenes < config.min_train_scenes or key not in priors:
            continue
        hl = np.zeros(len(grid))
        ll = np.zeros(len(grid))
        folds = _folds(buf.n_scenes, config.max_folds)
        for held in folds:
            fit_idx = np.setdiff1d(np.arange(buf.n_scenes), held)
            tr, te = buf.select(fit_idx), buf.select(held)
            for i, s in enumerate(grid):
                w, _ = shrunk_fit(tr, priors[key], s, quiet, key)
                ev = evaluate_weights(te, w, k=irl.hl_k)
                evh = evaluate_weights(te, w, k=irl.hl_k, include_human=True)
                hl[i] += float(np.sum(ev["human_likeness"]))
                ll[i] += float(np.sum(evh["log_likelihood"]))
        n_folds += len(folds)
        per_driver_hl.append(hl / buf.n_scenes)
        per_driver_ll.append(ll / buf.n_scenes)
    if not per_driver_hl:          # nobody to cross-validate: trust the population
        nan = tuple(float("nan") for _ in grid)
        return StrengthChoice(float(grid[-1]), grid, nan, nan, 0, 0)
    cv_hl = np.mean(per_driver_hl, axis=0)
    cv_ll = np.mean(per_driver_ll, axis=0)
    best = float(np.min(cv_hl))
    # ties (within 1 mm) go to the strongest shrinkage: the simpler, population-like model
    pick = max(i for i, v in enumerate(cv_hl) if v <= best + 1e-3)
    return StrengthChoice(float(grid[pick]), grid, tuple(map(float, cv_hl)),
                          tuple(map(float, cv_ll)), len(per_driver_hl), n_folds)


def driver_groups(keys: list[str], n_groups: int) -> list[list[str]]:
    """Drivers dealt round-robin (sorted keys) into at most n_groups groups."""
    keys = sorted(keys)
    return [g for g in (keys[i::n_groups] for i in range(n_groups)) if g]


def cv_priors(train_buffers: Mapping[str, FeatureBuffer], pool: list[FeatureBuffer],
              pool_keys: list[str], fit_general, n_groups: int = 5) -> dict[str, RewardWeights]:
    """Driver key -> general weights fitted on ``pool`` without that driver's group.

    pool / pool_keys: every pooled training buffer and its driver key (pool-only drivers
    included); fit_general(buffers) -> RewardWeights is the protocol's general fit.
    """
    out: dict[str, RewardWeights] = {}
    for group in driver_groups(list(train_buffers), n_groups):
        held = set(group)
        rest = [b for b, k in zip(pool, pool_keys) if k not in held and b.n_scenes > 0]
        if rest:                  # else these drivers have no unseen prior: left out of the CV
            g = fit_general(rest)
            out.update(dict.fromkeys(group, g))
    return out
