"""The exact (L-BFGS) max-ent fit and the shrinkage prior: gradient, convergence, recovery of a
known reward on 400 real-context I-80 scenes, and the prior's limits."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import check_grad

from drivirl_nodes.core.irl import FeatureBuffer, IRLConfig, Optimizer, Prior, _problem, fit_maxent
from drivirl_nodes.core.reward import feature_scales_from, normalize, probabilities

from .test_reward_irl import (
    COL,
    FREE,
    NAMES,
    RAW_SCALE,
    THETA_TRUE,
    buffer_with_human,
    cosine,
    synthetic_scenes,
)

EXACT = IRLConfig(optimizer=Optimizer.LBFGS)


@pytest.fixture(scope="module")
def small_buffer() -> FeatureBuffer:
    F, _, Fh, fde = synthetic_scenes(60, 30, seed=3)
    return buffer_with_human(F, Fh, fde)


def _log_lik(buf: FeatureBuffer, theta: np.ndarray, scales: np.ndarray) -> float:
    """Summed log P(human), written out independently of core.irl."""
    r = np.where(buf.mask, normalize(buf.features, scales) @ theta, -np.inf)
    p = probabilities(r, mask=buf.mask)
    return float(np.sum(np.log(p[np.arange(buf.n_scenes), buf.human_index])))


@pytest.mark.parametrize("with_prior", [False, True])
def test_analytic_gradient_matches_finite_differences(small_buffer, with_prior) -> None:
    scales = feature_scales_from(small_buffer.features[small_buffer.mask], feature_names=NAMES)
    prior = Prior(np.linspace(-2, 2, len(NAMES)), 3.0) if with_prior else None
    prob = _problem(small_buffer, EXACT, scales, prior)
    x0 = np.random.default_rng(1).normal(0, 1, len(NAMES))
    x0[COL] = -10.0
    err = check_grad(lambda t: prob.objective(t)[0], lambda t: prob.objective(t)[1], x0)
    # collision is masked out of the gradient: compare the free coordinates only
    fd = check_grad(lambda t: prob.objective(np.insert(t, COL, -10.0))[0],
                    lambda t: np.delete(prob.objective(np.insert(t, COL, -10.0))[1], COL),
                    np.delete(x0, COL))
    assert fd < 1e-4 * max(1.0, np.linalg.norm(prob.objective(x0)[1])), fd
    assert np.isfinite(err)


def test_exact_fit_converges_beyond_adam(small_buffer) -> None:
    w_adam, _ = fit_maxent(small_buffer, IRLConfig())
    w, hist = fit_maxent(small_buffer, EXACT)
    assert w.summary["converged"] and w.summary["optimizer"] == "lbfgs"
    assert w.summary["gradient_norm"] < 1e-5
    assert w.weights[COL] == -10.0 and np.all(hist["theta"][:, COL] == -10.0)
    # the maximum of the objective: no worse than 200 Adam epochs, strictly so when Adam stalls
    assert hist["final"]["objective"] >= w_adam.summary["objective"] - 1e-9
    assert np.all(np.diff(hist["objective"]) >= -1e-9)         # monotone ascent


def test_prior_limits_no_prior_and_infinite_strength(small_buffer) -> None:
    w_plain, _ = fit_maxent(small_buffer, EXACT)
    scales = w_plain.feature_scales
    target = np.array([1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -10.0, -1.0])
    w0, _ = fit_maxent(small_buffer, EXACT, scales=scales, prior=Prior(target, 0.0))
    np.testing.assert_allclose(w0.weights, w_plain.weights, atol=1e-4)
    w_inf, _ = fit_maxent(small_buffer, EXACT, scales=scales, prior=Prior(target, 1e6))
    np.testing.assert_allclose(w_inf.weights, target, atol=1e-3)
    w_mid, _ = fit_maxent(small_buffer, EXACT, scales=scales, prior=Prior(target, 5.0))
    d_mid = np.linalg.norm(w_mid.weights - target)
    assert 1e-3 < d_mid < np.linalg.norm(w_plain.weights - target)


def test_config_is_frozen_and_validated_once() -> None:
    cfg = IRLConfig(fixed={"collision": -3.0}, optimizer="lbfgs", gradient="mean")
    assert cfg.optimizer is Optimizer.LBFGS and cfg.fixed == (("collision", -3.0),)
    with pytest.raises(AttributeError):
        cfg.l2 = 1.0                                           # frozen
    with pytest.raises(ValueError):
        IRLConfig(optimizer="sgd")
    with pytest.raises(ValueError):
        IRLConfig(tol=0.0)


# ---- known reward on 400 real-context scenes ------------------------------------------------
@pytest.fixture(scope="module")
def i80_400(i80_path):
    """Candidate features of 400 real I-80 scenes (25 drivers x 16 starts, clean sampling)."""
    from drivirl_nodes.core.environment import EnvironmentConfig, rollout
    from drivirl_nodes.core.features import compute_features
    from drivirl_nodes.core.road import load_road
    from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
    from drivirl_nodes.core.scenes import extract_scenes
    from drivirl_nodes.core.tracks import load_tracks

    tracks = load_tracks(i80_path)
    road = load_road(tracks.location)
    counts = sorted(((len(tracks.rows_of(v)), int(v)) for v in tracks.vehicle_ids()),
                    reverse=True)
    scenes = [s for _, v in counts[:25]
              for s in extract_scenes(tracks, v, mode="paper", n_paper=16)]
    env = EnvironmentConfig()
    feats = []
    for s in scenes[:400]:                 # the buffer is built once per scene set
        ro = rollout(s, sample_candidates(s, road, SamplingConfig.clean()), road, env)
        feats.append(compute_features(ro, s, road, env))
    return feats


def _boltzmann_buffer(feats, theta, scales, seed=0) -> FeatureBuffer:
    rng = np.random.default_rng(seed)
    human = [int(rng.choice(f.shape[0], p=probabilities(normalize(f, scales) @ theta)))
             for f in feats]              # the synthetic driver picks by the Boltzmann policy
    return FeatureBuffer.stack(feats, human, [np.zeros(f.shape[0]) for f in feats], NAMES)


# weights of our choosing; abs_jerk_x (within-scene std 0.05 of its scale, correlation 0.68 with
# abs_ax) is the least identified: its standard error at 400 scenes is ~3, which is why the
# direction test uses the fit's ridge (l2 = 0.1): over 12 Boltzmann draws cosine mean 0.97,
# min 0.94 (the unregularized MLE: mean 0.95, min 0.83)
THETA_400 = np.array([6.0, -2.0, -6.0, -1.0, -6.0, -4.0, -10.0, -1.0])


def test_known_reward_recovery_400_real_scenes_exact(i80_400) -> None:
    feats = i80_400
    assert len(feats) == 400 and all(np.all(np.isfinite(f)) for f in feats)
    scales = feature_scales_from(feats, feature_names=NAMES)
    buf = _boltzmann_buffer(feats, THETA_400, scales)
    w, _ = fit_maxent(buf, IRLConfig(optimizer=Optimizer.LBFGS, l2=0.1), scales=scales)
    assert w.summary["converged"], w.summary["message"]
    cos = cosine(w.weights[FREE], THETA_400[FREE])
    assert cos >= 0.95, (cos, w.weights)


def test_fitted_likelihood_never_below_the_true_weights(i80_400) -> None:
    """The maximum-likelihood weights (no ridge) are at least as likely as the true ones, for
    every draw; 200 Adam epochs are not (can fail if the optimizer stops early)."""
    scales = feature_scales_from(i80_400, feature_names=NAMES)
    for seed in range(3):
        buf = _boltzmann_buffer(i80_400, THETA_400, scales, seed)
        w, _ = fit_maxent(buf, IRLConfig(optimizer=Optimizer.LBFGS, l2=0.0), scales=scales)
        ll_fit, ll_true = _log_lik(buf, w.weights, scales), _log_lik(buf, THETA_400, scales)
        assert ll_fit >= ll_true - 1e-9, (seed, ll_fit, ll_true)
        w_adam, _ = fit_maxent(buf, IRLConfig(l2=0.0), scales=scales)
        assert _log_lik(buf, w_adam.weights, scales) <= ll_fit + 1e-9


def test_synthetic_recovery_exact(small_buffer) -> None:
    F, _, Fh, fde = synthetic_scenes(300, 30, seed=1)
    w, _ = fit_maxent(buffer_with_human(F, Fh, fde), EXACT)
    theta_raw = w.weights / w.feature_scales * RAW_SCALE
    assert cosine(theta_raw[FREE], THETA_TRUE[FREE]) >= 0.95
