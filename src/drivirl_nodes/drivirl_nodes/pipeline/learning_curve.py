"""Learning curve: test human likeness vs the number of training scenes per driver.

For each n in (1, 2, 4, 8, 16, 35) that some drivers reach (validity-filtered training scenes),
every such driver keeps only its first n training scenes (time order in clean mode, the
split's random order in paper mode); on those:

- plain personalized: the protocol's per-driver fit on the n scenes;
- general: one fit on the pooled first-n scenes of the same drivers (so the population model
  sees n scenes per driver too);
- shrunk personalized: the MAP fit on the n scenes under the prior centred on that general fit,
  with the protocol's cross-validated strength.

All three are evaluated on each driver's full test scenes and averaged over the same drivers.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivirl_nodes.core.irl import fit_maxent
from drivirl_nodes.pipeline.personalization import shrunk_fit

N_GRID = (1, 2, 4, 8, 16, 35)
METHODS = ("personalized (plain)", "personalized (shrunk)", "general")


@dataclass(frozen=True)
class CurvePoint:
    """Mean test HL [m] over the drivers with at least n valid training scenes."""

    n_scenes: int
    n_drivers: int
    hl_plain_m: float
    hl_shrunk_m: float
    hl_general_m: float


def learning_curve(result, variant: str = "proposed", grid: Sequence[int] = N_GRID
                   ) -> list[CurvePoint]:
    """The curve of one ProtocolResult (its buffers, config and chosen prior strength)."""
    from drivirl_nodes.pipeline import protocol
    cfg = result.config
    irl = protocol.irl_for(cfg)
    choice = result.strengths.get(variant)
    if choice is None:
        return []
    bufs = {d: b[variant] for d, b in result.buffers.items() if variant in b}
    points = []
    for n in grid:
        keys = sorted(d for d, b in bufs.items()
                      if b["train"].n_scenes >= n and b["test"].n_scenes > 0)
        if len(keys) < 2:
            continue
        trains = {d: bufs[d]["train"].select(np.arange(n)) for d in keys}
        general = protocol.fit_general(list(trains.values()), cfg)
        hl = {m: [] for m in METHODS}
        for d in keys:
            te = bufs[d]["test"]
            plain, _ = fit_maxent(trains[d], irl, driver_id=d)
            shrunk, _ = shrunk_fit(trains[d], general, choice.prior_strength, irl, d)
            for m, w in zip(METHODS, (plain, shrunk, general)):
                hl[m].append(protocol.evaluate(w, te, cfg.hl_k)["hl_mean"])
        points.append(CurvePoint(n, len(keys), *(float(np.nanmean(hl[m])) for m in METHODS)))
    return points


def format_curve(points: Sequence[CurvePoint], title: str = "") -> str:
    """Markdown table of the curve."""
    lines = [f"## Learning curve{': ' + title if title else ''}: test human likeness [m] vs "
             "training scenes per driver", "",
             "| training scenes | drivers | personalized (plain) | personalized (shrunk) "
             "| general |",
             "|---|---|---|---|---|"]
    for p in points:
        lines.append(f"| {p.n_scenes} | {p.n_drivers} | {p.hl_plain_m:.3f} | "
                     f"{p.hl_shrunk_m:.3f} | {p.hl_general_m:.3f} |")
    if not points:
        lines.append("| – | 0 | – | – | – |")
    lines += ["", "Each row: drivers with at least that many valid training scenes, first n "
              "kept; the general model is refitted on n scenes per driver of the same drivers; "
              "the shrunk fit uses the run's cross-validated prior strength. Paper: none "
              "(the paper reports 35 training scenes only).", ""]
    return "\n".join(lines)


def plot_curve(points: Sequence[CurvePoint], path: str | Path, title: str = "") -> Path:
    """The curve as a PNG (log2 x axis)."""
    from drivirl_nodes.pipeline.figures import agg, save
    plt = agg()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    n = [p.n_scenes for p in points]
    for label, attr, style in (("personalized (plain)", "hl_plain_m", "o-"),
                               ("personalized (shrunk)", "hl_shrunk_m", "s-"),
                               ("general", "hl_general_m", "^--")):
        ax.plot(n, [getattr(p, attr) for p in points], style, label=label)
    for p in points:
        ax.annotate(f"{p.n_drivers}", (p.n_scenes, p.hl_general_m), fontsize=7,
                    textcoords="offset points", xytext=(0, -12), ha="center")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("training scenes per driver (annotated: drivers)")
    ax.set_ylabel("test human likeness [m]")
    ax.set_title(title or "Learning curve", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, path)
