"""Linear reward on normalized trajectory features, its Boltzmann policy, and the weights files.

r_j = sum_k theta_k * f_jk / scale_k. Scales are the per-feature maxima over all training entries
(candidates and human), guarded by eps, with the collision scale forced to 1 so that the fixed
collision weight (-10) applies to the raw 0/1 flag (docs/method.md §11.1, §11.3).
Probabilities are a log-sum-exp softmax. Weights files (``config/weights/<driver>.yaml``)::

    driver_id: general            # or a vehicle id
    feature_names: [speed, abs_ax, ...]
    weights: [...]                # same length and order
    feature_scales: [...]         # > 0
    summary: {scenes: 27, log_likelihood: -2.1, ...}
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, fields, is_dataclass
from enum import Enum
from pathlib import Path

import numpy as np
import yaml
from scipy.special import logsumexp

from .errors import ConfigError
from .feature_registry import COLLISION as COLLISION_NAME
from .feature_registry import FEATURE_NAMES as DEFAULT_FEATURE_NAMES  # noqa: F401 - irl
from .feature_registry import feature_names

# Usable ranges (the learned ones are far inside): |weight| <= MAX_ABS_WEIGHT and scales in
# [MIN_SCALE, MAX_SCALE], so weight / scale * feature stays finite and the softmax stable.
MAX_ABS_WEIGHT = 1e6
MIN_SCALE, MAX_SCALE = 1e-9, 1e9


def known_feature_names() -> tuple[str, ...]:
    """Every feature of the registry (``core.feature_registry``): the paper's eight, the
    driving set's extended ones, then any registered later."""
    return feature_names()


@dataclass
class RewardWeights:
    """Learned linear reward: weights apply to features divided by feature_scales."""

    driver_id: str
    feature_names: tuple[str, ...]
    weights: np.ndarray           # (K,)
    feature_scales: np.ndarray    # (K,) > 0
    summary: dict = field(default_factory=dict)

    def index(self, name: str) -> int:
        return self.feature_names.index(name)


def feature_scales_from(features: np.ndarray | Iterable[np.ndarray], eps: float = 1e-6,
                        feature_names: tuple[str, ...] | None = None) -> np.ndarray:
    """(K,) per-feature max |f| over all entries of all scenes, at least eps; collision = 1.

    features: an array (..., K) or a list of (M_s, K) arrays (one per scene, human included).
    """
    if isinstance(features, np.ndarray):
        flat = features.reshape(-1, features.shape[-1])
    else:
        flat = np.concatenate([np.asarray(f, float).reshape(-1, np.shape(f)[-1]) for f in features])
    flat = np.asarray(flat, float)
    scales = np.max(np.abs(np.nan_to_num(flat, nan=0.0)), axis=0) if flat.size else \
        np.zeros(flat.shape[-1])
    scales = np.maximum(scales, eps)
    names = known_feature_names()[:scales.shape[0]] if feature_names is None else \
        tuple(feature_names)
    if len(names) == scales.shape[0] and COLLISION_NAME in names:
        scales[names.index(COLLISION_NAME)] = 1.0
    return scales


def normalize(features: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """Features divided by their scales (broadcast over the last axis)."""
    return np.asarray(features, float) / np.asarray(scales, float)


def rewards(features: np.ndarray, weights: RewardWeights | np.ndarray) -> np.ndarray:
    """(..., M) rewards. With RewardWeights the raw features are normalized by its scales;
    with a plain (K,) array the features are taken as already normalized."""
    if isinstance(weights, RewardWeights):
        return normalize(features, weights.feature_scales) @ weights.weights
    return np.asarray(features, float) @ np.asarray(weights, float)


def probabilities(r: np.ndarray, temperature: float = 1.0, mask: np.ndarray | None = None,
                  axis: int = -1) -> np.ndarray:
    """Boltzmann probabilities exp(r/T) / sum exp(r/T) via log-sum-exp; masked-out entries get 0."""
    z = np.asarray(r, float) / float(temperature)
    if mask is not None:
        z = np.where(mask, z, -np.inf)
    return np.exp(z - logsumexp(z, axis=axis, keepdims=True))


# ---- YAML I/O ------------------------------------------------------------------------------
def plain_data(obj):
    """YAML/JSON-safe copy of summaries and configs: dataclasses, numpy arrays and scalars
    become plain Python (the one helper for this; weights files, messages and config hashes)."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain_data(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, Enum):
        return plain_data(obj.value)
    if isinstance(obj, dict):
        return {str(k): plain_data(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain_data(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain_data(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def save_weights(w: RewardWeights, path: str | Path) -> Path:
    """Write a weights file (creates the directory); returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {"driver_id": str(w.driver_id), "feature_names": list(w.feature_names),
           "weights": [float(v) for v in np.asarray(w.weights, float)],
           "feature_scales": [float(v) for v in np.asarray(w.feature_scales, float)],
           "summary": plain_data(w.summary or {})}
    with open(p, "w") as fh:
        yaml.safe_dump(doc, fh, sort_keys=False)
    return p


def _float_list(doc: dict, key: str, path: str) -> np.ndarray:
    val = doc[key]
    if not isinstance(val, (list, tuple)):
        raise ConfigError(f"{key} must be a list of numbers", path=path, field=key)
    try:
        return np.array([float(v) for v in val], dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{key} must hold numbers", path=path, field=key) from None


def _check_range(arr: np.ndarray, key: str, lo: float, hi: float, path: str) -> None:
    bad = np.flatnonzero(~np.isfinite(arr))
    why = "non-finite value"
    if not bad.size:
        bad = np.flatnonzero((arr < lo) | (arr > hi))
        why = f"value out of the usable range [{lo:g}, {hi:g}]"
    if bad.size:
        i = int(bad[0])
        raise ConfigError(f"{why}: {float(arr[i])!r}", path=path, field=f"{key}[{i}]")


def validate_weights(w: RewardWeights, source: str,
                     expected_names: tuple[str, ...] | None = None) -> RewardWeights:
    """The one validation of weights, from a file or a /reward_weights message: feature names
    known (registry), unique, and exactly ``expected_names`` when given (missing/extra named);
    one weight and one scale per feature, |weight| <= MAX_ABS_WEIGHT, scales in
    [MIN_SCALE, MAX_SCALE]. ConfigError naming the source and the field."""
    names = tuple(w.feature_names)
    if not names or not all(isinstance(n, str) for n in names):
        raise ConfigError("feature_names must be a non-empty list of strings", path=source,
                          field="feature_names")
    known = known_feature_names()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError(f"unknown feature name(s) {unknown} (known: {list(known)})",
                          path=source, field="feature_names")
    if len(set(names)) != len(names):
        raise ConfigError("duplicate feature names", path=source, field="feature_names")
    if expected_names is not None:
        missing = [n for n in expected_names if n not in names]
        extra = [n for n in names if n not in expected_names]
        if missing or extra:
            raise ConfigError(f"feature names differ from the scored ones: missing {missing}, "
                              f"extra {extra}", path=source, field="feature_names")
    for key in ("weights", "feature_scales"):
        arr = np.asarray(getattr(w, key), float)
        if arr.shape != (len(names),):
            raise ConfigError(f"{key} has {arr.size} values but feature_names has {len(names)}",
                              path=source, field=key)
    _check_range(np.asarray(w.weights, float), "weights", -MAX_ABS_WEIGHT, MAX_ABS_WEIGHT,
                 source)
    _check_range(np.asarray(w.feature_scales, float), "feature_scales", MIN_SCALE, MAX_SCALE,
                 source)
    return w


def load_weights(path: str | Path, expected_names: tuple[str, ...] | None = None) -> RewardWeights:
    """Read a weights file and validate it (``validate_weights``); every problem is a
    ConfigError naming file and field."""
    p = str(path)
    try:
        with open(path) as fh:
            doc = yaml.safe_load(fh)
    except FileNotFoundError:
        raise ConfigError("weights file not found", path=p) from None
    except OSError as exc:
        raise ConfigError(f"cannot read weights file ({exc.strerror or exc})", path=p) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"invalid YAML: {exc}", path=p) from None
    if not isinstance(doc, dict):
        raise ConfigError("weights file must be a mapping", path=p)
    for key in ("driver_id", "feature_names", "weights", "feature_scales"):
        if key not in doc:
            raise ConfigError("missing field", path=p, field=key)
    names = doc["feature_names"]
    if not isinstance(names, (list, tuple)) or not all(isinstance(s, str) for s in names):
        raise ConfigError("feature_names must be a list of strings", path=p, field="feature_names")
    summary = doc.get("summary") or {}
    if not isinstance(summary, dict):
        raise ConfigError("summary must be a mapping", path=p, field="summary")
    w = RewardWeights(str(doc["driver_id"]), tuple(names), _float_list(doc, "weights", p),
                      _float_list(doc, "feature_scales", p), summary)
    return validate_weights(w, p, expected_names)


def resolve_weights_path(weights_dir: str | Path, driver_id: str | int) -> Path:
    """``<dir>/<driver>.yaml`` if it exists, else ``<dir>/general.yaml``, else ConfigError."""
    d = Path(weights_dir)
    for cand in (d / f"{driver_id}.yaml", d / "general.yaml"):
        if cand.is_file():
            return cand
    raise ConfigError(f"no weights for driver {driver_id!r} and no general.yaml", path=str(d))


def resolve_weights(weights_dir: str | Path, driver_id: str | int) -> RewardWeights:
    """Personalized weights of ``driver_id`` if present, else the general ones (validated)."""
    return load_weights(resolve_weights_path(weights_dir, driver_id))
