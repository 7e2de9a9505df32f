"""The online evaluation is causal and the offline posterior weighs windows near the test block
most; on synthetic windows of two known types."""
from __future__ import annotations

import numpy as np
from scipy.stats import t as student_t

from drivirl_nodes.core.irl import FeatureBuffer
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline.learning_curve import CurvePoint, fit_gap, format_gap
from drivirl_nodes.pipeline.low_rank_eval import choose_axis, personalize_axis
from drivirl_nodes.pipeline.population_eval import (
    compare_by_source,
    format_comparison,
    online_driver,
    online_points,
    population_of,
    recency_to,
)
from tests.core.test_population import NAMES, TYPE_A, TYPE_B, windows


def _with_ids(buf: FeatureBuffer, ego: int, frames) -> FeatureBuffer:
    return FeatureBuffer(buf.features, buf.mask, buf.human_index, buf.fde, buf.feature_names,
                         tuple(f"i-80:{ego}:{f}" for f in frames))


def _pop():
    general = RewardWeights("general", NAMES, np.zeros(5), np.ones(5))
    return population_of(general, {}, 0.01)


def test_recency_is_the_rank_of_the_distance_to_the_test_block():
    rng = np.random.default_rng(0)
    tr = _with_ids(windows(TYPE_A, 4, rng), 1, [0, 51, 255, 306])
    te = _with_ids(windows(TYPE_A, 2, rng), 1, [153, 204])
    assert recency_to(tr, te).tolist() == [3.0, 1.0, 0.0, 2.0]


def test_online_weights_use_only_earlier_windows_and_follow_the_driver():
    rng = np.random.default_rng(1)
    pop = _pop()
    drivers = [windows(TYPE_A if i % 2 else TYPE_B, 6, rng) for i in range(30)]
    model, general = pop.fit(drivers, 2), pop.fit(drivers, 1)
    full = FeatureBuffer.concatenate([windows(TYPE_A, 8, rng)])
    rng2 = np.random.default_rng(2)
    fde = rng2.uniform(0, 5, full.fde.shape)
    full = FeatureBuffer(full.features, full.mask, full.human_index, fde, NAMES)
    valid = np.ones(8, bool)
    valid[2] = False                                       # a dropped demonstration
    tr = online_driver("i-80:1", full, valid, model, general, pop, 0.7, 3, P.evaluate)
    assert len(tr.weights) == 8 and np.allclose(tr.weights[0], np.exp(model.log_pi) @ model.theta)
    # changing window 5 onwards changes nothing before window 6; the dropped window is unused
    alt = full.features.copy()
    alt[5:] = rng2.normal(size=alt[5:].shape)
    alt[2] = rng2.normal(size=alt[2].shape)
    other = FeatureBuffer(alt, full.mask, full.human_index, fde, NAMES)
    tr2 = online_driver("i-80:1", other, valid, model, general, pop, 0.7, 3, P.evaluate)
    for k in range(6):
        np.testing.assert_array_equal(tr.weights[k], tr2.weights[k])
    a = int(np.argmax(model.theta @ TYPE_A))
    cos = tr.weights[-1] @ TYPE_A / np.linalg.norm(tr.weights[-1]) / np.linalg.norm(TYPE_A)
    assert cos > 0.95 and model.theta[a] @ TYPE_A > 0
    pts = online_points([tr, tr2, tr], 5.1)
    assert [p.k for p in pts] == list(range(8)) and pts[3].seconds == 3 * 5.1
    assert all(p.ci_low_m <= p.diff_m <= p.ci_high_m for p in pts if np.isfinite(p.ci_low_m))


HW_NAMES = ("f0", "f1", "front_risk", "f3", "headway_shortfall")


def _headway_drivers(rng, spread_sd: float, n_drivers: int = 20, n_windows: int = 6):
    """Drivers around one mean that differ only in the headway weight (sd ``spread_sd``)."""
    mean = np.array([1.0, -1.0, -0.5, 0.5, -1.0])
    bufs, thetas = {}, {}
    for i in range(n_drivers):
        th = mean.copy()
        th[4] += spread_sd * rng.normal()
        b = windows(th, n_windows, rng)
        bufs[f"i-80:{i}"] = FeatureBuffer(b.features, b.mask, b.human_index, b.fde, HW_NAMES)
        thetas[f"i-80:{i}"] = th
    return mean, bufs, thetas


def test_headway_axis_chosen_when_drivers_differ_there_and_general_when_not():
    """The headway model's choice on training windows: drivers who differ only in the headway
    weight get a personal part along headway_shortfall (sd > 0) and each driver's posterior
    moves towards its own headway weight; a population without that spread stays general."""
    rng = np.random.default_rng(7)
    mean, bufs, thetas = _headway_drivers(rng, 2.0)
    pop = population_of(RewardWeights("general", HW_NAMES, mean, np.ones(5)), {}, 0.01)
    ch = choose_axis(bufs, pop, sds=(0.5, 2.0), grid=(1.0, 0.5))
    print(f"spread 2: axes {ch.axes}, sd {ch.sd}, lambda {ch.forgetting}, general "
          f"{ch.general_score:.4f}, best {max(ch.scores.values()):.4f}")
    assert ch.axes and ch.axes[0] == "headway_shortfall" and ch.sd > 0
    per = personalize_axis(bufs, {}, pop, sds=(0.5, 2.0), grid=(1.0, 0.5))
    got = np.array([per.weights[k].weights[4] for k in sorted(bufs)]) - mean[4]
    want = np.array([thetas[k][4] for k in sorted(bufs)]) - mean[4]
    corr = float(np.corrcoef(got, want)[0, 1])
    print(f"correlation of posterior and true headway weight: {corr:.3f}")
    assert corr > 0.6
    for k in bufs:                    # only the personal axes move
        d = per.weights[k].weights - mean
        assert np.allclose(np.delete(d, [HW_NAMES.index(a) for a in ch.axes]), 0.0)
    _, flat, _ = _headway_drivers(np.random.default_rng(8), 0.0)
    ch0 = choose_axis(flat, pop, sds=(0.5, 2.0), grid=(1.0, 0.5))
    print(f"spread 0: axes {ch0.axes}, general {ch0.general_score:.4f}, best "
          f"{max(ch0.scores.values()):.4f}")
    assert ch0.axes == () and ch0.sd == 0.0


def test_learning_curve_fit_says_from_which_n_the_gap_is_significant():
    """gap(n) = a + b / n recovered from exact points; significance needs the fitted gap below
    -t(0.975, D - 1) sd / sqrt(D) of the last point; a gap that never closes says inf."""
    a, b, sd, D = -0.25, 2.0, 0.4, 25
    pts = [CurvePoint(n, D, 3.0 + a + b / n, 3.0, 3.0, sd) for n in (1, 2, 4, 8)]
    fit = fit_gap(pts)
    margin = student_t.ppf(0.975, D - 1) * sd / np.sqrt(D)
    assert np.isclose(fit.a_m, a) and np.isclose(fit.b_m, b) and np.isclose(fit.n_cross, 8.0)
    assert np.isclose(fit.n_significant, b / (-a - margin)) and fit.n_significant > fit.n_cross
    assert "p < 0.05 from about" in format_gap(fit)
    assert student_t.ppf(0.975, fit.drivers_needed - 1) * sd / np.sqrt(fit.drivers_needed) < -a
    assert student_t.ppf(0.975, fit.drivers_needed - 2) * sd / np.sqrt(fit.drivers_needed - 1) \
        >= -a
    few = fit_gap([CurvePoint(n, 5, 3.0 + a + b / n, 3.0, 3.0, 1.0) for n in (1, 2, 4)])
    assert few.n_significant == np.inf and "about 64 drivers" in format_gap(few), format_gap(few)
    never = fit_gap([CurvePoint(n, D, 3.0 + 0.1 + b / n, 3.0, 3.0, sd) for n in (1, 2, 4)])
    assert never.n_cross == np.inf and never.n_significant == np.inf
    assert "no number of windows" in format_gap(never)


def test_the_comparison_says_why_there_is_no_test_instead_of_p_nan():
    hl = {f"i-80:{k}": {"general": 2.0 + k, "plain": 2.5 + k, "shrunk": 2.0 + k,
                        "types": 2.0 + k, "posterior": 1.9 + k * 1.1} for k in range(4)}
    hl["us-101:7"] = {"general": 3.0, "plain": 3.0, "shrunk": 3.0, "types": 2.5, "posterior": 3.0}
    rows = compare_by_source(hl, ("types", "posterior"))
    text = format_comparison(rows, "t", [])
    assert "nan" not in text
    i80 = next(ln for ln in text.splitlines() if ln.startswith("| i-80 "))
    assert "equal to general on every driver" in i80 and ", p " in i80      # types, posterior
    one = next(ln for ln in text.splitlines() if ln.startswith("| us-101 "))
    assert one.count("one driver, no test") == 2
