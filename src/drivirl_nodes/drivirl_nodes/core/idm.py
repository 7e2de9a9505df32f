"""Intelligent Driver Model (longitudinal) and MOBIL (lane change), vectorized over any shape.

One place for these models: the environment model's reactive neighbours, the IDM+MOBIL
baseline, the forecaster and the synthetic traffic generator all call these functions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters (SI). Defaults: the paper's environment model (Sec. IV-D)."""

    a_max: float = 5.0        # maximum acceleration [m/s^2]
    b: float = 3.0            # comfortable deceleration [m/s^2]
    tau: float = 1.0          # desired time gap [s]
    s0: float = 1.0           # minimum bumper-to-bumper gap [m]
    delta: float = 4.0        # free-road exponent
    a_clip: float = 5.0       # |output| is clipped to this [m/s^2]
    floor_dynamic_term: bool = True  # clamp s* >= s0 (the reference code does not: P13)


ENV_IDM = IDMParams()                                                   # paper, environment model
BASELINE_IDM = IDMParams(a_max=1.3, b=0.7, tau=1.2, s0=1.5, a_clip=5.0)  # paper, IDM+MOBIL baseline


def idm_desired_gap(v: np.ndarray, v_lead: np.ndarray, p: IDMParams) -> np.ndarray:
    """IDM desired gap s* [m] = s0 + v*tau + v*(v - v_lead) / (2 sqrt(a b))."""
    v = np.asarray(v, dtype=float)
    dyn = v * p.tau + v * (v - np.asarray(v_lead, dtype=float)) / (2.0 * np.sqrt(p.a_max * p.b))
    if p.floor_dynamic_term:
        dyn = np.maximum(dyn, 0.0)
    return p.s0 + dyn


def idm_acceleration(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, v_lead: np.ndarray,
                     p: IDMParams = ENV_IDM) -> np.ndarray:
    """IDM acceleration [m/s^2].

    v: own speed [m/s]; v0: desired speed [m/s]; gap: bumper-to-bumper gap to the leader [m]
    (np.inf where there is no leader); v_lead: leader speed [m/s] (ignored where gap is inf).
    """
    v = np.maximum(np.asarray(v, dtype=float), 0.0)
    v0 = np.maximum(np.asarray(v0, dtype=float), 0.1)
    gap = np.asarray(gap, dtype=float)
    free = p.a_max * (1.0 - (v / v0) ** p.delta)
    has_lead = np.isfinite(gap)
    s_star = idm_desired_gap(v, np.where(has_lead, v_lead, v), p)
    interact = np.where(has_lead, (s_star / np.maximum(gap, 0.01)) ** 2, 0.0)
    return np.clip(free - p.a_max * interact, -p.a_clip, p.a_clip)
