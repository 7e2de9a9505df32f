"""A low-rank personal part around the general weights: theta_d = mean + U z_d, z_d ~ N(0, I_r).

The columns of U are the directions in which drivers really differ, each scaled by the
population's spread along it: the leading eigenvectors of the between-driver scatter of the
drivers' own fits (each a MAP fit of its windows under an isotropic prior around the mean, so a
driver with two windows does not spread the scatter with noise), times sqrt(c x eigenvalue);
the scale c (c = 0 is the general model) and the rank are chosen on training windows. A
driver's personal parameters are its r coordinates z_d: the MAP given its windows (window
log-likelihoods weighted by forgetting, as ``core.population``), an r-dimensional concave
problem solved by Newton.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .population import Windows, backtracking, derivatives, weighted_fit, window_loglik
from .reward import RewardWeights


@dataclass(frozen=True)
class Spread:
    """Eigenvalues (descending) and eigenvectors (K, K) of the drivers' scatter around mean."""

    mean: np.ndarray
    values: np.ndarray
    vectors: np.ndarray
    n_drivers: int


def spread(drivers: Sequence[Windows], mean: np.ndarray, free: np.ndarray, l2: float,
           strength: float = 1.0) -> Spread:
    """The between-driver scatter of the drivers' own fits (isotropic prior ``strength``
    around ``mean``, on the free coordinates)."""
    mean = np.asarray(mean, float)
    d = [weighted_fit(w, np.ones(w.n), mean, free, l2 + strength, center=mean) - mean
         for w in drivers if w.n]
    D = np.array(d, float).reshape(len(d), mean.size)
    S = D.T @ D / max(len(d), 1)
    vals, vecs = np.linalg.eigh(S)
    order = np.argsort(-vals)
    return Spread(mean, np.maximum(vals[order], 0.0), vecs[:, order], len(d))


@dataclass(frozen=True)
class LowRankPrior:
    """theta = mean + U z, z ~ N(0, I) (U: (K, r), zero on fixed coordinates)."""

    mean: np.ndarray
    U: np.ndarray
    feature_names: tuple[str, ...]
    feature_scales: np.ndarray

    @property
    def rank(self) -> int:
        return int(self.U.shape[1])

    def z_map(self, w: Windows, weight: np.ndarray | None = None, max_iter: int = 50,
              tol: float = 1e-10) -> np.ndarray:
        """argmax_z sum_s weight_s log P_s(mean + U z) - |z|^2 / 2."""
        r = self.rank
        z = np.zeros(r)
        if r == 0 or w.n == 0:
            return z
        weight = np.ones(w.n) if weight is None else np.asarray(weight, float)

        def objective(v: np.ndarray) -> float:
            return float(weight @ window_loglik(self.mean + self.U @ v, w)) - 0.5 * float(v @ v)

        J = objective(z)
        for _ in range(max_iter):
            _, g, H = derivatives(self.mean + self.U @ z, w, weight)
            gz = self.U.T @ g - z
            if np.max(np.abs(gz)) < tol:
                break
            Hz = self.U.T @ H @ self.U - np.eye(r)
            step = -np.linalg.solve(Hz, gz)
            accepted = backtracking(objective, lambda a, z=z, step=step: z + a * step, J)
            if accepted is None:
                break
            J_old = J
            z, J = accepted
            if abs(J - J_old) < tol * max(1.0, abs(J)):
                break
        return z

    def posterior_weights(self, w: Windows, weight: np.ndarray | None = None) -> np.ndarray:
        return self.mean + self.U @ self.z_map(w, weight)

    def predictive(self, history: Windows, weight: np.ndarray | None, nxt: Windows
                   ) -> np.ndarray:
        """(S_next,) log P(h) of the next windows at the history's MAP weights."""
        return window_loglik(self.posterior_weights(history, weight), nxt)

    def reward(self, driver_id: str, theta: np.ndarray, summary: dict | None = None
               ) -> RewardWeights:
        return RewardWeights(str(driver_id), self.feature_names, np.asarray(theta, float),
                             np.asarray(self.feature_scales, float), dict(summary or {}))


def low_rank_prior(sp: Spread, rank: int, scale: float, free: np.ndarray,
                   feature_names: Sequence[str], scales: np.ndarray) -> LowRankPrior:
    """The prior with the ``rank`` leading directions of ``sp``, sd sqrt(scale x eigenvalue)."""
    r = int(rank) if scale > 0 else 0
    U = sp.vectors[:, :r] * np.sqrt(scale * sp.values[:r])[None, :]
    U = np.where(free[:, None], U, 0.0)
    return LowRankPrior(np.asarray(sp.mean, float), U, tuple(feature_names),
                        np.asarray(scales, float))


def axis_prior(mean: np.ndarray, axes: Sequence[str], sd: float, free: np.ndarray,
               feature_names: Sequence[str], scales: np.ndarray) -> LowRankPrior:
    """The personal part along named features only: theta = mean + sd sum_j z_j e_(axes_j),
    sd per normalized weight (sd 0: the general model). Drivers differ in how they keep their
    headway and not in the rest, so only that direction (``headway_shortfall``) is personal."""
    names = tuple(feature_names)
    missing = [a for a in axes if a not in names]
    if missing:
        raise KeyError(f"personal axes {missing} are not among the features {list(names)}")
    cols = [names.index(a) for a in axes] if sd > 0 else []
    U = np.zeros((len(names), len(cols)))
    for j, c in enumerate(cols):
        U[c, j] = float(sd) if free[c] else 0.0
    return LowRankPrior(np.asarray(mean, float), U, names, np.asarray(scales, float))
