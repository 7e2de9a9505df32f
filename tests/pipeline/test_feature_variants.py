"""The protocol's variants derive from the feature registry: the paper's four, then every
variant a registered feature names, each scoring a subset of its rollout kind's features."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core import feature_registry as fr
from drivirl_nodes.pipeline.protocol_buffers import variant_names
from drivirl_nodes.pipeline.protocol_config import all_variants, rollout_kind

EIGHT = fr.FEATURE_NAMES


def test_variants_derive_from_the_registrations() -> None:
    assert all_variants()[:5] == ("proposed", "no_interaction", "no_reactive", "forecast",
                                  "extended")
    assert variant_names("proposed") == variant_names("no_reactive") == EIGHT
    assert variant_names("no_interaction") == EIGHT[:7]
    assert variant_names("extended") == EIGHT + fr.EXTENDED_FEATURE_NAMES
    assert rollout_kind("no_interaction") == "proposed" and rollout_kind("extended") == "extended"
    with pytest.raises(ValueError, match="unknown variant"):
        variant_names("nope")


def test_a_registered_feature_names_a_protocol_variant() -> None:
    spec = fr.FeatureSpec("toy_abs_y", "|y| (>= 0)", "m",
                          step_values=lambda cols, ctx: np.abs(cols.y_m),
                          variants=frozenset({"toy_set"}))
    fr.register_feature(spec)
    try:
        assert "toy_set" in all_variants() and variant_names("toy_set") == (*EIGHT, "toy_abs_y")
    finally:
        fr.unregister_feature("toy_abs_y")
    assert "toy_set" not in all_variants()
