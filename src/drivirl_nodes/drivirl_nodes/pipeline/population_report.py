"""The population models' section of a protocol run (``protocol --types | --online``): demos
kept per source, driver types and the low-rank personal part against general per source, the
learning-curve fit, and the online curves; the population files the trainer's online mode
reads."""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from drivirl_nodes.core.low_rank import low_rank_prior, spread
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_buffers as PB
from drivirl_nodes.pipeline import protocol_config as PC
from drivirl_nodes.pipeline.learning_curve import fit_gap, format_gap, learning_curve
from drivirl_nodes.pipeline.low_rank_eval import format_choice, personalize_low_rank
from drivirl_nodes.pipeline.online_adapt import save_population
from drivirl_nodes.pipeline.personalization import driver_groups
from drivirl_nodes.pipeline.population_eval import (
    OnlineDriver,
    Personalized,
    Population,
    compare_by_source,
    format_comparison,
    format_online,
    online_driver,
    online_points,
    personalize,
    population_of,
    source_of,
    types_note,
)


# ---- on a protocol result ---------------------------------------------------------------------
def demos_kept(rows, kind: str = "proposed") -> dict[str, tuple[int, int]]:
    """source -> (kept, total) training demonstrations of the evaluated drivers (rollout
    ``kind``)."""
    out: dict[str, tuple[int, int]] = {}
    if not len(rows) or f"n_train_{kind}" not in rows:
        return out
    for src in sorted({source_of(k) for k in rows["driver"]}):
        r = rows[[source_of(k) == src for k in rows["driver"]]]
        kept = int(r[f"n_train_{kind}"].sum())
        out[src] = (kept, kept + int(r[f"n_dropped_{kind}"].sum()))
    return out


POPULATION_VARIANTS = ("proposed", "extended")     # the feature sets the model is run on


def population_report(result, sources, online: bool = False, cache_dir=None,
                      log: Callable[[str], None] = print, out_dir=None) -> str:
    """The driver-types sections of a protocol run, one per feature set it fitted (the paper's
    eight, and the extended set where the run has it), with the online curve (``online``);
    with ``out_dir`` each population is written to ``population_<variant>.yaml`` there (the
    trainer's online mode reads it)."""
    return "\n".join(variant_report(result, sources, v, online, cache_dir, log, out_dir)
                     for v in POPULATION_VARIANTS if v in result.general)


def variant_report(result, sources, variant: str, online: bool = False, cache_dir=None,
                   log: Callable[[str], None] = print, out_dir=None) -> str:
    """The driver-types section of one variant (feature set) of a protocol run."""
    cfg = result.config
    irl = P.irl_for(cfg)
    general = result.general[variant]
    pop = population_of(general, irl.fixed_weights, irl.l2, irl.seed)
    train = {k: b[variant]["train"] for k, b in result.buffers.items()}
    test = {k: b[variant]["test"] for k, b in result.buffers.items()}
    pool = {k: b[variant] for k, b in result.pool_train.items() if variant in b}
    per = personalize(train, test, pop, pool, log=log)
    if out_dir is not None:
        save_population(per.model, per.forgetting.value,
                        Path(out_dir) / f"population_{variant}.yaml",
                        {"n_types": per.n_types.value, "mode": str(cfg.mode),
                         "drivers": len(train) + len(pool)})
    hl = {}
    for k in sorted(train):
        row = result.rows[result.rows["driver"] == k].iloc[0]
        hl[k] = {"types": P.evaluate(per.weights[k], test[k], cfg.hl_k)["hl_mean"],
                 "general": row[f"general_{variant}_hl_test"],
                 "plain": row[f"personalized_{variant}_hl_test"],
                 "shrunk": row[f"shrunk_{variant}_hl_test"]}
    kept = demos_kept(result.rows, PC.ROLLOUT_KIND.get(variant, variant))
    text = [f"# Population model, variant `{variant}` (features: "
            f"{', '.join(general.feature_names)})", "",
            "## Demonstrations kept by the validity filter (evaluated drivers' training windows)",
            ""] + [f"- {s}: {k} of {n} ({k / max(n, 1):.1%})" for s, (k, n) in kept.items()] + [""]
    text.append(format_comparison(compare_by_source(hl), "Driver types (population model)",
                                  types_note(per)))
    low = personalize_low_rank(train, test, pop, pool, log=log)
    hl_low = {k: {**v, "types": P.evaluate(low.weights[k], test[k], cfg.hl_k)["hl_mean"]}
              for k, v in hl.items()}
    text.append(format_comparison(compare_by_source(hl_low), "Low-rank personal part",
                                  format_choice(low.choice, low.spread)))
    text.append(format_gap(fit_gap(learning_curve(result, variant)), f"{cfg.mode} mode"))
    if online:
        window_s = (cfg.scene_steps + 1) * float(sources[0][0].dt_s)
        for name, traces in (("driver types", online_traces(result, sources, per, pop,
                                                             cache_dir, variant)),
                             ("low rank", online_traces(result, sources, low, pop, cache_dir,
                                                        variant))):
            for src in [*sorted({source_of(t.key) for t in traces}), "all"]:
                pts = online_points([t for t in traces
                                     if src == "all" or source_of(t.key) == src], window_s)
                text.append(format_online(pts, f"{name}, {src}"))
    return "\n".join(text)


def online_traces(result, sources, per, pop: Population, cache_dir=None,
                  variant: str = "proposed") -> list[OnlineDriver]:
    """Every evaluated driver's online trace with ``per``'s model (driver types or low rank)
    and the general model, both fitted without the driver's group (the pool-only drivers'
    windows always in)."""
    cfg = result.config
    train = {k: b[variant]["train"] for k, b in result.buffers.items()}
    pool = [b[variant] for b in result.pool_train.values() if variant in b]
    keys = sorted(train)
    by_key = {PC.driver_key(t, int(v)): (t, r, int(v)) for t, r in sources
              for v in t.vehicle_ids().tolist()}
    out = []
    for group in driver_groups(keys, 5):
        rest = [train[k] for k in keys if k not in group] + pool
        general = pop.fit(rest, 1)
        if isinstance(per, Personalized):
            model, lam = pop.fit(rest, int(per.n_types.value)), per.forgetting.value
        else:
            ch = per.choice
            # around the general model of the same windows (never this driver's own)
            model = low_rank_prior(spread([pop.windows(b) for b in rest if b.n_scenes],
                                          general.theta[0], pop.free, pop.l2),
                                   max(ch.rank, 1), ch.scale, pop.free,
                                   pop.general.feature_names, pop.general.feature_scales)
            lam = ch.forgetting
        for k in group:
            tracks, road, vid = by_key[k]
            scenes = P.driver_scenes(tracks, road, vid, cfg)
            full = PB.build_buffer(scenes, road, cfg, variant, cache_dir=cache_dir)
            valid = PB.valid_demos(full, cfg)
            out.append(online_driver(k, full, valid, model, general, pop, lam, cfg.hl_k,
                                     P.evaluate))
    return out
