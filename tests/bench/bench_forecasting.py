#!/usr/bin/env python3
"""Benchmark: IDM+MOBIL forecasting and the synthetic traffic generator (wall-clock figures,
moved out of the unit tests). Run: python3 ros2_ws/drivirl.py bench forecasting [--repeat 3]

Figures: a 5 s forecast of 120 vehicles on 5 lanes; scene_with_forecast per real I-80 window
(when $DRIVIRL_DATA is set); generate_traffic for 180 s of US-101 traffic.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from drivirl_nodes.core import synthetic
from drivirl_nodes.core.forecasting import forecast_idm_mobil, scene_with_forecast
from drivirl_nodes.core.idm import load_mobil
from drivirl_nodes.core.road import Lane, Road, load_road
from drivirl_nodes.pipeline import datasets

W = 3.6576


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def dense(repeat: int, setting: str) -> float:
    road = Road("bench", 3000.0, tuple(Lane(k + 1, -k * W, W, 0.0, 3000.0, "main")
                                      for k in range(5)))
    rng = np.random.default_rng(1)
    n = 120
    lane = rng.integers(0, 5, n)
    x = np.sort(rng.uniform(0, 2000, n))
    v = rng.uniform(8, 28, n)
    mobil = load_mobil(setting)
    return _best(lambda: forecast_idm_mobil(np.arange(n), x, -lane * W, v, np.full(n, 4.5),
                                            np.full(n, 1.8), road, v0=np.full(n, 28.0),
                                            mobil=mobil), repeat)


def real_scenes(repeat: int) -> tuple[int, float] | None:
    root = datasets.data_dir()
    if root is None:
        return None
    from drivirl_nodes.core.scenes import extract_scenes
    from drivirl_nodes.core.tracks import load_tracks
    tracks = load_tracks(datasets.i80_file(root))
    road = load_road("i-80")
    counts = sorted(((len(tracks.rows_of(v)), int(v)) for v in tracks.vehicle_ids()),
                    reverse=True)
    scenes = [s for _, v in counts[:6] for s in extract_scenes(tracks, road, v, mode="clean")]
    t = _best(lambda: [scene_with_forecast(s, road, model="idm_mobil") for s in scenes], repeat)
    return len(scenes), t / len(scenes)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    for setting in ("paper", "calibrated"):
        print(f"forecast 120 vehicles x 50 steps, MOBIL {setting}: "
              f"{dense(a.repeat, setting) * 1000:.0f} ms (best of {a.repeat})")
    r = real_scenes(a.repeat)
    if r:
        print(f"scene_with_forecast on {r[0]} real I-80 windows: {r[1] * 1000:.1f} ms per window")
    else:
        print("scene_with_forecast: DRIVIRL_DATA not set, skipped")
    t = _best(lambda: synthetic.generate_traffic(seed=0, duration_s=180.0), 1)
    print(f"generate_traffic(180 s, seed 0): {t:.2f} s")


if __name__ == "__main__":
    main()
