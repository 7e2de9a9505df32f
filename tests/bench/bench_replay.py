#!/usr/bin/env python3
"""Benchmark: replay throughput with the recorder attached, and the fraction of messages that
reached the bag (recorder counts: lost, duplicated). Run: python3 ros2_ws/drivirl.py bench replay [--rates 1 20 0] [--duration 60]

Sources: the synthetic default (full multi-lane US-101 traffic) and, when $DRIVIRL_DATA is set,
the real I-80 window. Rate 0 = as fast as the recorder writes.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import tempfile
import time
from pathlib import Path

from drivirl_nodes.io import bagio
from drivirl_nodes.pipeline import datasets, sources
from drivirl_nodes.ros import launch


def run_once(source: str, rate: float, duration: float, tmp: Path, name: str) -> dict:
    rec = launch.start("recorder", {"bag_name": name, "bags_dir": str(tmp)}, quiet=True)
    t0 = time.monotonic()
    rep = subprocess.run(launch.node_command("replay", {
        "source": source, "rate": rate, "duration_s": duration, "wait_for_subscribers": 1,
        "markers_hz": 10.0, "progress_period_s": 1e9}), capture_output=True, text=True)
    wall = time.monotonic() - t0
    launch.stop([rec])
    m = re.search(r"replaying .*?; (\d+) frames, (\d+) vehicles, ([\d.]+) s", rep.stderr)
    fin = re.search(r"replay finished: (\d+) snapshots", rep.stderr)
    start = re.search(r"\[(\d+\.\d+)\] \[drivirl_replay\]: streaming started", rep.stderr)
    end = re.search(r"\[(\d+\.\d+)\] \[drivirl_replay\]: streaming ended", rep.stderr)
    frames, sim_s = int(m.group(1)), float(m.group(3))
    play_s = float(end.group(1)) - float(start.group(1)) if start and end else wall
    traffic = bagio.read_traffic(tmp / name)
    snaps = traffic.snapshots
    rows = sum(len(s.id) for s in snaps)
    return {"frames": frames, "published": int(fin.group(1)), "in_bag": len(snaps),
            "lost": traffic.integrity.missing, "dup": traffic.integrity.duplicated,
            "fps": frames / play_s, "x_real": sim_s / play_s, "vehicles_per_frame": rows / max(len(snaps), 1)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rates", type=float, nargs="*", default=[1.0, 20.0, 0.0])
    ap.add_argument("--duration", type=float, default=60.0, help="s of traffic per run")
    a = ap.parse_args()
    srcs = [("synthetic US-101", "")]
    root = datasets.data_dir()
    if root is not None:
        srcs.append(("real I-80", str(datasets.i80_file(root))))
    sources.load_source(None)  # make sure the synthetic default is generated before timing
    print(f"machine: {os.cpu_count()} cores, "
          + next((ln.split(':', 1)[1].strip() for ln in open('/proc/cpuinfo') if 'model name' in ln), '?'))
    print(f"{'source':18s} {'rate':>6s} {'frames':>7s} {'veh/frame':>9s} {'frames/s':>9s} {'x real':>7s} {'in bag':>8s} "
          f"{'lost':>5s} {'dup':>4s}")
    with tempfile.TemporaryDirectory() as d:
        for label, src in srcs:
            for i, rate in enumerate(a.rates):
                r = run_once(src, rate, a.duration, Path(d), f"{len(label)}_{i}")
                print(f"{label:18s} {('max' if rate == 0 else f'{rate:g}x'):>6s} {r['frames']:7d} "
                      f"{r['vehicles_per_frame']:9.1f} {r['fps']:9.1f} {r['x_real']:7.1f} "
                      f"{r['in_bag'] / r['frames']:8.2%} {r['lost']:5d} {r['dup']:4d}",
                      flush=True)


if __name__ == "__main__":
    main()
