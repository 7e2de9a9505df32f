"""The exact (L-BFGS) max-ent fit and the shrinkage prior: gradient, convergence, recovery of a
known reward on 400 real-context I-80 scenes, and the prior's limits."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import check_grad

from drivirl_nodes.core.environment import EnvironmentConfig, rollout
from drivirl_nodes.core.features import compute_features
from drivirl_nodes.core.irl import (
    FeatureBuffer,
    IRLConfig,
    Optimizer,
    Prior,
    _problem,
    fisher_information,
    fit_maxent,
)
from drivirl_nodes.core.reward import RewardWeights, feature_scales_from, normalize, probabilities
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from drivirl_nodes.core.scenes import extract_scenes
from drivirl_nodes.core.tracks import load_tracks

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


def test_sign_constraints_keep_a_cost_from_being_rewarded(small_buffer) -> None:
    """The true reward pays for speed (+2.5): constrained to <= 0 the speed weight sits at
    the bound 0 (the fit's KKT point: at the bound only an outward gradient is left), the
    constrained fit is no better than the free one, unconstrained features stay free, and
    the other optimizer refuses the constraint."""
    i = NAMES.index("speed")
    w_free, _ = fit_maxent(small_buffer, EXACT)
    assert w_free.weights[i] > 0.5
    cfg = IRLConfig(optimizer=Optimizer.LBFGS, nonpositive=("speed", "abs_ax"))
    w, hist = fit_maxent(small_buffer, cfg)
    assert w.weights[i] == 0.0 and w.weights[NAMES.index("abs_ax")] <= 0.0
    assert w.summary["converged"] and w.summary["nonpositive"] == ["abs_ax", "speed"]
    assert hist["final"]["objective"] <= w_free.summary["objective"] + 1e-9
    assert w.weights[COL] == -10.0
    _, g = _problem(small_buffer, cfg, w.feature_scales, None).objective(w.weights)
    assert g[i] > 0                               # it would rise: held by the bound only
    assert "nonpositive" not in w_free.summary    # the unconstrained (paper) summary as it was
    with pytest.raises(ValueError):
        IRLConfig(nonpositive=("speed",))        # Adam: no sign constraints


# ---- known reward on 400 real-context scenes ------------------------------------------------
@pytest.fixture(scope="module")
def i80_400(i80_path):
    """Candidate features of 400 real I-80 scenes (25 drivers x 16 starts, clean sampling)."""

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


# Weights of our choosing, and why 400 scenes identify some and not others. On these 400 real
# I-80 contexts the Fisher information of the summed log-likelihood (core.irl.fisher_information)
# has one weak direction, almost pure abs_jerk_x (eigenvector 0.98 on it, eigenvalue 0.09 against
# 0.5-11 for the others at THETA_400/2): the candidates of a scene share their initial state, so
# their summed |jerk_x| varies little within a scene (sd 0.04 of its scale, against 0.09-0.18 for
# speed and the accelerations) and is 0.64 correlated with |a_x|; its standard error at 400 scenes
# is ~3. The expected cosine of the maximum-likelihood weights is then about
# 1 - (tr(I^-1) - t'I^-1 t / |t|^2) / (2 |t|^2) ("predicted" below): 0.94 for the earlier
# THETA_400/2 = (6, -2, -6, -1, -6, -4, -10, -1), where 12 draws gave min 0.78 (MLE) / 0.94
# (ridge 0.1), hence the earlier flaky test. Weights whose likelihood carries more information
# (decisive drivers, |t|^2 large against tr(I^-1)) are recovered robustly: the two below have
# predicted 0.974, and over 12 Boltzmann draws each the ridge-0.1 fit gave min cosine 0.968 / 0.973
# (MLE: 0.88 / 0.93, its heavy tail along the jerk direction is what the ridge removes). The
# test checks the precondition first, so weights too weakly identified for 400 scenes fail with
# that reason rather than as a recovery failure.
THETA_400 = np.array([12.0, -4.0, -12.0, -2.0, -12.0, -8.0, -10.0, -2.0])
THETA_400_B = np.array([14.0, -3.0, -10.0, -4.0, -8.0, -10.0, -10.0, -6.0])
RIDGE = 0.1                    # a N(0, 2.2^2) prior per normalized weight (sum scale)


def predicted_cosine(feats, theta, scales) -> float:
    """Expected cosine of the maximum-likelihood weights from the Fisher information at theta."""
    buf = FeatureBuffer.stack(feats, [0] * len(feats), [np.zeros(f.shape[0]) for f in feats], NAMES)
    info = fisher_information(buf, RewardWeights("true", NAMES, theta, scales))[np.ix_(FREE, FREE)]
    inv, t = np.linalg.inv(info), theta[FREE]
    return float(1 - (np.trace(inv) - t @ inv @ t / (t @ t)) / (2 * t @ t))


@pytest.mark.parametrize("theta", [THETA_400, THETA_400_B], ids=["A", "B"])
def test_known_reward_recovery_400_real_scenes_exact(i80_400, theta) -> None:
    """cosine >= 0.95 for several Boltzmann draws of each set of weights (exact fit, ridge)."""
    feats = i80_400
    assert len(feats) == 400 and all(np.all(np.isfinite(f)) for f in feats)
    scales = feature_scales_from(feats, feature_names=NAMES)
    pred = predicted_cosine(feats, theta, scales)
    assert pred >= 0.96, f"weights not identifiable from 400 scenes: predicted cosine {pred:.3f}"
    for seed in range(3):
        buf = _boltzmann_buffer(feats, theta, scales, seed)
        w, _ = fit_maxent(buf, IRLConfig(optimizer=Optimizer.LBFGS, l2=RIDGE, tol=1e-10),
                          scales=scales)
        assert w.summary["converged"], w.summary["message"]
        cos = cosine(w.weights[FREE], theta[FREE])
        assert cos >= 0.95, (seed, cos, w.weights)


def test_fitted_likelihood_never_below_the_true_weights(i80_400) -> None:
    """The maximum-likelihood weights (no ridge) are at least as likely as the true ones, for
    every draw of several weights; 200 Adam epochs are not (can fail if the optimizer stops
    early)."""
    scales = feature_scales_from(i80_400, feature_names=NAMES)
    weak = np.where(FREE, THETA_400 / 2, THETA_400)      # weakly identified, collision -10
    for theta in (THETA_400, THETA_400_B, weak):
        for seed in range(2):
            buf = _boltzmann_buffer(i80_400, theta, scales, 10 + seed)
            w, _ = fit_maxent(buf, IRLConfig(optimizer=Optimizer.LBFGS, l2=0.0, tol=1e-10),
                              scales=scales)
            ll_fit, ll_true = _log_lik(buf, w.weights, scales), _log_lik(buf, theta, scales)
            assert ll_fit >= ll_true - 1e-9, (seed, ll_fit, ll_true)
            w_adam, _ = fit_maxent(buf, IRLConfig(l2=0.0), scales=scales)
            assert _log_lik(buf, w_adam.weights, scales) <= ll_fit + 1e-9


def test_weakly_identified_direction_is_jerk(i80_400) -> None:
    """The explanation above, checked: the weakest Fisher direction is abs_jerk_x."""
    scales = feature_scales_from(i80_400, feature_names=NAMES)
    buf = FeatureBuffer.stack(i80_400, [0] * 400, [np.zeros(f.shape[0]) for f in i80_400], NAMES)
    info = fisher_information(buf, RewardWeights("t", NAMES, np.where(FREE, THETA_400 / 2,
                                                                      THETA_400), scales))
    vals, vecs = np.linalg.eigh(info[np.ix_(FREE, FREE)])
    free_names = [n for n, f in zip(NAMES, FREE) if f]
    assert free_names[int(np.argmax(np.abs(vecs[:, 0])))] == "abs_jerk_x"
    assert vals[0] < 0.25 * vals[1], vals


def test_synthetic_recovery_exact(small_buffer) -> None:
    F, _, Fh, fde = synthetic_scenes(300, 30, seed=1)
    w, _ = fit_maxent(buffer_with_human(F, Fh, fde), EXACT)
    theta_raw = w.weights / w.feature_scales * RAW_SCALE
    assert cosine(theta_raw[FREE], THETA_TRUE[FREE]) >= 0.95
