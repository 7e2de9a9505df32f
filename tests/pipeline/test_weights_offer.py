"""Which received /reward_weights the closed-loop planner takes (``train --publish`` latches the
paper's and the driving weights of every driver): driving ones before paper ones, the ego's own
before general, a shrunk fit only for the ``shrunk`` driver; paper weights never replace driving
ones; the wait for driving weights before the first plan; what the trainer publishes (its files,
in the order a depth-limited subscriber needs). Real weights files in a temporary directory."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drivirl_nodes.core.closed_loop_drivers import PREFERRED_HEADWAY_KEY
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.feature_registry import DRIVING_FEATURE_NAMES
from drivirl_nodes.core.features import FEATURE_NAMES
from drivirl_nodes.core.reward import RewardWeights, save_weights
from drivirl_nodes.pipeline.planning import (
    AUTO_DRIVER,
    DRIVING_RANK,
    FITTED_FOR_DRIVING,
    FITTED_FOR_KEY,
    PERSONAL_MODEL_KEY,
    SHRUNK_MODEL,
    EgoState,
    WeightsWait,
    fitted_for_driving,
    is_shrunk,
    offer_weights,
    topic_source,
)
from drivirl_nodes.pipeline.training import published_weights

K8, K12 = len(FEATURE_NAMES), len(DRIVING_FEATURE_NAMES)
PAPER = RewardWeights("i-80:7", FEATURE_NAMES, -np.ones(K8), np.ones(K8))
PAPER_GENERAL = replace(PAPER, driver_id="general")
DRIVE = RewardWeights("i-80:7", DRIVING_FEATURE_NAMES, -np.ones(K12), np.ones(K12),
                      {FITTED_FOR_KEY: FITTED_FOR_DRIVING, PREFERRED_HEADWAY_KEY: 1.8})
SHRUNK = replace(DRIVE, weights=-2 * np.ones(K12),
                 summary={**DRIVE.summary, PERSONAL_MODEL_KEY: SHRUNK_MODEL})
DRIVE_GENERAL = replace(DRIVE, driver_id="general", weights=-3 * np.ones(K12),
                        summary={FITTED_FOR_KEY: FITTED_FOR_DRIVING})


def _receive(st: EgoState, driver: str, *sets: RewardWeights) -> list[tuple[bool, str]]:
    lines = []
    for w in sets:
        lines += offer_weights({st.ego: st}, w, topic_source(w), driver)
    return lines


def test_closed_loop_takes_driving_weights_and_never_paper_over_them():
    # a planner started on paper weights (no driving/): the topic's driving weights win, in
    # the trainer's order (driving own, shrunk, driving general, paper own, paper general)
    st = EgoState(7, PAPER, "dir/7.yaml", True, rank=1)
    lines = _receive(st, AUTO_DRIVER, DRIVE, SHRUNK, DRIVE_GENERAL, PAPER, PAPER_GENERAL)
    assert st.weights is DRIVE and st.rank == DRIVING_RANK + 1
    assert st.weights_source == "/reward_weights (driver 'i-80:7' driving)"
    warns = [line for warn, line in lines if warn]
    assert lines[0] == (False, "ego 7: weights swapped; ego 7 drives with driving weights "
                        "/reward_weights (driver 'i-80:7' driving) (12 features, costs <= 0, "
                        "preferred headway 1.80 s)")
    # the shrunk fit is not for this driver (nothing said); general and the paper's: refused
    assert len(lines) == 4 and len(warns) == 2, lines
    assert all("NOT fitted for driving; keeps driving weights /reward_weights" in w
               for w in warns)
    assert "ignored /reward_weights (driver 'general' driving) (general); keeps its own" \
        in lines[1][1]
    # a newer version of the same kind replaces the old one
    newer = replace(DRIVE, weights=-4 * np.ones(K12))
    _receive(st, AUTO_DRIVER, newer)
    assert st.weights is newer


@pytest.mark.parametrize("driver, want", [("shrunk", SHRUNK), ("general", DRIVE_GENERAL),
                                          ("personalized", DRIVE), ("idm_mobil", DRIVE)])
def test_each_driver_takes_its_own_kind(driver, want):
    st = EgoState(7)
    _receive(st, driver, DRIVE, SHRUNK, DRIVE_GENERAL, PAPER, PAPER_GENERAL)
    assert st.weights is want, driver
    assert is_shrunk(st.weights) == (driver == "shrunk")


def test_an_ego_without_own_weights_takes_the_general_ones_and_others_are_not_for_it():
    st = EgoState(8, PAPER_GENERAL, "dir/general.yaml", False, rank=0)
    assert _receive(st, AUTO_DRIVER, DRIVE, SHRUNK) == []          # ego 7's: nothing said
    _receive(st, AUTO_DRIVER, DRIVE_GENERAL, PAPER_GENERAL)
    assert st.weights is DRIVE_GENERAL and st.rank == DRIVING_RANK and not st.personalized


def test_the_wait_for_driving_weights(tmp_path):
    egos = {7: EgoState(7)}
    wait = WeightsWait(until=10.0, wait_s=5.0)
    assert wait.ready(egos, 6.0, tmp_path) is None                 # waiting, nothing yet
    with pytest.raises(ConfigError, match="no weights for ego 7: none in .* and none on "
                       "/reward_weights within 5 s"):
        wait.ready(egos, 10.0, tmp_path)
    egos = {7: EgoState(7, PAPER, "dir/7.yaml", True, rank=1)}
    wait = WeightsWait(until=10.0, wait_s=5.0)
    assert wait.ready(egos, 9.0, tmp_path) is None
    assert wait.ready(egos, 10.0, tmp_path) == [
        "ego 7: no driving weights on /reward_weights within 5 s; drives with dir/7.yaml"]
    assert wait.ready(egos, 11.0, tmp_path) == []                  # said once; over
    egos = {7: EgoState(7)}
    wait = WeightsWait(until=10.0, wait_s=5.0)
    _receive(egos[7], AUTO_DRIVER, DRIVE)
    assert wait.ready(egos, 6.0, tmp_path) == []                   # came: no more waiting


def test_trainer_publishes_its_files_driving_first_paper_general_last(tmp_path):
    items = [("7.yaml", PAPER), ("general.yaml", PAPER_GENERAL),
             ("no_interaction/7.yaml", PAPER), ("driving/7.yaml", DRIVE),
             ("driving/shrunk/7.yaml", replace(SHRUNK, summary=DRIVE.summary)),
             ("driving/general.yaml", DRIVE_GENERAL)]
    paths = [save_weights(w, tmp_path / name) for name, w in items]
    got = published_weights(paths, tmp_path)
    assert [(w.driver_id, fitted_for_driving(w), is_shrunk(w)) for w in got] == [
        ("i-80:7", True, False), ("i-80:7", True, True), ("general", True, False),
        ("i-80:7", False, False), ("general", False, False)]     # no ablation
    assert np.array_equal(got[1].weights, SHRUNK.weights)
    assert got[0].summary[PREFERRED_HEADWAY_KEY] == 1.8
