"""The names of the paper's eight trajectory features, in weight order (a leaf module).

``features`` computes them, ``reward`` and ``irl`` weight them and validate weights files
against them; keeping the names here lets the learning side stay independent of the rollout
side (``reward`` imports nothing of ``features``/``environment``/``sampler``; checked by the
import-linter contracts in pyproject.toml).
"""
from __future__ import annotations

FEATURE_NAMES = ("speed", "abs_ax", "abs_ay", "abs_jerk_x", "front_risk", "rear_risk",
                 "collision", "interaction")
# The driving set's traffic-relative features beside the eight (per-driver parameters in a
# ``features.FeatureContext``); paper mode never uses them.
EXTENDED_FEATURE_NAMES = ("speed_shortfall", "speed_shortfall_end", "flow_speed_deviation",
                          "headway_shortfall")
DRIVING_FEATURE_NAMES = FEATURE_NAMES + EXTENDED_FEATURE_NAMES
COLLISION = "collision"
INTERACTION = "interaction"
