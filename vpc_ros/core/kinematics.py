"""Kinematics of the differential-drive base and its pan platform (paper eqs. 2, 4).

Frames follow REP-103: world x forward / y left / z up, yaw counter-clockwise.
The robot state is ``[x_r, y_r, theta_r, theta_p, theta_t]``: base position of
O_r (m), base heading (rad), pan angle relative to the base (rad) and tilt of
the optical axis below the horizontal (rad, positive towards the ground); the
4-value form ``[x_r, y_r, theta_r, theta_p]`` (no tilt joint, theta_t = 0) is
accepted wherever a state is.  The input is Q = ``[v, omega_r, omega_p]`` (m/s,
rad/s, rad/s), or ``[v, omega_r, omega_p, omega_t]`` when the tilt is driven
(n_u = 4), held constant over one sampling period ``delta_t`` (s).

With constant inputs the base follows an arc whose chord has length
``v * delta_t * sinc(a / 2)`` and direction ``theta_r + a / 2`` (a = omega_r *
delta_t).  That form is exact and continuous through omega_r = 0, unlike the
``v / omega_r`` form of the paper.
"""

import functools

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

    state: (..., 4) [x_r, y_r, theta_r, theta_p] or (..., 5) with theta_t; q: (..., 3)
    [v, omega_r, omega_p] or (..., 4) with omega_t (rad/s; omega_t = 0 when absent).
    Returns the next state with the state's length (5 when q has 4 values).
    """
    state = np.asarray(state, dtype=float)
    q = np.asarray(q, dtype=float)
    n_x = 5 if q.shape[-1] == 4 else state.shape[-1]
    if state.shape[-1] < n_x:
        state = np.concatenate((state, np.zeros(state.shape[:-1] + (1,))), axis=-1)
    v, w, wp = q[..., 0], q[..., 1], q[..., 2]
    a = w * delta_t
    chord = v * delta_t * sinc(a / 2.0)
    heading = state[..., 2] + a / 2.0
    out = np.empty(np.broadcast_shapes(state.shape, q.shape[:-1] + (n_x,)))
    out[..., 0] = state[..., 0] + chord * np.cos(heading)
    out[..., 1] = state[..., 1] + chord * np.sin(heading)
    out[..., 2] = state[..., 2] + a
    out[..., 3] = state[..., 3] + wp * delta_t
    if n_x == 5:
        out[..., 4] = state[..., 4] + (q[..., 3] * delta_t if q.shape[-1] == 4 else 0.0)
    return out


@functools.lru_cache(maxsize=16)
def _lower_ones(n):
    """(n, n) read-only: 1 where column <= row."""
    out = np.tri(n)
    out.flags.writeable = False
    return out


@functools.lru_cache(maxsize=64)
def _drive_structure(free_bytes, n):
    """(m, drives (n, m): 1 where U(i) drives step j, count (n, m): its steps j <= r), read-only."""
    free = np.frombuffer(free_bytes, dtype=np.int64)
    steps = np.diff(free)
    if free.shape != (n,) or free[0] != 0 or ((steps < 0) | (steps > 1)).any():
        raise ValueError(f'free must be a non-decreasing index from 0 over the {n} steps')
    m = int(free[-1]) + 1
    drives = (free[:, None] == np.arange(m)).astype(float)
    count = _lower_ones(n) @ drives
    for array in (drives, count):
        array.flags.writeable = False
    return m, drives, count


def hold_last(n_p, n_c):
    """Free-input index of each of the Np steps when the last of Nc inputs repeats (eq. 6)."""
    return np.minimum(np.arange(n_p), n_c - 1)


class Rollout:
    """Base, pan and tilt states over a horizon, with exact derivatives.

    Built from the initial state (4 or 5 values) and the per-step inputs Q(0..Np-1)
    (shape (Np, n_u), n_u = 3 or 4 with omega_t).  Derivatives are taken with respect
    to the free inputs U(0..m-1) that drive the steps, Q(j) = U(free[j]) with ``free`` a non-decreasing index
    from 0 (e.g. :func:`hold_last` for a control horizon, equal blocks for move
    blocking; default: one free input per step, d / d Q(j)).
    Attributes (p = 1..Np in rows 0..Np-1):

    - ``xy`` (Np, 2): base positions (m).
    - ``theta_r``, ``theta_p``, ``theta_t`` (Np,): base heading, pan and tilt angles (rad).
    - ``dxy_dq`` (Np, 2, m, n_u): d xy(p) / d U(i), zero when U(i) acts after p.
    - ``dtheta`` (Np, m): d theta_r(p) / d omega_r of U(i) = d theta_p(p) / d
      omega_p of U(i) = d theta_t(p) / d omega_t of U(i) (s): delta_t times the
      number of steps j < p driven by U(i).

    Cost O(Np m): the steps of one free input are summed with cumulative sums.
    """

    def __init__(self, state0, q, delta_t, derivatives=True, free=None):
        q = np.asarray(q, dtype=float)
        n, n_u = q.shape
        v, w, wp = q[:, 0], q[:, 1], q[:, 2]
        x0, y0, th0, thp0 = (float(s) for s in state0[:4])
        tht0 = float(state0[4]) if len(state0) > 4 else 0.0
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
        self.theta_t = (tht0 + np.cumsum(q[:, 3]) * delta_t) if n_u == 4 else np.full(n, tht0)
        self.delta_t = delta_t
        if not derivatives:
            return
        free = np.arange(n) if free is None else np.asarray(free)
        m, drives, count = _drive_structure(free.astype(np.int64).tobytes(), n)   # U(i) drives j
        # Step j's chord depends on its own inputs (dinc_*); turning at step j also rotates
        # every later chord j+1..r about xy(j): lever xy(r) - xy(j) (rows of xy are after
        # each step).  Up to step r, U(i) contributes the sum of those terms over its
        # steps j <= r: a cumulative sum over j of the terms of U(i)'s steps.
        unit = np.stack((cos_h, sin_h), axis=1)
        perp = np.stack((-sin_h, cos_h), axis=1)
        dinc_dv = delta_t * half_sinc[:, None] * unit
        dinc_dw = (v * delta_t * delta_t / 2.0 * sinc_derivative(a / 2.0))[:, None] * unit \
            + (chord * delta_t / 2.0)[:, None] * perp
        terms = np.concatenate((self.xy, dinc_dw, dinc_dv), axis=1)          # (Np, 6)
        sums = (_lower_ones(n) @ (drives[:, :, None] * terms[:, None, :]).reshape(n, -1)).reshape(n, m, 6)
        sum_lever = count[..., None] * self.xy[:, None, :] - sums[..., 0:2]
        sum_dw = sums[..., 2:4]
        d = np.zeros((n, 2, m, n_u))
        d[:, :, :, 0] = sums[..., 4:6].transpose(0, 2, 1)
        d[:, 0, :, 1] = sum_dw[..., 0] - delta_t * sum_lever[..., 1]
        d[:, 1, :, 1] = sum_dw[..., 1] + delta_t * sum_lever[..., 0]
        self.dxy_dq = d
        self.dtheta = delta_t * count
