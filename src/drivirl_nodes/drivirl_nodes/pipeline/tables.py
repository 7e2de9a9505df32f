"""The protocol's tables in the paper's form (Fig. 7, Tables 1-3, baselines), the paired
comparisons and the run's data note: everything that turns a ProtocolResult into numbers and text.

It reads results, it never runs the protocol (``pipeline.protocol`` computes, this formats).
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from drivirl_nodes.core.drivers import driver_models
from drivirl_nodes.core.drivers import label as model_label
from drivirl_nodes.core.metrics import mean_std_ci, paired_t_test
from drivirl_nodes.pipeline.baseline_eval import REFERENCE_BASELINE, baseline_tables
from drivirl_nodes.pipeline.protocol_config import VARIANTS, all_variants
from drivirl_nodes.pipeline.results import DriverRow, LearnedScores, per_driver
from drivirl_nodes.pipeline.sources import source_group

# the paper's published numbers (docs/method.md §18)
PAPER_TABLE1 = {"proposed": (1.572, -2.062, 2.066), "no_interaction": (1.708, -2.145, 2.199),
                "no_reactive": (1.533, -2.016, 2.145)}
PAPER_TABLE2 = {"proposed": (2.231, -2.411, 2.681), "no_interaction": (2.473, -2.474, 3.410),
                "no_reactive": (2.161, -2.381, 3.174)}
# Table 3: (variant learned on, model) -> the paper's (HL train, LL train, HL test)
PAPER_TABLE3 = {("proposed", "personalized"): (None, None, 2.316),
                ("proposed", "general"): (None, None, 2.722),
                ("forecast", "personalized"): (1.938, -2.181, 2.354),
                ("forecast", "general"): (2.266, -2.429, 3.158)}



def nanmean(v) -> float:
    v = np.asarray(v, float)
    return float(np.nanmean(v)) if v.size and np.isfinite(v).any() else float("nan")


def _learned(rows: Sequence[DriverRow], model: str, variant: str,
             value: Callable[[LearnedScores], float]) -> np.ndarray:
    """(n,) a learned model's ``value`` on a variant, per driver."""
    return per_driver(rows, lambda r: value(r.scores(model, variant)))


def _stat_row(label: str, values: np.ndarray, paper: float | None) -> dict:
    s = mean_std_ci(values)
    return {"method": label, "n_drivers": s["n"], "mean": s["mean"], "std": s["std"],
            "ci_low": s["ci_low"], "ci_high": s["ci_high"],
            "paper": np.nan if paper is None else paper}


@dataclass(frozen=True)
class Headline:
    """One Fig. 7 method: a registered driver model and where its test HL is in a row."""

    name: str
    label: str
    paper_hl_m: float | None
    learned: bool

    def hl_test(self, row: DriverRow) -> float:
        """The driver's test HL [m] of this method (learned: the proposed variant's)."""
        if self.learned:
            return row.scores(self.name, "proposed").hl_test_m
        b = row.baselines.get(self.name)
        return np.nan if b is None else b.hl_test_m

    def values(self, rows: Sequence[DriverRow]) -> np.ndarray:
        """(n,) the test HL [m] of every driver."""
        return per_driver(rows, self.hl_test)

    def held_by(self, rows: Sequence[DriverRow]) -> bool:
        """Some row holds this method (a learned model's scores, or the baseline's)."""
        return any((self.name, "proposed") in r.learned if self.learned
                   else self.name in r.baselines for r in rows)


def headline(rows: Sequence[DriverRow] | None = None) -> tuple[Headline, ...]:
    """The Fig. 7 methods from the driver registry (learned models on the proposed variant,
    baselines), in registry order; with ``rows``, those the rows hold."""
    out = tuple(Headline(m.name, m.label, m.paper_hl_m, m.needs_weights)
                for m in driver_models() if m.needs_weights or m.predict is not None)
    if not rows:
        return out
    return tuple(h for h in out if h.held_by(rows))


def common_drivers(rows: Sequence[DriverRow]) -> np.ndarray:
    """(n,) bool: drivers with a finite test HL for every headline method (one driver set)."""
    ok = np.ones(len(rows), bool)
    for h in headline(rows):
        ok &= np.isfinite(h.values(rows))
    return ok


@dataclass(frozen=True)
class PairedComparison:
    """A paired t-test of method a against method b over the same drivers, with its direction."""

    a: str
    b: str
    n: int
    mean_diff_m: float           # mean over drivers of HL(a) - HL(b) [m]
    t: float
    p: float

    @property
    def statement(self) -> str:
        if not np.isfinite(self.p):
            if self.n >= 2 and self.mean_diff_m == 0.0:
                return (f"{self.a}: the same test HL as {self.b} on all {self.n} drivers "
                        "(the shrunk weights rank the same top-3 candidates)")
            return f"{self.a} vs {self.b}: not testable ({self.n} drivers)"
        word = "worse" if self.mean_diff_m > 0 else "better"
        sig = "significant at 0.05" if self.p < 0.05 else "not significant at 0.05"
        return (f"{self.a} {word} than {self.b} by {abs(self.mean_diff_m):.3f} m "
                f"(paired t-test over {self.n} drivers: t = {self.t:.2f}, p = {self.p:.2g}, {sig})")


def compare(rows: Sequence[DriverRow], a: str, b: str) -> PairedComparison:
    """Paired comparison of two headline methods (by label) on the common drivers."""
    heads = {h.label: h for h in headline(rows)}
    ok = common_drivers(rows)
    x, y = heads[a].values(rows)[ok], heads[b].values(rows)[ok]
    if ok.sum() < 2 or np.allclose(x, y):
        d = float(np.mean(x - y)) if ok.any() else float("nan")
        return PairedComparison(a, b, int(ok.sum()), d, float("nan"), float("nan"))
    tt = paired_t_test(x, y)
    return PairedComparison(a, b, tt["n"], tt["mean_diff"], tt["t"], tt["p"])


def extra_variants(variants: Sequence[str]) -> tuple[str, ...]:
    """The run's variants beyond the paper's four (feature sets: ``extended``, registered)."""
    return tuple(v for v in all_variants() if v in variants and v not in VARIANTS)


def make_tables(rows: Sequence[DriverRow], variants: Sequence[str]) -> dict[str, pd.DataFrame]:
    """The paper's Fig. 7 (plain and shrunk personalized, general, baselines, on the same
    drivers) and Tables 1-3 from the per-driver rows (mean over drivers)."""
    ok = common_drivers(rows)
    heads = headline(rows)
    f7 = pd.DataFrame([_stat_row(h.label, h.values(rows)[ok], h.paper_hl_m) for h in heads])
    general = model_label("general")
    tests = [compare(rows, h.label, general) if h.learned and h.name != "general" else None
             for h in heads]
    f7["t_vs_general"] = [t.t if t else np.nan for t in tests]
    f7["p_vs_general"] = [t.p if t else np.nan for t in tests]
    f7["diff_vs_general"] = [t.mean_diff_m if t else (0.0 if h.name == "general" else np.nan)
                             for t, h in zip(tests, heads)]
    reference = next((h for h in headline() if h.name == REFERENCE_BASELINE), None)
    ref = (reference.values(rows) if reference else np.full(len(rows), np.nan))[ok]
    with np.errstate(divide="ignore", invalid="ignore"):      # identical pairs: p is NaN
        f7["p_vs_cv"] = [paired_t_test(h.values(rows)[ok], ref)["p"]
                         if not h.learned and h.name != REFERENCE_BASELINE
                         and np.isfinite(ref).sum() >= 2 else np.nan for h in heads]
    same = [r for r, keep in zip(rows, ok) if keep]     # Tables 1-3 on the same drivers as Fig. 7

    def table(model: str, paper: dict) -> pd.DataFrame:
        out = []
        for v in ("proposed", "no_interaction", "no_reactive") + extra_variants(variants):
            pub = paper.get(v, (np.nan, np.nan, np.nan))
            hl_test = _learned(same, model, v, lambda s: s.hl_test_m)
            out.append({"method": v,
                        "hl_train": nanmean(_learned(same, model, v, lambda s: s.hl_train_m)),
                        "hl_train_no_human": nanmean(_learned(same, model, v,
                                                              lambda s: s.hl_train_no_human_m)),
                        "ll_train": nanmean(_learned(same, model, v, lambda s: s.ll_train)),
                        "hl_test": nanmean(hl_test),
                        "hl_test_valid_demos": nanmean(_learned(same, model, v,
                                                                lambda s: s.hl_test_valid_m)),
                        "n_drivers": int(np.isfinite(hl_test).sum()),
                        "paper_hl_train": pub[0], "paper_ll_train": pub[1],
                        "paper_hl_test": pub[2]})
        return pd.DataFrame(out)

    t3 = []
    for model in ("personalized", "general"):
        c = per_driver(same, lambda r, m=model: r.forecast_hl_test_m.get(m, np.nan))
        pub = PAPER_TABLE3["proposed", model]
        t3.append({"method": f"proposed ({model}), learned on log replay, tested with forecasting",
                   "hl_train": np.nan, "hl_train_no_human": np.nan, "ll_train": np.nan,
                   "hl_test": nanmean(c), "n_drivers": int(np.isfinite(c).sum()),
                   "paper_hl_train": np.nan, "paper_ll_train": np.nan, "paper_hl_test": pub[2]})
    for model in ("personalized", "general"):
        pub = PAPER_TABLE3["forecast", model]
        hl_test = _learned(same, model, "forecast", lambda s: s.hl_test_m)
        t3.append({"method": f"w/ forecasting model ({model}), learned and tested with forecasting",
                   "hl_train": nanmean(_learned(same, model, "forecast", lambda s: s.hl_train_m)),
                   "hl_train_no_human": nanmean(_learned(same, model, "forecast",
                                                         lambda s: s.hl_train_no_human_m)),
                   "ll_train": nanmean(_learned(same, model, "forecast", lambda s: s.ll_train)),
                   "hl_test": nanmean(hl_test),
                   "n_drivers": int(np.isfinite(hl_test).sum()),
                   "paper_hl_train": pub[0], "paper_ll_train": pub[1], "paper_hl_test": pub[2]})
    return {"fig7": f7, "table1": table("personalized", PAPER_TABLE1),
            "table1_shrunk": table("shrunk", PAPER_TABLE1),
            "table2": table("general", PAPER_TABLE2), "table3": pd.DataFrame(t3),
            "baselines": baseline_tables(same) if rows else pd.DataFrame()}


def _f(v: Any, nd: int = 3) -> str:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    return "–" if not np.isfinite(x) else f"{x:.{nd}f}"


def data_note(result: Any) -> str:
    """The data actually used, generated from the run's sources (not a fixed text)."""
    parts = []
    by_loc: dict[str, list[dict]] = {}
    for src in result.sources:
        loc = source_group(src["location"])
        by_loc.setdefault(loc, []).append(src)
    for loc, srcs in by_loc.items():
        span = sum(s_["t_end_s"] - s_["t_start_s"] for s_ in srcs)
        names = sorted({Path(str(s_["source"]).split(";")[0]).name or "?" for s_ in srcs})
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        syn = " (synthetic)" if any(s_["synthetic"] for s_ in srcs) else ""
        parts.append(f"{loc}{syn}: {len(srcs)} source(s) ({shown}), "
                     f"{sum(s_['n_vehicles'] for s_ in srcs)} vehicles, "
                     f"{span:.1f} s of data in total (t = {min(s_['t_start_s'] for s_ in srcs):.1f}"
                     f" .. {max(s_['t_end_s'] for s_ in srcs):.1f} s), "
                     f"grid {srcs[0]['dt_s']:.2f} s, "
                     f"{'/'.join(sorted({str(s_.get('smoothing')) for s_ in srcs}))} smoothing")
    causal = any(s_.get("smoothing") == "causal" for s_ in result.sources)
    note = (" Causal smoothing: every state at t0 comes from the track up to t0 only (a forward "
            "constant-acceleration Kalman filter, core.smoothing); scenes whose ego has less than "
            "2 s of track before t0 are not used. Residual look-ahead not removed: a 2 Hz source "
            "is resampled to 0.1 s by PCHIP over its own samples, so grid points between two "
            "samples use the later samples (PCHIP slopes: up to 1 s ahead)." if causal else "")
    return ("Data used: " + "; ".join(parts) + "." + note + " The paper used 100 full US-101 "
            "07:50-08:05 passes (50-70 s at 10 Hz); where the data differ, the paper columns are "
            "the published values (docs/method.md §18) and not directly comparable.")


def shrinkage_note(variant: str, ch: Any, max_folds: int) -> str:
    """One sentence on the shrinkage prior of a variant: its shape, the CV curve, the choice."""
    cv = ", ".join(f"{g:g}: {_f(h)}" for g, h in zip(ch.strengths, ch.cv_human_likeness_m))
    how = (f"chosen by blocked {max_folds}-fold CV over {ch.n_drivers} drivers' training scenes "
           f"({ch.n_folds} folds); held-out HL per value: {cv} m")
    if not ch.precision:
        return f"Shrinkage prior ({variant}, isotropic): strength {ch.strength:g}, {how}."
    sd = ", ".join(f"{n} {_f(t, 2)}" for n, t, p in
                   zip(ch.feature_names, ch.population_sd, ch.precision) if np.isfinite(t))
    return (f"Shrinkage prior ({variant}, hierarchical): per-feature population sd of the "
            f"normalized weights (empirical Bayes over drivers, 0 = drivers do not differ beyond "
            f"their noise): {sd}; multiplier {ch.strength:g} on the precisions 1/(2 sd^2), {how}.")


def uniform_log_likelihood(result: Any) -> float:
    """Mean log P(human) of a uniform policy over the actual training partitions (-log M)."""
    vals = [-np.log(b["train"].mask[s].sum()) for d in result.buffers.values()
            for b in (d.get("proposed", {}),) if "train" in b
            for s in range(b["train"].n_scenes)]
    return float(np.mean(vals)) if vals else float("nan")


def warnings_for(result: Any) -> list[str]:
    """What a user must be told about this run (printed on the console and in the report)."""
    out = []
    rows = result.drivers
    if not rows:
        return ["no driver could be evaluated (too few scenes per driver)"]
    n_all, n_ok = len(rows), int(common_drivers(rows).sum())
    if n_ok < n_all:
        out.append(f"{n_all - n_ok} of {n_all} evaluated drivers lack a method's test HL (e.g. no "
                   "valid training demo for the plain personalized fit) and are left out of the "
                   "comparison, for every method")
    kept = [r.demos["proposed"].kept for r in rows if "proposed" in r.demos]
    med = float(np.median(kept)) if kept else np.nan
    for c in (compare(rows, model_label("personalized"), model_label("general")),
              compare(rows, model_label("shrunk"), model_label("general"))):
        if np.isfinite(c.p) and c.mean_diff_m > 0 and c.p < 0.05:
            out.append(f"{c.a} worse than general (p = {c.p:.2g}): too few scenes per driver "
                       f"(median {med:.0f} valid training scenes); use the shrunk or general model")
    return out


def format_tables(result: Any) -> str:
    """Markdown tables in the paper's form, with the paper's published numbers beside ours."""
    t = result.tables
    cfg = result.config
    rows = result.drivers
    lines = [f"# drivirl protocol: mode `{cfg.mode}`", ""]
    n_eval = len(rows)
    locs = pd.Series([source_group(r.location) for r in rows], dtype=str)
    lines.append(f"Evaluated drivers: {n_eval} ({', '.join(f'{k}: {v}' for k, v in locs.value_counts().sort_index().items())}); "
                 f"general pool (training scenes after the validity filter): "
                 + ", ".join(f"{v} {n}" for v, n in result.pool.items()) + ".")
    if n_eval:
        drop = {kind: sum(r.demos[kind].dropped for r in rows) for kind in rows[0].demos}
        lines.append(f"Training demos dropped by the validity filter (crash or FDE > "
                     f"{cfg.max_demo_fde_m} m, evaluated drivers): "
                     + ", ".join(f"{k} {v}" for k, v in drop.items())
                     + f"; test scenes sharing a frame with a training scene: "
                     f"{sum(r.test_overlapping_train for r in rows)} of {sum(r.n_test for r in rows)}.")
    for src in result.sources:
        if "reference_point" in src:
            lines.append(f"Positions of {Path(src['source']).name}: Local_Y read as the "
                         f"{src['reference_point']} (same-lane leader pairs overlapping if read "
                         f"as front: {src['overlaps_if_front']} of {src['leader_pairs']}, as "
                         f"centre: {src['overlaps_if_centre']}); TrafficSnapshot x = centre.")
    ok = common_drivers(rows) if n_eval else np.zeros(0, bool)
    lines += ["", "## Fig. 7: human likeness on test scenes [m] (mean over drivers of per-driver "
              f"means; the same {int(ok.sum())} drivers for every method)", "",
              "| method | drivers | mean | std | 95% CI | vs general | p vs CV (paired) | "
              "paper mean |",
              "|---|---|---|---|---|---|---|---|"]
    for _, r in t["fig7"].iterrows():
        d = r["diff_vs_general"]
        vs = "–" if not np.isfinite(d) or r["method"] == "general" else \
            f"{d:+.3f} m (p = {_f(r['p_vs_general'], 4)})"
        lines.append(f"| {r['method']} | {r['n_drivers']} | {_f(r['mean'])} | {_f(r['std'])} | "
                     f"[{_f(r['ci_low'])}, {_f(r['ci_high'])}] | {vs} | {_f(r.get('p_vs_cv'), 4)} | "
                     f"{_f(r['paper'])} |")
    if n_eval:
        for a_ in (model_label("personalized"), model_label("shrunk")):
            lines.append(f"\n{compare(rows, a_, 'general').statement} (paper: personalized "
                         "better, p < 0.001).")
        for v, ch in result.strengths.items():
            lines.append(f"\n{shrinkage_note(v, ch, result.config.shrinkage.max_folds)}")
    sel = getattr(result, "adam_selection", None)
    if sel is not None:
        lines.append(f"\nAdam schedule by the paper's own selection (Sec. IV-C: grid l2 x lr x "
                     f"epochs, mean training log P(human) of {len(sel.drivers)} drivers, training "
                     f"scenes only): l2 {sel.l2:g}, lr {sel.lr:g}, {sel.epochs} epochs (paper's "
                     "choice on its data: 0.01, 0.05, 200); best grid LL "
                     f"{max(g[3] for g in sel.grid):.3f}, at the paper's values "
                     + _f(next((g[3] for g in sel.grid if g[:3] == (0.01, 0.05, 200)), np.nan))
                     + ".")
    warn = warnings_for(result)
    if warn:
        lines += ["", "**Warnings:**", ""] + [f"- {w}" for w in warn]
    head = ("| method | HL train (with human, method §13.2) | HL train (no human) | LL train | "
            "HL test | HL test (valid demos) | drivers | paper HL train | paper LL train | "
            "paper HL test |")
    sep = "|---|---|---|---|---|---|---|---|---|---|"
    for name, title in (("table1", "Table 1: personalized (plain)"),
                        ("table1_shrunk", "Table 1b: personalized (shrunk to the general prior)"),
                        ("table2", "Table 2: general")):
        lines += ["", f"## {title}", "", head, sep]
        for _, r in t[name].iterrows():
            lines.append(f"| {r['method']} | {_f(r['hl_train'])} | {_f(r['hl_train_no_human'])} | "
                         f"{_f(r['ll_train'])} | {_f(r['hl_test'])} | {_f(r['hl_test_valid_demos'])} | "
                         f"{r['n_drivers']} | {_f(r['paper_hl_train'])} | {_f(r['paper_ll_train'])} | "
                         f"{_f(r['paper_hl_test'])} |")
    lines += ["", "## Table 3: with the IDM+MOBIL forecasting model instead of log replay", "",
              "| method | HL train (with human) | HL train (no human) | LL train | HL test | drivers | "
              "paper HL train | paper LL train | paper HL test |",
              "|---|---|---|---|---|---|---|---|---|"]
    for _, r in t["table3"].iterrows():
        lines.append(f"| {r['method']} | {_f(r['hl_train'])} | {_f(r['hl_train_no_human'])} | "
                     f"{_f(r['ll_train'])} | {_f(r['hl_test'])} | {r['n_drivers']} | "
                     f"{_f(r['paper_hl_train'])} | {_f(r['paper_ll_train'])} | {_f(r['paper_hl_test'])} |")
    if len(t.get("baselines", ())):
        lines += format_baseline_table(t["baselines"])
    lines += ["", "Notes: HL = min FDE [m] over the top-3 candidates; the test HL ranks the generated "
              "candidates only; training HL is given with the human rollout among the ranked entries "
              "(paper parity, method §13.2) and without it. LL = mean log P(human) with the human "
              "in the partition "
              f"(uniform over this run's partitions: {_f(uniform_log_likelihood(result), 2)}). FDE taken at the {'last executed step' if cfg.fde_at == 'stop' else 'horizon'}. "
              "General weights are fitted on the pooled training scenes (incl. pool-only drivers) and "
              "evaluated on each driver's personalized test scenes (method §4.5); its train "
              "columns are averaged over the evaluated drivers' own training scenes.", "", data_note(result), ""]
    return "\n".join(lines)


# ---- CLI --------------------------------------------------------------------------------------


def format_baseline_table(t: pd.DataFrame) -> list[str]:
    """Markdown lines of :func:`baseline_tables`."""
    lines = ["", "## Baselines by source: human likeness [m] and lane changes (test windows)", "",
             "| source | method | drivers | windows | HL mean | p vs CV (paired) | "
             "lane-change rate | HOV entries |", "|---|---|---|---|---|---|---|---|"]
    for _, r in t.iterrows():
        label = "humans (log)" if r["method"] == "human" else model_label(r["method"])
        lines.append(f"| {r['source']} | {label} | {r['drivers']} | {r['windows']} | "
                     f"{_f(r['hl_mean'])} | {_f(r['p_vs_cv'], 4)} | "
                     f"{_f(100 * r['lane_change_rate'], 1)} % | {r['hov_entries']} |")
    lines.append("\nLane-change rate: share of windows whose last step is in another lane than "
                 "step 0 (the same rule for the baselines and the logs). Calibrated MOBIL: "
                 "config/mobil.yaml, fitted on training windows only.")
    return lines
