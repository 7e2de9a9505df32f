"""Cleaning of raw NGSIM records into a ``TrackSet`` on the one 0.1 s grid.

Pipeline (``clean_tracks``):

1. feet -> metres (0.3048 exactly, the only place it happens) and the road frame
   x = Local_Y, y = -Local_X (REP-103: NGSIM Local_X grows to the right, our y to the left);
   NGSIM's (Local_X, Local_Y) is the **front centre** of the vehicle;
2. de-duplication on (Vehicle_ID, Global_Time), keeping the first record in file order;
3. reused ids split into passes wherever one id's consecutive records are more than 10 s
   apart; the k-th pass (k >= 1) gets ``vehicle_id = id + 100000 * k``;
4. resampling of every contiguous run (no gap > 1 s) onto multiples of 100 ms of Global_Time
   with a PCHIP spline (exact at the samples; never across gaps);
5. front centre -> vehicle centre, half a length back along the heading (the TrackSet and
   TrafficSnapshot contract: x, y are the centre; CommonRoad positions already are). Raw NGSIM
   gives the front centre; re-processed files may not: ``reference_point='auto'`` (default)
   checks the file's own same-lane leader pairs (Preceding, same Global_Time) and keeps the
   positions as centres when the front reading makes boxes overlap and the centre reading does
   not (``reference_check``); the decision and both overlap counts go to ``meta``;
6. Savitzky-Golay smoothing of x and y per run (2 s = 21 samples, order 3), with vx, vy, ax, ay
   from the filter's derivatives, so positions, velocities and accelerations are consistent.

``tracks_from_arrays`` is step 6 alone, for callers whose data are already metric and on the
grid (CommonRoad, synthetic traffic). The smoothing is vectorized over all runs at once
(convolution for the interior, the filter's own edge fits as small matrices at the ends).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy.interpolate import PchipInterpolator

from .errors import DataError
from .ngsim import guess_location, normalize_location, read_ngsim
from .smoothing import Smoothing, causal_kalman_runs
from .types import DT_S, PASS_ID_OFFSET, TrackSet

FT_TO_M = 0.3048            # exact international foot
PASS_GAP_MS = 10_000        # a larger gap between records of one id starts a new pass
RUN_GAP_MS = 1_000          # never interpolate across a larger gap
GRID_MS = 100               # the 0.1 s grid, as multiples of 100 ms of Global_Time
MIN_RUN_SAMPLES = 5         # shorter runs are dropped (SG order 3 needs >= 5 samples)
HEADING_FULL_SPEED = 2.0    # m/s; below it the heading fades to the road direction (noise)
HEADING_MAX_RAD = 0.3       # clip of the heading used for the front -> centre shift
REFERENCE_POINTS = ("auto", "front", "centre")
OVERLAP_TOL_M = 0.3         # a same-lane leader pair overlaps when its gap is below -this
OVERLAP_SHARE = 0.005       # 'auto': the front reading is refuted above this share of pairs

_NEEDED = ("Vehicle_ID", "Global_Time", "Local_X", "Local_Y", "v_Length", "v_Width", "Lane_ID")


# ---- smoothing ------------------------------------------------------------------------------
def smoothing_window_samples(window_s: float, dt_s: float = DT_S) -> int:
    """Odd sample count of a window of ``window_s`` seconds: 2 s at 0.1 s -> 21 samples."""
    n = int(round(window_s / dt_s)) + 1
    return n if n % 2 == 1 else n + 1


def _ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, e) for every (s, e), without a Python loop."""
    lengths = ends - starts
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offs = np.repeat(starts - (np.cumsum(lengths) - lengths), lengths)
    return np.arange(total, dtype=np.int64) + offs


def new_runs(vid: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """True where a row starts a run (new vehicle or a missing frame before it)."""
    new_run = np.ones(vid.shape[0], bool)
    if vid.shape[0] > 1:
        new_run[1:] = (vid[1:] != vid[:-1]) | (frame[1:] != frame[:-1] + 1)
    return new_run


def run_bounds(new_run: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    starts = np.flatnonzero(new_run)
    ends = np.append(starts[1:], new_run.shape[0])
    return starts, ends


def savgol_runs(values: np.ndarray, starts: np.ndarray, ends: np.ndarray, window: int,
                order: int, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SG filter (mode 'interp') of every run of ``values`` (R, C): (smoothed, d/dt, d2/dt2).

    Equal to ``savgol_filter`` applied to each run separately; runs shorter than ``window``
    use the largest odd window <= their length (all runs must have >= order + 2 samples).
    """
    # deferred on purpose: scipy.signal loads scipy.stats (~0.5 s of CPU at import); every node,
    # script and Dask worker imports this module, and those reading bags never smooth
    from scipy.signal import savgol_coeffs, savgol_filter

    out = [np.empty_like(values) for _ in range(3)]
    lengths = ends - starts
    long_ = lengths >= window
    half = window // 2
    if long_.any():
        ls, le = starts[long_], ends[long_]
        idx_first = ls[:, None] + np.arange(window)             # (Rl, window)
        idx_last = le[:, None] - window + np.arange(window)
        for d in range(3):
            conv = savgol_coeffs(window, order, deriv=d, delta=dt_s, use="conv")
            edge = savgol_filter(np.eye(window), window, order, deriv=d, delta=dt_s, axis=0)
            for c in range(values.shape[1]):
                col = values[:, c]
                full = np.convolve(col, conv, mode="same")
                out[d][:, c] = full  # interior of long runs is right; the rest is overwritten
                out[d][idx_first[:, :half], c] = col[idx_first] @ edge[:half].T
                out[d][idx_last[:, -half:], c] = col[idx_last] @ edge[-half:].T
    for n in np.unique(lengths[~long_]):
        sel = (lengths == n) & ~long_
        idx = starts[sel][:, None] + np.arange(n)               # (Rn, n)
        w = n if n % 2 == 1 else n - 1
        for d in range(3):
            for c in range(values.shape[1]):
                out[d][idx, c] = savgol_filter(values[idx, c], w, order, deriv=d, delta=dt_s,
                                               axis=1)
    return out[0], out[1], out[2]


def _gradient_runs(values: np.ndarray, starts: np.ndarray, ends: np.ndarray,
                   dt_s: float) -> np.ndarray:
    """Central differences inside each run (one-sided at run ends, 0 for 1-sample runs)."""
    n = values.shape[0]
    out = np.zeros_like(values)
    if n < 2:
        return out
    first = np.zeros(n, bool)
    first[starts] = True
    last = np.zeros(n, bool)
    last[ends - 1] = True
    prev = np.where(first, np.arange(n), np.arange(n) - 1)
    nxt = np.where(last, np.arange(n), np.arange(n) + 1)
    span = (nxt - prev).astype(float)
    ok = span > 0
    out[ok] = (values[nxt[ok]] - values[prev[ok]]) / (span[ok, None] * dt_s)
    return out


# ---- TrackSet from metric, gridded arrays ---------------------------------------------------
def tracks_from_arrays(location: str, t0_s: float, frame, vehicle_id, x, y, length, width,
                       lane=None, vx=None, vy=None, ax=None, ay=None, *, original_id=None,
                       smooth: bool | str = True, smoothing_window_s: float = 2.0,
                       smoothing_order: int = 3, min_run_samples: int = MIN_RUN_SAMPLES,
                       source: str = "", synthetic: bool = False,
                       meta: dict | None = None, dt_s: float = DT_S) -> TrackSet:
    """Build a TrackSet from per-row arrays already in metres and on the ``dt_s`` grid.

    Rows are sorted by (vehicle_id, frame); duplicate (vehicle_id, frame) rows keep the first.
    A run is a stretch of consecutive frames of one vehicle. With ``smooth`` (default) x and y
    are Savitzky-Golay filtered per run and vx, vy, ax, ay come from the filter's derivatives
    (given vx..ay are then ignored); without it, x and y are kept, and each of vx..ay not
    given is a central difference inside the run (of x, y resp. of the velocities). Runs with fewer than ``min_run_samples`` samples are dropped.
    ``lane`` defaults to 0 (unknown), ``original_id`` to ``vehicle_id``.
    """
    frame = np.asarray(frame, dtype=np.int64)
    vid = np.asarray(vehicle_id, dtype=np.int64)
    n = frame.shape[0]
    cols = {"x": x, "y": y, "length": length, "width": width}
    arr = {k: np.broadcast_to(np.asarray(v, dtype=float), (n,)) for k, v in cols.items()}
    oid = vid if original_id is None else np.asarray(original_id, dtype=np.int64)
    lane_a = np.zeros(n, np.int16) if lane is None else np.asarray(lane).astype(np.int16)
    given = {k: (None if v is None else np.asarray(v, dtype=float))
             for k, v in (("vx", vx), ("vy", vy), ("ax", ax), ("ay", ay))}
    for k, a in list(arr.items()) + [(k, v) for k, v in given.items() if v is not None]:
        bad = ~np.isfinite(a)
        if bad.any():
            raise DataError(f"non-finite {k} in the track of vehicle {int(vid[np.argmax(bad)])}",
                            path=source or None, column=k)

    if n < 2 or np.all((vid[1:] > vid[:-1]) | ((vid[1:] == vid[:-1]) & (frame[1:] >= frame[:-1]))):
        order = np.arange(n)                # already sorted (the clean_tracks case)
    else:
        order = np.lexsort((frame, vid))
    dup = np.zeros(n, bool)
    if n > 1:
        fo, vo = frame[order], vid[order]
        dup[1:] = (fo[1:] == fo[:-1]) & (vo[1:] == vo[:-1])
    keep = order[~dup]
    frame, vid, oid, lane_a = frame[keep], vid[keep], oid[keep], lane_a[keep]
    arr = {k: a[keep] for k, a in arr.items()}
    given = {k: (None if v is None else v[keep]) for k, v in given.items()}

    starts, ends = run_bounds(new_runs(vid, frame))
    lengths = ends - starts
    min_n = max(min_run_samples, smoothing_order + 2 if smooth else 1)
    short = lengths < min_n
    if short.any():
        run_of = np.repeat(np.arange(starts.shape[0]), lengths)
        ok = ~short[run_of]
        frame, vid, oid, lane_a = frame[ok], vid[ok], oid[ok], lane_a[ok]
        arr = {k: a[ok] for k, a in arr.items()}
        given = {k: (None if v is None else v[ok]) for k, v in given.items()}
        starts, ends = run_bounds(new_runs(vid, frame))

    xy = np.stack([arr["x"], arr["y"]], axis=1)
    window = smoothing_window_samples(smoothing_window_s, dt_s)
    if smooth and xy.shape[0]:
        if smooth == Smoothing.CAUSAL:
            pos, vel, acc = causal_kalman_runs(xy, starts, ends, dt_s)
        else:
            pos, vel, acc = savgol_runs(xy, starts, ends, window, smoothing_order, dt_s)
    else:
        pos = xy
        vel = _gradient_runs(xy, starts, ends, dt_s)
        for c, k in enumerate(("vx", "vy")):
            if given[k] is not None:
                vel[:, c] = given[k]
        acc = _gradient_runs(vel, starts, ends, dt_s)
        for c, k in enumerate(("ax", "ay")):
            if given[k] is not None:
                acc[:, c] = given[k]

    info = dict(meta or {})
    info.update(rows=int(frame.shape[0]), runs=int(starts.shape[0]),
                runs_dropped_short=int(short.sum()), duplicates_dropped_grid=int(dup.sum()),
                smoothed=bool(smooth), smoothing_window_samples=window if smooth else 0,
                smoothing=str(Smoothing(smooth)) if isinstance(smooth, str) else
                ("centred" if smooth else "none"),
                smoothing_order=smoothing_order if smooth else 0)
    return TrackSet(location=location, t0_s=float(t0_s), frame=frame, vehicle_id=vid,
                    original_id=oid, x=pos[:, 0].copy(), y=pos[:, 1].copy(),
                    vx=vel[:, 0].copy(), vy=vel[:, 1].copy(), ax=acc[:, 0].copy(),
                    ay=acc[:, 1].copy(), lane=lane_a, length=arr["length"].copy(),
                    width=arr["width"].copy(), dt_s=dt_s, source=source, synthetic=synthetic,
                    meta=info)


def _pchip_runs(t: np.ndarray, x: np.ndarray, y: np.ndarray, r_starts: np.ndarray,
                r_ends: np.ndarray, gap: np.ndarray, runs: np.ndarray, g_starts: np.ndarray,
                g_ends: np.ndarray, g_t: np.ndarray, out_pos: tuple[np.ndarray, np.ndarray],
                out_vel: tuple[np.ndarray, np.ndarray] | None) -> None:
    """PCHIP of x, y of each run in ``runs`` at its grid times, written into ``out_*`` in place.

    Runs with the same sampling pattern (sample count, constant step, phase to the grid) share
    one ``PchipInterpolator`` over stacked columns, so regularly sampled data (e.g. 2 Hz) take a
    handful of calls; irregular runs get one call each.
    """
    if runs.shape[0] == 0:
        return
    a, b = r_starts[runs], r_ends[runs]
    n = b - a
    inner = np.ones(gap.shape[0], bool)
    inner[r_starts] = False                 # gap[i] is the step before sample i of the run
    g_in = np.where(inner, gap, -1)
    g_out = np.where(inner, gap, np.iinfo(np.int64).max)
    step_max = np.maximum.reduceat(g_in, r_starts)[np.searchsorted(r_starts, a)]
    step_min = np.minimum.reduceat(g_out, r_starts)[np.searchsorted(r_starts, a)]
    regular = step_max == step_min
    phase = g_t[g_starts] - t[a]            # first grid time after the first sample [ms]
    key = np.where(regular[:, None], np.stack([n, step_max, phase], 1), -1)
    key[~regular, 0] = -1 - np.arange(int((~regular).sum()))    # irregular: own group
    _, group = np.unique(key, axis=0, return_inverse=True)
    group = group.ravel()
    for gidx in np.unique(group):
        sel = np.flatnonzero(group == gidx)
        j0 = sel[0]
        ts = (t[a[j0]:b[j0]] - t[a[j0]]) / 1000.0
        idx = a[sel][None, :] + np.arange(n[j0])[:, None]           # (n, R)
        spline = PchipInterpolator(ts, np.concatenate([x[idx], y[idx]], axis=1), axis=0)
        m = g_ends[j0] - g_starts[j0]
        tq = (phase[j0] + np.arange(m) * GRID_MS) / 1000.0
        gi = g_starts[sel][None, :] + np.arange(m)[:, None]          # (m, R)
        r = sel.shape[0]
        val = spline(tq)
        out_pos[0][gi], out_pos[1][gi] = val[:, :r], val[:, r:]
        if out_vel is not None:
            der = spline.derivative()(tq)
            out_vel[0][gi], out_vel[1][gi] = der[:, :r], der[:, r:]


def reference_heading(vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """Heading [rad] along which front centre and centre are L/2 apart (one rule for the
    reader and the synthetic writer): atan2(vy, vx), faded to 0 below HEADING_FULL_SPEED."""
    vx, vy = np.asarray(vx, float), np.asarray(vy, float)
    fade = np.clip(np.hypot(vx, vy) / HEADING_FULL_SPEED, 0.0, 1.0)
    return np.clip(fade * np.arctan2(vy, np.maximum(vx, 1e-9)), -HEADING_MAX_RAD,
                   HEADING_MAX_RAD)


def reference_check(raw: pd.DataFrame) -> dict:
    """Same-lane leader pairs of the file (Preceding at the same Global_Time) and how many of
    them overlap by more than OVERLAP_TOL_M when Local_Y is read as the front centre
    (gap = dY - L_lead) or as the centre (gap = dY - (L_lead + L_ego) / 2)."""
    cols = ["Vehicle_ID", "Global_Time", "Local_Y", "v_Length", "Lane_ID"]
    if "Preceding" not in raw.columns:
        return {"pairs": 0, "overlaps_front": 0, "overlaps_centre": 0}
    ego = raw.loc[raw["Preceding"] > 0, cols + ["Preceding"]]
    lead = raw[cols].rename(columns={"Vehicle_ID": "Preceding"})
    m = ego.merge(lead, on=["Preceding", "Global_Time"], suffixes=("", "_lead"))
    m = m[m["Lane_ID"] == m["Lane_ID_lead"]]
    dy = (m["Local_Y_lead"] - m["Local_Y"]).to_numpy(float) * FT_TO_M
    l_lead = m["v_Length_lead"].to_numpy(float) * FT_TO_M
    l_ego = m["v_Length"].to_numpy(float) * FT_TO_M
    return {"pairs": int(len(m)),
            "overlaps_front": int(np.sum(dy - l_lead < -OVERLAP_TOL_M)),
            "overlaps_centre": int(np.sum(dy - 0.5 * (l_lead + l_ego) < -OVERLAP_TOL_M))}


def choose_reference(check: dict, reference_point: str) -> str:
    """'front' or 'centre': as asked, or for 'auto' front (the NGSIM definition) unless the
    file's own leader pairs refute it (overlaps above OVERLAP_SHARE, the centre reading none)."""
    if reference_point not in REFERENCE_POINTS:
        raise DataError(f"reference_point must be one of {', '.join(REFERENCE_POINTS)}, "
                        f"not {reference_point!r}", column="reference_point")
    if reference_point != "auto":
        return reference_point
    n = check["pairs"]
    refuted = n > 0 and check["overlaps_front"] > OVERLAP_SHARE * n \
        and check["overlaps_centre"] == 0
    return "centre" if refuted else "front"


def front_to_centre(x: np.ndarray, y: np.ndarray, length: np.ndarray, starts: np.ndarray,
                    ends: np.ndarray, smoothing_window_s: float = 2.0,
                    smoothing_order: int = 3, dt_s: float = DT_S, causal: bool = False
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """NGSIM front centre (x, y) [m] on the grid -> vehicle centre, plus d/dt of the shift.

    centre = front - L/2 (cos psi, sin psi), psi the heading of the SG-smoothed front velocity
    of the run, faded to 0 (the road direction) below ``HEADING_FULL_SPEED`` and clipped to
    +-``HEADING_MAX_RAD`` so a stopped car's noise does not swing its centre. Returns
    (x_c, y_c, dshift_x/dt, dshift_y/dt); the last two correct given (unsmoothed) velocities.
    """
    window = smoothing_window_samples(smoothing_window_s, dt_s)
    xy = np.stack([x, y], axis=1)
    if causal:          # the heading from data up to each sample (no look-ahead in the centre)
        _, vel, _ = causal_kalman_runs(xy, starts, ends, dt_s)
    else:
        _, vel, _ = savgol_runs(xy, starts, ends, window, smoothing_order, dt_s)
    psi = reference_heading(vel[:, 0], vel[:, 1])
    half = 0.5 * np.asarray(length, float)
    shift = np.stack([half * np.cos(psi), half * np.sin(psi)], axis=1)
    dshift = _gradient_runs(shift, starts, ends, dt_s)
    return x - shift[:, 0], y - shift[:, 1], dshift[:, 0], dshift[:, 1]


# ---- NGSIM records -> TrackSet --------------------------------------------------------------
def _nan_check(raw: pd.DataFrame, source: str) -> None:
    vals = raw[list(_NEEDED)]
    bad = vals.isna().to_numpy()
    if bad.any():
        i, j = np.argwhere(bad)[0]
        line = int(raw.index[i]) if raw.index.name == "line" else None
        vid = raw["Vehicle_ID"].iloc[i]
        raise DataError(f"NaN {_NEEDED[j]} in the record of vehicle {vid}", path=source or None,
                        line=line, column=_NEEDED[j])


def clean_tracks(raw: pd.DataFrame, location: str, source: str = "", *,
                 smoothing_window_s: float = 2.0, smoothing_order: int = 3,
                 synthetic: bool = False, smooth: bool = True,
                 reference_point: str = "auto") -> TrackSet:
    """Clean raw NGSIM records (``read_ngsim`` output, NGSIM units) into a smoothed TrackSet.

    See the module docstring for the steps. ``smooth=False`` stops after the PCHIP resampling
    (velocities then from the spline's derivative; central differences for runs already on the
    10 Hz grid), which reproduces the raw samples that lie on the grid. ``meta`` counts raw
    rows, dropped duplicates, reused-id passes and runs, and the reference point of Local_Y
    (``reference_point``: 'front', 'centre' or 'auto', see the module doc). Ids must stay below
    ``PASS_ID_OFFSET`` (NGSIM ids do) for the pass ids to be unique.
    """
    source = source or str(raw.attrs.get("source", ""))
    missing = [c for c in _NEEDED if c not in raw.columns]
    if missing:
        raise DataError(f"raw records lack column {missing[0]}", path=source or None,
                        column=missing[0])
    if len(raw) == 0:
        raise DataError("no records to clean (empty window)", path=source or None)
    _nan_check(raw, source)
    vid_raw = raw["Vehicle_ID"].to_numpy(np.int64)
    t_raw = raw["Global_Time"].to_numpy(np.int64)
    order = np.lexsort((t_raw, vid_raw))   # stable: equal keys keep file order
    vid, t = vid_raw[order], t_raw[order]
    n = vid.shape[0]
    dup = np.zeros(n, bool)
    dup[1:] = (vid[1:] == vid[:-1]) & (t[1:] == t[:-1])
    order = order[~dup]
    vid, t = vid[~dup], t[~dup]
    n = vid.shape[0]
    x_m = raw["Local_Y"].to_numpy(float)[order] * FT_TO_M
    y_m = -raw["Local_X"].to_numpy(float)[order] * FT_TO_M
    length_m = raw["v_Length"].to_numpy(float)[order] * FT_TO_M
    width_m = raw["v_Width"].to_numpy(float)[order] * FT_TO_M
    lane_raw = raw["Lane_ID"].to_numpy(np.int64)[order]

    new_vid = np.ones(n, bool)
    new_vid[1:] = vid[1:] != vid[:-1]
    gap = np.zeros(n, np.int64)
    gap[1:] = t[1:] - t[:-1]
    new_pass = new_vid | (gap > PASS_GAP_MS)
    pass_count = np.cumsum(new_pass)
    first_pass_count = pass_count[np.flatnonzero(new_vid)]
    k = pass_count - np.repeat(first_pass_count, np.diff(np.append(np.flatnonzero(new_vid), n)))
    pass_vid = vid + PASS_ID_OFFSET * k
    new_run = new_pass | (gap > RUN_GAP_MS)
    r_starts, r_ends = run_bounds(new_run)

    # grid of every run: multiples of GRID_MS inside [first, last] sample time
    g_first = -(-t[r_starts] // GRID_MS) * GRID_MS
    g_last = (t[r_ends - 1] // GRID_MS) * GRID_MS
    g_count = np.maximum((g_last - g_first) // GRID_MS + 1, 0)
    n_raw_run = r_ends - r_starts
    usable = (g_count >= max(MIN_RUN_SAMPLES, smoothing_order + 2)) & (n_raw_run >= 2)
    g_run = np.repeat(np.flatnonzero(usable), g_count[usable])
    g_off = np.arange(g_run.shape[0]) - np.repeat(np.cumsum(g_count[usable]) - g_count[usable],
                                                  g_count[usable])
    g_t = g_first[g_run] + g_off * GRID_MS
    g_starts = np.cumsum(g_count[usable]) - g_count[usable]
    g_ends = g_starts + g_count[usable]

    # PCHIP per run, except runs already on the grid at 100 ms spacing (copied as they are)
    gx = np.empty(g_t.shape[0])
    gy = np.empty(g_t.shape[0])
    gvx = np.empty(g_t.shape[0])
    gvy = np.empty(g_t.shape[0])
    on_grid = t % GRID_MS == 0
    step_ok = np.ones(n, bool)
    step_ok[1:] = (gap[1:] == GRID_MS) | new_run[1:]
    seg_bad = np.add.reduceat((~on_grid | ~step_ok).astype(np.int64), r_starts) > 0
    run_ids = np.flatnonzero(usable)
    direct = ~seg_bad[run_ids]
    if direct.any():
        gi = _ranges(g_starts[direct], g_ends[direct])
        ri = _ranges(r_starts[run_ids[direct]], r_ends[run_ids[direct]])
        gx[gi], gy[gi] = x_m[ri], y_m[ri]
        if not smooth:
            v = _gradient_runs(np.stack([x_m, y_m], 1), r_starts, r_ends, GRID_MS / 1000.0)
            gvx[gi], gvy[gi] = v[ri, 0], v[ri, 1]
    _pchip_runs(t, x_m, y_m, r_starts, r_ends, gap, run_ids[~direct], g_starts[~direct],
                g_ends[~direct], g_t, (gx, gy), None if smooth else (gvx, gvy))

    # lane: Lane_ID of the nearest raw sample of the same run
    base = r_starts[g_run]
    hi = r_ends[g_run] - 1
    run_of_raw = np.repeat(np.arange(r_starts.shape[0]), n_raw_run)
    key_r = run_of_raw.astype(np.int64) * (1 << 42) + (t - t[r_starts][run_of_raw])
    key_g = g_run.astype(np.int64) * (1 << 42) + (g_t - t[r_starts][g_run])
    right = np.clip(np.searchsorted(key_r, key_g, side="left"), base, hi)
    left = np.clip(right - 1, base, hi)
    nearer_left = np.abs(t[left] - g_t) <= np.abs(t[right] - g_t)
    g_lane = lane_raw[np.where(nearer_left, left, right)]

    # per-pass median length and width
    pass_codes, pass_idx = np.unique(pass_vid, return_inverse=True)
    med = pd.DataFrame({"p": pass_idx, "l": length_m, "w": width_m}).groupby("p").median()
    g_pass = pass_idx[r_starts][g_run]
    g_len = med["l"].to_numpy()[g_pass]
    g_wid = med["w"].to_numpy()[g_pass]

    if g_t.shape[0] == 0:
        raise DataError("no track has enough samples for the 0.1 s grid (empty window)",
                        path=source or None)
    check = reference_check(raw)
    reference = choose_reference(check, reference_point)
    if reference == "front":
        gx, gy, dsx, dsy = front_to_centre(gx, gy, g_len, g_starts, g_ends, smoothing_window_s,
                                           smoothing_order, GRID_MS / 1000.0,
                                           causal=smooth == Smoothing.CAUSAL)
        if not smooth:
            gvx, gvy = gvx - dsx, gvy - dsy
    t0_ms = int(g_t.min())
    frame = (g_t - t0_ms) // GRID_MS
    n_passes = int(new_pass.sum())
    meta = {
        "rows_raw": int(len(raw)), "duplicates_dropped": int(dup.sum()),
        "vehicles_raw": int(new_vid.sum()), "passes": n_passes,
        "reused_id_passes": n_passes - int(new_vid.sum()),
        "raw_runs": int(r_starts.shape[0]), "raw_runs_dropped_short": int((~usable).sum()),
        "runs_interpolated": int((~direct).sum()), "t0_ms": t0_ms,
        "reference_point": reference, "reference_asked": reference_point,
        "leader_pairs": check["pairs"], "overlaps_if_front": check["overlaps_front"],
        "overlaps_if_centre": check["overlaps_centre"],
    }
    ts = tracks_from_arrays(location, t0_ms / 1000.0, frame, pass_vid[r_starts][g_run], gx, gy,
                            g_len, g_wid, lane=g_lane,
                            vx=None if smooth else gvx, vy=None if smooth else gvy,
                            original_id=vid[r_starts][g_run], smooth=smooth,
                            smoothing_window_s=smoothing_window_s,
                            smoothing_order=smoothing_order, source=source,
                            synthetic=synthetic, meta=meta)
    return ts


def load_tracks(path: str | Path, location: str | None = None, **clean_kw) -> TrackSet:
    """``read_ngsim`` + ``clean_tracks`` in one call.

    The location is ``location`` if given, else the file's single ``Location`` value (export),
    else a guess from the file name (``i80``/``us101``); otherwise DataError.
    """
    path = Path(path)
    raw = read_ngsim(path, location)
    if location is not None:
        loc = normalize_location(location)
    else:
        locs = [v for v in pd.unique(raw["Location"]) if v]
        if len(locs) > 1:
            raise DataError(f"file holds several locations ({', '.join(sorted(locs))}): "
                            "pass location=", path=str(path), column="Location")
        loc = locs[0] if locs else guess_location(path)
        if loc is None:
            raise DataError("cannot tell the location: pass location= ('us-101', 'i-80')",
                            path=str(path))
    return clean_tracks(raw, loc, source=str(path), **clean_kw)
