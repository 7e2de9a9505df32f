"""The environment model, calibrated on validation data (never on test scenes).

Validation split: every evaluated driver's *training* scenes (the protocol's split, so the test
scenes are never touched) are cut in time order into fit scenes (the first two thirds) and
validation scenes (the last third, at least one). For each candidate ``EnvironmentConfig``
(IDM desired time gap tau, jam gap s0 - together they set the override threshold s*, the gap
under which a neighbour stops replaying its log -, the desired speed v0 of an overridden
neighbour, and log replay without any reactive response) the buffers are rolled out in that
environment, the general reward is fitted on the pooled fit scenes (validity filter as in the
protocol), and its human likeness is measured on the validation scenes. The calibrated setting
is the base one unless another beats it on validation by more than two paired standard errors
(``choose``); the whole table is the sensitivity study.

Run: ``python -m drivirl_nodes.pipeline.env_calibration --data DIR [--source i80] [--out DIR]``.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_buffers as PB
from drivirl_nodes.pipeline import protocol_config as PC
from drivirl_nodes.pipeline.cli_guard import guarded_cli
from drivirl_nodes.pipeline.sources import data_names, data_sources


@dataclass(frozen=True)
class EnvSetting:
    """One candidate environment model."""

    label: str
    environment: EnvironmentConfig


@dataclass(frozen=True)
class EnvScore:
    """Validation result of one setting (HL [m] of the general reward on validation scenes)."""

    label: str
    hl_validation_m: float
    hl_fit_m: float
    n_fit_scenes: int
    n_validation_scenes: int
    n_dropped: int
    seconds: float
    hl_per_scene_m: tuple[float, ...] = ()     # validation scenes, in a fixed order


def default_settings(base: EnvironmentConfig) -> list[EnvSetting]:
    """The sensitivity grid around ``base``: tau, s0, v0 of overridden neighbours, log replay."""
    out = [EnvSetting(f"base (tau {base.idm.tau:g} s, s0 {base.idm.s0:g} m, v0 {base.idm_v0})",
                      base)]
    for tau in (0.5, 1.5, 2.0):
        if tau != base.idm.tau:
            out.append(EnvSetting(f"tau {tau:g} s", replace(base, idm=replace(base.idm, tau=tau))))
    for s0 in (2.0, 4.0):
        if s0 != base.idm.s0:
            out.append(EnvSetting(f"s0 {s0:g} m", replace(base, idm=replace(base.idm, s0=s0))))
    other = "at_override" if base.idm_v0 == "log" else "log"
    out.append(EnvSetting(f"v0 {other}", replace(base, idm_v0=other)))
    out.append(EnvSetting("log replay (no reactive response)",
                          replace(base, neighbour_mode="log")))
    return out


def validation_split(train_scenes: Sequence) -> tuple[list, list]:
    """(fit, validation): the last third (>= 1) of a driver's training scenes, in time order."""
    n = len(train_scenes)
    n_val = max(1, n // 3)
    return list(train_scenes[:n - n_val]), list(train_scenes[n - n_val:])


def score_setting(drivers: list, setting: EnvSetting, config, cache_dir=None) -> EnvScore:
    """Fit the general reward on the fit scenes in this environment, score validation."""
    t0 = time.perf_counter()
    cfg = replace(config, environment=setting.environment)
    fits, vals, dropped = [], [], 0
    for road, fit, val in drivers:
        tr = PB.build_buffer(fit, road, cfg, "proposed", cache_dir=cache_dir)
        ok = PB.valid_demos(tr, cfg)
        dropped += int((~ok).sum())
        fits.append(tr.select(ok))
        vals.append(PB.build_buffer(val, road, cfg, "proposed", cache_dir=cache_dir))
    general = P.fit_general(fits, cfg)
    hl_val = [P.evaluate(general, v, cfg.hl_k)["hl"] for v in vals if v.n_scenes]
    hl_fit = [P.evaluate(general, f, cfg.hl_k)["hl"] for f in fits if f.n_scenes]
    per = np.concatenate(hl_val)
    return EnvScore(setting.label, float(np.mean(per)),
                    float(np.mean(np.concatenate(hl_fit))), sum(f.n_scenes for f in fits),
                    sum(v.n_scenes for v in vals), dropped, time.perf_counter() - t0,
                    tuple(map(float, per)))


def choose(scores: Sequence[EnvScore]) -> EnvScore:
    """The base setting unless another is better on validation by more than 2 paired
    standard errors (per-scene differences): a 59-scene validation set cannot tell 0.05 m."""
    base = scores[0]
    best = min(scores, key=lambda s: s.hl_validation_m)
    d = np.subtract(best.hl_per_scene_m, base.hl_per_scene_m)
    if best is base or d.size < 2:
        return base
    se = float(np.std(d, ddof=1) / np.sqrt(d.size))
    return best if -float(np.mean(d)) > 2.0 * se else base


def calibrate(sources, config, settings: Sequence[EnvSetting] | None = None,
              cache_dir=None) -> list[EnvScore]:
    """Scores of every setting on the evaluated drivers' validation scenes."""
    ev, _ = P.eligible_drivers(sources, config)
    drivers = []
    for si, vid in ev:
        tracks, road = sources[si]
        train, _test = P.driver_split(tracks, road, vid, config)
        fit, val = validation_split(train)
        if fit and val:
            drivers.append((road, fit, val))
    return [score_setting(drivers, s, config, cache_dir)
            for s in (settings or default_settings(config.environment))]


def format_scores(scores: Sequence[EnvScore], title: str = "") -> str:
    best = choose(scores)
    base = np.asarray(scores[0].hl_per_scene_m)
    lines = [f"## Environment model sensitivity{': ' + title if title else ''} (general reward; "
             "validation scenes carved from training drivers' training scenes)", "",
             "| setting | HL validation [m] | vs base (paired SE) [m] | HL fit [m] | fit scenes | "
             "validation scenes | fit demos dropped |", "|---|---|---|---|---|---|---|"]
    for s in scores:
        mark = " **(chosen)**" if s is best else ""
        d = np.asarray(s.hl_per_scene_m) - base
        vs = "–" if s is scores[0] or d.size < 2 else \
            f"{d.mean():+.3f} ({d.std(ddof=1) / np.sqrt(d.size):.3f})"
        lines.append(f"| {s.label}{mark} | {s.hl_validation_m:.3f} | {vs} | {s.hl_fit_m:.3f} | "
                     f"{s.n_fit_scenes} | {s.n_validation_scenes} | {s.n_dropped} |")
    lines += ["", "The override threshold is the IDM desired gap s*(s0, tau) (no separate "
              "field); the leader choice of an overridden neighbour is not an EnvironmentConfig "
              "field, so it is not varied here.", ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drivirl_nodes.pipeline.env_calibration")
    ap.add_argument("--data", required=True)
    ap.add_argument("--source", default="i80", choices=data_names())
    ap.add_argument("--mode", default="clean", choices=("clean", "paper"))
    ap.add_argument("--smoothing", default=None, choices=("causal", "centred"))
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    smoothing = a.smoothing or ("centred" if a.mode == "paper" else "causal")
    sources = [s.pair for s in data_sources(a.data, a.source, smoothing)]
    config = (PC.ProtocolConfig.paper if a.mode == "paper" else PC.ProtocolConfig.clean)()
    text = format_scores(calibrate(sources, config, cache_dir=a.cache_dir),
                         f"{a.source}, {a.mode} mode, {smoothing} smoothing")
    print(text)
    if a.out:
        Path(a.out).mkdir(parents=True, exist_ok=True)
        (Path(a.out) / "env_sensitivity.md").write_text(text)
    return 0


@guarded_cli("environment calibration stopped, nothing written")
def cli(argv: Sequence[str] | None = None) -> int:
    """``main`` with bad input as one line, Ctrl-C as one line (``cli_guard``)."""
    return main(argv)


if __name__ == "__main__":
    sys.exit(cli())
