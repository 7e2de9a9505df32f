"""Learning the driver while they drive: one ego's posterior over the population's driver types,
updated as each of its windows completes on a live stream of traffic snapshots.

A window is the clean protocol's: back-to-back 5.1 s windows of the ego's contiguous run from
its first frame (``protocol.driver_scenes``), so the windows the stream completes are the ones an
offline run over the recorded bag cuts. A window is complete once its last frame has arrived;
its scene, candidates, rollouts and validity filter use only frames up to then (the states are
the published ones: with the replay's causal filter nothing of the future). After window k the
posterior uses the valid demonstrations among windows 1..k, window i weighted lambda^(k - i)
(``population_eval.online_driver`` computes the same trace offline). Version 0 is the
population's prior mean.

The online curve live: when window k completes, its human likeness with version k - 1 (the
weights from windows 1..k-1) and with the population file's general model
(``NextWindowHL``); ``offline_curve`` computes the same points from the whole record, and they
are ``population_eval.online_driver``'s trace (``protocol --online``) for the same model.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.features import warm_up as _warm_kernels
from drivirl_nodes.core.irl import FeatureBuffer
from drivirl_nodes.core.population import DriverTypes, windows_of
from drivirl_nodes.core.reward import RewardWeights, plain_data
from drivirl_nodes.core.road import Road
from drivirl_nodes.io.bagio import tracks_from_snapshots
from drivirl_nodes.pipeline import protocol as P
from drivirl_nodes.pipeline import protocol_buffers as PB
from drivirl_nodes.pipeline import protocol_config as PC


# ---- the population file ----------------------------------------------------------------------
def save_population(model: DriverTypes, forgetting: float, path: str | Path,
                    about: dict | None = None, general: np.ndarray | None = None) -> Path:
    """A population (types, shares, scales, forgetting factor, and the general model's weights
    on the same scales, the online curve's reference) as YAML."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    d = {"feature_names": list(model.feature_names),
         "feature_scales": [float(s) for s in model.feature_scales],
         "types": [[float(v) for v in t] for t in model.theta],
         "log_shares": [float(v) for v in model.log_pi],
         "forgetting": float(forgetting)}
    if general is not None:
        d["general"] = [float(v) for v in np.asarray(general, float)]
    d["about"] = dict(about or {})
    p.write_text(yaml.safe_dump(plain_data(d), sort_keys=False))
    return p


def load_general(path: str | Path) -> RewardWeights | None:
    """The general model of a population file (None when the file has none); ConfigError
    (one line) when invalid."""
    model, _ = load_population(path)
    try:
        g = yaml.safe_load(Path(path).read_text()).get("general")
        w = None if g is None else np.asarray(g, float).reshape(len(model.feature_names))
    except (OSError, yaml.YAMLError, TypeError, ValueError) as exc:
        raise ConfigError(f"population file: general ({type(exc).__name__}: {exc})",
                          path=str(path)) from None
    if w is not None and not np.all(np.isfinite(w)):
        raise ConfigError("population file: the general weights must be finite", path=str(path))
    return None if w is None else model.reward("general", w)


def load_population(path: str | Path) -> tuple[DriverTypes, float]:
    """(types, forgetting factor) of a population file; ConfigError (one line) when invalid."""
    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text())
        names = tuple(str(n) for n in d["feature_names"])
        scales = np.asarray(d["feature_scales"], float)
        theta = np.asarray(d["types"], float).reshape(-1, len(names))
        log_pi = np.asarray(d["log_shares"], float).reshape(theta.shape[0])
        lam = float(d["forgetting"])
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"not a population file ({type(exc).__name__}: {exc})",
                          path=str(p)) from None
    if scales.shape != (len(names),) or not (np.all(np.isfinite(theta)) and np.all(scales > 0)
                                             and np.all(np.isfinite(log_pi)) and 0 < lam <= 1):
        raise ConfigError("population file: scales > 0, finite types and shares and "
                          "0 < forgetting <= 1 are required", path=str(p))
    return DriverTypes(theta, log_pi, names, scales), lam


def population_variant(model: DriverTypes, path: str | Path = "") -> str:
    """The protocol variant whose features a population has (its windows are built with
    them): the first of the feature registry's variants (``all_variants``: the paper's
    eight as 'proposed', the extended set, any registered one) scoring exactly its
    features; ConfigError otherwise."""
    names = tuple(model.feature_names)
    for v in PC.all_variants():
        if names == PB.variant_names(v):
            return v
    raise ConfigError(f"population features {list(names)} are no protocol variant's",
                      path=str(path))


# ---- the posterior after k windows --------------------------------------------------------------
def posterior_after(model: DriverTypes, buffer: FeatureBuffer, valid: np.ndarray, k: int,
                    lam: float) -> tuple[np.ndarray, np.ndarray]:
    """(responsibilities (T,), weights (K,)) from the valid windows among the first k."""
    seen = [i for i in range(k) if valid[i]]
    if not seen:
        r = np.exp(model.log_pi)
    else:
        w = windows_of(buffer.select(seen), model.feature_names, model.feature_scales)
        r = model.responsibilities(w, lam ** np.array([k - 1 - i for i in seen], float))
    return r, r @ model.theta


@dataclass
class WeightsVersion:
    """One published version: after ``windows`` windows (``valid`` of them demonstrations)."""

    version: int
    windows: int
    valid: int
    frame: int                       # the stream's frame when it was computed (-1: prior)
    weights: RewardWeights


def version_weights(model: DriverTypes, ego: int, k: int, r: np.ndarray, theta: np.ndarray,
                    n_valid: int, lam: float, frame: int) -> WeightsVersion:
    summary = {"version": k, "windows": k, "valid_windows": n_valid, "forgetting": lam,
               "n_types": model.n_types, "responsibilities": [float(x) for x in r],
               "training_scenes": n_valid, "frame": frame}
    return WeightsVersion(k, k, n_valid, frame, model.reward(str(ego), theta, summary))


def offline_versions(tracks, road: Road, ego: int, model: DriverTypes, lam: float,
                     config: PC.ProtocolConfig, variant: str = "proposed"
                     ) -> list[WeightsVersion]:
    """Every version an online run over ``tracks`` publishes, computed from the whole record."""
    scenes = P.driver_scenes(tracks, road, int(ego), config)
    buf = PB.build_buffer(scenes, road, config, variant) if scenes else None
    valid = PB.valid_demos(buf, config) if scenes else np.zeros(0, bool)
    out = [version_weights(model, ego, 0, np.exp(model.log_pi), np.exp(model.log_pi)
                           @ model.theta, 0, lam, -1)]
    for k in range(1, len(scenes) + 1):
        r, th = posterior_after(model, buf, valid, k, lam)
        out.append(version_weights(model, ego, k, r, th, int(valid[:k].sum()), lam,
                                   scenes[k - 1].frame0 + scenes[k - 1].steps))
    return out


@dataclass(frozen=True)
class NextWindowHL:
    """One point of an ego's online curve: window ``windows_seen + 1`` scored with version
    ``windows_seen`` (the weights from the windows before it) and with the general model."""

    windows_seen: int
    seconds_observed: float
    hl_online_m: float
    hl_general_m: float
    valid_demo: bool
    frame: int                       # the window's last frame


def window_point(k: int, window: FeatureBuffer, valid: bool, before: RewardWeights,
                 general: RewardWeights, config: PC.ProtocolConfig, dt_s: float,
                 frame: int) -> NextWindowHL:
    """The point of window k (1-based, ``window`` its buffer, human included)."""
    return NextWindowHL(k - 1, (k - 1) * (config.scene_steps + 1) * float(dt_s),
                        float(P.evaluate(before, window, config.hl_k)["hl_mean"]),
                        float(P.evaluate(general, window, config.hl_k)["hl_mean"]),
                        bool(valid), int(frame))


def offline_curve(tracks, road: Road, ego: int, model: DriverTypes, lam: float,
                  general: RewardWeights, config: PC.ProtocolConfig, variant: str = "proposed"
                  ) -> list[NextWindowHL]:
    """Every point an online run over ``tracks`` publishes, from the whole record."""
    versions = offline_versions(tracks, road, ego, model, lam, config, variant)
    scenes = P.driver_scenes(tracks, road, int(ego), config)
    if not scenes:
        return []
    buf = PB.build_buffer(scenes, road, config, variant)
    valid = PB.valid_demos(buf, config)
    return [window_point(k, buf.select([k - 1]), bool(valid[k - 1]), versions[k - 1].weights,
                         general, config, tracks.dt_s, versions[k].frame)
            for k in range(1, len(scenes) + 1)]


@dataclass
class OnlineAdapter:
    """The live side: feed snapshots in stream order; ``add`` returns the new versions when the
    snapshot completed one of the ego's windows (version k: after k windows; its frame is the
    window's last)."""

    ego: int
    model: DriverTypes
    lam: float
    config: PC.ProtocolConfig
    variant: str = "proposed"
    road: Road | None = None
    snapshots: list = field(default_factory=list)
    run_start: int | None = None
    last_frame: int | None = None
    versions: list[WeightsVersion] = field(default_factory=list)
    buffers: list[FeatureBuffer] = field(default_factory=list)
    valid: list[bool] = field(default_factory=list)
    pending: bool = False                # a window completed, not processed yet (no road)
    general: RewardWeights | None = None     # the online curve's reference (None: no curve)
    points: list[NextWindowHL] = field(default_factory=list)

    def prior(self) -> WeightsVersion:
        v = version_weights(self.model, self.ego, 0, np.exp(self.model.log_pi),
                            np.exp(self.model.log_pi) @ self.model.theta, 0, self.lam, -1)
        self.versions = [v]
        return v

    def _window_done(self, snap) -> bool:
        if self.ego not in set(np.asarray(snap.id).tolist()):
            return False
        f = int(snap.frame)
        if self.last_frame is None or f != self.last_frame + 1:
            if self.run_start is not None and self.last_frame is not None:
                return False             # a second run of the ego: not followed here
            self.run_start = f
        self.last_frame = f
        return (f - self.run_start + 1) % (self.config.scene_steps + 1) == 0

    def add(self, snap) -> list[WeightsVersion]:
        """Take one snapshot (``io.conversions.Snapshot``); the new versions (one per window it
        completed; windows completed before the road arrived are caught up then)."""
        self.snapshots.append(snap)
        self.pending = self._window_done(snap) or self.pending
        if not self.pending or self.road is None:
            return []
        self.pending = False
        tracks = tracks_from_snapshots(self.snapshots)
        scenes = P.driver_scenes(tracks, self.road, self.ego, self.config)
        out = []
        for s in scenes[len(self.buffers):]:
            b = PB.build_buffer([s], self.road, self.config, self.variant)
            self.buffers.append(b)
            self.valid.append(bool(PB.valid_demos(b, self.config)[0]))
            buf = PB.ProtocolBuffer.concatenate(self.buffers)
            k = len(self.buffers)
            r, th = posterior_after(self.model, buf, np.array(self.valid), k, self.lam)
            v = version_weights(self.model, self.ego, k, r, th, int(sum(self.valid)), self.lam,
                                s.frame0 + s.steps)
            if self.general is not None:
                self.points.append(window_point(k, b, self.valid[-1], self.versions[-1].weights,
                                                self.general, self.config, tracks.dt_s,
                                                s.frame0 + s.steps))
            self.versions.append(v)
            out.append(v)
        return out


def warm_up() -> str:
    """Compile or load the rollout and feature kernels before the first window completes (a cold
    numba cache would otherwise compile inside the first update)."""
    return str(_warm_kernels())

