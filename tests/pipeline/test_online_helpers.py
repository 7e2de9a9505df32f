"""The ROS-free helpers of the online nodes: the one stale-frame filter, the snapshot buffer,
the one weights validation, and the planner's output guard."""
from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from drivirl_nodes.core import scenes
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.features import FEATURE_NAMES
from drivirl_nodes.core.reward import RewardWeights, validate_weights
from drivirl_nodes.pipeline import online, sources

DT = 0.1
T0 = 1113433136.6     # an NGSIM-like epoch time [s]


def _feed(flt: online.FrameFilter, frames) -> list[bool]:
    return [flt.check(f, T0 + f * DT).accepted for f in frames]


def test_filter_accepts_a_stream_and_rejects_stale_and_duplicates():
    flt = online.FrameFilter()
    assert all(_feed(flt, range(0, 50)))
    v = flt.check(49, T0 + 4.9)
    assert not v.accepted and v.reason.startswith("duplicate snapshot frame 49")
    v = flt.check(5, T0 + 0.5)
    assert not v.accepted and v.reason.startswith("stale/out-of-order snapshot frame 5")
    assert all(_feed(flt, range(50, 60))) and flt.rejected == 2 and flt.resyncs == 0


def test_far_ahead_outlier_does_not_stop_the_stream():
    """One frame +100000 ahead (and its time) used to make every later real frame stale."""
    flt = online.FrameFilter()
    _feed(flt, range(0, 30))
    v = flt.check(100_030, T0 + 10_003.0)
    assert not v.accepted and "far-ahead" in v.reason
    assert all(_feed(flt, range(30, 200)))                      # planning goes on
    assert flt.latest_frame == 199 and flt.resyncs == 0
    flt2 = online.FrameFilter()                                 # frame far ahead, time sane
    _feed(flt2, range(0, 30))
    assert not flt2.check(100_030, T0 + 3.0).accepted
    assert all(_feed(flt2, range(30, 100)))


def test_filter_resyncs_after_a_restart_and_after_a_real_jump():
    flt = online.FrameFilter(resync_after=20)
    _feed(flt, range(0, 300))
    got = _feed(flt, range(0, 40))               # the replay was restarted from the beginning
    assert got[:19] == [False] * 19 and all(got[19:])
    assert flt.resyncs == 1 and flt.latest_frame == 39
    got = _feed(flt, range(5000, 5030))          # the stream moved 8 minutes ahead
    assert got[:19] == [False] * 19 and all(got[19:]) and flt.resyncs == 2
    flt = online.FrameFilter(resync_after=3)     # scattered stale frames never resync
    _feed(flt, range(0, 100))
    for f in (5, 100, 7, 101, 9, 102, 11):
        flt.check(f, T0 + f * DT)
    assert flt.resyncs == 0 and flt.latest_frame == 102
    with pytest.raises(ConfigError):
        online.FrameFilter(resync_after=0)


def _snap(frame: int):
    return SimpleNamespace(frame=frame, t_s=T0 + frame * DT)


def test_buffer_uses_the_filter_and_forgets_the_old_time_line_on_resync():
    buf = online.SnapshotBuffer(keep_frames=100, frame_filter=online.FrameFilter(resync_after=5))
    for f in range(0, 50):
        assert buf.add(_snap(f)) is None
    assert "far-ahead" in buf.add(_snap(100_000)) and buf.latest_frame == 49
    assert buf.add(_snap(50)) is None and all(buf.get(f) is not None for f in range(51))
    reasons = [buf.add(_snap(f)) for f in range(0, 5)]
    assert all(r and "stale" in r for r in reasons[:4]) and reasons[4] is None
    assert buf.resyncs == 1 and "resynchronized to frame 4" in buf.last_resync
    assert sorted(buf.frames) == [4] and buf.latest_frame == 4 and buf.rejected == 5


def _weights(**kw) -> RewardWeights:
    base = dict(driver_id="1", feature_names=tuple(FEATURE_NAMES),
                weights=np.linspace(-1, 1, len(FEATURE_NAMES)),
                feature_scales=np.ones(len(FEATURE_NAMES)))
    base.update(kw)
    return RewardWeights(**base)


@pytest.mark.parametrize("change,field,words", [
    (dict(weights=np.r_[1e308, np.zeros(len(FEATURE_NAMES) - 1)]), "weights[0]", "usable range"),
    (dict(weights=np.r_[np.zeros(len(FEATURE_NAMES) - 1), -1e308]),
     f"weights[{len(FEATURE_NAMES) - 1}]", "usable range"),
    (dict(weights=np.r_[np.nan, np.zeros(len(FEATURE_NAMES) - 1)]), "weights[0]", "non-finite"),
    (dict(feature_scales=np.r_[1.0, 1e-300, np.ones(len(FEATURE_NAMES) - 2)]),
     "feature_scales[1]", "usable range"),
    (dict(feature_scales=np.r_[1.0, 1e300, np.ones(len(FEATURE_NAMES) - 2)]),
     "feature_scales[1]", "usable range"),
    (dict(feature_names=tuple(FEATURE_NAMES[:-1]), weights=np.zeros(len(FEATURE_NAMES) - 1),
          feature_scales=np.ones(len(FEATURE_NAMES) - 1)), "feature_names", "missing"),
    (dict(weights=np.zeros(3)), "weights", "3 values"),
])
def test_one_weights_validation(change, field, words):
    with pytest.raises(ConfigError) as info:
        validate_weights(_weights(**change), "/reward_weights", FEATURE_NAMES)
    assert info.value.field == field and words in str(info.value), str(info.value)
    assert "/reward_weights" in str(info.value)


def test_subset_of_features_is_fine_without_an_expected_set():
    w = _weights(feature_names=tuple(FEATURE_NAMES[:-1]), weights=np.zeros(7),
                 feature_scales=np.ones(7))
    assert validate_weights(w, "x.yaml") is w


def test_output_guard_names_the_non_finite_field(i80_path):
    src = sources.load_source(i80_path)
    ego = int(src.tracks.vehicle_ids()[0])
    f0 = int(src.tracks.frame[src.tracks.rows_of(ego)][0])
    sc = scenes.scene_at(src.tracks, ego, f0, 50, 50.0)
    res = online.plan_scene(sc, src.road, _weights())
    assert res.first_nonfinite() is None and np.isclose(res.probabilities.sum(), 1.0)
    p = res.probabilities.copy()
    p[3] = np.nan
    assert replace(res, probabilities=p).first_nonfinite() == "probabilities"
    x = res.rollout.x.copy()
    x[0, -1] = np.inf
    assert replace(res, rollout=replace(res.rollout, x=x)).first_nonfinite() == "candidates.x"
    # the extreme weights the validation allows still give a finite, normalized plan
    big = online.plan_scene(sc, src.road, _weights(weights=np.full(len(FEATURE_NAMES), 1e6),
                                                   feature_scales=np.full(8, 1e-9)))
    assert big.first_nonfinite() is None and np.isclose(big.probabilities.sum(), 1.0)
