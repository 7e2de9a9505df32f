"""Choosing the causal state filter's noise on validation data (``core.smoothing``).

    python -m drivirl_nodes.pipeline.state_filter_study --data DIR

The validation data are the CommonRoad US-101 scenarios; the I-80 file, whose windows the
clean protocol tests on, is scored with the chosen setting for information only and never
enters the choice. Positions are the files' own (unsmoothed) positions on the 0.1 s grid. The
target of a causal estimate at t is the centred 2 s Savitzky-Golay estimate at t (the reference's
state, which also sees 1 s of future: usable to score a filter offline, never at run time), at
rows with the causal filter's full 2 s of history and 1 s of future. Criterion per axis: RMS
velocity error [m/s] + RMS acceleration error [m/s^2]; x chooses (q_x, r), y then q_y.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from drivirl_nodes.core.commonroad import read_commonroad
from drivirl_nodes.core.smoothing import KalmanConfig, causal_kalman_runs, causal_savgol_runs
from drivirl_nodes.core.tracks import load_tracks, new_runs, run_bounds, savgol_runs
from drivirl_nodes.core.types import TrackSet
from drivirl_nodes.pipeline.datasets import commonroad_files, data_dir, i80_file

Q_X = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
Q_Y = (0.01, 0.03, 0.1, 0.3, 1.0)
R_M = (0.01, 0.03, 0.1, 0.3)
WINDOW, ORDER, FUTURE = 21, 3, 10


@dataclass(frozen=True)
class FilterScore:
    """RMS errors [m/s, m/s^2] of a causal filter against the centred estimate."""

    label: str
    vx: float
    ax: float
    vy: float
    ay: float
    rows: int


def _runs(tracks: TrackSet) -> tuple[np.ndarray, np.ndarray]:
    return run_bounds(new_runs(tracks.vehicle_id, tracks.frame))


def score(tracks_list: Sequence[TrackSet], label: str, filt) -> FilterScore:
    """Errors of ``filt(xy, starts, ends, dt) -> (pos, vel, acc)`` on unsmoothed tracks."""
    err = {k: [] for k in ("vx", "ax", "vy", "ay")}
    for t in tracks_list:
        xy = np.stack([t.x, t.y], axis=1)
        s, e = _runs(t)
        keep = (e - s) >= WINDOW + FUTURE
        if not keep.any():
            continue
        _, vc, ac = savgol_runs(xy, s, e, WINDOW, ORDER, t.dt_s)
        _, v, a = filt(xy, s, e, t.dt_s)
        run_of = np.repeat(np.arange(s.shape[0]), e - s)
        pos = np.arange(xy.shape[0]) - s[run_of]
        ok = keep[run_of] & (pos >= WINDOW - 1) & (pos < (e - s)[run_of] - FUTURE)
        for c, ax_ in ((0, "x"), (1, "y")):
            err["v" + ax_].append(v[ok, c] - vc[ok, c])
            err["a" + ax_].append(a[ok, c] - ac[ok, c])
    rms = {k: float(np.sqrt(np.mean(np.concatenate(v) ** 2))) if v else float("nan")
           for k, v in err.items()}
    n = int(sum(x.size for x in err["vx"]))
    return FilterScore(label, rms["vx"], rms["ax"], rms["vy"], rms["ay"], n)


def kalman(cfg: KalmanConfig):
    return lambda xy, s, e, dt: causal_kalman_runs(xy, s, e, dt, cfg)


def one_sided_savgol(xy, s, e, dt):
    return causal_savgol_runs(xy, s, e, WINDOW, ORDER, dt)


def choose(validation: Sequence[TrackSet]) -> tuple[KalmanConfig, list[FilterScore]]:
    """The grid on the validation tracks and the chosen KalmanConfig."""
    base = KalmanConfig()
    rows = []
    best_x = None
    for r in R_M:
        for q in Q_X:
            cfg = replace(base, q_x=q, r_m=r)
            sc = score(validation, f"kalman q_x={q:g} r={r:g}", kalman(cfg))
            rows.append(sc)
            if best_x is None or sc.vx + sc.ax < best_x[0]:
                best_x = (sc.vx + sc.ax, cfg)
    best_y = None
    for q in Q_Y:
        cfg = replace(best_x[1], q_y=q)
        sc = score(validation, f"kalman q_y={q:g} (q_x={cfg.q_x:g}, r={cfg.r_m:g})", kalman(cfg))
        rows.append(sc)
        if best_y is None or sc.vy + sc.ay < best_y[0]:
            best_y = (sc.vy + sc.ay, cfg)
    return best_y[1], rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    a = ap.parse_args(argv)
    root = data_dir(a.data)
    val = [read_commonroad(p, smooth=False)[0] for p in commonroad_files(root)]
    cfg, rows = choose(val)
    rows.insert(0, score(val, "one-sided SG (2 s, cubic)", one_sided_savgol))
    print(f"validation: {len(val)} CommonRoad US-101 scenarios; RMS error against the centred "
          "2 s SG estimate (m/s, m/s^2)")
    print("| filter | v_x | a_x | v_y | a_y | rows |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r.label} | {r.vx:.3f} | {r.ax:.3f} | {r.vy:.3f} | {r.ay:.3f} | {r.rows} |")
    print(f"chosen: q_x {cfg.q_x:g} m^2/s^5, q_y {cfg.q_y:g} m^2/s^5, r {cfg.r_m:g} m")
    i80 = i80_file(root)
    if i80.exists():
        t = load_tracks(i80, smooth=False)
        for label, f in (("one-sided SG", one_sided_savgol), ("chosen Kalman", kalman(cfg)),
                         ("default Kalman", kalman(KalmanConfig()))):
            r = score([t], label, f)
            print(f"I-80 (information only, not used in the choice), {label}: v_x {r.vx:.3f}, "
                  f"a_x {r.ax:.3f}, v_y {r.vy:.3f}, a_y {r.ay:.3f} ({r.rows} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
