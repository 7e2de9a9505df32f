"""``safety.select_kernel`` (the selection compiled into the planner's scoring call; also what
``safety.select`` runs) allows the same candidates at the same tier as the rule's NumPy form
(``tests/reference/safety_select.py``), on random
flag sets with ties, zero and negative deficits, infinities and NaN deficits, with and without
the closed loop's tier 2 and a deficit tolerance."""
from __future__ import annotations

import numpy as np
import pytest

from drivirl_nodes.core.safety import FALLBACK_TIER, SafetyConfig, select, select_kernel
from tests.reference.safety_select import select_ref


def _case(rng: np.random.Generator, M: int) -> tuple[np.ndarray, ...]:
    p = rng.uniform(0.0, 0.9, 5)                   # how often each flag is set
    flags = [rng.random(M) < q for q in p]
    deficit = np.where(rng.random(M) < 0.7, rng.choice([0.0, -0.0, 0.5, 0.5, 1.25, 3.0, np.inf], M),
                       0.0)
    deficit = deficit + rng.choice([0.0, 0.25], M)
    deficit[rng.random(M) < 0.05] = np.nan
    return (*flags, deficit)


@pytest.mark.parametrize("judge", [True, False])
@pytest.mark.parametrize("tolerance", [0.0, 0.3])
def test_select_kernel_matches_select(judge: bool, tolerance: float) -> None:
    rng = np.random.default_rng(21)
    config = SafetyConfig(deficit_tolerance_m=tolerance, unavoidable_by_judge=judge)
    tiers = set()
    for trial in range(3000):
        M = int(rng.integers(1, 12))
        at_fault, offroad, merge, contact, blamed, deficit = _case(rng, M)
        want, want_tier = select_ref(at_fault, offroad, deficit, config, merge, contact, blamed)
        allowed = np.empty(M, np.bool_)
        tier = select_kernel(at_fault, offroad, deficit, merge, contact, blamed,
                             float(tolerance), judge, allowed)
        assert tier == want_tier, trial
        assert np.array_equal(allowed, want), trial
        sa = select(at_fault, offroad, deficit, config, merge, contact, blamed)
        assert sa.tier == want_tier and np.array_equal(sa.allowed, want), trial
        tiers.add(tier)
    # every tier the configuration allows was reached
    assert tiers == ({0, 1, 2, FALLBACK_TIER} if judge else {0, 1, FALLBACK_TIER})
