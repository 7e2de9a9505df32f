"""The feature registry: every trajectory feature of the reward under one name (the plug-in
point for features; docs/method.md §10).

A feature is a per-step value (M, S+1) summed over the executed steps 1..stop_step. Two kinds:

* the paper's eight are columns of the compiled rollout (``kernel_column``), computed while
  its state is at hand; their registration order is the weight layout and the kernel's column
  order, so it never changes;
* any other feature is a ``step_values`` function of the rollout's per-step columns
  (``StepColumns``) and the driver's parameters (``features.FeatureContext``), vectorised over
  (M, S+1) arrays (a compiled kernel can replace one without changing this module's interface);
  ``features`` zeroes it outside the executed steps and sums it.

Which protocol variants score a feature is part of its registration (``variants``): a variant's
feature set is every feature that names it, in registration order. Adding a feature is one
:func:`register_feature` call from any module. A leaf module (NumPy only), so the learning side
(``reward``: weights files name features) knows every name without the rollout side.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError
from .kernel_layout import N_FEATURES
from .traits import gap_limited_speed
from .types import Scene

COLLISION = "collision"
INTERACTION = "interaction"
EXTENDED_VARIANT = "extended"       # the driving set: the eight and the traffic-relative ones


@dataclass(frozen=True)
class StepColumns:
    """What a derived feature reads: the compiled rollout's per-step columns by feature name
    (``cols["speed"]``, (M, S+1)), the executed ego positions [m] (M, S+1), and the scene the
    candidates were rolled out in (its neighbours as observed or predicted; never a future the
    planner could not know, since the scene is what the rollout saw)."""

    values: np.ndarray            # (M, S+1, N_FEATURES): the kernel's per-step features
    x_m: np.ndarray
    y_m: np.ndarray
    dt_s: float
    scene: Scene
    stop_step: np.ndarray         # (M,) the last executed step

    def __getitem__(self, name: str) -> np.ndarray:
        f = feature(name)
        if not f.compiled:
            raise KeyError(f"feature {name!r} is not a column of the compiled rollout "
                           f"(columns: {[g.name for g in _FEATURES.values() if g.compiled]})")
        return self.values[:, :, f.kernel_column]


StepValues = Callable[[StepColumns, Any], np.ndarray]
"""(columns, context) -> (M, S+1) per-step values (any value outside the executed steps)."""


@dataclass(frozen=True, eq=False)      # a registration is itself: hashed by identity
class FeatureSpec:
    """One feature: its name (weights files, buffers, the planner), what it measures and the
    sign of its values, its SI units, where its values come from, and the variants scoring it
    (``variants`` None: every variant except ``excluded_from``). ``compiled_code``: a derived
    feature's code in the compiled pass ``feature_kernels.extended_features``, which computes
    the same per-step values as ``step_values`` (its reference) for a whole name tuple at once;
    ``features`` uses it when every derived feature asked for has one."""

    name: str
    description: str
    units: str
    kernel_column: int | None = None
    step_values: StepValues | None = None
    variants: frozenset[str] | None = None
    excluded_from: frozenset[str] = frozenset()
    compiled_code: int | None = None

    def __post_init__(self) -> None:
        if (self.kernel_column is None) == (self.step_values is None):
            raise ConfigError(f"feature {self.name!r}: give exactly one of kernel_column and "
                              "step_values", field="features")
        if self.compiled_code is not None and self.step_values is None:
            raise ConfigError(f"feature {self.name!r}: a compiled_code needs its step_values "
                              "(the reference it reproduces)", field="features")
        if self.variants is not None:
            object.__setattr__(self, "variants", frozenset(self.variants))
        object.__setattr__(self, "excluded_from", frozenset(self.excluded_from))

    @property
    def compiled(self) -> bool:
        """Computed inside the compiled rollout (the paper's eight)."""
        return self.kernel_column is not None

    def in_variant(self, variant: str) -> bool:
        every = self.variants is None
        return variant not in self.excluded_from and (every or variant in self.variants)


_FEATURES: dict[str, FeatureSpec] = {}


def register_feature(spec: FeatureSpec, *, replace: bool = False) -> FeatureSpec:
    """Add a feature (from any module); a second feature of the same name is a ConfigError
    unless ``replace``. Kernel columns belong to the compiled rollout's eight alone."""
    old = _FEATURES.get(spec.name)
    if old is not None and not replace:
        raise ConfigError(f"feature {spec.name!r} is registered already", field="features")
    if old is not None and old.compiled:
        raise ConfigError(f"feature {spec.name!r} is a column of the compiled rollout",
                          field="features")
    if spec.compiled:
        taken = {f.kernel_column for f in _FEATURES.values() if f.compiled}
        if not 0 <= spec.kernel_column < N_FEATURES or spec.kernel_column in taken:
            raise ConfigError(f"feature {spec.name!r}: kernel column {spec.kernel_column} is "
                              "not a free column of the compiled rollout", field="features")
    _FEATURES[spec.name] = spec
    kernel_columns.cache_clear()
    return spec


def unregister_feature(name: str) -> None:
    """Remove a derived feature (tests that register a toy feature clean up with it)."""
    if name in _FEATURES and _FEATURES[name].compiled:
        raise ConfigError(f"feature {name!r} is a column of the compiled rollout",
                          field="features")
    _FEATURES.pop(name, None)
    kernel_columns.cache_clear()


def feature(name: str) -> FeatureSpec:
    try:
        return _FEATURES[name]
    except KeyError:
        raise KeyError(f"unknown feature {name!r}; known: {list(_FEATURES)}") from None


def feature_specs() -> tuple[FeatureSpec, ...]:
    """Every registered feature, in registration order."""
    return tuple(_FEATURES.values())


def feature_names() -> tuple[str, ...]:
    """Every registered feature name (the names a weights file may use)."""
    return tuple(_FEATURES)


def variant_features(variant: str) -> tuple[str, ...]:
    """The features a protocol variant scores, in registration order."""
    return tuple(f.name for f in _FEATURES.values() if f.in_variant(variant))


def named_variants() -> tuple[str, ...]:
    """The variants that features name explicitly (beyond every variant), in order."""
    seen: dict[str, None] = {}
    for f in _FEATURES.values():
        for v in sorted(f.variants or ()):
            seen.setdefault(v, None)
    return tuple(seen)


@functools.lru_cache(maxsize=64)
def kernel_columns(names: tuple[str, ...]) -> np.ndarray:
    """The kernel column of each of ``names`` (-1: a derived feature), read-only; KeyError
    naming an unknown one. Cleared whenever the registry changes."""
    unknown = [n for n in names if n not in _FEATURES]
    if unknown:
        raise KeyError(f"unknown feature(s) {unknown}; known: {list(_FEATURES)}")
    idx = np.array([-1 if _FEATURES[n].kernel_column is None else _FEATURES[n].kernel_column
                    for n in names], dtype=np.intp)
    idx.flags.writeable = False
    return idx


def register_features(specs: Iterable[FeatureSpec]) -> None:
    for s in specs:
        register_feature(s)


# ---- the paper's eight: the compiled rollout's columns, in weight order ----------------------
register_features([
    FeatureSpec("speed", "ego longitudinal speed |dx/dt| (>= 0)", "m/s", 0),
    FeatureSpec("abs_ax", "|longitudinal acceleration|, 2nd difference of x (>= 0)", "m/s^2", 1),
    FeatureSpec("abs_ay", "|lateral acceleration|, 2nd difference of y (>= 0)", "m/s^2", 2),
    FeatureSpec("abs_jerk_x", "|longitudinal jerk|, 3rd difference of x (>= 0)", "m/s^3", 3),
    FeatureSpec("front_risk", "exp(-THW) to the nearest vehicle ahead in the ego's band "
                "(0..1)", "1", 4),
    FeatureSpec("rear_risk", "exp(-THW) of the nearest vehicle behind in the ego's band (0..1)",
                "1", 5),
    FeatureSpec(COLLISION, "1 if the ego collided or left the road (0/1)", "1", 6),
    FeatureSpec(INTERACTION, "decelerations of overridden neighbours (their IDM braking; a "
                "candidate stops at its first collision, so there is no crash braking, method "
                "§10.3) (>= 0)", "m/s^2", 7, excluded_from=frozenset({"no_interaction"})),
])
FEATURE_NAMES = feature_names()
assert len(FEATURE_NAMES) == N_FEATURES and FEATURE_NAMES[6] == COLLISION


# ---- the driving set's traffic-relative features (per-driver parameters: FeatureContext, from
# the driver's own past, core.traits); each has a compiled twin (compiled_code)
def speed_shortfall(cols: StepColumns, context: Any) -> np.ndarray:
    v_gap = gap_limited_speed(cols.x_m, cols.y_m, cols.scene, context.headway_s)
    return np.maximum(np.minimum(context.desired_speed_mps, v_gap) - cols["speed"], 0.0)


def speed_shortfall_end(cols: StepColumns, context: Any) -> np.ndarray:
    last = np.arange(cols.x_m.shape[1])[None, :] == cols.stop_step[:, None]
    return np.where(last, speed_shortfall(cols, context), 0.0)


def flow_speed_deviation(cols: StepColumns, context: Any) -> np.ndarray:
    speed = cols["speed"]
    if not math.isfinite(context.flow_speed_mps):
        return np.zeros_like(speed)
    return np.abs(speed - context.flow_speed_mps)


def headway_shortfall(cols: StepColumns, context: Any) -> np.ndarray:
    front = cols["front_risk"]          # exp(-THW): THW back from it, inf where none ahead
    with np.errstate(divide="ignore"):
        thw = np.where(front > 0.0, -np.log(np.where(front > 0.0, front, 1.0)), np.inf)
    return np.maximum(context.headway_s - thw, 0.0)


_EXTENDED = frozenset({EXTENDED_VARIANT})
# compiled_code: feature_kernels.SHORTFALL, SHORTFALL_END, FLOW_SPEED, HEADWAY (checked there)
register_features([
    FeatureSpec("speed_shortfall", "max(min(the driver's desired speed, the speed its preferred "
                "headway allows behind the vehicle ahead in its lane) - speed, 0) (>= 0; "
                "one-sided, so in congestion (gap-limited) its sign stays identifiable)", "m/s",
                step_values=speed_shortfall, variants=_EXTENDED, compiled_code=0),
    FeatureSpec("speed_shortfall_end", "speed_shortfall at the last executed step only (>= 0): "
                "where the candidate leaves the driver, a stand-in for the value beyond the "
                "horizon (from standstill, 5 s of shortfall alone do not pay for accelerating)",
                "m/s", step_values=speed_shortfall_end, variants=_EXTENDED, compiled_code=1),
    FeatureSpec("flow_speed_deviation", "|speed - the flow speed of the ego's lane| (>= 0; 0 "
                "where no vehicle is observed ahead in the lane)", "m/s",
                step_values=flow_speed_deviation, variants=_EXTENDED, compiled_code=2),
    FeatureSpec("headway_shortfall", "max(preferred time headway - THW, 0) to the vehicle ahead "
                "in the ego's band (THW centre to centre, as front_risk)", "s",
                step_values=headway_shortfall, variants=_EXTENDED, compiled_code=3),
])
EXTENDED_FEATURE_NAMES = tuple(n for n in feature_names() if n not in FEATURE_NAMES)
DRIVING_FEATURE_NAMES = variant_features(EXTENDED_VARIANT)     # the built-in driving set
