"""Online planning benchmark (a script): python3 ros2_ws/drivirl.py bench online [--mode ...]

Replay (real I-80 data from $DRIVIRL_DATA) -> forecaster -> planner as real processes over DDS,
at 1x and 10x replay rate. Reads the planner's per-cycle /diagnostics and prints the
end-to-end planning latency in the running node (snapshot of the cycle received -> plan
published; forecast mode includes the forecaster), the same from the replay's publish of that
snapshot (its DDS source timestamp: includes the delivery to the planner), its parts (forecast
wait: snapshot received -> its forecast received; wake: last input received -> planning started
in the planner's main thread; compute: scene + plan, wall and CPU time; publish: checks + plan
message), median / p95, and the deadline misses (a plan published after the sim time of the
next cycle had arrived). Forecast mode also reads the forecaster's per-forecast /diagnostics:
compute (the IDM + MOBIL forecast, scene to message), its in-node latency (/traffic callback ->
/forecast published) and the /traffic delivery (replay publish -> callback). The load average
is printed beside the figures: on a shared machine they are only comparable at similar load;
CPU times are what the wall times are on an idle machine.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray

from drivirl_nodes.core.reward import save_weights
from drivirl_nodes.pipeline import (
    datasets,
    online,
    sources,
)
from drivirl_nodes.ros import launch
from drivirl_nodes.ros.nodes import common


def run_once(src_path: str, ego: int, weights_dir: str, rate: float, duration_s: float,
             mode: str, node) -> tuple[list[dict], list[dict]]:
    rows: list[dict] = []
    fc_rows: list[dict] = []

    def on_diag(msg):
        for s in msg.status:
            if s.name == f"drivirl_planner: cycle ego {ego}":
                rows.append({k.key: k.value for k in s.values})
            elif s.name == f"drivirl_forecaster: forecast ego {ego}":
                fc_rows.append({k.key: k.value for k in s.values})
    sub = node.create_subscription(DiagnosticArray, common.TOPIC_DIAGNOSTICS, on_diag, common.stream_qos())
    procs = [launch.start("planner", {"ego_ids": [ego], "environment_mode": mode,
                                      "weights_dir": weights_dir}, quiet=True,
                          stderr=subprocess.DEVNULL)]
    if mode == "forecast":
        procs.append(launch.start("forecaster", {"ego_ids": [ego]}, quiet=True, stderr=subprocess.DEVNULL))
    try:
        time.sleep(3.0)
        rep = launch.start("replay", {"source": src_path, "rate": rate, "duration_s": duration_s,
                                      "wait_for_subscribers": len(procs), "markers_hz": 2.0},
                           quiet=True, stderr=subprocess.DEVNULL)
        rep.wait(timeout=duration_s / rate + 120)
        time.sleep(2.0)
    finally:
        launch.stop(procs)
        node.destroy_subscription(sub)
    return rows, fc_rows


def _stats(values: list[float]) -> str:
    v = np.asarray(values, float)
    return f"median {np.median(v):.1f} ms, p95 {np.percentile(v, 95):.1f} ms"


def _print_part(label: str, values: list[str]) -> None:
    """One latency part, from the cycles that report it (none: not printed)."""
    v = np.asarray([float(x) for x in values])
    if np.isfinite(v).any():
        print(f"  {label:<18} {_stats(v[np.isfinite(v)])}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=("forecast", "log_replay"), default="forecast")
    ap.add_argument("--ego", type=int, default=54)
    ap.add_argument("--duration-1x", type=float, default=20.0, help="replayed seconds at 1x")
    ap.add_argument("--rates", type=float, nargs="+", default=[1.0, 10.0])
    args = ap.parse_args()
    root = datasets.data_dir()
    if root is None:
        sys.exit("set DRIVIRL_DATA to the shared NGSIM directory")
    src_path = str(datasets.i80_file(root))
    src = sources.load_source(src_path)
    wdir = tempfile.mkdtemp(prefix="drivirl_bench_online_")
    save_weights(online.fit_quick_weights(src.tracks, src.road, args.ego, max_scenes=10), Path(wdir) / f"{args.ego}.yaml")
    rclpy.init()
    node = rclpy.create_node("drivirl_bench_online")
    ex = rclpy.executors.SingleThreadedExecutor()
    ex.add_node(node)
    def spin() -> None:
        try:
            ex.spin()
        except Exception:
            pass
    th = threading.Thread(target=spin, daemon=True)
    th.start()
    print(f"I-80 ego {args.ego}, mode {args.mode}, planning period 1 s")
    try:
        for rate in args.rates:
            dur = args.duration_1x if rate <= 1.0 else 0.0
            load0 = os.getloadavg()[0]
            rows, fc_rows = run_once(src_path, args.ego, wdir, rate, dur, args.mode, node)
            load = f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f} (1 min, 2 cores)"
            if not rows:
                print(f"rate {rate:g}x: no cycles received ({load})")
                continue
            miss = sum(r["deadline_missed"] == "true" for r in rows)
            print(f"rate {rate:4g}x: {len(rows)} cycles ({load})\n"
                  f"  end-to-end latency {_stats([float(r['latency_ms']) for r in rows])}\n"
                  f"  planner compute    {_stats([float(r['compute_ms']) for r in rows])}")
            first = rows[0]
            print(f"  first cycle        latency {float(first['latency_ms']):.1f} ms, compute "
                  f"{float(first['compute_ms']):.1f} ms (CPU "
                  f"{float(first.get('compute_cpu_ms', 'nan')):.1f} ms): the planner's first "
                  "plan against the medians")
            for key, label in (("latency_from_sent_ms", "from replay publish"),
                               ("forecast_wait_ms", "forecast wait"), ("wake_ms", "wake"),
                               ("compute_cpu_ms", "compute (CPU)"),
                               ("publish_ms", "publish")):
                _print_part(label, [r.get(key, "nan") for r in rows])
            if fc_rows:
                print(f"  forecaster: {len(fc_rows)} forecasts of "
                      f"{np.median([int(r['vehicles']) for r in fc_rows]):.0f} vehicles (median); "
                      f"compute {_stats([float(r['compute_ms']) for r in fc_rows])} (CPU "
                      f"{_stats([float(r['compute_cpu_ms']) for r in fc_rows])}); in-node "
                      f"latency {_stats([float(r['latency_ms']) for r in fc_rows])}")
                _print_part("forecaster /traffic delivery",
                            [r.get("rx_delay_ms", "nan") for r in fc_rows])
            print(f"  deadline misses {miss} (budget {1000.0 / rate:.0f} ms wall) -> "
                  f"{'keeps up' if miss == 0 else 'does NOT keep up'}")
            for r in rows:                       # what each missed cycle spent its time on
                if r["deadline_missed"] == "true":
                    print("    missed: frame0 {frame0}, sim time at publish {sim_time_s} s, "
                          "latency {latency_ms} ms (forecast wait {fw}, wake {wake}, compute "
                          "{compute_ms}, CPU {cpu}, publish {pub}; from replay publish "
                          "{sent})".format(fw=r.get("forecast_wait_ms"), wake=r.get("wake_ms"),
                                           cpu=r.get("compute_cpu_ms"),
                                           pub=r.get("publish_ms"),
                                           sent=r.get("latency_from_sent_ms"), **r))
    finally:
        ex.shutdown(timeout_sec=1.0)
        th.join(timeout=2.0)
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
