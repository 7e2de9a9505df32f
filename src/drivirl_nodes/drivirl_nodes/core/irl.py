"""Maximum-entropy IRL on a cached feature buffer (paper Sec. III-C, Eq. 3-5).

For scene s with entries j (candidates, plus the human entry h_s when it is part of the partition),
P_s(j) = exp(theta . f_sj) / sum_j' exp(theta . f_sj') on normalized features. The objective
sum_s [theta . f_sh - logsumexp_j theta . f_sj] - l2 |theta|^2 is concave (a conditional logit
with a ridge): the paper ascends it with 200 full-batch Adam epochs, the exact fit maximizes it
with L-BFGS-B to a gradient tolerance; an optional Gaussian prior (shrinkage towards the
general weights) adds -strength |theta - prior|^2. Its gradient is
sum_s (f_sh - E_Ps[f]) - 2 l2 theta ('sum', the reference, method §12.2) or the mean over
scenes ('mean'). Fixed coordinates (collision = -10) are set once and masked out of the gradient
and the optimizer state, so they stay exactly fixed (docs/method.md §11.3). Everything is
vectorized over scenes and entries: one epoch is one compiled pass over the (S, M, K) buffer
(numba).
"""
from __future__ import annotations

import functools
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np
from numba import njit
from scipy.optimize import minimize
from scipy.special import logsumexp

from . import numba_cache  # first: where the compiled kernels are cached
from .reward import DEFAULT_FEATURE_NAMES, RewardWeights, feature_scales_from, normalize


class Optimizer(StrEnum):
    """How the (convex) objective is maximized."""

    ADAM = "adam"        # the paper's fixed schedule: full-batch Adam, ``epochs`` steps
    LBFGS = "lbfgs"      # the exact fit: L-BFGS-B with the analytic gradient, to ``tol``


class GradientScale(StrEnum):
    """Log-likelihood summed over scenes (the reference, method §12.2) or averaged."""

    SUM = "sum"
    MEAN = "mean"


@dataclass(frozen=True)
class IRLConfig:
    """Hyper-parameters of the max-ent fit (paper: Adam, lr 0.05, lambda 0.01, 200 epochs).

    fixed: (feature name, weight) pairs held exactly (collision = -10, method §11.3); a dict is
    accepted and stored as sorted pairs. tol / max_iter apply to the L-BFGS fit only.
    nonpositive: features whose weight the fit keeps <= 0 (costs by their definition: a fit
    that paid for jerk or for running below the desired speed drives by it; L-BFGS-B bounds,
    the L-BFGS fit only; empty: unconstrained, the paper's fit).
    """

    lr: float = 0.05
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    l2: float = 0.01
    epochs: int = 200
    init_std: float = 0.05
    seed: int = 0
    fixed: tuple[tuple[str, float], ...] = (("collision", -10.0),)
    include_human_in_partition: bool = True   # reference: the human is one of the M = 31 entries
    gradient: GradientScale = GradientScale.SUM
    hl_k: int = 3                             # human likeness = min FDE over the top k
    optimizer: Optimizer = Optimizer.ADAM
    tol: float = 1e-8                         # L-BFGS: projected-gradient tolerance
    max_iter: int = 5000
    record_history: bool = True               # per-epoch / per-iterate metrics (off in the CV)
    nonpositive: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        fixed = self.fixed.items() if isinstance(self.fixed, Mapping) else (self.fixed or ())
        object.__setattr__(self, "fixed", tuple(sorted((str(k), float(v)) for k, v in fixed)))
        object.__setattr__(self, "nonpositive", tuple(sorted(map(str, self.nonpositive))))
        for name, enum in (("gradient", GradientScale), ("optimizer", Optimizer)):
            try:
                object.__setattr__(self, name, enum(getattr(self, name)))
            except ValueError:
                raise ValueError(f"{name} must be one of {[e.value for e in enum]}, "
                                 f"not {getattr(self, name)!r}") from None
        if self.l2 < 0 or self.epochs < 0 or self.tol <= 0 or self.max_iter < 1:
            raise ValueError("l2 >= 0, epochs >= 0, tol > 0 and max_iter >= 1 are required")
        if self.nonpositive and self.optimizer is not Optimizer.LBFGS:
            raise ValueError("sign constraints (nonpositive) need optimizer='lbfgs'")

    @property
    def fixed_weights(self) -> dict[str, float]:
        return dict(self.fixed)


@dataclass
class FeatureBuffer:
    """Trajectory features of S training/test scenes, padded to M entries per scene.

    features: (S, M, K) raw (unnormalized) features; mask: (S, M) valid entries; human_index:
    (S,) index of the human demonstration entry (-1: no human entry, e.g. a test buffer); fde:
    (S, M) final displacement error [m] of each entry against the log.
    """

    features: np.ndarray
    mask: np.ndarray
    human_index: np.ndarray
    fde: np.ndarray
    feature_names: tuple[str, ...] = DEFAULT_FEATURE_NAMES
    scene_ids: tuple[str, ...] = ()

    @property
    def n_scenes(self) -> int:
        return int(self.features.shape[0])

    @classmethod
    def stack(cls, features: Sequence[np.ndarray], human_index: Sequence[int],
              fde: Sequence[np.ndarray], feature_names: Sequence[str] = DEFAULT_FEATURE_NAMES,
              scene_ids: Sequence[str] | None = None) -> FeatureBuffer:
        """Pad per-scene (M_s, K) features and (M_s,) FDE arrays to one buffer."""
        S = len(features)
        K = len(feature_names)
        M = max((int(np.shape(f)[0]) for f in features), default=0)
        F = np.zeros((S, M, K))
        D = np.full((S, M), np.nan)
        mask = np.zeros((S, M), bool)
        for s, (f, d) in enumerate(zip(features, fde)):   # buffer assembly, once per scene set
            f = np.asarray(f, float).reshape(-1, K)
            F[s, :f.shape[0]] = f
            D[s, :f.shape[0]] = np.asarray(d, float)
            mask[s, :f.shape[0]] = True
        ids = tuple(str(i) for i in scene_ids) if scene_ids is not None else \
            tuple(str(i) for i in range(S))
        return cls(F, mask, np.asarray(human_index, int).reshape(S), D, tuple(feature_names), ids)

    @classmethod
    def concatenate(cls, buffers: Sequence[FeatureBuffer]) -> FeatureBuffer:
        """Pool buffers (same feature names) into one, re-padding to the largest M."""
        names = buffers[0].feature_names
        if any(b.feature_names != names for b in buffers):
            raise ValueError("buffers have different feature names")
        M = max(b.features.shape[1] for b in buffers)
        pad = lambda a, val: np.pad(a, [(0, 0), (0, M - a.shape[1])] + [(0, 0)] * (a.ndim - 2),
                                    constant_values=val)
        return cls(np.concatenate([pad(b.features, 0.0) for b in buffers]),
                   np.concatenate([pad(b.mask, False) for b in buffers]),
                   np.concatenate([b.human_index for b in buffers]),
                   np.concatenate([pad(b.fde, np.nan) for b in buffers]),
                   names, tuple(i for b in buffers for i in b.scene_ids))

    def select(self, scenes: np.ndarray) -> FeatureBuffer:
        """Subset of scenes (index array or boolean mask)."""
        idx = np.arange(self.n_scenes)[scenes]
        return FeatureBuffer(self.features[idx], self.mask[idx], self.human_index[idx],
                             self.fde[idx], self.feature_names,
                             tuple(self.scene_ids[i] for i in idx) if self.scene_ids else ())

    def select_features(self, names: Sequence[str]) -> FeatureBuffer:
        """Keep only the named features (ablations, e.g. without 'interaction')."""
        cols = [self.feature_names.index(n) for n in names]
        # C order: a pickled copy (Dask) has the same layout, hence bit-identical sums
        return FeatureBuffer(np.ascontiguousarray(self.features[..., cols]), self.mask,
                             self.human_index, self.fde, tuple(names), self.scene_ids)

    def save(self, path: str | Path) -> Path:
        """Write the buffer cache (.npz)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(p, features=self.features, mask=self.mask,
                            human_index=self.human_index, fde=self.fde,
                            feature_names=np.array(self.feature_names),
                            scene_ids=np.array(self.scene_ids, dtype=str))
        return p

    @classmethod
    def load(cls, path: str | Path) -> FeatureBuffer:
        with np.load(path, allow_pickle=False) as z:
            return cls(z["features"], z["mask"], z["human_index"], z["fde"],
                       tuple(str(s) for s in z["feature_names"]),
                       tuple(str(s) for s in z["scene_ids"]))


def _partition_mask(buffer: FeatureBuffer, include_human: bool) -> np.ndarray:
    pm = buffer.mask.copy()
    if not include_human:
        has_h = buffer.human_index >= 0
        pm[np.flatnonzero(has_h), buffer.human_index[has_h]] = False
    return pm


# ---- the compiled objective: one pass over the buffer per evaluation --------------------------
@njit(cache=True)
def _log_partition(r, ok):
    """log sum_j exp(r_j) over the entries ``ok``, as scipy's logsumexp computes it (the max
    terms separated out: log1p(rest / n_max) + log(n_max) + max)."""
    mx = -math.inf
    for j in range(r.size):
        if ok[j] and r[j] > mx:
            mx = r[j]
    n_max, rest = 0, 0.0
    for j in range(r.size):
        if ok[j]:
            if r[j] == mx:
                n_max += 1
            else:
                rest += math.exp(r[j] - mx)
    if n_max == 0:
        return math.nan
    if rest != 0.0:
        rest = rest / n_max
    return math.log1p(rest) + math.log(n_max) + mx


@njit(cache=True)
def _top_k_min(p, ok, fde, k):
    """Human likeness of one scene: min FDE over the k most probable valid entries (ties to the
    lower index, as a stable sort); NaN when an FDE taken is NaN or no entry is valid."""
    taken = np.zeros(p.size, np.bool_)
    hl, n = math.inf, 0
    for _ in range(k):
        best, jb = -math.inf, -1
        for j in range(p.size):
            if ok[j] and not taken[j] and (jb < 0 or p[j] > best):
                best, jb = p[j], j
        if jb < 0:
            break
        taken[jb] = True
        n += 1
        if math.isnan(fde[jb]) or math.isnan(hl):
            hl = math.nan
        elif fde[jb] < hl:
            hl = fde[jb]
    return hl if n > 0 and not math.isinf(hl) else math.nan


@njit(cache=True)
def _evaluate(Fn, pm, hidx, fde_part, free, theta, div, l2, prior_w, prior_s, k, stats, g):
    """The objective at theta in one pass over the buffer: g (K,) its gradient on the free
    coordinates (0 elsewhere); stats (4,) = objective, mean log P(human), |mean f_h - mean
    E[f]|_2 and (k > 0) the mean human likeness over the scenes where it is defined."""
    S, M, K = Fn.shape
    r, p = np.empty(M), np.empty(M)
    fh_sum, e_sum = np.zeros(K), np.zeros(K)
    ll_sum, hl_sum, hl_n = 0.0, 0.0, 0
    for s in range(S):
        for j in range(M):
            if pm[s, j]:
                acc = 0.0
                for q in range(K):
                    acc += Fn[s, j, q] * theta[q]
                r[j] = acc
            else:
                r[j] = -math.inf
        lse = _log_partition(r, pm[s])
        h = hidx[s]
        rh = 0.0
        for q in range(K):
            rh += Fn[s, h, q] * theta[q]
            fh_sum[q] += Fn[s, h, q]
        ll_sum += rh - lse
        for j in range(M):
            p[j] = math.exp(r[j] - lse)
            if p[j] != 0.0:
                for q in range(K):
                    e_sum[q] += p[j] * Fn[s, j, q]
        if k > 0:
            hl = _top_k_min(p, pm[s], fde_part[s], k)
            if not math.isnan(hl):
                hl_sum += hl
                hl_n += 1
    J = ll_sum / div
    pen, pen_prior = 0.0, 0.0
    fd = 0.0
    for q in range(K):
        dq = fh_sum[q] / S - e_sum[q] / S
        fd += dq * dq
        g[q] = (fh_sum[q] - e_sum[q]) / div - 2.0 * l2 * theta[q]
        if prior_s[q] > 0.0:
            g[q] = g[q] - 2.0 * prior_s[q] * (theta[q] - prior_w[q])
        if free[q]:
            pen += theta[q] ** 2
            if prior_s[q] > 0.0:
                pen_prior += prior_s[q] * (theta[q] - prior_w[q]) ** 2
        else:
            g[q] = 0.0
    J = J - l2 * pen - pen_prior
    stats[0], stats[1], stats[2] = J, ll_sum / S, math.sqrt(fd)
    stats[3] = hl_sum / hl_n if hl_n > 0 else math.nan


@njit(cache=True)
def _adam_kernel(Fn, pm, hidx, fde_part, free, theta0, div, l2, prior_w, prior_s, k,
                 lr, beta1, beta2, eps, records, thetas):
    """``records.shape[0]`` full-batch Adam steps on the free coordinates; records (epochs, 4)
    and thetas (epochs, K) get each epoch's metrics and weights before its update."""
    K = theta0.size
    theta, m, v, g, st = theta0.copy(), np.zeros(K), np.zeros(K), np.empty(K), np.empty(4)
    for e in range(records.shape[0]):
        _evaluate(Fn, pm, hidx, fde_part, free, theta, div, l2, prior_w, prior_s, k, st, g)
        records[e, :] = st
        thetas[e, :] = theta
        c1, c2 = 1 - beta1 ** (e + 1), 1 - beta2 ** (e + 1)
        for q in range(K):
            if free[q]:
                m[q] = beta1 * m[q] + (1 - beta1) * g[q]
                v[q] = beta2 * v[q] + (1 - beta2) * g[q] * g[q]
                theta[q] = theta[q] + lr * (m[q] / c1) / (math.sqrt(v[q] / c2) + eps)
            else:
                m[q], v[q] = 0.0, 0.0
    return theta


_RECORD_KEYS = ("objective", "log_likelihood", "feature_difference", "human_likeness")


@dataclass(frozen=True)
class Prior:
    """Gaussian prior N(weights, 1 / (2 strength)) on the free weights (shrinkage IRL): the
    objective gains -sum_k strength_k (theta_k - weights_k)^2; strength 0 is no prior. A scalar
    strength is isotropic; a (K,) array is one precision per feature (hierarchical prior with
    per-feature population variances, ``pipeline.personalization``)."""

    weights: np.ndarray
    strength: float | np.ndarray

    @property
    def active(self) -> bool:
        return bool(np.any(np.asarray(self.strength, float) > 0))

    @property
    def mean_strength(self) -> float:
        """The strength as one number (the mean over features) for summaries."""
        return float(np.mean(self.strength))


@dataclass
class _Problem:
    """The normalized buffer and everything the objective needs, built once per fit."""

    Fn: np.ndarray
    pm: np.ndarray
    hidx: np.ndarray
    fde_part: np.ndarray
    free: np.ndarray
    theta0: np.ndarray          # fixed coordinates set, free ones at the initial point
    div: float
    l2: float
    prior: Prior | None
    upper: np.ndarray | None = None     # (K,) upper bounds of the weights (None: none)

    @functools.cached_property
    def _prior_args(self) -> tuple[np.ndarray, np.ndarray]:
        """(prior weights (K,), strength per feature (K,)): zeros without an active prior.
        Once per problem: an L-BFGS fit evaluates the objective ~10 times."""
        K = self.free.size
        if self.prior is None or not self.prior.active:
            return np.zeros(K), np.zeros(K)
        w = np.ascontiguousarray(self.prior.weights, dtype=np.float64)
        lam = np.broadcast_to(np.asarray(self.prior.strength, np.float64), (K,))
        return w, np.ascontiguousarray(lam)

    def evaluate(self, theta: np.ndarray, k: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(stats (4,): objective, mean log P(human), feature difference, mean HL (k > 0),
        gradient (K,)) at theta: the compiled pass."""
        stats, g = np.empty(4), np.empty(self.free.size)
        pw, ps = self._prior_args
        _evaluate(self.Fn, self.pm, self.hidx, self.fde_part, self.free,
                  np.ascontiguousarray(theta, dtype=np.float64), self.div, self.l2, pw, ps,
                  int(k), stats, g)
        return stats, g

    def objective(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """(J, dJ/dtheta): mean or summed log P(human) minus the penalties (free coords)."""
        stats, g = self.evaluate(theta)
        return float(stats[0]), g


def _problem(buffer: FeatureBuffer, config: IRLConfig, scales: np.ndarray,
             prior: Prior | None) -> _Problem:
    names = tuple(buffer.feature_names)
    K = len(names)
    Fn = normalize(buffer.features, scales) * buffer.mask[..., None]
    pm = _partition_mask(buffer, config.include_human_in_partition)
    rng = np.random.default_rng(config.seed)
    theta = rng.normal(0.0, config.init_std, K)
    if prior is not None:
        theta = np.asarray(prior.weights, float).copy()
    free = np.ones(K, bool)
    for name, val in config.fixed:
        if name in names:
            theta[names.index(name)] = float(val)
            free[names.index(name)] = False
    div = 1.0 if config.gradient is GradientScale.SUM else float(buffer.n_scenes)
    upper = None
    if any(n in names for n in config.nonpositive):
        upper = np.where(np.isin(np.asarray(names), config.nonpositive) & free, 0.0, np.inf)
        theta = np.minimum(theta, upper)            # a feasible start
    c = np.ascontiguousarray
    return _Problem(c(Fn, dtype=np.float64), c(pm, dtype=np.bool_),
                    c(buffer.human_index, dtype=np.int64),
                    c(np.where(pm, buffer.fde, np.nan), dtype=np.float64), free, theta,
                    div, float(config.l2), prior, upper)


def _record(prob: _Problem, theta: np.ndarray, k: int) -> dict:
    stats, _ = prob.evaluate(theta, max(int(k), 1))
    return dict(zip(_RECORD_KEYS, map(float, stats)))


def _history(records: np.ndarray, thetas: np.ndarray) -> dict:
    """Per-iterate arrays from records (n, 4) in ``_RECORD_KEYS`` order and thetas (n, K)."""
    col = {key: i for i, key in enumerate(_RECORD_KEYS)}
    hist = {key: np.array(records[:, col[key]], float) for key in
            ("log_likelihood", "feature_difference", "human_likeness", "objective")}
    hist["theta"] = np.array(thetas, float)
    return hist


def _adam(prob: _Problem, config: IRLConfig) -> tuple[np.ndarray, dict, dict]:
    """The paper's schedule: ``epochs`` full-batch Adam steps on the free coordinates, the
    whole loop compiled (``_adam_kernel``)."""
    K = prob.theta0.size
    records, thetas = np.empty((config.epochs, 4)), np.empty((config.epochs, K))
    pw, ps = prob._prior_args
    theta = _adam_kernel(prob.Fn, prob.pm, prob.hidx, prob.fde_part, prob.free,
                         np.ascontiguousarray(prob.theta0, dtype=np.float64), prob.div, prob.l2,
                         pw, ps, max(int(config.hl_k), 1), float(config.lr),
                         float(config.beta1), float(config.beta2), float(config.eps),
                         records, thetas)
    return theta, _history(records, thetas), {"iterations": config.epochs, "converged": False}


def _lbfgs(prob: _Problem, config: IRLConfig) -> tuple[np.ndarray, dict, dict]:
    """The exact fit: the objective is concave in the free weights (a conditional logit with
    a ridge), so L-BFGS-B with the analytic gradient reaches its maximum to ``tol``."""
    free = prob.free
    base = prob.theta0.copy()

    def full(x: np.ndarray) -> np.ndarray:
        t = base.copy()
        t[free] = x
        return t

    def neg(x: np.ndarray) -> tuple[float, np.ndarray]:
        J, g = prob.objective(full(x))
        return -J, -g[free]

    k = max(int(config.hl_k), 1)
    records, thetas = [prob.evaluate(base, k)[0]], [base.copy()]

    def step(x: np.ndarray) -> None:
        records.append(prob.evaluate(full(x), k)[0])
        thetas.append(full(x))

    bounds = None if prob.upper is None else [(None, u if math.isfinite(u) else None)
                                              for u in prob.upper[free]]
    res = minimize(neg, base[free], jac=True, method="L-BFGS-B", bounds=bounds,
                   callback=step if config.record_history else None,
                   options={"maxiter": config.max_iter, "gtol": config.tol, "ftol": 1e-15,
                            "maxcor": 20})
    theta = full(res.x)
    J, grad = prob.objective(theta)
    if prob.upper is not None:       # at an active bound only the outward gradient is left
        grad = np.where((theta >= prob.upper) & (grad > 0), 0.0, grad)
    gnorm = float(np.abs(grad).max())
    # a line search that cannot improve f any more (ABNORMAL) at a gradient that is zero to the
    # objective's rounding (sqrt(eps) relative) is at the optimum; any larger gradient is not
    stationary = gnorm <= max(config.tol, np.sqrt(np.finfo(float).eps) * max(1.0, abs(J)))
    info = {"iterations": int(res.nit), "converged": bool(res.success or stationary),
            "gradient_norm": gnorm, "message": str(res.message)}
    return theta, _history(np.array(records).reshape(-1, 4),
                           np.array(thetas).reshape(-1, theta.size)), info


def fit_maxent(buffer: FeatureBuffer, config: IRLConfig = IRLConfig(),
               scales: np.ndarray | None = None, driver_id: str = "general",
               prior: Prior | None = None) -> tuple[RewardWeights, dict]:
    """Fit linear reward weights to the human entries of ``buffer``; returns (weights, history).

    ``prior`` (with ``scales`` of the prior's weights) makes it the MAP fit under a Gaussian
    prior (shrinkage towards e.g. the general weights). history: arrays per epoch / L-BFGS
    iterate (before that update) 'log_likelihood' (mean log P(human)), 'feature_difference'
    (|mean f_h - mean E[f]|_2, normalized features), 'human_likeness' (mean train HL over the
    partition entries), 'objective', 'theta'; plus 'final' at the returned weights.
    """
    if np.any(buffer.human_index < 0):
        raise ValueError("every training scene needs a human entry (human_index >= 0)")
    names = tuple(buffer.feature_names)
    if scales is None:
        scales = feature_scales_from(buffer.features[buffer.mask], feature_names=names)
    scales = np.asarray(scales, float)
    prob = _problem(buffer, config, scales, prior)
    run = _lbfgs if config.optimizer is Optimizer.LBFGS else _adam
    theta, hist, info = run(prob, config)
    if not np.all(np.isfinite(theta)):
        raise FloatingPointError(f"non-finite weights fitted for {driver_id}")
    final = _record(prob, theta, config.hl_k)
    hist["final"] = final
    summary = {"scenes": buffer.n_scenes, "epochs": config.epochs, **final, **info,
               "optimizer": config.optimizer.value,
               "include_human_in_partition": config.include_human_in_partition,
               "gradient": config.gradient.value, "l2": config.l2, "lr": config.lr,
               "seed": config.seed, "fixed": config.fixed_weights,
               "prior_strength": 0.0 if prior is None else prior.mean_strength}
    if config.nonpositive:
        summary["nonpositive"] = list(config.nonpositive)
    return RewardWeights(str(driver_id), names, theta, scales, summary), hist


def fit_personalized(buffers_by_driver: Mapping[str, FeatureBuffer],
                     config: IRLConfig = IRLConfig()) -> dict[str, tuple[RewardWeights, dict]]:
    """One reward per driver, each with feature scales from its own training buffer."""
    return {str(d): fit_maxent(b, config, driver_id=str(d)) for d, b in buffers_by_driver.items()}


def fit_general(buffers: Sequence[FeatureBuffer] | Mapping[str, FeatureBuffer],
                config: IRLConfig = IRLConfig(),
                driver_id: str = "general") -> tuple[RewardWeights, dict]:
    """One reward for the pooled buffers of several drivers."""
    bl = list(buffers.values()) if isinstance(buffers, Mapping) else list(buffers)
    if not bl or not any(b.n_scenes for b in bl):
        raise ValueError("no training scenes to pool for the general fit")
    bl = [b for b in bl if b.n_scenes > 0]
    return fit_maxent(type(bl[0]).concatenate(bl), config, driver_id=driver_id)


@njit(cache=True)
def _score_kernel(F, cols, scales, w, pm, fde, k, P, hl, top1):
    """Softmax over the entries ``pm`` of each scene with weights w on F[..., cols] / scales,
    and the top-k / top-1 human likeness from it, in one pass (P, hl, top1 written)."""
    S, M = pm.shape
    r = np.empty(M)
    for s in range(S):
        for j in range(M):
            if pm[s, j]:
                acc = 0.0
                for q in range(cols.size):
                    acc += F[s, j, cols[q]] / scales[q] * w[q]
                r[j] = acc
            else:
                r[j] = -math.inf
        lse = _log_partition(r, pm[s])
        for j in range(M):
            P[s, j] = math.exp(r[j] - lse)
        hl[s] = _top_k_min(P[s], pm[s], fde[s], k)
        top1[s] = _top_k_min(P[s], pm[s], fde[s], 1)


def fisher_information(buffer: FeatureBuffer, weights: RewardWeights,
                       include_human: bool = True) -> np.ndarray:
    """(K, K) Fisher information of the summed log-likelihood at ``weights``: the sum over
    scenes of the covariance of the normalized features under P_s (the negative Hessian of
    sum_s log P(h_s)). Its inverse is the sampling covariance of the maximum-likelihood
    weights; directions with small eigenvalues are poorly identified by the data."""
    cols = [buffer.feature_names.index(n) for n in weights.feature_names]
    pm = buffer.mask.copy() if include_human else _partition_mask(buffer, False)
    Fn = normalize(buffer.features[..., cols], weights.feature_scales) * pm[..., None]
    r = np.where(pm, Fn @ weights.weights, -np.inf)
    P = np.exp(r - logsumexp(r, axis=1, keepdims=True))
    E = np.einsum("sm,smk->sk", P, Fn)
    return np.einsum("sm,smk,sml->kl", P, Fn, Fn) - E.T @ E


def evaluate_weights(buffer: FeatureBuffer, weights: RewardWeights, k: int = 3,
                     include_human: bool = False) -> dict:
    """Score a buffer with learned weights: per-scene HL (top-k), top-1 FDE, probabilities and,
    where a human entry exists and is ranked, log P(human). Test protocol: human excluded.
    One compiled pass (``_score_kernel``; ties in probability rank the lower index first)."""
    cols = np.array([buffer.feature_names.index(n) for n in weights.feature_names], np.int64)
    pm = buffer.mask.copy() if include_human else _partition_mask(buffer, False)
    S, M = pm.shape
    P, hl, top1 = np.empty((S, M)), np.empty(S), np.empty(S)
    c = np.ascontiguousarray
    _score_kernel(c(buffer.features, dtype=np.float64), cols,
                  c(weights.feature_scales, dtype=np.float64), c(weights.weights, dtype=np.float64),
                  c(pm, dtype=np.bool_), c(buffer.fde, dtype=np.float64), max(int(k), 1),
                  P, hl, top1)
    out = {"probabilities": P, "mask": pm, "human_likeness": hl, "top1_fde": top1}
    if include_human and np.all(buffer.human_index >= 0):
        out["log_likelihood"] = np.log(np.maximum(
            P[np.arange(buffer.n_scenes), buffer.human_index], 1e-300))
    return out


def warm_up() -> numba_cache.WarmUp:
    """Compile (or load from numba's on-disk cache) the fitting and scoring kernels on a tiny
    buffer (Adam, L-BFGS, scoring), so that processes started after it (test workers, Dask
    workers, training runs) load them instead of each compiling them (~7 s of CPU on a cold
    cache). Safe to call more than once."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    k = len(DEFAULT_FEATURE_NAMES)
    buf = FeatureBuffer.stack([rng.normal(size=(6, k)) for _ in range(4)], [5] * 4,
                              [rng.random(6) for _ in range(4)])
    weights, _ = fit_maxent(buf, IRLConfig(epochs=2))
    fit_maxent(buf, IRLConfig(optimizer=Optimizer.LBFGS, epochs=2))
    evaluate_weights(buf, weights)
    return numba_cache.warm_up_result("fitting", time.perf_counter() - t0,
                                      (_adam_kernel, _evaluate, _score_kernel))
