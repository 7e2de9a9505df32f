"""Compiled candidate polynomials (docs/method.md §5.4): the longitudinal quartic, the lateral
quintic and their samples on the time grid, for every candidate at once."""
from __future__ import annotations

from numba import njit

from . import numba_cache  # noqa: F401  (first: where the compiled kernels are cached)


@njit(cache=True, inline="always")
def quartic(x0, vx0, ax0, vxe, axe, T, out):
    """Coefficients (5,) into out of x(t) with x(0)=x0, x'(0)=vx0, x''(0)=ax0, x'(T)=vxe,
    x''(T)=axe (free end position; the 2x2 end system in closed form, dv and da the end speed
    and acceleration the head does not reach)."""
    dv = vxe - vx0 - ax0 * T
    da = axe - ax0
    out[0], out[1], out[2] = x0, vx0, ax0 / 2.0
    out[3] = (3.0 * dv - T * da) / (3.0 * T * T)
    out[4] = (T * da - 2.0 * dv) / (4.0 * T * T * T)


@njit(cache=True, inline="always")
def quintic(y0, vy0, ay0, ye, vye, aye, T, out):
    """Coefficients (6,) into out of y(t) matching position, velocity and acceleration at 0
    and T (the 3x3 end system in closed form on the end residuals of the head)."""
    c2 = ay0 / 2.0
    dp = ye - (y0 + vy0 * T + c2 * T * T)
    dv = (vye - (vy0 + 2.0 * c2 * T)) * T
    da = (aye - 2.0 * c2) * T * T
    T3 = T * T * T
    out[0], out[1], out[2] = y0, vy0, c2
    out[3] = (10.0 * dp - 4.0 * dv + 0.5 * da) / T3
    out[4] = (-15.0 * dp + 7.0 * dv - da) / (T3 * T)
    out[5] = (6.0 * dp - 3.0 * dv + 0.5 * da) / (T3 * T * T)


@njit(cache=True, nogil=True)
def quartics(x0, vx0, ax0, vxe, axe, T, out):
    """quartic of every row: arguments (M,), out (M, 5)."""
    for m in range(out.shape[0]):
        quartic(x0[m], vx0[m], ax0[m], vxe[m], axe[m], T[m], out[m])


@njit(cache=True, nogil=True)
def quintics(y0, vy0, ay0, ye, vye, aye, T, out):
    """quintic of every row: arguments (M,), out (M, 6)."""
    for m in range(out.shape[0]):
        quintic(y0[m], vy0[m], ay0[m], ye[m], vye[m], aye[m], T[m], out[m])


@njit(cache=True, inline="always")
def horner(c, t, out, m):
    """Value, first and second derivative of the polynomial c (ascending powers) at the times
    t into out[0, m], out[1, m], out[2, m] (S+1,)."""
    n = c.shape[0]
    for k in range(t.shape[0]):
        tk = t[k]
        p, dp, ddp = c[n - 1], 0.0, 0.0
        for j in range(n - 2, -1, -1):
            ddp = ddp * tk + 2.0 * dp
            dp = dp * tk + p
            p = p * tk + c[j]
        out[0, m, k], out[1, m, k], out[2, m, k] = p, dp, ddp


@njit(cache=True, nogil=True)
def candidate_polynomials(start, ends, T, target_vx, target_y, t, cx, cy, px, py):
    """Every candidate's reference from the ego's start (6,) x, vx, ax, y, vy, ay and the end
    derivatives ends (3,) a_xe, v_ye, a_ye to its target speed and lateral target (M,) at the
    horizon T: coefficients cx (M, 5), cy (M, 6) and the samples at t (S+1,) of x, vx, ax into
    px (3, M, S+1) and y, vy, ay into py."""
    for m in range(target_vx.shape[0]):
        quartic(start[0], start[1], start[2], target_vx[m], ends[0], T, cx[m])
        quintic(start[3], start[4], start[5], target_y[m], ends[1], ends[2], T, cy[m])
        horner(cx[m], t, px, m)
        horner(cy[m], t, py, m)
