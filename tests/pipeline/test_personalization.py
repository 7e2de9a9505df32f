"""Shrinkage personalization: the prior's limits, the strength's cross-validation, and the
protocol CLI end to end on a raw-format NGSIM file (data note from the data actually used)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from drivirl_nodes.core import synthetic
from drivirl_nodes.core.irl import IRLConfig, Optimizer, fit_maxent
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.pipeline import personalization as PZ
from drivirl_nodes.pipeline import protocol_cli
from tests.core.test_reward_irl import THETA_TRUE, buffer_with_human, synthetic_scenes

EXACT = IRLConfig(optimizer=Optimizer.LBFGS)
# a driver unlike the population: loves speed, ignores accelerations and risk
THETA_OTHER = np.array([6.0, 0.0, 0.0, 0.0, 0.0, 0.0, -10.0, 0.0])


def _drivers(n_drivers: int, n_scenes: int, theta: np.ndarray, seed: int) -> dict:
    out = {}
    for d in range(n_drivers):
        F, _, Fh, fde = synthetic_scenes(n_scenes, 30, seed=seed + d, theta=theta)
        out[f"d{d}"] = buffer_with_human(F, Fh, fde)
    return out


@pytest.fixture(scope="module")
def population():
    """The general model: 300 scenes of the population's reward."""
    F, _, Fh, fde = synthetic_scenes(300, 30, seed=11)
    return fit_maxent(buffer_with_human(F, Fh, fde), EXACT)[0]


def test_no_scenes_gives_the_general_weights(population) -> None:
    empty = _drivers(1, 3, THETA_TRUE, 0)["d0"].select(np.zeros(0, int))
    w, _ = PZ.shrunk_fit(empty, population, 1.0, EXACT, "x")
    np.testing.assert_array_equal(w.weights, population.weights)
    assert w.driver_id == "x" and w.summary["scenes"] == 0


def test_shrinkage_fades_with_the_number_of_scenes(population) -> None:
    """One strength: 3 scenes stay near the general weights, 200 scenes move to the driver's
    (fraction of the way from the plain fit back to the general weights)."""
    g = population.weights

    def pulled_back(n: int, seed: int) -> float:
        buf = _drivers(1, n, THETA_OTHER, seed)["d0"]
        plain = fit_maxent(buf, EXACT, scales=population.feature_scales)[0].weights
        shrunk = PZ.shrunk_fit(buf, population, 1.0, EXACT, "a")[0].weights
        return float(np.linalg.norm(shrunk - plain) / np.linalg.norm(plain - g))

    few, many = pulled_back(3, 40), pulled_back(200, 50)
    assert few > 0.8 and many < 0.5 * few, (few, many)


def test_cv_strength_large_for_population_drivers_small_for_distinct_ones(population) -> None:
    cfg = PZ.ShrinkageConfig(max_folds=3)
    alike = _drivers(6, 4, THETA_TRUE, 100)       # few scenes, the population's reward
    choice = PZ.choose_strength(alike, dict.fromkeys(alike, population), EXACT, cfg)
    assert choice.strength >= 1.0, choice
    distinct = _drivers(4, 60, THETA_OTHER, 200)  # many scenes, a different reward
    choice2 = PZ.choose_strength(distinct, dict.fromkeys(distinct, population), EXACT, cfg)
    assert choice2.strength <= 0.3, choice2
    assert choice2.n_drivers == 4 and choice2.n_folds == 12
    assert len(choice2.cv_human_likeness_m) == len(cfg.strengths)


def test_cv_priors_leave_the_drivers_group_out(population) -> None:
    drivers = _drivers(4, 5, THETA_TRUE, 300)
    seen = []

    def fit(bufs):
        seen.append(sum(b.n_scenes for b in bufs))
        return population

    pri, prec = PZ.cv_priors(drivers, list(drivers.values()), list(drivers), fit, n_groups=2)
    assert set(pri) == set(drivers) and seen == [10, 10]     # each prior without 2 drivers
    assert prec == {}                                        # isotropic: no precisions


def test_config_validated() -> None:
    with pytest.raises(ValueError):
        PZ.ShrinkageConfig(strengths=(-1.0,))
    assert PZ.ShrinkageConfig(strengths=(3, 1)).strengths == (1.0, 3.0)


def test_protocol_cli_on_a_raw_ngsim_file(tmp_path, capsys) -> None:
    """A raw-format file (written by the synthetic generator, neutral name) with --location:
    runs end to end; the data note names that file, its vehicles and its time span."""
    raw = tmp_path / "my_trajectories.txt"
    shutil.copy(synthetic.default_source(tmp_path / "gen", seed=3, duration_s=40.0), raw)
    tracks = load_tracks(raw, location="us-101")
    rc = protocol_cli.cli(["--source", str(raw), "--location", "us-101", "--mode", "clean",
                "--max-drivers", "4", "--variants", "proposed", "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "my_trajectories.txt" in out and f"{len(tracks.vehicle_ids())} vehicles" in out
    t = tracks.t0_s + tracks.frame * tracks.dt_s
    assert f"{t.max() - t.min():.1f} s of data" in out
    assert "personalized (shrunk)" in out and "Learning curve" in out
    assert "I-80" not in out and "CommonRoad" not in out     # no fixed text about other data
    assert (tmp_path / "o" / "tables.md").exists()
    rc = protocol_cli.cli(["--source", str(tmp_path / "missing.txt"), "--location", "us-101"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1


# ---- hierarchical prior: per-feature population variances by empirical Bayes -------------
SPEED = 0


def _spread_drivers(n_drivers: int, n_scenes: int, sd_speed: float, seed: int) -> dict:
    """Drivers who differ from THETA_TRUE along the speed weight only (sd ``sd_speed``)."""
    rng = np.random.default_rng(seed)
    out = {}
    for d in range(n_drivers):
        theta = THETA_TRUE.copy()
        theta[SPEED] += rng.normal(0.0, sd_speed)
        F, _, Fh, fde = synthetic_scenes(n_scenes, 30, seed=seed + 17 * d, theta=theta)
        out[f"d{d:02d}"] = buffer_with_human(F, Fh, fde)
    return out


def test_population_variance_finds_the_feature_drivers_differ_along(population) -> None:
    """Drivers spread along the speed weight (sd 3 on normalized features), nowhere else: the
    EB spread of speed is large, the others are at or near 0 (within their noise)."""
    drivers = _spread_drivers(16, 40, 3.0, 500)
    tau2 = PZ.spread_of(drivers, sorted(drivers), population, EXACT)
    col = list(population.feature_names).index("collision")
    assert np.isnan(tau2[col])                                  # fixed weight: not estimated
    others = np.delete(np.sqrt(tau2), [SPEED, col])
    assert np.sqrt(tau2[SPEED]) > 1.5, tau2
    assert np.all(others < 0.5 * np.sqrt(tau2[SPEED])), tau2


def test_population_variance_zero_when_drivers_are_alike(population) -> None:
    """Drivers with the population's reward: no spread beyond the sampling noise (method of
    moments clipped at 0 for most features, and small for all)."""
    drivers = _spread_drivers(12, 40, 0.0, 600)
    sd = np.sqrt(PZ.spread_of(drivers, sorted(drivers), population, EXACT))
    sd = sd[np.isfinite(sd)]
    assert np.sum(sd == 0.0) >= len(sd) // 2 and np.all(sd < 1.0), sd


def test_hierarchical_shrinkage_moves_along_the_spread_feature_only(population) -> None:
    """With the EB precisions a driver keeps their own speed weight (large spread) and stays
    near the general weights where drivers do not differ."""
    drivers = _spread_drivers(16, 40, 3.0, 700)
    cfg = PZ.ShrinkageConfig(max_folds=3, strengths=(1.0,), prior="hierarchical")
    fits, choice = PZ.shrink_drivers(drivers, list(drivers.values()), list(drivers), population,
                                     lambda b: population, EXACT, cfg)
    prec = np.asarray(choice.precision)
    assert prec[SPEED] < 0.2 * np.median(np.delete(prec, [SPEED, 6])), prec
    g = population.weights
    for key, buf in drivers.items():
        own, _ = PZ.own_estimate(buf, population, EXACT)
        w = fits[key].weights
        # speed: most of the way to the driver's own weight; elsewhere pulled towards general
        assert abs(w[SPEED] - own[SPEED]) < 0.5 * abs(own[SPEED] - g[SPEED]) + 0.3, (key, w, own)
        rest = [k for k in range(len(g)) if k not in (SPEED, 6)]
        assert np.linalg.norm(w[rest] - g[rest]) < np.linalg.norm(own[rest] - g[rest]), key


def test_precision_caps_and_fixed_weights() -> None:
    tau2 = np.array([0.0, 1.0, np.nan, 4.0])
    p = PZ.hierarchical_precision(tau2, EXACT)
    np.testing.assert_allclose(p, [PZ.MAX_FEATURE_STRENGTH, 0.5, 0.0, 0.125])


def test_paper_selection_grid_on_training_likelihood() -> None:
    """The paper's grid (27 points), scored on the training demos of at most 10 drivers; the
    choice is the grid's maximum, and more epochs / a larger rate never lose on training LL
    here (the criterion rewards fitting the training data, as in the paper)."""
    drivers = _drivers(12, 8, THETA_TRUE, 900)
    sel = PZ.select_adam(drivers, IRLConfig())
    assert len(sel.grid) == 27 and len(sel.drivers) == 10
    assert sel.drivers == tuple(sorted(drivers))[:10]
    best = max(g[3] for g in sel.grid)
    assert next(g[3] for g in sel.grid if g[:3] == (sel.l2, sel.lr, sel.epochs)) == best
    ll = {g[:3]: g[3] for g in sel.grid}
    assert ll[(0.001, 0.1, 300)] >= ll[(0.001, 0.1, 100)] - 1e-9
