"""Kinematics (eq. 2, 4) and camera geometry (eqs. 3, 11, 16, corrected 17) against independent truths."""

import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from conftest import (OMEGA_MAX, SAMPLING_TIME, V_MAX, assert_jacobian_close, camera_axes,
                      camera_position, central_difference, integrate, integrate_for, pinhole,
                      points_in_camera)
from vpc_ros.core.camera import (Intrinsics, Mounting, back_project, interaction_matrix,
                                 point_interaction_matrix, pose_matrix, project, world_to_camera)
from vpc_ros.core.kinematics import Rollout, sinc, sinc_derivative, step

# Turn rates that must be handled exactly, including the straight-line limit.
SPECIAL_OMEGAS = (0.0, 1e-12, -1e-12, 1e-9, -1e-9, 1e-6)

angles = st.floats(-np.pi, np.pi)
positions = st.floats(-10.0, 10.0)
states = st.tuples(positions, positions, angles, angles)
omegas = st.one_of(st.sampled_from(SPECIAL_OMEGAS), st.floats(-OMEGA_MAX, OMEGA_MAX),
                   st.floats(-2.0, 2.0))
inputs = st.tuples(st.floats(0.0, V_MAX), omegas, st.floats(-OMEGA_MAX, OMEGA_MAX))


def random_inputs(rng, n, special=None):
    q = np.column_stack((rng.uniform(0.0, V_MAX, n), rng.uniform(-OMEGA_MAX, OMEGA_MAX, n),
                         rng.uniform(-OMEGA_MAX, OMEGA_MAX, n)))
    if special is not None:
        q[::2, 1] = special
    return q


# -- step ---------------------------------------------------------------------------------

@given(state=states, q=inputs, delta_t=st.sampled_from((SAMPLING_TIME, 0.1, 2.0)))
def test_step_equals_ode_integration(state, q, delta_t):
    exact = integrate(state, [q], delta_t)[0]
    got = step(state, q, delta_t)
    np.testing.assert_allclose(got, exact, rtol=0, atol=1e-9)


@pytest.mark.parametrize('omega_r', SPECIAL_OMEGAS)
def test_step_equals_ode_integration_near_straight_motion(omega_r):
    rng = np.random.default_rng(1)
    for _ in range(10):
        state = np.concatenate((rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi, 2)))
        q = (rng.uniform(0, V_MAX), omega_r, rng.uniform(-OMEGA_MAX, OMEGA_MAX))
        exact = integrate(state, [q], SAMPLING_TIME)[0]
        np.testing.assert_allclose(step(state, q, SAMPLING_TIME), exact, rtol=0, atol=1e-9)


def test_step_hand_computed_cases():
    t = SAMPLING_TIME
    # straight line along the heading
    np.testing.assert_allclose(step([1.0, 2.0, np.pi / 2, 0.3], [0.4, 0.0, 0.0], t),
                               [1.0, 2.2, np.pi / 2, 0.3], atol=1e-15)
    # turning on the spot and panning
    np.testing.assert_allclose(step([1.0, 2.0, 0.0, 0.0], [0.0, 0.1, -0.1], t),
                               [1.0, 2.0, 0.05, -0.05], atol=1e-15)
    # a quarter circle of radius v / omega = 1 m in T = 1 s
    np.testing.assert_allclose(step([0.0, 0.0, 0.0, 0.0], [np.pi / 2, np.pi / 2, 0.0], 1.0),
                               [1.0, 1.0, np.pi / 2, 0.0], atol=1e-14)


def test_step_broadcasts_over_batches():
    rng = np.random.default_rng(2)
    states_ = rng.uniform(-1, 1, (6, 4))
    q = random_inputs(rng, 6, special=0.0)
    batch = step(states_, q, SAMPLING_TIME)
    for i in range(6):
        np.testing.assert_allclose(batch[i], integrate(states_[i], [q[i]], SAMPLING_TIME)[0],
                                   rtol=0, atol=1e-9)


@pytest.mark.parametrize('v', (0.0, 0.1, 0.4))
def test_step_is_continuous_through_zero_turn_rate(v):
    """Values at omega_r = +-1e-9 differ from omega_r = 0 only by the first-order change.

    At omega_r = 0 the exact derivatives are d theta_r / d omega_r = T and
    d (x, y) / d omega_r = v T^2 / 2 (-sin theta_r, cos theta_r); second-order
    terms are ~1e-18, so any jump or loss of precision shows above 1e-12.
    """
    t, eps = SAMPLING_TIME, 1e-9
    state = np.array([0.7, -1.3, 0.9, -0.4])
    at_zero = step(state, [v, 0.0, 0.05], t)
    slope = np.array([-v * t * t / 2 * np.sin(state[2]), v * t * t / 2 * np.cos(state[2]), t, 0.0])
    for sign in (1.0, -1.0):
        got = step(state, [v, sign * eps, 0.05], t)
        np.testing.assert_allclose(got - at_zero, sign * eps * slope, rtol=0, atol=1e-12)
    # symmetric second difference: no kink or jump at 0
    second = step(state, [v, eps, 0.05], t) + step(state, [v, -eps, 0.05], t) - 2 * at_zero
    np.testing.assert_allclose(second, 0.0, atol=1e-12)


def test_sinc_and_its_derivative():
    u = np.array([-2.0, -1e-3, -1.0001e-4, -0.99e-4, -1e-9, 0.0, 1e-9, 0.99e-4, 1.0001e-4, 0.3, 3.0])
    safe = np.where(u == 0, 1.0, u)
    np.testing.assert_allclose(sinc(u), np.where(u == 0, 1.0, np.sin(safe) / safe), rtol=1e-15)
    # term-by-term derivative of the (entire) Taylor series of sin(u) / u: no cancellation
    # near 0, and 40 terms are exact to round-off for |u| <= 3
    exact = sum((-1) ** n * 2 * n * u ** (2 * n - 1) / math.factorial(2 * n + 1)
                for n in range(1, 40))
    # |sinc'| <= 0.44: an absolute error of 1e-12 is round-off level for its users
    np.testing.assert_allclose(sinc_derivative(u), exact, rtol=1e-12, atol=1e-12)
    assert sinc_derivative(0.0) == 0.0


# -- Rollout ------------------------------------------------------------------------------

@pytest.mark.parametrize('special', (None, 0.0, 1e-12))
def test_rollout_equals_repeated_step_and_ode(special):
    rng = np.random.default_rng(3)
    for _ in range(5):
        n = int(rng.integers(1, 16))
        state0 = np.concatenate((rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi, 2)))
        q = random_inputs(rng, n, special)
        roll = Rollout(state0, q, SAMPLING_TIME)
        s, stepped = state0, []
        for qk in q:
            s = step(s, qk, SAMPLING_TIME)
            stepped.append(s)
        stepped = np.array(stepped)
        np.testing.assert_allclose(roll.xy, stepped[:, :2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(roll.theta_r, stepped[:, 2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(roll.theta_p, stepped[:, 3], rtol=0, atol=1e-12)
        exact = integrate(state0, q, SAMPLING_TIME)
        np.testing.assert_allclose(roll.xy, exact[:, :2], rtol=0, atol=1e-9)
        np.testing.assert_allclose(roll.theta_r, exact[:, 2], rtol=0, atol=1e-9)
        np.testing.assert_allclose(roll.theta_p, exact[:, 3], rtol=0, atol=1e-9)


@pytest.mark.parametrize('special', (None, 0.0, 1e-12))
def test_rollout_derivatives_equal_finite_differences(special):
    rng = np.random.default_rng(4)
    for n in (1, 2, 7, 12):
        state0 = np.concatenate((rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi, 2)))
        q = random_inputs(rng, n, special)
        if special is not None:
            q[:, 1] = special       # every step straight: derivatives at omega_r = 0
        roll = Rollout(state0, q, SAMPLING_TIME)
        fd_xy = central_difference(lambda qq: Rollout(state0, qq, SAMPLING_TIME, False).xy, q, 1e-6)
        assert roll.dxy_dq.shape == (n, 2, n, 3)
        assert_jacobian_close(roll.dxy_dq, fd_xy, 3 * n, 1e-6, 'dxy_dq')
        fd_thr = central_difference(lambda qq: Rollout(state0, qq, SAMPLING_TIME, False).theta_r,
                                    q, 1e-6)
        fd_thp = central_difference(lambda qq: Rollout(state0, qq, SAMPLING_TIME, False).theta_p,
                                    q, 1e-6)
        np.testing.assert_allclose(roll.dtheta, fd_thr[:, :, 1], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(roll.dtheta, fd_thp[:, :, 2], rtol=1e-6, atol=1e-9)
        # theta_r does not depend on v or omega_p, theta_p only on omega_p
        np.testing.assert_allclose(fd_thr[:, :, [0, 2]], 0.0, atol=1e-9)
        np.testing.assert_allclose(fd_thp[:, :, [0, 1]], 0.0, atol=1e-9)


def test_rollout_derivatives_are_causal():
    rng = np.random.default_rng(5)
    n = 9
    q = random_inputs(rng, n, 0.0)
    roll = Rollout([0.3, -0.2, 0.4, 0.1], q, SAMPLING_TIME)
    for p in range(1, n + 1):            # row p - 1 holds instant k + p
        for j in range(n):               # Q(k + j) acts from instant k + j + 1 on
            if j >= p:
                assert np.all(roll.dxy_dq[p - 1, :, j, :] == 0.0), (p, j)
                assert roll.dtheta[p - 1, j] == 0.0, (p, j)
            else:
                assert roll.dtheta[p - 1, j] == SAMPLING_TIME, (p, j)
                assert np.any(roll.dxy_dq[p - 1, :, j, :2] != 0.0), (p, j)
    # the pan does not move the base
    assert np.all(roll.dxy_dq[..., 2] == 0.0)


# -- camera geometry ----------------------------------------------------------------------

MOUNTINGS = (Mounting(), Mounting(0.1, 0.05, 0.0, 0.5), Mounting(0.2, 0.07, -0.03, 0.8),
             Mounting(0.0, 0.0, 0.0, 0.4))


def random_point_in_front(rng, state, mounting, depth=(2.0, 6.0)):
    """A world point at a random depth, within about 30 degrees of the optical axis."""
    origin = camera_position(state, mounting.delta_rp, mounting.c_x, mounting.c_y)
    th = state[2] + state[3] + rng.uniform(-0.5, 0.5)
    r = rng.uniform(*depth)
    return np.array([origin[0] + r * np.cos(th), origin[1] + r * np.sin(th),
                     mounting.height + rng.uniform(-0.8, 0.8)])


def test_camera_pose_hand_computed():
    m = Mounting(delta_rp=0.1, c_x=0.05, c_y=0.02, height=0.5)
    # heading +y, pan straight: O_p at (1, 2.1); pan forward is +y, pan left is -x
    np.testing.assert_allclose(m.camera_pose([1.0, 2.0, np.pi / 2, 0.0]),
                               [1.0 - 0.02, 2.0 + 0.1 + 0.05, np.pi / 2], atol=1e-15)
    # heading +x, pan turned left by 90 deg: forward is +y, left is -x
    np.testing.assert_allclose(m.camera_pose([0.0, 0.0, 0.0, np.pi / 2]),
                               [0.1 - 0.02, 0.05, np.pi / 2], atol=1e-15)


@pytest.mark.parametrize('mounting', MOUNTINGS)
def test_camera_matrix_and_world_to_camera_match_definition(mounting):
    rng = np.random.default_rng(6)
    for _ in range(10):
        state = np.concatenate((rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi, 2)))
        h = mounting.camera_matrix(state)
        np.testing.assert_allclose(h[:3, :3], camera_axes(state[2] + state[3]), atol=1e-15)
        np.testing.assert_allclose(h[:2, 3], camera_position(state, mounting.delta_rp,
                                                             mounting.c_x, mounting.c_y),
                                   atol=1e-14)
        assert h[2, 3] == mounting.height
        np.testing.assert_array_equal(h[3], [0.0, 0.0, 0.0, 1.0])
        pts = rng.uniform(-5, 5, (4, 3))
        np.testing.assert_allclose(world_to_camera(h, pts), points_in_camera(state, mounting, pts),
                                   atol=1e-13)


def test_camera_frame_is_right_handed_and_oriented():
    for th_c in (0.0, 0.7, np.pi / 2, -2.5):
        h = pose_matrix([0.0, 0.0, th_c], 0.5)
        x_c, y_c, z_c = h[:3, 0], h[:3, 1], h[:3, 2]
        np.testing.assert_allclose(h[:3, :3].T @ h[:3, :3], np.eye(3), atol=1e-15)
        assert np.isclose(np.linalg.det(h[:3, :3]), 1.0)
        np.testing.assert_allclose(np.cross(x_c, y_c), z_c, atol=1e-15)
        np.testing.assert_allclose(x_c, [0.0, 0.0, -1.0], atol=1e-15)               # down
        np.testing.assert_allclose(z_c, [np.cos(th_c), np.sin(th_c), 0.0], atol=1e-15)  # axis
        # y_c points to the left of the optical axis: z_up x z_c
        np.testing.assert_allclose(y_c, np.cross([0.0, 0.0, 1.0], z_c), atol=1e-15)
    # hand-computed views from a camera at (0, 0, 0.5) looking along +x
    h = pose_matrix([0.0, 0.0, 0.0], 0.5)
    cam = world_to_camera(h, [[4.0, 0.0, 0.5], [4.0, 0.0, 0.9], [4.0, 1.0, 0.5]])
    np.testing.assert_allclose(cam, [[0.0, 0.0, 4.0], [-0.4, 0.0, 4.0], [0.0, 1.0, 4.0]],
                               atol=1e-15)
    feats, z = project(cam, 400.0)
    np.testing.assert_allclose(feats, [[0.0, 0.0], [-40.0, 0.0], [0.0, 100.0]], atol=1e-12)
    np.testing.assert_allclose(z, [4.0, 4.0, 4.0])
    # a point above the axis is above the image centre (smaller row), one to the left is left
    pix = Intrinsics(400.0, 640, 480).to_pixels(feats)
    np.testing.assert_allclose(pix, [[320.0, 240.0], [320.0, 200.0], [220.0, 240.0]], atol=1e-12)


def test_project_back_project_round_trip():
    rng = np.random.default_rng(7)
    pts = np.column_stack((rng.uniform(-2, 2, (20, 2)), rng.uniform(0.2, 20, 20)))
    feats, z = project(pts, 523.0)
    ref, ref_z = pinhole(pts, 523.0)
    np.testing.assert_allclose(feats, ref, rtol=1e-14)
    np.testing.assert_array_equal(z, ref_z)
    np.testing.assert_allclose(back_project(feats, z, 523.0), pts, rtol=1e-13, atol=1e-14)
    again, _ = project(back_project(feats, z, 523.0), 523.0)
    np.testing.assert_allclose(again, feats, rtol=1e-13, atol=1e-12)


def test_pixels_round_trip():
    intr = Intrinsics(400.0, 640, 480)
    rng = np.random.default_rng(8)
    feats = rng.uniform(-300, 300, (10, 2))
    np.testing.assert_allclose(intr.from_pixels(intr.to_pixels(feats)), feats, atol=1e-12)
    pix = rng.uniform(0, 640, (10, 2))
    np.testing.assert_allclose(intr.to_pixels(intr.from_pixels(pix)), pix, atol=1e-12)
    # X is the vertical coordinate (down = +v), Y the horizontal one (left = -u)
    np.testing.assert_allclose(intr.to_pixels([[10.0, 0.0], [0.0, 10.0]]),
                               [[320.0, 250.0], [310.0, 240.0]])
    lo, hi = intr.image_bounds(20.0)
    np.testing.assert_allclose(lo, [-220.0, -300.0])
    np.testing.assert_allclose(hi, [220.0, 300.0])


def test_interaction_matrix_hand_values():
    lm = interaction_matrix([[0.0, 0.0], [40.0, -80.0]], [4.0, 2.0], 400.0)
    np.testing.assert_allclose(lm[0], [[0.0, 0.0, 0.0], [-100.0, 0.0, 400.0]])
    np.testing.assert_allclose(lm[1], [[0.0, 20.0, -8.0], [-200.0, -40.0, 416.0]])


def test_robot_jacobian_hand_values():
    m = Mounting(delta_rp=0.1, c_x=0.05, c_y=0.02, height=0.5)
    # pan straight: forward speed is along z_c, turning moves O_c to the left (y_c)
    np.testing.assert_allclose(m.robot_jacobian(0.0), [[0.0, 0.15, 0.05],
                                                       [1.0, -0.02, -0.02],
                                                       [0.0, -1.0, -1.0]], atol=1e-15)
    # pan at +90 deg: forward speed is along -y_c (the base moves to the camera's right)
    np.testing.assert_allclose(m.robot_jacobian(np.pi / 2), [[-1.0, 0.05, 0.05],
                                                             [0.0, 0.08, -0.02],
                                                             [0.0, -1.0, -1.0]], atol=1e-15)


@pytest.mark.parametrize('mounting', MOUNTINGS)
@pytest.mark.parametrize('omega_r', (None, 0.0))
def test_interaction_matrix_times_robot_jacobian_is_feature_velocity(mounting, omega_r):
    """S_dot = J_i(S, z) J_r(theta_p) Q, against the time derivative of exact motion."""
    rng = np.random.default_rng(9)
    f, h = 400.0, 1e-3
    for _ in range(8):
        state = np.concatenate((rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi, 2)))
        q = random_inputs(rng, 1)[0]
        if omega_r is not None:
            q[1] = omega_r
        world = np.array([random_point_in_front(rng, state, mounting) for _ in range(3)])

        def features_at(t):
            return pinhole(points_in_camera(integrate_for(state, q, t), mounting, world), f)

        (s_plus, z_plus), (s_minus, z_minus) = features_at(h), features_at(-h)
        s_dot = (s_plus - s_minus) / (2 * h)
        z_dot = (z_plus - z_minus) / (2 * h)
        feats, z = pinhole(points_in_camera(state, mounting, world), f)
        gamma = mounting.robot_jacobian(state[3]) @ q          # [V_yc, V_zc, Omega_xc]
        got = interaction_matrix(feats, z, f) @ gamma
        np.testing.assert_allclose(got, s_dot, rtol=1e-6, atol=1e-6 * np.abs(s_dot).max())
        # the depth obeys z_dot = -V_zc - Omega_xc y (point velocity -V - Omega x p)
        np.testing.assert_allclose(-gamma[1] - gamma[2] * feats[:, 1] * z / f, z_dot,
                                   rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize('free', ([0, 0, 0, 0, 0, 0], [0, 1, 2, 3, 3, 3], [0, 0, 1, 1, 2, 2],
                                  [0, 1, 1, 1, 2, 3]))
def test_rollout_derivatives_with_respect_to_free_inputs(free):
    """Move blocking: Q(j) = U(free[j]); against central differences over U."""
    rng = np.random.default_rng(sum(free) + len(set(free)))
    free = np.array(free)
    state0 = np.concatenate((rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi, 2)))
    u = random_inputs(rng, int(free[-1]) + 1, None)
    roll = Rollout(state0, u[free], SAMPLING_TIME, free=free)
    fd_xy = central_difference(lambda uu: Rollout(state0, uu[free], SAMPLING_TIME, False).xy, u, 1e-6)
    assert_jacobian_close(roll.dxy_dq, fd_xy, u.size, 1e-6, 'dxy_dq')
    fd_thr = central_difference(lambda uu: Rollout(state0, uu[free], SAMPLING_TIME, False).theta_r, u, 1e-6)
    np.testing.assert_allclose(roll.dtheta, fd_thr[:, :, 1], rtol=1e-6, atol=1e-9)


def test_rollout_rejects_a_bad_free_index():
    q = np.zeros((4, 3))
    for free in ([1, 1, 2, 3], [0, 2, 2, 3], [0, 1, 0, 1], [0, 1, 2]):
        with pytest.raises(ValueError, match='free'):
            Rollout([0, 0, 0, 0], q, SAMPLING_TIME, free=free)


# -- the tilt joint ---------------------------------------------------------------------------

TILTS = (0.0, 0.3, -0.4, 1.2)


def random_tilt_inputs(rng, n, special=None):
    """Inputs [v, omega_r, omega_p, omega_t] within the paper's bounds (omega_t as omega_p)."""
    q = np.column_stack((random_inputs(rng, n, special), rng.uniform(-OMEGA_MAX, OMEGA_MAX, n)))
    return q


@pytest.mark.parametrize('omega_r', SPECIAL_OMEGAS + (0.08,))
def test_step_integrates_the_tilt_exactly(omega_r):
    rng = np.random.default_rng(21)
    for _ in range(5):
        state = np.concatenate((rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi, 2), rng.uniform(-1, 1, 1)))
        q = random_tilt_inputs(rng, 1)[0]
        q[1] = omega_r
        exact = integrate(state, [q], SAMPLING_TIME)[0]
        np.testing.assert_allclose(step(state, q, SAMPLING_TIME), exact, rtol=0, atol=1e-9)
        # three inputs: the tilt stands; a 4-value state with omega_t gains theta_t
        fixed = step(state, q[:3], SAMPLING_TIME)
        assert fixed.shape == (5,) and fixed[4] == state[4]
        np.testing.assert_array_equal(fixed[:4], step(state[:4], q[:3], SAMPLING_TIME))
        np.testing.assert_allclose(step(state[:4], q, SAMPLING_TIME),
                                   integrate(np.append(state[:4], 0.0), [q], SAMPLING_TIME)[0], atol=1e-9)


@pytest.mark.parametrize('special', (None, 0.0, 1e-12))
def test_rollout_with_omega_t_equals_ode_and_finite_differences(special):
    rng = np.random.default_rng(22)
    state0 = [0.4, -0.3, 0.7, 0.2, 0.1]
    q = random_tilt_inputs(rng, 7, special)
    roll = Rollout(state0, q, SAMPLING_TIME)
    exact = integrate(state0, q, SAMPLING_TIME)
    np.testing.assert_allclose(roll.xy, exact[:, :2], atol=1e-9)
    np.testing.assert_allclose(roll.theta_t, exact[:, 4], atol=1e-12)
    assert roll.dxy_dq.shape == (7, 2, 7, 4)
    fd_xy = central_difference(lambda qq: Rollout(state0, qq, SAMPLING_TIME, False).xy, q, 1e-6)
    assert_jacobian_close(roll.dxy_dq, fd_xy, 28, 1e-6, 'dxy with omega_t')
    fd_tht = central_difference(lambda qq: Rollout(state0, qq, SAMPLING_TIME, False).theta_t, q, 1e-6)
    np.testing.assert_allclose(fd_tht[:, :, 3], roll.dtheta, atol=1e-8)
    np.testing.assert_allclose(fd_tht[:, :, :3], 0.0, atol=1e-8)
    # the 3-input rollout of the same base inputs is unchanged by the 4th column
    three = Rollout(state0[:4], q[:, :3], SAMPLING_TIME)
    np.testing.assert_array_equal(three.xy, roll.xy)
    np.testing.assert_array_equal(three.dxy_dq, roll.dxy_dq[..., :3])


@pytest.mark.parametrize('tilt', TILTS)
def test_tilted_pose_matrix_matches_the_rotation_about_y_c(tilt):
    rng = np.random.default_rng(23)
    for th_c in (0.0, 0.7, -2.5):
        h = pose_matrix([0.3, -0.2, th_c], 0.5, tilt)
        rot = h[:3, :3]
        np.testing.assert_allclose(rot, camera_axes(th_c, tilt), atol=1e-15)      # Rodrigues, y_c axis
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-15)
        assert np.isclose(np.linalg.det(rot), 1.0)
        ct, st_, c, s = np.cos(tilt), np.sin(tilt), np.cos(th_c), np.sin(th_c)
        np.testing.assert_allclose(rot[:, 2], [ct * c, ct * s, -st_], atol=1e-15)
        np.testing.assert_allclose(rot[:, 0], [-st_ * c, -st_ * s, -ct], atol=1e-15)
        np.testing.assert_allclose(rot[:, 1], [-s, c, 0.0], atol=1e-15)
        np.testing.assert_array_equal(h[:3, 3], [0.3, -0.2, 0.5])                   # O_c does not move
    # a positive tilt looks down: a point on the ground ahead comes to the image centre
    d = 0.5 / np.tan(0.3)
    feats, _ = project(world_to_camera(pose_matrix([0.0, 0.0, 0.0], 0.5, 0.3), [[d, 0.0, 0.0]]), 400.0)
    np.testing.assert_allclose(feats, [[0.0, 0.0]], atol=1e-12)
    # no tilt: bit-for-bit the pan-only matrix; a 5-state with theta_t = 0 as the 4-state
    state = np.concatenate((rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi, 2)))
    m = Mounting(0.2, 0.07, -0.03, 0.8)
    np.testing.assert_array_equal(m.camera_matrix(np.append(state, 0.0)), m.camera_matrix(state))
    np.testing.assert_allclose(m.camera_matrix(np.append(state, tilt))[:3, :3],
                               camera_axes(state[2] + state[3], tilt), atol=1e-15)


def test_point_interaction_matrix_is_the_velocity_of_a_moving_camera():
    """S_dot = L(S, z) Gamma for a camera moving with a constant screw, against its motion."""
    rng = np.random.default_rng(24)
    f, h = 400.0, 1e-4
    for _ in range(8):
        p0 = np.column_stack((rng.uniform(-1, 1, (4, 2)), rng.uniform(2, 6, 4)))
        gamma = rng.uniform(-0.5, 0.5, 6)
        v, w = gamma[:3], gamma[3:]
        # the camera moves by (V, W) in its own frame: points move by -V - W x p (rigid, exact)
        ang = np.linalg.norm(w)
        k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]) / ang

        def points_at(t):
            rot = np.eye(3) + np.sin(ang * t) * k + (1.0 - np.cos(ang * t)) * (k @ k)   # camera turn
            # camera pose after t: R(t), centre c(t) = integral of R(s) V ds (numerically)
            s = np.linspace(0.0, t, 201)
            rs = [np.eye(3) + np.sin(ang * u) * k + (1.0 - np.cos(ang * u)) * (k @ k) for u in s]
            centre = np.trapezoid(np.array([r @ v for r in rs]), s, axis=0)
            return (p0 - centre) @ rot

        (fp, zp), (fm, zm) = pinhole(points_at(h), f), pinhole(points_at(-h), f)
        s_dot, z_dot = (fp - fm) / (2 * h), (zp - zm) / (2 * h)
        feats, z = pinhole(p0, f)
        np.testing.assert_allclose(point_interaction_matrix(feats, z, f) @ gamma, s_dot, rtol=1e-5,
                                   atol=1e-5 * np.abs(s_dot).max())
        np.testing.assert_allclose(-v[2] - w[0] * p0[:, 1] + w[1] * p0[:, 0], z_dot, atol=1e-6)
    # without Vx, Wy, Wz its columns Vy, Vz, Wx are the reduced matrix of eq. (17)
    feats, z = rng.uniform(-200, 200, (3, 2)), rng.uniform(1, 5, 3)
    np.testing.assert_allclose(point_interaction_matrix(feats, z, f)[..., [1, 2, 3]],
                               interaction_matrix(feats, z, f), rtol=1e-15)


@pytest.mark.parametrize('mounting', MOUNTINGS)
@pytest.mark.parametrize('tilt', TILTS)
def test_screw_jacobian_is_the_camera_velocity(mounting, tilt):
    """[V, W] in F_c from (v, omega_r, omega_p, omega_t): against the exact camera motion."""
    rng = np.random.default_rng(25)
    h = 1e-4
    for omega_r in (0.0, 0.07):
        state = np.concatenate((rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi, 2), [tilt]))
        q = random_tilt_inputs(rng, 1)[0]
        q[1] = omega_r
        hp, hm = (mounting.camera_matrix(integrate_for(state, q, t)) for t in (h, -h))
        h0 = mounting.camera_matrix(state)
        rot = h0[:3, :3]
        v_world = (hp[:3, 3] - hm[:3, 3]) / (2 * h)
        skew = rot.T @ (hp[:3, :3] - hm[:3, :3]) / (2 * h)          # R' R_dot = [W]x in F_c
        expected = np.concatenate((rot.T @ v_world, [skew[2, 1], skew[0, 2], skew[1, 0]]))
        got = mounting.screw_jacobian(state[3], tilt) @ q
        np.testing.assert_allclose(got, expected, atol=1e-7)
        np.testing.assert_allclose(mounting.screw_jacobian(state[3], tilt, 3) @ q[:3],
                                   mounting.screw_jacobian(state[3], tilt) @ np.append(q[:3], 0.0),
                                   atol=1e-15)
        d_p, d_t = mounting.screw_jacobian_derivatives(state[3], tilt)
        fd_p = central_difference(lambda a: mounting.screw_jacobian(a[0], tilt), np.array([state[3]]), 1e-6)
        fd_t = central_difference(lambda a: mounting.screw_jacobian(state[3], a[0]), np.array([tilt]), 1e-6)
        np.testing.assert_allclose(d_p, fd_p[..., 0], atol=1e-9)
        np.testing.assert_allclose(d_t, fd_t[..., 0], atol=1e-9)
    if tilt == 0.0:     # rows Vy, Vz, Wx are J_r of eq. (16), the others zero
        jac = mounting.screw_jacobian(0.4, 0.0, 3)
        np.testing.assert_array_equal(jac[[1, 2, 3]], mounting.robot_jacobian(0.4))
        np.testing.assert_array_equal(np.abs(jac[[0, 4, 5]]), 0.0)
