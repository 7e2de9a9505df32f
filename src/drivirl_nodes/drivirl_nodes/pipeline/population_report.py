"""The population models' section of a protocol run (``protocol --types | --online``): demos
kept per source, driver types and the low-rank personal part against general per source, the
learning-curve fit, and the online curves; the population files the trainer's online mode
reads.

The online curves choose every hyper-parameter again without the scored driver's group
(``online_traces``), so the windows a curve scores never entered a choice for that driver."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_buffers as PB
from drivirl_nodes.pipeline import protocol_config as PC
from drivirl_nodes.pipeline.learning_curve import fit_gap, format_gap, learning_curve
from drivirl_nodes.pipeline.low_rank_eval import (
    axis_model,
    format_axis_choice,
    format_choice,
    has_axes,
    low_rank_model,
    personalize_axis,
    personalize_low_rank,
)
from drivirl_nodes.pipeline.online_adapt import save_population
from drivirl_nodes.pipeline.personalization import driver_groups
from drivirl_nodes.pipeline.population_eval import (
    OnlineDriver,
    Population,
    compare_by_source,
    format_comparison,
    format_online,
    online_driver,
    online_points,
    personalize,
    population_of,
    source_of,
    types_model,
    types_note,
)
from drivirl_nodes.pipeline.results import DriverRow


# ---- on a protocol result ---------------------------------------------------------------------
def demos_kept(rows: Sequence[DriverRow], kind: str = "proposed") -> dict[str, tuple[int, int]]:
    """source -> (kept, total) training demonstrations of the evaluated drivers (rollout
    ``kind``)."""
    counted = [r for r in rows if kind in r.demos]
    out: dict[str, tuple[int, int]] = {}
    for src in sorted({source_of(r.driver) for r in counted}):
        d = [r.demos[kind] for r in counted if source_of(r.driver) == src]
        kept = sum(c.kept for c in d)
        out[src] = (kept, kept + sum(c.dropped for c in d))
    return out


def population_variants() -> tuple[str, ...]:
    """The feature sets the population models are run on: the paper's eight ('proposed'),
    then every feature set the feature registry names (the extended set, any registered)."""
    return ("proposed", *(v for v in PC.all_variants() if v not in PC.VARIANTS))


def population_report(result, sources, online: bool = False, cache_dir=None,
                      log: Callable[[str], None] = print, out_dir=None) -> str:
    """The driver-types sections of a protocol run, one per feature set it fitted (the paper's
    eight, and the extended set where the run has it), with the online curve (``online``);
    with ``out_dir`` each population is written to ``population_<variant>.yaml`` there (the
    trainer's online mode reads it)."""
    return "\n".join(variant_report(result, sources, v, online, cache_dir, log, out_dir)
                     for v in population_variants() if v in result.general)


def variant_report(result, sources, variant: str, online: bool = False, cache_dir=None,
                   log: Callable[[str], None] = print, out_dir=None) -> str:
    """The population models' section of one variant (feature set) of a protocol run: driver
    types, the low-rank part and (features with a headway axis) the headway part against the
    protocol's plain, shrunk and general rows, per source; the online curves with ``online``."""
    cfg = result.config
    irl = P.irl_for(cfg)
    general = result.general[variant]
    pop = population_of(general, irl.fixed_weights, irl.l2, irl.seed)
    train = {k: b[variant]["train"] for k, b in result.buffers.items()}
    test = {k: b[variant]["test"] for k, b in result.buffers.items()}
    pool = {k: b[variant] for k, b in result.pool_train.items() if variant in b}
    per = personalize(train, test, pop, pool, log=log)
    if out_dir is not None:
        every = [b for b in [*train.values(), *pool.values()] if b.n_scenes]
        save_population(per.model, per.forgetting.value,
                        Path(out_dir) / f"population_{variant}.yaml",
                        {"n_types": per.n_types.value, "mode": str(cfg.mode),
                         "drivers": len(train) + len(pool)}, pop.fit(every, 1).theta[0])
    low = personalize_low_rank(train, test, pop, pool, log=log)
    fitted = {"types": per.weights, "low rank": low.weights}
    notes = [types_note(per), format_choice(low.choice, low.spread)]
    if has_axes(pop):
        head = personalize_axis(train, test, pop, pool, log=log)
        fitted["headway"] = head.weights
        notes.append(format_axis_choice(head.choice))
    rows = {r.driver: r for r in result.drivers}
    hl = {}
    for k in sorted(train):
        hl[k] = {"general": rows[k].scores("general", variant).hl_test_m,
                 "plain": rows[k].scores("personalized", variant).hl_test_m,
                 "shrunk": rows[k].scores("shrunk", variant).hl_test_m,
                 **{m: P.evaluate(w[k], test[k], cfg.hl_k)["hl_mean"]
                    for m, w in fitted.items()}}
    kept = demos_kept(result.drivers, PC.rollout_kind(variant))
    text = [f"# Population models, variant `{variant}` (features: "
            f"{', '.join(general.feature_names)})", "",
            "## Demonstrations kept by the validity filter (evaluated drivers' training windows)",
            ""] + [f"- {s}: {k} of {n} ({k / max(n, 1):.1%})" for s, (k, n) in kept.items()] + [""]
    text.append(format_comparison(compare_by_source(hl, list(fitted)),
                                  "Population models vs general", notes))
    text.append(format_gap(fit_gap(learning_curve(result, variant)), f"{cfg.mode} mode"))
    if online:
        window_s = (cfg.scene_steps + 1) * float(sources[0][0].dt_s)
        makers = {"driver types": types_model, "low rank": low_rank_model}
        if has_axes(pop):
            makers["headway"] = axis_model
        for name, make in makers.items():
            traces = online_traces(result, sources, make, pop, cache_dir, variant, log)
            for src in [*sorted({source_of(t.key) for t in traces}), "all"]:
                pts = online_points([t for t in traces
                                     if src == "all" or source_of(t.key) == src], window_s)
                text.append(format_online(pts, f"{name}, {src}"))
        text.append(ONLINE_NOTE)
    return "\n".join(text)


ONLINE_NOTE = ("Online curves: a driver's windows are scored with a model whose "
               "hyper-parameters (types and forgetting; rank, scale and forgetting; headway "
               "axes, sd and forgetting) were chosen, and whose population and general model "
               "were fitted, on the other groups' drivers only (nested: the choice runs again "
               "for each of the 5 driver groups), so no window the curve scores entered a "
               "choice for its driver.\n")


def online_traces(result, sources, make: Callable, pop: Population, cache_dir=None,
                  variant: str = "proposed", log: Callable[[str], None] = lambda _m: None
                  ) -> list[OnlineDriver]:
    """Every evaluated driver's online trace with the model ``make(windows, pop) -> (model,
    forgetting)`` and the general model, both chosen and fitted without the driver's group of
    drivers (the pool-only drivers' windows always in)."""
    cfg = result.config
    train = {k: b[variant]["train"] for k, b in result.buffers.items()}
    pool = {k: b[variant] for k, b in result.pool_train.items() if variant in b}
    keys = sorted(train)
    by_key = {PC.driver_key(t, int(v)): (t, r, int(v)) for t, r in sources
              for v in t.vehicle_ids().tolist()}
    out = []
    for group in driver_groups(keys, 5):
        rest = {**pool, **{k: train[k] for k in keys if k not in group}}
        general = pop.fit([b for b in rest.values() if b.n_scenes], 1)
        model, lam = make(rest, pop, log=log)
        for k in group:
            tracks, road, vid = by_key[k]
            scenes = P.driver_scenes(tracks, road, vid, cfg)
            full = PB.build_buffer(scenes, road, cfg, variant, cache_dir=cache_dir)
            valid = PB.valid_demos(full, cfg)
            out.append(online_driver(k, full, valid, model, general, pop, lam, cfg.hl_k,
                                     P.evaluate))
    return out
