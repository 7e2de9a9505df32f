"""Personalization that degrades gracefully: shrinkage (hierarchical) max-ent IRL.

A driver's weights are the MAP fit under a Gaussian prior centred on the general (population)
weights, theta_d = argmax sum_s log P(h_s | theta) - l2 |theta|^2 - strength |theta - theta_g|^2,
on the general model's feature scales (so both live in one parameter space). The likelihood is a
sum over the driver's scenes while the prior is not, so one strength shrinks a driver with 3
scenes almost to the general weights and lets one with 35 scenes keep their own.

Hierarchical prior (``prior='hierarchical'``): drivers do not differ equally along every
feature, so the prior
has one variance per feature, tau_k^2, the population spread of weight k estimated by empirical
Bayes across drivers: each driver's own (prior-free) exact fit on the general scales gives
theta_dk with sampling variance v_dk (inverse Fisher information), and the method of moments
with the general weights as the known centre gives tau_k^2 = max(0, (Q_k - n) / sum_d w_dk),
Q_k = sum_d w_dk (theta_dk - theta_gk)^2, w = 1 / v (DerSimonian-Laird). The precision
1 / (2 tau_k^2) is the prior strength of feature k; one multiplier c on it is cross-validated
(c = 1 is the EB prior itself). A feature along which drivers do not differ beyond their noise
(tau_k = 0) stays at the general weight; one with a real spread moves with the driver's data.
``isotropic`` (the default) keeps one strength for all features.

The multiplier (or strength) is chosen on training data only: blocked K-fold cross-validation
over each driver's (validity-filtered) training scenes, pooled over drivers, minimizing the
mean held-out human likeness. In the CV a driver's prior (the general weights and, for the
hierarchical prior, the per-feature variances) comes from drivers outside that driver's group
(``cv_priors``), so no held-out scene has been seen by the prior either.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from drivirl_nodes.core.irl import (
    FeatureBuffer,
    IRLConfig,
    Optimizer,
    Prior,
    evaluate_weights,
    fisher_information,
    fit_maxent,
)
from drivirl_nodes.core.reward import RewardWeights

STRENGTH_GRID = (0.0, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 1e4)


# the largest per-feature strength: a feature whose population spread is 0 is held at the
# general weight (1e4 per squared normalized weight is already "equal" to 1e-4)
MAX_FEATURE_STRENGTH = 1e4


class PriorKind(StrEnum):
    """Shape of the prior's covariance."""

    ISOTROPIC = "isotropic"          # one strength for every feature
    HIERARCHICAL = "hierarchical"    # per-feature population variances, empirical Bayes


@dataclass(frozen=True)
class ShrinkageConfig:
    """Grid of prior strengths (isotropic: per squared normalized weight; hierarchical: the
    multiplier on the empirical-Bayes precisions) and the CV folds."""

    strengths: tuple[float, ...] = STRENGTH_GRID
    max_folds: int = 5
    min_train_scenes: int = 2      # a driver takes part in the CV with at least 2 scenes
    prior_groups: int = 5          # CV priors: general fits without one group of drivers each
    # isotropic by default: on I-80 clean (centred states) the hierarchical prior's CV chose
    # multiplier 3 and the shrunk weights were worse than general on the test windows
    # (2.369 vs 2.140 m, p = 0.037); the isotropic prior's CV falls back to general there
    prior: PriorKind = PriorKind.ISOTROPIC

    def __post_init__(self) -> None:
        if not self.strengths or min(self.strengths) < 0 or self.max_folds < 2 \
                or self.prior_groups < 2:
            raise ValueError("strengths must be >= 0 (non-empty), max_folds, prior_groups >= 2")
        object.__setattr__(self, "strengths", tuple(sorted(float(s) for s in self.strengths)))
        try:
            object.__setattr__(self, "prior", PriorKind(self.prior))
        except ValueError:
            raise ValueError(f"prior must be one of {[k.value for k in PriorKind]}, "
                             f"not {self.prior!r}") from None


@dataclass(frozen=True)
class StrengthChoice:
    """The chosen prior strength and the cross-validation curve it was chosen from."""

    strength: float
    strengths: tuple[float, ...]
    cv_human_likeness_m: tuple[float, ...]     # mean held-out HL [m] per strength
    cv_log_likelihood: tuple[float, ...]       # mean held-out log P(human) per strength
    n_drivers: int
    n_folds: int
    # hierarchical prior: (K,) per-feature precision 1 / (2 tau_k^2) from all drivers (the
    # final fits' prior is strength * precision), and the population sd tau_k; () isotropic
    precision: tuple[float, ...] = ()
    population_sd: tuple[float, ...] = ()
    feature_names: tuple[str, ...] = field(default=())

    @property
    def prior_strength(self) -> float | np.ndarray:
        """The prior strength the final shrunk fits use (scalar or per feature)."""
        return self.strength * np.asarray(self.precision, float) if self.precision \
            else self.strength


def exact_config(irl: IRLConfig) -> IRLConfig:
    """The same fit settings with the exact (L-BFGS) optimizer."""
    return replace(irl, optimizer=Optimizer.LBFGS)


def _on_general(buffer: FeatureBuffer, general: RewardWeights) -> FeatureBuffer:
    return buffer.select_features(general.feature_names) \
        if tuple(buffer.feature_names) != tuple(general.feature_names) else buffer


def shrunk_fit(buffer: FeatureBuffer, general: RewardWeights, strength: float | np.ndarray,
               irl: IRLConfig, driver_id: str) -> tuple[RewardWeights, dict]:
    """MAP weights of one driver under the prior N(general, 1 / (2 strength)); ``strength``
    is one number or one per feature (hierarchical prior).

    A driver without training scenes gets the general weights themselves (the prior's mode).
    """
    buf = _on_general(buffer, general)
    lam = np.minimum(strength, MAX_FEATURE_STRENGTH)    # beyond it: the general weight, and
    prior = Prior(general.weights, np.asarray(lam, float) if np.ndim(lam) else float(lam))
    # a bounded condition number for L-BFGS
    if buf.n_scenes == 0:
        summary = {**(general.summary or {}), "scenes": 0,
                   "prior_strength": prior.mean_strength, "shrunk_to_general": True}
        return replace(general, driver_id=str(driver_id), summary=summary), {}
    w, hist = fit_maxent(buf, exact_config(irl), scales=general.feature_scales,
                         driver_id=str(driver_id), prior=prior)
    return w, hist


def _free(irl: IRLConfig, names: tuple[str, ...]) -> np.ndarray:
    fixed = set(irl.fixed_weights)
    return np.array([n not in fixed for n in names], bool)


def own_estimate(buffer: FeatureBuffer, general: RewardWeights, irl: IRLConfig
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(theta_d, v_d): a driver's own exact fit on the general model's feature scales (the
    prior's parameter space, the config's ridge only) and the sampling variance of each weight,
    the diagonal of the inverse of (Fisher information + ridge curvature); NaN for fixed
    weights."""
    buf = _on_general(buffer, general)
    quiet = replace(exact_config(irl), record_history=False)
    w, _ = fit_maxent(buf, quiet, scales=general.feature_scales, driver_id="own")
    fisher = fisher_information(buf, w, irl.include_human_in_partition)
    free = _free(irl, buf.feature_names)
    div = 1.0 if irl.gradient.value == "sum" else float(buf.n_scenes)
    H = fisher[np.ix_(free, free)] + 2.0 * irl.l2 * div * np.eye(int(free.sum()))
    var = np.full(free.shape, np.nan)
    var[free] = np.diag(np.linalg.pinv(H))
    return np.asarray(w.weights, float), var


def population_variance(estimates: list[tuple[np.ndarray, np.ndarray]], centre: np.ndarray
                        ) -> np.ndarray:
    """(K,) tau_k^2: the spread of the drivers' weights around ``centre`` beyond their
    sampling noise (method of moments with a known centre, inverse-variance weights); 0 when
    the drivers' estimates are no more spread than their noise, NaN for fixed weights."""
    th = np.array([e[0] for e in estimates], float).reshape(len(estimates), -1)
    v = np.array([e[1] for e in estimates], float).reshape(th.shape)
    tau2 = np.full(th.shape[1], np.nan)
    for k in range(th.shape[1]):
        ok = np.isfinite(v[:, k]) & (v[:, k] > 0) & np.isfinite(th[:, k])
        if not ok.any():
            continue
        w = 1.0 / v[ok, k]
        Q = float(np.sum(w * (th[ok, k] - centre[k]) ** 2))
        tau2[k] = max(0.0, (Q - ok.sum()) / float(w.sum()))
    return tau2


def hierarchical_precision(tau2: np.ndarray, irl: IRLConfig, n_scenes: int = 1) -> np.ndarray:
    """(K,) prior strength 1 / (2 tau_k^2) per feature (in the objective's units: times the
    number of scenes for the 'mean' gradient scale), capped at ``MAX_FEATURE_STRENGTH``; 0 for
    fixed weights (they are not fitted)."""
    div = 1.0 if irl.gradient.value == "sum" else float(max(n_scenes, 1))
    with np.errstate(divide="ignore"):
        prec = np.where(np.isfinite(tau2), 1.0 / (2.0 * np.maximum(tau2, 0.0) * div), 0.0)
    return np.minimum(prec, MAX_FEATURE_STRENGTH)


def spread_of(train_buffers: Mapping[str, FeatureBuffer], keys: list[str],
              general: RewardWeights, irl: IRLConfig, min_scenes: int = 2) -> np.ndarray:
    """tau^2 (K,) of the drivers ``keys`` around ``general`` (drivers with >= min_scenes)."""
    est = [own_estimate(train_buffers[k], general, irl) for k in keys
           if train_buffers[k].n_scenes >= min_scenes]
    if not est:
        return np.full(len(general.feature_names), np.nan)
    return population_variance(est, np.asarray(general.weights, float))


def _folds(n: int, max_folds: int) -> list[np.ndarray]:
    """Blocked folds over a driver's scenes in time order (neighbouring scenes stay together)."""
    return [f for f in np.array_split(np.arange(n), min(n, max_folds)) if f.size]


@dataclass(frozen=True)
class CVCurve:
    """One driver's cross-validation curve: held-out sums over the driver's scenes divided by
    its scene count, one value per grid strength (so drivers weigh equally in the choice)."""

    key: str
    human_likeness_m: tuple[float, ...]       # mean held-out HL [m] per grid strength
    log_likelihood: tuple[float, ...]         # mean held-out log P(human) per grid strength
    n_folds: int


def cv_curve(key: str, buf: FeatureBuffer, prior: RewardWeights, irl: IRLConfig,
             config: ShrinkageConfig = ShrinkageConfig(),
             precision: np.ndarray | None = None) -> CVCurve | None:
    """The CV curve of one driver (blocked folds over its training scenes, the fits shrunk
    towards ``prior``, fitted without this driver); None when it has fewer than
    ``min_train_scenes`` scenes. One driver's curve depends on nothing else, so the curves of
    many drivers run in parallel (the protocol maps them onto its workers)."""
    if buf.n_scenes < config.min_train_scenes:
        return None
    grid = config.strengths
    quiet = replace(irl, record_history=False)
    hl = np.zeros(len(grid))
    ll = np.zeros(len(grid))
    folds = _folds(buf.n_scenes, config.max_folds)
    for held in folds:
        fit_idx = np.setdiff1d(np.arange(buf.n_scenes), held)
        tr, te = buf.select(fit_idx), buf.select(held)
        for i, s in enumerate(grid):
            lam = s if precision is None else s * np.asarray(precision, float)
            w, _ = shrunk_fit(tr, prior, lam, quiet, key)
            ev = evaluate_weights(te, w, k=irl.hl_k)
            evh = evaluate_weights(te, w, k=irl.hl_k, include_human=True)
            hl[i] += float(np.sum(ev["human_likeness"]))
            ll[i] += float(np.sum(evh["log_likelihood"]))
    return CVCurve(key, tuple(map(float, hl / buf.n_scenes)),
                   tuple(map(float, ll / buf.n_scenes)), len(folds))


def strength_from_curves(curves: list[CVCurve], config: ShrinkageConfig = ShrinkageConfig()
                         ) -> StrengthChoice:
    """One prior strength (or multiplier) for all drivers from their CV curves (in sorted
    driver order, as ``choose_strength`` gives them)."""
    grid = config.strengths
    if not curves:                 # nobody to cross-validate: trust the population
        nan = tuple(float("nan") for _ in grid)
        return StrengthChoice(float(grid[-1]), grid, nan, nan, 0, 0)
    hl_d = np.array([c.human_likeness_m for c in curves], float)
    cv_hl = np.mean(hl_d, axis=0)
    cv_ll = np.mean(np.array([c.log_likelihood for c in curves], float), axis=0)
    # one-standard-error rule: the strongest shrinkage whose held-out HL is within one standard
    # error (over drivers, of the paired difference) of the best. The CV folds are neighbouring
    # windows of the same drivers, so the CV is optimistic about personal weights (on I-80
    # clean the minimum (multiplier 3) was 0.07 m better than general in the CV and 0.23 m worse
    # on the test windows); ties (within 1 mm) also go to the strongest shrinkage.
    i_best = int(np.argmin(cv_hl))
    diff = hl_d - hl_d[:, [i_best]]
    se = diff.std(axis=0, ddof=1) / np.sqrt(diff.shape[0]) if diff.shape[0] > 1 \
        else np.zeros(len(grid))
    pick = max(i for i in range(len(grid))
               if cv_hl[i] - cv_hl[i_best] <= max(se[i], 1e-3))
    return StrengthChoice(float(grid[pick]), grid, tuple(map(float, cv_hl)),
                          tuple(map(float, cv_ll)), len(curves), sum(c.n_folds for c in curves))


def cv_drivers(train_buffers: Mapping[str, FeatureBuffer], priors: Mapping[str, RewardWeights],
               precisions: Mapping[str, np.ndarray] | None = None) -> list[str]:
    """Drivers (sorted keys) that have a CV prior (and precision, hierarchical)."""
    return [k for k in sorted(train_buffers) if k in priors
            and (precisions is None or k in precisions)]


def choose_strength(train_buffers: Mapping[str, FeatureBuffer],
                    priors: Mapping[str, RewardWeights], irl: IRLConfig,
                    config: ShrinkageConfig = ShrinkageConfig(),
                    precisions: Mapping[str, np.ndarray] | None = None) -> StrengthChoice:
    """One prior strength (or multiplier) for all drivers, by blocked K-fold CV over their
    training scenes (``cv_curve`` per driver, then ``strength_from_curves``).

    priors: driver key -> the general weights to shrink towards in that driver's CV, fitted
    without that driver's scenes (see ``cv_priors``), so the held-out folds are unseen.
    precisions: driver key -> (K,) per-feature precision of the hierarchical prior (from
    drivers outside that driver's group); the fit's strength is then grid value * precision.
    """
    curves = [cv_curve(k, train_buffers[k], priors[k], irl, config,
                       None if precisions is None else precisions[k])
              for k in cv_drivers(train_buffers, priors, precisions)]
    return strength_from_curves([c for c in curves if c is not None], config)


def driver_groups(keys: list[str], n_groups: int) -> list[list[str]]:
    """Drivers dealt round-robin (sorted keys) into at most n_groups groups."""
    keys = sorted(keys)
    return [g for g in (keys[i::n_groups] for i in range(n_groups)) if g]


def cv_priors(train_buffers: Mapping[str, FeatureBuffer], pool: list[FeatureBuffer],
              pool_keys: list[str], fit_general, n_groups: int = 5,
              irl: IRLConfig | None = None, min_scenes: int = 2
              ) -> tuple[dict[str, RewardWeights], dict[str, np.ndarray]]:
    """(driver key -> general weights fitted on ``pool`` without that driver's group,
    driver key -> hierarchical precision (K,) from the other groups' evaluated drivers).

    pool / pool_keys: every pooled training buffer and its driver key (pool-only drivers
    included); fit_general(buffers) -> RewardWeights is the protocol's general fit. Without
    ``irl`` no precisions are estimated (isotropic prior): the second dict is empty.
    """
    out: dict[str, RewardWeights] = {}
    prec: dict[str, np.ndarray] = {}
    for group in driver_groups(list(train_buffers), n_groups):
        held = set(group)
        rest = [b for b, k in zip(pool, pool_keys) if k not in held and b.n_scenes > 0]
        if rest:                  # else these drivers have no unseen prior: left out of the CV
            g = fit_general(rest)
            out.update(dict.fromkeys(group, g))
            others = [k for k in sorted(train_buffers) if k not in held]
            if irl is not None and others:
                p = hierarchical_precision(spread_of(train_buffers, others, g, irl, min_scenes),
                                           irl)
                prec.update(dict.fromkeys(group, p))
    return out, prec


def final_choice(choice: StrengthChoice, train_buffers: Mapping[str, FeatureBuffer],
                 general: RewardWeights, irl: IRLConfig,
                 config: ShrinkageConfig = ShrinkageConfig()) -> StrengthChoice:
    """The CV choice as the final fits use it: for the hierarchical prior, with the
    per-feature precisions estimated from all drivers' training scenes; isotropic as is."""
    if config.prior is not PriorKind.HIERARCHICAL:
        return choice
    tau2 = spread_of(train_buffers, sorted(train_buffers), general, irl, config.min_train_scenes)
    return replace(choice, precision=tuple(map(float, hierarchical_precision(tau2, irl))),
                   population_sd=tuple(float(np.sqrt(t)) if np.isfinite(t) else float("nan")
                                       for t in tau2),
                   feature_names=tuple(general.feature_names))


def shrink_drivers(train_buffers: Mapping[str, FeatureBuffer], pool: list[FeatureBuffer],
                   pool_keys: list[str], general: RewardWeights, fit_general, irl: IRLConfig,
                   config: ShrinkageConfig = ShrinkageConfig()
                   ) -> tuple[dict[str, RewardWeights], StrengthChoice]:
    """Shrunk weights of every driver in ``train_buffers`` and the CV choice they used.

    The strength (isotropic) or multiplier (hierarchical) is cross-validated with
    leave-group-out priors (``cv_priors``); the final fits shrink towards ``general`` with,
    for the hierarchical prior, the precisions estimated from all drivers' training scenes.
    (The protocol runs the same pieces with the per-driver curves and fits on its workers.)
    """
    hier = config.prior is PriorKind.HIERARCHICAL
    priors, prec = cv_priors(train_buffers, pool, pool_keys, fit_general, config.prior_groups,
                             irl if hier else None, config.min_train_scenes)
    choice = choose_strength(train_buffers, priors, irl, config, prec if hier else None)
    choice = final_choice(choice, train_buffers, general, irl, config)
    lam = choice.prior_strength
    return ({k: shrunk_fit(b, general, lam, irl, k)[0] for k, b in train_buffers.items()},
            choice)


# ---- the paper's hyper-parameter selection (Sec. IV-C) --------------------------------------
PAPER_L2 = (0.1, 0.01, 0.001)
PAPER_LR = (0.1, 0.05, 0.01)
PAPER_EPOCHS = (100, 200, 300)
PAPER_SELECTION_DRIVERS = 10


@dataclass(frozen=True)
class AdamSelection:
    """The paper's grid search: (l2, lr, epochs) maximizing the mean training log P(human)
    over ``drivers`` (the paper: 10 drivers; it reports l2 0.01, lr 0.05, 200 epochs)."""

    l2: float
    lr: float
    epochs: int
    drivers: tuple[str, ...]
    grid: tuple[tuple[float, float, int, float], ...]    # (l2, lr, epochs, mean LL)


def select_adam(train_buffers: Mapping[str, FeatureBuffer], irl: IRLConfig,
                n_drivers: int = PAPER_SELECTION_DRIVERS) -> AdamSelection:
    """Run the paper's selection procedure on training demonstrations only: for every grid
    point, fit each of the first ``n_drivers`` drivers (sorted keys, with at least 2 training
    scenes) with Adam and score the mean log-likelihood of their training demonstrations."""
    keys = [k for k in sorted(train_buffers) if train_buffers[k].n_scenes >= 2][:n_drivers]
    grid = []
    for l2 in PAPER_L2:
        for lr in PAPER_LR:
            for ep in PAPER_EPOCHS:
                cfg = replace(irl, l2=l2, lr=lr, epochs=ep, optimizer=Optimizer.ADAM,
                              record_history=False)
                ll = [fit_maxent(train_buffers[k], cfg, driver_id=k)[0].summary["log_likelihood"]
                      for k in keys]
                grid.append((l2, lr, ep, float(np.mean(ll)) if ll else float("nan")))
    best = max(grid, key=lambda g: (g[3], -g[2]))           # ties: fewer epochs
    return AdamSelection(best[0], best[1], best[2], tuple(keys), tuple(grid))
