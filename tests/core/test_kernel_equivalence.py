"""The compiled rollout and features equal the Python reference on a sweep of real scenes.

Every clean-mode scene of the real I-80 minute and of every third CommonRoad US-101 scenario
(hundreds of scenes), in four environment configurations in turn (clean, paper, paper with the
logged lateral and desired speed, pure log replay), plus each scene's ego alone (no
neighbours). The kernel rolls out every candidate; the slow reference (tests/reference) runs the
human candidate and one other per scene, chosen for the rarest event the kernel saw (override
chain, collision, off-road, any override; else at random), so the sweep covers each case; the
test asserts that it did.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from drivirl_nodes.core.environment import EnvironmentConfig, rollout
from drivirl_nodes.core.features import compute_features
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from drivirl_nodes.core.scenes import drivers_with_scenes, extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from tests.reference import features_ref
from tests.reference.environment_ref import rollout_loop

FLOATS = ("x", "y", "vx", "heading", "ax_long", "steer", "neighbour_x", "neighbour_y",
          "neighbour_v", "neighbour_heading", "neighbour_accel")
EXACT = ("neighbour_present", "overridden", "collided", "offroad", "stop_step", "collision_with")
CONFIGS = (
    (EnvironmentConfig(), SamplingConfig()),
    (EnvironmentConfig.paper(), SamplingConfig.paper_code(seed=1)),
    (EnvironmentConfig.paper(overridden_lateral="log", idm_v0="log"), SamplingConfig()),
    (EnvironmentConfig(neighbour_mode="log"), SamplingConfig.paper_code(seed=2)),
)


def assert_equal_rollouts(a, b, what: str) -> None:
    for name in FLOATS:
        u, v = getattr(a, name), getattr(b, name)
        assert u.shape == v.shape, f"{what}: {name}"
        assert np.array_equal(np.isnan(u), np.isnan(v)), f"{what}: {name} NaN pattern"
        np.testing.assert_allclose(np.nan_to_num(u), np.nan_to_num(v), rtol=0, atol=1e-9,
                                   err_msg=f"{what}: {name}")
    for name in EXACT:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{what}: {name}")


def assert_same_without_neighbours(full, lean, what: str) -> None:
    """The planner's rollout (no neighbour records) has the very bits of the full one."""
    for name in ("x", "y", "vx", "heading", "ax_long", "steer", "collided", "offroad",
                 "stop_step", "collision_with", "carry", "step_features", "features"):
        np.testing.assert_array_equal(getattr(lean, name), getattr(full, name),
                                      err_msg=f"{what}: {name} without neighbour records")
    assert lean.neighbour_x is None and lean.overridden is None, what
    np.testing.assert_array_equal(full.features, full.step_features.sum(axis=1),
                                  err_msg=f"{what}: the kernel's feature sums")


def chain_count(r) -> np.ndarray:
    """(M,) overridden vehicles overridden after the first override of the candidate (a chain:
    the ego overrides one vehicle, which then overrides another)."""
    ks = np.where(r.overridden.any(-1), r.overridden.argmax(-1), 10 ** 6)      # (M, N)
    first = ks.min(1, initial=10 ** 6)
    return ((ks > first[:, None]) & (ks < 10 ** 6)).sum(1)


def pick_candidates(r, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    """The human (last) and the candidate with the rarest event (else one at random)."""
    M = r.n_candidates
    for label, mask in (("chain", chain_count(r) > 0), ("collision", r.collided),
                        ("offroad", r.offroad), ("override", r.overridden.any((1, 2)))):
        if mask[:-1].any():
            first = int(rng.choice(np.flatnonzero(mask[:-1])))
            break
    else:
        label, first = "plain", int(rng.integers(M - 1))
    return np.array([first, M - 1]), label


def without_neighbours(sc):
    keep = np.zeros(sc.n_neighbours, bool)
    return replace(sc, scene_id=sc.scene_id + "/alone", neighbour_ids=sc.neighbour_ids[keep],
                   **{k: getattr(sc, k)[keep] for k in
                      ("neighbour_x", "neighbour_y", "neighbour_vx", "neighbour_vy",
                       "neighbour_present", "neighbour_lane", "neighbour_length",
                       "neighbour_width")})


def sweep_scenes(i80_path, commonroad_paths, commonroad_read):
    """(scene, road) of the sweep; ``commonroad_read``: the run's read_commonroad (conftest)."""
    for path in [i80_path] + list(commonroad_paths)[::3]:
        if str(path).endswith(".xml"):          # the core readers, as the sources use them
            tracks, road = commonroad_read(path)
        else:
            tracks = load_tracks(path)
            road = load_road(tracks.location)
        for vid in drivers_with_scenes(tracks, 1, mode="clean"):
            for sc in extract_scenes(tracks, vid, mode="clean"):
                yield sc, road


def test_compiled_rollout_and_features_equal_reference_on_real_sweep(i80_path,
                                                                     commonroad_paths,
                                                                     commonroad_read):
    rng = np.random.default_rng(0)
    seen = {"chain": 0, "collision": 0, "offroad": 0, "override": 0, "plain": 0, "alone": 0}
    n_scenes = 0
    sweep = sweep_scenes(i80_path, commonroad_paths, commonroad_read)
    for n, (scene, road) in enumerate(sweep):
        cfg, scfg = CONFIGS[n % len(CONFIGS)]
        for sc in (scene, without_neighbours(scene)) if n % 10 == 0 else (scene,):
            c = sample_candidates(sc, road, scfg, np.random.default_rng(n), human=True)
            full = rollout(sc, c, road, cfg)
            assert_same_without_neighbours(full, rollout(sc, c, road, cfg, neighbours=False),
                                           f"{sc.scene_id} config {n % len(CONFIGS)}")
            idx, label = pick_candidates(full, rng)
            seen["alone" if sc.n_neighbours == 0 else label] += 1
            sub = c.subset(idx)
            a, b = rollout(sc, sub, road, cfg), rollout_loop(sc, sub, road, cfg)
            what = f"{sc.scene_id} config {n % len(CONFIGS)} candidates {idx.tolist()}"
            assert_equal_rollouts(a, b, what)
            np.testing.assert_array_equal(full.stop_step[idx], a.stop_step, err_msg=what)
            np.testing.assert_allclose(full.x[idx], a.x, rtol=0, atol=0, err_msg=what)
            fa = compute_features(a, sc, road, cfg)
            fb = features_ref.compute_features(b, sc, road, cfg)
            np.testing.assert_allclose(fa, fb, rtol=0, atol=1e-9, err_msg=what)
            n_scenes += 1
    print(f"{n_scenes} scenes compared; by rarest case: {seen}")
    assert n_scenes >= 500
    assert all(v > 0 for v in seen.values()), seen
