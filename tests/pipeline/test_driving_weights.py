"""Which weights file the planner drives with: the closed loop takes ``<dir>/driving/`` (the
driving weights ``train`` writes) when it exists and says so, falls back to the paper's files
with a warning; open loop keeps the paper's eight features. Real files in a temporary dir."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drivirl_nodes.core.closed_loop_drivers import PREFERRED_HEADWAY_KEY
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.feature_registry import DRIVING_FEATURE_NAMES
from drivirl_nodes.core.features import FEATURE_NAMES
from drivirl_nodes.core.reward import RewardWeights, load_weights, save_weights
from drivirl_nodes.pipeline.planning import (
    AUTO_DRIVER,
    FITTED_FOR_DRIVING,
    FITTED_FOR_KEY,
    EgoState,
    closed_loop_weights_note,
    closed_loop_weights_path,
    fitted_for_driving,
)

PAPER = RewardWeights("7", FEATURE_NAMES, -np.ones(len(FEATURE_NAMES)),
                      np.ones(len(FEATURE_NAMES)))
DRIVING = RewardWeights("i-80:7", DRIVING_FEATURE_NAMES, -np.ones(len(DRIVING_FEATURE_NAMES)),
                        np.ones(len(DRIVING_FEATURE_NAMES)),
                        {FITTED_FOR_KEY: FITTED_FOR_DRIVING, PREFERRED_HEADWAY_KEY: 1.8})


def test_closed_loop_drives_with_the_driving_weights_when_train_wrote_them(tmp_path):
    save_weights(PAPER, tmp_path / "7.yaml")
    save_weights(replace(PAPER, driver_id="general"), tmp_path / "general.yaml")
    # paper weights only: they drive, with a warning that says what is missing
    path = closed_loop_weights_path(tmp_path, 7)
    assert path == tmp_path / "7.yaml"
    warn, line = closed_loop_weights_note(load_weights(path), path, AUTO_DRIVER)
    assert warn and "NOT fitted for driving" in line and "driving/" in line and "\n" not in line

    d = tmp_path / "driving"
    save_weights(DRIVING, d / "7.yaml")
    save_weights(replace(DRIVING, driver_id="general", summary={
        FITTED_FOR_KEY: FITTED_FOR_DRIVING}), d / "general.yaml")
    save_weights(replace(DRIVING, weights=-2 * np.ones(len(DRIVING_FEATURE_NAMES))),
                 d / "shrunk" / "7.yaml")
    assert closed_loop_weights_path(tmp_path, 7) == d / "7.yaml"
    assert closed_loop_weights_path(tmp_path, 7, "personalized") == d / "7.yaml"
    assert closed_loop_weights_path(tmp_path, 7, "shrunk") == d / "shrunk" / "7.yaml"
    assert closed_loop_weights_path(tmp_path, 7, "general") == d / "general.yaml"
    assert closed_loop_weights_path(tmp_path, 8) == d / "general.yaml"     # no own file
    assert closed_loop_weights_path(tmp_path, 8, "shrunk") == d / "general.yaml"
    assert closed_loop_weights_path(d, 7) == d / "7.yaml"        # the driving dir itself
    w = load_weights(d / "7.yaml")
    assert fitted_for_driving(w) and not fitted_for_driving(PAPER)
    warn, line = closed_loop_weights_note(w, d / "7.yaml", AUTO_DRIVER)
    assert not warn and str(d / "7.yaml") in line and "preferred headway 1.80 s" in line
    warn, line = closed_loop_weights_note(PAPER, tmp_path / "7.yaml", "idm_mobil")
    assert not warn and "no reward weights" in line    # a baseline does not use them

    # the planner's per-ego loading: closed loop the driving file (12 features), open loop
    # the paper's (8), and open loop refuses a driving set (its scoring has no traits)
    cl, ol = EgoState(7), EgoState(7)
    cl.load_file_weights(tmp_path, AUTO_DRIVER)
    ol.load_file_weights(tmp_path)
    assert cl.weights_source == str(d / "7.yaml") and cl.personalized
    assert cl.weights.feature_names == DRIVING_FEATURE_NAMES
    assert cl.weights.summary[PREFERRED_HEADWAY_KEY] == 1.8
    assert ol.weights_source == str(tmp_path / "7.yaml") and ol.weights.feature_names == \
        FEATURE_NAMES
    with pytest.raises(ConfigError, match="feature names differ"):
        EgoState(7).load_file_weights(d)
