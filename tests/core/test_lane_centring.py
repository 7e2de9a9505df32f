"""Lateral centring of the driving planner by hand (issue 21: "fix the low-speed lateral
control"; measured in closed loop, ``--source all``, ``--start pass``, seed 0: an ego that began
its pass off its lane's centre stayed there, e.g. i-80:7 0.79 m off it at the start and still
0.41 m after 45 s). The driving sampler's keep target is at most 0.5 m (the off-centre bound
of ``closed_loop_metrics.OFF_CENTRE_M``) from the lane's centre; the paper's (the current y)
and the old driving one (the nearest y with the footprint inside the lane, up to 0.73 m off
the centre for a 1.8 m wide car) kept the offset."""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, simulate
from drivirl_nodes.core.closed_loop_drivers import RewardDriver
from drivirl_nodes.core.environment import constant_velocity_scene
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from tests.core.straight_roads import W
from tests.core.test_closed_loop import lanes, tracks_of
from tests.core.test_driving import WithDesired, _speed_profile, weights


def _off_centre_run(v_mps: float, offset_m: float, sampling: SamplingConfig,
                    seconds: float = 20.0):
    """The ego alone on the right lane of two, ``offset_m`` right of its centre, its human
    keeping the speed ``v_mps`` on that line."""
    frames = int(seconds * 10) + 1
    ego = _speed_profile(v_mps, frames, x0=100.0)
    tracks = tracks_of({1: (ego, -W - offset_m)}, frames)
    driver = WithDesired(RewardDriver("learned", weights()), v_mps)
    return simulate(tracks, lanes(2), 1, driver,
                    ClosedLoopConfig(max_duration_s=seconds, sampling=sampling))


def _keep_targets(sc, road, sampling) -> np.ndarray:
    c = sample_candidates(sc, road, sampling)
    return c.target_y[c.lateral == 0]


def test_the_keep_candidates_aim_within_half_a_metre_of_the_lane_centre():
    road = lanes(2)
    for off, want in ((0.7, 0.5), (0.3, 0.3), (-0.7, -0.5)):
        sc = constant_velocity_scene((100.0, -W - off, 10.0), [], steps=50)
        assert np.allclose(_keep_targets(sc, road, SamplingConfig.driving()), -W - want), off
        assert np.allclose(_keep_targets(sc, road, SamplingConfig.driving(keep_within_m=None)),
                           -W - off)
        assert np.allclose(_keep_targets(sc, road, SamplingConfig.driving(keep_within_m=0.0)),
                           -W)
        assert np.allclose(_keep_targets(sc, road, SamplingConfig.clean()), -W - off)


def test_an_ego_off_its_lane_centre_moves_in_and_keeps_its_heading_small():
    """0.7 m off the centre at 10 m/s and at 2 m/s (where the paper's controller swung the
    heading to its 45 deg clip): the ego moves in to within 0.55 m of the centre after 20 s
    (at 2 m/s slowly: the driving controller looks at least 5 m ahead, 2.5 s there, and every
    re-plan starts the 5 s quintic again from where the ego is), never away from it, its
    heading never beyond 5 deg. The old keep target left it where it began; the centre as
    the keep target (``keep_within_m=0``) takes it there."""
    for v, within in ((10.0, 0.55), (2.0, 0.67)):
        run = _off_centre_run(v, 0.7, SamplingConfig.driving())
        dist = np.abs(run.y_m + W)
        assert dist[-1] < within, (v, dist[-1])
        assert np.all(np.diff(dist) <= 1e-3), v                   # never away from it
        assert np.degrees(np.abs(run.heading_rad).max()) < 5.0, v
        assert run.collision_step == -1 and run.offroad_step == -1
        old = _off_centre_run(v, 0.7, SamplingConfig.driving(keep_within_m=None))
        assert abs(old.y_m[-1] + W) > 0.69, (v, old.y_m[-1] + W)
    centred = _off_centre_run(10.0, 0.7, SamplingConfig.driving(keep_within_m=0.0))
    assert abs(centred.y_m[-1] + W) < 0.15
