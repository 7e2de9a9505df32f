"""The baselines in the protocol: FDE and lane-change rate per window, their tables, and the
calibration of the calibrated MOBIL on training windows only.

Lane-change rate = share of 5 s windows whose last step is in another lane than step 0, for
each baseline and for the humans (the same rule, ``core.baselines.changes_lane``).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import pandas as pd

from drivirl_nodes.core.baselines import (BASELINE_NAMES, baseline_outcome, calibrated_mobil,
                                          human_changes_lane, human_outcome)
from drivirl_nodes.core.idm import MOBILParams
from drivirl_nodes.core.metrics import mean_std_ci, paired_t_test
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.types import Scene

BASELINE_LABEL = {"constant_velocity": "constant velocity", "idm": "IDM only",
                  "idm_mobil": "IDM+MOBIL (paper parameters)",
                  "idm_mobil_calibrated": "IDM+MOBIL (calibrated)"}


@dataclass(frozen=True)
class BaselineWindows:
    """Per-window results of every baseline on a list of scenes (arrays (S,))."""

    fde_m: dict[str, np.ndarray]
    lane_change: dict[str, np.ndarray]      # baseline name -> bool; "human" -> the log's
    hov_entries: dict[str, np.ndarray]      # name -> bool: ends in an HOV lane, began outside


def evaluate_baselines(scenes: Sequence[Scene], road: Road, step: int | None = None,
                       names: Sequence[str] = BASELINE_NAMES, **kwargs) -> BaselineWindows:
    """FDE [m], lane-change and HOV-entry flags per scene of each baseline, and the humans'."""
    fde, lc, hov = {}, {}, {}
    for name in names:
        out = [baseline_outcome(s, road, name, step, **kwargs) for s in scenes]
        fde[name] = np.array([o.fde_m for o in out], float)
        lc[name] = np.array([o.lane_change for o in out], bool)
        hov[name] = np.array([o.entered_hov for o in out], bool)
    human = [human_outcome(s, road, step) for s in scenes]
    lc["human"] = np.array([o.lane_change for o in human], bool)
    hov["human"] = np.array([o.entered_hov for o in human], bool)
    return BaselineWindows(fde, lc, hov)


def baseline_row(w: BaselineWindows) -> dict:
    """Per-driver row fields: mean FDE and lane-change share of each baseline and the human."""
    row = {}
    for name, v in w.fde_m.items():
        row[f"{name}_hl_test"] = float(np.mean(v)) if v.size else np.nan
    for name, v in w.lane_change.items():
        row[f"{name}_lc_test"] = int(v.sum())
        row[f"{name}_hov_entries_test"] = int(w.hov_entries[name].sum())
    return row


def source_of(location: str) -> str:
    return "commonroad" if str(location).startswith("commonroad") else str(location)


def baseline_tables(rows: pd.DataFrame) -> pd.DataFrame:
    """Per source (and all): each baseline's HL (mean of per-driver means), p vs CV (paired),
    lane-change rate over windows, HOV entries; the humans' rate beside them."""
    out = []
    if not len(rows):
        return pd.DataFrame(out)
    src = rows["location"].map(source_of)
    for s in [*sorted(src.unique()), "all"]:
        d = rows if s == "all" else rows[src == s]
        n_win = int(d["n_test"].sum())
        cv = d["constant_velocity_hl_test"].to_numpy(float)
        for name in [*BASELINE_NAMES, "human"]:
            hl = d[f"{name}_hl_test"].to_numpy(float) if name != "human" else np.full(len(d),
                                                                                     np.nan)
            st = mean_std_ci(hl) if name != "human" else {"mean": np.nan}
            p = paired_t_test(hl, cv)["p"] if name not in ("human", "constant_velocity") \
                else np.nan
            lc = int(d[f"{name}_lc_test"].sum()) if f"{name}_lc_test" in d else 0
            hov = int(d[f"{name}_hov_entries_test"].sum()) if f"{name}_hov_entries_test" in d \
                else 0
            out.append({"source": s, "method": name, "drivers": len(d), "windows": n_win,
                        "hl_mean": st["mean"], "p_vs_cv": p,
                        "lane_change_rate": lc / n_win if n_win else np.nan,
                        "hov_entries": hov})
    return pd.DataFrame(out)


def format_baseline_table(t: pd.DataFrame) -> list[str]:
    """Markdown lines of :func:`baseline_tables`."""
    from drivirl_nodes.pipeline.protocol import _f
    lines = ["", "## Baselines by source: human likeness [m] and lane changes (test windows)", "",
             "| source | method | drivers | windows | HL mean | p vs CV (paired) | "
             "lane-change rate | HOV entries |", "|---|---|---|---|---|---|---|---|"]
    for _, r in t.iterrows():
        label = BASELINE_LABEL.get(r["method"], "humans (log)")
        lines.append(f"| {r['source']} | {label} | {r['drivers']} | {r['windows']} | "
                     f"{_f(r['hl_mean'])} | {_f(r['p_vs_cv'], 4)} | "
                     f"{_f(100 * r['lane_change_rate'], 1)} % | {r['hov_entries']} |")
    lines.append("\nLane-change rate: share of windows whose last step is in another lane than "
                 "step 0 (the same rule for the baselines and the logs). Calibrated MOBIL: "
                 "config/mobil.yaml, fitted on training windows only.")
    return lines


# ---- calibration on training windows ----------------------------------------------------
def calibration_grid(base: MOBILParams, biases: Sequence[float],
                     right_biases: Sequence[float]) -> list[MOBILParams]:
    return [replace(base, keep_lane_bias=b, keep_right_bias=r) for b in biases
            for r in right_biases if r <= b + base.a_threshold]


def calibrate(train: Sequence[tuple[Scene, Road]], grid: Sequence[MOBILParams],
              step: int | None = None) -> pd.DataFrame:
    """Lane-change rate and mean FDE of IDM+MOBIL per grid setting on training windows, with
    the humans' rate; sorted by |rate - human rate|, then FDE."""
    human = np.mean([human_changes_lane(s, r, step) for s, r in train])
    out = []
    for m in grid:
        res = [baseline_outcome(s, r, "idm_mobil", step, mobil=m) for s, r in train]
        rate = float(np.mean([o.lane_change for o in res]))
        out.append({"keep_lane_bias": m.keep_lane_bias, "keep_right_bias": m.keep_right_bias,
                    "rate": rate, "human_rate": float(human),
                    "fde_mean": float(np.mean([o.fde_m for o in res]))})
    df = pd.DataFrame(out)
    df["rate_error"] = (df["rate"] - df["human_rate"]).abs()
    return df.sort_values(["rate_error", "fde_mean"], kind="stable").reset_index(drop=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the calibration grid on the clean protocol's training windows (never test)."""
    from drivirl_nodes.pipeline import protocol as P
    ap = argparse.ArgumentParser(description="Calibrate MOBIL's keep-lane bias on training "
                                 "windows (clean protocol split) of I-80 and CommonRoad.")
    ap.add_argument("--data", required=True)
    ap.add_argument("--biases", type=float, nargs="+",
                    default=[0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.5, 2.0, 3.0])
    ap.add_argument("--right-biases", type=float, nargs="+", default=[0.0, 0.3])
    a = ap.parse_args(argv)
    sources = P.load_sources(a.data)
    config = P.ProtocolConfig.clean()
    ev, _ = P.eligible_drivers(sources, config)
    train = [(s, sources[si][1]) for si, vid in ev
             for s in P.driver_split(sources[si][0], sources[si][1], vid, config)[0]]
    base = replace(calibrated_mobil(), keep_lane_bias=0.0, keep_right_bias=0.0)
    grid = calibration_grid(base, a.biases, a.right_biases)
    step = P._baseline_step(config)
    by_src: dict[str, list] = {}
    for s, r in train:
        by_src.setdefault(source_of(s.location), []).append((s, r))
    print(f"training windows: {len(train)} "
          + ", ".join(f"{k} {len(v)}" for k, v in sorted(by_src.items())))
    df = calibrate(train, grid, step)
    print(df.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    best = df.iloc[0]
    for k, v in sorted(by_src.items()):
        m = replace(base, keep_lane_bias=best.keep_lane_bias,
                    keep_right_bias=best.keep_right_bias)
        one = calibrate(v, [m], step).iloc[0]
        print(f"{k}: chosen setting rate {one.rate:.3f} vs human {one.human_rate:.3f}, "
              f"train FDE {one.fde_mean:.3f} m")
    print(f"chosen: keep_lane_bias {best.keep_lane_bias}, keep_right_bias "
          f"{best.keep_right_bias} (rate {best.rate:.3f} vs human {best.human_rate:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
