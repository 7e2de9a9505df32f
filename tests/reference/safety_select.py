"""The safety layer's selection by tier in NumPy (the rule as ``core.safety`` states it; the
product's one form is the compiled ``safety.select_kernel``, which ``safety.select`` calls):
the reference ``tests/core/test_safety_select_kernel.py`` checks it against."""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core.safety import FALLBACK_TIER, SafetyConfig


def select_ref(at_fault: np.ndarray, offroad: np.ndarray, deficit: np.ndarray,
               config: SafetyConfig, unsafe_merge: np.ndarray, contact: np.ndarray,
               blamed: np.ndarray) -> tuple[np.ndarray, int]:
    """(allowed, tier) in mode exclude."""
    kept = ~offroad & ~unsafe_merge
    hard = kept & ~at_fault
    safe = hard & (deficit <= 0.0)
    if (safe & ~contact).any():
        return safe & ~contact, 0
    if safe.any():
        return safe, 0
    for tier, ok in ((1, hard), (2, kept & ~blamed if config.unavoidable_by_judge else None)):
        if ok is not None and ok.any():
            best = float(deficit[ok].min())
            return ok & (deficit <= best + config.deficit_tolerance_m), tier
    return np.zeros(at_fault.size, bool), FALLBACK_TIER
