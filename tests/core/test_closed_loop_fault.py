"""The at-fault rule by hand: the rule on hand-set states, then whole closed-loop runs in which a
vehicle enters inside the gap, cuts in, hits the ego from behind (the run goes on) or is run
into (the run ends), and the human's own log tracked as the floor."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drivirl_nodes.core import closed_loop_metrics as clm
from drivirl_nodes.core.closed_loop import ClosedLoopConfig, simulate, trace_of
from drivirl_nodes.core.closed_loop_drivers import ConstantVelocityDriver, HumanLogDriver
from drivirl_nodes.core.closed_loop_fault import (
    ContactKind,
    ContactState,
    FaultConfig,
    attribute,
)
from drivirl_nodes.core.drivers import driver_model, make_driver
from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.types import TrackSet
from tests.core.straight_roads import W
from tests.core.test_closed_loop import lanes

DT = 0.1


def state(**kw) -> ContactState:
    """Ego at (100, 0) heading +x at 10 m/s, partner 4 m ahead in the same lane; both were
    there (10 m further back) a reaction time ago; the partner has been logged for 20 s."""
    base = {"ego_x_m": 100.0, "ego_y_m": 0.0, "ego_heading_rad": 0.0, "ego_speed_mps": 10.0,
            "ego_x_before_m": 90.0, "ego_y_before_m": 0.0, "partner_x_m": 104.0,
            "partner_y_m": 0.0, "partner_x_before_m": 95.0, "partner_y_before_m": 0.0,
            "partner_age_s": 20.0}
    base.update(kw)
    return ContactState(**base)


# ---- the rule ----------------------------------------------------------------------------------
def test_the_rule_by_hand():
    road = lanes(2)                                      # lane 1 at y = 0, lane 2 at y = -W
    kind = lambda **kw: attribute(state(**kw), road)     # noqa: E731
    assert kind() == ContactKind.FRONT and kind().at_fault            # ran into the leader
    assert kind(partner_x_m=96.0) == ContactKind.REAR                 # hit from behind
    assert not ContactKind.REAR.at_fault
    assert kind(partner_age_s=0.4) == ContactKind.ENTERED             # entered inside the gap
    assert not kind(partner_age_s=0.4).at_fault
    assert kind(ego_speed_mps=0.0, partner_x_m=96.0) == ContactKind.STOPPED_EGO
    assert kind(ego_speed_mps=0.0) == ContactKind.STOPPED_EGO         # standing: never at fault
    # the partner came from lane 2 into the ego's lane within the reaction time: a cut-in
    assert kind(partner_y_before_m=-W, partner_y_m=-1.0) == ContactKind.CUT_IN
    # the ego changed from lane 2 into lane 1 where the partner was all along: its fault
    assert kind(ego_y_before_m=-W, ego_y_m=-1.0) == ContactKind.EGO_LANE_CHANGE
    assert kind(ego_y_before_m=-W, ego_y_m=-1.0).at_fault
    # ... also when the partner it changed in front of is behind it
    assert kind(ego_y_before_m=-W, ego_y_m=-1.0, partner_x_m=96.0) == \
        ContactKind.EGO_LANE_CHANGE
    # side by side across the lane line, nobody moved: the ego's fault only if its footprint
    # leaves its lane (here: turned by 0.5 rad, corners out of lane 1)
    side = {"partner_x_m": 100.0, "partner_x_before_m": 90.0, "partner_y_m": -W + 0.2,
                "partner_y_before_m": -W + 0.2, "ego_y_m": -0.2, "ego_y_before_m": -0.2}
    assert kind(**side) == ContactKind.CUT_IN
    assert kind(**side, ego_heading_rad=-0.5) == ContactKind.EGO_LANE_CHANGE
    # the reaction time is a setting: 0.3 s is enough to call an entering vehicle seen
    assert attribute(state(partner_age_s=0.4), road, FaultConfig(reaction_s=0.3)) == \
        ContactKind.FRONT
    with pytest.raises(ValueError):
        FaultConfig(reaction_s=0.0)


def test_a_reversing_ego_is_not_standing_and_runs_into_what_is_behind_it():
    """Seen in the closed loop (i-80:32, --start pass --seed 3, plain: the ego reversed at up to
    3.6 m/s and touched vehicle 43, judged ``stopped_ego`` because its signed speed was below
    0.05 m/s). nuPlan's standstill is on the speed's magnitude, and a reversing ego runs into
    what is behind it: its fault; what it backs away from hits it from behind."""
    road = lanes(2)
    kind = lambda **kw: attribute(state(**kw), road)     # noqa: E731
    assert kind(ego_speed_mps=-3.0, partner_x_m=96.0) == ContactKind.FRONT
    assert kind(ego_speed_mps=-3.0, partner_x_m=96.0).at_fault
    assert kind(ego_speed_mps=-3.0) == ContactKind.REAR
    assert kind(ego_speed_mps=-0.01) == ContactKind.STOPPED_EGO


# ---- whole runs --------------------------------------------------------------------------------
def track_set(vehicles: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> TrackSet:
    """vehicles: id -> (frames, x, y) (each its own frame range); vx from x."""
    cols = {k: [] for k in ("frame", "vehicle_id", "x", "y", "vx", "vy")}
    for vid, (f, x, y) in sorted(vehicles.items()):
        cols["frame"].append(np.asarray(f))
        cols["vehicle_id"].append(np.full(len(f), vid))
        cols["x"].append(np.asarray(x, float))
        cols["y"].append(np.asarray(y, float))
        cols["vx"].append(np.gradient(np.asarray(x, float), DT))
        cols["vy"].append(np.gradient(np.asarray(y, float), DT))
    c = {k: np.concatenate(v) for k, v in cols.items()}
    n = c["x"].size
    return TrackSet(location="synthetic", t0_s=0.0, frame=c["frame"].astype(np.int64),
                    vehicle_id=c["vehicle_id"].astype(np.int64),
                    original_id=c["vehicle_id"].astype(np.int64), x=c["x"], y=c["y"],
                    vx=c["vx"], vy=c["vy"], ax=np.zeros(n), ay=np.zeros(n),
                    lane=np.zeros(n, np.int16), length=np.full(n, 4.5), width=np.full(n, 1.8))


FRAMES = 201                                             # a 20 s pass at 15 m/s
T = np.arange(FRAMES) * DT
EGO = (np.arange(FRAMES), 50.0 + 15.0 * T, np.zeros(FRAMES))


def test_a_vehicle_entering_inside_the_gap_is_not_the_egos_fault_and_the_run_goes_on():
    """Vehicle 2 first appears at 5 s, 2 m ahead of the ego's nose in its lane, at 10 m/s
    (a log-replayed vehicle that enters the section inside the gap): the contact is attributed
    ``entered``, the vehicle leaves the world and the ego drives the rest of its pass."""
    f2 = np.arange(50, FRAMES)
    x2 = 50.0 + 15.0 * 5.0 + 6.5 + 10.0 * (f2 - 50) * DT
    tr, road = track_set({1: EGO, 2: (f2, x2, np.zeros(f2.size))}), lanes(2)
    run = simulate(tr, road, 1, ConstantVelocityDriver())
    assert [(c.partner, c.kind) for c in run.contacts] == [(2, ContactKind.ENTERED)]
    assert 50 <= run.contacts[0].step <= 56 and not run.contacts[0].at_fault   # 0.5 s later
    assert run.steps == FRAMES - 1 and run.collision_step < 0       # drove the whole pass
    m = clm.compute(trace_of(run, road))
    assert m["collision"] == 1.0 and m["at_fault_collision"] == 0.0
    assert m["contacts_not_at_fault"] == 1.0
    # its TTC before the contact still counts (as nuPlan's): progress 5 + comfort 2 of 12
    assert m["ttc_within_bound"] == 0.0 and m["driving_score"] == pytest.approx(7 / 12)
    # a slower vehicle logged from the start 12 m ahead in the lane: the ego ran into it
    f3 = np.arange(FRAMES)
    early = track_set({1: EGO, 2: (f3, 50.0 + 16.5 + 10.0 * T, np.zeros(FRAMES))})
    hit = simulate(early, road, 1, ConstantVelocityDriver())
    assert [(c.partner, c.kind) for c in hit.contacts] == [(2, ContactKind.FRONT)]
    assert hit.collision_step == hit.contacts[0].step == hit.steps == 25   # ended there
    mh = clm.compute(trace_of(hit, road))
    assert mh["at_fault_collision"] == 1.0 and mh["driving_score"] == 0.0
    # whole-pass ADE: the crashed ego stays put while the human drives on
    # (up to the crash it drove exactly the human's line: ADE 0 over the driven steps)
    assert mh["ade_driven_m"] < 1e-6 and mh["ade_m"] > 100.0
    assert mh["progress_ratio"] == pytest.approx(2.5 / 20.0, abs=1e-6)


def test_a_cut_in_and_a_rear_end_by_log_replayed_vehicles_are_not_the_egos_fault():
    """Pure log replay (nobody reacts): vehicle 2 in lane 2, its centre 3.5 m ahead of the
    ego's, cuts into the ego's lane at 4 s; vehicle 3 comes from behind at 25 m/s in the ego's
    lane."""
    f = np.arange(FRAMES)
    y2 = np.where(T < 4.0, -W, np.maximum(-W, -W + (T - 4.0) * 8.0 * W))   # 1/8 s lane change
    x2 = 50.0 + 3.5 + 15.0 * T
    x3 = 50.0 - 60.0 + 25.0 * T
    cfg = ClosedLoopConfig(environment=EnvironmentConfig(neighbour_mode="log"))
    tr, road = track_set({1: EGO, 2: (f, x2, np.minimum(y2, 0.0)),
                          3: (f, x3, np.zeros(FRAMES))}), lanes(2)
    run = simulate(tr, road, 1, ConstantVelocityDriver(), cfg)
    kinds = {c.partner: c.kind for c in run.contacts}
    assert kinds == {2: ContactKind.CUT_IN, 3: ContactKind.REAR}
    assert not any(c.at_fault for c in run.contacts) and run.steps == FRAMES - 1
    assert clm.compute(trace_of(run, road))["at_fault_collision"] == 0.0


def test_human_log_driver_tracks_the_humans_path_and_is_the_floor():
    """The human changes lanes at 5 s and slows from 15 to 10 m/s; the tracking controller
    following that log stays within centimetres of it, constant velocity does not."""
    f = np.arange(FRAMES)
    v = np.where(T < 8.0, 15.0, np.maximum(10.0, 15.0 - (T - 8.0) * 2.0))
    x = 50.0 + np.concatenate([[0.0], np.cumsum(v[:-1]) * DT])
    y = -W * np.clip((T - 5.0) / 4.0, 0.0, 1.0) ** 2 * (3 - 2 * np.clip((T - 5.0) / 4.0, 0, 1))
    tr, road = track_set({1: (f, x, y)}), lanes(2)
    human = simulate(tr, road, 1, HumanLogDriver(tr))
    cv = simulate(tr, road, 1, ConstantVelocityDriver())
    mh, mc = (clm.compute(trace_of(r, road)) for r in (human, cv))
    assert human.steps == FRAMES - 1 and not human.contacts
    assert mh["ade_m"] < 0.5 and mc["ade_m"] > 5.0
    assert abs(mh["progress_ratio"] - 1.0) < 0.01 and mh["lane_changes"] == 1.0
    # the driver reads the log from the current frame: a later start follows the same path
    late = simulate(tr, road, 1, HumanLogDriver(tr), replace(ClosedLoopConfig()), frame0=100)
    assert late.steps == FRAMES - 101
    assert float(np.abs(late.x_m - x[100:]).max()) < 0.5


def test_the_floor_and_the_upper_bound_are_registered_closed_loop_only():
    m = driver_model("oracle")
    assert m.weights_key == "general" and m.predict is None and not m.needs_weights
    assert driver_model("human_log").predict is None            # no open-loop rows
    with pytest.raises(ConfigError, match="weights"):
        make_driver("oracle")
    with pytest.raises(ConfigError, match="log"):
        make_driver("human_log")
    tr = track_set({1: EGO})
    assert isinstance(make_driver("human_log", None, tr), HumanLogDriver)
