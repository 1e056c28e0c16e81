"""Independent references shared by the core tests.

Nothing here calls the code under test: the robot is integrated numerically
from eq. (2) (theta_p_dot = omega_p, and theta_t_dot = omega_t for 5-value
states), the camera frame is built from its definition (z_c optical axis along
theta_c, tilted down by theta_t, y_c to its left, x_c down) and points are
projected with the pinhole model.  Derivatives are central finite
differences.
"""

import os
import signal
import subprocess
import time

import numpy as np
import pytest
from ros_probe import ros  # noqa: F401  (the rclpy fixture of the node tests)
from hypothesis import settings
from scipy.integrate import solve_ivp

settings.register_profile('vpc_core', max_examples=50, deadline=None)
settings.load_profile('vpc_core')

ODE_TOLERANCE = dict(method='DOP853', rtol=1e-12, atol=1e-13)

# The paper's input bounds (section 5) and sampling time used by the tests.
V_MAX, OMEGA_MAX = 0.4, 0.1
SAMPLING_TIME = 0.5


def _rhs(_, s, v, w, wp, wt=0.0):
    return [v * np.cos(s[2]), v * np.sin(s[2]), w, wp, wt][:len(s)]


def integrate(state0, q, delta_t):
    """Exact states (Np, 4 or 5) after each period of the piecewise-constant inputs q (Np, 3 or 4).

    A 5-value state [x_r, y_r, theta_r, theta_p, theta_t] integrates omega_t (0 with 3 inputs).
    """
    state = np.asarray(state0, dtype=float)
    q = np.asarray(q, dtype=float)
    q = q.reshape(-1, q.shape[-1] if q.ndim == 2 else 3)
    if q.shape[1] == 4 and state.size == 4:
        state = np.append(state, 0.0)
    out = []
    for qk in q:
        sol = solve_ivp(_rhs, (0.0, delta_t), state, args=tuple(qk), **ODE_TOLERANCE)
        assert sol.success
        state = sol.y[:, -1]
        out.append(state)
    return np.array(out)


def integrate_for(state0, q, duration):
    """Exact state after ``duration`` (may be negative) of constant input q (3,) or (4,)."""
    sol = solve_ivp(_rhs, (0.0, duration), np.asarray(state0, dtype=float), args=tuple(q),
                    **ODE_TOLERANCE)
    assert sol.success
    return sol.y[:, -1]


def camera_position(state, delta_rp, c_x, c_y):
    """O_c in the world (2,): O_p is delta_rp ahead of O_r; O_c is c_x forward, c_y left on the pan."""
    x, y, th_r, th_p = state[:4]
    th_c = th_r + th_p
    forward = np.array([np.cos(th_c), np.sin(th_c)])
    left = np.array([-np.sin(th_c), np.cos(th_c)])
    return (np.array([x, y]) + delta_rp * np.array([np.cos(th_r), np.sin(th_r)])
            + c_x * forward + c_y * left)


def camera_axes(theta_c, theta_t=0.0):
    """Rotation world <- camera: columns x_c (down), y_c (left of the axis), z_c (optical axis).

    The tilt theta_t turns the horizontal frame about y_c by theta_t, z_c down (Rodrigues).
    """
    c, s = np.cos(theta_c), np.sin(theta_c)
    level = np.array([[0.0, -s, c],
                      [0.0, c, s],
                      [-1.0, 0.0, 0.0]])
    axis = level[:, 1]                                     # y_c, the tilt axis
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    turn = np.eye(3) + np.sin(theta_t) * k + (1.0 - np.cos(theta_t)) * (k @ k)
    return turn @ level


def points_in_camera(state, mounting, world_points):
    """World points (Nv, 3) in the camera frame (Nv, 3) for a robot state (4 or 5 values)."""
    origin = np.append(camera_position(state[:4], mounting.delta_rp, mounting.c_x, mounting.c_y),
                       mounting.height)
    rot = camera_axes(state[2] + state[3], state[4] if len(state) > 4 else 0.0)
    return (np.asarray(world_points, dtype=float) - origin) @ rot


def pinhole(points_camera, focal_length):
    """Pinhole projection: (Nv, 3) camera points to (Nv, 2) [f x / z, f y / z] px and depths."""
    p = np.asarray(points_camera, dtype=float)
    return focal_length * p[:, :2] / p[:, 2:3], p[:, 2].copy()


def to_robot_frame(xy, state_k):
    """World positions (..., 2) expressed in the robot frame at state_k (x forward, y left)."""
    c, s = np.cos(state_k[2]), np.sin(state_k[2])
    delta = np.asarray(xy, dtype=float) - np.asarray(state_k[:2], dtype=float)
    return np.stack((c * delta[..., 0] + s * delta[..., 1],
                     -s * delta[..., 0] + c * delta[..., 1]), axis=-1)


def central_difference(fun, x, h):
    """Jacobian d fun / d x of shape fun(x).shape + x.shape by central differences."""
    x = np.asarray(x, dtype=float)
    y0 = np.asarray(fun(x), dtype=float)
    jac = np.zeros(y0.shape + x.shape)
    for idx in np.ndindex(x.shape):
        plus, minus = x.copy(), x.copy()
        plus[idx] += h
        minus[idx] -= h
        jac[(Ellipsis,) + idx] = (np.asarray(fun(plus)) - np.asarray(fun(minus))) / (2.0 * h)
    return jac


def assert_jacobian_close(analytic, numeric, n_in, rtol, what=''):
    """Compare Jacobians column by column (one column per input component).

    analytic/numeric: (..., n_in) after reshaping the trailing input axes.
    The error of each column, in the 2-norm over the outputs, must be below
    rtol times the norm of that finite-difference column.  Columns whose
    finite-difference norm is zero must be zero.
    """
    a = np.asarray(analytic, dtype=float).reshape(-1, n_in)
    n = np.asarray(numeric, dtype=float).reshape(-1, n_in)
    err = np.linalg.norm(a - n, axis=0)
    ref = np.linalg.norm(n, axis=0)
    scale = ref.max()
    assert scale > 0, f'{what}: finite-difference Jacobian is zero everywhere'
    # Columns that are zero by construction are checked against the largest column.
    bound = rtol * np.where(ref > 1e-3 * scale, ref, 1e-3 * scale)
    worst = int(np.argmax(err / bound))
    assert np.all(err <= bound), (
        f'{what}: column {worst} relative error {err[worst] / max(ref[worst], 1e-300):.3e} '
        f'(abs {err[worst]:.3e}, |fd| {ref[worst]:.3e}, rtol {rtol})')


def bounds_only_step(ev, u, lb, ub, damping, radius, n_p):
    """The sub-problem's step with no row, by hand: DAQP on H = 2/Np J'J + LM damping, g = 2/Np J'r,
    within the bounds and the l-inf trust region (radius, in units of each input's range)."""
    import daqp

    n = u.size
    jac = ev.d_residual
    hess = 2.0 / n_p * (jac.T @ jac)
    hess[np.diag_indices(n)] += damping * (1.0 + np.trace(hess) / n)
    grad = 2.0 / n_p * (jac.T @ ev.residual)
    reach = radius * (ub - lb)
    x, _, flag, _ = daqp.solve(hess, grad, np.zeros((0, n)), np.minimum(ub - u, reach),
                               np.maximum(lb - u, -reach), np.zeros(n, dtype=np.int32))
    assert flag == 1
    return x


# -- nodes as processes on a DDS domain of their own (test_hardware_robot, test_fuzz) ------------

def isolated_dds_env(domain):
    """os.environ on ROS_DOMAIN_ID ``domain``, discovery on loopback, the shipped shared-memory
    transport (config/fastdds_shm.xml, for whole depth images), for a test and its processes."""
    from vpc_ros.tools.dds_setup import with_transport_profile
    from vpc_ros.tools.run import config_dirs

    return with_transport_profile(dict(os.environ, ROS_DOMAIN_ID=str(domain),
                                       ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST'), config_dirs())


class DDSRun:
    """Processes on a ROS_DOMAIN_ID of their own (dds_setup.claim_domain), and a probe node there.

    ``inbox[topic]``: (wall time s, message) of every message the probe received on ``topic``.
    """

    def __init__(self, logs):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from vpc_ros.tools.dds_setup import claim_domain

        self.domain = claim_domain()
        self.env = isolated_dds_env(self.domain)
        self.logs, self.procs, self.inbox = logs, {}, {}
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        self.node = rclpy.create_node('dds_run_probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def start(self, name, *command):
        """Start ``command`` (its stdout and stderr to the log ``name``)."""
        with open(self.logs / f'{name}.log', 'w', encoding='utf-8') as log:
            self.procs[name] = subprocess.Popen([str(c) for c in command], stdout=log,
                                                stderr=subprocess.STDOUT, env=self.env)

    def log(self, name):
        return (self.logs / f'{name}.log').read_text(encoding='utf-8')

    def alive(self, name):
        return self.procs[name].poll() is None

    def listen(self, msg_type, topic, qos=10):
        self.inbox[topic] = box = []
        self.node.create_subscription(msg_type, topic, lambda m: box.append((time.time(), m)), qos)

    def spin_until(self, condition, timeout, what='the nodes'):
        """Spin the probe until ``condition()``; fails after ``timeout`` s or if a process ended."""
        deadline = time.monotonic() + timeout
        while not condition():
            dead = [n for n in self.procs if not self.alive(n)]
            assert not dead, f'{dead} ended: ' + ''.join(self.log(n)[-3000:] for n in dead)
            assert time.monotonic() < deadline, \
                f'timed out ({timeout} s) waiting for {what() if callable(what) else what}'
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def stop(self, grace=20.0):
        """SIGINT every process still running, wait; {name: exit code} (a kill after ``grace``)."""
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        return {name: proc.returncode for name, proc in self.procs.items()}

    def close(self):
        self.stop()
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def dds_run(tmp_path):
    """A DDSRun whose processes are stopped at the end of the test."""
    run = DDSRun(tmp_path)
    yield run
    run.close()
