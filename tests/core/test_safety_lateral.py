"""The safety layer's lateral cases by hand: a side contact from behind while the ego moves
towards the vehicle passing it, and a lane change in front of a fast new follower (both
seen in closed loop on i-80:79, ``--source all --start test --seed 1``: a lane change begun
12.8 m in front of a car closing at 5 m/s that straddled the lane line, then given up)."""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core.closed_loop_fault import ContactKind, ContactState, attribute
from drivirl_nodes.core.environment import EnvironmentConfig, constant_velocity_scene, rollout
from drivirl_nodes.core.safety import SafetyConfig, assess
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from tests.core.straight_roads import W
from tests.core.test_closed_loop import lanes


def _assessed(scene, road, mode):
    c = sample_candidates(scene, road, SamplingConfig.driving())
    ro = rollout(scene, c, road, EnvironmentConfig.driving(neighbour_mode=mode),
                 neighbours=False)
    return c, ro, assess(ro, road, SafetyConfig(), scene)


def test_a_side_contact_from_behind_while_the_ego_moves_towards_the_passer_is_at_fault():
    """A 5.4 m x 2.26 m ego in the right lane at 7 m/s; a car 6 m behind at 10 m/s in the left
    lane, 0.6 m right of its centre (its footprint 0.27 m over the line). Every left lane
    change touches it while the ego's centre is still in its own lane and the car's centre
    is behind: the old "hit from behind while keeping its lane" excuse let the faster ones
    through. The closed loop's rule blames the ego (it moved towards the car), and so does
    the safety layer now, for every one of them; keeping the lane touches nothing."""
    road = lanes(2)
    sc = constant_velocity_scene((100.0, -W, 7.0), [(94.0, -0.6, 10.0)], steps=50,
                                 ego_size=(5.4, 2.26))
    for mode in ("log", "reactive"):
        c, ro, sa = _assessed(sc, road, mode)
        left, keep = c.lateral == 1, c.lateral == 0
        assert ro.collided[left].all() and not ro.collided[keep].any(), mode
        assert sa.at_fault[left].all(), (mode, sa.at_fault[left])
        assert not sa.allowed[left].any() and sa.allowed[keep].all(), mode
        # the contacts as the closed loop's rule judges them (ego and car at the contact
        # and 1 s before it): a lane change, behind or not
        for m in np.flatnonzero(left):
            k = int(ro.stop_step[m])
            kb = k - 10
            state = ContactState(
                ego_x_m=float(ro.x[m, k]), ego_y_m=float(ro.y[m, k]),
                ego_heading_rad=float(ro.heading[m, k]), ego_speed_mps=float(ro.vx[m, k]),
                ego_x_before_m=float(ro.x[m, kb]), ego_y_before_m=float(ro.y[m, kb]),
                partner_x_m=float(sc.neighbour_x[0, k]), partner_y_m=-0.6,
                partner_x_before_m=float(sc.neighbour_x[0, kb]), partner_y_before_m=-0.6,
                partner_age_s=10.0, ego_length_m=5.4, ego_width_m=2.26)
            assert attribute(state, road) == ContactKind.EGO_LANE_CHANGE
    behind = [float(sc.neighbour_x[0, int(k)] - ro.x[m, int(k)])
              for m, k in enumerate(ro.stop_step) if c.lateral[m] == 1]
    assert min(behind) < 0.0                  # some touch with the car's centre behind


def test_a_lane_change_in_front_of_a_fast_new_follower_is_refused():
    """The ego at 7 m/s in the right lane; a car 40 m behind at 13 m/s in the left lane. In
    the rollout the car reacts (the IDM override chain brakes it up to the environment's
    limit) so no lane change collides; MOBIL's safety criterion on the predicted follower
    (it may not have to brake harder than 2 m/s^2 to stay 1 m behind) refuses the slow
    ones and keeps the fast ones. 80 m behind it allows them all; keeping the lane is never
    affected."""
    road = lanes(2)
    for dx, refused in ((-40.0, slice(0, 6)), (-80.0, slice(0, 0))):
        sc = constant_velocity_scene((100.0, -W, 7.0), [(100.0 + dx, 0.0, 13.0)], steps=50)
        c, ro, sa = _assessed(sc, road, "reactive")
        left, keep = np.flatnonzero(c.lateral == 1), c.lateral == 0
        assert not ro.collided.any()
        want = np.zeros(left.size, bool)
        want[refused] = True
        assert np.array_equal(sa.allowed[left], ~want), (dx, sa.allowed[left])
        assert np.array_equal(sa.unsafe_merge[left], want), (dx, sa.unsafe_merge[left])
        assert sa.allowed[keep].all() and not sa.unsafe_merge[keep].any()
        assert np.allclose(c.target_vx[left][want], 2.0 + np.arange(want.sum()))
