"""Property-based tests of the core on wide, finite inputs (issue "Faults and bad input").

Properties:

- every finite state and input gives finite predictions (or a clear ValueError);
- the exact arc step and the closed-form model (eq. 19) are continuous through
  omega_r = 0: at a tiny omega_r (1e-300 .. 1e-6, either sign) they equal the
  exact simulation and differ from the omega_r = 0 value by at most a
  first-order bound, and at omega_r = 0 they are the straight-line motion;
- the solver never returns inputs outside the bounds, whatever it is given.

Cases found by these tests and fixed, kept as examples: a point predicted
exactly on the camera plane (global, closed_form) and the local model
overflowing when a point swings towards 90 deg off axis now raise a ValueError
that says so; the solver drops such trial steps and returns bounded inputs, or
raises that error when no input within the bounds has a finite prediction.

Truth is independent of the code under test (conftest): an ODE integration of
eq. (2), the camera frame built from its definition and the pinhole
projection.  Predictions are compared in metric camera coordinates
(x, y, z) = (X z / f, Y z / f, z) (m), which stay well conditioned for points
close to the camera plane (z -> 0) where the pixel coordinates blow up.
"""

import numpy as np
import pytest
from hypothesis import assume, example, given, settings, strategies as st

from conftest import (OMEGA_MAX, SAMPLING_TIME, V_MAX, camera_axes, camera_position, integrate, pinhole,
                      points_in_camera, to_robot_frame)
from vpc_ros.core.camera import Intrinsics, Mounting
from vpc_ros.core.kinematics import step
from vpc_ros.core.prediction import make_model
from vpc_ros.core.problem import InputBounds, VPCSettings
from vpc_ros.core.solver import VPCSolver

F = 400.0
INTRINSICS = Intrinsics(F, 640, 480)
T = SAMPLING_TIME
EXACT_MODELS = ('global', 'closed_form')
STATUSES = {'solved', 'max_iterations', 'time_budget', 'cold_start', 'terminal_infeasible',
            'feasible_iterate', 'constraints_violated', 'qp_failed'}
# ODE tolerance (rtol 1e-12) on positions of up to ~60 m, with margin: 1e-9 m.
METRIC_ATOL = 1e-9

# -- strategies ---------------------------------------------------------------------------

angles = st.floats(-10.0, 10.0)                      # rad, beyond +-pi on purpose
positions = st.floats(-50.0, 50.0)                   # m
states = st.tuples(positions, positions, angles, angles).map(np.array)
# 1e-300 .. 1e-6 rad/s, log-uniform, either sign; plus the smallest normal and subnormal doubles
tiny_magnitudes = st.one_of(st.floats(-300.0, -6.0).map(lambda e: 10.0 ** e),
                            st.sampled_from((2.2250738585072014e-308, 5e-324)))
tiny_omegas = st.builds(lambda m, s: s * m, tiny_magnitudes, st.sampled_from((1.0, -1.0)))
omegas = st.one_of(st.just(0.0), tiny_omegas, st.floats(-OMEGA_MAX, OMEGA_MAX), st.floats(-5.0, 5.0))
# within the paper's bounds and well outside them (reversing, fast)
speeds = st.one_of(st.floats(0.0, V_MAX), st.floats(-3.0, 3.0))
pan_rates = st.one_of(st.floats(-OMEGA_MAX, OMEGA_MAX), st.floats(-5.0, 5.0))
inputs = st.tuples(speeds, omegas, pan_rates)
mountings = st.builds(Mounting, st.floats(0.0, 0.3), st.floats(-0.1, 0.1), st.floats(-0.1, 0.1),
                      st.floats(0.2, 1.5))
# landmark points in the camera frame (m): in front of (z > 0) or behind (z < 0) the camera
camera_points = st.tuples(st.floats(-3.0, 3.0), st.floats(-10.0, 10.0),
                          st.one_of(st.floats(0.05, 20.0), st.floats(-20.0, -0.05)))


def world_points(state, mounting, points_c):
    """Camera-frame points (Nv, 3) of ``state`` to world points (from the frame's definition)."""
    origin = np.append(camera_position(state, mounting.delta_rp, mounting.c_x, mounting.c_y),
                       mounting.height)
    return origin + np.asarray(points_c, dtype=float) @ camera_axes(state[2] + state[3]).T


@st.composite
def scenes(draw, max_steps=6, omega=omegas):
    """State at k, mounting, world landmark points and a per-step input sequence q (n, 3)."""
    state = draw(states)
    mounting = draw(mountings)
    points_c = draw(st.lists(camera_points, min_size=1, max_size=4))
    q = np.array(draw(st.lists(st.tuples(speeds, omega, pan_rates), min_size=1, max_size=max_steps)))
    return state, mounting, world_points(state, mounting, points_c), q


def reference_path(state, q, delta_t):
    """Exact states (n, 4) by ODE integration of eq. (2).

    Inputs below 1e-100 in magnitude move the state by less than 1e-99 over a
    period, far below METRIC_ATOL, so the reference integrates them as 0: the
    ODE solver's error norm underflows on such right-hand sides and fails.
    """
    q = np.asarray(q, dtype=float)
    return integrate(state, np.where(np.abs(q) < 1e-100, 0.0, q), delta_t)


def measured(state, mounting, world):
    """Exact features (Nv, 2) px and depths (Nv,) m seen from ``state``."""
    return pinhole(points_in_camera(state, mounting, world), F)


def truth(state, mounting, world, q):
    """Exact camera-frame points (n, Nv, 3), base positions and camera poses (robot frame at k)."""
    path = reference_path(state, q, T)
    pts = np.array([points_in_camera(s, mounting, world) for s in path])
    cams = np.array([camera_position(s, mounting.delta_rp, mounting.c_x, mounting.c_y) for s in path])
    camera_pose = np.column_stack((to_robot_frame(cams, state), path[:, 2] + path[:, 3] - state[2]))
    return pts, to_robot_frame(path[:, :2], state), camera_pose


def metric(features, depth):
    """Predicted features (n, Nv, 2) px and depths (n, Nv) m to camera-frame points (n, Nv, 3) m."""
    return np.concatenate((features * (depth / F)[..., None], depth[..., None]), axis=-1)


def predict_or_clear_error(model, feats, depth, theta_p, q):
    """The prediction with derivatives, or None after a ValueError that says what is wrong."""
    try:
        return model.predict(feats, depth, theta_p, q, derivatives=True)
    except ValueError as exc:
        assert str(exc).strip(), 'a ValueError without a message is not a clear error'
        return None


def assert_all_finite(pred, what):
    for key in ('features', 'depth', 'base_xy', 'camera_pose', 'd_features', 'd_depth', 'd_base_xy'):
        value = getattr(pred, key)
        bad = ~np.isfinite(value)
        assert not bad.any(), f'{what}: {key} has {int(bad.sum())} non-finite entries'


# -- finite in, finite out ----------------------------------------------------------------

@settings(max_examples=150, deadline=None)
@given(state=states, q=st.lists(inputs, min_size=1, max_size=20).map(np.array),
       delta_t=st.sampled_from((T, 0.05, 2.0)))
def test_step_is_finite_and_equals_ode(state, q, delta_t):
    """Repeated arc steps stay finite and equal the ODE integration of eq. (2)."""
    s, got = state, []
    for qk in q:
        s = step(s, qk, delta_t)
        assert np.all(np.isfinite(s)), (s, qk)
        got.append(s)
    np.testing.assert_allclose(got, reference_path(state, q, delta_t), rtol=0, atol=METRIC_ATOL)


@settings(max_examples=150, deadline=None)
@given(scene=scenes(), name=st.sampled_from(EXACT_MODELS))
def test_exact_models_are_finite_and_equal_simulation(scene, name):
    """global (13) and closed_form (19) against the exact simulation, points in front of or behind.

    Points the exact motion puts within 1 um of the camera plane are left to the
    degenerate-case test below.
    """
    state, mounting, world, q = scene
    pts, base_xy, camera_pose = truth(state, mounting, world, q)
    assume(np.abs(pts[..., 2]).min() > 1e-6)
    feats, depth = measured(state, mounting, world)
    pred = predict_or_clear_error(make_model(name, mounting, INTRINSICS, T), feats, depth, state[3], q)
    if pred is None:
        return
    assert_all_finite(pred, name)
    np.testing.assert_allclose(metric(pred.features, pred.depth), pts, rtol=0, atol=METRIC_ATOL)
    np.testing.assert_allclose(pred.base_xy, base_xy, rtol=0, atol=METRIC_ATOL)
    np.testing.assert_allclose(pred.camera_pose, camera_pose, rtol=0, atol=METRIC_ATOL)


@pytest.mark.parametrize('name', EXACT_MODELS)
def test_point_reaching_the_camera_plane_is_finite_or_a_clear_error(name):
    """Camera on the pan axis, point 1 m ahead on the optical axis, 2 m/s for 0.5 s: z becomes 0."""
    model = make_model(name, Mounting(0.0, 0.0, 0.0, 0.5), INTRINSICS, T)
    with np.errstate(all='ignore'):
        pred = predict_or_clear_error(model, np.array([[0.0, 0.0]]), np.array([1.0]), 0.0,
                                      np.array([[2.0, 0.0, 0.0]]))
    if pred is not None:
        assert_all_finite(pred, name)


@settings(max_examples=40, deadline=None)
@given(scene=scenes(max_steps=60))
@example(scene=(np.array([0.0, -1.5, 0.0, 0.3]), Mounting(),
                world_points(np.array([0.0, -1.5, 0.0, 0.3]), Mounting(), [[0.1, 0.2, 4.0]]),
                np.tile([0.4, 0.1, 0.1], (60, 1))))
def test_local_model_is_finite_or_a_clear_error(scene):
    state, mounting, world, q = scene
    feats, depth = measured(state, mounting, world)
    with np.errstate(all='ignore'):
        pred = predict_or_clear_error(make_model('local', mounting, INTRINSICS, T, 10), feats, depth,
                                      state[3], q)
    if pred is not None:
        assert_all_finite(pred, 'local')


# -- continuity through omega_r = 0 --------------------------------------------------------

def straight_line(state, q, delta_t):
    """The omega_r = 0 motion: delta_t * v along the heading, pan at omega_p (hand-derived)."""
    x, y, th, thp = state
    v, _, wp = q
    return np.array([x + v * delta_t * np.cos(th), y + v * delta_t * np.sin(th), th, thp + wp * delta_t])


@settings(max_examples=200, deadline=None)
@given(state=states, v=speeds, wp=pan_rates, eps=tiny_omegas,
       delta_t=st.sampled_from((T, 0.05, 2.0)))
def test_step_is_continuous_through_zero_turn_rate(state, v, wp, eps, delta_t):
    """step(omega_r = eps) = straight line + eps * (exact first derivative) + O(eps^2).

    d(x, y)/d omega_r at 0 is v T^2 / 2 (-sin theta, cos theta) and d theta/d omega_r = T;
    the second derivative of x, y is at most |v| T^3 / 3, so the remainder is below
    eps^2 |v| T^3 / 6.  Round-off: a few ulps of the largest term.
    """
    at_zero = step(state, (v, 0.0, wp), delta_t)
    line = straight_line(state, (v, 0.0, wp), delta_t)
    scale = np.maximum(np.abs(line), abs(v) * delta_t) + 1.0
    np.testing.assert_allclose(at_zero, line, rtol=0, atol=4 * np.spacing(scale).max())
    got = step(state, (v, eps, wp), delta_t)
    slope = np.array([-v * delta_t**2 / 2 * np.sin(state[2]), v * delta_t**2 / 2 * np.cos(state[2]),
                      delta_t, 0.0])
    bound = 4 * np.spacing(scale).max() + eps**2 * abs(v) * delta_t**3 / 6
    np.testing.assert_allclose(got - line, eps * slope, rtol=0, atol=bound)


@settings(max_examples=150, deadline=None)
@given(scene=scenes(max_steps=6, omega=st.just(0.0)), eps=tiny_omegas,
       which=st.sampled_from(('every', 'first', 'last')), name=st.sampled_from(EXACT_MODELS))
def test_models_are_continuous_through_zero_turn_rate(scene, eps, which, name):
    """Predictions at omega_r = eps on some steps, against omega_r = 0 and the exact simulation.

    At omega_r = 0 the model is the straight-line motion (the exact simulation);
    at eps it equals the exact simulation at eps, and it moves from the value at 0
    by at most eps L, L a Lipschitz bound: a heading change of n T eps rotates
    every point (at most R from the camera) and the camera offsets by n T eps R,
    and turns every later chord (|v| T each), plus a round-off allowance.
    """
    state, mounting, world, q0 = scene
    q = q0.copy()
    rows = {'every': slice(None), 'first': slice(0, 1), 'last': slice(-1, None)}[which]
    q[rows, 1] = eps
    pts0, base0, _ = truth(state, mounting, world, q0)
    pts, base_xy, camera_pose = truth(state, mounting, world, q)
    assume(min(np.abs(pts0[..., 2]).min(), np.abs(pts[..., 2]).min()) > 1e-6)
    feats, depth = measured(state, mounting, world)
    model = make_model(name, mounting, INTRINSICS, T)
    at_zero = predict_or_clear_error(model, feats, depth, state[3], q0)
    at_eps = predict_or_clear_error(model, feats, depth, state[3], q)
    if at_zero is None or at_eps is None:
        assert at_zero is None and at_eps is None, 'an error on one side of omega_r = 0 only'
        return
    assert_all_finite(at_zero, f'{name} at 0')
    assert_all_finite(at_eps, f'{name} at {eps}')
    m0, m_eps = metric(at_zero.features, at_zero.depth), metric(at_eps.features, at_eps.depth)
    np.testing.assert_allclose(m0, pts0, rtol=0, atol=METRIC_ATOL)
    np.testing.assert_allclose(at_zero.base_xy, base0, rtol=0, atol=METRIC_ATOL)
    np.testing.assert_allclose(m_eps, pts, rtol=0, atol=METRIC_ATOL)
    np.testing.assert_allclose(at_eps.base_xy, base_xy, rtol=0, atol=METRIC_ATOL)
    np.testing.assert_allclose(at_eps.camera_pose, camera_pose, rtol=0, atol=METRIC_ATOL)
    n = len(q)
    reach = np.abs(q[:, 0]).sum() * T + mounting.delta_rp + abs(mounting.c_x) + abs(mounting.c_y)
    radius = np.linalg.norm(pts0, axis=-1).max() + 2 * reach
    lipschitz = n * T * radius + np.abs(q[:, 0]).max() * T * n * n * T
    roundoff = 1e-12 * (1.0 + radius)
    assert np.abs(m_eps - m0).max() <= abs(eps) * lipschitz + roundoff
    assert np.abs(at_eps.base_xy - at_zero.base_xy).max() <= abs(eps) * lipschitz + roundoff


# -- the solver stays within the bounds ----------------------------------------------------

@st.composite
def bounds(draw):
    """Input bounds: the paper's, a positive minimum speed, or random [min, max] pairs (possibly of
    zero width: a locked pan)."""
    kind = draw(st.sampled_from(('paper', 'random', 'min_speed')))
    if kind == 'paper':
        return InputBounds()
    if kind == 'min_speed':
        return InputBounds((draw(st.floats(0.01, 0.4)), -0.1, -0.1), (0.4, 0.1, 0.1))
    pairs = []
    for limit in (1.0, 0.5, 0.5):
        lo = draw(st.floats(-limit, limit))
        width = draw(st.one_of(st.just(0.0), st.floats(0.0, limit)))
        pairs.append((lo, lo + width))
    return InputBounds(tuple(p[0] for p in pairs), tuple(p[1] for p in pairs))


# circles [x, y, r] (m) in the robot frame: anywhere (the robot may be inside one) or across its path
obstacles_anywhere = st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.05, 1.0))
obstacles_ahead = st.tuples(st.floats(0.3, 3.0), st.floats(-0.5, 0.5), st.floats(0.05, 0.5))
LANDMARK = np.array([[5.0, -0.2, 0.3], [5.0, 0.2, 0.3], [5.0, 0.2, 0.7], [5.0, -0.2, 0.7]])


solver_cases = dict(
    state=st.tuples(st.floats(-2.0, 6.0), st.floats(-3.0, 3.0), angles, angles).map(np.array),
    box=bounds(), n_p=st.integers(1, 8), nc_frac=st.floats(0.0, 1.0),
    flags=st.tuples(st.booleans(), st.booleans(), st.booleans()),
    obstacles=st.lists(st.one_of(obstacles_anywhere, obstacles_ahead), max_size=3),
    second=st.tuples(st.floats(-1.0, 1.0), st.floats(-0.5, 0.5)))


def check_solver_stays_in_bounds(name, state, box, n_p, nc_frac, flags, obstacles, second):
    """Two consecutive solves (the second from the first one's warm start), robot moved by ``second``."""
    mounting = Mounting()
    n_c = 1 + int(nc_frac * (n_p - 1))
    settings_ = VPCSettings(prediction_horizon=n_p, control_horizon=n_c, bounds=box,
                            terminal_enabled=flags[0], occultation_enabled=flags[1],
                            obstacle_enabled=flags[2], max_iterations=10)
    s_star = pinhole((LANDMARK - [4.0, 0.0, 0.5]) @ camera_axes(0.0), F)[0]
    solver = VPCSolver(make_model(name, mounting, INTRINSICS, T, 2), settings_, s_star)
    lower, upper = np.array(box.lower), np.array(box.upper)
    for shift in ((0.0, 0.0), second):
        s = state + np.array([shift[0], 0.0, shift[1], 0.0])
        feats, depth = measured(s, mounting, LANDMARK)
        assume(np.all(np.isfinite(feats)))
        with np.errstate(all='ignore'):        # non-finite trial predictions are the solver's to reject
            try:
                result = solver.solve(feats, depth, s[3], np.array(obstacles).reshape(-1, 3))
            except ValueError as exc:          # no input within the bounds has a finite prediction
                assert 'prediction is not finite' in str(exc), exc
                return
        assert result.status in STATUSES
        for what, value in (('command', result.command), ('sequence', result.sequence)):
            value = np.asarray(value).reshape(-1, 3)
            assert np.all(np.isfinite(value)), (what, value)
            assert np.all(value >= lower) and np.all(value <= upper), (what, value, box)
        assert result.sequence.shape == (n_c, 3)
        np.testing.assert_array_equal(result.command, result.sequence[0])


@settings(max_examples=100, deadline=None)
@given(name=st.sampled_from(EXACT_MODELS), **solver_cases)
@example(state=np.zeros(4), box=InputBounds((0.2, -0.1, -0.1), (0.4, 0.1, 0.1)), n_p=8, nc_frac=0.3,
         name='global', flags=(False, False, True), obstacles=[(1.0, 0.0, 0.3)], second=(0.0, 0.0))
def test_solver_never_returns_inputs_outside_the_bounds(name, state, box, n_p, nc_frac, flags, obstacles,
                                                        second):
    """Any measurement (landmark in view, off the image or behind), obstacles (robot inside one too).

    The explicit example: a minimum speed of 0.2 m/s and an obstacle across the
    path, where braking to v = 0 would leave the bounds.  The exact models here;
    the local model below.
    """
    check_solver_stays_in_bounds(name, state, box, n_p, nc_frac, flags, obstacles, second)


@settings(max_examples=60, deadline=None)
@given(**solver_cases)
@example(state=np.array([0.0, 0.0, 10.0, 10.0]), box=InputBounds(), n_p=5, nc_frac=0.0,
         flags=(False, False, False), obstacles=[], second=(0.0, 0.5))
def test_solver_with_the_local_model_never_returns_inputs_outside_the_bounds(state, box, n_p, nc_frac,
                                                                             flags, obstacles, second):
    check_solver_stays_in_bounds('local', state, box, n_p, nc_frac, flags, obstacles, second)
