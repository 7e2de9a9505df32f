"""ROS-free helpers of the online nodes (forecaster, planner): no method logic, only assembly.

* :class:`FrameFilter`: the one stale-frame filter of the online nodes: rejects stale,
  duplicate and far-ahead frames, and resynchronizes when the stream really moved.
* :class:`SnapshotBuffer`: a rolling window of received traffic snapshots (frame-keyed), which
  keeps the frames the filter accepts and rebuilds a core ``TrackSet`` of a window,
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

from collections.abc import Hashable
from dataclasses import dataclass, replace

import numpy as np

from drivirl_nodes.core import metrics, scenes
from drivirl_nodes.core.environment import EnvironmentConfig, Rollout, rollout
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.features import FEATURE_NAMES, compute_features, final_displacement_error
from drivirl_nodes.core.forecasting import scene_with_forecast
from drivirl_nodes.core.reward import RewardWeights, probabilities, rewards
from drivirl_nodes.core.road import Road
from drivirl_nodes.core.sampler import Candidates, SamplingConfig, sample_candidates
from drivirl_nodes.core.types import DT_S, HORIZON_STEPS, PASS_ID_OFFSET, Scene, TrackSet
from drivirl_nodes.io.conversions import Forecast

SNAPSHOT_FIELDS = ("x", "y", "vx", "vy", "ax", "ay", "length", "width")


# ---- cycles ------------------------------------------------------------------------------------
def period_frames(period_s: float, dt_s: float = DT_S) -> int:
    """Planning period in frames (>= 1)."""
    return max(1, int(round(period_s / dt_s)))


def is_cycle_frame(frame: int, period: int) -> bool:
    """True for the frames a planning cycle starts at: frame % period == 0 (source frame grid)."""
    return int(frame) % int(period) == 0


# ---- warnings about refused input ---------------------------------------------------------------
class WarningThrottle:
    """At most one warning per key (e.g. topic and field) and ``period_s`` [s, wall clock];
    the ones held back are counted and reported with the next, so none goes unnoticed."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = float(period_s)
        self._last: dict[Hashable, float] = {}
        self._held: dict[Hashable, int] = {}

    def ready(self, key, now_s: float) -> int | None:
        """None: hold this warning back; else the number held back since the last one."""
        last = self._last.get(key)
        if last is not None and now_s - last < self.period_s:
            self._held[key] = self._held.get(key, 0) + 1
            return None
        self._last[key] = now_s
        return self._held.pop(key, 0)


# ---- frame filter ------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrameVerdict:
    """What the filter decided about one frame; ``reason`` says why (rejected or resynced)."""

    accepted: bool
    reason: str = ""
    resynced: bool = False


class FrameFilter:
    """Accepts a frame when frame number and time both move forward by at most
    ``max_jump_frames`` frames (``dt_s`` each). Stale, duplicate and far-ahead frames are
    rejected, so one outlier (say frame +100000) cannot make every later real frame "stale".
    When ``resync_after`` rejected frames in a row advance consistently among themselves (a
    restarted or moved stream), the filter resynchronizes to them."""

    def __init__(self, max_jump_frames: int = 600, resync_after: int = 20,
                 dt_s: float = DT_S) -> None:
        if max_jump_frames < 1 or resync_after < 1:
            raise ConfigError("max_jump_frames and resync_after must be >= 1",
                              field="max_jump_frames")
        self.max_jump_frames, self.resync_after = int(max_jump_frames), int(resync_after)
        self.max_jump_s = self.max_jump_frames * dt_s
        self.latest_frame: int | None = None
        self.latest_t_s: float | None = None
        self.rejected = 0
        self.resyncs = 0
        self._run: tuple[int, float, int] | None = None   # (frame, t, length) of rejected run

    def _follows(self, frame: int, t_s: float, prev_frame: int, prev_t: float) -> bool:
        return (prev_frame < frame <= prev_frame + self.max_jump_frames
                and prev_t < t_s <= prev_t + self.max_jump_s)

    def check(self, frame: int, t_s: float) -> FrameVerdict:
        f, t = int(frame), float(t_s)
        if self.latest_frame is None or self._follows(f, t, self.latest_frame, self.latest_t_s):
            self.latest_frame, self.latest_t_s, self._run = f, t, None
            return FrameVerdict(True)
        run = self._run
        n = run[2] + 1 if run is not None and self._follows(f, t, run[0], run[1]) else 1
        self._run = (f, t, n)
        if n >= self.resync_after:
            why = (f"resynchronized to frame {f} (t={t:.1f} s) after {n} consecutive frames "
                   f"away from frame {self.latest_frame} (t={self.latest_t_s:.1f} s)")
            self.latest_frame, self.latest_t_s, self._run = f, t, None
            self.resyncs += 1
            return FrameVerdict(True, why, True)
        self.rejected += 1
        if f == self.latest_frame:
            kind = "duplicate"
        elif f > self.latest_frame and t > self.latest_t_s:
            kind = f"far-ahead (more than {self.max_jump_frames} frames)"
        else:
            kind = "stale/out-of-order"
        return FrameVerdict(False, f"{kind} snapshot frame {f} (t={t:.1f} s) after frame "
                            f"{self.latest_frame} (t={self.latest_t_s:.1f} s)")


# ---- snapshot buffer ---------------------------------------------------------------------------
class SnapshotBuffer:
    """Rolling, frame-keyed window of received snapshots (objects with the fields of
    ``conversions.Snapshot``: t_s, frame, location, synthetic, id, x, y, vx, vy, ax, ay,
    length, width, lane). Keeps the last ``keep_frames`` frames that ``FrameFilter`` accepts;
    a resynchronization empties it (the old frames belong to another time line)."""

    def __init__(self, keep_frames: int = 300, frame_filter: FrameFilter | None = None) -> None:
        self.keep_frames = int(keep_frames)
        self.filter = frame_filter or FrameFilter()
        self.frames: dict[int, object] = {}
        self.last_resync = ""

    @property
    def latest_frame(self) -> int | None:
        return self.filter.latest_frame

    @property
    def latest_t_s(self) -> float | None:
        return self.filter.latest_t_s

    @property
    def rejected(self) -> int:
        return self.filter.rejected

    @property
    def resyncs(self) -> int:
        return self.filter.resyncs

    def add(self, snap) -> str | None:
        """Insert a snapshot; returns None, or the reason it was ignored."""
        v = self.filter.check(int(snap.frame), float(snap.t_s))
        if not v.accepted:
            return v.reason
        f = int(snap.frame)
        if v.resynced:
            self.frames.clear()
            self.last_resync = v.reason
        self.frames[f] = snap
        for old in [k for k in self.frames if k < f - self.keep_frames]:
            del self.frames[old]
        return None

    def get(self, frame: int):
        return self.frames.get(int(frame))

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
                        frame=frame[order], vehicle_id=vid[order],
                        original_id=vid[order] % PASS_ID_OFFSET,
                        lane=lane, dt_s=dt, synthetic=bool(s0.synthetic), **cols)


def log_replay_scene(buffer: SnapshotBuffer, road: Road | None, ego_id: int, frame0: int,
                     steps: int = HORIZON_STEPS, neighbour_range_m: float = 50.0) -> Scene:
    """The offline scene (``core.scenes.scene_at``) built from the received frames."""
    tracks = buffer.tracks(frame0, frame0 + steps)
    return scenes.scene_at(tracks, ego_id, frame0, steps, neighbour_range_m)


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


def forecast_scene(snap, ego_id: int, forecast: Forecast, road: Road) -> Scene:
    """Planner scene in forecast mode: ego state from the snapshot, neighbours' futures from a
    decoded TrafficForecast (``conversions.Forecast``: x, y, vx (N, steps))."""
    steps = int(forecast.steps) - 1
    base = snapshot_scene(snap, ego_id, 0.0, steps, float(forecast.dt_s) or DT_S)
    keep = np.asarray(forecast.id) != ego_id
    X, Y, V = (np.asarray(a, float)[keep] for a in (forecast.x, forecast.y, forecast.vx))
    dt = float(forecast.dt_s) or DT_S
    VY = np.gradient(Y, dt, axis=1) if Y.shape[1] > 1 else np.zeros_like(Y)
    idx = road.lane_index(X, Y)
    lane = np.where(idx >= 0, road.lane_ids[np.clip(idx, 0, None)], 0).astype(int)
    return replace(base, scene_id=f"{base.scene_id}+{forecast.model}",
                   neighbour_ids=np.asarray(forecast.id, np.int64)[keep],
                   neighbour_x=X, neighbour_y=Y, neighbour_vx=V, neighbour_vy=VY,
                   neighbour_present=np.ones(X.shape, bool), neighbour_lane=lane,
                   neighbour_length=np.asarray(forecast.length, float)[keep],
                   neighbour_width=np.asarray(forecast.width, float)[keep])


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

    def first_nonfinite(self) -> str | None:
        """The first published field holding a non-finite value (None: all finite). The
        planner never publishes such a cycle."""
        plan = self.plan_arrays()
        for name, arr in (("probabilities", self.probabilities), ("rewards", self.rewards),
                          ("features", self.features), ("candidates.x", self.rollout.x),
                          ("candidates.y", self.rollout.y),
                          ("candidates.target_vx", self.candidates.target_vx),
                          ("candidates.target_y", self.candidates.target_y),
                          *((f"plan.{k}", v) for k, v in plan.items())):
            if not np.all(np.isfinite(np.asarray(arr, float))):
                return name
        return None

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
    ro = rollout(scene, cand, road, env, neighbours=False)
    names = tuple(weights.feature_names)
    f = compute_features(ro, scene, road, env, names)
    r = rewards(f, weights)
    p = probabilities(r, temperature)
    return PlanResult(scene, cand, ro, names, f, r, p, float(temperature), weights)


def weights_diag(weights) -> dict[str, str]:
    """Which version of online-adapted weights planned (the trainer's summary) and the weights
    themselves, for the plan's diagnostics: a plan uses one whole version, never a mix."""
    return {"weights_version": str((weights.summary or {}).get("version", "")),
            "weights": ",".join(repr(float(v)) for v in weights.weights)}


def plan_human_likeness(result: PlanResult, logged: Scene, k: int = 3) -> tuple[float, np.ndarray]:
    """(HL [m], FDE per candidate [m]): min FDE over the k most probable candidates against the
    ego's logged future (``logged``: the plan's scene with the ego's log filled in)."""
    fde = final_displacement_error(result.rollout, logged)
    return float(metrics.human_likeness(fde, result.probabilities, k=k)), fde


# ---- quick-start weights -----------------------------------------------------------------------
def training_buffer(scene_list: list[Scene], road: Road, sampling: SamplingConfig | None = None,
                    env: EnvironmentConfig | None = None, names: tuple[str, ...] = FEATURE_NAMES):
    """FeatureBuffer of scenes: sampled candidates + the human polynomial (last entry); the
    protocol's buffer builder (one implementation)."""
    # deferred on purpose: the protocol modules load the data readers (pandas, scipy.signal,
    # ~1.5 s of CPU); the planner and forecaster nodes import this module and never train
    from drivirl_nodes.pipeline.protocol_buffers import build_buffer
    from drivirl_nodes.pipeline.protocol_config import ProtocolConfig
    cfg = ProtocolConfig(sampling=sampling or SamplingConfig(),
                         environment=env or EnvironmentConfig())
    return build_buffer(scene_list, road, cfg, "proposed").select_features(names)


def fit_quick_weights(tracks: TrackSet, road: Road, ego_id: int, *, max_scenes: int = 20,
                      mode: str = "paper", seed: int = 0, epochs: int = 200,
                      neighbour_range_m: float = 50.0) -> RewardWeights:
    """Personalized weights for one driver: max-ent IRL on (up to ``max_scenes``) of its
    training scenes (``core.scenes.split_scenes`` train part). Quick start only."""
    from drivirl_nodes.core.irl import IRLConfig, fit_maxent  # deferred: see training_buffer
    sc = scenes.extract_scenes(tracks, ego_id, mode=mode,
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
