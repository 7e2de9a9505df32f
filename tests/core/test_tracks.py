"""Cleaning to a TrackSet: units/frame, de-duplication, passes, 0.1 s grid, SG derivatives."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.interpolate import PchipInterpolator
from scipy.signal import savgol_filter

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.core.idm import neighbours_in_lanes
from drivirl_nodes.core.ngsim import STANDARD_COLUMNS, read_ngsim
from drivirl_nodes.core.tracks import (
    FT_TO_M,
    HEADING_MAX_RAD,
    PASS_ID_OFFSET,
    clean_tracks,
    load_tracks,
    savgol_runs,
    tracks_from_arrays,
)
from drivirl_nodes.core.types import TrackSet


@pytest.fixture(scope="module")
def raw(i80_path: Path) -> pd.DataFrame:
    return read_ngsim(i80_path, "i-80")


@pytest.fixture(scope="module")
def tracks(i80_path: Path) -> TrackSet:
    return load_tracks(i80_path)


@pytest.fixture(scope="module")
def unsmoothed(raw: pd.DataFrame) -> TrackSet:
    return clean_tracks(raw, "i-80", smooth=False)


@pytest.fixture(scope="module")
def unsmoothed_front(raw: pd.DataFrame) -> TrackSet:
    """The I-80 minute read as raw NGSIM (Local_Y = front centre), whatever the check says."""
    return clean_tracks(raw, "i-80", smooth=False, reference_point="front")


HALF_M = 7.5 * FT_TO_M      # half the default record length: front centre -> centre along x


def _records(vid: int, t_ms: np.ndarray, local_y_ft: np.ndarray, local_x_ft: np.ndarray,
             lane: int | np.ndarray = 2, length_ft: float = 15.0,
             width_ft: float = 6.0) -> pd.DataFrame:
    n = len(t_ms)
    d = {c: np.zeros(n) for c in STANDARD_COLUMNS}
    d.update(Vehicle_ID=np.full(n, vid), Global_Time=np.asarray(t_ms, np.int64),
             Local_X=local_x_ft, Local_Y=local_y_ft, v_Length=np.full(n, length_ft),
             v_Width=np.full(n, width_ft), Lane_ID=np.broadcast_to(lane, (n,)))
    return pd.DataFrame(d)


def _time_ms(ts: TrackSet) -> np.ndarray:
    return np.round(ts.t0_s * 1000).astype(np.int64) + ts.frame * 100


# ---- the real I-80 minute -------------------------------------------------------------------
def test_i80_tracks_basic(tracks: TrackSet, raw: pd.DataFrame) -> None:
    assert tracks.location == "i-80" and not tracks.synthetic
    assert tracks.meta["duplicates_dropped"] == 0 and tracks.meta["reused_id_passes"] == 0
    assert set(tracks.vehicle_ids()) == set(raw["Vehicle_ID"].unique())
    # sorted by (vehicle_id, frame), frames of one vehicle consecutive (2 Hz without gaps)
    order = np.lexsort((tracks.frame, tracks.vehicle_id))
    assert np.array_equal(order, np.arange(len(tracks)))
    for vid in tracks.vehicle_ids()[:10]:
        f = tracks.frame[tracks.rows_of(vid)]
        assert np.all(np.diff(f) == 1)
    # t0 is the first grid time: a multiple of 100 ms, at or after the first sample
    t0_ms = round(tracks.t0_s * 1000)
    assert t0_ms % 100 == 0 and t0_ms == raw["Global_Time"].min()
    assert tracks.frame.min() == 0
    for a in (tracks.x, tracks.y, tracks.vx, tracks.vy, tracks.ax, tracks.ay):
        assert np.isfinite(a).all()


def test_i80_has_per_vehicle_phase(raw: pd.DataFrame) -> None:
    """The fixture the resampler must handle: 2 Hz, phase (Global_Time mod 500) per vehicle."""
    phase = raw["Global_Time"] % 500
    assert phase.groupby(raw["Vehicle_ID"]).nunique().max() == 1
    assert phase.nunique() == 5


def test_resampling_reproduces_samples(unsmoothed: TrackSet, raw: pd.DataFrame) -> None:
    got = pd.DataFrame({"Vehicle_ID": unsmoothed.vehicle_id, "Global_Time": _time_ms(unsmoothed),
                        "x": unsmoothed.x, "y": unsmoothed.y, "lane": unsmoothed.lane})
    both = raw.merge(got, on=["Vehicle_ID", "Global_Time"])
    assert len(both) == len(raw)  # every raw 2 Hz sample time is on the grid
    # this re-processed file's Local_Y is the centre (see test_i80_reference_point_is_centre)
    assert unsmoothed.meta["reference_point"] == "centre"
    assert np.abs(both["x"] - both["Local_Y"] * FT_TO_M).max() < 1e-6
    assert np.abs(both["y"] + both["Local_X"] * FT_TO_M).max() < 1e-6
    assert (both["lane"] == both["Lane_ID"]).all()
    # 2 Hz -> 10 Hz: about five grid samples per raw sample
    assert 4.5 < len(unsmoothed) / len(raw) < 5.0


def test_i80_reference_point_is_centre(unsmoothed: TrackSet, raw: pd.DataFrame) -> None:
    """Read as front bumpers, trucks of this smoothed I-80 file overlap their leaders by up to
    3 m (22 of 1087 same-lane pairs by > 0.3 m); read as centres none: 'auto' keeps centres."""
    m = unsmoothed.meta
    assert m["reference_asked"] == "auto" and m["leader_pairs"] > 1000
    assert m["overlaps_if_front"] > 0.01 * m["leader_pairs"] and m["overlaps_if_centre"] == 0
    # by hand: the worst pair under the front reading
    ego = raw[raw["Preceding"] > 0]
    lead = raw[["Vehicle_ID", "Global_Time", "Local_Y", "v_Length", "Lane_ID"]].rename(
        columns={"Vehicle_ID": "Preceding"})
    pm = ego.merge(lead, on=["Preceding", "Global_Time"], suffixes=("", "_l"))
    pm = pm[pm["Lane_ID"] == pm["Lane_ID_l"]]
    gap_front_ft = pm["Local_Y_l"] - pm["v_Length_l"] - pm["Local_Y"]
    assert gap_front_ft.min() < -9.0
    assert (pm["Local_Y_l"] - (pm["v_Length_l"] + pm["v_Length"]) / 2 - pm["Local_Y"]).min() > 4.0
    with pytest.raises(DataError, match="reference_point"):
        clean_tracks(raw, "i-80", reference_point="rear")


def test_front_reading_moves_half_a_length_back(unsmoothed_front: TrackSet,
                                                 raw: pd.DataFrame) -> None:
    """reference_point='front' (raw NGSIM): the centre is L/2 behind Local_Y along the heading."""
    ts = unsmoothed_front
    assert ts.meta["reference_point"] == "front"
    got = pd.DataFrame({"Vehicle_ID": ts.vehicle_id, "Global_Time": _time_ms(ts),
                        "x": ts.x, "y": ts.y, "L": ts.length})
    both = raw.merge(got, on=["Vehicle_ID", "Global_Time"])
    half = both["L"] / 2
    dx = both["Local_Y"] * FT_TO_M - both["x"]
    dy = -both["Local_X"] * FT_TO_M - both["y"]
    assert np.allclose(np.hypot(dx, dy), half, atol=1e-6)        # exactly L/2 away
    assert (dx >= half * np.cos(HEADING_MAX_RAD) - 1e-9).all()    # and behind it
    assert np.median(np.abs(dy)) < 0.05                           # headings are small on I-80


def test_units_and_frame(unsmoothed: TrackSet, raw: pd.DataFrame) -> None:
    """REP-103: y = -Local_X (left positive); NGSIM lane 1 (leftmost) has the largest y."""
    lane_y = pd.Series(unsmoothed.y).groupby(unsmoothed.lane).median()
    assert lane_y.is_monotonic_decreasing and (lane_y < 0).all()
    v1 = raw[raw["Vehicle_ID"] == raw["Vehicle_ID"].iloc[0]]
    r = unsmoothed.rows_of(int(v1["Vehicle_ID"].iloc[0]))
    assert unsmoothed.length[r[0]] == pytest.approx(v1["v_Length"].median() * 0.3048, abs=1e-12)
    assert unsmoothed.width[r[0]] == pytest.approx(v1["v_Width"].median() * 0.3048, abs=1e-12)
    # traffic moves to +x: the median longitudinal speed is positive and in the m/s range
    assert 3.0 < np.median(unsmoothed.vx) < 20.0


def test_smoothing_matches_per_run_savgol(tracks: TrackSet, unsmoothed: TrackSet) -> None:
    """The vectorized SG equals scipy's savgol_filter run by run (window 21, order 3)."""
    assert len(tracks) == len(unsmoothed)
    for vid in tracks.vehicle_ids()[::7]:
        r = tracks.rows_of(vid)
        n = len(r)
        w = 21 if n >= 21 else (n if n % 2 else n - 1)
        for src, dst, d in ((unsmoothed.x, tracks.x, 0), (unsmoothed.x, tracks.vx, 1),
                            (unsmoothed.y, tracks.ay, 2)):
            ref = savgol_filter(src[r], w, 3, deriv=d, delta=0.1)
            assert np.allclose(dst[r], ref, atol=1e-9, rtol=0)


def test_sg_derivatives_are_consistent(tracks: TrackSet) -> None:
    """vx ~ dx/dt and ax ~ dvx/dt of the smoothed positions (interior of every run)."""
    errs_v, errs_a, dx_int, dv_int = [], [], [], []
    for vid in tracks.vehicle_ids():
        r = tracks.rows_of(vid)
        if len(r) < 40:
            continue
        x, vx, ax = tracks.x[r], tracks.vx[r], tracks.ax[r]
        errs_v.append(np.abs(np.gradient(x, 0.1) - vx)[5:-5])
        errs_a.append(np.abs(np.gradient(vx, 0.1) - ax)[5:-5])
        # integrating vx (ax) recovers the displacement (speed change)
        dx_int.append(abs(np.trapezoid(vx, dx=0.1) - (x[-1] - x[0])) / (x[-1] - x[0]))
        dv_int.append(abs(np.trapezoid(ax[10:-10], dx=0.1) - (vx[-11] - vx[10])))
    assert np.median(np.concatenate(errs_v)) < 0.02
    assert np.percentile(np.concatenate(errs_v), 99) < 0.2
    # a 2nd SG derivative is not the difference of the 1st on 2 Hz data (kinks every 0.5 s),
    # but they agree well below the size of the accelerations themselves
    assert np.median(np.concatenate(errs_a)) < 0.4 * np.median(np.abs(tracks.ax))
    assert max(dx_int) < 0.01
    assert np.median(dv_int) < 0.25   # m/s, over runs of 4-27 s


def test_smoothing_preserves_cubic_motion() -> None:
    """An exactly cubic 10 Hz track is unchanged by SG order 3, and vx/ax are exact."""
    t = np.arange(0, 8.0001, 0.1)
    xs = 10 + 12 * t + 0.4 * t**2 - 0.02 * t**3                        # metres
    ys = -5.0 + 0.05 * t**2
    # a point vehicle (length 0): front centre = centre, so only the smoothing is tested
    raw = _records(3, 1_000_000 + np.round(t * 1000), xs / FT_TO_M, -ys / FT_TO_M, length_ft=0.0)
    ts = clean_tracks(raw, "test")
    assert ts.meta["runs_interpolated"] == 0       # on-grid 10 Hz data are copied, not splined
    assert np.allclose(ts.x, xs, atol=1e-9) and np.allclose(ts.y, ys, atol=1e-9)
    assert np.allclose(ts.vx, 12 + 0.8 * t - 0.06 * t**2, atol=1e-8)
    assert np.allclose(ts.vy, 0.1 * t, atol=1e-8)
    assert np.allclose(ts.ax, 0.8 - 0.12 * t, atol=1e-7)
    assert ts.t0_s == pytest.approx(1000.0)


# ---- cleaning rules on small synthetic records ----------------------------------------------
def test_dedupe_keeps_first() -> None:
    t = 5_000_000 + np.arange(30) * 100
    a = _records(1, t, np.arange(30) * 3.0, np.full(30, 6.0))
    dup = a.iloc[[4, 9, 9]].copy()
    dup["Local_Y"] += 100.0                        # later duplicates carry different values
    ts = clean_tracks(pd.concat([a, dup], ignore_index=True), "test", smooth=False)
    assert ts.meta["duplicates_dropped"] == 3
    assert len(ts) == 30
    assert np.allclose(ts.x, np.arange(30) * 3.0 * FT_TO_M - HALF_M)


def test_reused_id_split_into_passes() -> None:
    t1 = 1_000_000 + np.arange(40) * 100
    t2 = t1[-1] + 10_100 + np.arange(30) * 100   # 10.1 s later: a new pass
    t3 = t2[-1] + 25_000 + np.arange(25) * 100
    raw = pd.concat([_records(42, t, np.arange(len(t)) * 4.0, np.full(len(t), 6.0))
                     for t in (t1, t2, t3)], ignore_index=True)
    ts = clean_tracks(raw.sample(frac=1.0, random_state=0), "test", smooth=False)
    assert list(ts.vehicle_ids()) == [42, 42 + PASS_ID_OFFSET, 42 + 2 * PASS_ID_OFFSET]
    assert (ts.original_id == 42).all()
    assert [len(ts.rows_of(v)) for v in ts.vehicle_ids()] == [40, 30, 25]
    assert ts.meta["reused_id_passes"] == 2
    assert ts.frame[ts.rows_of(42 + PASS_ID_OFFSET)][0] == (t2[0] - t1[0]) // 100


def test_gap_under_10s_is_one_pass_two_runs_and_never_interpolated() -> None:
    t = np.concatenate([np.arange(30) * 100, 4000 + np.arange(30) * 100]) + 2_000_000
    raw = _records(7, t, np.arange(60) * 4.0, np.full(60, 6.0))
    ts = clean_tracks(raw, "test", smooth=False)
    assert list(ts.vehicle_ids()) == [7]
    f = ts.frame
    assert len(ts) == 60 and np.count_nonzero(np.diff(f) != 1) == 1   # the gap stays a gap
    assert ts.meta["runs"] == 2


def test_gap_under_1s_is_interpolated_with_pchip() -> None:
    t = 3_000_000 + np.array([0, 500, 1000, 1800, 2300, 2800, 3300])    # 0.8 s gap inside
    y_ft = np.array([0, 20, 40, 72, 92, 112, 132], float)
    ts = clean_tracks(_records(8, t, y_ft, np.full(7, 6.0)), "test", smooth=False)
    assert np.array_equal(ts.frame, np.arange(34))
    assert ts.meta["runs_interpolated"] == 1
    # PCHIP passes through the samples and is monotone between them
    assert np.allclose(ts.x[[0, 5, 10, 18, 23, 28, 33]], y_ft * FT_TO_M - HALF_M, atol=1e-9)
    assert np.all(np.diff(ts.x) > 0)


def test_per_vehicle_phase_on_one_grid() -> None:
    """2 Hz records with different phases land on one common 100 ms grid."""
    a = _records(1, 7_000_000 + np.arange(12) * 500, np.arange(12) * 20.0, np.full(12, 6.0))
    b = _records(2, 7_000_300 + np.arange(12) * 500, np.arange(12) * 20.0 + 5, np.full(12, 18.0))
    c = _records(3, 7_000_250 + np.arange(12) * 500, np.arange(12) * 20.0, np.full(12, 30.0))
    ts = clean_tracks(pd.concat([a, b, c]), "test", smooth=False)
    assert ts.t0_s == pytest.approx(7000.0)
    assert ts.frame[ts.rows_of(2)][0] == 3
    assert ts.frame[ts.rows_of(3)][0] == 3         # 250 ms -> first grid time 300 ms
    assert np.all(_time_ms(ts) % 100 == 0)
    r = ts.rows_of(3)
    x_front = ts.x[r][0] + HALF_M
    assert x_front == pytest.approx(20.0 * 50 / 500 * FT_TO_M, rel=0.05)  # 50 ms in, ~linear


def test_short_runs_dropped_and_small_windows() -> None:
    t_short = 9_000_000 + np.arange(4) * 100                 # 4 samples: dropped
    t_mid = 9_500_000 + np.arange(8) * 100                   # 8 samples: SG window 7
    raw = pd.concat([_records(1, t_short, np.arange(4.0), np.full(4, 6.0)),
                     _records(2, t_mid, np.arange(8.0) ** 2, np.full(8, 6.0))])
    ts = clean_tracks(raw, "test")
    assert list(ts.vehicle_ids()) == [2]
    expected = savgol_filter(np.arange(8.0) ** 2 * FT_TO_M, 7, 3, deriv=1, delta=0.1)
    assert np.allclose(ts.vx, expected, atol=1e-9)


def test_lane_is_nearest_sample() -> None:
    t = 4_000_000 + np.arange(10) * 500
    lanes = np.array([2, 2, 2, 2, 3, 3, 3, 3, 3, 3])
    ts = clean_tracks(_records(5, t, np.arange(10) * 20.0, np.full(10, 6.0), lane=lanes),
                      "test", smooth=False)
    tm = _time_ms(ts) - 4_000_000
    nearest = lanes[np.clip(np.round(tm / 500).astype(int), 0, 9)]
    ok = (tm % 500) != 250                       # exact ties resolve to the earlier sample
    assert np.array_equal(ts.lane[ok], nearest[ok])
    assert ts.lane.dtype == np.int16


def test_tracks_from_arrays_interface() -> None:
    rng = np.random.default_rng(3)
    frame = np.concatenate([np.arange(5, 45), np.arange(0, 30)])
    vid = np.concatenate([np.full(40, 11), np.full(30, 4)])
    x = np.concatenate([np.arange(40) * 1.5, np.arange(30) * 2.0])
    y = np.concatenate([np.full(40, -1.8), np.full(30, -5.4)])
    perm = rng.permutation(70)
    ts = tracks_from_arrays("commonroad:X", 12.5, frame[perm], vid[perm], x[perm], y[perm],
                            4.8, 1.9, lane=None, source="scenario.xml")
    assert list(ts.vehicle_ids()) == [4, 11]
    assert ts.t0_s == 12.5 and ts.source == "scenario.xml" and (ts.lane == 0).all()
    assert np.allclose(ts.vx[ts.rows_of(11)], 15.0) and np.allclose(ts.vx[ts.rows_of(4)], 20.0)
    assert np.allclose(ts.length, 4.8) and np.array_equal(ts.original_id, ts.vehicle_id)
    # without smoothing, given velocities are kept as they are
    vx = np.full(70, 3.0)
    raw = tracks_from_arrays("t", 0.0, frame, vid, x, y, 4.8, 1.9, vx=vx, vy=vx * 0,
                             smooth=False)
    assert np.allclose(raw.vx, 3.0) and np.allclose(raw.x[raw.rows_of(4)], np.arange(30) * 2.0)


def test_savgol_runs_equals_scipy_for_many_lengths() -> None:
    rng = np.random.default_rng(0)
    lengths = np.array([5, 6, 7, 12, 20, 21, 22, 40, 97])
    values = rng.normal(size=(lengths.sum(), 2)).cumsum(axis=0)
    starts = np.cumsum(lengths) - lengths
    pos, vel, acc = savgol_runs(values, starts, starts + lengths, 21, 3, 0.1)
    for s, n in zip(starts, lengths):
        w = min(21, n if n % 2 else n - 1)
        for out, d in ((pos, 0), (vel, 1), (acc, 2)):
            ref = savgol_filter(values[s:s + n], w, 3, deriv=d, delta=0.1, axis=0)
            assert np.allclose(out[s:s + n], ref, atol=1e-9)


def test_grouped_pchip_equals_per_run_pchip(unsmoothed: TrackSet, unsmoothed_front: TrackSet,
                                            raw: pd.DataFrame) -> None:
    """Runs sharing a sampling pattern are splined together; the result is scipy's per run."""

    for vid in unsmoothed.vehicle_ids()[::5]:
        r = unsmoothed.rows_of(vid)
        rec = raw[raw["Vehicle_ID"] == vid].sort_values("Global_Time")
        ts = (rec["Global_Time"].to_numpy() - rec["Global_Time"].iloc[0]) / 1000.0
        tq = (_time_ms(unsmoothed)[r] - rec["Global_Time"].iloc[0]) / 1000.0
        sp = PchipInterpolator(ts, rec["Local_Y"].to_numpy() * FT_TO_M)
        assert np.allclose(unsmoothed.x[r], sp(tq), atol=1e-9)
        assert np.allclose(unsmoothed.vx[r], sp.derivative()(tq), atol=1e-9)
        # read as front centres: the spline is exactly L/2 ahead of the centre
        fr = unsmoothed_front
        sp_y = PchipInterpolator(ts, -rec["Local_X"].to_numpy() * FT_TO_M)
        d = np.hypot(sp(tq) - fr.x[r], sp_y(tq) - fr.y[r])
        assert np.allclose(d, fr.length[r] / 2, atol=1e-9)
    # an irregularly sampled run next to regular ones
    t_irr = 6_000_000 + np.array([0, 300, 700, 1200, 1300, 2000, 2900])
    y_irr = np.array([0, 9, 22, 40, 44, 70, 101], float)
    regular = [_records(v, 6_000_000 + np.arange(8) * 500, np.arange(8) * 18.0 + v, 6.0)
               for v in (1, 2, 3)]
    ts = clean_tracks(pd.concat(regular + [_records(9, t_irr, y_irr, 6.0)]), "t", smooth=False)
    r = ts.rows_of(9)
    sp = PchipInterpolator((t_irr - t_irr[0]) / 1000.0, y_irr * FT_TO_M)
    assert np.allclose(ts.x[r], sp((_time_ms(ts)[r] - t_irr[0]) / 1000.0) - HALF_M, atol=1e-9)
    for v in (1, 2, 3):
        assert np.allclose(ts.x[ts.rows_of(v)], (np.arange(36) * 3.6 + v) * FT_TO_M - HALF_M,
                           atol=1e-9)


def test_centre_reference_gives_bumper_gaps_for_unequal_lengths() -> None:
    """A 60 ft truck behind a 15 ft car (and a car behind the truck), straight in one lane:
    the IDM gap from the TrackSet centres is Local_Y_lead - L_lead - Local_Y_ego, by hand."""

    t = 8_000_000 + np.arange(30) * 100
    car = _records(1, t, 300.0 + np.arange(30) * 4.0, np.full(30, 6.0), length_ft=15.0)
    truck = _records(2, t, 200.0 + np.arange(30) * 4.0, np.full(30, 6.0), length_ft=60.0)
    car2 = _records(3, t, 100.0 + np.arange(30) * 4.0, np.full(30, 6.0), length_ft=15.0)
    ts = clean_tracks(pd.concat([car, truck, car2], ignore_index=True), "test")
    r = [ts.rows_of(v)[10] for v in (1, 2, 3)]
    x, y, length = ts.x[r], ts.y[r], ts.length[r]
    assert np.allclose(length, np.array([15.0, 60.0, 15.0]) * FT_TO_M)
    nb = neighbours_in_lanes(x, y, length, np.full(3, y[0]), 3.7)
    # truck behind car: (340 - 15) - 240 = 85 ft; car behind truck: (240 - 60) - 140 = 40 ft
    assert list(nb.leader_idx) == [-1, 0, 1]
    assert nb.lead_gap[1] == pytest.approx((340.0 - 15.0 - 240.0) * FT_TO_M, abs=1e-6)
    assert nb.lead_gap[2] == pytest.approx((240.0 - 60.0 - 140.0) * FT_TO_M, abs=1e-6)
    # the centre is the front minus L/2 (straight motion: along x only)
    assert x[1] == pytest.approx((240.0 - 30.0) * FT_TO_M, abs=1e-6)
    assert y[1] == pytest.approx(-6.0 * FT_TO_M, abs=1e-9)
