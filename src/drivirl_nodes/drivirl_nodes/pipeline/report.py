"""Evaluation report: ``reports/<name>/report.md`` with the paper's tables, plus PNG figures.

Inputs are ProtocolResults (``core.protocol.run_protocol``), one per protocol mode ('paper',
'clean'), and the sources they were computed from. Written files:

- ``report.md``: Fig. 7(b) (HL of personalized, general, IDM+MOBIL, constant velocity: mean,
  std, 95 % CI, paired t-test personalized vs general), Table 1/2 (training HL, training LL,
  testing HL for proposed and the two ablations, personalized/general), Table 3 (forecasting
  setting); the paper's published numbers beside ours and what differs in the data;
- ``metrics.json``: every number of the tables (tests compare them with metrics recomputed
  from the saved weights); ``drivers_<mode>.csv``: the per-driver rows;
- ``training_curves_<mode>.png`` (like Fig. 5), ``hl_boxplot_<mode>.png`` (like Fig. 7),
  ``candidates_<mode>_<driver>.png`` (like Fig. 6: candidates coloured by probability, the
  human trajectory, the top-3 weighted features).

matplotlib with the Agg backend; no ROS.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from drivirl_nodes.core.drivers import driver_models
from drivirl_nodes.core.reward import probabilities, rewards
from drivirl_nodes.pipeline import (
    figures,
    learning_curve,
    protocol,
    protocol_buffers,
    protocol_config,
    tables,
)
from drivirl_nodes.pipeline.tables import headline

VARIANT_LABEL = {"proposed": "Proposed", "no_interaction": "W/o interaction awareness",
                 "no_reactive": "W/o reactive response", "forecast": "W/ forecasting model",
                 "extended": "Extended features (desired speed, flow, headway)"}


# ---- formatting ----------------------------------------------------------------------------------
def fmt(v, digits: int = 3) -> str:
    """A table cell: number with ``digits`` decimals, '-' for missing/NaN."""
    if v is None:
        return "-"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(f):
        return "-"
    return f"{f:.{digits}f}"


def md_table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A Markdown pipe table (cells formatted with ``fmt``)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lines.append("| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in r) + " |")
    return "\n".join(lines)


# ---- figures -----------------------------------------------------------------------------------


def plot_training_curves(histories: Mapping[str, Mapping[str, np.ndarray]], path: str | Path,
                         title: str = "") -> Path:
    """Fig. 5-like: mean log-likelihood, feature difference and training HL per epoch.

    histories: {label: history of ``irl.fit_maxent``}; 'general' is drawn bold, the drivers thin
    with their mean dashed.
    """
    plt = figures.agg()
    keys = (("log_likelihood", "log-likelihood of the demonstrations"),
            ("feature_difference", "feature difference |f_h - E[f]|"),
            ("human_likeness", "training human likeness [m]"))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    drivers = {k: h for k, h in histories.items() if k != "general"}
    for ax, (key, label) in zip(axes, keys):
        curves = [np.asarray(h[key], float) for h in drivers.values() if key in h]
        for c in curves:
            ax.plot(np.arange(1, len(c) + 1), c, color="tab:blue", alpha=0.25, lw=0.8)
        if curves:
            n = min(len(c) for c in curves)
            ax.plot(np.arange(1, n + 1), np.nanmean([c[:n] for c in curves], axis=0),
                    color="tab:blue", ls="--", lw=2, label=f"personalized, mean of {len(curves)}")
        if "general" in histories and key in histories["general"]:
            g = np.asarray(histories["general"][key], float)
            ax.plot(np.arange(1, len(g) + 1), g, color="tab:red", lw=2, label="general")
        ax.set_xlabel("epoch")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return figures.save(fig, path)


def plot_hl_box(values: Mapping[str, np.ndarray], path: str | Path, title: str = "") -> Path:
    """Fig. 7-like box plot of per-driver test HL [m] per method."""
    plt = figures.agg()
    models = {m.name: m for m in driver_models()}
    names = [k for k in models if k in values] + [k for k in values if k not in models]
    data = [np.asarray(values[k], float)[np.isfinite(np.asarray(values[k], float))] for k in names]
    # ~1.1 in per method and labels at 30 degrees: seven method names side by side overlapped
    fig, ax = plt.subplots(figsize=(max(6.5, 1.1 * len(names) + 1.0), 4.6))
    ax.boxplot(data, showmeans=True)
    ax.set_xticks(range(1, len(names) + 1),
                  [models[k].short_label if k in models else k for k in names],
                  rotation=30, ha="right", rotation_mode="anchor")
    for i, k in enumerate(names, start=1):
        paper = models[k].paper_hl_m if k in models else None
        if paper is not None:
            ax.plot([i - 0.3, i + 0.3], [paper] * 2, color="tab:gray", ls=":", lw=1.5)
    ax.set_ylabel("test human likeness [m] (per driver)")
    ax.set_title(title or "Human likeness on held-out scenes (dotted: paper means)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return figures.save(fig, path)


def plot_candidates(x: np.ndarray, y: np.ndarray, probs: np.ndarray, human_x: np.ndarray,
                    human_y: np.ndarray, weights, road, path: str | Path, title: str = "",
                    neighbours: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """Fig. 6-like: executed candidate paths coloured by probability, the human (logged)
    trajectory, lane bands, and the top-3 weighted features (|weight|, collision excluded)."""
    plt = figures.agg()
    from matplotlib import cm, colors  # deferred: after figures.agg chose the backend
    fig, ax = plt.subplots(figsize=(10, 3.6))
    x0 = float(human_x[0])
    lo, hi = float(min(np.nanmin(x), np.nanmin(human_x))) - 5, \
        float(max(np.nanmax(x), np.nanmax(human_x))) + 5
    for ln in road.lanes:
        ax.axhspan(ln.y_centre_m - ln.width_m / 2, ln.y_centre_m + ln.width_m / 2,
                   xmin=0, xmax=1, color="0.93" if ln.kind == "main" else "0.85", zorder=0)
        for e in (ln.y_centre_m - ln.width_m / 2, ln.y_centre_m + ln.width_m / 2):
            ax.axhline(e, color="0.7", lw=0.5, zorder=1)
    norm = colors.Normalize(0.0, float(np.nanmax(probs)) if np.size(probs) else 1.0)
    cmap = cm.viridis
    for j in np.argsort(probs):        # most probable drawn last (on top)
        ax.plot(x[j] - x0, y[j], color=cmap(norm(probs[j])), lw=1.0 + 2.5 * norm(probs[j]),
                zorder=2)
    if neighbours is not None:
        nx, ny = neighbours
        ok = np.isfinite(nx) & np.isfinite(ny)
        ax.scatter(nx[ok] - x0, ny[ok], s=8, color="0.4", marker="s", zorder=2,
                   label="neighbours at t0")
    ax.plot(human_x - x0, human_y, color="tab:red", lw=2.2, ls="--", label="human (log)", zorder=3)
    sm = cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, label="probability")
    w = np.asarray(weights.weights, float)
    names = list(weights.feature_names)
    order = [i for i in np.argsort(-np.abs(w)) if names[i] != "collision"][:3]
    txt = "top-3 weights: " + ", ".join(f"{names[i]} {w[i]:+.2f}" for i in order)
    ax.text(0.01, 0.97, txt, transform=ax.transAxes, va="top", fontsize=8,
            bbox=dict(facecolor="white", alpha=0.8, lw=0))
    ax.set_xlim(lo - x0, hi - x0)
    ys = np.concatenate([np.ravel(y), np.ravel(human_y)])
    ax.set_ylim(float(np.nanmin(ys)) - 4, float(np.nanmax(ys)) + 4)
    ax.set_xlabel("x - x0 [m] (direction of travel)")
    ax.set_ylabel("y [m] (left)")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return figures.save(fig, path)


# ---- assembly ------------------------------------------------------------------------------------
def _source_of(run, key: str):
    loc, _, vid = key.rpartition(":")
    for tracks, road in run.sources:
        if tracks.location == loc and int(vid) in set(tracks.vehicle_ids().tolist()):
            return tracks, road, int(vid)
    return None


def candidate_figure(run, key: str, path: Path, mode: str) -> dict | None:
    """Fig. 6 for one driver: its first held-out scene, personalized proposed weights."""
    res = run.result
    w = res.personalized.get(key, {}).get("proposed")
    found = _source_of(run, key)
    if w is None or found is None:
        return None
    tracks, road, vid = found
    _train, test = protocol.driver_split(tracks, road, vid, res.config)
    if not test:
        return None
    scene = test[0]
    e = protocol_buffers.scene_entries(scene, road, res.config, "proposed")
    h = e["human_index"]
    gen = np.arange(len(e["fde"])) != h
    cols = [e["feature_names"].index(n) for n in w.feature_names]
    p = probabilities(rewards(e["features"][gen][:, cols], w))
    ro = e["rollout"]
    sc = e["scene"]
    nb = (sc.neighbour_x[:, 0], sc.neighbour_y[:, 0])
    best = int(np.argmax(p))
    lat = {1: "change left", 0: "keep lane", -1: "change right"}
    lat_p = {name: float(p[e["candidates"].lateral[gen] == d].sum()) for d, name in lat.items()}
    title = (f"{mode}: driver {key}, scene {scene.scene_id}\nmost probable candidate "
             f"{p[best]:.0%} ({lat[int(e['candidates'].lateral[gen][best])]}); by decision: "
             + ", ".join(f"{k} {v:.0%}" for k, v in lat_p.items() if v > 0))
    plot_candidates(ro.x[gen], ro.y[gen], p, scene.ego_x[:ro.steps + 1],
                    scene.ego_y[:ro.steps + 1], w, road, path, title, nb)
    return {"driver": key, "scene": scene.scene_id, "p_best": float(p[best]),
            "lateral_probability": lat_p, "file": path.name}


def _demote(md: str) -> str:
    return "\n".join(("#" + ln) if ln.startswith("#") else ln for ln in md.splitlines())


def _records(df) -> list[dict]:
    out = []
    for rec in df.to_dict(orient="records"):
        out.append({k: (None if isinstance(v, float) and not math.isfinite(v) else
                        (v.item() if isinstance(v, np.generic) else v)) for k, v in rec.items()})
    return out


def write_report(runs: Mapping[str, object], out_dir: str | Path, name: str = "",
                 command: str = "", n_candidate_drivers: int = 3) -> Path:
    """Write report.md, metrics.json, drivers_<mode>.csv and the PNG figures for the
    TrainingRuns of each protocol mode ({'clean': run, 'paper': run}); returns report.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics: dict = {"name": name, "modes": {}}
    first = next(iter(runs.values()))
    lines = [f"# drivirl evaluation report{': ' + name if name else ''}", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += ["Sources (tracks rebuilt from these, held-out scenes evaluated with the weights "
              "trained in this run):", ""]
    lines += [f"- {lab}" for lab in first.labels] + [""]
    for mode, run in runs.items():
        res = run.result
        cfg = res.config
        res.rows.to_csv(out / f"drivers_{mode}.csv", index=False)
        figs = []
        hist = run.histories.get("proposed", {})
        if hist:
            figs.append(plot_training_curves(hist, out / f"training_curves_{mode}.png",
                                             f"{mode} mode: proposed variant, per-epoch training").name)
        box = {h.name: h.values(res.drivers) for h in headline(res.drivers)
               if h.held_by(res.drivers)}
        if box:
            figs.append(plot_hl_box(box, out / f"hl_boxplot_{mode}.png",
                                    f"{mode} mode: test human likeness per driver "
                                    "(dotted: paper means)").name)
        cand = []
        for key in [r.driver for r in res.drivers][:n_candidate_drivers]:
            info = candidate_figure(run, key, out / f"candidates_{mode}_{key.replace(':', '_')}.png",
                                    mode)
            if info:
                cand.append(info)
        tm = res.timing
        lines += [f"## Mode `{mode}`", "",
                  f"{len(res.drivers)} evaluated drivers, seed {cfg.seed}, {cfg.irl.epochs} epochs, "
                  f"n_train {cfg.n_train}; trained in {run.seconds:.1f} s on {run.n_workers} "
                  f"worker(s) ({run.scheduler}); per-driver job time summed "
                  f"{tm.get('job_seconds_sum', float('nan')):.1f} s.", ""]
        lines += [_demote(tables.format_tables(res)), ""]
        curve = learning_curve.learning_curve(res)
        lines += [_demote(learning_curve.format_curve(curve, f"{mode} mode")), ""]
        if curve:
            figs.append(learning_curve.plot_curve(curve, out / f"learning_curve_{mode}.png",
                                                  f"{mode} mode").name)
        lines += ["### Figures", ""]
        for f in figs:
            lines.append(f"![{f}]({f})")
        for c in cand:
            lines.append(f"![{c['file']}]({c['file']})")
            lines.append(f"Fig. 6-like, driver {c['driver']}, scene {c['scene']}: most probable "
                         f"candidate {c['p_best']:.0%}; probability by lateral decision: "
                         + ", ".join(f"{k} {v:.0%}" for k, v in c["lateral_probability"].items()))
        lines.append("")
        metrics["modes"][mode] = {
            "config": protocol_config.config_dict(cfg),
            "tables": {k: _records(v) for k, v in res.tables.items()},
            "learning_curve": [vars(p) for p in curve],
            "prior_strengths": {v: c.strength for v, c in res.strengths.items()},
            "prior_population_sd": {v: dict(zip(c.feature_names, c.population_sd))
                                    for v, c in res.strengths.items() if c.precision},
            "n_drivers": len(res.drivers), "drivers": [r.driver for r in res.drivers],
            "seconds": run.seconds, "workers": run.n_workers, "scheduler": run.scheduler,
            "figures": figs + [c["file"] for c in cand], "candidates": cand}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=str))
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
