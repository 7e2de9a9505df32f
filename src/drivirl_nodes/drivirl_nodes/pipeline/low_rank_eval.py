"""The low-rank personal part (``core.low_rank``) on the protocol's split: rank, scale and
forgetting chosen together by the prequential likelihood of the training windows (each driver
predicted with directions estimated without its group of drivers), the posterior weights of
each evaluated driver, and its online trace.

The headway model is the same posterior with the direction fixed instead of estimated: the
personal part lies along the headway feature(s) only (``core.low_rank.axis_prior``), the one
trait in which drivers persistently differ; which axes, their prior sd and the forgetting
factor are chosen the same way (each driver predicted around the general model of the other
groups' drivers)."""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from drivirl_nodes.core.irl import FeatureBuffer
from drivirl_nodes.core.low_rank import LowRankPrior, Spread, axis_prior, low_rank_prior, spread
from drivirl_nodes.core.population import FORGETTING_GRID, beats, choose_forgetting
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.pipeline.personalization import driver_groups
from drivirl_nodes.pipeline.population_eval import Population, recency_to

RANKS = (1, 2)
SCALES = (0.25, 0.5, 1.0, 2.0)
# the headway model: which features carry the personal part, and its prior sd per normalized
# weight (the grid spans the general weights' magnitudes)
HEADWAY_AXES = (("headway_shortfall",), ("headway_shortfall", "front_risk"))
HEADWAY_SDS = (0.3, 1.0, 3.0, 10.0)


@dataclass
class LowRankChoice:
    """The chosen (rank, scale, forgetting) and the prequential score of every setting
    (mean log P(human) per predicted window; scale 0 = general)."""

    rank: int
    scale: float
    forgetting: float
    scores: dict[tuple[int, float, float], float]
    general_score: float
    n_windows: int
    gain: float = float("nan")        # the best setting's gain over general per window
    gain_se: float = float("nan")     # and its standard error (paired over drivers)


@dataclass
class LowRankPersonalized:
    choice: LowRankChoice
    prior: LowRankPrior
    spread: Spread
    weights: dict[str, RewardWeights]


def _prior(pop: Population, sp: Spread, rank: int, scale: float) -> LowRankPrior:
    g = pop.general
    return low_rank_prior(sp, rank, scale, pop.free, g.feature_names, g.feature_scales)


def _spread(pop: Population, bufs: Sequence[FeatureBuffer], refit: bool = False) -> Spread:
    """The spread of ``bufs``' drivers around the general weights, or (``refit``) around the
    general model fitted on ``bufs`` alone (the CV's: nothing of the held-out group)."""
    mean = pop.fit(bufs, 1).theta[0] if refit else np.asarray(pop.general.weights, float)
    return spread([pop.windows(b) for b in bufs if b.n_scenes], mean, pop.free, pop.l2)


def _scores(settings: Sequence[tuple], priors: Callable[[tuple], list[LowRankPrior]],
            wins: list, grid: Sequence[float]) -> tuple[dict, dict]:
    """The prequential score of every (setting..., forgetting) over ``wins`` (mean log P per
    window) and its per-driver scores; ``priors(setting)``: one prior per driver."""
    scores, per = {}, {}
    for setting in settings:
        ch = choose_forgetting(priors(setting), wins, grid)
        for i, (lam, sc) in enumerate(zip(ch.grid, ch.score)):
            scores[(*setting, float(lam))] = float(sc)
            per[(*setting, float(lam))] = ch.driver_scores[:, i]
    return scores, per


def _posteriors(prior: LowRankPrior, forgetting: float, train: Mapping[str, FeatureBuffer],
                test: Mapping[str, FeatureBuffer], pop: Population, meta: dict
                ) -> dict[str, RewardWeights]:
    """Each training driver's posterior weights under ``prior``, its windows weighted by
    ``forgetting`` ** their distance to its test block (the prior mean without windows)."""
    weights = {}
    for k, b in train.items():
        age = recency_to(b, test[k]) if k in test else np.zeros(b.n_scenes)
        theta = prior.posterior_weights(pop.windows(b), forgetting ** age) if b.n_scenes \
            else prior.mean
        weights[k] = prior.reward(k, theta, meta)
    return weights


def choose(every: Mapping[str, FeatureBuffer], pop: Population, n_groups: int = 5,
           ranks: Sequence[int] = RANKS, scales: Sequence[float] = SCALES,
           grid: Sequence[float] = FORGETTING_GRID) -> LowRankChoice:
    """(rank, scale, forgetting) by prequential likelihood, each driver predicted around the
    general model and along the directions of the other groups' drivers; the best setting
    must beat that general model by more than the standard error of its gain (paired over
    drivers, ``core.population.beats``; else scale 0: general)."""
    keys = sorted(k for k in every if every[k].n_scenes)
    spreads = {}
    for group in driver_groups(keys, n_groups):
        sp = _spread(pop, [every[k] for k in keys if k not in group], refit=True)
        spreads.update(dict.fromkeys(group, sp))
    drivers = [k for k in keys if every[k].n_scenes >= 2]
    wins = [pop.windows(every[k]) for k in drivers]
    general = choose_forgetting([_prior(pop, spreads[k], 1, 0.0) for k in drivers], wins, (1.0,))
    scores, per = _scores([(int(r), float(c)) for r in ranks for c in scales],
                          lambda rc: [_prior(pop, spreads[k], *rc) for k in drivers], wins, grid)
    n = general.n_windows
    best = max(scores, key=lambda key: (scores[key], -key[1], key[2]))
    gain, se = beats(per[best], general.driver_scores[:, 0], n)
    if gain <= se:
        return LowRankChoice(0, 0.0, 1.0, scores, general.score[0], n, gain, se)
    return LowRankChoice(*best, scores, general.score[0], n, gain, se)


def personalize_low_rank(train: Mapping[str, FeatureBuffer], test: Mapping[str, FeatureBuffer],
                         pop: Population, pool: Mapping[str, FeatureBuffer] | None = None,
                         log: Callable[[str], None] = lambda _m: None) -> LowRankPersonalized:
    """The choice, the final prior (directions from every driver's training windows) and each
    evaluated driver's posterior weights (windows weighted by nearness to its test block)."""
    every = {**dict(pool or {}), **dict(train)}
    ch = choose(every, pop)
    best = max(ch.scores, key=ch.scores.get)
    log(f"low rank: general {ch.general_score:.4f}, best setting {best} "
        f"{ch.scores[best]:.4f} per window over {ch.n_windows} windows (gain {ch.gain:+.4f} +- "
        f"{ch.gain_se:.4f}) -> rank {ch.rank}, "
        f"scale {ch.scale}, forgetting {ch.forgetting}")
    sp = _spread(pop, list(every.values()))
    prior = _prior(pop, sp, max(ch.rank, 1), ch.scale)
    weights = _posteriors(prior, ch.forgetting, train, test, pop,
                          {"rank": ch.rank, "scale": ch.scale, "forgetting": ch.forgetting})
    return LowRankPersonalized(ch, prior, sp, weights)


def format_choice(ch: LowRankChoice, sp: Spread) -> str:
    top = sorted(ch.scores.items(), key=lambda kv: -kv[1])[:3]
    share = sp.values / max(float(sp.values.sum()), 1e-300)
    return (f"Low-rank personal part: rank {ch.rank}, scale {ch.scale}, forgetting "
            f"{ch.forgetting} (prequential log P per window over {ch.n_windows} training "
            f"windows: general {ch.general_score:.4f}; best settings "
            + ", ".join(f"r{r} c{c} lambda {lam}: {v:.4f}" for (r, c, lam), v in top)
            + f"; the best one's gain {ch.gain:+.4f} +- {ch.gain_se:.4f} (se, paired over "
              "drivers): chosen only when the gain exceeds its se). Spread of the drivers' "
              "own fits: the first two directions carry "
              f"{share[0]:.0%} and {share[1]:.0%} of it.\n")


def low_rank_model(every: Mapping[str, FeatureBuffer], pop: Population,
                   log: Callable[[str], None] = lambda _m: None) -> tuple[LowRankPrior, float]:
    """The online model of drivers outside ``every``: rank, scale and forgetting chosen on
    ``every``'s windows alone, directions around the general model of those windows."""
    bufs = [b for b in every.values() if b.n_scenes]
    ch = choose(every, pop)
    log(f"low rank (without the scored group): rank {ch.rank}, scale {ch.scale}, "
        f"forgetting {ch.forgetting}")
    general = pop.fit(bufs, 1).theta[0]
    sp = spread([pop.windows(b) for b in bufs], general, pop.free, pop.l2)
    return _prior(pop, sp, max(ch.rank, 1), ch.scale), ch.forgetting


# ---- the headway model --------------------------------------------------------------------------
def has_axes(pop: Population, axes: Sequence[str] = HEADWAY_AXES[0]) -> bool:
    return all(a in pop.general.feature_names for a in axes)


@dataclass
class AxisChoice:
    """The chosen personal axes (() = general), prior sd and forgetting, and the prequential
    score (mean log P(human) per predicted window) of every setting."""

    axes: tuple[str, ...]
    sd: float
    forgetting: float
    scores: dict[tuple[tuple[str, ...], float, float], float]
    general_score: float
    n_windows: int
    gain: float = float("nan")        # the best setting's gain over general per window
    gain_se: float = float("nan")     # and its standard error (paired over drivers)


@dataclass
class AxisPersonalized:
    choice: AxisChoice
    prior: LowRankPrior
    weights: dict[str, RewardWeights]


def _axis(pop: Population, mean: np.ndarray, axes: Sequence[str], sd: float) -> LowRankPrior:
    g = pop.general
    return axis_prior(mean, axes, sd, pop.free, g.feature_names, g.feature_scales)


def choose_axis(every: Mapping[str, FeatureBuffer], pop: Population, n_groups: int = 5,
                axes_grid: Sequence[Sequence[str]] = HEADWAY_AXES,
                sds: Sequence[float] = HEADWAY_SDS, grid: Sequence[float] = FORGETTING_GRID
                ) -> AxisChoice:
    """(axes, sd, forgetting) by prequential likelihood, each driver predicted around the
    general model fitted without its group; the best setting must beat that general model by
    more than the standard error of its gain (paired over drivers; else general)."""
    keys = sorted(k for k in every if every[k].n_scenes)
    means = {}
    for group in driver_groups(keys, n_groups):
        m = pop.fit([every[k] for k in keys if k not in group], 1).theta[0]
        means.update(dict.fromkeys(group, m))
    drivers = [k for k in keys if every[k].n_scenes >= 2]
    wins = [pop.windows(every[k]) for k in drivers]
    axes_grid = [tuple(a) for a in axes_grid if has_axes(pop, a)]
    general = choose_forgetting([_axis(pop, means[k], (), 0.0) for k in drivers], wins, (1.0,))
    scores, per = _scores([(axes, float(sd)) for axes in axes_grid for sd in sds],
                          lambda a_sd: [_axis(pop, means[k], *a_sd) for k in drivers], wins, grid)
    n = general.n_windows
    if not scores:
        return AxisChoice((), 0.0, 1.0, scores, general.score[0], n)
    # ties: fewer axes, smaller sd, less forgetting
    best = max(scores, key=lambda key: (scores[key], -len(key[0]), -key[1], key[2]))
    gain, se = beats(per[best], general.driver_scores[:, 0], n)
    if gain <= se:
        return AxisChoice((), 0.0, 1.0, scores, general.score[0], n, gain, se)
    return AxisChoice(*best, scores, general.score[0], n, gain, se)


def personalize_axis(train: Mapping[str, FeatureBuffer], test: Mapping[str, FeatureBuffer],
                     pop: Population, pool: Mapping[str, FeatureBuffer] | None = None,
                     log: Callable[[str], None] = lambda _m: None, **grids) -> AxisPersonalized:
    """The headway choice (``grids``: ``choose_axis``'s) and each evaluated driver's posterior
    weights around the general model (windows weighted by nearness to its test block)."""
    every = {**dict(pool or {}), **dict(train)}
    ch = choose_axis(every, pop, **grids)
    log(f"headway: general {ch.general_score:.4f} per window over {ch.n_windows} windows, best "
        f"gain {ch.gain:+.4f} +- {ch.gain_se:.4f} -> axes {ch.axes or 'none'}, sd {ch.sd}, "
        f"forgetting {ch.forgetting}")
    prior = _axis(pop, np.asarray(pop.general.weights, float), ch.axes, ch.sd)
    weights = _posteriors(prior, ch.forgetting, train, test, pop,
                          {"axes": list(ch.axes), "sd": ch.sd, "forgetting": ch.forgetting})
    return AxisPersonalized(ch, prior, weights)


def axis_model(every: Mapping[str, FeatureBuffer], pop: Population,
               log: Callable[[str], None] = lambda _m: None) -> tuple[LowRankPrior, float]:
    """The online headway model of drivers outside ``every``: chosen on ``every``'s windows
    alone, around the general model of those windows."""
    ch = choose_axis(every, pop)
    log(f"headway (without the scored group): axes {ch.axes or 'none'}, sd {ch.sd}, "
        f"forgetting {ch.forgetting}")
    mean = pop.fit([b for b in every.values() if b.n_scenes], 1).theta[0]
    return _axis(pop, mean, ch.axes, ch.sd), ch.forgetting


def format_axis_choice(ch: AxisChoice) -> str:
    top = sorted(ch.scores.items(), key=lambda kv: -kv[1])[:3]
    return (f"Headway personal part: axes {', '.join(ch.axes) or 'none (general)'}, prior sd "
            f"{ch.sd}, forgetting {ch.forgetting} (prequential log P per window over "
            f"{ch.n_windows} training windows: general {ch.general_score:.4f}; best settings "
            + ", ".join(f"{'+'.join(a)} sd {sd} lambda {lam}: {v:.4f}"
                        for (a, sd, lam), v in top)
            + f"; the best one's gain {ch.gain:+.4f} +- {ch.gain_se:.4f} (se, paired over "
              "drivers): chosen only when the gain exceeds its se).\n")
