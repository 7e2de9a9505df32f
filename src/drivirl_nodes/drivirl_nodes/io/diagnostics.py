"""The planner's /diagnostics content: key/value sets of a cycle, of an ego's status and of a
human-likeness result, and the DiagnosticArray that carries them (message building only, no
rclpy; the node publishes)."""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

OK, WARN = DiagnosticStatus.OK, DiagnosticStatus.WARN


def status(name: str, values: Mapping[str, str], level=OK, message: str = ""
           ) -> DiagnosticStatus:
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id="drivirl",
                            values=[KeyValue(key=k, value=v) for k, v in values.items()])


def array(stamp, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = list(statuses)
    return arr


def _median(v: np.ndarray) -> str:
    return f"{np.median(v):.3f}" if v.size else "nan"


def _p95(v: np.ndarray) -> str:
    return f"{np.percentile(v, 95):.3f}" if v.size else "nan"


def cycle_values(ego: int, frame0: int, t0_ns: int, sim_now_s: float, mode: str, plans: int,
                 misses: int, latency_ms: float, compute_ms: float, latencies_ms, late: bool,
                 candidates: int, forecast_wait_ms: float, timing: Mapping[str, float],
                 human_likeness_last_m: float, weights_driver_id: str) -> dict[str, str]:
    """One open-loop cycle's figures. Latency: the cycle's snapshot received -> plan published;
    latency_from_sent_ms: the same from when the replay published that snapshot (DDS source
    timestamp; includes its delivery); its parts: forecast_wait_ms (snapshot -> forecast
    received), wake_ms (last input received -> planning started in the main thread),
    compute_ms (scene + plan; compute_cpu_ms: its CPU time, what it is on an idle machine),
    publish_ms (checks + plan message + publish)."""
    lat = np.asarray(latencies_ms, float)
    return {"ego_id": str(ego), "frame0": str(frame0), "t0_ns": str(t0_ns),
            "sim_time_s": f"{sim_now_s:.3f}", "mode": mode,
            "plans": str(plans), "deadline_misses": str(misses),
            "latency_ms": f"{latency_ms:.3f}", "compute_ms": f"{compute_ms:.3f}",
            "latency_median_ms": _median(lat), "latency_p95_ms": _p95(lat),
            "deadline_missed": str(late).lower(), "candidates": str(candidates),
            "forecast_wait_ms": f"{forecast_wait_ms:.3f}",
            **{k: f"{v:.3f}" for k, v in timing.items()},
            "human_likeness_last_m": repr(human_likeness_last_m),
            "weights_driver_id": str(weights_driver_id)}


def status_values(ego: int, sim_now_s: float, plans: int, misses: int, latencies_ms,
                  human_likeness_last_m: float, human_likeness: Sequence[float],
                  stale_snapshots: int, malformed: int, refused: int, state: str
                  ) -> dict[str, str]:
    """An ego's running status (every ``status_period_s``)."""
    lat = np.asarray(latencies_ms, float)
    return {"ego_id": str(ego), "sim_time_s": f"{sim_now_s:.3f}",
            "plans": str(plans), "deadline_misses": str(misses),
            "latency_median_ms": _median(lat), "latency_p95_ms": _p95(lat),
            "human_likeness_last_m": repr(human_likeness_last_m),
            "human_likeness_mean_m": repr(float(np.mean(human_likeness)))
            if len(human_likeness) else "nan",
            "stale_snapshots": str(stale_snapshots),
            "malformed_messages": str(malformed), "refused_plans": str(refused),
            "state": state}


def closed_loop_values(ego: int, sim_now_s: float, period: int, plans: int, latencies_ms,
                       refused: int, malformed: int, weights_driver_id: str, driver: str,
                       chosen: int, probability: float) -> dict[str, str]:
    """A closed-loop period's answer: the driver model, the chosen candidate (-1: none)."""
    lat = np.asarray(latencies_ms, float)
    return {"ego_id": str(ego), "sim_time_s": f"{sim_now_s:.3f}", "mode": "closed_loop",
            "period": str(period), "plans": str(plans), "deadline_misses": "0",
            "latency_median_ms": _median(lat), "human_likeness_last_m": "nan",
            "refused_plans": str(refused), "malformed_messages": str(malformed),
            "weights_driver_id": str(weights_driver_id), "driver": driver,
            "chosen": str(chosen), "chosen_probability": repr(float(probability)),
            "state": "closed loop"}


def human_likeness_values(ego: int, frame0: int, t0_ns: int, hl_m: float, top_k: int,
                          weights_driver_id: str) -> dict[str, str]:
    return {"ego_id": str(ego), "frame0": str(frame0), "t0_ns": str(t0_ns),
            "human_likeness_m": repr(hl_m), "top_k": str(top_k),
            "weights_driver_id": str(weights_driver_id)}
