"""Reward (scales, softmax, weights files) and max-ent IRL (known-reward recovery, fixed weight)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from drivirl_nodes.core.environment import EnvironmentConfig, rollout
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.features import FEATURE_NAMES, compute_features
from drivirl_nodes.core.irl import (
    FeatureBuffer,
    IRLConfig,
    evaluate_weights,
    fit_general,
    fit_maxent,
    fit_personalized,
)
from drivirl_nodes.core.metrics import human_likeness
from drivirl_nodes.core.reward import (
    DEFAULT_FEATURE_NAMES,
    RewardWeights,
    feature_scales_from,
    load_weights,
    normalize,
    probabilities,
    resolve_weights,
    rewards,
    save_weights,
)
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig, sample_candidates
from drivirl_nodes.core.scenes import extract_scenes
from drivirl_nodes.core.tracks import load_tracks

NAMES = DEFAULT_FEATURE_NAMES
K = len(NAMES)
COL = NAMES.index("collision")
# a plausible driver on normalized features: likes speed, dislikes accelerations and risk
THETA_TRUE = np.array([2.5, -1.5, -2.0, -1.0, -3.0, -2.0, -10.0, -1.5])
RAW_SCALE = np.array([800.0, 60.0, 20.0, 400.0, 30.0, 30.0, 1.0, 25.0])


def synthetic_scenes(n_scenes: int, m: int, seed: int, theta: np.ndarray = THETA_TRUE):
    """Raw candidate features, the Boltzmann-chosen human (a copy of the chosen candidate), FDEs.

    Features are random with realistic magnitudes; the human is drawn from exp(theta . f / s),
    s = RAW_SCALE; the FDE of a candidate grows with its feature distance to the chosen one.
    """
    rng = np.random.default_rng(seed)
    F = rng.uniform(0.0, 1.0, (n_scenes, m, K)) * RAW_SCALE
    F[..., COL] = (rng.random((n_scenes, m)) < 0.1).astype(float)
    r = (F / RAW_SCALE) @ theta
    p = np.exp(r - r.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    choice = np.array([rng.choice(m, p=pi) for pi in p])
    Fh = F[np.arange(n_scenes), choice]
    fde = 4.0 * np.linalg.norm((F - Fh[:, None]) / RAW_SCALE, axis=-1) + rng.uniform(0, 0.3, (n_scenes, m))
    fde[np.arange(n_scenes), choice] = rng.uniform(0, 0.3, n_scenes)
    return F, choice, Fh, fde


def buffer_with_human(F, Fh, fde, human_fde=0.5) -> FeatureBuffer:
    """Training buffer as the reference builds it: M candidates + the human entry appended."""
    feats = [np.vstack([f, h[None]]) for f, h in zip(F, Fh)]
    fdes = [np.append(d, human_fde) for d in fde]
    return FeatureBuffer.stack(feats, [f.shape[0] - 1 for f in feats], fdes, NAMES)


def cosine(a, b) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


FREE = np.arange(K) != COL


# ---- reward ---------------------------------------------------------------------------------
def test_feature_scales_max_over_all_entries_eps_and_collision() -> None:
    a = np.array([[1.0, 2, 0, 4, 5, 6, 0, 0], [3.0, 1, 0, 2, 1, 9, 1, 0]])
    b = np.array([[7.0, 0, 0, 1, 1, 1, 0, 0]])
    s = feature_scales_from([a, b], eps=1e-6, feature_names=NAMES)
    np.testing.assert_allclose(s, [7, 2, 1e-6, 4, 5, 9, 1, 1e-6])
    s2 = feature_scales_from(np.concatenate([a, b])[None], feature_names=NAMES)
    np.testing.assert_allclose(s, s2)
    # collision scale is 1 even when no collision happened
    assert feature_scales_from([b], feature_names=NAMES)[COL] == 1.0
    n = normalize(np.concatenate([a, b]), s)
    assert np.all(np.isfinite(n)) and n.max() <= 1.0 + 1e-12


def test_probabilities_logsumexp_stable_with_large_rewards() -> None:
    r = np.array([1000.0, 1001.0, 999.0])
    p = probabilities(r)
    assert np.all(np.isfinite(p)) and p.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(p, probabilities(r - 1000.0))
    assert p[1] == pytest.approx(1.0 / (1.0 + math.exp(-1) + math.exp(-2)))
    huge = probabilities(np.array([[1e6, -1e6, 0.0], [-5e5, -5e5, -5e5]]))
    np.testing.assert_allclose(huge, [[1, 0, 0], [1 / 3, 1 / 3, 1 / 3]])
    # mask: padded entries get exactly 0; temperature flattens
    pm = probabilities(np.array([1.0, 2.0, 50.0]), mask=np.array([True, True, False]))
    assert pm[2] == 0.0 and pm.sum() == pytest.approx(1.0)
    assert probabilities(r, temperature=100.0).max() < p.max()


def test_rewards_normalize_with_weights_object() -> None:
    w = RewardWeights("d", NAMES, THETA_TRUE.copy(), RAW_SCALE.copy())
    F = np.random.default_rng(0).uniform(0, 1, (5, K)) * RAW_SCALE
    np.testing.assert_allclose(rewards(F, w), (F / RAW_SCALE) @ THETA_TRUE)
    np.testing.assert_allclose(rewards(F / RAW_SCALE, THETA_TRUE), (F / RAW_SCALE) @ THETA_TRUE)


# ---- weights files --------------------------------------------------------------------------
def _weights() -> RewardWeights:
    return RewardWeights("317", NAMES, THETA_TRUE.copy(), RAW_SCALE.copy(),
                         {"scenes": np.int64(27), "log_likelihood": np.float64(-2.1)})


def test_weights_yaml_round_trip(tmp_path) -> None:
    p = save_weights(_weights(), tmp_path / "w" / "317.yaml")
    w = load_weights(p)
    assert w.driver_id == "317" and w.feature_names == NAMES
    np.testing.assert_array_equal(w.weights, THETA_TRUE)
    np.testing.assert_array_equal(w.feature_scales, RAW_SCALE)
    assert w.summary == {"scenes": 27, "log_likelihood": -2.1}
    assert load_weights(p, expected_names=NAMES).driver_id == "317"


def _write(tmp_path, doc, name="bad.yaml"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc))
    return p


def _good_doc() -> dict:
    return {"driver_id": "general", "feature_names": list(NAMES), "weights": THETA_TRUE.tolist(),
            "feature_scales": RAW_SCALE.tolist(), "summary": {}}


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("weights"), "weights"),
    (lambda d: d.pop("feature_names"), "feature_names"),
    (lambda d: d.pop("driver_id"), "driver_id"),
    (lambda d: d["feature_names"].__setitem__(0, "sped"), "feature_names"),
    (lambda d: d["feature_names"].__setitem__(1, "speed"), "feature_names"),
    (lambda d: d["weights"].pop(), "weights"),
    (lambda d: d["feature_scales"].append(1.0), "feature_scales"),
    (lambda d: d["weights"].__setitem__(3, float("nan")), "weights[3]"),
    (lambda d: d["feature_scales"].__setitem__(2, float("inf")), "feature_scales[2]"),
    (lambda d: d["feature_scales"].__setitem__(5, 0.0), "feature_scales[5]"),
    (lambda d: d.__setitem__("weights", "1, 2, 3"), "weights"),
    (lambda d: d["weights"].__setitem__(0, "abc"), "weights"),
])
def test_malformed_weights_files_name_file_and_field(tmp_path, mutate, field) -> None:
    doc = _good_doc()
    mutate(doc)
    p = _write(tmp_path, doc)
    with pytest.raises(ConfigError) as ei:
        load_weights(p)
    assert ei.value.field == field and ei.value.path == str(p)
    assert str(p) in str(ei.value)


def test_weights_file_level_errors(tmp_path) -> None:
    with pytest.raises(ConfigError):
        load_weights(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError):
        load_weights(_write(tmp_path, "weights: [1, 2\n"))
    with pytest.raises(ConfigError):
        load_weights(_write(tmp_path, "- just\n- a list\n"))
    doc = _good_doc()
    doc["feature_names"] = doc["feature_names"][:-1]
    doc["weights"] = doc["weights"][:-1]
    doc["feature_scales"] = doc["feature_scales"][:-1]
    p = _write(tmp_path, doc, "ablation.yaml")
    assert load_weights(p).feature_names == NAMES[:-1]          # a subset is a valid file ...
    with pytest.raises(ConfigError) as ei:                      # ... unless all are expected
        load_weights(p, expected_names=NAMES)
    assert "interaction" in str(ei.value) and ei.value.field == "feature_names"


def test_resolve_weights_personalized_then_general(tmp_path) -> None:
    with pytest.raises(ConfigError):
        resolve_weights(tmp_path, "317")
    g = _weights()
    g.driver_id = "general"
    save_weights(g, tmp_path / "general.yaml")
    assert resolve_weights(tmp_path, "317").driver_id == "general"
    save_weights(_weights(), tmp_path / "317.yaml")
    assert resolve_weights(tmp_path, 317).driver_id == "317"
    assert resolve_weights(tmp_path, "9").driver_id == "general"


# ---- feature buffer -------------------------------------------------------------------------
def test_feature_buffer_stack_pad_save_load_concat(tmp_path) -> None:
    rng = np.random.default_rng(0)
    feats = [rng.random((31, K)), rng.random((28, K))]
    fdes = [rng.random(31), rng.random(28)]
    b = FeatureBuffer.stack(feats, [30, 27], fdes, NAMES, scene_ids=["a", "b"])
    assert b.features.shape == (2, 31, K) and b.mask.sum() == 59
    assert not b.mask[1, 28:].any() and np.all(b.features[1, 28:] == 0)
    b.save(tmp_path / "buf.npz")
    c = FeatureBuffer.load(tmp_path / "buf.npz")
    np.testing.assert_array_equal(c.features, b.features)
    np.testing.assert_array_equal(c.mask, b.mask)
    np.testing.assert_array_equal(c.human_index, [30, 27])
    np.testing.assert_array_equal(c.fde, b.fde)
    assert c.feature_names == NAMES and c.scene_ids == ("a", "b")
    small = FeatureBuffer.stack([rng.random((10, K))], [9], [rng.random(10)], NAMES, ["c"])
    both = FeatureBuffer.concatenate([small, b])
    assert both.features.shape == (3, 31, K) and both.mask.sum() == 69
    assert both.scene_ids == ("c", "a", "b")
    assert both.select(np.array([2])).scene_ids == ("b",)
    assert b.select_features(NAMES[:-1]).features.shape == (2, 31, K - 1)


# ---- max-ent IRL ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synthetic():
    train = synthetic_scenes(300, 30, seed=1)
    test = synthetic_scenes(200, 30, seed=2)
    return train, test


def _test_hl(theta_or_weights, test) -> float:
    F, _, _, fde = test
    if isinstance(theta_or_weights, RewardWeights):
        r = rewards(F, theta_or_weights)
    else:
        r = (F / RAW_SCALE) @ theta_or_weights
    return float(np.mean(human_likeness(fde, probabilities(r))))


@pytest.mark.parametrize("include_human", [False, True])
def test_known_reward_recovery_synthetic(synthetic, include_human) -> None:
    (F, _, Fh, fde), test = synthetic
    buf = buffer_with_human(F, Fh, fde)
    cfg = IRLConfig(include_human_in_partition=include_human)
    w, hist = fit_maxent(buf, cfg, driver_id="synthetic")   # its time: bench_irl_fit
    # recovered direction of the reward (collision is fixed, compare the free weights)
    theta_raw = w.weights / w.feature_scales * RAW_SCALE      # back on the generator's scale
    cos = cosine(theta_raw[FREE], THETA_TRUE[FREE])
    assert cos >= 0.9, (cos, w.weights)
    # the learned policy is as human-like on unseen scenes as the true reward (within 10 %)
    hl_true, hl_learned = _test_hl(THETA_TRUE, test), _test_hl(w, test)
    assert hl_learned <= 1.10 * hl_true, (hl_learned, hl_true)
    # ... and clearly better than a reward that ignores the driver (can fail)
    hl_uniform = float(np.mean(human_likeness(test[3], np.ones(test[3].shape))))
    assert hl_learned < 0.9 * hl_uniform
    # training progressed: likelihood up, feature difference down
    ll = hist["log_likelihood"]
    assert ll[-1] > ll[0] + 0.1 and hist["final"]["log_likelihood"] >= ll[-1] - 1e-6
    assert hist["feature_difference"][-1] < 0.5 * hist["feature_difference"][0]
    assert hist["theta"].shape == (cfg.epochs, K)
    assert np.isfinite(hist["human_likeness"]).all()


def test_collision_weight_stays_exactly_fixed(synthetic) -> None:
    (F, _, Fh, fde), _ = synthetic
    buf = buffer_with_human(F[:50], Fh[:50], fde[:50])
    w, hist = fit_maxent(buf, IRLConfig(epochs=50))
    assert w.weights[COL] == -10.0
    assert np.all(hist["theta"][:, COL] == -10.0)
    assert w.feature_scales[COL] == 1.0
    w2, _ = fit_maxent(buf, IRLConfig(epochs=50, fixed={"collision": -3.0, "speed": 1.0}))
    assert w2.weights[COL] == -3.0 and w2.weights[0] == 1.0
    w3, _ = fit_maxent(buf, IRLConfig(epochs=50, fixed={}))
    assert w3.weights[COL] != -10.0


def test_fit_seeded_deterministic_and_mean_gradient(synthetic) -> None:
    (F, _, Fh, fde), _ = synthetic
    buf = buffer_with_human(F[:80], Fh[:80], fde[:80])
    a, ha = fit_maxent(buf, IRLConfig(epochs=30, seed=4))
    b, _ = fit_maxent(buf, IRLConfig(epochs=30, seed=4))
    c, hc = fit_maxent(buf, IRLConfig(epochs=30, seed=5))
    np.testing.assert_array_equal(a.weights, b.weights)
    assert not np.array_equal(ha["theta"][0], hc["theta"][0])
    m, hm = fit_maxent(buf, IRLConfig(gradient="mean"))
    assert cosine((m.weights / m.feature_scales * RAW_SCALE)[FREE], THETA_TRUE[FREE]) >= 0.85
    with pytest.raises(ValueError):
        fit_maxent(buf, IRLConfig(gradient="median"))


def test_fit_with_all_zero_feature_is_finite(synthetic) -> None:
    (F, _, Fh, fde), _ = synthetic
    F0, Fh0 = F[:60].copy(), Fh[:60].copy()
    F0[..., NAMES.index("interaction")] = 0.0             # w/o reactive response (method §11.1)
    Fh0[..., NAMES.index("interaction")] = 0.0
    w, hist = fit_maxent(buffer_with_human(F0, Fh0, fde[:60]), IRLConfig())
    assert np.all(np.isfinite(w.weights)) and np.all(np.isfinite(hist["log_likelihood"]))
    assert w.feature_scales[NAMES.index("interaction")] == pytest.approx(1e-6)


def test_fit_personalized_and_general(synthetic, tmp_path) -> None:
    (F, _, Fh, fde), test = synthetic
    # a second driver who does not mind accelerations but hates risk
    theta_b = np.array([1.0, 0.5, 0.0, 0.0, -6.0, -4.0, -10.0, 0.0])
    Fb, _, Fhb, fdeb = synthetic_scenes(300, 30, seed=7, theta=theta_b)
    bufs = {"a": buffer_with_human(F, Fh, fde), "b": buffer_with_human(Fb, Fhb, fdeb)}
    res = fit_personalized(bufs, IRLConfig())
    assert set(res) == {"a", "b"} and res["b"][0].driver_id == "b"
    wa, wb = res["a"][0], res["b"][0]
    ta = wa.weights / wa.feature_scales * RAW_SCALE
    tb = wb.weights / wb.feature_scales * RAW_SCALE
    assert cosine(ta[FREE], THETA_TRUE[FREE]) > cosine(tb[FREE], THETA_TRUE[FREE])
    assert cosine(tb[FREE], theta_b[FREE]) >= 0.9
    g, hg = fit_general(bufs, IRLConfig())
    assert g.driver_id == "general" and g.summary["scenes"] == 600
    # personalized beats general on its own driver's likelihood
    assert res["a"][1]["final"]["log_likelihood"] > \
        evaluate_weights(bufs["a"], g, include_human=True)["log_likelihood"].mean()
    # the learned weights survive the YAML round trip with identical probabilities
    p = save_weights(g, tmp_path / "general.yaml")
    g2 = load_weights(p)
    e1 = evaluate_weights(bufs["a"], g)
    e2 = evaluate_weights(bufs["a"], g2)
    np.testing.assert_allclose(e1["probabilities"], e2["probabilities"])
    assert e1["human_likeness"].shape == (300,)


# ---- known-reward recovery on real-context candidates (I-80 scenes) -------------------------
@pytest.fixture(scope="module")
def i80_context(i80_path):
    """Features of candidates rolled out in real I-80 scenes, and each rollout's end point."""


    tracks = load_tracks(i80_path)
    road = load_road(Path(__file__).resolve().parents[2] / "config" / "roads" / "i-80.yaml")
    counts = sorted(((len(tracks.rows_of(v)), int(v)) for v in tracks.vehicle_ids()),
                    reverse=True)
    drivers = [v for _, v in counts[:16]]
    scenes = [s for v in drivers for s in extract_scenes(tracks, v, mode="paper", n_paper=8)]
    env = EnvironmentConfig()
    feats, ends = [], []
    for s in scenes:                      # the buffer is built once per scene set
        cands = sample_candidates(s, road, SamplingConfig())
        ro = rollout(s, cands, road, env)
        feats.append(compute_features(ro, s, road, env))
        m = np.arange(len(cands))
        ends.append(np.c_[ro.x[m, ro.stop_step], ro.y[m, ro.stop_step]])
    return tuple(FEATURE_NAMES), scenes, feats, ends


@pytest.mark.parametrize("include_human", [False, True])
def test_known_reward_recovery_real_context(i80_context, include_human) -> None:
    names, scenes, feats, ends = i80_context
    assert names == NAMES and len(scenes) >= 60
    assert all(np.all(np.isfinite(f)) for f in feats)
    col = names.index("collision")
    free = np.arange(len(names)) != col
    scales_true = feature_scales_from(feats, feature_names=names)
    theta = np.array([3.0, -1.0, -2.0, -1.0, -2.0, -1.5, -10.0, -1.0])
    rng = np.random.default_rng(0)
    human, fdes = [], []
    for f, e in zip(feats, ends):        # the synthetic driver picks by the Boltzmann policy
        j = int(rng.choice(f.shape[0], p=probabilities(normalize(f, scales_true) @ theta)))
        human.append(j)
        fdes.append(np.hypot(*(e - e[j]).T))   # FDE against the chosen rollout's end point
    n_train = int(0.7 * len(scenes))           # scenes are in driver order: disjoint drivers
    train = FeatureBuffer.stack([np.vstack([feats[i], feats[i][human[i]]]) for i in range(n_train)],
                                [feats[i].shape[0] for i in range(n_train)],
                                [np.append(fdes[i], 0.0) for i in range(n_train)], names)
    test_ix = range(n_train, len(scenes))
    test = FeatureBuffer.stack([feats[i] for i in test_ix], [-1] * len(test_ix),
                               [fdes[i] for i in test_ix], names)
    w, hist = fit_maxent(train, IRLConfig(include_human_in_partition=include_human))
    assert w.weights[col] == -10.0
    th = w.weights * scales_true / w.feature_scales           # on the generator's normalization
    cos = cosine(th[free], theta[free])
    assert cos >= 0.9, (cos, th)
    hl = float(np.mean(evaluate_weights(test, w)["human_likeness"]))
    hl_true = float(np.mean(evaluate_weights(test, RewardWeights("true", names, theta,
                                                                  scales_true))["human_likeness"]))
    hl_uniform = float(np.mean(human_likeness(test.fde, np.ones(test.fde.shape), mask=test.mask)))
    assert hl <= 1.10 * hl_true, (hl, hl_true)
    assert hl < 0.8 * hl_uniform
    assert hist["log_likelihood"][-1] > hist["log_likelihood"][0]
