"""Driver types on the protocol's split: the choices on training windows, each driver's
posterior weights, the test comparison with general, and the online evaluation.

Offline (``personalize``): the number of types is chosen by held-out likelihood over the
evaluated drivers' (validity-filtered) training windows, the forgetting factor by the
prequential likelihood of those windows in time order, each driver predicted with types fitted
without its group of drivers; the final types are fitted on every training window, and a
driver's weights are its posterior given its own training windows, a window weighted by
lambda^(its rank in distance to the driver's test block). No test window enters any choice.

Online (``online_curve``): every driver's windows in time order; the HL of window k+1 with the
weights from windows 1..k (the valid demonstrations among them, forgetting by age), against the
general model, both fitted without the driver's group (general = one type on the same
windows). k = 0 is the population's prior.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from drivirl_nodes.core.irl import FeatureBuffer
from drivirl_nodes.core.metrics import paired_t_test
from drivirl_nodes.core.population import (
    Choice,
    DriverTypes,
    choose_forgetting,
    choose_n_types,
    fit_types,
    windows_of,
)
from drivirl_nodes.core.reward import RewardWeights
from drivirl_nodes.pipeline.personalization import driver_groups
from drivirl_nodes.pipeline.report import md_table
from drivirl_nodes.pipeline.sources import source_group

SOURCE_NAMES = ("i-80", "commonroad")


def source_of(key: str) -> str:
    """The source group of a driver key ('<location>:<id>'): 'i-80', 'commonroad', ...
    (``pipeline.sources.source_group``)."""
    return source_group(key.rpartition(":")[0])


def _frame0(scene_id: str) -> int:
    return int(str(scene_id).rsplit(":", 1)[1])


def _free(general: RewardWeights, fixed: Mapping[str, float]) -> np.ndarray:
    return np.array([n not in fixed for n in general.feature_names], bool)


@dataclass(frozen=True)
class Population:
    """The space the types live in: the general model's names, scales and fixed weights."""

    general: RewardWeights
    free: np.ndarray
    l2: float
    seed: int = 0

    def windows(self, buf: FeatureBuffer):
        return windows_of(buf, self.general.feature_names, self.general.feature_scales)

    def fit(self, bufs: Sequence[FeatureBuffer], n_types: int) -> DriverTypes:
        return fit_types([self.windows(b) for b in bufs if b.n_scenes], int(n_types),
                         np.asarray(self.general.weights, float), self.free,
                         self.general.feature_names, self.general.feature_scales, self.l2,
                         seed=self.seed)


def population_of(general: RewardWeights, fixed: Mapping[str, float], l2: float,
                  seed: int = 0) -> Population:
    return Population(general, _free(general, fixed), float(l2), seed)


def recency_to(train: FeatureBuffer, test: FeatureBuffer) -> np.ndarray:
    """(S_train,) age of each training window: its rank by frame distance to the nearest test
    window (0 = the nearest)."""
    tr = np.array([_frame0(s) for s in train.scene_ids], float)
    te = np.array([_frame0(s) for s in test.scene_ids], float)
    if tr.size == 0 or te.size == 0:
        return np.zeros(tr.size)
    d = np.min(np.abs(tr[:, None] - te[None, :]), axis=1)
    return np.argsort(np.argsort(d, kind="stable"), kind="stable").astype(float)


@dataclass
class Personalized:
    """The choices and every driver's posterior weights."""

    n_types: Choice
    forgetting: Choice
    model: DriverTypes
    weights: dict[str, RewardWeights]
    responsibilities: dict[str, np.ndarray]


def choose_types(every: Mapping[str, FeatureBuffer], pop: Population, n_groups: int = 5,
                 type_grid: Sequence[int] = (1, 2, 3, 4),
                 log: Callable[[str], None] = lambda _m: None) -> tuple[Choice, Choice]:
    """(number of types, forgetting factor) chosen on the windows ``every`` only (see module
    doc): the online curve calls it without the scored driver's group, so no window it scores
    enters a choice for that driver."""
    keys = sorted(k for k in every if every[k].n_scenes)
    wins = {k: pop.windows(every[k]) for k in keys}
    nt = choose_n_types([wins[k] for k in keys], np.asarray(pop.general.weights, float),
                        pop.free, pop.general.feature_names, pop.general.feature_scales,
                        pop.l2, grid=type_grid, seed=pop.seed)
    log(f"types: held-out log P(human) per window {dict(zip(nt.grid, nt.score))} -> "
        f"{int(nt.value)}")
    models, drivers = [], []
    for group in driver_groups(keys, n_groups):
        m = pop.fit([every[k] for k in keys if k not in group], int(nt.value))
        for k in group:
            if wins[k].n >= 2:
                models.append(m)
                drivers.append(wins[k])
    lam = choose_forgetting(models, drivers)
    log(f"forgetting: prequential log P(human) per window {dict(zip(lam.grid, lam.score))} -> "
        f"{lam.value}")
    return nt, lam


def types_model(every: Mapping[str, FeatureBuffer], pop: Population,
                log: Callable[[str], None] = lambda _m: None) -> tuple[DriverTypes, float]:
    """The online model of drivers outside ``every``: types and forgetting chosen and fitted
    on ``every``'s windows alone."""
    nt, lam = choose_types(every, pop, log=log)
    return pop.fit([b for b in every.values() if b.n_scenes], int(nt.value)), lam.value


def personalize(train: Mapping[str, FeatureBuffer], test: Mapping[str, FeatureBuffer],
                pop: Population, pool: Mapping[str, FeatureBuffer] | None = None,
                n_groups: int = 5, type_grid: Sequence[int] = (1, 2, 3, 4),
                log: Callable[[str], None] = lambda _m: None) -> Personalized:
    """The types model and each evaluated driver's posterior (see module doc). ``pool``: the
    pool-only drivers' training windows, part of every population fit and choice (as of the
    general model's)."""
    every = {**dict(pool or {}), **dict(train)}
    keys = sorted(k for k in every if every[k].n_scenes)
    wins = {k: pop.windows(every[k]) for k in keys}
    nt, lam = choose_types(every, pop, n_groups, type_grid, log)
    model = pop.fit([every[k] for k in keys], int(nt.value))
    weights, resp = {}, {}
    for k in train:
        w = wins.get(k)
        age = recency_to(train[k], test[k]) if k in test else np.zeros(train[k].n_scenes)
        if w is None or w.n == 0:
            r = np.exp(model.log_pi)
        else:
            r = model.responsibilities(w, lam.value ** age)
        resp[k] = r
        weights[k] = model.reward(k, r @ model.theta, {
            "n_types": model.n_types, "forgetting": lam.value, "windows": int(train[k].n_scenes),
            "responsibilities": [float(x) for x in r]})
    return Personalized(nt, lam, model, weights, resp)


# ---- comparisons --------------------------------------------------------------------------------
@dataclass(frozen=True)
class VsGeneral:
    """One new model's test HL [m] (mean over the source's drivers) against general: the
    paired difference and the paired t-test over drivers."""

    model: str
    hl_m: float
    diff_m: float
    t: float
    p: float


@dataclass(frozen=True)
class SourceComparison:
    """Test HL [m] (per-driver means, then the mean over drivers) on one source: the
    protocol's plain, shrunk and general rows and every new model against general."""

    source: str
    n_drivers: int
    hl_general_m: float
    hl_plain_m: float
    hl_shrunk_m: float
    models: tuple[VsGeneral, ...]


BASE_ROWS = ("general", "plain", "shrunk")


def compare_by_source(hl: Mapping[str, Mapping[str, float]], models: Sequence[str]
                      ) -> list[SourceComparison]:
    """hl: driver -> {'general', 'plain', 'shrunk', *models} test HL; one row per source and
    one over all (drivers with a finite HL for general and every model)."""
    out = []
    for src in [*sorted({source_of(k) for k in hl}), "all"]:
        ks = [k for k in sorted(hl) if (src == "all" or source_of(k) == src)
              and all(np.isfinite(hl[k].get(m, np.nan)) for m in ("general", *models))]
        if not ks:
            continue
        b = np.array([hl[k]["general"] for k in ks])
        vs = []
        for m in models:
            a = np.array([hl[k][m] for k in ks])
            tt = paired_t_test(a, b) if len(ks) > 1 and not np.allclose(a, b) else \
                {"t": float("nan"), "p": float("nan"), "mean_diff": float(np.mean(a - b))}
            vs.append(VsGeneral(m, float(a.mean()), float(tt["mean_diff"]), float(tt["t"]),
                                float(tt["p"])))
        mean = {m: float(np.nanmean([hl[k].get(m, np.nan) for k in ks])) for m in BASE_ROWS}
        out.append(SourceComparison(src, len(ks), mean["general"], mean["plain"],
                                    mean["shrunk"], tuple(vs)))
    return out


def types_note(per: Personalized) -> str:
    """How the types and the forgetting factor were chosen (one paragraph)."""
    return (f"Types chosen by held-out likelihood on training windows: {int(per.n_types.value)} "
            f"(grid {[int(g) for g in per.n_types.grid]}, held-out log P per window "
            f"{', '.join(f'{s:.4f}' for s in per.n_types.score)}); forgetting factor by "
            f"prequential likelihood: {per.forgetting.value} (grid {list(per.forgetting.grid)},"
            f" {', '.join(f'{s:.4f}' for s in per.forgetting.score)}). Type shares "
            f"{', '.join(f'{np.exp(v):.2f}' for v in per.model.log_pi)}.")


def _vs_general(v: VsGeneral, n_drivers: int) -> str:
    """One cell: HL (difference, p); where no test is possible it says why, not ``p nan``."""
    if np.isfinite(v.p):
        return f"{v.hl_m:.3f} ({v.diff_m:+.3f}, p {v.p:.3g})"
    why = "one driver, no test" if n_drivers < 2 else "equal to general on every driver"
    return f"{v.hl_m:.3f} ({v.diff_m:+.3f}, {why})"


def format_comparison(rows: Sequence[SourceComparison], title: str, notes: Sequence[str]
                      ) -> str:
    """The per-source table: plain, shrunk, general and each new model (HL, difference to
    general, p of the paired t-test)."""
    models = [v.model for v in rows[0].models] if rows else []
    table = md_table(
        ["source", "drivers", "plain", "shrunk", "general",
         *[f"{m} (new - general, p)" for m in models]],
        [[r.source, str(r.n_drivers), f"{r.hl_plain_m:.3f}", f"{r.hl_shrunk_m:.3f}",
          f"{r.hl_general_m:.3f}",
          *[_vs_general(v, r.n_drivers) for v in r.models]] for r in rows])
    return f"## {title}: test human likeness [m]\n\n" + "\n\n".join(notes) + f"\n\n{table}\n"


# ---- online evaluation ----------------------------------------------------------------------
@dataclass(frozen=True)
class OnlinePoint:
    """HL of window k+1 [m] after k windows seen (k * window_s seconds), over the drivers that
    have a window k+1: types posterior vs general, the paired difference and its 95 % CI."""

    k: int
    seconds: float
    n_drivers: int
    hl_online_m: float
    hl_general_m: float
    diff_m: float
    ci_low_m: float
    ci_high_m: float


@dataclass
class OnlineDriver:
    """One driver's online trace: per window k (0-based) the HL of window k with weights from
    windows < k, and the weights used (one version per window)."""

    key: str
    hl_online: np.ndarray
    hl_general: np.ndarray
    valid: np.ndarray
    weights: list[np.ndarray]


def online_driver(key: str, full: FeatureBuffer, valid: np.ndarray, model,
                  general: DriverTypes, pop: Population, lam: float, hl_k: int,
                  evaluate: Callable) -> OnlineDriver:
    """The online trace of one driver (``full``: every window in time order, human included;
    ``valid``: the validity filter of each window's demonstration); ``model``: driver types or
    a low-rank prior (``posterior_weights`` of the windows seen, forgetting weights)."""
    win = pop.windows(full)
    g = general.reward("general", general.theta[0])
    hl_o, hl_g, ws = [], [], []
    for k in range(full.n_scenes):
        seen = [i for i in range(k) if valid[i]]
        age = np.array([k - 1 - i for i in seen], float)
        theta = model.posterior_weights(win.take(seen), lam ** age)
        ws.append(theta)
        w = model.reward(key, theta)
        one = full.select([k])
        hl_o.append(float(evaluate(w, one, hl_k)["hl_mean"]))
        hl_g.append(float(evaluate(g, one, hl_k)["hl_mean"]))
    return OnlineDriver(key, np.array(hl_o), np.array(hl_g), np.asarray(valid, bool), ws)


def online_points(traces: Sequence[OnlineDriver], window_s: float, min_drivers: int = 3
                  ) -> list[OnlinePoint]:
    """The curve: per k, the mean over drivers with a window k+1 (k >= 0)."""
    out = []
    kmax = max((t.hl_online.size for t in traces), default=0)
    for k in range(kmax):
        a = np.array([t.hl_online[k] for t in traces if t.hl_online.size > k])
        b = np.array([t.hl_general[k] for t in traces if t.hl_general.size > k])
        if a.size < min_drivers:
            break
        d = a - b
        se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
        out.append(OnlinePoint(k, k * window_s, int(a.size), float(a.mean()), float(b.mean()),
                               float(d.mean()), float(d.mean() - 1.96 * se),
                               float(d.mean() + 1.96 * se)))
    return out


def format_online(points: Sequence[OnlinePoint], title: str) -> str:
    table = md_table(
        ["windows seen", "seconds observed", "drivers", "online personalized", "general",
         "diff", "95 % CI"],
        [[str(p.k), f"{p.seconds:.1f}", str(p.n_drivers), f"{p.hl_online_m:.3f}",
          f"{p.hl_general_m:.3f}", f"{p.diff_m:+.3f}", f"[{p.ci_low_m:+.3f}, {p.ci_high_m:+.3f}]"]
         for p in points])
    return f"## Online: HL of the next window vs windows seen ({title})\n\n{table}\n"
