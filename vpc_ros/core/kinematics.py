"""Kinematics of the differential-drive base and its pan platform (paper eqs. 2, 4).

Frames follow REP-103: world x forward / y left / z up, yaw counter-clockwise.
The robot state is ``[x_r, y_r, theta_r, theta_p]``: base position of O_r (m),
base heading (rad) and pan angle relative to the base (rad).  The input is
Q = ``[v, omega_r, omega_p]`` (m/s, rad/s, rad/s), held constant over one
sampling period ``delta_t`` (s).

With constant inputs the base follows an arc whose chord has length
``v * delta_t * sinc(a / 2)`` and direction ``theta_r + a / 2`` (a = omega_r *
delta_t).  That form is exact and continuous through omega_r = 0, unlike the
``v / omega_r`` form of the paper.
"""

import numpy as np


def sinc(u):
    """sin(u) / u, equal to 1 at u = 0 (u in radians, not numpy's pi-scaled sinc)."""
    return np.sinc(np.asarray(u) / np.pi)


def sinc_derivative(u):
    """d sinc(u) / du, continuous at u = 0 (series below |u| < 1e-4)."""
    u = np.asarray(u, dtype=float)
    small = np.abs(u) < 1e-4
    safe = np.where(small, 1.0, u)
    exact = (np.cos(safe) * safe - np.sin(safe)) / safe**2
    return np.where(small, -u / 3.0 + u**3 / 30.0, exact)


def robot_to_world(state, xy):
    """Points (..., 2) in the robot frame of ``state`` [x_r, y_r, theta_r, ...] to the world (m)."""
    c, s = np.cos(state[2]), np.sin(state[2])
    return np.asarray(xy, dtype=float) @ np.array([[c, s], [-s, c]]) + np.asarray(state[:2], dtype=float)


def step(state, q, delta_t):
    """Exact state after one period of constant input.

    state: (..., 4) [x_r, y_r, theta_r, theta_p]; q: (..., 3) [v, omega_r, omega_p].
    Returns the next state with the same shape.
    """
    state = np.asarray(state, dtype=float)
    q = np.asarray(q, dtype=float)
    v, w, wp = q[..., 0], q[..., 1], q[..., 2]
    a = w * delta_t
    chord = v * delta_t * sinc(a / 2.0)
    heading = state[..., 2] + a / 2.0
    out = np.empty(np.broadcast_shapes(state.shape, q.shape[:-1] + (4,)))
    out[..., 0] = state[..., 0] + chord * np.cos(heading)
    out[..., 1] = state[..., 1] + chord * np.sin(heading)
    out[..., 2] = state[..., 2] + a
    out[..., 3] = state[..., 3] + wp * delta_t
    return out


class Rollout:
    """Base and pan states over a horizon, with exact derivatives.

    Built from the initial state and the per-step inputs Q(0..Np-1) (shape
    (Np, 3)).  Attributes (p = 1..Np in rows 0..Np-1):

    - ``xy`` (Np, 2): base positions (m).
    - ``theta_r``, ``theta_p`` (Np,): base heading and pan angle (rad).
    - ``dxy_dq`` (Np, 2, Np, 3): d xy(p) / d Q(j), zero for j >= p.
    - ``dtheta`` (Np, Np): d theta_r(p) / d omega_r(j) = d theta_p(p) / d
      omega_p(j) = delta_t for j < p, else 0.
    """

    def __init__(self, state0, q, delta_t, derivatives=True):
        q = np.asarray(q, dtype=float)
        n = q.shape[0]
        v, w, wp = q[:, 0], q[:, 1], q[:, 2]
        x0, y0, th0, thp0 = (float(s) for s in state0)
        a = w * delta_t
        theta_before = th0 + np.concatenate(([0.0], np.cumsum(a)[:-1]))
        half_sinc = sinc(a / 2.0)
        chord = v * delta_t * half_sinc
        heading = theta_before + a / 2.0
        cos_h, sin_h = np.cos(heading), np.sin(heading)
        inc = np.stack((chord * cos_h, chord * sin_h), axis=1)
        self.xy = np.array([x0, y0]) + np.cumsum(inc, axis=0)
        self.theta_r = th0 + np.cumsum(a)
        self.theta_p = thp0 + np.cumsum(wp) * delta_t
        self.delta_t = delta_t
        if not derivatives:
            return
        # Row r holds step p = r + 1, which depends on Q(j) for j <= r.
        mask = np.tril(np.ones((n, n)))
        self.dtheta = delta_t * mask
        unit = np.stack((cos_h, sin_h), axis=1)
        perp = np.stack((-sin_h, cos_h), axis=1)
        dinc_dv = delta_t * half_sinc[:, None] * unit
        dinc_dw = (v * delta_t * delta_t / 2.0 * sinc_derivative(a / 2.0))[:, None] * unit \
            + (chord * delta_t / 2.0)[:, None] * perp
        # Turning at step j rotates every later chord: lever = xy(p) - xy(j + 1).
        lever = self.xy[:, None, :] - self.xy[None, :, :]  # (row of p, j, 2)
        lever_perp = np.stack((-lever[..., 1], lever[..., 0]), axis=-1)
        d = np.zeros((n, 2, n, 3))
        d[:, :, :, 0] = (mask[:, :, None] * dinc_dv[None, :, :]).transpose(0, 2, 1)
        dw = mask[:, :, None] * (dinc_dw[None, :, :] + delta_t * lever_perp)
        d[:, :, :, 1] = dw.transpose(0, 2, 1)
        self.dxy_dq = d
