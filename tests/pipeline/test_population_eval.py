"""The online evaluation is causal and the offline posterior weighs windows near the test block
most; on synthetic windows of two known types."""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core.irl import FeatureBuffer
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline.population_eval import (
    online_driver,
    online_points,
    population_of,
    recency_to,
)
from tests.core.test_population import NAMES, TYPE_A, TYPE_B, windows


def _with_ids(buf: FeatureBuffer, ego: int, frames) -> FeatureBuffer:
    return FeatureBuffer(buf.features, buf.mask, buf.human_index, buf.fde, buf.feature_names,
                         tuple(f"i-80:{ego}:{f}" for f in frames))


def _pop():
    general = RewardWeights("general", NAMES, np.zeros(5), np.ones(5))
    return population_of(general, {}, 0.01)


def test_recency_is_the_rank_of_the_distance_to_the_test_block():
    rng = np.random.default_rng(0)
    tr = _with_ids(windows(TYPE_A, 4, rng), 1, [0, 51, 255, 306])
    te = _with_ids(windows(TYPE_A, 2, rng), 1, [153, 204])
    assert recency_to(tr, te).tolist() == [3.0, 1.0, 0.0, 2.0]


def test_online_weights_use_only_earlier_windows_and_follow_the_driver():
    rng = np.random.default_rng(1)
    pop = _pop()
    drivers = [windows(TYPE_A if i % 2 else TYPE_B, 6, rng) for i in range(30)]
    model, general = pop.fit(drivers, 2), pop.fit(drivers, 1)
    full = FeatureBuffer.concatenate([windows(TYPE_A, 8, rng)])
    rng2 = np.random.default_rng(2)
    fde = rng2.uniform(0, 5, full.fde.shape)
    full = FeatureBuffer(full.features, full.mask, full.human_index, fde, NAMES)
    valid = np.ones(8, bool)
    valid[2] = False                                       # a dropped demonstration
    tr = online_driver("i-80:1", full, valid, model, general, pop, 0.7, 3, P.evaluate)
    assert len(tr.weights) == 8 and np.allclose(tr.weights[0], np.exp(model.log_pi) @ model.theta)
    # changing window 5 onwards changes nothing before window 6; the dropped window is unused
    alt = full.features.copy()
    alt[5:] = rng2.normal(size=alt[5:].shape)
    alt[2] = rng2.normal(size=alt[2].shape)
    other = FeatureBuffer(alt, full.mask, full.human_index, fde, NAMES)
    tr2 = online_driver("i-80:1", other, valid, model, general, pop, 0.7, 3, P.evaluate)
    for k in range(6):
        np.testing.assert_array_equal(tr.weights[k], tr2.weights[k])
    a = int(np.argmax(model.theta @ TYPE_A))
    cos = tr.weights[-1] @ TYPE_A / np.linalg.norm(tr.weights[-1]) / np.linalg.norm(TYPE_A)
    assert cos > 0.95 and model.theta[a] @ TYPE_A > 0
    pts = online_points([tr, tr2, tr], 5.1)
    assert [p.k for p in pts] == list(range(8)) and pts[3].seconds == 3 * 5.1
    assert all(p.ci_low_m <= p.diff_m <= p.ci_high_m for p in pts if np.isfinite(p.ci_low_m))
