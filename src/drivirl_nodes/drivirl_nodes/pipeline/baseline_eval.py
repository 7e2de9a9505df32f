"""The baselines in the protocol: FDE and lane-change rate per window, their tables, and the
calibration of the calibrated MOBIL on training windows only.

Lane-change rate = share of 5 s windows whose last step is in another lane than step 0, for
each baseline and for the humans (the same rule, ``core.baselines.changes_lane``).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from drivirl_nodes.core.baselines import human_changes_lane, human_outcome
from drivirl_nodes.core.drivers import baseline_names, baseline_outcome
from drivirl_nodes.core.idm import MOBILParams
from drivirl_nodes.core.metrics import mean_std_ci, paired_t_test
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.types import Scene
from drivirl_nodes.pipeline.results import (
    BaselineScores,
    DriverRow,
    LaneChanges,
    per_driver,
)
from drivirl_nodes.pipeline.sources import source_group

# the baseline the others are compared with (paired t-test over drivers)
REFERENCE_BASELINE = "constant_velocity"


@dataclass(frozen=True)
class BaselineWindows:
    """Per-window results of every baseline on a list of scenes (arrays (S,))."""

    fde_m: dict[str, np.ndarray]
    lane_change: dict[str, np.ndarray]      # baseline name -> bool; "human" -> the log's
    hov_entries: dict[str, np.ndarray]      # name -> bool: ends in an HOV lane, began outside


def evaluate_baselines(scenes: Sequence[Scene], road: Road, step: int | None = None,
                       names: Sequence[str] | None = None, **kwargs) -> BaselineWindows:
    """FDE [m], lane-change and HOV-entry flags per scene of each baseline (default: every
    registered one, ``core.drivers``), and the humans'."""
    fde, lc, hov = {}, {}, {}
    for name in baseline_names() if names is None else names:
        out = [baseline_outcome(s, road, name, step, **kwargs) for s in scenes]
        fde[name] = np.array([o.fde_m for o in out], float)
        lc[name] = np.array([o.lane_change for o in out], bool)
        hov[name] = np.array([o.entered_hov for o in out], bool)
    human = [human_outcome(s, road, step) for s in scenes]
    lc["human"] = np.array([o.lane_change for o in human], bool)
    hov["human"] = np.array([o.entered_hov for o in human], bool)
    return BaselineWindows(fde, lc, hov)


def baseline_scores(w: BaselineWindows) -> tuple[dict[str, BaselineScores], LaneChanges]:
    """A driver's scores of each baseline (mean FDE, lane changes, HOV entries over its
    windows) and the humans' lane changes."""
    def windows(name: str) -> LaneChanges:
        return LaneChanges(int(w.lane_change[name].sum()), int(w.hov_entries[name].sum()))
    scores = {name: BaselineScores(float(np.mean(v)) if v.size else np.nan, windows(name))
              for name, v in w.fde_m.items()}
    return scores, windows("human")


def baseline_tables(rows: Sequence[DriverRow]) -> pd.DataFrame:
    """Per source (and all): each baseline's HL (mean of per-driver means), p vs the reference
    (constant velocity, paired),
    lane-change rate over windows, HOV entries; the humans' rate beside them."""
    out = []
    if not len(rows):
        return pd.DataFrame(out)
    src = [source_group(r.location) for r in rows]
    # the reference first, then the others in registry order (those the rows hold)
    names = [REFERENCE_BASELINE, *(n for n in baseline_names()
                                   if n != REFERENCE_BASELINE and any(n in r.baselines
                                                                      for r in rows))]
    nan = BaselineScores(np.nan, LaneChanges(0, 0))
    for s in [*sorted(set(src)), "all"]:
        d = list(rows) if s == "all" else [r for r, g in zip(rows, src) if g == s]
        n_win = int(sum(r.n_test for r in d))
        ref = per_driver(d, lambda r: r.baselines.get(REFERENCE_BASELINE, nan).hl_test_m)
        for name in [*names, "human"]:
            if name == "human":
                hl, win = np.full(len(d), np.nan), [r.human for r in d]
            else:
                b = [r.baselines.get(name, nan) for r in d]
                hl, win = np.array([x.hl_test_m for x in b], float), [x.windows for x in b]
            st = mean_std_ci(hl) if name != "human" else {"mean": np.nan}
            p = paired_t_test(hl, ref)["p"] if name not in ("human", REFERENCE_BASELINE) \
                else np.nan
            lc = int(sum(x.lane_changes for x in win))
            hov = int(sum(x.hov_entries for x in win))
            out.append({"source": s, "method": name, "drivers": len(d), "windows": n_win,
                        "hl_mean": st["mean"], "p_vs_cv": p,
                        "lane_change_rate": lc / n_win if n_win else np.nan,
                        "hov_entries": hov})
    return pd.DataFrame(out)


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
