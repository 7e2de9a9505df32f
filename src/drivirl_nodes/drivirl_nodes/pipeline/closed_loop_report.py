"""The closed-loop report: per driver model the mean and 95 % CI of every registry metric, who
stays closest to each human and who drives most safely, and figures (paths, box plots, a
time-lapse of one run with the reacting neighbours). Matplotlib (Agg), no ROS."""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, ClosedLoopRun
from drivirl_nodes.core.closed_loop_metrics import METRIC_NAMES, REGISTRY
from drivirl_nodes.core.drivers import label, short_label
from drivirl_nodes.core.metrics import mean_std_ci
from drivirl_nodes.core.reward import plain_data
from drivirl_nodes.pipeline import figures
from drivirl_nodes.pipeline.report import fmt, md_table
from drivirl_nodes.pipeline.sources import group_label, source_group

BOX_METRICS = ("ade_m", "fde_m", "progress_ratio", "speed_wasserstein_mps", "jerk_rms_mps3",
               "min_time_headway_s", "min_time_to_collision_s", "neighbour_brake_mps2s")
CRITICAL_TTC_S = 1.5      # a run whose min TTC falls below this counts as critical


def metric_values(results: Sequence, drivers: Sequence[str]) -> dict[str, dict[str, np.ndarray]]:
    """driver -> metric -> (egos,) values (NaN where a run is missing)."""
    out = {d: {m: np.full(len(results), np.nan) for m in METRIC_NAMES} for d in drivers}
    for i, r in enumerate(results):
        for run, vals in zip(r.runs, r.metrics):
            for m, v in vals.items():
                out[run.driver][m][i] = v
    return out


def summary_table(values: Mapping[str, Mapping[str, np.ndarray]], drivers: Sequence[str]) -> str:
    """Rows: metrics; columns: drivers; cells 'mean [lo, hi] (n)' over the egos' finite values
    (min THW / TTC are inf without a leader: n counts the runs that had one)."""
    header = ["metric", *(label(d) for d in drivers)]
    rows = []
    for m in METRIC_NAMES:
        better = "1 = human" if m == "progress_ratio" else \
            ("higher" if REGISTRY[m].higher_is_better else "lower") + " better"
        cells = [f"{m} ({better})"]
        for d in drivers:
            s = mean_std_ci(values[d][m])
            cells.append("-" if s["n"] == 0 else
                         f"{fmt(s['mean'])} [{fmt(s['ci_low'])}, {fmt(s['ci_high'])}] "
                         f"(n={s['n']})")
        rows.append(cells)
    return md_table(header, rows)


def closest_per_ego(results: Sequence, metric: str = "ade_m") -> tuple[list[list], dict]:
    """Per ego the driver with the lowest ``metric`` (rows) and how often each wins."""
    rows, wins = [], {}
    for r in results:
        vals = {run.driver: v[metric] for run, v in zip(r.runs, r.metrics)}
        finite = {d: v for d, v in vals.items() if np.isfinite(v)}
        best = min(finite, key=finite.get) if finite else "-"
        wins[best] = wins.get(best, 0) + 1
        rows.append([r.key, label(best), *(vals.get(d, np.nan) for d in vals)])
    return rows, wins


def collision_sides(results: Sequence, driver: str) -> tuple[int, int]:
    """(collisions with the partner's centre ahead of the ego's, the others) of a driver."""
    dx = [run.collision_dx_m for r in results for run in r.runs
          if run.driver == driver and run.collision_step >= 0]
    ahead = sum(1 for v in dx if v > 0)
    return ahead, len(dx) - ahead


def _findings(results, values, drivers, wins, n_egos) -> list[str]:
    """The report's answers in words, with their numbers."""
    mean = {d: {m: mean_std_ci(values[d][m]) for m in METRIC_NAMES} for d in drivers}
    closest = min(drivers, key=lambda d: mean[d]["ade_m"]["mean"])
    lines = [f"- Closest to the human over the pass (mean ADE): **{label(closest)}**, "
             f"{fmt(mean[closest]['ade_m']['mean'])} m [{fmt(mean[closest]['ade_m']['ci_low'])}, "
             f"{fmt(mean[closest]['ade_m']['ci_high'])}]; per ego it is closest for "
             + ", ".join(f"{label(d)} {k}/{n_egos}" for d, k in
                         sorted(wins.items(), key=lambda kv: -kv[1])) + "."]

    critical = {d: float(np.mean(values[d]["min_time_to_collision_s"] < CRITICAL_TTC_S))
                for d in drivers}

    def safety_key(d):
        return (mean[d]["collision"]["mean"] + mean[d]["offroad"]["mean"], critical[d])
    safest = min(drivers, key=safety_key)
    s = mean[safest]
    lines.append(f"- Most safely (fewest collisions + off-road, then the fewest runs with a "
                 f"min TTC below {CRITICAL_TTC_S} s): **{label(safest)}**: collision rate "
                 f"{fmt(s['collision']['mean'])}, off-road rate {fmt(s['offroad']['mean'])}, "
                 f"runs with min TTC < {CRITICAL_TTC_S} s {fmt(critical[safest])}, neighbours' "
                 f"extra braking {fmt(s['neighbour_brake_mps2s']['mean'])} m/s (means of "
                 "min TTC are dominated by a few near-parallel runs; see the box plot).")
    lines.append("- Who hit whom (partner's centre ahead of the ego's: the ego ran into it; "
                 "behind or beside: a replaying neighbour that does not react, as a leader or "
                 "in a lane change, drove into the ego - a limit of log replay):")
    for d in drivers:
        ahead, other = collision_sides(results, d)
        lines.append(f"  - {label(d)}: {ahead} into a vehicle ahead, {other} hit from behind "
                     "or the side")
    lines.append("- Per driver model:")
    for d in drivers:
        lines.append(f"  - {label(d)}: collision {fmt(mean[d]['collision']['mean'])}, off-road "
                     f"{fmt(mean[d]['offroad']['mean'])}, min TTC < {CRITICAL_TTC_S} s "
                     f"{fmt(critical[d])}, progress "
                     f"{fmt(mean[d]['progress_ratio']['mean'])}, ADE "
                     f"{fmt(mean[d]['ade_m']['mean'])} m")
    return lines


def group_tables(results: Sequence, drivers: Sequence[str]) -> list[str]:
    """The table again per source group (an NGSIM location, CommonRoad), when several ran."""
    groups: dict[str, list] = {}
    for r in results:
        groups.setdefault(source_group(r.location), []).append(r)
    if len(groups) < 2:
        return []
    out = []
    for group, rs in groups.items():
        out += [f"### {group_label(group)} ({len(rs)} egos)", "",
                summary_table(metric_values(rs, drivers), drivers), ""]
    return out


# ---- figures -----------------------------------------------------------------------------------
def plot_paths(results: Sequence, path: Path, n: int = 4) -> Path:
    """Simulated vs human path (x, y) over the pass for the first n egos."""
    plt = figures.agg()
    k = min(n, len(results))
    fig, axes = plt.subplots(k, 1, figsize=(10, 2.4 * k), squeeze=False)
    for ax, r in zip(axes[:, 0], results[:k]):
        run0 = r.runs[0]
        ax.plot(run0.human_x_m, run0.human_y_m, "k-", lw=2.5, label="human")
        for run in r.runs:
            ax.plot(run.x_m, run.y_m, lw=1.2, label=label(run.driver))
            if run.collision_step >= 0:
                ax.plot(run.x_m[-1], run.y_m[-1], "rx", ms=9)
        ax.set_title(f"{r.key} (x marks a collision)", fontsize=9)
        ax.set_ylabel("y [m]")
    axes[-1, 0].set_xlabel("x [m]")
    axes[0, 0].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    return figures.save(fig, path)


def plot_boxes(values, drivers: Sequence[str], path: Path) -> Path:
    """One box plot per metric, a box per driver model (finite values)."""
    plt = figures.agg()
    fig, axes = plt.subplots(2, 4, figsize=(14, 6))
    for ax, m in zip(axes.ravel(), BOX_METRICS):
        data = [values[d][m][np.isfinite(values[d][m])] for d in drivers]
        ax.boxplot([v if v.size else [np.nan] for v in data])
        ax.set_xticks(range(1, len(drivers) + 1), [short_label(d) for d in drivers],
                      fontsize=8)
        ax.set_title(m, fontsize=9)
    fig.tight_layout()
    return figures.save(fig, path)


def plot_timelapse(run: ClosedLoopRun, path: Path, every_s: float = 2.0) -> Path:
    """Snapshots of one run: ego (blue), human (dashed), neighbours (grey replaying, red
    overridden), one row per snapshot, x relative to the ego."""
    from matplotlib.patches import Rectangle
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


def write_report(results: Sequence, out: Path, config: ClosedLoopConfig,
                 drivers: Sequence[str], args: Mapping, timing: Mapping,
                 timelapse: ClosedLoopRun | None = None) -> Path:
    """reports/<name>/closed_loop.md (+ closed_loop_metrics.json and PNG figures)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = sorted(results, key=lambda r: r.key)
    values = metric_values(results, drivers)
    rows, wins = closest_per_ego(results)
    figs = {"paths": plot_paths(results, out / "closed_loop_paths.png"),
            "boxes": plot_boxes(values, drivers, out / "closed_loop_boxes.png")}
    if timelapse is not None:
        figs["timelapse"] = plot_timelapse(timelapse, out / "closed_loop_timelapse.png")
    sim_s = sum(run.steps * run.dt_s for r in results for run in r.runs)
    locs = sorted({r.location for r in results})
    lines = [
        "# Closed-loop evaluation", "",
        f"{len(results)} egos from {len(locs)} locations ({', '.join(locs[:4])}"
        f"{', ...' if len(locs) > 4 else ''}); drivers: {', '.join(label(d) for d in drivers)}.",
        _skipped_line(timing.get("skipped_without_weights", [])),
        f"Start: {args.get('start', 'pass')} (pass = the ego's first logged frame; the reward "
        "weights were fitted on the driver's clean-mode training scenes, so a pass start "
        "includes the windows the fit saw, driven from simulated states). Re-planning every "
        f"{config.period_s} s, selection {config.selection.value}, seed {config.seed}; "
        "neighbours replay their log and react through the IDM override chain; a run ends at "
        "the end of the ego's logged pass or its first collision / off-road.", "",
        "## Findings", "", *_findings(results, values, drivers, wins, len(results)), "",
        "## Metrics per driver model (mean [95 % CI] (n egos))", "",
        "All egos. min THW / min TTC are infinite without a leader (or without closing in): "
        "their n counts the runs that had one.", "",
        summary_table(values, drivers), "", *group_tables(results, drivers),
        "## Closest driver per ego (ADE over the pass [m])", "",
        md_table(["ego", "closest", *(label(d) for d in drivers)], rows), "",
        "## Figures", "", *(f"![{k}]({p.name})" for k, p in figs.items()), "",
        f"Simulated {sim_s:.0f} s of driving in {timing.get('closed_loop_s', float('nan')):.1f} s "
        f"wall ({timing.get('workers')} worker(s)); fits {timing.get('fit_s', float('nan')):.1f}"
        f" s; loading {timing.get('load_s', float('nan')):.1f} s.", ""]
    path = out / "closed_loop.md"
    path.write_text("\n".join(lines))
    (out / "closed_loop_metrics.json").write_text(json.dumps(plain_data(
        {"drivers": list(drivers), "egos": [r.key for r in results],
         "values": {d: {m: values[d][m] for m in METRIC_NAMES} for d in drivers},
         "args": {k: v for k, v in args.items()}, "timing": dict(timing)}), indent=1,
        default=str))
    return path
