"""ROS-free helpers of the online nodes (forecaster, planner): no method logic, only assembly.

* :class:`SnapshotBuffer`: a rolling window of received traffic snapshots (frame-keyed), which
  rejects stale / out-of-order / duplicate frames and rebuilds a core ``TrackSet`` of a window,
  so that a log-replay scene is exactly ``core.scenes.scene_at`` on the received frames.
* :func:`snapshot_scene`: a Scene holding only the step-0 states of one snapshot (the ego and
  its neighbours), the input of ``core.forecasting.scene_with_forecast``.
* :func:`forecast_scene`: the planner's Scene in forecast mode (ego state now + forecast futures).
* :func:`plan_scene`: one planning cycle with the core: sample, roll out, features, rewards,
  probabilities. :func:`plan_human_likeness`: HL of a plan once the ego's logged future is known.
* :func:`fit_quick_weights`: a quick-start max-ent fit on one driver's training scenes.

Everything is in the road frame (REP-103), SI units.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from drivirl_nodes.core import metrics, scenes
from drivirl_nodes.core.environment import EnvironmentConfig, Rollout, rollout
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.features import FEATURE_NAMES, compute_features, \
    final_displacement_error
from drivirl_nodes.core.forecasting import scene_with_forecast
from drivirl_nodes.core.reward import RewardWeights, known_feature_names, probabilities, rewards
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.sampler import Candidates, SamplingConfig, sample_candidates
from drivirl_nodes.core.types import DT_S, HORIZON_STEPS, Scene, TrackSet

SNAPSHOT_FIELDS = ("x", "y", "vx", "vy", "ax", "ay", "length", "width")


# ---- cycles ------------------------------------------------------------------------------------
def period_frames(period_s: float, dt_s: float = DT_S) -> int:
    """Planning period in frames (>= 1)."""
    return max(1, int(round(period_s / dt_s)))


def is_cycle_frame(frame: int, period: int) -> bool:
    """True for the frames a planning cycle starts at: frame % period == 0 (source frame grid)."""
    return int(frame) % int(period) == 0


# ---- snapshot buffer ---------------------------------------------------------------------------
class SnapshotBuffer:
    """Rolling, frame-keyed window of received snapshots (objects with the fields of
    ``conversions.Snapshot``: t_s, frame, location, synthetic, id, x, y, vx, vy, ax, ay,
    length, width, lane). Keeps the last ``keep_frames`` frames."""

    def __init__(self, keep_frames: int = 300) -> None:
        self.keep_frames = int(keep_frames)
        self.frames: dict[int, object] = {}
        self.latest_frame: int | None = None
        self.latest_t_s: float | None = None
        self.rejected = 0

    def add(self, snap) -> str | None:
        """Insert a snapshot; returns None, or the reason it was ignored (stale/duplicate)."""
        f = int(snap.frame)
        if self.latest_frame is not None and (f <= self.latest_frame or snap.t_s <= self.latest_t_s):
            self.rejected += 1
            kind = "duplicate" if f == self.latest_frame else "stale/out-of-order"
            return (f"{kind} snapshot frame {f} (t={snap.t_s:.1f} s) after frame "
                    f"{self.latest_frame} (t={self.latest_t_s:.1f} s)")
        self.frames[f] = snap
        self.latest_frame, self.latest_t_s = f, float(snap.t_s)
        for old in [k for k in self.frames if k < f - self.keep_frames]:
            del self.frames[old]
        return None

    def get(self, frame: int):
        return self.frames.get(int(frame))

    def has_frames(self, f0: int, f1: int) -> bool:
        """All frames f0..f1 received (and still kept)."""
        return all(f in self.frames for f in range(int(f0), int(f1) + 1))

    def vehicle_present(self, vehicle_id: int, f0: int, f1: int) -> bool:
        """The vehicle is in every snapshot f0..f1 (all received)."""
        for f in range(int(f0), int(f1) + 1):
            s = self.frames.get(f)
            if s is None or not np.any(np.asarray(s.id) == vehicle_id):
                return False
        return True

    def tracks(self, f0: int, f1: int) -> TrackSet:
        """TrackSet of the received frames f0..f1 (rows sorted by vehicle, frame)."""
        snaps = [self.frames[f] for f in range(int(f0), int(f1) + 1) if f in self.frames]
        if not snaps:
            raise KeyError(f"no snapshots in frames {f0}..{f1}")
        sizes = np.array([len(s.id) for s in snaps])
        frame = np.repeat(np.array([int(s.frame) for s in snaps], np.int64), sizes)
        vid = np.concatenate([np.asarray(s.id, np.int64) for s in snaps])
        order = np.lexsort((frame, vid))
        cols = {n: np.concatenate([np.asarray(getattr(s, n), float) for s in snaps])[order]
                for n in SNAPSHOT_FIELDS}
        lane = np.concatenate([np.asarray(s.lane, np.int16) for s in snaps])[order]
        dt = DT_S
        s0 = snaps[0]
        return TrackSet(location=str(s0.location), t0_s=float(s0.t_s) - int(s0.frame) * dt,
                        frame=frame[order], vehicle_id=vid[order], original_id=vid[order] % 100000,
                        lane=lane, dt_s=dt, synthetic=bool(s0.synthetic), **cols)


def log_replay_scene(buffer: SnapshotBuffer, road: Road | None, ego_id: int, frame0: int,
                     steps: int = HORIZON_STEPS, neighbour_range_m: float = 50.0) -> Scene:
    """The offline scene (``core.scenes.scene_at``) built from the received frames."""
    tracks = buffer.tracks(frame0, frame0 + steps)
    return scenes.scene_at(tracks, road, ego_id, frame0, steps, neighbour_range_m)


# ---- snapshot / forecast scenes ----------------------------------------------------------------
def _row_of(snap, vehicle_id: int) -> int:
    hit = np.flatnonzero(np.asarray(snap.id) == int(vehicle_id))
    return int(hit[0]) if hit.size else -1


def ego_in_snapshot(snap, ego_id: int) -> bool:
    return _row_of(snap, ego_id) >= 0


def snapshot_scene(snap, ego_id: int, neighbour_range_m: float = 50.0,
                   steps: int = HORIZON_STEPS, dt_s: float = DT_S) -> Scene:
    """Scene with the step-0 states of one snapshot: the ego and every vehicle within
    ``neighbour_range_m`` [m] of it longitudinally; later samples NaN (not present)."""
    i = _row_of(snap, ego_id)
    if i < 0:
        raise KeyError(f"vehicle {ego_id} is not in snapshot frame {snap.frame}")
    ids = np.asarray(snap.id, np.int64)
    x = np.asarray(snap.x, float)
    near = (ids != ego_id) & (np.abs(x - x[i]) <= neighbour_range_m)
    order = np.flatnonzero(near)
    order = order[np.argsort(ids[order], kind="stable")]
    n, S = order.size, steps + 1

    def ego_arr(name: str) -> np.ndarray:
        out = np.full(S, np.nan)
        out[0] = float(np.asarray(getattr(snap, name))[i])
        return out

    def nb_arr(name: str) -> np.ndarray:
        out = np.full((n, S), np.nan)
        out[:, 0] = np.asarray(getattr(snap, name), float)[order]
        return out

    present = np.zeros((n, S), bool)
    present[:, 0] = True
    lane = np.zeros((n, S), int)
    lane[:, 0] = np.asarray(snap.lane)[order]
    ego_lane = np.zeros(S, int)
    ego_lane[0] = int(np.asarray(snap.lane)[i])
    return Scene(
        scene_id=f"{snap.location}:{ego_id}:{int(snap.frame)}", location=str(snap.location),
        ego_id=int(ego_id), frame0=int(snap.frame), t0_s=float(snap.t_s),
        ego_length=float(np.asarray(snap.length)[i]), ego_width=float(np.asarray(snap.width)[i]),
        ego_x=ego_arr("x"), ego_y=ego_arr("y"), ego_vx=ego_arr("vx"), ego_vy=ego_arr("vy"),
        ego_ax=ego_arr("ax"), ego_ay=ego_arr("ay"), ego_lane=ego_lane,
        neighbour_ids=ids[order], neighbour_x=nb_arr("x"), neighbour_y=nb_arr("y"),
        neighbour_vx=nb_arr("vx"), neighbour_vy=nb_arr("vy"), neighbour_present=present,
        neighbour_lane=lane, neighbour_length=np.asarray(snap.length, float)[order],
        neighbour_width=np.asarray(snap.width, float)[order], dt_s=dt_s)


def forecast_neighbours(snap, ego_id: int, road: Road, model: str = "idm_mobil",
                        neighbour_range_m: float = 50.0, steps: int = HORIZON_STEPS,
                        **kwargs) -> Scene:
    """``core.forecasting.scene_with_forecast`` of the snapshot scene: neighbour arrays hold
    the forecast (N, steps+1) from the snapshot's states."""
    return scene_with_forecast(snapshot_scene(snap, ego_id, neighbour_range_m, steps), road,
                               model=model, **kwargs)


def forecast_scene(snap, ego_id: int, forecast: dict, road: Road) -> Scene:
    """Planner scene in forecast mode: ego state from the snapshot, neighbours' futures from a
    decoded TrafficForecast (dict of ``conversions.forecast_from_msg``: x, y, vx (N, steps))."""
    steps = int(forecast["steps"]) - 1
    base = snapshot_scene(snap, ego_id, 0.0, steps, float(forecast["dt_s"]) or DT_S)
    keep = np.asarray(forecast["id"]) != ego_id
    X, Y, V = (np.asarray(forecast[k], float)[keep] for k in ("x", "y", "vx"))
    dt = float(forecast["dt_s"]) or DT_S
    VY = np.gradient(Y, dt, axis=1) if Y.shape[1] > 1 else np.zeros_like(Y)
    idx = road.lane_index(X, Y)
    lane = np.where(idx >= 0, road.lane_ids[np.clip(idx, 0, None)], 0).astype(int)
    return replace(base, scene_id=f"{base.scene_id}+{forecast['model']}",
                   neighbour_ids=np.asarray(forecast["id"], np.int64)[keep],
                   neighbour_x=X, neighbour_y=Y, neighbour_vx=V, neighbour_vy=VY,
                   neighbour_present=np.ones(X.shape, bool), neighbour_lane=lane,
                   neighbour_length=np.asarray(forecast["length"], float)[keep],
                   neighbour_width=np.asarray(forecast["width"], float)[keep])


def with_logged_ego(scene: Scene, buffer: SnapshotBuffer) -> Scene | None:
    """The scene with the ego's logged future from the buffer (None while incomplete)."""
    f0, S = scene.frame0, scene.steps
    if not buffer.vehicle_present(scene.ego_id, f0, f0 + S):
        return None
    vals = {n: np.empty(S + 1) for n in ("x", "y", "vx", "vy", "ax", "ay")}
    for k in range(S + 1):
        s = buffer.get(f0 + k)
        i = _row_of(s, scene.ego_id)
        for n in vals:
            vals[n][k] = float(np.asarray(getattr(s, n))[i])
    return replace(scene, **{f"ego_{n}": v for n, v in vals.items()})


# ---- planning ----------------------------------------------------------------------------------
@dataclass
class PlanResult:
    """One planning cycle: M candidates, their rollout, features (M, K), rewards, probabilities."""

    scene: Scene
    candidates: Candidates
    rollout: Rollout
    feature_names: tuple[str, ...]
    features: np.ndarray
    rewards: np.ndarray
    probabilities: np.ndarray
    temperature: float
    weights: RewardWeights

    @property
    def chosen(self) -> int:
        return int(np.argmax(self.probabilities))

    def plan_arrays(self) -> dict:
        """The executed path of the most probable candidate: x, y, vx, vy, ax, ay (S+1,)."""
        r, j = self.rollout, self.chosen
        v, h = r.vx[j], r.heading[j]
        vx, vy = v * np.cos(h), v * np.sin(h)
        dt = self.scene.dt_s
        ax = np.gradient(vx, dt) if vx.size > 1 else np.zeros_like(vx)
        ay = np.gradient(vy, dt) if vy.size > 1 else np.zeros_like(vy)
        return {"x": r.x[j], "y": r.y[j], "vx": vx, "vy": vy, "ax": ax, "ay": ay}


def plan_scene(scene: Scene, road: Road, weights: RewardWeights,
               sampling: SamplingConfig | None = None, env: EnvironmentConfig | None = None,
               temperature: float = 1.0) -> PlanResult:
    """Sample candidates, roll them out in the environment model, score them (core calls only)."""
    sampling = sampling or SamplingConfig()
    env = env or EnvironmentConfig()
    cand = sample_candidates(scene, road, sampling)
    ro = rollout(scene, cand, road, env)
    names = tuple(weights.feature_names)
    f = compute_features(ro, scene, road, env, names)
    r = rewards(f, weights)
    p = probabilities(r, temperature)
    return PlanResult(scene, cand, ro, names, f, r, p, float(temperature), weights)


def plan_human_likeness(result: PlanResult, logged: Scene, k: int = 3) -> tuple[float, np.ndarray]:
    """(HL [m], FDE per candidate [m]): min FDE over the k most probable candidates against the
    ego's logged future (``logged``: the plan's scene with the ego's log filled in)."""
    fde = final_displacement_error(result.rollout, logged)
    return float(metrics.human_likeness(fde, result.probabilities, k=k)), fde


def check_weights(w: RewardWeights, source: str) -> RewardWeights:
    """Validate weights that did not come from a file (e.g. /reward_weights): ConfigError names
    the source and the field."""
    names = tuple(w.feature_names)
    known = known_feature_names()
    unknown = [n for n in names if n not in known]
    if not names:
        raise ConfigError("no feature names", path=source, field="feature_names")
    if unknown:
        raise ConfigError(f"unknown feature name(s) {unknown} (known: {list(known)})",
                          path=source, field="feature_names")
    if len(set(names)) != len(names):
        raise ConfigError("duplicate feature names", path=source, field="feature_names")
    for key in ("weights", "feature_scales"):
        arr = np.asarray(getattr(w, key), float)
        if arr.shape != (len(names),):
            raise ConfigError(f"{key} has {arr.size} values but feature_names has {len(names)}",
                              path=source, field=key)
        if not np.all(np.isfinite(arr)):
            raise ConfigError("non-finite value", path=source, field=key)
    if np.any(np.asarray(w.feature_scales) <= 0):
        raise ConfigError("feature scales must be > 0", path=source, field="feature_scales")
    return w


# ---- quick-start weights -----------------------------------------------------------------------
def training_buffer(scene_list: list[Scene], road: Road, sampling: SamplingConfig | None = None,
                    env: EnvironmentConfig | None = None, names: tuple[str, ...] = FEATURE_NAMES):
    """FeatureBuffer of scenes: sampled candidates + the human polynomial (last entry); the
    protocol's buffer builder (one implementation)."""
    from drivirl_nodes.pipeline.protocol import ProtocolConfig, build_buffer
    cfg = ProtocolConfig(sampling=sampling or SamplingConfig(),
                         environment=env or EnvironmentConfig())
    return build_buffer(scene_list, road, cfg, "proposed").select_features(names)


def fit_quick_weights(tracks: TrackSet, road: Road, ego_id: int, *, max_scenes: int = 20,
                      mode: str = "paper", seed: int = 0, epochs: int = 200,
                      neighbour_range_m: float = 50.0) -> RewardWeights:
    """Personalized weights for one driver: max-ent IRL on (up to ``max_scenes``) of its
    training scenes (``core.scenes.split_scenes`` train part). Quick start only."""
    from drivirl_nodes.core.irl import IRLConfig, fit_maxent
    sc = scenes.extract_scenes(tracks, road, ego_id, mode=mode,
                               neighbour_range_m=neighbour_range_m)
    if len(sc) < 2:
        raise ConfigError(f"vehicle {ego_id} has {len(sc)} scenes; too few to fit weights",
                          path=tracks.source or None)
    train, _ = scenes.split_scenes(sc, mode=mode, seed=seed)
    train = train[:max_scenes]
    buf = training_buffer(train, road)
    w, _ = fit_maxent(buf, IRLConfig(epochs=epochs, seed=seed), driver_id=str(ego_id))
    w.summary = dict(w.summary, quick_start=True, source=str(tracks.source))
    return w
