"""Plan digests (a script, not a test): record the driving planner's outputs on real scenes on
one commit, check another against them bit for bit.

  python3 ros2_ws/drivirl.py bench plan_digests record OUT.pkl [N_COMMONROAD]
  python3 ros2_ws/drivirl.py bench plan_digests check OUT.pkl [N_COMMONROAD]

Needs $DRIVIRL_DATA. Per plan: the chosen index, the tier, a digest of the trajectory,
probabilities, allowed set, probability and desired speed, and a digest of every candidate
array. Closed-loop passes (12 longest I-80 egos, the 3 longest of each CommonRoad file: the
driving planner with the fitted general weights at a 0.5 s period, with hand weights and a
seeded draw, and the paper planner) and open-loop paper scenes (driving, CV prediction with
the driving sampling, the paper planner). About 11 000 plans with all 27 CommonRoad files, a
minute or two on a warm cache; "EQUAL" and exit 0 when every plan has the same bits.
"""
from __future__ import annotations

import hashlib
import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivirl_nodes.core.closed_loop import ClosedLoopConfig, Reference, simulate
from drivirl_nodes.core.commonroad import read_commonroad
from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.core.features import DRIVING_FEATURE_NAMES, FEATURE_NAMES
from drivirl_nodes.core.planner import DrivingConfig, plan
from drivirl_nodes.core.reward import RewardWeights, load_weights
from drivirl_nodes.core.road import load_road
from drivirl_nodes.core.sampler import SamplingConfig
from drivirl_nodes.core.scenes import drivers_with_scenes, extract_scenes
from drivirl_nodes.core.tracks import load_tracks
from drivirl_nodes.pipeline import datasets

EXT = RewardWeights("hand", DRIVING_FEATURE_NAMES,
                    np.array([5.6, -0.8, -8.0, 4.7, -2.6, 1.3, -10.0, -3.7, -4.4, -1.6, -2.4,
                              -8.1]),
                    np.array([680, 57, 72, 127, 17, 8, 1, 231, 379, 11, 254, 21], float))
FITTED = load_weights(Path(__file__).resolve().parents[1] / "core" / "fitted_general_extended.yaml",
                      DRIVING_FEATURE_NAMES)
PAPER = RewardWeights("hand8", FEATURE_NAMES, EXT.weights[:8].copy(),
                      EXT.feature_scales[:8].copy())

CAND = ("target_vx", "target_y", "lateral", "x", "y", "vx", "vy", "ax", "ay", "coeff_x",
        "coeff_y", "is_human")


def _update(h, a) -> None:
    a = np.ascontiguousarray(a)
    h.update(str(a.dtype).encode())
    h.update(a.tobytes())


def record_of(p) -> tuple:
    """(chosen, tier, digest of the outcome, digest of the candidates) of a Plan."""
    cands = hashlib.sha256()
    for n in CAND:
        cands.update(n.encode())
        _update(cands, getattr(p.candidates, n))
    out = hashlib.sha256()
    for a in (p.x_m, p.y_m, p.probabilities, p.allowed, np.float64(p.probability),
              np.float64(p.desired_speed_mps)):
        _update(out, a)
    return (p.chosen, p.tier, out.hexdigest(), cands.hexdigest())


@dataclass
class Rec:
    weights: RewardWeights
    driving: DrivingConfig
    out: list
    name: str = "rec"

    def reference(self, view, rng):
        cfg = view.config
        p = plan(view.scene, view.start, view.road, self.weights, cfg.sampling,
                 cfg.environment, self.driving, rng, view.v_start_mps, cfg.temperature,
                 cfg.selection == "sampled", view.desired_speed_mps, view.headway_s)
        self.out.append(record_of(p))
        return Reference(p.x_m, p.y_m, p.chosen, p.probability)


def sources():
    root = datasets.data_dir()
    t = load_tracks(datasets.i80_file(root))
    out = [("i80", t, load_road(t.location))]
    for f in datasets.commonroad_files(root)[:int(sys.argv[3]) if len(sys.argv) > 3 else 27]:
        tr, rd = read_commonroad(f)
        out.append((f.stem, tr, rd))
    return out


def egos_of(tracks, n):
    vids, first = np.unique(tracks.vehicle_id, return_index=True)
    counts = np.diff(np.append(first, len(tracks)))
    return [int(v) for v in vids[np.argsort(-counts, kind="stable")][:n]]


def run() -> dict:
    res = {}
    t0 = time.perf_counter()
    for name, tracks, road in sources():
        n_egos = 12 if name == "i80" else 3
        for ego in egos_of(tracks, n_egos):
            for label, (w, d, cfg) in {
                "driving_fitted": (FITTED, DrivingConfig(), ClosedLoopConfig(period_s=0.5)),
                "driving_ext_sampled": (EXT, DrivingConfig(), ClosedLoopConfig(
                    selection="sampled", seed=3)),
                "paper": (PAPER, DrivingConfig.paper(), ClosedLoopConfig()),
            }.items():
                drv = Rec(w, d, [])
                try:
                    simulate(tracks, road, ego, drv, cfg)
                except Exception as exc:   # an error is an outcome too
                    drv.out.append(("error", type(exc).__name__, str(exc)))
                res[(name, ego, label)] = drv.out
        # open-loop paper scenes of this source
        try:
            drivers = drivers_with_scenes(tracks, 1, mode="paper")[:20]
        except Exception:
            drivers = []
        k = 0
        for v in drivers:
            for s in extract_scenes(tracks, v, mode="paper")[:4]:
                for label, (w, d, sc, ec) in {
                    "ol_driving": (FITTED, DrivingConfig(), SamplingConfig(),
                                   EnvironmentConfig.driving()),
                    "ol_driving_cv": (EXT, DrivingConfig(prediction="constant_velocity"),
                                      SamplingConfig.driving(), EnvironmentConfig.driving()),
                    "ol_paper": (PAPER, DrivingConfig.paper(), SamplingConfig(),
                                 EnvironmentConfig()),
                }.items():
                    p = plan(s, None, road, w, sc, ec, d, np.random.default_rng(k),
                             float(s.ego_vx[0]))
                    res.setdefault((name, "open_loop", label), []).append(record_of(p))
                k += 1
        print(f"{name}: {sum(len(v) for v in res.values())} plans so far, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return res


def main():
    mode, path = sys.argv[1], sys.argv[2]
    res = run()
    n = sum(len(v) for v in res.values())
    tiers = {}
    for v in res.values():
        for r in v:
            tiers[r[1]] = tiers.get(r[1], 0) + 1
    print(f"{n} plans in {len(res)} runs; tiers {tiers}")
    if mode == "record":
        with open(path, "wb") as f:
            pickle.dump(res, f)
        return
    with open(path, "rb") as f:
        old = pickle.load(f)
    bad = [k for k in sorted(set(old) | set(res), key=str) if old.get(k) != res.get(k)]
    for k in bad:
        a, b = old.get(k) or [], res.get(k) or []
        i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
        print(f"DIFF {k}: plan {i} of {len(a)} recorded / {len(b)} now",
              a[i][:2] if i < len(a) else None, b[i][:2] if i < len(b) else None)
    print("EQUAL" if not bad else f"{len(bad)} runs differ")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
