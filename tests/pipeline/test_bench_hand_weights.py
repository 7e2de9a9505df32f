"""The closed-loop bench's hand weights come from the feature registry by name: a feature
registered for the driving set is planned with (weight 0: it costs, it does not steer) instead
of breaking the bench at import (its 12 hand-written values no longer matched the set)."""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core import feature_registry as fr
from tests.bench import bench_closed_loop as bench


def test_hand_weights_follow_the_registered_driving_set() -> None:
    w = bench.hand_weights()
    assert w.feature_names == fr.variant_features(fr.EXTENDED_VARIANT)
    assert set(w.feature_names) == set(bench.HAND_BY_NAME)        # every built-in named
    assert w.weights[w.index("speed")] == 5.6 and w.feature_scales[w.index("collision")] == 1.0
    fr.register_feature(fr.FeatureSpec("toy_abs_y", "|y| (>= 0)", "m",
                                       step_values=lambda cols, ctx: np.abs(cols.y_m),
                                       variants=frozenset({fr.EXTENDED_VARIANT})))
    try:
        more = bench.hand_weights()
    finally:
        fr.unregister_feature("toy_abs_y")
    assert more.feature_names == (*w.feature_names, "toy_abs_y")
    np.testing.assert_array_equal(more.weights, [*w.weights, 0.0])
    np.testing.assert_array_equal(more.feature_scales, [*w.feature_scales, 1.0])
    assert bench.hand_weights().feature_names == w.feature_names
