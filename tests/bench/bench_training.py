"""Training benchmark (a script, not a test): python tests/bench/bench_training.py [--mode paper]

Per driver: buffer build (sample + roll out the candidates and the human polynomial for every
train/test scene, in each rollout kind: proposed, no_reactive, forecast) and the max-ent fits
(4 variants); then the general fit on the pooled buffers. Prints seconds per driver and the
total. Needs the real data ($DRIVIRL_DATA, default ../shared/data/ngsim).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]

from drivirl_nodes.pipeline import protocol as P  # noqa: E402
from drivirl_nodes.core.reward import RewardWeights  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=os.environ.get("DRIVIRL_DATA",
                                                     str(ROOT.parent / "shared" / "data" / "ngsim")))
    ap.add_argument("--mode", choices=("paper", "clean"), default="paper")
    ap.add_argument("--source", choices=("i80", "commonroad", "all"), default="i80")
    ap.add_argument("--drivers", type=int, default=5, help="number of drivers to time")
    a = ap.parse_args(argv)

    sources = P.load_sources(a.data, a.source)
    config = P.ProtocolConfig.paper() if a.mode == "paper" else P.ProtocolConfig.clean()
    ev, _ = P.eligible_drivers(sources, config)
    ev = ev[:a.drivers]
    print(f"mode {a.mode}, source {a.source}: timing {len(ev)} drivers")
    print(f"{'driver':<28} {'scenes':>6} {'buffers s':>10} {'fits s':>8} {'s/scene':>8}")
    t_all = time.perf_counter()
    pooled = {v: [] for v in P.VARIANTS}
    per_driver = []
    for si, vid in ev:
        tracks, road = sources[si]
        t0 = time.perf_counter()
        train, test = P.driver_split(tracks, road, vid, config)
        bufs = {}
        for kind in ("proposed", "no_reactive", "forecast"):
            tr = P.build_buffer(train, road, config, kind)
            bufs[kind] = (tr.select(P.valid_demos(tr, config)),
                          P.build_buffer(test, road, config, kind))
        t1 = time.perf_counter()
        for v in P.VARIANTS:
            tr = bufs[P.ROLLOUT_KIND[v]][0].select_features(P._variant_names(v))
            pooled[v].append(tr)
            if tr.n_scenes:
                w, _ = P.fit_maxent(tr, config.irl, driver_id=P.driver_key(tracks, vid))
                assert isinstance(w, RewardWeights)
        t2 = time.perf_counter()
        n = len(train) + len(test)
        per_driver.append(t2 - t0)
        print(f"{P.driver_key(tracks, vid):<28} {n:>6} {t1 - t0:>10.2f} {t2 - t1:>8.3f} "
              f"{(t1 - t0) / max(n, 1):>8.3f}")
    t3 = time.perf_counter()
    for v in P.VARIANTS:
        P.fit_general(pooled[v], config)
    t_gen = time.perf_counter() - t3
    total = time.perf_counter() - t_all
    print(f"per driver (buffers + fits): mean {np.mean(per_driver):.2f} s, "
          f"median {np.median(per_driver):.2f} s; general fits {t_gen:.2f} s; total {total:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
