"""Driving weights: the reward weights the planner drives with, offline and live.

The paper's weights (``train``'s ``<out>/<driver>.yaml``, the ``proposed`` variant) are fitted
for open-loop human likeness: eight features, unconstrained. A car driven by them has no
desired speed, and an unconstrained fit can pay for a cost (a learned driver that stood still
for 45 s). Driving weights are fitted by the clean protocol on the ``extended`` feature set
with the cost features bounded at 0 (``core.planner.DRIVING_COSTS``, L-BFGS-B), and each
personal model carries its driver's preferred time headway in its summary
(``PREFERRED_HEADWAY_KEY``, from its training windows only). Besides the plain and shrunk
fits, each driver can get the closed-loop validated one on request
(``pipeline.personal_validation``: its own prior strength, chosen by driving its training
windows before its first test window).

``fit_driving`` is the one fit: ``closedloop`` evaluates its weights and ``train`` writes them
to ``<out>/driving/`` (``write_driving_weights``), where ``online --closed-loop`` (the planner
node in closed-loop mode) finds them. The same sources, drivers and seed give the same weights
in both: the drivers are the selected ones, or every driver with enough scenes (no pool-only
drivers: the general weights pool the evaluated drivers' training scenes).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, PassWorld
from drivirl_nodes.core.errors import ConfigError, DataError
from drivirl_nodes.core.feature_registry import EXTENDED_VARIANT
from drivirl_nodes.core.planner import DRIVING_COSTS
from drivirl_nodes.core.reward import RewardWeights, load_weights, save_weights
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.traits import run_traits
from drivirl_nodes.core.types import TrackSet
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_config as PC
from drivirl_nodes.pipeline.personal_validation import (
    ValidatedChoice,
    ValidationConfig,
    ValidationJob,
    validate_drivers,
    with_headway,
)
from drivirl_nodes.pipeline.planner_settings import PlannerSettings
from drivirl_nodes.pipeline.planning import (
    DRIVING_SUBDIR,
    FITTED_FOR_DRIVING,
    FITTED_FOR_KEY,
    SHRUNK_SUBDIR,
    VALIDATED_SUBDIR,
)
from drivirl_nodes.pipeline.protocol_config import ProtocolConfig, ProtocolMode


def driving_config(base: ProtocolConfig) -> ProtocolConfig:
    """``base`` (a clean-mode config: ``training.make_config('clean', ...)``) with the cost
    features bounded at 0; the bounds need the clean mode's L-BFGS fit (ValueError else)."""
    if base.mode is not ProtocolMode.CLEAN:
        raise ValueError(f"driving weights are fitted in clean mode, not {base.mode.value}")
    return replace(base, irl=replace(base.irl, nonpositive=DRIVING_COSTS))


@dataclass(frozen=True)
class DriverDriving:
    """One evaluated driver's driving weights: plain and shrunk personalized fits (None: no
    valid training demonstration), each with its preferred headway [s] in the summary, the
    closed-loop validated one (``pipeline.personal_validation``: its own strength, general
    when that won) and where its first test scene starts (frame)."""

    key: str
    source: int                        # index into the fit's sources
    ego_id: int
    test_frame0: int
    headway_s: float
    personalized: RewardWeights | None
    shrunk: RewardWeights | None
    validated: RewardWeights | None = None
    choice: ValidatedChoice | None = None


@dataclass(frozen=True)
class DrivingFit:
    """``fit_driving``'s result: the drivers (selection order) and the general weights."""

    variant: str
    config: ProtocolConfig
    drivers: tuple[DriverDriving, ...]
    general: RewardWeights | None


def fit_driving(sources: Sequence[tuple[TrackSet, Road]], config: ProtocolConfig,
                drivers: Sequence[int | str] | None = None, max_drivers: int | None = None,
                variant: str = EXTENDED_VARIANT, map_fn: Callable = map,
                cache_dir: str | Path | None = None,
                validation: ValidationConfig | None = None) -> DrivingFit:
    """Driving weights of the selected drivers (vehicle ids or '<location>:<id>'; None: every
    driver with enough scenes, at most ``max_drivers`` round-robin over the sources).
    ``config``: ``driving_config``'s (its cost bounds are what makes the weights driving ones);
    ``validation``: the validated model's (``personal_validation``; None: no validated model,
    its closed-loop folds cost about as much as the fit itself and it has not driven closer
    than general on the shared data, docs/closed_loop_diagnosis.md). DataError when no driver
    has enough scenes."""
    if drivers:
        chosen = P.resolve_drivers(sources, drivers)
    else:
        ev, _pool = P.eligible_drivers(sources, config)
        chosen = P.round_robin(ev, max_drivers) if max_drivers else ev
    if not chosen:
        raise DataError("no driver with enough scenes for a driving fit in the selected data")
    keys = [PC.driver_key(sources[si][0], vid) for si, vid in chosen]
    res = P.run_protocol(sources, config, keys, (variant,), map_fn=map_fn, cache_dir=cache_dir)
    out, jobs, job_sources = [], [], []
    general = res.general.get(variant)
    window = window_config(config)
    for (si, vid), key in zip(chosen, keys):
        if key not in res.personalized:
            continue                        # no train or no test scenes: not evaluated
        tracks, road = sources[si]
        _train, test = P.driver_split(tracks, road, vid, config)
        frame0 = int(test[0].frame0)
        own = personal_headway(tracks, road, vid, frame0)
        out.append(DriverDriving(key, si, int(vid), frame0, own,
                                 with_headway(res.personalized[key].get(variant), own),
                                 with_headway(res.shrunk.get(key, {}).get(variant), own)))
        if general is not None and validation is not None:
            jobs.append(ValidationJob(key, int(vid), res.buffers[key][variant]["train"],
                                      general, P.irl_for(config), own, frame0, window,
                                      validation))
            job_sources.append(sources[si])
    if jobs:
        done = dict(zip((j.key for j in jobs), validate_drivers(jobs, job_sources, map_fn)))
        out = [replace(r, validated=done[r.key][0], choice=done[r.key][1]) for r in out]
    return DrivingFit(variant, config, tuple(out), general)


def window_config(config: ProtocolConfig) -> ClosedLoopConfig:
    """The closed loop of ``closedloop``'s defaults over one scene's horizon (the
    validation windows of ``personal_validation``); the sources' 10 Hz grid."""
    base = PlannerSettings().closed_loop_config()
    return replace(base, max_duration_s=config.scene_steps * base.environment.dt_s)


def personal_headway(tracks: TrackSet, road: Road, ego_id: int, test_frame0: int) -> float:
    """The driver's preferred time headway [s] from its log before its first test scene (its
    training windows: clean mode splits in time), shrunk to the population
    (``core.traits``): a personal model's trait beside its weights."""
    world = PassWorld(tracks, road, ego_id)
    return run_traits(tracks, ego_id, test_frame0, math.nan, world.frame_rows).headway_s


def write_driving_weights(fit: DrivingFit, out_dir: str | Path, stems: dict[str, str],
                          run_summary: dict | None = None) -> list[Path]:
    """``<out_dir>/driving/<stem>.yaml`` (personalized), ``driving/general.yaml``,
    ``driving/shrunk/<stem>.yaml`` and ``driving/validated/<stem>.yaml``; each summary says
    what the weights were fitted for, the variant and (personal models) the preferred headway
    (validated: its chosen strength); the fit's own summary lists the bounded costs
    (``nonpositive``). ``stems``: driver key -> file stem (``training.file_stems``). Returns
    the paths written."""
    d = Path(out_dir) / DRIVING_SUBDIR
    extra = {FITTED_FOR_KEY: FITTED_FOR_DRIVING, "variant": fit.variant, "mode": "clean"}
    items = []
    for r in sorted(fit.drivers, key=lambda r: (r.key.rpartition(":")[0], r.ego_id)):
        for sub, w in (("", r.personalized), (SHRUNK_SUBDIR, r.shrunk),
                       (VALIDATED_SUBDIR, r.validated)):
            if w is not None:
                items.append((d / sub / f"{stems[r.key]}.yaml", w, {
                    "driver_key": r.key, "training_scenes": int(w.summary.get("scenes", 0)),
                    "test_frame0": r.test_frame0}))
    if fit.general is not None:
        items.append((d / "general.yaml", fit.general, {
            "training_scenes": int(fit.general.summary.get("scenes", 0)),
            "drivers_evaluated": len(fit.drivers)}))
    return [save_weights(replace(w, summary={**(w.summary or {}), **e, **(run_summary or {}),
                                             **extra}), p)
            for p, w, e in items]


@dataclass(frozen=True)
class DrivingDir:
    """The driving weights a ``train`` run wrote (``write_driving_weights``), read back:
    per personal model (``""`` plain, ``shrunk``, ``validated``) driver key -> weights, and the
    general weights (None: no ``driving/general.yaml``)."""

    path: Path
    personal: dict[str, dict[str, RewardWeights]]
    general: RewardWeights | None

    def test_frame0(self, key: str) -> int | None:
        """Where the driver's first test scene starts (the split its weights were fitted on)."""
        for sub in ("", SHRUNK_SUBDIR, VALIDATED_SUBDIR):
            w = self.personal.get(sub, {}).get(key)
            if w is not None and "test_frame0" in (w.summary or {}):
                return int(w.summary["test_frame0"])
        return None


def read_driving_weights(weights_dir: str | Path) -> DrivingDir:
    """``<weights_dir>/driving/``: every file by the driver key it names (``driver_id``), not
    by its file name (a run's stems depend on its set of drivers). ConfigError (naming the
    file and field) for a malformed file, or when there is no ``driving/``: paper weights are
    not fitted for driving (``drivirl.py train`` writes ``<out>/driving/``)."""
    d = Path(weights_dir) / DRIVING_SUBDIR
    if not d.is_dir():
        raise ConfigError(f"no {DRIVING_SUBDIR}/ here: closedloop drives with driving weights "
                          f"(`drivirl.py train` writes <out>/{DRIVING_SUBDIR}/)",
                          path=str(weights_dir))
    personal: dict[str, dict[str, RewardWeights]] = {}
    for sub in ("", SHRUNK_SUBDIR, VALIDATED_SUBDIR):
        files = sorted(p for p in (d / sub).glob("*.yaml") if sub or p.name != "general.yaml")
        by_key = personal.setdefault(sub, {})
        for p in files:
            w = load_weights(p)
            if w.driver_id in by_key:
                raise ConfigError(f"a second file for driver {w.driver_id!r}", path=str(p),
                                  field="driver_id")
            by_key[w.driver_id] = w
    g = d / "general.yaml"
    return DrivingDir(d, personal, load_weights(g) if g.is_file() else None)

