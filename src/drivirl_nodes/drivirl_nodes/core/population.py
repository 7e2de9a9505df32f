"""A population of drivers as a few reward types, and one driver's posterior over them.

Per-driver max-ent fits from 2-3 windows have eight free weights each and lose to the
population; the population model has few personal parameters instead: T reward vectors
theta_1..theta_T (driver types) with shares pi_t, fitted by EM over the drivers' windows (a
driver's windows share one type: the E-step's responsibility of type t for driver d is
pi_t prod_s P(h_s | theta_t), the M-step a max-ent fit per type with every window weighted by
its driver's responsibility). T = 1 is the general model. A driver's personal parameters are its
T - 1 free responsibilities: the posterior over types given its own windows, each window's
log-likelihood weighted by lambda^(age in windows), so that recent windows count more
(lambda = 1: no forgetting); its reward is the posterior mean of the types' weights.

Everything works on normalized features (the population's feature scales) of any feature set:
the names come with the buffers. Fixed weights (the collision weight) stay at their value.
The math of one window is the conditional logit of ``core.irl``: log P(h_s) = theta . f_sh -
logsumexp_j theta . f_sj over the window's partition (the human included, as the fit).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from .irl import FeatureBuffer
from .reward import RewardWeights, normalize


@dataclass(frozen=True)
class Windows:
    """Windows (scenes) of one or more drivers on the population's scales.

    Fn: (S, M, K) normalized features, 0 outside the partition; pm: (S, M) partition mask;
    hidx: (S,) the human entry of each window."""

    Fn: np.ndarray
    pm: np.ndarray
    hidx: np.ndarray

    @property
    def n(self) -> int:
        return int(self.hidx.shape[0])

    def take(self, idx: np.ndarray | Sequence[int]) -> Windows:
        idx = np.asarray(idx, int)
        return Windows(self.Fn[idx], self.pm[idx], self.hidx[idx])


def windows_of(buffer: FeatureBuffer, feature_names: Sequence[str], scales: np.ndarray
               ) -> Windows:
    """The buffer's windows with the features ``feature_names`` divided by ``scales``; the
    partition is every entry, the human included (as the fit's)."""
    buf = buffer if tuple(buffer.feature_names) == tuple(feature_names) \
        else buffer.select_features(list(feature_names))
    if buf.n_scenes and np.any(buf.human_index < 0):
        raise ValueError("every window needs a human entry")
    pm = buf.mask.copy()
    Fn = normalize(buf.features, scales) * pm[..., None]
    return Windows(np.ascontiguousarray(Fn, float), pm, np.asarray(buf.human_index, int))


def concat_windows(parts: Sequence[Windows]) -> Windows:
    """Pool windows (re-padding to the largest number of entries)."""
    M = max(p.Fn.shape[1] for p in parts)
    K = parts[0].Fn.shape[2]
    Fn = np.concatenate([np.pad(p.Fn, [(0, 0), (0, M - p.Fn.shape[1]), (0, 0)]) for p in parts]) \
        if parts else np.zeros((0, M, K))
    pm = np.concatenate([np.pad(p.pm, [(0, 0), (0, M - p.pm.shape[1])]) for p in parts])
    return Windows(Fn, pm, np.concatenate([p.hidx for p in parts]))


def window_loglik(theta: np.ndarray, w: Windows) -> np.ndarray:
    """(S,) log P(human | theta) of every window."""
    if w.n == 0:
        return np.zeros(0)
    r = np.where(w.pm, w.Fn @ theta, -np.inf)
    return r[np.arange(w.n), w.hidx] - logsumexp(r, axis=1)


def derivatives(theta: np.ndarray, w: Windows, weight: np.ndarray
                 ) -> tuple[float, np.ndarray, np.ndarray]:
    """(sum_s weight_s log P_s, its gradient (K,), its Hessian (K, K))."""
    r = np.where(w.pm, w.Fn @ theta, -np.inf)
    lse = logsumexp(r, axis=1, keepdims=True)
    P = np.exp(r - lse)
    E = np.einsum("sm,smk->sk", P, w.Fn)
    fh = w.Fn[np.arange(w.n), w.hidx]
    ll = float(weight @ (r[np.arange(w.n), w.hidx] - lse[:, 0]))
    g = weight @ (fh - E)
    K = w.Fn.shape[2]
    flat = w.Fn.reshape(-1, K)
    second = (flat * (weight[:, None] * P).reshape(-1, 1)).T @ flat
    cov = second - (E * weight[:, None]).T @ E
    return ll, g, -cov


def backtracking(objective, move, J: float, floor: float = 1e-10):
    """The Newton step halved (``move(a)``, a = 1, 1/2, ...) until the concave objective does
    not drop below ``J``: (candidate, its objective), or None once ``a`` reaches ``floor``."""
    a = 1.0
    while a > floor:
        cand = move(a)
        Jc = objective(cand)
        if Jc >= J - 1e-12:
            return cand, Jc
        a *= 0.5
    return None


def weighted_fit(w: Windows, weight: np.ndarray, theta0: np.ndarray, free: np.ndarray,
                 l2: float, max_iter: int = 100, tol: float = 1e-9,
                 center: np.ndarray | None = None) -> np.ndarray:
    """argmax_theta sum_s weight_s log P_s(theta) - l2 |theta_free - center_free|^2 over the
    free coordinates (center 0 by default; Newton with backtracking: the objective is concave,
    K is small)."""
    theta = np.asarray(theta0, float).copy()
    weight = np.asarray(weight, float)
    c = np.zeros_like(theta) if center is None else np.asarray(center, float)
    if w.n == 0 or not free.any() or weight.sum() <= 0:
        return theta

    def objective(t: np.ndarray) -> float:
        return float(weight @ window_loglik(t, w)) - l2 * float(np.sum((t - c)[free] ** 2))

    J = objective(theta)
    for _ in range(max_iter):
        _, g, H = derivatives(theta, w, weight)
        g = g[free] - 2 * l2 * (theta - c)[free]
        H = H[np.ix_(free, free)] - 2 * l2 * np.eye(int(free.sum()))
        if np.max(np.abs(g)) < tol:
            break
        try:
            step = -np.linalg.solve(H - 1e-12 * np.eye(H.shape[0]), g)
        except np.linalg.LinAlgError:
            step = g
        def move(a: float, theta=theta, step=step) -> np.ndarray:
            cand = theta.copy()
            cand[free] += a * step
            return cand

        accepted = backtracking(objective, move, J)
        if accepted is None:
            break
        J_old = J
        theta, J = accepted
        if abs(J - J_old) < tol * max(1.0, abs(J)):
            break
    return theta


def forgetting_weights(n: int, lam: float) -> np.ndarray:
    """(n,) lambda^(n - 1 - i): the last (most recent) window weighs 1."""
    return np.asarray(float(lam), float) ** np.arange(n - 1, -1, -1, dtype=float)


@dataclass(frozen=True)
class DriverTypes:
    """T reward types on common feature scales (theta (T, K), log shares (T,))."""

    theta: np.ndarray
    log_pi: np.ndarray
    feature_names: tuple[str, ...]
    feature_scales: np.ndarray
    log_likelihood: float = float("nan")      # of the training windows at the fit

    @property
    def n_types(self) -> int:
        return int(self.theta.shape[0])

    def evidence(self, w: Windows, weight: np.ndarray | None = None) -> np.ndarray:
        """(T,) sum_s weight_s log P(h_s | theta_t) of one driver's windows."""
        weight = np.ones(w.n) if weight is None else np.asarray(weight, float)
        return np.array([float(weight @ window_loglik(t, w)) for t in self.theta])

    def responsibilities(self, w: Windows, weight: np.ndarray | None = None) -> np.ndarray:
        """(T,) posterior over types of a driver with windows ``w`` (weighted log-lik)."""
        a = self.log_pi + (self.evidence(w, weight) if w.n else 0.0)
        return np.exp(a - logsumexp(a))

    def posterior_weights(self, w: Windows, weight: np.ndarray | None = None) -> np.ndarray:
        """(K,) the posterior mean of the types' weights."""
        return self.responsibilities(w, weight) @ self.theta

    def predictive(self, history: Windows, weight: np.ndarray | None, nxt: Windows
                   ) -> np.ndarray:
        """(S_next,) log P(h | history) of each next window under the posterior mixture."""
        r = self.responsibilities(history, weight)
        ll = np.stack([window_loglik(t, nxt) for t in self.theta])     # (T, S_next)
        with np.errstate(divide="ignore"):
            return logsumexp(ll + np.log(r)[:, None], axis=0)

    def reward(self, driver_id: str, theta: np.ndarray, summary: dict | None = None
               ) -> RewardWeights:
        return RewardWeights(str(driver_id), self.feature_names, np.asarray(theta, float),
                             np.asarray(self.feature_scales, float), dict(summary or {}))


def _em_once(drivers: Sequence[Windows], n_types: int, theta0: np.ndarray, free: np.ndarray,
             l2: float, resp0: np.ndarray, max_iter: int, tol: float
             ) -> tuple[np.ndarray, np.ndarray, float]:
    pooled = concat_windows(list(drivers))
    owner = np.repeat(np.arange(len(drivers)), [d.n for d in drivers])
    resp = resp0
    theta = np.repeat(theta0[None], n_types, axis=0)
    ll_old = -np.inf
    total = -np.inf
    for _ in range(max_iter):
        pi = np.maximum(resp.mean(0), 1e-12)
        theta = np.stack([weighted_fit(pooled, resp[owner, t], theta[t], free, l2)
                          for t in range(n_types)])
        L = np.stack([np.bincount(owner, window_loglik(th, pooled), len(drivers))
                      for th in theta], axis=1)                           # (D, T)
        a = L + np.log(pi)[None]
        norm = logsumexp(a, axis=1, keepdims=True)
        resp = np.exp(a - norm)
        total = float(norm.sum()) - l2 * float(np.sum(theta[:, free] ** 2))
        if total - ll_old < tol * max(1.0, abs(total)):
            break
        ll_old = total
    return theta, np.log(np.maximum(resp.mean(0), 1e-12)), total


def fit_types(drivers: Sequence[Windows], n_types: int, theta0: np.ndarray, free: np.ndarray,
              feature_names: Sequence[str], scales: np.ndarray, l2: float = 0.01,
              n_init: int = 6, seed: int = 0, max_iter: int = 60, tol: float = 1e-7
              ) -> DriverTypes:
    """EM for ``n_types`` reward types over drivers' windows (one window list per driver).

    theta0: the start of every type (fixed coordinates at their values); the restarts draw the
    drivers' initial responsibilities (seeded; hard random splits and soft Dirichlet shares in
    turn), the best penalized log-likelihood is kept."""
    drivers = [d for d in drivers if d.n > 0]
    if not drivers:
        raise ValueError("no windows to fit driver types on")
    D = len(drivers)
    rng = np.random.default_rng(seed)
    best = None
    for i in range(1 if n_types == 1 else n_init):
        if n_types == 1:
            resp0 = np.ones((D, 1))
        elif i % 2:                  # soft random shares
            resp0 = rng.dirichlet(np.full(n_types, 0.5), D)
        else:                        # a hard random split of the drivers
            resp0 = np.eye(n_types)[rng.integers(0, n_types, D)]
        th, lp, total = _em_once(drivers, n_types, np.asarray(theta0, float), free, l2, resp0,
                                 max_iter, tol)
        if best is None or total > best[2] + 1e-9:
            best = (th, lp, total)
    th, lp, total = best
    order = np.argsort(-lp, kind="stable")                  # largest share first
    return DriverTypes(th[order], lp[order], tuple(feature_names), np.asarray(scales, float),
                       total)


# ---- choices on training windows only ---------------------------------------------------------
TYPE_GRID = (1, 2, 3, 4)
FORGETTING_GRID = (1.0, 0.9, 0.7, 0.5, 0.3, 0.1)


@dataclass(frozen=True)
class Choice:
    """A grid choice and the criterion per grid value (mean held-out log P(human) per
    window: larger is better)."""

    value: float
    grid: tuple[float, ...]
    score: tuple[float, ...]
    n_windows: int
    # (D, grid) each driver's summed score per grid value (prequential choices), for paired
    # comparisons between settings; None where the choice does not keep it
    driver_scores: np.ndarray | None = None


def heldout_score(drivers: Sequence[Windows], n_types: int, theta0: np.ndarray,
                  free: np.ndarray, feature_names: Sequence[str], scales: np.ndarray,
                  l2: float = 0.01, n_folds: int = 3, seed: int = 0) -> tuple[float, int]:
    """(sum, count) of held-out log P(human) with ``n_types`` types: the windows of every
    driver are dealt into folds by position (i mod n_folds); the types are fitted without a
    fold and each held-out window is scored by the posterior mixture of its driver given the
    driver's other windows."""
    total, count = 0.0, 0
    for f in range(n_folds):
        fit = [d.take([i for i in range(d.n) if i % n_folds != f]) for d in drivers]
        model = fit_types(fit, n_types, theta0, free, feature_names, scales, l2, seed=seed)
        for d, h in zip(drivers, fit):
            held = [i for i in range(d.n) if i % n_folds == f]
            if held and h.n:
                total += float(model.predictive(h, None, d.take(held)).sum())
                count += len(held)
    return total, count


def choose_n_types(drivers: Sequence[Windows], theta0: np.ndarray, free: np.ndarray,
                   feature_names: Sequence[str], scales: np.ndarray, l2: float = 0.01,
                   grid: Sequence[int] = TYPE_GRID, n_folds: int = 3, seed: int = 0) -> Choice:
    """The number of types with the best held-out log-likelihood (``heldout_score``); a larger
    number must beat a smaller one by more than the standard error of a window's score would
    allow by chance (1 / sqrt(n) nats per window), ties go to fewer types."""
    drivers = [d for d in drivers if d.n >= 2]
    scores, n = [], 0
    for T in grid:
        s, n = heldout_score(drivers, int(T), theta0, free, feature_names, scales, l2, n_folds,
                             seed)
        scores.append(s / max(n, 1))
    best = 0
    for i in range(1, len(grid)):
        if scores[i] > scores[best] + 1.0 / np.sqrt(max(n, 1)):
            best = i
    return Choice(float(grid[best]), tuple(float(g) for g in grid), tuple(scores), n)


def prequential(model: DriverTypes, w: Windows, lam: float) -> np.ndarray:
    """(n - 1,) log P(h_k | windows 1..k-1, forgetting lambda) for k = 2..n: each window
    predicted from the driver's earlier windows only."""
    return np.array([float(model.predictive(w.take(range(k)), forgetting_weights(k, lam),
                                            w.take([k]))[0]) for k in range(1, w.n)])


def choose_forgetting(models: Sequence[DriverTypes], drivers: Sequence[Windows],
                      grid: Sequence[float] = FORGETTING_GRID) -> Choice:
    """The forgetting factor with the best prequential log-likelihood over the drivers'
    windows in time order; ``models[i]`` is the population driver i is predicted with (fitted
    without that driver). Ties (within the 1 / sqrt(n) rule) go to less forgetting."""
    per = np.array([[float(prequential(m, d, lam).sum()) for lam in grid]
                    for m, d in zip(models, drivers)]).reshape(len(drivers), len(grid))
    n = int(sum(max(d.n - 1, 0) for d in drivers))
    scores = per.sum(0) / max(n, 1)
    order = np.argsort(-np.asarray(grid, float), kind="stable")      # least forgetting first
    best = int(order[0])
    for i in order[1:]:
        if scores[i] > scores[best] + 1.0 / np.sqrt(max(n, 1)):
            best = int(i)
    return Choice(float(grid[best]), tuple(float(g) for g in grid), tuple(map(float, scores)),
                  n, per)


def beats(per_driver: np.ndarray, reference: np.ndarray, n_windows: int) -> tuple[float, float]:
    """(gain, its standard error) in log P per window of a setting over a reference from the
    drivers' summed scores (D,): drivers are independent, a driver's windows are not, so the
    error is that of the sum of the paired per-driver differences."""
    d = np.asarray(per_driver, float) - np.asarray(reference, float)
    n = max(int(n_windows), 1)
    se = float(np.sqrt(d.size) * d.std(ddof=1) / n) if d.size > 1 else float("inf")
    return float(d.sum() / n), se
