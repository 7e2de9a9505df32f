"""IRL fit benchmark (a script, not a test): python3 ros2_ws/drivirl.py bench irl_fit

Wall time of one max-ent fit on synthetic buffers of 300 scenes x 31 entries (the size of a
pooled general fit on the I-80 minute): the paper's 200 Adam epochs vs the exact L-BFGS fit,
and the shrunk (MAP) fit of a 5-scene driver. Goal: each fit in milliseconds (< 1 s).
"""
from __future__ import annotations

import sys
import time

from drivirl_nodes.core.irl import IRLConfig, Optimizer, Prior, fit_maxent
from tests.core.test_reward_irl import buffer_with_human, synthetic_scenes


def _best_of(fn, n: int = 5) -> float:
    best = float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> int:
    F, _, Fh, fde = synthetic_scenes(300, 30, seed=1)
    buf = buffer_with_human(F, Fh, fde)
    adam = _best_of(lambda: fit_maxent(buf, IRLConfig()))
    exact_cfg = IRLConfig(optimizer=Optimizer.LBFGS)
    w, _ = fit_maxent(buf, exact_cfg)
    exact = _best_of(lambda: fit_maxent(buf, exact_cfg))
    small = buf.select(range(5))
    prior = Prior(w.weights, 1.0)
    shrunk = _best_of(lambda: fit_maxent(small, exact_cfg, scales=w.feature_scales, prior=prior))
    print(f"300 scenes x 31 entries: Adam 200 epochs {adam * 1e3:.1f} ms; L-BFGS "
          f"{exact * 1e3:.1f} ms ({w.summary['iterations']} iterations, |grad| "
          f"{w.summary['gradient_norm']:.1e}); shrunk fit of 5 scenes {shrunk * 1e3:.1f} ms "
          f"(best of 5; machine load affects these)")
    ok = max(adam, exact, shrunk) < 1.0
    print("goal < 1 s per fit:", "met" if ok else "NOT met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
