"""Closed-loop validated personalization (``pipeline.personal_validation``): each driver's
strength is the one whose held-out training windows the planner drove closest to the human,
on real I-80 drivers; no test window (nor anything logged from the first test window on) is
read; the rule and the report's pairing by hand."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from drivirl_nodes.core.closed_loop_drivers import PREFERRED_HEADWAY_KEY
from drivirl_nodes.core.drivers import default_closed_loop_names, personal_names
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline.closed_loop_report import _paired_sentence, paired_rows
from drivirl_nodes.pipeline.driving_weights import (
    fit_driving,
    window_config,
    write_driving_weights,
)
from drivirl_nodes.pipeline.personal_validation import (
    CLOSED_LOOP_STRENGTHS,
    STRENGTH_KEY,
    ValidationConfig,
    best_strength,
    choose_strength,
    window_frame0,
    with_headway,
)
from drivirl_nodes.pipeline.planning import (
    FITTED_FOR_DRIVING,
    FITTED_FOR_KEY,
    closed_loop_weights_path,
    weights_rank,
)
from drivirl_nodes.pipeline.sources import SourceSpec, load_spec
from drivirl_nodes.pipeline.training import make_driving_config

EGOS = ("i-80:27", "i-80:66")       # drivers with several training windows before their test


@pytest.fixture(scope="module")
def fitted(i80_path):
    tracks, road = load_spec(SourceSpec(str(i80_path))).pair
    config = make_driving_config(0)
    return tracks, road, config, fit_driving([(tracks, road)], config, list(EGOS),
                                             validation=ValidationConfig())


def _before_test(tracks, road, config, r) -> int:
    train, _test = P.driver_split(tracks, road, r.ego_id, config)
    return sum(1 for s in train if s.frame0 < r.test_frame0)


def test_each_driver_gets_the_strength_its_held_out_windows_drove_closest(fitted):
    tracks, road, config, fit = fitted
    assert [r.key for r in fit.drivers] == list(EGOS)
    for r in fit.drivers:
        c = r.choice
        assert c is not None and c.strength in CLOSED_LOOP_STRENGTHS
        # every training window before the first test window is held out once (validity
        # filter aside), none after it
        assert 2 <= c.windows <= _before_test(tracks, road, config, r)
        m = np.asarray(c.held_out_ade_m)
        assert np.isfinite(m).all() and (m > 0).all() and (m < 20).all()
        assert m[CLOSED_LOOP_STRENGTHS.index(c.strength)] == pytest.approx(m.min(), abs=1e-9)
        w = r.validated
        assert w.summary[STRENGTH_KEY] == ("inf" if math.isinf(c.strength) else c.strength)
        if math.isinf(c.strength):        # general itself, driving with the run's headway
            np.testing.assert_array_equal(w.weights, fit.general.weights)
            assert PREFERRED_HEADWAY_KEY not in w.summary
        else:
            assert w.summary[PREFERRED_HEADWAY_KEY] == r.headway_s


def test_the_choice_reads_nothing_logged_from_the_first_test_window_on(fitted):
    tracks, road, config, fit = fitted
    r = fit.drivers[0]
    buf = P.run_protocol([(tracks, road)], config, list(EGOS), ("extended",)
                         ).buffers[r.key]["extended"]["train"]
    assert all(window_frame0(i) != r.test_frame0 for i in buf.scene_ids)
    args = (buf, fit.general, P.irl_for(config), window_config(config),
            lambda w: with_headway(w, r.headway_s), r.test_frame0)
    c = choose_strength(tracks, road, r.ego_id, *args)
    later = tracks.frame >= r.test_frame0         # every vehicle's log from the test on
    moved = replace(tracks, x=tracks.x.copy(), vx=tracks.vx.copy())
    moved.x[later] += 9.0
    moved.vx[later] *= 0.5
    assert choose_strength(moved, road, r.ego_id, *args) == c
    assert c.held_out_ade_m == fit.drivers[0].choice.held_out_ade_m


def test_best_strength_by_hand():
    grid = (0.0, 0.1, 1.0, math.inf)
    assert best_strength([1.0, 0.8, 0.9, 1.2], grid) == 0.1
    assert best_strength([1.0, 0.8, 0.8, 0.8], grid) == math.inf      # ties: general
    assert best_strength([0.5, np.nan, 0.7, 0.9], grid) == 0.0
    assert best_strength([np.nan] * 4, grid) == math.inf             # nothing measured


def test_validated_weights_are_written_and_found_by_the_live_planner(fitted, tmp_path):
    _tracks, _road, _config, fit = fitted
    stems = {r.key: str(r.ego_id) for r in fit.drivers}
    paths = write_driving_weights(fit, tmp_path, stems)
    for r in fit.drivers:
        p = tmp_path / "driving" / "validated" / f"{r.ego_id}.yaml"
        assert p in paths and closed_loop_weights_path(tmp_path, r.ego_id, "validated") == p


def test_the_report_pairs_every_personal_driver_with_general():
    assert {"personalized", "shrunk", "validated"} <= set(personal_names())
    # on request only: its folds cost about as much as the fit and it has not driven closer
    assert "validated" not in default_closed_loop_names()
    assert {"personalized", "shrunk", "general"} <= set(default_closed_loop_names())
    drivers = ("personalized", "shrunk", "general", "validated", "constant_velocity")
    ade = {"personalized": [3.0, 5.0, 1.0], "shrunk": [2.0, 2.0, 2.0],
           "general": [2.0, 2.0, 2.0], "validated": [1.0, 1.5, 2.0],
           "constant_velocity": [9.0, 9.0, 9.0]}
    rows = {r[0]: r for r in paired_rows({d: {"ade_m": np.array(v)} for d, v in ade.items()},
                                         drivers)}
    v = rows["personalized (closed-loop CV) vs general"]
    assert v[1] == "3" and v[4] == "2/3" and float(v[3]) == pytest.approx(-0.5)
    assert "personalized (shrunk) vs general" in rows
    assert "personalized (closed-loop CV) vs constant velocity" in rows


def test_a_personal_driver_equal_to_general_is_said_so():
    ade = {"shrunk": np.array([2.0, 3.0]), "general": np.array([2.0, 3.0]),
           "personalized": np.array([1.0, 3.5])}
    same = _paired_sentence({d: {"ade_m": v} for d, v in ade.items()}, "shrunk", "general",
                            own=True)
    assert "the same ADE on every one of the 2 egos" in same and "farther" not in same
    diff = _paired_sentence({d: {"ade_m": v} for d, v in ade.items()}, "personalized",
                            "general", own=True)
    assert "closer on the mean" in diff and "1/2 egos" in diff


def test_a_planner_takes_the_validated_fit_only_for_the_validated_driver():
    names = ("speed",)
    driving = {FITTED_FOR_KEY: FITTED_FOR_DRIVING}
    plain = RewardWeights("i-80:7", names, np.array([-1.0]), np.ones(1), dict(driving))
    val = RewardWeights("i-80:7", names, np.array([-1.0]), np.ones(1),
                        {**driving, STRENGTH_KEY: 0.1})
    general = RewardWeights("general", names, np.array([-1.0]), np.ones(1), dict(driving))
    assert weights_rank(val, 7, "validated", False) == 3
    assert weights_rank(plain, 7, "validated", False) is None     # a plain fit is not it
    assert weights_rank(val, 7, "personalized", False) is None
    assert weights_rank(val, 7, "shrunk", True) is None
    assert weights_rank(plain, 7, "personalized", False) == 3
    assert weights_rank(general, 7, "validated", False) == 2      # general: the fallback
