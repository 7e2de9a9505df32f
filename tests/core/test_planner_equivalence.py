"""The optimised planning cycle (``core.planner.plan``) chooses exactly what the straightforward
one (``tests/reference/planner_ref.py``) chooses: on real I-80 planning states (open-loop paper
scenes from the log's step 0, and every re-plan of closed-loop passes, with their running
worlds), for the driving planner and its variants, the same candidate index, safety tier and
allowed set, the same trajectory to 1e-9 and the same probabilities."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, ClosedLoopSim, Reference
from drivirl_nodes.core.environment import (
    EnvironmentConfig,
    WorldStart,
    constant_velocity_scene,
    rollout,
)
from drivirl_nodes.core.features import DRIVING_FEATURE_NAMES, FEATURE_NAMES, lane_flow_speed
from drivirl_nodes.core.planner import DrivingConfig, plan
from drivirl_nodes.core.prediction import Prediction, predicted_scene
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.safety import FALLBACK_TIER, SafetyConfig
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from drivirl_nodes.core.scenes import drivers_with_scenes, extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.core.traits import gap_limited_speed
from tests.core.test_closed_loop import lanes
from tests.core.test_safety_unavoidable import _drifting_in_from_behind
from tests.reference import planner_ref

# general-like signs and scales of the order of the fitted ones (the choice, not the weights,
# is under test; a strong speed-shortfall term makes the extended features decide; the
# positive jerk weight, as fitted on all the data, is clipped by the driving planner)
EXT = RewardWeights("hand", DRIVING_FEATURE_NAMES,
                    np.array([5.6, -0.8, -8.0, 4.7, -2.6, 1.3, -10.0, -3.7, -4.4, -1.6, -2.4,
                              -8.1]),
                    np.array([680, 57, 72, 127, 17, 8, 1, 231, 379, 11, 254, 21], float))
PAPER = RewardWeights("hand8", FEATURE_NAMES, EXT.weights[:8].copy(),
                      EXT.feature_scales[:8].copy())
VARIANTS = {
    "driving": (EXT, DrivingConfig()),
    "constant_velocity": (EXT, DrivingConfig(prediction=Prediction.CONSTANT_VELOCITY)),
    "safety_off": (EXT, DrivingConfig(safety=SafetyConfig(mode="off"))),
    "range_30m": (EXT, DrivingConfig(prediction_range_m=30.0)),
    "paper_features": (PAPER, DrivingConfig()),
    "paper_planner": (PAPER, DrivingConfig.paper()),
}


@pytest.fixture(scope="module")
def i80(i80_path):
    t = load_tracks(i80_path)
    return t, load_road(t.location)


def _same(a, b, where: str) -> None:
    assert (a.chosen, a.tier) == (b.chosen, b.tier), where
    np.testing.assert_allclose(a.x_m, b.x_m, rtol=0, atol=1e-9, err_msg=where)
    np.testing.assert_allclose(a.y_m, b.y_m, rtol=0, atol=1e-9, err_msg=where)
    np.testing.assert_array_equal(a.allowed, b.allowed, err_msg=where)
    np.testing.assert_allclose(a.probabilities, b.probabilities, rtol=0, atol=1e-12,
                               err_msg=where)
    assert a.desired_speed_mps == b.desired_speed_mps, where
    assert len(a.candidates) == len(b.candidates), where
    for n in ("x", "y", "vx", "vy", "ax", "ay", "target_vx", "target_y"):
        np.testing.assert_allclose(getattr(a.candidates, n), getattr(b.candidates, n), rtol=0,
                                   atol=1e-9, err_msg=f"{where}: candidates.{n}")


def _both(args, kw, seed: int, where: str):
    new = plan(*args, np.random.default_rng(seed), **kw)
    ref = planner_ref.plan(*args, np.random.default_rng(seed), **kw)
    _same(new, ref, where)
    return new


def test_open_loop_real_scenes(i80):
    tracks, road = i80
    drivers = drivers_with_scenes(tracks, 1, mode="paper")[:12]
    scenes = [s for v in drivers for s in extract_scenes(tracks, v, mode="paper")[:3]]
    assert len(scenes) >= 20
    cfg = ClosedLoopConfig()
    n = 0
    for i, s in enumerate(scenes):
        for name, (w, dcfg) in VARIANTS.items():
            for sampled in (False, True):
                _both((s, None, road, w, cfg.sampling, cfg.environment, dcfg),
                      {"v_start_mps": float(s.ego_vx[0]), "sampled": sampled}, i,
                      f"{s.scene_id} {name} sampled={sampled}")
                n += 1
    assert n == len(scenes) * len(VARIANTS) * 2


@dataclass
class Checked:
    """A reward driver that plans with both implementations, asserts they agree, and drives
    the optimised one's choice."""

    weights: RewardWeights
    driving: DrivingConfig
    name: str = "checked"
    tiers: list = field(default_factory=list)

    def reference(self, view, rng) -> Reference:
        cfg = view.config
        args = (view.scene, view.start, view.road, self.weights, cfg.sampling,
                cfg.environment, self.driving)
        seed = int(rng.integers(2 ** 31))
        kw = {"v_start_mps": view.v_start_mps, "temperature": cfg.temperature,
              "sampled": cfg.selection == "sampled",
              "desired_speed_mps": view.desired_speed_mps, "headway_s": view.headway_s}
        p = _both(args, kw, seed, f"{view.scene.scene_id} t={len(self.tiers)}")
        self.tiers.append(p.tier)
        return Reference(p.x_m, p.y_m, p.chosen, p.probability)


@pytest.mark.parametrize("variant", ["driving", "constant_velocity", "paper_planner"])
def test_closed_loop_replans(i80, variant):
    tracks, road = i80
    vids, first = np.unique(tracks.vehicle_id, return_index=True)
    counts = np.diff(np.append(first, len(tracks)))
    egos = [int(v) for v in vids[np.argsort(-counts, kind="stable")][:3]]
    w, dcfg = VARIANTS[variant]
    cfg = ClosedLoopConfig(max_duration_s=30.0)
    total = 0
    for ego in egos:
        for c in (cfg, replace(cfg, selection="sampled", seed=1)):
            drv = Checked(w, dcfg)
            sim = ClosedLoopSim(tracks, road, ego, c, driver=drv.name)
            rng = np.random.default_rng(ego)
            while not sim.done:
                sim.advance(drv.reference(sim.view(), rng))
            total += len(drv.tiers)
    assert total >= 60


def test_hand_made_scenes_cover_every_tier_and_branch():
    """The branches real passes rarely take: the fallback (a stopped vehicle 3 m ahead), the
    best-deficit tier (a leader 5.5 m ahead at the same speed), the tier the closed loop's
    rule decides (a vehicle drifting in from behind in the next lane), a leader observed
    braking (the braking bound), a neighbour drifting sideways, no neighbour at all, and
    overridden vehicles carried over from a running world."""
    road = lanes(3)
    w = 3.6576
    stuck = constant_velocity_scene((100.0, 0.0, 20.0), [(107.5, 0.0, 0.0)], steps=50)
    braking = constant_velocity_scene((100.0, 0.0, 15.0), [(125.0, 0.0, 15.0),
                                                           (90.0, -w, 18.0)], steps=50)
    braking = replace(braking, neighbour_ax0=np.array([-4.0, 0.0]))
    drifting = constant_velocity_scene((100.0, 0.0, 15.0), [(115.0, -w, 15.0),
                                                            (80.0, 0.0, 17.0)], steps=50)
    vy = drifting.neighbour_vy.copy()
    vy[0] = 0.6
    drifting = replace(drifting, neighbour_vy=vy)
    empty = constant_velocity_scene((100.0, 0.0, 15.0), [], steps=50)
    close = constant_velocity_scene((100.0, 0.0, 15.0), [(110.0, 0.0, 15.0)], steps=50)
    n = 2
    start = WorldStart(100.0, 0.0, 0.0, 15.0, np.array([True, False]), np.array([88.0, 0.0]),
                       np.array([0.0, 0.0]), np.array([16.0, 0.0]), np.array([0.01, 0.0]),
                       np.array([-0.5, 0.0]), np.array([16.0, 0.0]), np.zeros(n),
                       np.full(n, 2.8), np.zeros(n), np.full(n, 2.8))
    tiers = set()
    for sc, st in ((stuck, None), (close, None), (braking, None), (drifting, None),
                   (empty, None), (braking, start), (_drifting_in_from_behind(), None)):
        for name, (wt, dcfg) in VARIANTS.items():
            for v_start in (float(sc.ego_vx[0]), 2.0):
                p = _both((sc, st, road, wt, SamplingConfig.clean(), EnvironmentConfig.driving(),
                           dcfg), {"v_start_mps": v_start}, 0, f"{sc.scene_id} {name}")
                tiers.add(p.tier)
    assert tiers == {0, 1, 2, FALLBACK_TIER}


def test_gap_limited_speed_equals_its_numpy_form(i80):
    """traits.gap_limited_speed (compiled) == the (M, N, S+1) NumPy form, bit for bit, on the
    rollouts of real scenes (raw log windows with absent vehicles, and predicted scenes)."""
    tracks, road = i80
    drivers = drivers_with_scenes(tracks, 1, mode="paper")[:8]
    n = 0
    for v in drivers:
        for s in extract_scenes(tracks, v, mode="paper")[:2]:
            for sc in (s, predicted_scene(s, None, road)[0]):
                ro = rollout(sc, sample_candidates(s, road, SamplingConfig()), road,
                             EnvironmentConfig.driving(), neighbours=False)
                for h in (0.8, 1.5):
                    a = gap_limited_speed(ro.x, ro.y, sc, h)
                    b = planner_ref.gap_limited_speed(ro.x, ro.y, sc, h)
                    np.testing.assert_array_equal(a, b)
                    n += int(np.isfinite(a).sum())
    assert n > 1000


def test_lane_flow_speed_equals_its_numpy_form(i80):
    """features.lane_flow_speed (one compiled call) == the NumPy masks and np.median of
    tests/reference, bit for bit, in the ego's lane and on the whole road, on raw log windows
    (absent vehicles, NaN) and predicted scenes; the sweep meets scenes with and without
    vehicles to take the median of."""
    tracks, road = i80
    counts = set()
    n = 0
    for v in drivers_with_scenes(tracks, 1, mode="paper")[:10]:
        for s in extract_scenes(tracks, v, mode="paper")[:3]:
            for sc in (s, predicted_scene(s, None, road)[0]):
                for road_flow in (False, True):
                    a = lane_flow_speed(sc, road, road_flow=road_flow)
                    b = planner_ref.lane_flow_speed(sc, road, road_flow=road_flow)
                    assert a == b or (np.isnan(a) and np.isnan(b)), (sc.scene_id, road_flow)
                    counts.add("nan" if np.isnan(a) else "value")
                    n += 1
    assert n >= 80 and counts == {"nan", "value"}


def test_predicted_scene_equals_its_numpy_form_bit_for_bit(i80):
    """core.prediction.predicted_scene (its two compiled calls) == the NumPy form of
    tests/reference, bit for bit, for IDM+MOBIL and constant velocity: on open-loop paper
    scenes and on closed-loop planning views (running worlds with overridden vehicles, observed
    accelerations); the sweep meets neighbours observed braking and drifting sideways."""
    tracks, road = i80
    views = [(s, None) for v in drivers_with_scenes(tracks, 1, mode="paper")[:10]
             for s in extract_scenes(tracks, v, mode="paper")[:2]]
    vids, first = np.unique(tracks.vehicle_id, return_index=True)
    counts = np.diff(np.append(first, len(tracks)))
    for ego in [int(v) for v in vids[np.argsort(-counts, kind="stable")][:2]]:
        sim = ClosedLoopSim(tracks, road, ego, ClosedLoopConfig(max_duration_s=20.0),
                            driver="cv")
        while not sim.done:
            view = sim.view()
            views.append((view.scene, view.start))
            s = view.scene
            t = np.arange(s.steps + 1) * s.dt_s
            # at half its speed: the followers it holds up are overridden in the world
            sim.advance(Reference(s.ego_x[0] + 0.5 * s.ego_vx[0] * t,
                                  np.full(t.size, s.ego_y[0])))
    seen = {"braking": 0, "drifting": 0, "overridden": 0}
    for scene, start in views:
        for prediction in (Prediction.IDM_MOBIL, Prediction.CONSTANT_VELOCITY):
            a, a_start = predicted_scene(scene, start, road, prediction)
            b, b_start = planner_ref.predicted_scene(scene, start, road, prediction)
            for name in ("neighbour_ids", "neighbour_x", "neighbour_y", "neighbour_vx",
                         "neighbour_vy", "neighbour_present", "neighbour_length",
                         "neighbour_width", "neighbour_ax0"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name),
                                              err_msg=f"{scene.scene_id} {prediction} {name}")
            for name in ("overridden", "x_m", "v_mps", "accel_mps2", "band_centre_m"):
                np.testing.assert_array_equal(getattr(a_start, name), getattr(b_start, name))
        seen["braking"] += int((a.neighbour_ax0 < -0.5).sum())
        seen["drifting"] += int((np.abs(scene.neighbour_vy[:, 0]) > 0.3).sum())
        seen["overridden"] += 0 if start is None else int(np.sum(start.overridden))
    assert len(views) >= 40 and all(v > 0 for v in seen.values()), (len(views), seen)
