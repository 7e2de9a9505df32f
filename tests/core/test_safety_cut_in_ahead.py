"""When nothing passes the hard checks, a contact with a vehicle *ahead* is not excused by the
closed loop's rule (seen in closed loop on i-80:13, personalized (shrunk), of a 10 Hz rendition
of the shared I-80 pass: car 41 in the next lane, 1.1 m ahead and 1.5 m/s slower, drifting in;
every candidate was predicted to touch it within 0.3 s, as a cut-in, so tier 2 allowed a stop
profile. The car drifted slower than predicted, crossed the lane line 0.1 s later and the
contact came 1.1 s later, after it had been in the ego's lane for the reaction time: `front`,
at fault. The fallback's harder braking touched nothing there). Braking gets out of the way of
a vehicle ahead, not of one from behind, so only contacts with partners behind are left to
the judge (``safety.assess_kernel``'s ``blamed``)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from drivirl_nodes.core.environment import EnvironmentConfig, constant_velocity_scene, rollout
from drivirl_nodes.core.safety import FALLBACK_TIER, SafetyConfig, assess
from tests.core.straight_roads import W
from tests.core.test_closed_loop import lanes
from tests.core.test_safety_unavoidable import _executed, _judged, _plan

EGO_Y = 0.3                 # 0.3 m left of its lane's centre (the left lane), away from the car
CAR_Y = -W / 2 - 0.06       # the car's centre 6 cm outside the ego's lane


def _cutting_in_ahead(drift_mps: float, accel_mps2: float = 0.0):
    """The ego (4.4 m x 1.95 m) at 8.3 m/s; a 4.2 m x 1.8 m car 1.1 m ahead in the right lane
    at 6.7 m/s (``accel_mps2`` from there), drifting left at ``drift_mps``."""
    sc = constant_velocity_scene((100.0, EGO_Y, 8.3), [(101.1, CAR_Y, 6.7)], steps=50,
                                 ego_size=(4.4, 1.95), size=(4.2, 1.8))
    t = np.arange(sc.steps + 1) * sc.dt_s
    return replace(sc, neighbour_x=(101.1 + 6.7 * t + 0.5 * accel_mps2 * t * t)[None],
                   neighbour_y=(CAR_Y + drift_mps * t)[None],
                   neighbour_vx=(6.7 + accel_mps2 * t)[None],
                   neighbour_vy=np.full((1, t.size), drift_mps))


def test_a_car_cutting_in_ahead_makes_the_ego_fall_back_not_trust_the_judge():
    """As predicted (drifting at 1.24 m/s) every candidate touches the car within 0.4 s, a
    cut-in by the closed loop's rule: the old tier 2 allowed the best of them by deficit. The
    same candidate among the car drifting at 0.45 m/s (slower than predicted) touches it
    after 1.2 s, when it has been in the ego's lane for the reaction time, and the rule then
    blames the ego (`front`). Now the partner ahead is not left to the rule: the fallback."""
    road = lanes(2)
    predicted = _cutting_in_ahead(1.24)
    p = _plan(predicted, road)
    c = p.candidates
    as_predicted = [_executed(predicted, road, c.x[m], c.y[m]) for m in range(len(c))]
    assert all(r.collided[0] and int(r.stop_step[0]) <= 4 and not _judged(predicted, road, r)
               for r in as_predicted)      # what the old tier 2 allowed: a cut-in, each one
    assert p.tier == FALLBACK_TIER and not p.allowed.any() and p.chosen == len(c)
    sa = assess(rollout(predicted, c, road, EnvironmentConfig.driving(), neighbours=False),
                road, SafetyConfig(), predicted)
    assert sa.at_fault.all() and sa.blamed.all() and sa.tier == FALLBACK_TIER
    tier2 = int(np.argmin(sa.deficit_m))       # the old tier 2's choice: the smallest deficit
    slower = _executed(_cutting_in_ahead(0.45), road, c.x[tier2], c.y[tier2])
    assert slower.collided[0] and int(slower.stop_step[0]) >= 10
    assert _judged(_cutting_in_ahead(0.45), road, slower)   # the verdict turned with the timing
