"""Driver types and the forgetting posterior, by hand: demonstrations drawn from known reward
vectors of a known population (the softmax over each window's entries) are recovered."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core.irl import FeatureBuffer, IRLConfig, Optimizer, fit_maxent
from drivirl_nodes.core.low_rank import low_rank_prior, spread
from drivirl_nodes.core.population import (
    choose_forgetting,
    choose_n_types,
    fit_types,
    forgetting_weights,
    windows_of,
)

NAMES = ("f0", "f1", "f2", "f3", "f4")
TYPE_A = np.array([2.0, -1.5, 0.5, 0.0, 1.0])
TYPE_B = np.array([-1.0, 1.5, 0.0, 1.5, -1.0])
M = 25
FREE = np.ones(len(NAMES), bool)
SCALES = np.ones(len(NAMES))


def windows(theta: np.ndarray, n: int, rng: np.random.Generator) -> FeatureBuffer:
    """n windows of M entries with N(0, 1) features; the human is one entry drawn from the
    softmax of theta (the model the fit assumes)."""
    F = rng.normal(size=(n, M, len(NAMES)))
    r = F @ theta
    p = np.exp(r - r.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    h = np.array([rng.choice(M, p=pi) for pi in p])
    return FeatureBuffer(F, np.ones((n, M), bool), h, np.zeros((n, M)), NAMES)


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def population(rng: np.random.Generator, n_drivers: int = 40, n_windows: int = 8,
               two_types: bool = True):
    thetas = [TYPE_A if (i % 2 == 0 or not two_types) else TYPE_B for i in range(n_drivers)]
    return [windows_of(windows(t, n_windows, rng), NAMES, SCALES) for t in thetas]


def test_two_types_recovered_and_a_driver_posterior_from_five_windows():
    rng = np.random.default_rng(1)
    drivers = population(rng)
    model = fit_types(drivers, 2, np.zeros(5), FREE, NAMES, SCALES, seed=0)
    ca = max(cosine(model.theta[t], TYPE_A) for t in range(2))
    cb = max(cosine(model.theta[t], TYPE_B) for t in range(2))
    print(f"cosines: type A {ca:.3f}, type B {cb:.3f}; shares {np.exp(model.log_pi)}")
    assert ca >= 0.95 and cb >= 0.95
    assert np.allclose(np.exp(model.log_pi), 0.5, atol=0.1)
    a = int(np.argmax([cosine(t, TYPE_A) for t in model.theta]))
    # a new driver of type A: after <= 5 windows its posterior sits on type A
    for seed in range(5):
        w = windows_of(windows(TYPE_A, 5, np.random.default_rng(100 + seed)), NAMES, SCALES)
        r = model.responsibilities(w)
        post = model.posterior_weights(w)
        print(f"driver {seed}: responsibility of A {r[a]:.3f}, cosine {cosine(post, TYPE_A):.3f}")
        assert r[a] >= 0.95 and cosine(post, TYPE_A) >= 0.95


def test_the_number_of_types_is_chosen_by_held_out_likelihood():
    two = choose_n_types(population(np.random.default_rng(2), 24), np.zeros(5), FREE, NAMES, SCALES,
                         grid=(1, 2, 3))
    one = choose_n_types(population(np.random.default_rng(3), 24, two_types=False), np.zeros(5),
                         FREE, NAMES, SCALES, grid=(1, 2, 3))
    print(f"two-type population: {two}\none-type population: {one}")
    assert two.value == 2 and one.value == 1


def test_forgetting_posterior_follows_a_switch_within_a_few_windows():
    """A driver of type A for 8 windows, then of type B: with forgetting the posterior is on B
    within 3 windows of the switch; without (lambda = 1) the 8 old windows hold it on A."""
    rng = np.random.default_rng(4)
    model = fit_types(population(rng), 2, np.zeros(5), FREE, NAMES, SCALES, seed=0)
    b = int(np.argmax([cosine(t, TYPE_B) for t in model.theta]))
    buf = FeatureBuffer.concatenate([windows(TYPE_A, 8, rng), windows(TYPE_B, 8, rng)])
    w = windows_of(buf, NAMES, SCALES)
    follow = {}
    for lam in (1.0, 0.5):
        follow[lam] = next((k for k in range(1, 9)
                            if model.responsibilities(w.take(range(8 + k)),
                                                      forgetting_weights(8 + k, lam))[b] > 0.9),
                           None)
    print(f"windows after the switch until P(type B) > 0.9: {follow}")
    assert follow[0.5] is not None and follow[0.5] <= 3
    assert follow[1.0] is None or follow[1.0] > follow[0.5]
    # the prequential CV picks forgetting for switching drivers and none for steady ones
    switching = [windows_of(FeatureBuffer.concatenate([windows(TYPE_A, 6, rng),
                                                       windows(TYPE_B, 6, rng)]), NAMES, SCALES)
                 if i % 2 else
                 windows_of(FeatureBuffer.concatenate([windows(TYPE_B, 6, rng),
                                                       windows(TYPE_A, 6, rng)]), NAMES, SCALES)
                 for i in range(12)]
    steady = population(rng, 12, 12)
    cs = choose_forgetting([model] * 12, switching)
    cn = choose_forgetting([model] * 12, steady)
    print(f"switching: {cs}\nsteady: {cn}")
    assert cs.value < 1.0 and cn.value == 1.0


def test_one_type_is_the_pooled_fit():
    """T = 1 maximizes the pooled likelihood: its weights are the pooled fit's, and every
    driver's posterior is that vector."""
    rng = np.random.default_rng(5)
    bufs = [windows(TYPE_A, 6, rng) for _ in range(6)]
    model = fit_types([windows_of(b, NAMES, SCALES) for b in bufs], 1, np.zeros(5), FREE, NAMES,
                      SCALES, l2=0.01)
    ref, _ = fit_maxent(FeatureBuffer.concatenate(bufs), IRLConfig(optimizer=Optimizer.LBFGS,
                                                                   fixed=()), scales=SCALES)
    np.testing.assert_allclose(model.theta[0], ref.weights, atol=1e-5)
    assert model.posterior_weights(windows_of(bufs[0], NAMES, SCALES)) == pytest.approx(
        model.theta[0])


def test_low_rank_spread_recovered_and_a_driver_found_on_its_side_from_five_windows():
    """Drivers spread along one direction u around a mean (z_d ~ N(0, 1.5^2)): the leading
    direction of the drivers' own fits is u; a driver at z = +2 is found on that side of the
    mean from 5 windows, and the prior with scale 0 is the mean itself."""
    rng = np.random.default_rng(6)
    mean = np.array([1.0, -1.0, 0.5, 0.0, 0.5])
    u = np.array([1.0, 1.0, 0.0, -1.0, 0.0]) / np.sqrt(3.0)
    drivers = [windows_of(windows(mean + 1.5 * rng.normal() * u, 8, rng), NAMES, SCALES)
               for _ in range(60)]
    sp = spread(drivers, mean, FREE, 0.01)
    c = abs(cosine(sp.vectors[:, 0], u))
    print(f"leading direction: cosine {c:.3f}, eigenvalues {np.round(sp.values, 3)}")
    assert c >= 0.95 and sp.values[0] > 3 * sp.values[1]
    prior = low_rank_prior(sp, 1, 1.0, FREE, NAMES, SCALES)
    sign = np.sign(sp.vectors[:, 0] @ u)
    for seed in range(5):
        w = windows_of(windows(mean + 2.0 * u, 5, np.random.default_rng(200 + seed)), NAMES,
                       SCALES)
        z = float(prior.z_map(w)[0]) * sign
        d = prior.posterior_weights(w) - mean
        print(f"driver {seed}: z {z:+.2f}, cosine to u {cosine(d, u):.3f}")
        assert z > 0.5 and cosine(d, u) >= 0.95
    flat = low_rank_prior(sp, 1, 0.0, FREE, NAMES, SCALES)
    assert np.array_equal(flat.posterior_weights(drivers[0]), mean)
