"""Causal state estimation (one-sided SG and the forward Kalman filter): no sample uses the
future; exact on polynomials; the Kalman filter's acceleration beats the one-sided SG's on noisy
data; the hook in tracks_from_arrays and what it changes on real I-80 initial states."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core.smoothing import (
    KalmanConfig,
    Smoothing,
    causal_kalman_runs,
    causal_savgol_runs,
    history_samples,
)
from drivirl_nodes.core.tracks import load_tracks, tracks_from_arrays

DT = 0.1


def _runs(lengths):
    ends = np.cumsum(lengths)
    return ends - np.asarray(lengths), ends


def test_no_estimate_depends_on_later_samples() -> None:
    rng = np.random.default_rng(0)
    starts, ends = _runs([60, 7, 35])
    x = rng.normal(0, 1, (102, 2)).cumsum(0)
    base = causal_savgol_runs(x, starts, ends, 21, 3, DT)
    for cut in (0, 3, 20, 21, 59, 62, 80):
        y = x.copy()
        y[cut + 1:] += rng.normal(0, 5, y[cut + 1:].shape)    # change the future only
        got = causal_savgol_runs(y, starts, ends, 21, 3, DT)
        for a, b in zip(base, got):
            np.testing.assert_array_equal(a[:cut + 1], b[:cut + 1])


def test_exact_on_a_cubic_with_a_full_window() -> None:
    t = np.arange(80) * DT
    x = 2.0 + 3.0 * t - 0.5 * t ** 2 + 0.1 * t ** 3
    starts, ends = _runs([80])
    pos, vel, acc = causal_savgol_runs(x[:, None], starts, ends, 21, 3, DT)
    full = slice(20, None)
    np.testing.assert_allclose(pos[full, 0], x[full], atol=1e-9)
    np.testing.assert_allclose(vel[full, 0], 3.0 - t[full] + 0.3 * t[full] ** 2, atol=1e-7)
    np.testing.assert_allclose(acc[full, 0], -1.0 + 0.6 * t[full], atol=1e-6)
    # short history: a straight line is exact from the second sample on
    line = 1.0 + 25.0 * t
    _, v, a = causal_savgol_runs(line[:, None], starts, ends, 21, 3, DT)
    np.testing.assert_allclose(v[1:, 0], 25.0, atol=1e-8)
    assert v[0, 0] == 0.0 and np.all(np.isfinite(a))
    assert list(history_samples(starts, ends, 21)[[0, 5, 20, 79]]) == [1, 6, 21, 21]


def test_kalman_no_estimate_depends_on_later_samples() -> None:
    rng = np.random.default_rng(1)
    starts, ends = _runs([60, 7, 35])
    x = rng.normal(0, 1, (102, 2)).cumsum(0)
    base = causal_kalman_runs(x, starts, ends, DT)
    for cut in (0, 3, 20, 59, 62, 80):
        y = x.copy()
        y[cut + 1:] += rng.normal(0, 5, y[cut + 1:].shape)
        got = causal_kalman_runs(y, starts, ends, DT)
        for a, b in zip(base, got):
            np.testing.assert_array_equal(a[:cut + 1], b[:cut + 1])
    # each run starts afresh: run 2's estimates do not depend on run 1's samples
    y = x.copy()
    y[:60] += 100.0
    got = causal_kalman_runs(y, starts, ends, DT)
    for a, b in zip(base, got):
        np.testing.assert_array_equal(a[60:], b[60:])


def test_kalman_exact_on_constant_acceleration_after_the_transient() -> None:
    t = np.arange(120) * DT
    x = 5.0 + 20.0 * t + 0.75 * t ** 2                      # a = 1.5 m/s^2
    starts, ends = _runs([120])
    pos, vel, acc = causal_kalman_runs(np.stack([x, -x], 1), starts, ends, DT)
    late = slice(60, None)                                   # after 6 s the start is forgotten
    np.testing.assert_allclose(pos[late, 0], x[late], atol=1e-3)
    np.testing.assert_allclose(vel[late, 0], 20.0 + 1.5 * t[late], atol=5e-3)
    np.testing.assert_allclose(acc[late, 0], 1.5, atol=5e-3)
    np.testing.assert_allclose(acc[late, 1], -1.5, atol=5e-3)


def test_kalman_acceleration_less_noisy_than_one_sided_savgol() -> None:
    """On a smooth speed profile with 5 cm position noise the filter's acceleration error is
    well below the one-sided cubic's end-point second derivative (the reason for the change)."""
    rng = np.random.default_rng(2)
    t = np.arange(600) * DT
    a_true = 0.8 * np.sin(2 * np.pi * t / 12.0)
    v_true = 15.0 - 0.8 * 12.0 / (2 * np.pi) * np.cos(2 * np.pi * t / 12.0)
    x_true = np.concatenate([[0.0], np.cumsum(0.5 * (v_true[1:] + v_true[:-1]) * DT)])
    z = (x_true + rng.normal(0, 0.05, t.shape))[:, None]
    starts, ends = _runs([600])
    _, _, a_kf = causal_kalman_runs(np.hstack([z, z]), starts, ends, DT,
                                    KalmanConfig(q_x=0.3, r_m=0.05))   # r = the noise sd
    _, _, a_sg = causal_savgol_runs(z, starts, ends, 21, 3, DT)
    ok = slice(40, None)
    rms_kf = np.sqrt(np.mean((a_kf[ok, 0] - a_true[ok]) ** 2))
    rms_sg = np.sqrt(np.mean((a_sg[ok, 0] - a_true[ok]) ** 2))
    assert rms_kf < 0.7 * rms_sg, (rms_kf, rms_sg)             # 0.25 vs 0.42 m/s^2


def test_kalman_config_validated() -> None:
    with pytest.raises(ValueError):
        KalmanConfig(r_m=0.0)


def test_tracks_from_arrays_causal_hook() -> None:
    n = 100
    t = np.arange(n) * DT
    x = 30.0 * t + np.sin(3 * t)
    kw = dict(location="us-101", t0_s=0.0, frame=np.arange(n), vehicle_id=np.ones(n, int),
              x=x, y=np.zeros(n), length=4.5, width=1.8)
    c = tracks_from_arrays(**kw, smooth="causal")
    m = tracks_from_arrays(**kw)
    assert c.meta["smoothing"] == "causal" and m.meta["smoothing"] == "centred"
    # the causal state at frame i ignores frames > i: change the future, frame 50 is unchanged
    x2 = x.copy()
    x2[51:] += 5.0
    c2 = tracks_from_arrays(**{**kw, "x": x2}, smooth=Smoothing.CAUSAL)
    m2 = tracks_from_arrays(**{**kw, "x": x2})
    assert c2.vx[50] == c.vx[50] and c2.x[50] == c.x[50]
    assert m2.vx[50] != m.vx[50]                              # the centred one looks ahead
    with pytest.raises(ValueError):
        tracks_from_arrays(**kw, smooth="sideways")


def test_real_i80_causal_states_differ_from_centred_by_the_look_ahead(i80_path) -> None:
    cen = load_tracks(i80_path)
    cau = load_tracks(i80_path, smooth="causal")
    assert cau.meta["smoothing"] == "causal" and len(cau) == len(cen)
    assert np.all(np.isfinite(cau.vx)) and np.all(np.isfinite(cau.ax))
    dv = np.abs(cau.vx - cen.vx)
    assert 0.0 < np.median(dv) < 1.0                           # same signal, other window
