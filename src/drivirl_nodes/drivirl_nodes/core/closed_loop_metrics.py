"""Closed-loop metrics (method §16.6): how human, how safe and how considerate a pass is.

A named registry in the style of the features: every metric is a function of one
``ClosedLoopTrace`` (the simulated ego and the human over the same pass, plus what the neighbours
did) and returns one float; names carry their unit (a 0/1 score has none). Open-loop human
likeness asks whether the human's 5 s trajectory is among the top candidates; these ask what
happens when the model drives the whole pass and the others react to it, and add the neighbours'
braking caused by the ego.

Human likeness is measured over the human's **whole logged pass**: a run that ended early (an
at-fault collision, leaving the road) keeps the ego where it stopped for the rest of the pass, so
an early crash is not flattered by averaging only up to it (``ade_driven_m`` is the mean over the
simulated steps only). Safety and comfort follow nuPlan's closed-loop rules with its published
thresholds: at-fault collisions (``core.closed_loop_fault``), drivable area on the footprint's
corners (0.3 m tolerance), driving direction (backward motion over 1 s: <= 2 m compliant, <= 6 m
half), making progress (ratio >= 0.2), TTC within bound (>= 0.95 s), comfort (longitudinal
acceleration in [-4.05, 2.40] m/s^2, |lateral acceleration| <= 4.89 m/s^2, |yaw rate| <= 0.95
rad/s, |yaw acceleration| <= 1.93 rad/s^2, |longitudinal jerk| <= 4.13 m/s^3, |jerk| <= 8.37
m/s^3, on signals smoothed by a Savitzky-Golay filter of order 2 over ``COMFORT_WINDOW_S``: our
choice of window), and the composite ``driving_score`` = at-fault x drivable area x direction x
progress multipliers times (5 progress + 5 TTC + 2 comfort) / 12 (nuPlan's weights; it has no
speed limit term here, the data carry no limits). ``kinematic_infeasible`` is Waymax's check:
|acceleration| > 10.4 m/s^2 or |curvature| > 0.3 1/m at some step.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .closed_loop_fault import Contact, footprint_corners
from .road import Road
from .types import DT_S

SEGMENT_S = 5.0          # per-segment ADE/FDE window [s] (the open-loop horizon)
HEADWAY_MIN_SPEED_MPS = 1.0  # time headway is undefined below this ego speed
STOPPED_SPEED_MPS = 0.05     # the ego stands below this speed (no TTC then)
DRIVABLE_TOLERANCE_M = 0.3   # corners may be this far outside the drivable area
DIRECTION_WINDOW_S = 1.0     # backward motion is measured over this window
DIRECTION_OK_M, DIRECTION_HALF_M = 2.0, 6.0
MIN_PROGRESS_RATIO = 0.2
PROGRESS_FLOOR_M = 0.1       # progress below this counts as this (nuPlan's guard)
TTC_BOUND_S = 0.95
COMFORT_WINDOW_S = 1.5
COMFORT_BOUNDS = {           # signal -> (low, high)
    "lon_accel_mps2": (-4.05, 2.40), "lat_accel_mps2": (-4.89, 4.89),
    "yaw_rate_radps": (-0.95, 0.95), "yaw_accel_radps2": (-1.93, 1.93),
    "lon_jerk_mps3": (-4.13, 4.13), "jerk_mps3": (-8.37, 8.37)}
MAX_ACCEL_MPS2, MAX_CURVATURE_1PM = 10.4, 0.3
OFF_CENTRE_M = 0.5          # lateral offset from the lane centre counted as off-centre
SCORE_WEIGHTS = {"ego_progress": 5.0, "ttc_within_bound": 5.0, "comfortable": 2.0}


@dataclass(frozen=True)
class ClosedLoopTrace:
    """One closed-loop pass, on the DT_S grid, T+1 samples from the start.

    Attributes:
        sim_x, sim_y, sim_vx, sim_ax: simulated ego centre [m], speed [m/s], accel [m/s^2].
        sim_lane: lane id of the simulated ego per step (0 = off the lanes).
        human_x, human_y, human_vx, human_ax, human_lane: the logged human over the same steps.
        collision_step: first step with an ego-neighbour overlap, -1 if none.
        offroad_step: first step with the ego centre off the road, -1 if none.
        gap_front_m: bumper gap to the leader in the ego's lane per step (inf: no leader).
        closing_speed_mps: ego speed minus leader speed per step (NaN: no leader).
        neighbour_brake_mps2: per step, the sum over neighbours of how much harder than their
            log they braked because of the ego (>= 0).
        sim_heading, sim_speed: heading [rad] and speed along it [m/s] (default 0 and sim_vx).
        pass_human_x, pass_human_y: the human over the whole logged pass (>= the simulated
            steps; default human_x, human_y: the run reached the end of the pass).
        contacts: every attributed contact (``core.closed_loop_fault``); collision_step is then
            the one that ended the run (the ego's fault).
        ego_length_m, ego_width_m: the ego's box; road: for the drivable area (None: not judged).
        fallbacks: re-plans in which the safety layer allowed nothing (the emergency fallback
            drove).
    """

    sim_x: np.ndarray
    sim_y: np.ndarray
    sim_vx: np.ndarray
    sim_ax: np.ndarray
    sim_lane: np.ndarray
    human_x: np.ndarray
    human_y: np.ndarray
    human_vx: np.ndarray
    human_ax: np.ndarray
    human_lane: np.ndarray
    collision_step: int = -1
    offroad_step: int = -1
    gap_front_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    closing_speed_mps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    neighbour_brake_mps2: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dt_s: float = DT_S
    sim_heading: np.ndarray | None = None
    sim_speed: np.ndarray | None = None
    pass_human_x: np.ndarray | None = None
    pass_human_y: np.ndarray | None = None
    contacts: tuple[Contact, ...] = ()
    ego_length_m: float = 4.5
    ego_width_m: float = 1.8
    road: Road | None = None
    fallbacks: int = 0

    def __post_init__(self) -> None:
        n = self.sim_x.shape[0]
        for name, default in (("sim_heading", np.zeros(n)), ("sim_speed", self.sim_vx),
                              ("pass_human_x", self.human_x), ("pass_human_y", self.human_y)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.asarray(default, float))
        for name in ("sim_y", "sim_vx", "sim_ax", "sim_lane", "human_x", "human_y",
                     "human_vx", "human_ax", "human_lane", "sim_heading", "sim_speed"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"ClosedLoopTrace.{name} has {getattr(self, name).shape[0]} "
                                 f"samples, sim_x has {n}")
        m = self.pass_human_x.shape[0]
        if m < n or self.pass_human_y.shape[0] != m:
            raise ValueError(f"ClosedLoopTrace.pass_human_x/y have {m}/"
                             f"{self.pass_human_y.shape[0]} samples; the pass needs >= {n}")
        if n < 2:
            raise ValueError("ClosedLoopTrace needs at least two samples")

    @property
    def steps(self) -> int:
        return int(self.sim_x.shape[0]) - 1

    @property
    def duration_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def pass_steps(self) -> int:
        return int(self.pass_human_x.shape[0]) - 1

    def displacement_m(self) -> np.ndarray:
        """Per simulated step, the distance [m] from the human."""
        return np.hypot(self.sim_x - self.human_x, self.sim_y - self.human_y)

    def pass_displacement_m(self) -> np.ndarray:
        """Per step of the whole logged pass, the distance [m] from the human; after a run's
        end the ego stays where it stopped."""
        pad = self.pass_steps - self.steps
        sx, sy = (np.concatenate([a, np.full(pad, a[-1])]) for a in (self.sim_x, self.sim_y))
        return np.hypot(sx - self.pass_human_x, sy - self.pass_human_y)


@dataclass(frozen=True)
class ClosedLoopMetric:
    """A named metric: fn(trace) -> float. ``higher_is_better`` orders models in the report."""

    name: str
    fn: Callable[[ClosedLoopTrace], float]
    description: str
    higher_is_better: bool = False


def _lane_changes(lane: np.ndarray) -> int:
    """Number of changes of a non-zero lane id (steps off the lanes do not count)."""
    seq = np.asarray(lane)[np.asarray(lane) != 0]
    return int(np.count_nonzero(np.diff(seq))) if seq.size > 1 else 0


def _segment_errors(trace: ClosedLoopTrace, final: bool) -> np.ndarray:
    """Per 5 s segment of the whole pass: ADE (mean) or FDE (last) displacement, after
    re-anchoring nothing: the closed-loop ego is never reset to the human, so errors accumulate
    as they would in use."""
    d = trace.pass_displacement_m()
    seg = max(1, int(round(SEGMENT_S / trace.dt_s)))
    out = []
    for a in range(0, trace.pass_steps, seg):
        b = min(a + seg, trace.pass_steps)
        part = d[a + 1:b + 1]
        out.append(part[-1] if final else part.mean())
    return np.asarray(out, float)


def _first_event_s(trace: ClosedLoopTrace) -> float:
    steps = [s for s in (trace.collision_step, trace.offroad_step) if s >= 0]
    return min(steps) * trace.dt_s if steps else trace.duration_s


def _min_thw_s(trace: ClosedLoopTrace) -> float:
    if trace.gap_front_m.size == 0:
        return float("inf")
    v = trace.sim_vx[: trace.gap_front_m.size]
    ok = np.isfinite(trace.gap_front_m) & (v > HEADWAY_MIN_SPEED_MPS)
    return float(np.min(trace.gap_front_m[ok] / v[ok])) if ok.any() else float("inf")


def _min_ttc_s(trace: ClosedLoopTrace) -> float:
    """Smallest gap / closing speed to the leader, while the ego moves and the two do not
    overlap along x (a contact is judged by the at-fault rule, not by TTC)."""
    if trace.closing_speed_mps.size == 0:
        return float("inf")
    gap, dv = trace.gap_front_m, trace.closing_speed_mps
    v = trace.sim_speed[: gap.size]
    ok = np.isfinite(gap) & (gap > 0) & np.isfinite(dv) & (dv > 0) & (v > STOPPED_SPEED_MPS)
    return float(np.min(gap[ok] / dv[ok])) if ok.any() else float("inf")


def _jerk(ax: np.ndarray, dt: float) -> np.ndarray:
    return np.diff(ax) / dt


def _progress_ratio(trace: ClosedLoopTrace) -> float:
    """Distance along the road (x) the ego made over the whole pass / the human's."""
    human = trace.pass_human_x[-1] - trace.pass_human_x[0]
    sim = trace.sim_x[-1] - trace.sim_x[0]
    return float(sim / human) if abs(human) > 1e-9 else float("nan")


def _ego_progress(trace: ClosedLoopTrace) -> float:
    """nuPlan's progress score: min(1, max(ego, floor) / max(human, floor)), 0 if the ego went
    back more than the floor."""
    human = trace.pass_human_x[-1] - trace.pass_human_x[0]
    sim = trace.sim_x[-1] - trace.sim_x[0]
    if sim < -PROGRESS_FLOOR_M:
        return 0.0
    return float(min(1.0, max(sim, PROGRESS_FLOOR_M) / max(human, PROGRESS_FLOOR_M)))


def _at_fault(trace: ClosedLoopTrace) -> float:
    if trace.contacts:
        return float(any(c.at_fault for c in trace.contacts))
    return float(trace.collision_step >= 0)     # a run-ending collision is the ego's fault


def drivable_violation_m(road: Road, x, y, heading, length_m: float, width_m: float
                         ) -> np.ndarray:
    """Per pose, how far [m] the farthest corner of the box lies outside every lane band (x
    clamped to the road's x range, as off-road is; 0 inside, and on a road without lanes)."""
    cx, cy = footprint_corners(x, y, heading, length_m, width_m)
    if not road.lanes:
        return np.zeros(cx.shape[:-1])
    _w, lo, hi = road.kernel_shape
    cx = np.clip(cx, lo, hi)[..., None]
    out = np.maximum(np.abs(cy[..., None] - road.centres) - road.widths / 2, 0.0)
    out = np.where((cx >= road.x_starts) & (cx <= road.x_ends), out, np.inf).min(axis=-1)
    return np.where(np.isfinite(out), out, 0.0).max(axis=-1)


def _drivable_violation(trace: ClosedLoopTrace) -> float:
    if trace.road is None:
        return float("nan")
    return float(drivable_violation_m(trace.road, trace.sim_x, trace.sim_y, trace.sim_heading,
                                      trace.ego_length_m, trace.ego_width_m).max())


def _drivable_score(trace: ClosedLoopTrace) -> float:
    """1 if no corner left the lanes by more than the tolerance (1 without a road)."""
    return 1.0 if trace.road is None else \
        float(_drivable_violation(trace) <= DRIVABLE_TOLERANCE_M)


def lane_offset_m(trace: ClosedLoopTrace) -> np.ndarray:
    """Per simulated step, |y - the centre of the lane the ego's centre is in| [m] (NaN off
    the lanes or without a road): how well it keeps to its lane's centre."""
    road = trace.road
    if road is None or not road.lanes:
        return np.full(trace.sim_x.shape, np.nan)
    idx = np.asarray(road.lane_index(trace.sim_x, trace.sim_y))
    c = np.asarray(road.centres)[np.clip(idx, 0, None)]
    return np.where(idx >= 0, np.abs(trace.sim_y - c), np.nan)


def _mean_finite(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def _off_centre_fraction(trace: ClosedLoopTrace) -> float:
    o = lane_offset_m(trace)
    o = o[np.isfinite(o)]
    return float((o > OFF_CENTRE_M).mean()) if o.size else float("nan")


def _making_progress(trace: ClosedLoopTrace) -> float:
    return float(_ego_progress(trace) >= MIN_PROGRESS_RATIO)


def _max_backward_m(trace: ClosedLoopTrace) -> float:
    """Largest motion against the lanes' direction (-x) over any ``DIRECTION_WINDOW_S``."""
    w = max(1, round(DIRECTION_WINDOW_S / trace.dt_s))
    x = trace.sim_x
    back = x[:-w] - x[w:] if x.size > w else np.array([x[0] - x[-1]])
    return float(max(0.0, back.max()))


def _wasserstein(a: np.ndarray, b: np.ndarray) -> float:
    """Wasserstein-1 distance between two samples' distributions."""
    from scipy.stats import wasserstein_distance  # deferred on purpose: see _savgol

    return float(wasserstein_distance(a, b))


def _direction_score(trace: ClosedLoopTrace) -> float:
    b = _max_backward_m(trace)
    return 1.0 if b <= DIRECTION_OK_M else (0.5 if b <= DIRECTION_HALF_M else 0.0)


def _savgol(v: np.ndarray, deriv: int, dt: float) -> np.ndarray:
    """The deriv-th derivative of v, Savitzky-Golay order 2 over COMFORT_WINDOW_S (shorter
    traces: the longest odd window they hold)."""
    w = min(int(round(COMFORT_WINDOW_S / dt)) | 1, v.size if v.size % 2 else v.size - 1)
    if w < 3:
        return np.zeros(v.size)
    # deferred on purpose: scipy.signal (which loads scipy.stats) costs ~1.5 s of CPU to import,
    # and every planner node imports the closed-loop config through this module, never scoring
    from scipy.signal import savgol_filter

    return savgol_filter(v, w, 2, deriv=deriv, delta=dt, mode="interp")


def comfort_signals(trace: ClosedLoopTrace) -> dict[str, np.ndarray]:
    """The smoothed signals nuPlan's comfort thresholds apply to (keys of COMFORT_BOUNDS)."""
    dt, v = trace.dt_s, trace.sim_speed
    h = np.unwrap(trace.sim_heading)
    lon_a, lon_j = _savgol(v, 1, dt), _savgol(v, 2, dt)
    yaw_rate, yaw_acc = _savgol(h, 1, dt), _savgol(h, 2, dt)
    lat_a = v * yaw_rate
    lat_j = np.gradient(lat_a, dt) if lat_a.size > 1 else np.zeros_like(lat_a)
    return {"lon_accel_mps2": lon_a, "lat_accel_mps2": lat_a, "yaw_rate_radps": yaw_rate,
            "yaw_accel_radps2": yaw_acc, "lon_jerk_mps3": lon_j,
            "jerk_mps3": np.hypot(lon_j, lat_j)}


def _comfortable(trace: ClosedLoopTrace) -> float:
    sig = comfort_signals(trace)
    return float(all(lo <= sig[k].min() and sig[k].max() <= hi
                     for k, (lo, hi) in COMFORT_BOUNDS.items()))


def _peak(key: str, fn) -> Callable[[ClosedLoopTrace], float]:
    return lambda t: float(fn(comfort_signals(t)[key]))


def _kinematic_infeasible(trace: ClosedLoopTrace) -> float:
    """Waymax's check on the executed steps: the acceleration or curvature a step needs."""
    dt, v = trace.dt_s, trace.sim_speed
    a = np.diff(v) / dt
    kappa = np.diff(np.unwrap(trace.sim_heading)) / (np.abs(v[:-1]) * dt + 1e-3)
    return float(np.any(np.abs(a) > MAX_ACCEL_MPS2) or np.any(np.abs(kappa) > MAX_CURVATURE_1PM))


def _driving_score(trace: ClosedLoopTrace) -> float:
    """Multipliers (no at-fault collision, drivable area, driving direction, making progress)
    times the weighted average of progress, TTC within bound and comfort."""
    multiplier = ((1.0 - _at_fault(trace)) * _drivable_score(trace) * _direction_score(trace)
                  * _making_progress(trace))
    terms = {"ego_progress": _ego_progress(trace),
             "ttc_within_bound": float(_min_ttc_s(trace) >= TTC_BOUND_S),
             "comfortable": _comfortable(trace)}
    avg = sum(SCORE_WEIGHTS[k] * v for k, v in terms.items()) / sum(SCORE_WEIGHTS.values())
    return float(multiplier * avg)


REGISTRY: dict[str, ClosedLoopMetric] = {m.name: m for m in (
    ClosedLoopMetric("ade_m", lambda t: float(t.pass_displacement_m()[1:].mean()),
                     "mean ego displacement from the human over the whole logged pass (held "
                     "where it stopped after a run-ending event)"),
    ClosedLoopMetric("ade_driven_m", lambda t: float(t.displacement_m()[1:].mean()),
                     "mean ego displacement from the human over the simulated steps only"),
    ClosedLoopMetric("fde_m", lambda t: float(t.pass_displacement_m()[-1]),
                     "ego displacement from the human at the end of the logged pass"),
    ClosedLoopMetric("segment_ade_m", lambda t: float(_segment_errors(t, False).mean()),
                     "mean over 5 s segments of the whole pass of the segment ADE"),
    ClosedLoopMetric("segment_fde_m", lambda t: float(_segment_errors(t, True).mean()),
                     "mean over 5 s segments of the displacement at each segment end"),
    ClosedLoopMetric("collision", lambda t: float(bool(t.contacts) or t.collision_step >= 0),
                     "1 if the ego touched a neighbour during the pass, whoever caused it"),
    ClosedLoopMetric("at_fault_collision", _at_fault,
                     "1 if the ego caused a collision (the at-fault rule)"),
    ClosedLoopMetric("contacts_not_at_fault", lambda t: float(sum(not c.at_fault
                                                                  for c in t.contacts)),
                     "contacts the ego did not cause (the run went on after each)"),
    ClosedLoopMetric("offroad", lambda t: float(t.offroad_step >= 0),
                     "1 if the ego centre left the road during the pass"),
    ClosedLoopMetric("drivable_area_violation_m", _drivable_violation,
                     "largest distance of a footprint corner outside the lanes"),
    ClosedLoopMetric("drivable_area_compliance", _drivable_score,
                     f"1 if no corner was more than {DRIVABLE_TOLERANCE_M} m outside the lanes",
                     higher_is_better=True),
    ClosedLoopMetric("max_backward_m", _max_backward_m,
                     f"largest motion against the driving direction over {DIRECTION_WINDOW_S} s"),
    ClosedLoopMetric("driving_direction_compliance", _direction_score,
                     f"1 (<= {DIRECTION_OK_M} m backward), 0.5 (<= {DIRECTION_HALF_M} m), 0",
                     higher_is_better=True),
    ClosedLoopMetric("time_to_first_event_s", _first_event_s,
                     "time to the run-ending collision or off-road (the run's length if none)",
                     higher_is_better=True),
    ClosedLoopMetric("progress_ratio", _progress_ratio,
                     "distance driven along the road over the whole pass relative to the "
                     "human's"),
    ClosedLoopMetric("ego_progress", _ego_progress,
                     "progress score min(1, ego / human)", higher_is_better=True),
    ClosedLoopMetric("making_progress", _making_progress,
                     f"1 if the progress score is >= {MIN_PROGRESS_RATIO}",
                     higher_is_better=True),
    ClosedLoopMetric("min_time_headway_s", _min_thw_s,
                     "smallest bumper gap / ego speed to the leader", higher_is_better=True),
    ClosedLoopMetric("min_time_to_collision_s", _min_ttc_s,
                     "smallest gap / closing speed to the leader (ego moving, no overlap)",
                     higher_is_better=True),
    ClosedLoopMetric("ttc_within_bound", lambda t: float(_min_ttc_s(t) >= TTC_BOUND_S),
                     f"1 if the min TTC stayed >= {TTC_BOUND_S} s", higher_is_better=True),
    ClosedLoopMetric("lane_offset_mean_m", lambda t: _mean_finite(lane_offset_m(t)),
                     "mean |offset| of the ego's centre from its lane's centre"),
    ClosedLoopMetric("off_centre_fraction", _off_centre_fraction,
                     f"share of the steps with the ego's centre > {OFF_CENTRE_M} m off its "
                     "lane's centre"),
    ClosedLoopMetric("fallbacks", lambda t: float(t.fallbacks),
                     "re-plans in which the safety layer allowed no candidate (the emergency "
                     "fallback drove)"),
    ClosedLoopMetric("lane_changes", lambda t: float(_lane_changes(t.sim_lane)),
                     "lane changes of the simulated ego"),
    ClosedLoopMetric("lane_change_error",
                     lambda t: float(abs(_lane_changes(t.sim_lane) - _lane_changes(t.human_lane))),
                     "|simulated - human| number of lane changes"),
    ClosedLoopMetric("speed_wasserstein_mps",
                     lambda t: _wasserstein(t.sim_vx, t.human_vx),
                     "Wasserstein-1 distance between simulated and human speed distributions"),
    ClosedLoopMetric("accel_wasserstein_mps2",
                     lambda t: _wasserstein(t.sim_ax, t.human_ax),
                     "Wasserstein-1 distance between simulated and human acceleration"),
    ClosedLoopMetric("jerk_rms_mps3",
                     lambda t: float(np.sqrt(np.mean(_jerk(t.sim_ax, t.dt_s) ** 2))),
                     "RMS longitudinal jerk of the simulated ego"),
    ClosedLoopMetric("neighbour_brake_mps2s",
                     lambda t: float(np.sum(t.neighbour_brake_mps2) * t.dt_s),
                     "neighbours' extra braking caused by the ego, integrated over the pass"),
    ClosedLoopMetric("max_lon_accel_mps2", _peak("lon_accel_mps2", np.max),
                     "largest smoothed longitudinal acceleration"),
    ClosedLoopMetric("min_lon_accel_mps2", _peak("lon_accel_mps2", np.min),
                     "strongest smoothed braking (most negative acceleration)",
                     higher_is_better=True),
    ClosedLoopMetric("max_abs_lat_accel_mps2", _peak("lat_accel_mps2", lambda a: np.abs(a).max()),
                     "largest smoothed |lateral acceleration|"),
    ClosedLoopMetric("max_abs_yaw_rate_radps", _peak("yaw_rate_radps", lambda a: np.abs(a).max()),
                     "largest smoothed |yaw rate|"),
    ClosedLoopMetric("max_abs_yaw_accel_radps2",
                     _peak("yaw_accel_radps2", lambda a: np.abs(a).max()),
                     "largest smoothed |yaw acceleration|"),
    ClosedLoopMetric("max_abs_lon_jerk_mps3", _peak("lon_jerk_mps3", lambda a: np.abs(a).max()),
                     "largest smoothed |longitudinal jerk|"),
    ClosedLoopMetric("max_abs_jerk_mps3", _peak("jerk_mps3", np.max),
                     "largest smoothed jerk magnitude"),
    ClosedLoopMetric("comfortable", _comfortable,
                     "1 if every comfort signal stayed within nuPlan's bounds",
                     higher_is_better=True),
    ClosedLoopMetric("kinematic_infeasible", _kinematic_infeasible,
                     f"1 if a step needed |a| > {MAX_ACCEL_MPS2} m/s^2 or |curvature| > "
                     f"{MAX_CURVATURE_1PM} 1/m"),
    ClosedLoopMetric("driving_score", _driving_score,
                     "multipliers x weighted average (nuPlan's closed-loop score, no speed "
                     "limit term)", higher_is_better=True),
)}
METRIC_NAMES = tuple(REGISTRY)


def compute(trace: ClosedLoopTrace, names: tuple[str, ...] = METRIC_NAMES) -> dict[str, float]:
    """The named metrics of one trace; an unknown name is an error, not a silent skip."""
    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        raise KeyError(f"unknown closed-loop metric(s) {unknown}; known: {list(REGISTRY)}")
    return {n: REGISTRY[n].fn(trace) for n in names}


# ---- what the trace builder measures in a simulated period -----------------------------------
def leader_gap(ego_x, ego_y, ego_vx, ego_length: float, road, nb_x, nb_y, nb_v, nb_present,
               nb_length) -> tuple[np.ndarray, np.ndarray]:
    """Per step (S,): bumper gap [m] to the leader in the ego's lane (the nearest present
    neighbour ahead, centre x larger, whose centre lies in the ego's lane band; inf: none; 0
    where the two overlap along x, e.g. a neighbour cutting in alongside)
    and the closing speed [m/s] ego vx - leader v (NaN: no leader). Off every lane the band is
    centred on the ego with the road's median width. Neighbour arrays (N, S)."""
    ego_x, ego_y, ego_vx = (np.asarray(a, float) for a in (ego_x, ego_y, ego_vx))
    if np.shape(nb_x)[0] == 0:
        return np.full(ego_x.size, np.inf), np.full(ego_x.size, np.nan)
    idx = np.asarray(road.lane_index(ego_x, ego_y))
    w_med = float(np.median(road.widths)) if road.lanes else 3.66
    centre = np.where(idx >= 0, road.centres[np.clip(idx, 0, None)] if road.lanes else 0, ego_y)
    half = np.where(idx >= 0, road.widths[np.clip(idx, 0, None)] / 2 if road.lanes else 0,
                    w_med / 2)
    with np.errstate(invalid="ignore"):
        dx = nb_x - ego_x[None, :]
        ahead = nb_present & (dx > 0) & (np.abs(nb_y - centre[None, :]) <= half[None, :])
    d = np.where(ahead, dx, np.inf)
    j = np.argmin(d, axis=0)
    cols = np.arange(ego_x.size)
    has = np.isfinite(d[j, cols])
    gap = np.where(has, np.maximum(d[j, cols] - (ego_length + np.asarray(nb_length)[j]) / 2,
                                   0.0), np.inf)
    closing = np.where(has, ego_vx - np.where(has, nb_v[j, cols], 0.0), np.nan)
    return gap, closing


def extra_braking(overridden_before, sim_accel, log_vx, log_present, dt_s: float) -> np.ndarray:
    """Per step (S,): the sum over neighbours overridden during the step of how much harder
    than their log they braked, max(0, a_log - a_sim) [m/s^2]; a_log is the logged speed's
    difference over the step (0 where the log has no two samples). Arrays (N, S)."""
    lv = np.where(log_present, log_vx, np.nan)
    a_log = np.zeros_like(sim_accel)
    a_log[:, 1:] = np.diff(lv, axis=1) / dt_s
    a_log = np.where(np.isfinite(a_log), a_log, 0.0)
    return np.where(overridden_before, np.maximum(a_log - sim_accel, 0.0), 0.0).sum(axis=0)
