#!/usr/bin/env python3
"""Benchmark: IDM+MOBIL forecasting, compiled vs the NumPy reference, and the synthetic traffic
generator (wall-clock figures, moved out of the unit tests).
Run: python3 ros2_ws/drivirl.py bench forecasting [--repeat 3]

Figures, each compiled (``core.forecasting``) beside the former NumPy version
(``tests/reference/forecasting_ref.py``) in the same run: the cold first call (compile or load
from numba's cache, in a fresh process); a 5 s forecast of 120 vehicles on 5 lanes; per real
I-80 window as the forecaster node runs it (neighbours + ego at constant velocity, when
$DRIVIRL_DATA is set); then generate_traffic for 180 s of US-101 traffic.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np

from drivirl_nodes.core import synthetic
from drivirl_nodes.core.forecasting import forecast_idm_mobil, warm_up
from drivirl_nodes.core.idm import load_mobil
from drivirl_nodes.core.road import Lane, Road, load_road
from drivirl_nodes.core.scenes import extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.pipeline import datasets
from tests.reference.forecasting_ref import forecast_idm_mobil_ref, forecast_inputs

W = 3.6576
IMPLS = (("compiled", forecast_idm_mobil), ("NumPy reference", forecast_idm_mobil_ref))


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def cold_start() -> str:
    """warm_up() in a fresh interpreter: the node start-up cost (numba cache load or compile)."""
    code = "from drivirl_nodes.core.forecasting import warm_up; print(warm_up())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600, env=dict(os.environ))
    return (out.stdout.strip() or out.stderr.strip().splitlines()[-1])


def dense(repeat: int, setting: str, fn) -> float:
    road = Road("bench", 3000.0, tuple(Lane(k + 1, -k * W, W, 0.0, 3000.0, "main")
                                      for k in range(5)))
    rng = np.random.default_rng(1)
    n = 120
    lane = rng.integers(0, 5, n)
    x = np.sort(rng.uniform(0, 2000, n))
    v = rng.uniform(8, 28, n)
    mobil = load_mobil(setting)
    return _best(lambda: fn(np.arange(n), x, -lane * W, v, np.full(n, 4.5), np.full(n, 1.8),
                            road, v0=np.full(n, 28.0), mobil=mobil), repeat)


def real_windows():
    """The forecaster node's inputs on real I-80 windows: neighbours within 50 m of the ego."""
    root = datasets.data_dir()
    if root is None:
        return None
    tracks = load_tracks(datasets.i80_file(root))
    road = load_road("i-80")
    counts = sorted(((len(tracks.rows_of(v)), int(v)) for v in tracks.vehicle_ids()),
                    reverse=True)
    scenes = [s for _, v in counts[:6] for s in extract_scenes(tracks, v, mode="clean")]
    return road, [forecast_inputs(s, 0) for s in scenes]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} (1 min) on {os.cpu_count()} cores")
    print(f"cold start (fresh process): {cold_start()}")
    print(warm_up())
    for setting in ("paper", "calibrated"):
        t = {name: dense(a.repeat, setting, fn) for name, fn in IMPLS}
        print(f"forecast 120 vehicles x 50 steps, MOBIL {setting}: compiled "
              f"{t['compiled'] * 1e3:.2f} ms, NumPy reference {t['NumPy reference'] * 1e3:.1f} ms"
              f" (x{t['NumPy reference'] / t['compiled']:.0f}; best of {a.repeat})")
    r = real_windows()
    if r:
        road, inputs = r
        n_veh = np.mean([len(args[0]) for args, _ in inputs])
        t = {name: _best(lambda fn=fn: [fn(*args, road, **kw) for args, kw in inputs], a.repeat)
             / len(inputs) for name, fn in IMPLS}
        print(f"per real I-80 window ({len(inputs)} windows, {n_veh:.1f} neighbours + ego on "
              f"average): compiled {t['compiled'] * 1e3:.3f} ms, NumPy reference "
              f"{t['NumPy reference'] * 1e3:.1f} ms (x{t['NumPy reference'] / t['compiled']:.0f})")
    else:
        print("real I-80 windows: DRIVIRL_DATA not set, skipped")
    t = _best(lambda: synthetic.generate_traffic(seed=0, duration_s=180.0), 1)
    print(f"generate_traffic(180 s, seed 0): {t:.2f} s")


if __name__ == "__main__":
    main()
