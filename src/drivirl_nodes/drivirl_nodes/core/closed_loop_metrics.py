"""Closed-loop metrics: how human, how safe and how considerate one simulated pass is.

A named registry in the style of the features: every metric is a function of one
``ClosedLoopTrace`` (the simulated ego and the human over the same pass, plus what the neighbours
did) and returns one float; names carry their unit. Open-loop human likeness asks whether the
human's 5 s trajectory is among the top candidates; these ask what happens when the model drives
the whole pass and the others react to it (nuPlan's reactive closed-loop score, Waymax's
collision/off-road/progress metrics), and add the neighbours' braking caused by the ego.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import wasserstein_distance

from .types import DT_S

SEGMENT_S = 5.0          # per-segment ADE/FDE window [s] (the open-loop horizon)
HEADWAY_MIN_SPEED_MPS = 1.0  # time headway is undefined below this ego speed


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

    def __post_init__(self) -> None:
        n = self.sim_x.shape[0]
        for name in ("sim_y", "sim_vx", "sim_ax", "sim_lane", "human_x", "human_y",
                     "human_vx", "human_ax", "human_lane"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"ClosedLoopTrace.{name} has {getattr(self, name).shape[0]} "
                                 f"samples, sim_x has {n}")
        if n < 2:
            raise ValueError("ClosedLoopTrace needs at least two samples")

    @property
    def steps(self) -> int:
        return int(self.sim_x.shape[0]) - 1

    @property
    def duration_s(self) -> float:
        return self.steps * self.dt_s

    def displacement_m(self) -> np.ndarray:
        return np.hypot(self.sim_x - self.human_x, self.sim_y - self.human_y)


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
    """Per 5 s segment: ADE (mean) or FDE (last) displacement, after re-anchoring nothing: the
    closed-loop ego is never reset to the human, so errors accumulate as they would in use."""
    d = trace.displacement_m()
    seg = max(1, int(round(SEGMENT_S / trace.dt_s)))
    out = []
    for a in range(0, trace.steps, seg):
        b = min(a + seg, trace.steps)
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
    if trace.closing_speed_mps.size == 0:
        return float("inf")
    gap, dv = trace.gap_front_m, trace.closing_speed_mps
    ok = np.isfinite(gap) & np.isfinite(dv) & (dv > 0)
    return float(np.min(np.maximum(gap[ok], 0.0) / dv[ok])) if ok.any() else float("inf")


def _jerk(ax: np.ndarray, dt: float) -> np.ndarray:
    return np.diff(ax) / dt


def _progress_ratio(trace: ClosedLoopTrace) -> float:
    human = trace.human_x[-1] - trace.human_x[0]
    sim = trace.sim_x[-1] - trace.sim_x[0]
    return float(sim / human) if abs(human) > 1e-9 else float("nan")


REGISTRY: dict[str, ClosedLoopMetric] = {m.name: m for m in (
    ClosedLoopMetric("ade_m", lambda t: float(t.displacement_m()[1:].mean()),
                     "mean ego displacement from the human over the whole pass"),
    ClosedLoopMetric("fde_m", lambda t: float(t.displacement_m()[-1]),
                     "ego displacement from the human at the end of the pass"),
    ClosedLoopMetric("segment_ade_m", lambda t: float(_segment_errors(t, False).mean()),
                     "mean over 5 s segments of the segment ADE"),
    ClosedLoopMetric("segment_fde_m", lambda t: float(_segment_errors(t, True).mean()),
                     "mean over 5 s segments of the displacement at each segment end"),
    ClosedLoopMetric("collision", lambda t: float(t.collision_step >= 0),
                     "1 if the ego overlapped a neighbour during the pass"),
    ClosedLoopMetric("offroad", lambda t: float(t.offroad_step >= 0),
                     "1 if the ego centre left the road during the pass"),
    ClosedLoopMetric("time_to_first_event_s", _first_event_s,
                     "time to the first collision or off-road (the pass length if none)",
                     higher_is_better=True),
    ClosedLoopMetric("progress_ratio", _progress_ratio,
                     "distance driven along the road relative to the human's"),
    ClosedLoopMetric("min_time_headway_s", _min_thw_s,
                     "smallest bumper gap / ego speed to the leader", higher_is_better=True),
    ClosedLoopMetric("min_time_to_collision_s", _min_ttc_s,
                     "smallest gap / closing speed to the leader", higher_is_better=True),
    ClosedLoopMetric("lane_changes", lambda t: float(_lane_changes(t.sim_lane)),
                     "lane changes of the simulated ego"),
    ClosedLoopMetric("lane_change_error",
                     lambda t: float(abs(_lane_changes(t.sim_lane) - _lane_changes(t.human_lane))),
                     "|simulated - human| number of lane changes"),
    ClosedLoopMetric("speed_wasserstein_mps",
                     lambda t: float(wasserstein_distance(t.sim_vx, t.human_vx)),
                     "Wasserstein-1 distance between simulated and human speed distributions"),
    ClosedLoopMetric("accel_wasserstein_mps2",
                     lambda t: float(wasserstein_distance(t.sim_ax, t.human_ax)),
                     "Wasserstein-1 distance between simulated and human acceleration"),
    ClosedLoopMetric("jerk_rms_mps3",
                     lambda t: float(np.sqrt(np.mean(_jerk(t.sim_ax, t.dt_s) ** 2))),
                     "RMS longitudinal jerk of the simulated ego"),
    ClosedLoopMetric("neighbour_brake_mps2s",
                     lambda t: float(np.sum(t.neighbour_brake_mps2) * t.dt_s),
                     "neighbours' extra braking caused by the ego, integrated over the pass"),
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
