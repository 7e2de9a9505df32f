"""The feature registry: the paper's eight keep their kernel columns and order, the variants'
feature sets derive from the registrations, and a registered feature is known to weights files
(the core only; the protocol's variants in tests/pipeline/test_feature_variants.py, the
end-to-end run of a toy feature in tests/pipeline/test_plugins.py)."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core import feature_registry as fr
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.reward import RewardWeights, validate_weights

EIGHT = ("speed", "abs_ax", "abs_ay", "abs_jerk_x", "front_risk", "rear_risk", "collision",
         "interaction")
EXTENDED = ("speed_shortfall", "speed_shortfall_end", "flow_speed_deviation", "headway_shortfall")


def test_the_eight_are_the_kernel_columns_in_weight_order() -> None:
    assert fr.FEATURE_NAMES == EIGHT
    assert [fr.feature(n).kernel_column for n in EIGHT] == list(range(8))
    assert fr.EXTENDED_FEATURE_NAMES == EXTENDED and fr.DRIVING_FEATURE_NAMES == EIGHT + EXTENDED
    assert all(fr.feature(n).units for n in EIGHT + EXTENDED)


def test_variant_feature_sets_derive_from_the_registrations() -> None:
    assert fr.named_variants()[:1] == ("extended",)
    assert fr.variant_features("extended") == EIGHT + EXTENDED
    assert fr.variant_features("no_interaction") == EIGHT[:7]


def _toy(name: str = "toy_abs_y", **kw) -> fr.FeatureSpec:
    return fr.FeatureSpec(name, "|y| (>= 0)", "m",
                          step_values=lambda cols, ctx: np.abs(cols.y_m), **kw)


def test_registering_refuses_clashes_and_the_kernel_columns() -> None:
    with pytest.raises(ConfigError, match="registered already"):
        fr.register_feature(_toy("speed"))
    with pytest.raises(ConfigError, match="compiled rollout"):
        fr.register_feature(_toy("speed"), replace=True)
    with pytest.raises(ConfigError, match="kernel column"):
        fr.register_feature(fr.FeatureSpec("other_speed", "x", "m/s", kernel_column=0))
    with pytest.raises(ConfigError, match="exactly one"):
        fr.FeatureSpec("both", "x", "m", kernel_column=3, step_values=lambda c, x: c.x_m)
    with pytest.raises(ConfigError, match="compiled rollout"):
        fr.unregister_feature("collision")
    assert fr.feature_names()[:len(EIGHT + EXTENDED)] == EIGHT + EXTENDED


def test_a_registered_feature_is_known_to_weights_and_variants() -> None:
    names = (*EIGHT, "toy_abs_y")
    w = RewardWeights("toy", names, np.zeros(9), np.ones(9))
    with pytest.raises(ConfigError, match="unknown feature"):
        validate_weights(w, "toy.yaml")
    fr.register_feature(_toy(variants=frozenset({"toy_set"})))
    try:
        assert validate_weights(w, "toy.yaml") is w
        assert "toy_set" in fr.named_variants() and fr.variant_features("toy_set") == names
        assert list(fr.kernel_columns(names)) == [*range(8), -1]
    finally:
        fr.unregister_feature("toy_abs_y")
    assert "toy_set" not in fr.named_variants()
    with pytest.raises(KeyError):
        fr.kernel_columns(names)
