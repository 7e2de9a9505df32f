"""The former NumPy max-ent fit (per-epoch array calls), kept as the reference the compiled fit
in ``core/irl.py`` must equal to 1e-9: the same objective, Adam schedule and per-epoch records."""
from __future__ import annotations

import numpy as np
from scipy.special import logsumexp

from drivirl_nodes.core.irl import FeatureBuffer, IRLConfig, Prior, _partition_mask, _problem
from drivirl_nodes.core.metrics import human_likeness
from drivirl_nodes.core.reward import RewardWeights, feature_scales_from, normalize


def scene_stats(Fn: np.ndarray, theta: np.ndarray, pm: np.ndarray, hidx: np.ndarray):
    """Rewards, log partition, probabilities, expected features, human features and log P(h)."""
    S = Fn.shape[0]
    r = np.where(pm, Fn @ theta, -np.inf)
    lse = logsumexp(r, axis=1)
    P = np.exp(r - lse[:, None])
    E = np.einsum("sm,smk->sk", P, Fn)
    fh = Fn[np.arange(S), hidx]
    ll = fh @ theta - lse
    return r, P, E, fh, ll


def objective(prob, theta: np.ndarray) -> tuple[float, np.ndarray]:
    _, _, E, fh, ll = scene_stats(prob.Fn, theta, prob.pm, prob.hidx)
    f = prob.free
    J = ll.sum() / prob.div - prob.l2 * np.sum(theta[f] ** 2)
    g = (fh - E).sum(axis=0) / prob.div - 2.0 * prob.l2 * theta
    if prob.prior is not None and prob.prior.active:
        d = theta - prob.prior.weights
        lam = np.broadcast_to(np.asarray(prob.prior.strength, float), d.shape)
        J -= float(np.sum(lam[f] * d[f] ** 2))
        g = g - 2.0 * lam * d
    return float(J), np.where(f, g, 0.0)


def record(prob, theta: np.ndarray, k: int) -> dict:
    _, P, E, fh, ll = scene_stats(prob.Fn, theta, prob.pm, prob.hidx)
    hl = human_likeness(prob.fde_part, P, k=k, mask=prob.pm)
    return {"log_likelihood": float(ll.mean()),
            "feature_difference": float(np.linalg.norm(fh.mean(0) - E.mean(0))),
            "human_likeness": float(np.nanmean(hl)),
            "objective": objective(prob, theta)[0]}


def adam_fit(buffer: FeatureBuffer, config: IRLConfig,
             scales: np.ndarray | None = None, prior: Prior | None = None
             ) -> tuple[np.ndarray, dict]:
    """(weights, history) of the paper's Adam schedule, one NumPy epoch at a time."""
    if scales is None:
        scales = feature_scales_from(buffer.features[buffer.mask],
                                     feature_names=tuple(buffer.feature_names))
    prob = _problem(buffer, config, np.asarray(scales, float), prior)
    theta = prob.theta0.copy()
    free = prob.free
    m = np.zeros_like(theta)
    v = np.zeros_like(theta)
    records, thetas = [], []
    for e in range(config.epochs):
        records.append(record(prob, theta, config.hl_k))
        thetas.append(theta.copy())
        _, g = objective(prob, theta)
        m = np.where(free, config.beta1 * m + (1 - config.beta1) * g, 0.0)
        v = np.where(free, config.beta2 * v + (1 - config.beta2) * g * g, 0.0)
        m_hat = m / (1 - config.beta1 ** (e + 1))
        v_hat = v / (1 - config.beta2 ** (e + 1))
        theta = theta + np.where(free, config.lr * m_hat / (np.sqrt(v_hat) + config.eps), 0.0)
    hist = {k: np.array([r[k] for r in records], float) for k in
            ("log_likelihood", "feature_difference", "human_likeness", "objective")}
    hist["theta"] = np.array(thetas, float).reshape(len(thetas), theta.size)
    hist["final"] = record(prob, theta, config.hl_k)
    return theta, hist


def evaluate_weights(buffer: FeatureBuffer, weights: RewardWeights, k: int = 3,
                     include_human: bool = False) -> dict:
    """The former NumPy scoring of a buffer (probabilities, HL top-k, top-1 FDE, log P(h))."""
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
