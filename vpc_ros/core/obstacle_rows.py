"""The obstacle constraint (10) at many circles: reach pruning and Jacobian rows formed on demand.

A scene may hold hundreds of circles (a scan-based sensor reports every cluster), most of
them nowhere near the robot's predicted path.  Two things keep their cost down:

- :func:`within_reach`: over the horizon, step k's arc of O_r is a chord of length at most
  max|v| T_s whose direction lies within the headings the omega_r bounds allow,
  [(k + 1/2) T_s omega_min, (k + 1/2) T_s omega_max] (robot frame at k, heading 0).  Summed
  over the steps, this bounds how far O_r can get towards each circle's centre (the support
  function of the reachable set in that direction, tabulated per 0.25 deg); a circle that stays beyond
  delta_s = d_s + r_o + r_r plus REACH_MARGIN for every plan inside the input bounds is
  planned without (the feasible set and the cost are unchanged).  The guard
  (core/safety.py) still checks every circle.
- :class:`ClearanceRows`: the derivatives of the clearances of the circles kept, as the
  rows (No Np, n) of the linearised constraint, without forming them: a row is
  unit(i, p)' d(xy_p)/dU, so ``rows @ d`` costs O(No Np) and only the rows that enter a
  QP are formed (``rows[mask]``).

Frames: circles [x, y, r] (m) and base positions in the robot frame at k.
"""

import functools

import numpy as np

REACH_MARGIN = 0.1   # m: a circle pruned by within_reach keeps at least this clearance


class Reach:
    """How near O_r can get to circles over the horizon, for one VPCSettings and T_s (s).

    The support bound h(alpha) of the reachable set in direction alpha (rad, robot frame at k)
    is tabulated once (per Np, T_s and bounds) over CELLS equal cells of alpha, each cell's
    value an upper bound over the cell (the chord directions widened by half a cell); a
    circle is then judged in O(1).
    """

    CELLS = 1440            # 0.25 deg

    def __init__(self, settings, delta_t):
        (v_lo, w_lo), (v_hi, w_hi) = settings.bounds.lower[:2], settings.bounds.upper[:2]
        self.settings = settings
        self.disc, self.support = _support(settings.prediction_horizon, float(delta_t), float(v_lo),
                                           float(v_hi), float(w_lo), float(w_hi), self.CELLS)

    def mask(self, obstacles):
        """Mask (No,) of the circles (No, 3) some plan within the input bounds can bring near.

        False when |c_i| - h(angle of c_i) - (d_s + r_o + r_r) > REACH_MARGIN (m).
        """
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        st = self.settings
        distance = np.hypot(obstacles[:, 0], obstacles[:, 1])
        spare = distance - (st.safety_distance + st.robot_radius + obstacles[:, 2]) - REACH_MARGIN
        near = spare <= self.disc                           # the disc bound first
        candidates = np.flatnonzero(near)
        if candidates.size:
            angle = np.arctan2(obstacles[candidates, 1], obstacles[candidates, 0])
            cell = np.clip(((angle + np.pi) * (self.CELLS / (2.0 * np.pi))).astype(int), 0, self.CELLS - 1)
            near[candidates] = spare[candidates] <= self.support[cell]
        return near


@functools.lru_cache(maxsize=16)
def _support(n_p, step, v_lo, v_hi, w_lo, w_hi, cells):
    """(disc bound m, support bound (cells,) m) of Reach for Np, T_s (s) and the v, omega_r bounds."""
    forward, backward = max(v_hi, 0.0) * step, max(-v_lo, 0.0) * step   # m per step
    width = 2.0 * np.pi / cells
    # chord directions of step k: centre mid_k, half-width half_k (rad), widened by half a cell
    k = np.arange(n_p) + 0.5
    mid = 0.5 * k * step * (w_lo + w_hi)
    half = 0.5 * k * step * (w_hi - w_lo) + 0.5 * width
    centres = (-np.pi + width * (np.arange(cells) + 0.5))[:, None]

    def best_cos(direction):
        """Upper bound over the cell of max over the chord directions of cos(phi - direction)."""
        off = np.abs((direction - mid + np.pi) % (2.0 * np.pi) - np.pi)
        return np.where(off <= half, 1.0, np.cos(np.maximum(off - half, 0.0)))

    toward = forward * np.maximum(best_cos(centres), 0.0)
    if backward > 0.0:                                      # v < 0 moves against the chord direction
        toward = np.maximum(toward, backward * np.maximum(best_cos(centres + np.pi), 0.0))
    support = toward.sum(axis=1)
    support.flags.writeable = False
    return n_p * max(forward, backward), support


def within_reach(obstacles, settings, delta_t, reach=None):
    """Reach(settings, delta_t).mask(obstacles): the circles a plan within the bounds can bring near.

    ``reach``: that Reach when already made (it is tabulated once per settings).
    """
    return (reach or Reach(settings, delta_t)).mask(obstacles)


COMPILED_FROM = 4096   # (circle, step) pairs from which the compiled pass (clearance_kernel) is used


@functools.cache
def _kernel():
    """clearance_kernel, imported on first use: scenes with few circles never load it."""
    from vpc_ros.core import clearance_kernel
    return clearance_kernel


def clearances(xy, circles, delta_s, units=False):
    """(clearance, ux, uy) (No, Np) m of the predicted O_r xy (Np, 2) to circles (No, 3), delta_s (No,).

    clearance = |O_r(p) - c_i| - delta_s_i; ux, uy: the unit vector from c_i to O_r(p) (with
    ``units``; else None).  Compiled from COMPILED_FROM pairs on, the same values to the bit.
    """
    xy, circles = np.asarray(xy, dtype=float), np.asarray(circles, dtype=float)
    if circles.shape[0] * xy.shape[0] >= COMPILED_FROM:
        clearance, ux, uy = _kernel().clearances(np.ascontiguousarray(xy), np.ascontiguousarray(circles),
                                                 np.ascontiguousarray(delta_s, dtype=float), bool(units))
        return (clearance, ux, uy) if units else (clearance, None, None)
    dx = xy[:, 0] - circles[:, 0, None]
    dy = xy[:, 1] - circles[:, 1, None]
    dist = np.sqrt(dx * dx + dy * dy)
    clearance = dist - np.asarray(delta_s, dtype=float)[:, None]
    if not units:
        return clearance, None, None
    inverse = 1.0 / np.maximum(dist, 1e-12)
    return clearance, dx * inverse, dy * inverse


class ClearanceRows:
    """d clearance / dU of eq. (10) as rows (No Np, n) over the n = n_u Nc free inputs, formed lazily.

    ux, uy (No, Np): the unit vector from each centre to the predicted O_r (robot frame at
    k); d_xy (Np, 2, n): d(x_r, y_r)_p / dU (m per input unit).  Row i Np + p is
    [ux, uy][i, p] d_xy[p]: the change of circle i's clearance at step p (m).
    """

    def __init__(self, ux, uy, d_xy):
        self.ux, self.uy, self.d_xy = ux, uy, d_xy
        self.shape = (ux.size, d_xy.shape[2])

    def __len__(self):
        return self.shape[0]

    def __matmul__(self, d):
        """rows @ d (No Np,) m for a step d (n,) of the free inputs."""
        moved = self.d_xy @ d                                     # (Np, 2)
        if self.ux.size >= COMPILED_FROM:
            return _kernel().along(self.ux, self.uy, np.ascontiguousarray(moved))
        return (self.ux * moved[:, 0] + self.uy * moved[:, 1]).reshape(-1)

    def __getitem__(self, mask):
        """The rows selected by a boolean mask (No Np,) or by indices, formed: (m, n)."""
        index = np.flatnonzero(mask) if np.asarray(mask).dtype == bool else np.asarray(mask)
        obstacle, step = np.divmod(index, self.ux.shape[1])
        d_xy = self.d_xy[step]
        return self.ux[obstacle, step, None] * d_xy[:, 0] + self.uy[obstacle, step, None] * d_xy[:, 1]

    def __array__(self, dtype=None, copy=None):
        """Every row, formed (No Np, n): numpy sees the rows as the dense matrix."""
        return self.dense().reshape(self.shape).astype(dtype or float, copy=False)

    def dense(self):
        """Every row, formed: (No, Np, n)."""
        return self.ux[..., None] * self.d_xy[:, 0] + self.uy[..., None] * self.d_xy[:, 1]
