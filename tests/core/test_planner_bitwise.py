"""``core.planner.plan`` (its stages fused into compiled calls) returns the same bits as the
cycle stage by stage through the public stage functions (``tests/reference/planner_staged``):
on real I-80 and CommonRoad planning states (open-loop scenes from the log's step 0, and every
re-plan of closed-loop passes with their running worlds), for the driving planner (IDM+MOBIL
prediction, the safety layer on), its constant-velocity variant and the paper's planner: the
chosen index, tier, allowed set, probabilities, trajectory and every candidate, exactly."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, Reference, simulate
from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.core.planner import DrivingConfig, plan
from drivirl_nodes.core.prediction import Prediction
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig
from drivirl_nodes.core.scenes import drivers_with_scenes, extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from tests.core.test_planner_equivalence import EXT, PAPER
from tests.reference import planner_staged

VARIANTS = {
    "driving": (EXT, DrivingConfig()),
    "constant_velocity": (EXT, DrivingConfig(prediction=Prediction.CONSTANT_VELOCITY)),
    "paper_planner": (PAPER, DrivingConfig.paper()),
}
CANDIDATE_FIELDS = ("target_vx", "target_y", "lateral", "x", "y", "vx", "vy", "ax", "ay",
                    "coeff_x", "coeff_y", "is_human")


def _bits(a) -> bytes:
    a = np.ascontiguousarray(a)
    return str(a.dtype).encode() + a.tobytes()


def _same_bits(a, b, where: str) -> None:
    assert (a.chosen, a.tier) == (b.chosen, b.tier), where
    for name in ("x_m", "y_m", "probabilities", "allowed"):
        assert _bits(getattr(a, name)) == _bits(getattr(b, name)), f"{where}: {name}"
    assert _bits(np.float64(a.probability)) == _bits(np.float64(b.probability)), where
    assert a.desired_speed_mps == b.desired_speed_mps, where
    for name in CANDIDATE_FIELDS:
        assert _bits(getattr(a.candidates, name)) == _bits(getattr(b.candidates, name)), \
            f"{where}: candidates.{name}"


@dataclass
class Checked:
    """A reward driver that plans both ways, asserts the same bits, and drives the choice."""

    weights: object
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
        a = plan(*args, np.random.default_rng(seed), **kw)
        b = planner_staged.plan(*args, np.random.default_rng(seed), **kw)
        _same_bits(a, b, f"{view.scene.scene_id} replan {len(self.tiers)}")
        self.tiers.append(a.tier)
        return Reference(a.x_m, a.y_m, a.chosen, a.probability)


def _longest(tracks, n: int) -> list[int]:
    vids, first = np.unique(tracks.vehicle_id, return_index=True)
    counts = np.diff(np.append(first, len(tracks)))
    return [int(v) for v in vids[np.argsort(-counts, kind="stable")][:n]]


@pytest.fixture(scope="module")
def sources(i80_path, commonroad_paths, commonroad_read):
    t = load_tracks(i80_path)
    return [(t, load_road(t.location))] + [commonroad_read(p) for p in commonroad_paths[:2]]


def test_open_loop_scenes_bit_for_bit(sources):
    n = 0
    for tracks, road in sources:
        for v in drivers_with_scenes(tracks, 1, mode="paper")[:6]:
            for s in extract_scenes(tracks, v, mode="paper")[:2]:
                for name, (w, dcfg) in VARIANTS.items():
                    for scfg in (SamplingConfig(), SamplingConfig.driving()):
                        args = (s, None, road, w, scfg, EnvironmentConfig.driving(), dcfg)
                        kw = {"v_start_mps": float(s.ego_vx[0])}
                        _same_bits(plan(*args, np.random.default_rng(n), **kw),
                                   planner_staged.plan(*args, np.random.default_rng(n), **kw),
                                   f"{s.scene_id} {name}")
                        n += 1
    assert n >= 60


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_closed_loop_replans_bit_for_bit(sources, variant):
    w, dcfg = VARIANTS[variant]
    cfg = ClosedLoopConfig(max_duration_s=20.0)
    tiers = []
    for tracks, road in sources:
        for ego in _longest(tracks, 2):
            for c in (cfg, replace(cfg, selection="sampled", seed=1)):
                drv = Checked(w, dcfg)
                simulate(tracks, road, ego, drv, c)
                tiers += drv.tiers
    assert len(tiers) >= 60
