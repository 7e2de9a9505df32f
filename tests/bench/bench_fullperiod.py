#!/usr/bin/env python3
"""Benchmark: a full NGSIM period (~1.26 M rows, ~140 vehicles/frame, 15 min at 10 Hz) replayed
and recorded at rate 0 and 50x with nothing lost, then trained from end to end.

Run: DRIVIRL_DATA=... python3 ros2_ws/drivirl.py bench fullperiod [--rates 0 50] [--minutes 15]
     [--train-drivers 1 2 4 4001 4002 4004] [--no-train]

The file is built by ``tiled_ngsim.build_tiled_file`` from the real I-80 minute (cached under
ros2_ws/.cache/bench). Printed per rate: frames, vehicles/frame, streaming frames/s and x real
time, frames lost/duplicated (recorder counts and a recount of the bag), peak RSS of the
replay and of the recorder (VmHWM). Then ``drivirl.py train --data <file>`` records the file
again at rate 0 and trains the given drivers (the default: 3 of copy 0 and the same 3 of copy 1,
whose lanes exist only in the tiled road; all 4,620 vehicles would take hours on 2 cores).
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from drivirl_nodes.io import bagio
from drivirl_nodes.ros import launch
from tests.bench.tiled_ngsim import build_tiled_file

ROOT = Path(__file__).resolve().parents[2]


def peak_rss_mb(pid: int) -> float:
    """VmHWM (peak resident set) of a live process, MB; 0 when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def run_once(path: Path, road: Path, rate: float, tmp: Path, name: str) -> dict:
    rec = launch.start("recorder", {"bag_name": name, "bags_dir": str(tmp)}, quiet=True)
    t0 = time.monotonic()
    rep = subprocess.Popen(launch.node_command("replay", {
        "source": str(path), "location": str(road), "rate": rate, "wait_for_subscribers": 1,
        "markers_hz": 2.0, "progress_period_s": 1e9}), stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True)
    rss_rep = rss_rec = 0.0
    while rep.poll() is None:
        rss_rep = max(rss_rep, peak_rss_mb(rep.pid))
        rss_rec = max(rss_rec, peak_rss_mb(rec.pid))
        time.sleep(0.5)
    err = rep.stderr.read()
    wall = time.monotonic() - t0
    rss_rec = max(rss_rec, peak_rss_mb(rec.pid))
    launch.stop([rec])
    if rep.returncode != 0:
        raise SystemExit(f"replay failed (rc {rep.returncode}): {err.strip().splitlines()[-1:]}")
    m = re.search(r"; (\d+) frames, (\d+) vehicles, ([\d.]+) s", err)
    start = re.search(r"\[(\d+\.\d+)\] \[drivirl_replay\]: streaming started", err)
    end = re.search(r"\[(\d+\.\d+)\] \[drivirl_replay\]: recorder wrote every frame", err)
    frames, sim_s = int(m.group(1)), float(m.group(3))
    play_s = float(end.group(1)) - float(start.group(1)) if start and end else wall
    traffic = bagio.read_traffic(tmp / name)
    rows = sum(len(s.id) for s in traffic.snapshots)
    info = traffic.integrity
    return {"frames": frames, "in_bag": len(traffic.snapshots), "vpf": rows / max(frames, 1),
            "fps": frames / play_s, "x_real": sim_s / play_s, "lost": info.missing,
            "dup": info.duplicated, "published": info.published, "rss_rep": rss_rep,
            "rss_rec": rss_rec, "wall": wall, "bag_mb": sum(
                f.stat().st_size for f in (tmp / name).glob("*.mcap")) / 1e6}


def train_end_to_end(path: Path, road: Path, drivers: list[str], tmp: Path) -> None:
    cmd = [sys.executable, str(ROOT / "ros2_ws" / "start_training.py"), "--data", str(path),
           "--location", str(road), "--name", f"bench_fullperiod_{os.getpid()}",
           "--drivers", *drivers, "--variants", "proposed", "--report-modes",
           "--out", str(tmp / "weights"), "--no-progress"]
    t0 = time.monotonic()
    res = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.monotonic() - t0
    bag = ROOT / "bags" / f"bench_fullperiod_{os.getpid()}"
    for line in (res.stdout + res.stderr).splitlines():
        if line.startswith(("[drivirl]", "error:")):
            print("   ", line[:200])
    print(f"train --data (record at rate 0 + train {len(drivers)} drivers, clean mode): "
          f"rc {res.returncode}, {wall:.0f} s wall", flush=True)
    if bag.exists():
        shutil.rmtree(bag, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rates", type=float, nargs="*", default=[0.0, 50.0])
    ap.add_argument("--minutes", type=int, default=15)
    ap.add_argument("--copies", type=int, default=4)
    ap.add_argument("--train-drivers", nargs="*", default=["1", "2", "4", "4001", "4002", "4004"])
    ap.add_argument("--no-train", action="store_true")
    a = ap.parse_args()
    t0 = time.monotonic()
    info = build_tiled_file(minutes=a.minutes, copies=a.copies)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (shared)")
    print(f"tiled file: {info.path.name}: {info.rows} rows, {info.frames} frames, "
          f"{info.vehicles} vehicles, {info.vehicles_per_frame:.0f} vehicles/frame, "
          f"{info.duration_s:.0f} s ({time.monotonic() - t0:.0f} s to build or find)", flush=True)
    print(f"{'rate':>5s} {'frames':>7s} {'in bag':>7s} {'veh/fr':>6s} {'frames/s':>8s} "
          f"{'x real':>6s} {'lost':>5s} {'dup':>4s} {'bag MB':>7s} {'RSS replay':>10s} "
          f"{'RSS rec':>8s} {'wall s':>7s}")
    with tempfile.TemporaryDirectory() as d:
        for i, rate in enumerate(a.rates):
            r = run_once(info.path, info.road_path, rate, Path(d), f"full_{i}")
            print(f"{('max' if rate == 0 else f'{rate:g}x'):>5s} {r['frames']:7d} "
                  f"{r['in_bag']:7d} {r['vpf']:6.1f} {r['fps']:8.1f} {r['x_real']:6.1f} "
                  f"{r['lost']:5d} {r['dup']:4d} {r['bag_mb']:7.0f} {r['rss_rep']:8.0f}MB "
                  f"{r['rss_rec']:6.0f}MB {r['wall']:7.0f}", flush=True)
        if not a.no_train:
            train_end_to_end(info.path, info.road_path, a.train_drivers, Path(d))


if __name__ == "__main__":
    main()
