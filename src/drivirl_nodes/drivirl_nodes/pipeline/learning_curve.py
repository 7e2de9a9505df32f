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
from drivirl_nodes.pipeline import protocol
from drivirl_nodes.pipeline.figures import agg, save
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
    sd_gap_m: float = float("nan")     # sd over drivers of plain - general [m]


def learning_curve(result, variant: str = "proposed", grid: Sequence[int] = N_GRID
                   ) -> list[CurvePoint]:
    """The curve of one ProtocolResult (its buffers, config and chosen prior strength)."""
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
        gap = np.array(hl[METHODS[0]]) - np.array(hl[METHODS[2]])
        gap = gap[np.isfinite(gap)]
        points.append(CurvePoint(n, len(keys), *(float(np.nanmean(hl[m])) for m in METHODS),
                                 float(gap.std(ddof=1)) if gap.size > 1 else float("nan")))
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


@dataclass(frozen=True)
class GapFit:
    """The gap personalized (plain) - general [m] of a learning curve fitted as a + b / n
    (least squares, each point weighted by its number of drivers): the gap a per-driver fit
    pays for having only n windows shrinks like 1 / n; a < 0 would mean the plain fit beats
    general from n_cross = -b / a windows on (inf when a >= 0: never, on this fit)."""

    a_m: float
    b_m: float
    n_cross: float
    n_points: int
    # the n from which the fitted gap is below -t(0.975, D - 1) sd / sqrt(D), the gap a paired
    # t-test over D drivers (D and sd of the curve's last point) would call significant (inf:
    # never on this fit)
    n_significant: float = float("inf")
    n_drivers_last: int = 0
    sd_gap_last_m: float = float("nan")
    # the drivers a paired t-test would need to call the asymptotic gain a significant at that
    # spread (the smallest D with t(0.975, D - 1) sd / sqrt(D) < -a; inf when a >= 0)
    drivers_needed: float = float("inf")


def fit_gap(points: Sequence[CurvePoint]) -> GapFit | None:
    """``GapFit`` of the curve's points with finite plain and general HL (None below 2)."""
    pts = [p for p in points if np.isfinite(p.hl_plain_m) and np.isfinite(p.hl_general_m)]
    if len(pts) < 2:
        return None
    n = np.array([p.n_scenes for p in pts], float)
    gap = np.array([p.hl_plain_m - p.hl_general_m for p in pts])
    w = np.sqrt(np.array([p.n_drivers for p in pts], float))
    A = np.stack([np.ones_like(n), 1.0 / n], axis=1) * w[:, None]
    (a, b), *_ = np.linalg.lstsq(A, gap * w, rcond=None)
    cross = float(-b / a) if a < 0 and b > 0 else float("inf")
    # deferred on purpose: scipy.stats costs ~0.5 s of CPU at import, and every train/report
    # command imports this module through the report, most never fitting a gap
    from scipy.stats import t as student_t

    last = pts[-1]
    margin = float(student_t.ppf(0.975, last.n_drivers - 1) * last.sd_gap_m
                   / np.sqrt(last.n_drivers)) if last.n_drivers > 1 else float("nan")
    sig = float(b / (-a - margin)) if np.isfinite(margin) and -a > margin and b > 0 \
        else float("inf")
    need = float("inf")
    if a < 0 and np.isfinite(last.sd_gap_m):
        need = float(next((D for D in range(2, 100_000)
                           if student_t.ppf(0.975, D - 1) * last.sd_gap_m / np.sqrt(D) < -a),
                          float("inf")))
    return GapFit(float(a), float(b), cross, len(pts), sig, last.n_drivers, last.sd_gap_m, need)


def format_gap(fit: GapFit | None, title: str = "") -> str:
    """One paragraph on the fitted gap."""
    if fit is None:
        return f"Learning-curve fit{' (' + title + ')' if title else ''}: too few points.\n"
    when = (f"the per-driver fit would match general from about {fit.n_cross:.0f} valid "
            "windows per driver" if np.isfinite(fit.n_cross) else
            f"the gap does not close on this fit (asymptote {fit.a_m:+.3f} m)")
    sig = (f"with {fit.n_drivers_last} drivers and the last point's spread (sd "
           f"{fit.sd_gap_last_m:.3f} m) a paired t-test would find it better with p < 0.05 from "
           f"about {fit.n_significant:.0f} windows per driver" if np.isfinite(fit.n_significant)
           else f"with {fit.n_drivers_last} drivers and the last point's spread (sd "
                f"{fit.sd_gap_last_m:.3f} m) no number of windows makes it significantly better "
                "on this fit" + (f" (at that spread it would take about {fit.drivers_needed:.0f} "
                                 "drivers with many windows each)"
                                 if np.isfinite(fit.drivers_needed) else ""))
    return (f"Learning-curve fit{' (' + title + ')' if title else ''}: plain personalized - "
            f"general = {fit.a_m:+.3f} + {fit.b_m:.3f} / n m over {fit.n_points} points; "
            f"{when}; {sig}.\n")
