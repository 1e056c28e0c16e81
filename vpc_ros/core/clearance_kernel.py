"""The clearances of many circles over the horizon in one compiled pass (Numba).

The same operations, in the same order, as the numpy expressions of problem.py and
obstacle_rows.py (so the same values to the bit), without their temporaries: worth it from
some thousands of (circle, step) pairs.  Imported on first use (obstacle_rows), compiled once
per machine and then loaded from Numba's cache.  Frames: robot frame at k, metres.
"""

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model='numpy')


@numba.njit('Tuple((f8[:, ::1], f8[:, ::1], f8[:, ::1]))(f8[:, ::1], f8[:, ::1], f8[::1], b1)', **_JIT)
def clearances(xy, circles, delta_s, units):
    """(clearance, ux, uy), each (No, Np): |O_r(p) - c_i| - delta_s_i and the unit vectors.

    ux, uy: from c_i to O_r(p), with ``units`` (else empty (0, 0) arrays); xy (Np, 2) and
    circles (No, 3) [x, y, r] in the robot frame at k, delta_s (No,), m.
    """
    n_o, n_p = circles.shape[0], xy.shape[0]
    clearance = np.empty((n_o, n_p))
    ux = np.empty((n_o, n_p) if units else (0, 0))
    uy = np.empty((n_o, n_p) if units else (0, 0))
    for i in range(n_o):
        cx, cy, ds = circles[i, 0], circles[i, 1], delta_s[i]
        for p in range(n_p):
            dx, dy = xy[p, 0] - cx, xy[p, 1] - cy
            dist = np.sqrt(dx * dx + dy * dy)
            clearance[i, p] = dist - ds
            if units:
                inverse = 1.0 / max(dist, 1e-12)
                ux[i, p], uy[i, p] = dx * inverse, dy * inverse
    return clearance, ux, uy


@numba.njit('f8[::1](f8[:, ::1], f8[:, ::1], f8[:, ::1])', **_JIT)
def along(ux, uy, moved):
    """(No Np,) ux * moved[:, 0] + uy * moved[:, 1], row i Np + p: the clearance rows times a step."""
    n_o, n_p = ux.shape
    out = np.empty(n_o * n_p)
    for i in range(n_o):
        for p in range(n_p):
            out[i * n_p + p] = ux[i, p] * moved[p, 0] + uy[i, p] * moved[p, 1]
    return out
