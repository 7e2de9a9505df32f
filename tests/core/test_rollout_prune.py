"""The rollout's neighbour prune (``neighbour_kernels.relevant_neighbours``: per candidate only
the neighbours that can touch the ego, enter its risks or be reached by the override chain are
checked, and only those and their possible leaders move) changes no result, on the scenes the
driving planner rolls out in: real I-80 planning states predicted by IDM+MOBIL and by constant
velocity, with the sampled and the driving candidates. The rollout without neighbour records
(the prune with the standing-still shortcut) has the very bits of the one with records (every
neighbour moves), and both equal the Python loop reference (``tests/reference``) on the
candidates with the rarest events; the sweep asserts that the prune did leave neighbours out
and that overrides happened among the kept ones."""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core.driving_candidates import DrivingCandidatesConfig, propose
from drivirl_nodes.core.environment import EnvironmentConfig, rollout
from drivirl_nodes.core.neighbour_kernels import (
    log_arrays,
    neighbour_ranges,
    relevant_neighbours,
)
from drivirl_nodes.core.prediction import Prediction, predicted_scene
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig
from drivirl_nodes.core.scenes import drivers_with_scenes, extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from tests.core.test_kernel_equivalence import (
    assert_equal_rollouts,
    assert_same_without_neighbours,
    pick_candidates,
)
from tests.reference.environment_ref import rollout_loop


def kept_counts(scene, road, ro, cfg: EnvironmentConfig) -> np.ndarray:
    """(M,) how many neighbours the prune keeps moving for each candidate (from the ego's
    executed states: the kernel reads them before any stop, so this is a lower bound)."""
    S1, N = ro.steps + 1, scene.n_neighbours
    f64 = lambda a: np.ascontiguousarray(a[:, :S1], np.float64)  # noqa: E731
    lp, log = np.empty((S1, N), np.bool_), np.empty((6, S1, N))
    log_arrays(S1 - 1, np.ascontiguousarray(scene.neighbour_present[:, :S1], np.bool_),
               f64(scene.neighbour_x), f64(scene.neighbour_y), f64(scene.neighbour_vx),
               f64(scene.neighbour_vy), road.lane_table, road.kernel_shape[0],
               float(cfg.lane_margin_m), lp, log)
    rel = np.empty((5, N))
    neighbour_ranges(lp, log, rel)
    E = np.zeros((8, ro.n_candidates, S1))
    E[1], E[3] = ro.y, ro.heading
    sizes = np.stack([scene.neighbour_length, scene.neighbour_width, np.zeros(N)])
    out = np.empty(ro.n_candidates, np.int64)
    active, chain = np.empty(N, np.bool_), np.empty(N, np.int64)
    keep, live = np.empty(N, np.bool_), np.empty(N, np.int64)
    for m in range(ro.n_candidates):
        n = relevant_neighbours(m, E, rel, sizes, float(ro.ego_length), float(ro.ego_width),
                                float(cfg.box_scale), active, chain, keep, live)
        out[m] = N if n < 0 else n
    return out


def test_prune_changes_nothing_on_predicted_scenes(i80_path):
    tracks = load_tracks(i80_path)
    road = load_road(tracks.location)
    # the clean controller: the Python reference has no driving look-ahead (the prune does
    # not read the controller)
    cfg, scfg = EnvironmentConfig(), SamplingConfig.driving()
    rng = np.random.default_rng(21)
    n_scenes = n_left_out = n_kept_overridden = 0
    for v in drivers_with_scenes(tracks, 1, mode="clean")[::3]:
        for scene in extract_scenes(tracks, v, mode="clean")[:2]:
            for prediction in (Prediction.IDM_MOBIL, Prediction.CONSTANT_VELOCITY):
                pred, _ = predicted_scene(scene, None, road, prediction)
                if pred.n_neighbours == 0:
                    continue
                c = propose(scene, pred, road, scfg, rng, float(scene.ego_vx[0]) + 2.0,
                            DrivingCandidatesConfig())
                full = rollout(pred, c, road, cfg)
                what = f"{pred.scene_id} ({prediction.value})"
                assert_same_without_neighbours(
                    full, rollout(pred, c, road, cfg, neighbours=False), what)
                idx, _ = pick_candidates(full, rng)
                sub = c.subset(idx)
                assert_equal_rollouts(rollout(pred, sub, road, cfg),
                                      rollout_loop(pred, sub, road, cfg), what)
                kept = kept_counts(pred, road, full, cfg)
                n_left_out += int((kept < pred.n_neighbours).sum())
                n_kept_overridden += int(full.overridden.any((1, 2)).sum())
                n_scenes += 1
    print(f"{n_scenes} predicted scenes; candidates with neighbours left out: {n_left_out}; "
          f"with an override: {n_kept_overridden}")
    assert n_scenes >= 20
    assert n_left_out > 0 and n_kept_overridden > 0
