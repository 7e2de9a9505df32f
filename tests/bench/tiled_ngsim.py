#!/usr/bin/env python3
"""A full-period-sized raw NGSIM file built at benchmark time from the real I-80 minute.

The only real I-80 rows we hold are one minute at 2 Hz (4,259 rows, ~35 vehicles/frame). A real
15-minute NGSIM period at 10 Hz has ~1.2 M rows and ~130 vehicles/frame; benchmarks that must
show behaviour at that density build this file:

- the minute is resampled to 10 Hz by linear interpolation between consecutive 0.5 s samples of
  each vehicle (positions, speeds, headways; integer columns from the earlier sample);
- it is tiled in time: tile j shifts Global_Time by j * 60 s and Frame_ID by j * 600 (the
  source's last instant, at +60.0 s, is dropped: the next tile starts there);
- it is tiled in space: copy k shifts Local_X (and Global_X) by k * 96 ft (8 x 12 ft, wider than
  the I-80 section's 7 lanes, which span Local_X 1.9-86.4 ft) and Lane_ID by k * 7, so copies
  never overlap physically. ``config/roads/i-80.yaml`` only has lanes 1-7, so a road description
  with the ``copies`` x 7 shifted lanes is written next to the file (``TiledInfo.road_path``);
  replay and train take it as ``location``;
- Vehicle_IDs are unique per (tile, copy): the minute's ids are renumbered densely (1..U in
  id order, U = its vehicle count, a few hundred; ``Preceding``/``Following`` alike, 0 when the
  vehicle is not in the minute) and block (j, k) adds (j * copies + k) * (U + 1), so every id
  stays within the NGSIM reader's plausible range (< 100,000 = ``core.tracks.PASS_ID_OFFSET``);
  the raw I-80 ids (up to 3,355) times 60 blocks would not.

Output: 18 NGSIM columns in NGSIM order, feet, Global_Time in ms, comma separated, no header,
to a cache path (``ros2_ws/.cache/bench/``), never committed. Rebuilt only when missing.
Run: ``python3 ros2_ws/drivirl.py bench ...`` imports it; ``python tiled_ngsim.py [out]``.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from drivirl_nodes.core.ngsim import STANDARD_COLUMNS
from drivirl_nodes.core.tracks import PASS_ID_OFFSET
from drivirl_nodes.paths import CACHE_DIR, CONFIG_DIR
from drivirl_nodes.pipeline import datasets

TILE_S = 60.0            # s of time shift per tile (the I-80 minute spans 59.5 s)
COPY_SHIFT_FT = 96.0     # lateral shift per spatial copy, ft
LANES_PER_COPY = 7       # I-80 lanes 1-7
FT_TO_M = 0.3048
_LINEAR = ("Local_X", "Local_Y", "Global_X", "Global_Y", "v_Vel", "v_Acc", "Space_Headway",
           "Time_Headway")


@dataclass(frozen=True)
class TiledInfo:
    """What was built: the file, its road description and its size."""

    path: Path
    road_path: Path
    rows: int
    frames: int
    vehicles: int
    vehicles_per_frame: float
    duration_s: float


def _resample_10hz(raw: pd.DataFrame) -> pd.DataFrame:
    """Each vehicle's 0.5 s samples -> 0.1 s samples (linear between consecutive samples)."""
    raw = raw.sort_values(["Vehicle_ID", "Global_Time"], kind="stable").reset_index(drop=True)
    vid = raw["Vehicle_ID"].to_numpy()
    t = raw["Global_Time"].to_numpy(np.int64)
    nxt_same = np.zeros(len(raw), bool)
    nxt_same[:-1] = (vid[1:] == vid[:-1]) & (t[1:] - t[:-1] == 500)
    steps = np.where(nxt_same, 5, 1)               # a sample followed by a 0.5 s step -> 5 rows
    base = np.repeat(np.arange(len(raw)), steps)
    k = np.arange(len(base)) - np.repeat(np.cumsum(steps) - steps, steps)
    frac = k / 5.0
    out = raw.iloc[base].reset_index(drop=True)
    nb = np.minimum(base + 1, len(raw) - 1)
    for col in _LINEAR:
        a = raw[col].to_numpy(float)
        out[col] = a[base] + (a[nb] - a[base]) * frac
    out["Global_Time"] = t[base] + 100 * k
    return out


def _road_yaml(copies: int) -> dict:
    """The I-80 road with ``copies`` laterally shifted sets of its lanes."""
    with open(CONFIG_DIR / "roads" / "i-80.yaml") as fh:
        base = yaml.safe_load(fh)
    lanes = []
    for c in range(copies):
        for ln in base["lanes"]:
            lanes.append({**ln, "id": int(ln["id"]) + c * LANES_PER_COPY,
                          "y_centre_m": round(float(ln["y_centre_m"])
                                              - c * COPY_SHIFT_FT * FT_TO_M, 4)})
    return {"name": "i-80", "length_m": base["length_m"], "lanes": lanes}


def build_tiled_file(out_path: str | Path | None = None, *, minutes: int = 15, copies: int = 4,
                     seed: int = 0) -> TiledInfo:
    """Build (or reuse) the tiled file. ``seed`` 0 keeps the copies in lock step; another seed
    gives each spatial copy its own time phase (0-4.5 s, in 0.5 s steps) so they are not."""
    root = datasets.data_dir()
    if root is None or not datasets.i80_file(root).exists():
        raise FileNotFoundError("set DRIVIRL_DATA to the directory holding "
                                f"{datasets.I80_FILE}")
    out = Path(out_path) if out_path else (
        CACHE_DIR / "bench" / f"i80_tiled_v2_{minutes}min_{copies}x_seed{seed}.csv")
    road_path = out.with_name(out.stem + ".road.yaml")
    raw = pd.read_csv(datasets.i80_file(root), header=None, names=list(STANDARD_COLUMNS))
    t0 = int(raw["Global_Time"].min())
    f0 = int(raw["Frame_ID"].min())
    ids = np.unique(raw["Vehicle_ID"].to_numpy(np.int64))
    span = int(ids.size) + 1                      # Vehicle_ID block per (tile, copy)
    if minutes * copies * span >= PASS_ID_OFFSET:
        raise ValueError("too many tiles for unique Vehicle_IDs below PASS_ID_OFFSET")
    dense = {int(v): i + 1 for i, v in enumerate(ids)}
    for col in ("Vehicle_ID", "Preceding", "Following"):
        raw[col] = [dense.get(int(v), 0) for v in raw[col]]
    ten = _resample_10hz(raw)
    ten = ten[ten["Global_Time"] < t0 + int(TILE_S * 1000)]  # the next tile starts there
    phases = np.random.default_rng(seed).integers(0, 10, size=copies) * 500 if seed else \
        np.zeros(copies, np.int64)
    if not (out.exists() and road_path.exists()):
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".part")
        with open(tmp, "w") as fh:
            for j in range(minutes):
                for c in range(copies):
                    d = ten.copy()
                    d["Global_Time"] = d["Global_Time"] + j * int(TILE_S * 1000) + int(phases[c])
                    d["Frame_ID"] = f0 + (d["Global_Time"] - t0) // 100
                    d["Vehicle_ID"] = d["Vehicle_ID"] + (j * copies + c) * span
                    for col in ("Preceding", "Following"):
                        d[col] = np.where(d[col] > 0, d[col] + (j * copies + c) * span, 0)
                    d["Local_X"] = d["Local_X"] + c * COPY_SHIFT_FT
                    d["Global_X"] = d["Global_X"] + c * COPY_SHIFT_FT
                    d["Lane_ID"] = d["Lane_ID"] + c * LANES_PER_COPY
                    d["Total_Frames"] = d.groupby("Vehicle_ID")["Vehicle_ID"].transform("size")
                    d.to_csv(fh, header=False, index=False, float_format="%.6f")
        tmp.replace(out)
        with open(road_path, "w") as fh:
            fh.write("# I-80 with laterally shifted lane copies (tests/bench/tiled_ngsim.py)\n")
            yaml.safe_dump(_road_yaml(copies), fh, sort_keys=False)
    rows = len(ten) * minutes * copies
    frames = int(ten["Global_Time"].nunique()) * minutes  # per tile; phases overlap in frames
    veh = int(ten["Vehicle_ID"].nunique()) * minutes * copies
    dur = minutes * TILE_S
    return TiledInfo(out, road_path, rows, frames, veh, rows / (dur * 10.0), dur)


if __name__ == "__main__":
    info = build_tiled_file(sys.argv[1] if len(sys.argv) > 1 else None)
    print(info)
