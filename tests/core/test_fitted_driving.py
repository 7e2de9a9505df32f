"""Driving with *fitted* weights, by hand: the general weights of the extended feature set as
the real protocol fitted them on every training window of the shared data
(``protocol --data DIR --mode clean --variants extended --out OUT``: OUT's extended general
weights, copied to ``fitted_general_extended.yaml`` beside this file with the command in its
header), then a stopped ego with a free lane ahead drives off and a free road converges to the
desired speed. Hand weights can be made to do both; these check that what the data teach does.
A feature set change makes the fixture's names differ: load_weights refuses it, regenerate it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, simulate
from drivirl_nodes.core.closed_loop_drivers import RewardDriver
from drivirl_nodes.core.features import DRIVING_FEATURE_NAMES
from drivirl_nodes.core.reward import load_weights
from tests.core.test_closed_loop import DT, lanes, tracks_of
from tests.core.test_driving import WithDesired

FIXTURE = Path(__file__).with_name("fitted_general_extended.yaml")


@pytest.fixture(scope="module")
def fitted():
    return load_weights(FIXTURE, DRIVING_FEATURE_NAMES)


def test_the_fit_learns_to_mind_the_speed_shortfall(fitted):
    for name in ("speed_shortfall", "speed_shortfall_end"):
        assert fitted.weights[fitted.index(name)] < 0.0, name


def test_fitted_weights_drive_off_from_standstill_with_a_free_lane_ahead(fitted):
    frames = 301
    ego = np.full(frames, 100.0)                               # the human stood still
    other = 60.0 + 12.0 * np.arange(frames) * DT                # 12 m/s in the next lane
    tracks = tracks_of({1: (ego, 0.0), 2: (other, -3.6576)}, frames)
    run = simulate(tracks, lanes(2), 1, RewardDriver("general", fitted),
                   ClosedLoopConfig(max_duration_s=20.0))
    assert run.collision_step == -1 and run.offroad_step == -1
    assert run.x_m[-1] - run.x_m[0] > 60.0, run.x_m[-1] - run.x_m[0]
    assert run.speed_mps[-1] > 5.0, run.speed_mps[-1]


def test_fitted_weights_converge_to_the_desired_speed_on_a_free_road(fitted):
    frames = 601
    tracks = tracks_of({1: (50.0 + 12.0 * np.arange(frames) * DT, 0.0)}, frames)
    run = simulate(tracks, lanes(2, 3000.0), 1,
                   WithDesired(RewardDriver("general", fitted), 20.0),
                   ClosedLoopConfig(max_duration_s=40.0))
    v_end = run.speed_mps[-100:]
    assert np.all(np.abs(v_end - 20.0) < 1.5), (v_end.min(), v_end.max())
    assert run.speed_mps.max() < 22.0
