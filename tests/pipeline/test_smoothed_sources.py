"""The replay's source loader with a chosen state filter (centred or causal)."""
from __future__ import annotations

import pytest

from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.pipeline import smoothed_sources


def test_smoothed_sources_for_the_replay(i80_path) -> None:
    src = smoothed_sources.load(i80_path, smoothing="causal")
    assert src.tracks.meta["smoothing"] == "causal" and "causal" in src.label
    assert smoothed_sources.load(i80_path).tracks.meta["smoothing"] == "centred"
    with pytest.raises(ConfigError):
        smoothed_sources.parse_smoothing("future")
