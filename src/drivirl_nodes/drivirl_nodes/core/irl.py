"""Maximum-entropy IRL on a cached feature buffer (paper Sec. III-C, Eq. 3-5).

For scene s with entries j (candidates, plus the human entry h_s when it is part of the partition),
P_s(j) = exp(theta . f_sj) / sum_j' exp(theta . f_sj') on normalized features. The objective
sum_s [theta . f_sh - logsumexp_j theta . f_sj] - l2 |theta|^2 is concave (a conditional logit
with a ridge): the paper ascends it with 200 full-batch Adam epochs, the exact fit maximizes it
with L-BFGS-B to a gradient tolerance; an optional Gaussian prior (shrinkage towards the
general weights) adds -strength |theta - prior|^2. Its gradient is
sum_s (f_sh - E_Ps[f]) - 2 l2 theta ('sum', the reference, P18) or the mean over
scenes ('mean'). Fixed coordinates (collision = -10) are set once and masked out of the gradient
and the optimizer state, so they stay exactly fixed (P17). Everything is vectorized over scenes
and entries: one epoch is a few (S, M, K) array operations.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np
from scipy.special import logsumexp

from .metrics import human_likeness
from .reward import DEFAULT_FEATURE_NAMES, RewardWeights, feature_scales_from, normalize


class Optimizer(StrEnum):
    """How the (convex) objective is maximized."""

    ADAM = "adam"        # the paper's fixed schedule: full-batch Adam, ``epochs`` steps
    LBFGS = "lbfgs"      # the exact fit: L-BFGS-B with the analytic gradient, to ``tol``


class GradientScale(StrEnum):
    """Log-likelihood summed over scenes (the reference, P18) or averaged."""

    SUM = "sum"
    MEAN = "mean"


@dataclass(frozen=True)
class IRLConfig:
    """Hyper-parameters of the max-ent fit (paper: Adam, lr 0.05, lambda 0.01, 200 epochs).

    fixed: (feature name, weight) pairs held exactly (collision = -10, P17); a dict is accepted
    and stored as sorted pairs. tol / max_iter apply to the L-BFGS fit only.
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

    def __post_init__(self) -> None:
        fixed = self.fixed.items() if isinstance(self.fixed, Mapping) else (self.fixed or ())
        object.__setattr__(self, "fixed", tuple(sorted((str(k), float(v)) for k, v in fixed)))
        for name, enum in (("gradient", GradientScale), ("optimizer", Optimizer)):
            try:
                object.__setattr__(self, name, enum(getattr(self, name)))
            except ValueError:
                raise ValueError(f"{name} must be one of {[e.value for e in enum]}, "
                                 f"not {getattr(self, name)!r}") from None
        if self.l2 < 0 or self.epochs < 0 or self.tol <= 0 or self.max_iter < 1:
            raise ValueError("l2 >= 0, epochs >= 0, tol > 0 and max_iter >= 1 are required")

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


def _scene_stats(Fn: np.ndarray, theta: np.ndarray, pm: np.ndarray, hidx: np.ndarray):
    """Rewards, log partition, probabilities, expected features, human features and log P(h)."""
    S = Fn.shape[0]
    r = np.where(pm, Fn @ theta, -np.inf)                           # (S, M)
    lse = logsumexp(r, axis=1)                                       # (S,)
    P = np.exp(r - lse[:, None])
    E = np.einsum("sm,smk->sk", P, Fn)
    fh = Fn[np.arange(S), hidx]                                      # (S, K)
    ll = fh @ theta - lse
    return r, P, E, fh, ll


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

    def objective(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """(J, dJ/dtheta): mean or summed log P(human) minus the penalties (free coords)."""
        _, _, E, fh, ll = _scene_stats(self.Fn, theta, self.pm, self.hidx)
        f = self.free
        J = ll.sum() / self.div - self.l2 * np.sum(theta[f] ** 2)
        g = (fh - E).sum(axis=0) / self.div - 2.0 * self.l2 * theta
        if self.prior is not None and self.prior.active:
            d = theta - self.prior.weights
            lam = np.broadcast_to(np.asarray(self.prior.strength, float), d.shape)
            J -= float(np.sum(lam[f] * d[f] ** 2))
            g = g - 2.0 * lam * d
        return float(J), np.where(f, g, 0.0)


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
    return _Problem(Fn, pm, buffer.human_index, np.where(pm, buffer.fde, np.nan), free, theta,
                    div, config.l2, prior)


def _record(prob: _Problem, theta: np.ndarray, k: int) -> dict:
    _, P, E, fh, ll = _scene_stats(prob.Fn, theta, prob.pm, prob.hidx)
    hl = human_likeness(prob.fde_part, P, k=k, mask=prob.pm)
    return {"log_likelihood": float(ll.mean()),
            "feature_difference": float(np.linalg.norm(fh.mean(0) - E.mean(0))),
            "human_likeness": float(np.nanmean(hl)),
            "objective": prob.objective(theta)[0]}


def _history(records: list[dict], thetas: list[np.ndarray], K: int) -> dict:
    hist = {k: np.array([r[k] for r in records], float) for k in
            ("log_likelihood", "feature_difference", "human_likeness", "objective")}
    hist["theta"] = np.array(thetas, float).reshape(len(thetas), K)
    return hist


def _adam(prob: _Problem, config: IRLConfig) -> tuple[np.ndarray, dict, dict]:
    """The paper's schedule: ``epochs`` full-batch Adam steps on the free coordinates."""
    theta = prob.theta0.copy()
    free = prob.free
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    records, thetas = [], []
    for e in range(config.epochs):
        if config.record_history:
            records.append(_record(prob, theta, config.hl_k))
            thetas.append(theta.copy())
        _, g = prob.objective(theta)
        m = np.where(free, config.beta1 * m + (1 - config.beta1) * g, 0.0)
        v = np.where(free, config.beta2 * v + (1 - config.beta2) * g * g, 0.0)
        m_hat = m / (1 - config.beta1 ** (e + 1))
        v_hat = v / (1 - config.beta2 ** (e + 1))
        theta = theta + np.where(free, config.lr * m_hat / (np.sqrt(v_hat) + config.eps), 0.0)
    return theta, _history(records, thetas, theta.size), {"iterations": config.epochs,
                                                         "converged": False}


def _lbfgs(prob: _Problem, config: IRLConfig) -> tuple[np.ndarray, dict, dict]:
    """The exact fit: the objective is concave in the free weights (a conditional logit with
    a ridge), so L-BFGS-B with the analytic gradient reaches its maximum to ``tol``."""
    from scipy.optimize import minimize
    free = prob.free
    base = prob.theta0.copy()

    def full(x: np.ndarray) -> np.ndarray:
        t = base.copy()
        t[free] = x
        return t

    def neg(x: np.ndarray) -> tuple[float, np.ndarray]:
        J, g = prob.objective(full(x))
        return -J, -g[free]

    records, thetas = [_record(prob, base, config.hl_k)], [base.copy()]

    def step(x: np.ndarray) -> None:
        records.append(_record(prob, full(x), config.hl_k))
        thetas.append(full(x))

    res = minimize(neg, base[free], jac=True, method="L-BFGS-B",
                   callback=step if config.record_history else None,
                   options={"maxiter": config.max_iter, "gtol": config.tol, "ftol": 1e-15,
                            "maxcor": 20})
    theta = full(res.x)
    grad = prob.objective(theta)[1]
    info = {"iterations": int(res.nit), "converged": bool(res.success),
            "gradient_norm": float(np.abs(grad).max()), "message": str(res.message)}
    return theta, _history(records, thetas, theta.size), info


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
    where a human entry exists and is ranked, log P(human). Test protocol: human excluded."""
    cols = [buffer.feature_names.index(n) for n in weights.feature_names]
    Fn = normalize(buffer.features[..., cols], weights.feature_scales)
    pm = buffer.mask.copy() if include_human else _partition_mask(buffer, False)
    r = np.where(pm, Fn @ weights.weights, -np.inf)
    P = np.exp(r - logsumexp(r, axis=1, keepdims=True))
    out = {"probabilities": P, "mask": pm,
           "human_likeness": human_likeness(buffer.fde, P, k=k, mask=pm),
           "top1_fde": human_likeness(buffer.fde, P, k=1, mask=pm)}
    if include_human and np.all(buffer.human_index >= 0):
        out["log_likelihood"] = np.log(np.maximum(
            P[np.arange(buffer.n_scenes), buffer.human_index], 1e-300))
    return out
