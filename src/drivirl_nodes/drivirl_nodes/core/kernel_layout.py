"""The data layout the compiled kernels share: the environment parameters as the kernels read
them, the row indices of the packed state arrays, and the status codes of a rollout.

The state crosses the kernels as a few packed 2-D arrays rather than many small ones (numba
updates a reference count per array per call), so every kernel module names rows by these
constants; they are compile-time constants to numba.
"""
from __future__ import annotations

from typing import NamedTuple

N_FEATURES = 8
RISK_MIN_SPEED_MPS = 1.0   # risks are 0 below this speed (method §10.2)
RISK_EPS = 1e-6


class KernelParams(NamedTuple):
    """The environment configuration as the kernel reads it (SI; see EnvironmentConfig)."""

    dt: float
    k_lateral: float
    heading_ref_max: float
    k_heading: float
    steer_max: float
    k_speed: float
    v_max: float
    v_min: float
    box_scale: float
    lane_margin: float
    reactive: bool
    v0_from_log: bool
    lateral_from_log: bool
    idm_a_max: float
    idm_b: float
    idm_tau: float
    idm_s0: float
    idm_delta: float
    idm_a_clip: float
    idm_floor: bool
    lookahead_min: float = 0.0    # > 0: lateral law atan(e_y / look-ahead), look-ahead >= this


# Row indices of the packed arrays.
C, W, X_START, X_END = 0, 1, 2, 3                       # lanes (4, L)
LX, LY, LV, LH, LC, LHW = 0, 1, 2, 3, 4, 5              # neighbour log (6, S+1, N)
X, Y, V, H, ACC, REC_ACC, V0, HOLD_C, HOLD_HW, BAND_C, BAND_HW = range(11)  # state (11, N)
PRESENT, OVERRIDDEN = 0, 1                              # flags (2, N) and NB (2, M, S+1, N)
GAP, V_LEAD = 0, 1                                      # leaders (2, N)
LENGTH, WIDTH, REACH = 0, 1, 2                          # neighbour sizes (3, N)
EGO_ROWS = 8     # E (8, M, S+1): x, y, v, h, a, steer, cos h, sin h (the controller's calls)
# WorldStart rows (10, N), the state rows they start: x, y, v, heading, accel, v0, hold, band
START_ROWS = (X, Y, V, H, ACC, V0, HOLD_C, HOLD_HW, BAND_C, BAND_HW)
CARRY_ROWS = (ACC, V0, HOLD_C, HOLD_HW, BAND_C, BAND_HW)   # carry (6, M, N)
# rollout_all's status: 0 ok, else what is non-finite (environment.rollout names it)
OK, BAD_X, BAD_Y, BAD_VX, BAD_VY, BAD_EGO, BAD_START = range(7)
