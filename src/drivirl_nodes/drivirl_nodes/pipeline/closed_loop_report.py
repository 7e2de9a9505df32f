"""The closed-loop report (method §16.6): per driver model every registry metric with its 95 %
interval over egos, the at-fault collision rate with its exact interval, paired tests of the
learned drivers against the baselines and of personalized against general weights on each
driver's own human, the same per source, the contacts by kind, and figures (paths, box plots, a
time-lapse of one run with the reacting neighbours). ``human_log`` (the controller tracking the
human's own log) is the simulator's floor; ``oracle`` (the planner seeing the neighbours'
logged future) an upper bound, not a deployable driver. Matplotlib (Agg), no ROS."""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, ClosedLoopRun
from drivirl_nodes.core.closed_loop_fault import ContactKind
from drivirl_nodes.core.closed_loop_metrics import METRIC_NAMES, REGISTRY
from drivirl_nodes.core.drivers import label, personal_names, short_label
from drivirl_nodes.core.reward import plain_data
from drivirl_nodes.pipeline import figures
from drivirl_nodes.pipeline.closed_loop_stats import (
    binomial_rate,
    bootstrap_mean,
    paired_wilcoxon,
)
from drivirl_nodes.pipeline.report import fmt, md_table
from drivirl_nodes.pipeline.sources import group_label, source_group

STYLE = {"human_log": "--", "oracle": ":"}
BASELINES = ("constant_velocity", "idm_mobil")
VALIDATED_NOTE = (" Personalized (closed-loop CV): each driver's prior strength towards general "
                  "chosen by driving, in closed loop, its own training windows before its "
                  "first test window (general where general drove closest there, or with "
                  "fewer than two such windows).")
PROGRESS_BAND = (0.9, 1.1)     # a human-like median progress ratio (the must-show band)
RATES = ("collision", "at_fault_collision", "offroad", "drivable_area_compliance",
         "making_progress", "ttc_within_bound", "comfortable", "kinematic_infeasible")
BOX_METRICS = ("ade_m", "progress_ratio", "driving_score", "min_time_to_collision_s",
               "max_abs_lon_jerk_mps3", "max_abs_yaw_rate_radps", "drivable_area_violation_m",
               "neighbour_brake_mps2s")


def learned(drivers: Sequence[str]) -> list[str]:
    """The learned drivers among ``drivers``: every personal model of the registry, general."""
    return [d for d in (*personal_names(), "general") if d in drivers]


def personal(drivers: Sequence[str]) -> list[str]:
    """The personal models among ``drivers`` when general ran too (each is paired with it)."""
    return [d for d in personal_names() if d in drivers] if "general" in drivers else []


def metric_values(results: Sequence, drivers: Sequence[str]) -> dict[str, dict[str, np.ndarray]]:
    """driver -> metric -> (egos,) values (NaN where a run is missing)."""
    out = {d: {m: np.full(len(results), np.nan) for m in METRIC_NAMES} for d in drivers}
    for i, r in enumerate(results):
        for run, vals in zip(r.runs, r.metrics):
            for m, v in vals.items():
                if run.driver in out and m in out[run.driver]:
                    out[run.driver][m][i] = v
    return out


def _cell(iv, digits: int = 3) -> str:
    return "-" if iv.n == 0 else \
        f"{fmt(iv.mean, digits)} [{fmt(iv.low, digits)}, {fmt(iv.high, digits)}] (n={iv.n})"


def summary_table(values: Mapping[str, Mapping[str, np.ndarray]], drivers: Sequence[str]) -> str:
    """Rows: metrics; columns: drivers; cells 'mean [bootstrap 95 % CI] (n)' over the egos'
    finite values (min TTC is infinite without a closing leader: n counts the runs with one)."""
    header = ["metric", *(label(d) for d in drivers)]
    rows = []
    for m in METRIC_NAMES:
        better = "1 = human" if m == "progress_ratio" else \
            ("higher" if REGISTRY[m].higher_is_better else "lower") + " better"
        rows.append([f"{m} ({better})", *(_cell(bootstrap_mean(values[d][m])) for d in drivers)])
    return md_table(header, rows)


def headline_table(values, drivers: Sequence[str]) -> str:
    """Rows: drivers; the numbers a planning engineer asks first."""
    header = ["driver", "at-fault collision rate [exact 95 % CI]", "any contact",
              "off-road", "ADE over the pass [m]", "ADE driven [m]", "progress ratio median",
              "driving score", "n"]
    rows = []
    for d in drivers:
        v = values[d]
        af, anyc, off = (binomial_rate(v[m]) for m in ("at_fault_collision", "collision",
                                                       "offroad"))
        ade, drv, score = (bootstrap_mean(v[m]) for m in ("ade_m", "ade_driven_m",
                                                         "driving_score"))
        pr = bootstrap_mean(v["progress_ratio"])
        rows.append([label(d), f"{fmt(af.mean)} [{fmt(af.low)}, {fmt(af.high)}]",
                     fmt(anyc.mean), fmt(off.mean),
                     f"{fmt(ade.mean, 1)} [{fmt(ade.low, 1)}, {fmt(ade.high, 1)}]",
                     fmt(drv.mean, 1), fmt(pr.median, 2),
                     f"{fmt(score.mean)} [{fmt(score.low)}, {fmt(score.high)}]", str(ade.n)])
    return md_table(header, rows)


def summary_paragraph(results: Sequence, drivers: Sequence[str], seconds: float) -> str:
    """The closing paragraph of ``closedloop``: what ran and, per driver, the headline numbers
    (at-fault contacts over runs, mean whole-pass ADE, median progress ratio)."""
    values = metric_values(sorted(results, key=lambda r: r.key), drivers)
    sim_s = sum(run.steps * run.dt_s for r in results for run in r.runs)
    parts = []
    for d in drivers:
        v = values[d]
        af = np.asarray(v["at_fault_collision"], float)
        ade, pr = np.asarray(v["ade_m"], float), np.asarray(v["progress_ratio"], float)
        parts.append(f"{label(d)}: at fault {int(np.nansum(af))}/{int(np.isfinite(af).sum())}, "
                     f"ADE {np.nanmean(ade):.1f} m, progress {np.nanmedian(pr):.2f}")
    return (f"[drivirl] closed loop: {len(results)} egos x {len(drivers)} drivers, "
            f"{sim_s:.0f} s simulated in {seconds:.0f} s. " + "; ".join(parts) + ".")


def paired_rows(values, drivers: Sequence[str], metric: str = "ade_m") -> list[list]:
    """Learned drivers vs each baseline, personalized vs general, oracle vs general, on the
    per-ego ``metric`` (each ego against its own human)."""
    pairs = [(a, b) for a in learned(drivers) for b in BASELINES if b in drivers]
    pairs += [(a, "general") for a in (*personal(drivers), "oracle")
              if a in drivers and "general" in drivers]
    rows = []
    for a, b in pairs:
        t = paired_wilcoxon(values[a][metric], values[b][metric])
        rows.append([f"{label(a)} vs {label(b)}", str(t.n), fmt(t.median_diff, 2),
                     fmt(t.mean_diff, 2), f"{t.a_lower}/{t.n}",
                     "-" if not np.isfinite(t.p) else f"{t.p:.3g}"])
    return rows


def paired_table(values, drivers: Sequence[str], metric: str = "ade_m") -> str:
    header = ["a vs b", "egos", f"median a - b ({metric})", "mean a - b", "egos with a < b",
              "Wilcoxon p"]
    rows = paired_rows(values, drivers, metric)
    return md_table(header, rows) if rows else "(no pair of these drivers ran)"


def contact_table(results: Sequence, drivers: Sequence[str]) -> str:
    """Per driver, contacts by kind (at fault marked), summed over egos."""
    kinds = list(ContactKind)
    header = ["driver", *(f"{k.value}{' (at fault)' if k.at_fault else ''}" for k in kinds)]
    counts = {d: dict.fromkeys(kinds, 0) for d in drivers}
    for r in results:
        for run in r.runs:
            for c in run.contacts:
                if run.driver in counts:
                    counts[run.driver][c.kind] += 1
    return md_table(header, [[label(d), *(str(counts[d][k]) for k in kinds)] for d in drivers])


def closest_per_ego(results: Sequence, drivers: Sequence[str], metric: str = "ade_m"
                    ) -> tuple[list[list], dict]:
    """Per ego the driver (not the floor, not the oracle) with the lowest ``metric``."""
    rows, wins = [], {}
    for r in results:
        vals = {run.driver: v[metric] for run, v in zip(r.runs, r.metrics)}
        finite = {d: v for d, v in vals.items() if np.isfinite(v)
                  and d not in ("human_log", "oracle")}
        best = min(finite, key=finite.get) if finite else "-"
        wins[best] = wins.get(best, 0) + 1
        rows.append([r.key, label(best), *(vals.get(d, np.nan) for d in drivers)])
    return rows, wins


def _findings(values, drivers: Sequence[str], wins: Mapping, n_egos: int) -> list[str]:
    """The report's answers in words, with their numbers."""
    lines, ls = [], learned(drivers)
    for d in drivers:
        af = binomial_rate(values[d]["at_fault_collision"])
        ade, pr = bootstrap_mean(values[d]["ade_m"]), bootstrap_mean(values[d]["progress_ratio"])
        sc = bootstrap_mean(values[d]["driving_score"])
        lines.append(f"- {label(d)}: at fault in {round(af.mean * af.n)}/{af.n} passes "
                     f"({fmt(af.mean)}, exact 95 % CI [{fmt(af.low)}, {fmt(af.high)}]); ADE over "
                     f"the pass {fmt(ade.mean, 1)} m [{fmt(ade.low, 1)}, {fmt(ade.high, 1)}]; "
                     f"median progress ratio {fmt(pr.median, 2)}; driving score "
                     f"{fmt(sc.mean)}{_fallback_clause(values[d]['fallbacks'], d in ls)}.")
    drivable = [d for d in drivers if d not in ("human_log", "oracle")]
    if drivable:
        closest = min(drivable, key=lambda d: bootstrap_mean(values[d]["ade_m"]).mean)
        lines.append(f"- Closest to the human over the pass (mean ADE, floor and oracle "
                     f"aside): **{label(closest)}**; per ego closest: " + ", ".join(
                         f"{label(d)} {k}/{n_egos}"
                         for d, k in sorted(wins.items(), key=lambda kv: -kv[1])) + ".")
    if ls:
        med = {d: float(np.nanmedian(values[d]["progress_ratio"])) for d in ls}
        out = [d for d in ls if not PROGRESS_BAND[0] <= med[d] <= PROGRESS_BAND[1]]
        lines.append("- Median progress ratio of the learned drivers: " + ", ".join(
            f"{label(d)} {fmt(med[d], 2)}" for d in ls) + (
            f" (all within [{PROGRESS_BAND[0]}, {PROGRESS_BAND[1]}])." if not out else
            f"; outside [{PROGRESS_BAND[0]}, {PROGRESS_BAND[1]}]: "
            f"{', '.join(label(d) for d in out)}."))
    for a in ls:
        for b in (b for b in BASELINES if b in drivers):
            lines.append(_paired_sentence(values, a, b))
    for a in personal(drivers):
        lines.append(_paired_sentence(values, a, "general", own=True))
    if "oracle" in drivers and "general" in drivers and all(
            np.array_equal(values["oracle"][m], values["general"][m], equal_nan=True)
            for m in ("ade_m", "at_fault_collision", "progress_ratio")):
        lines.append("- The oracle and general rows are identical on every ego: the general "
                     "driver's planner reads the neighbours' logged future too (no honest "
                     "prediction in this build), so every learned row is an upper bound.")
    if "human_log" in drivers:
        f = values["human_log"]
        lines.append(f"- The floor: tracking the human's own log gives ADE "
                     f"{fmt(bootstrap_mean(f['ade_m']).mean, 2)} m and touches a vehicle in "
                     f"{fmt(binomial_rate(f['collision']).mean)} of passes (at fault "
                     f"{fmt(binomial_rate(f['at_fault_collision']).mean)}): what controller, "
                     "bicycle and log-replayed neighbours cost a driver that knew every move.")
    return lines


def _fallback_clause(fallbacks: np.ndarray, planner: bool) -> str:
    """How often the emergency fallback drove (a planner's re-plans with nothing allowed),
    over every pass and in how many; nothing for another driver that never fell back."""
    f = fallbacks[np.isfinite(fallbacks)]
    if not f.size or not (planner or f.any()):
        return ""
    n, passes = int(f.sum()), int((f > 0).sum())
    return f"; the emergency fallback drove {n} re-plan{'' if n == 1 else 's'} (in {passes} " \
        f"pass{'' if passes == 1 else 'es'})"


def _planner_line(args: Mapping) -> str:
    """How the learned drivers' planner ran (the CLI's --paper-planner / --prediction)."""
    if args.get("paper_planner"):
        return ("The learned drivers plan as the paper's planner (the neighbours' logged "
                "window, its candidates, no safety layer): an upper bound.")
    pred = args.get("prediction", "idm_mobil")
    if pred == "oracle":
        return "The learned drivers' planner reads the neighbours' logged future (an upper bound)."
    world = ("causally smoothed (every state from the log up to then)"
             if args.get("smoothing") == "causal" else
             "smoothed with the centred 2 s filter (the planner observes the world's present "
             "state, as log-replay simulators give their planners the logged objects' current "
             "states; `--smoothing causal`: every state from the log up to then)")
    return (f"The learned drivers' planner predicts the neighbours ({pred}) from what it "
            "observes now, never their logged future; its desired speed is at least its "
            f"lane's flow observed ahead. The world's tracks are {world}.")


def _paired_sentence(values, a: str, b: str, own: bool = False) -> str:
    """Whether ``a`` drove closer to each ego's human than ``b`` (ADE over the pass), in
    words: by how much (mean, median), on how many egos, and the paired Wilcoxon p."""
    t = paired_wilcoxon(values[a]["ade_m"], values[b]["ade_m"])
    who = " to its own human" if own else " to the human"
    if t.n and np.array_equal(np.asarray(values[a]["ade_m"]), np.asarray(values[b]["ade_m"]),
                              equal_nan=True):
        return (f"- {label(a)} vs {label(b)}{who}: not closer: the same ADE on every one of "
                f"the {t.n} egos (mean difference 0; no test).")
    p = "-" if not np.isfinite(t.p) else f"{t.p:.3g}"
    sig = np.isfinite(t.p) and t.p < 0.05
    side = "closer" if t.mean_diff < 0 else "farther"
    verdict = f"{side}, significantly" if sig else f"{side} on the mean, not significantly"
    if t.mean_diff >= 0:
        verdict = "not closer: " + verdict
    return (f"- {label(a)} vs {label(b)}{who}: {verdict} (ADE a - b mean {fmt(t.mean_diff, 2)} m, "
            f"median {fmt(t.median_diff, 2)} m; a closer on {t.a_lower}/{t.n} egos; Wilcoxon "
            f"p {p}).")


def source_groups(results: Sequence) -> dict[str, list]:
    """Results per source group (an NGSIM location, CommonRoad's scenes: the source registry's
    grouping), titled by the group's label."""
    out: dict[str, list] = {}
    for r in results:
        out.setdefault(group_label(source_group(r.location)), []).append(r)
    return out


# ---- figures -----------------------------------------------------------------------------------
def path_egos(results: Sequence, per_group: int = 2) -> list:
    """The egos the paths figure shows: per source group the first and the one with the most
    contacts (the runs worth looking at)."""
    out = []
    for rs in source_groups(results).values():
        most = max(rs, key=lambda r: sum(len(run.contacts) for run in r.runs))
        out += ([rs[0]] if most is rs[0] else [rs[0], most])[:per_group]
    return out


def plot_paths(results: Sequence, path: Path, road_of=None, n: int = 4) -> Path:
    """Simulated vs human path (x, y) over the pass for the first n egos: the lateral axis spans
    the paths with a lane of margin (at least two lane widths), lane lines dashed; x marks an
    at-fault contact, o one the ego did not cause."""
    plt = figures.agg()
    k = min(n, len(results))
    fig, axes = plt.subplots(k, 1, figsize=(11, 2.8 * k), squeeze=False)
    for ax, r in zip(axes[:, 0], results[:k]):
        run0 = r.runs[0]
        hx, hy = run0.pass_human_x_m, run0.pass_human_y_m
        ax.plot(hx, hy, "k-", lw=3, alpha=0.5, label="human")
        ys = [hy]
        for run in r.runs:
            line, = ax.plot(run.x_m, run.y_m, lw=1.2, label=label(run.driver),
                            ls=STYLE.get(run.driver, "-"))
            ys.append(run.y_m)
            for c in run.contacts:
                ax.plot(run.x_m[c.step], run.y_m[c.step], "x" if c.at_fault else "o",
                        color=line.get_color(), ms=9, mfc="none")
        lo, hi = float(min(np.min(y) for y in ys)), float(max(np.max(y) for y in ys))
        road = road_of(r) if road_of else None
        width = float(np.median(road.widths)) if road is not None and road.lanes else 3.66
        mid, half = (lo + hi) / 2, max((hi - lo) / 2 + width / 2, width)
        if road is not None:                  # lane edges over their own x ranges
            for c, w, x0, x1 in zip(road.centres, road.widths, road.x_starts, road.x_ends):
                for edge in (c - w / 2, c + w / 2):
                    a, b = max(x0, hx.min() - 20), min(x1, hx.max() + 20)
                    if mid - half <= edge <= mid + half and a < b:
                        ax.hlines(edge, a, b, color="0.75", ls="--", lw=0.6)
        ax.set_ylim(mid - half, mid + half)
        ax.set_title(f"{r.key} (x: at-fault contact, o: contact the ego did not cause)",
                     fontsize=9)
        ax.set_ylabel("y [m]")
    axes[-1, 0].set_xlabel("x [m]")
    axes[0, 0].legend(fontsize=7, ncol=4)
    fig.tight_layout()
    return figures.save(fig, path)


def plot_summary(values, drivers: Sequence[str], path: Path) -> Path:
    """Per driver: the at-fault collision rate (exact 95 % CI), the ADE over the pass and the
    driving score (bootstrap 95 % CI), and the progress ratios (box; 1 = the human's)."""
    plt = figures.agg()
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    x = np.arange(len(drivers))
    for ax, (m, rate, title) in zip(axes[:3], (
            ("at_fault_collision", True, "at-fault collision rate"),
            ("ade_m", False, "ADE over the pass [m]"),
            ("driving_score", False, "driving score"))):
        ivs = [(binomial_rate if rate else bootstrap_mean)(values[d][m]) for d in drivers]
        mean = np.array([iv.mean for iv in ivs])
        err = np.array([[iv.mean - iv.low for iv in ivs], [iv.high - iv.mean for iv in ivs]])
        ax.bar(x, mean, yerr=err, capsize=3, color="tab:blue", alpha=0.7)
        ax.set_title(title, fontsize=10)
    data = [values[d]["progress_ratio"][np.isfinite(values[d]["progress_ratio"])]
            for d in drivers]
    axes[3].boxplot([v if v.size else [np.nan] for v in data], positions=x)
    axes[3].axhline(1.0, color="k", lw=0.8, ls="--")
    axes[3].set_title("progress ratio (1 = the human)", fontsize=10)
    for ax in axes:
        ax.set_xticks(x, [short_label(d) for d in drivers], fontsize=7, rotation=30)
    fig.tight_layout()
    return figures.save(fig, path)


def plot_boxes(values, drivers: Sequence[str], path: Path) -> Path:
    """One box plot per metric, a box per driver model (finite values)."""
    plt = figures.agg()
    fig, axes = plt.subplots(2, 4, figsize=(15, 6.5))
    for ax, m in zip(axes.ravel(), BOX_METRICS):
        data = [values[d][m][np.isfinite(values[d][m])] for d in drivers]
        ax.boxplot([v if v.size else [np.nan] for v in data])
        ax.set_xticks(range(1, len(drivers) + 1), [short_label(d) for d in drivers],
                      fontsize=7, rotation=30)
        ax.set_title(m, fontsize=9)
    fig.tight_layout()
    return figures.save(fig, path)


def plot_timelapse(run: ClosedLoopRun, path: Path, every_s: float = 2.0) -> Path:
    """Snapshots of one run: ego (blue), human (dashed), neighbours (grey replaying, red
    overridden), one row per snapshot, x relative to the ego."""
    from matplotlib.patches import Rectangle  # deferred: matplotlib loads with the figures only
    plt = figures.agg()
    nb = run.neighbours
    ks = list(range(0, run.steps + 1, max(1, round(every_s / run.dt_s))))[:10]
    fig, axes = plt.subplots(len(ks), 1, figsize=(10, 1.1 * len(ks) + 0.6), squeeze=False,
                             sharex=True)
    for ax, k in zip(axes[:, 0], ks):
        x0 = run.x_m[k]
        for x, y, o, L, W in zip(nb.x_m[k], nb.y_m[k], nb.overridden[k], nb.length_m[k],
                                 nb.width_m[k]):
            if abs(x - x0) < 60:
                ax.add_patch(Rectangle((x - x0 - L / 2, y - W / 2), L, W,
                                       color="tab:red" if o else "0.6"))
        ax.add_patch(Rectangle((-run.ego_length_m / 2, run.y_m[k] - run.ego_width_m / 2),
                               run.ego_length_m, run.ego_width_m, color="tab:blue"))
        ax.add_patch(Rectangle((run.human_x_m[k] - x0 - run.ego_length_m / 2,
                                run.human_y_m[k] - run.ego_width_m / 2), run.ego_length_m,
                               run.ego_width_m, fill=False, ls="--", ec="k"))
        ax.set_xlim(-60, 60)
        ax.set_ylim(run.y_m[k] - 9, run.y_m[k] + 9)
        ax.set_ylabel(f"{k * run.dt_s:.0f} s", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0, 0].set_title(f"{run.location}:{run.ego_id}, {label(run.driver)}: "
                         "ego blue, human dashed, neighbours grey (log) / red (reacting)",
                         fontsize=9)
    axes[-1, 0].set_xlabel("x relative to the simulated ego [m]")
    fig.tight_layout()
    return figures.save(fig, path)


# ---- the report ----------------------------------------------------------------------------
def _skipped_line(keys: Sequence[str]) -> str:
    if not keys:
        return "Every selected ego had all requested weights."
    return (f"{len(keys)} selected egos lack a requested reward driver's weights (no valid "
            f"training demonstration for the fit) and were not run: {', '.join(keys[:10])}"
            f"{', ...' if len(keys) > 10 else ''}.")


def _section(title: str, results: Sequence, drivers: Sequence[str]) -> list[str]:
    values = metric_values(results, drivers)
    return [f"## {title} ({len(results)} egos)", "", headline_table(values, drivers), "",
            "Paired on each ego's ADE over the pass (Wilcoxon signed-rank; a < b: a drove "
            "closer to that ego's human):", "", paired_table(values, drivers), "",
            "Paired on each ego's driving score (higher is better):", "",
            paired_table(values, drivers, "driving_score"), ""]


def write_report(results: Sequence, out: Path, config: ClosedLoopConfig,
                 drivers: Sequence[str], args: Mapping, timing: Mapping,
                 timelapse: ClosedLoopRun | None = None, road_of=None) -> Path:
    """reports/<name>/closed_loop.md (+ closed_loop_metrics.json and PNG figures).
    ``road_of(result) -> Road`` draws the lanes in the paths figure."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = sorted(results, key=lambda r: r.key)
    values = metric_values(results, drivers)
    rows, wins = closest_per_ego(results, drivers)
    figs = {"summary": plot_summary(values, drivers, out / "closed_loop_summary.png"),
            "paths": plot_paths(path_egos(results), out / "closed_loop_paths.png", road_of),
            "boxes": plot_boxes(values, drivers, out / "closed_loop_boxes.png")}
    if timelapse is not None:
        figs["timelapse"] = plot_timelapse(timelapse, out / "closed_loop_timelapse.png")
    sim_s = sum(run.steps * run.dt_s for r in results for run in r.runs)
    locs = sorted({r.location for r in results})
    groups = source_groups(results)
    lines = [
        "# Closed-loop evaluation", "",
        f"{len(results)} egos from {len(locs)} locations ({', '.join(locs[:4])}"
        f"{', ...' if len(locs) > 4 else ''}); drivers: {', '.join(label(d) for d in drivers)}.",
        _skipped_line(timing.get("skipped_without_weights", [])),
        f"Start: {args.get('start', 'pass')} (pass = the ego's first logged frame"
        + ("" if args.get("smoothing", "centred") == "centred" else
           ", here the first with the causal filter's window behind it") + "; the reward "
        "weights were fitted on the driver's clean-mode training scenes, so a pass start "
        "includes the windows the fit saw, driven from simulated states; the personal models "
        "also carry the preferred headway their training windows show, the general one the "
        "population's unless the log before the run shows one). Fits keep the weights of the "
        f"costs by definition <= 0. {_planner_line(args)} Re-planning every "
        f"{config.period_s} s, selection {config.selection.value}, seed {config.seed}; "
        "neighbours replay their log and react through the IDM override chain. Every contact "
        "is attributed (at fault: the ego ran into a vehicle ahead in its lane, or changed "
        "lanes / swerved into one; not: a vehicle entered the section inside the gap, cut in, "
        "hit the ego from behind, or the ego stood, with a reaction time of "
        f"{config.fault.reaction_s} s). A run ends at the end of the ego's logged pass, at its "
        "first at-fault collision or when it leaves the road; after a contact the ego did not "
        "cause the partner leaves the world and the run goes on. ADE and progress are over the "
        "whole logged pass (a crashed ego stays where it stopped; `ade_driven_m` averages the "
        "simulated steps only). Intervals: bootstrap over egos (2000 resamples, seed 0); rates "
        "of events: exact binomial. Human log = the same controller tracking the human's own "
        "log (the simulator's floor, not a planner); oracle = the general weights' planner "
        "seeing the neighbours' logged future (an upper bound, not deployable).", "",
        "## Findings", "", *_findings(values, drivers, wins, len(results)), "",
        *_section("All sources", results, drivers),
        "Personalized vs general compares each ego's own fitted weights with the pooled ones "
        "on that ego's own human (a negative difference: the personal weights drive closer "
        "to it)." + (VALIDATED_NOTE if "validated" in drivers else ""), ""]
    if len(groups) > 1:
        for title, rs in groups.items():
            lines += _section(title, rs, drivers)
    lines += [
        "## Contacts by kind (all passes)", "", contact_table(results, drivers), "",
        "## Every metric per driver model (mean [95 % bootstrap CI] (n egos))", "",
        "min TTC is infinite without a closing leader: its n counts the runs that had one. "
        "Comfort signals are Savitzky-Golay smoothed; bounds are nuPlan's.", "",
        summary_table(values, drivers), ""]
    if len(groups) > 1:
        for title, rs in groups.items():
            lines += [f"### {title} ({len(rs)} egos)", "",
                      summary_table(metric_values(rs, drivers), drivers), ""]
    lines += [
        "## Closest driver per ego (ADE over the pass [m])", "",
        md_table(["ego", "closest", *(label(d) for d in drivers)], rows), "",
        "## Figures", "", *(f"![{k}]({p.name})" for k, p in figs.items()), "",
        f"Simulated {sim_s:.0f} s of driving in {timing.get('closed_loop_s', float('nan')):.1f} s "
        f"wall ({timing.get('workers')} worker(s)); fits {timing.get('fit_s', float('nan')):.1f}"
        f" s; loading {timing.get('load_s', float('nan')):.1f} s.", ""]
    path = out / "closed_loop.md"
    path.write_text("\n".join(lines))
    contacts = {r.key: {run.driver: [(c.step, c.partner, c.kind.value) for c in run.contacts]
                        for run in r.runs} for r in results}
    (out / "closed_loop_metrics.json").write_text(json.dumps(plain_data(
        {"drivers": list(drivers), "egos": [r.key for r in results],
         "values": {d: {m: values[d][m] for m in METRIC_NAMES} for d in drivers},
         "contacts": contacts, "args": dict(args.items()), "timing": dict(timing)}),
        indent=1, default=str))
    return path
