"""The three prediction models of section 4 against an exact simulation of the robot and camera.

Truth: integrate eq. (2) numerically, place the camera on the robot, express
the known world points in the camera frame and project them (pinhole).
"""

import zlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import (OMEGA_MAX, SAMPLING_TIME, V_MAX, assert_jacobian_close, camera_position,
                      central_difference, integrate, pinhole, points_in_camera, to_robot_frame)
from vpc_ros.core.camera import Intrinsics, Mounting
from vpc_ros.core.kinematics import Rollout, hold_last
from vpc_ros.core.prediction import MODEL_NAMES, make_model

F = 400.0
INTRINSICS = Intrinsics(F, 640, 480)
MOUNTINGS = (Mounting(), Mounting(0.2, 0.07, -0.03, 0.8), Mounting(0.0, 0.0, 0.0, 0.4))
EXACT_MODELS = ('global', 'closed_form')


def seed_of(*labels):
    """A reproducible seed from test labels (str hashes change between runs)."""
    return zlib.crc32(repr(labels).encode())


def random_inputs(rng, n, special=None):
    """Inputs within the paper's bounds; ``special`` fixes omega_r on every other step."""
    q = np.column_stack((rng.uniform(0.0, V_MAX, n), rng.uniform(-OMEGA_MAX, OMEGA_MAX, n),
                         rng.uniform(-OMEGA_MAX, OMEGA_MAX, n)))
    if special == 'all_zero':
        q[:, 1] = 0.0
    elif special is not None:
        q[::2, 1] = special
    return q


def random_scene(rng, mounting, n_p, special=None, max_tries=200):
    """State at k, world landmark points, inputs, and the exact simulated horizon.

    Landmarks start 2.5-8 m in front of the camera within about 30 deg of the
    axis; scenes where a point would come closer than 0.5 m are redrawn.
    """
    for _ in range(max_tries):
        state = np.concatenate((rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi, 2)))
        origin = camera_position(state, mounting.delta_rp, mounting.c_x, mounting.c_y)
        nv = int(rng.integers(1, 6))
        bearing = state[2] + state[3] + rng.uniform(-0.5, 0.5, nv)
        r = rng.uniform(2.5, 8.0, nv)
        world = np.column_stack((origin[0] + r * np.cos(bearing), origin[1] + r * np.sin(bearing),
                                 mounting.height + rng.uniform(-0.6, 0.6, nv)))
        q = random_inputs(rng, n_p, special)
        exact = simulate(state, world, mounting, q)
        if exact['depth'].min() > 0.5:
            return state, world, q, exact
    raise AssertionError('no valid scene drawn')


def simulate(state, world, mounting, q):
    """The exact horizon: measured S(k), z(k) and the truth for p = k+1..k+Np."""
    states = integrate(state, q, SAMPLING_TIME)
    feats0, z0 = pinhole(points_in_camera(state, mounting, world), F)
    feats, depth = zip(*(pinhole(points_in_camera(s, mounting, world), F) for s in states))
    cams = np.array([camera_position(s, mounting.delta_rp, mounting.c_x, mounting.c_y)
                     for s in states])
    return dict(features0=feats0, depth0=z0, theta_p=state[3], features=np.array(feats),
                depth=np.array(depth), base_xy=to_robot_frame(states[:, :2], state),
                camera_pose=np.column_stack((to_robot_frame(cams, state),
                                             states[:, 2] + states[:, 3] - state[2])))


def predict(model, exact, q, derivatives=False):
    return model.predict(exact['features0'], exact['depth0'], exact['theta_p'], q, derivatives)


# -- exact models against the exact simulation ----------------------------------------------

@pytest.mark.parametrize('name', EXACT_MODELS)
@pytest.mark.parametrize('mounting', MOUNTINGS)
@pytest.mark.parametrize('special', (None, 0.0, 1e-12, 'all_zero'))
def test_exact_models_equal_simulation(name, mounting, special):
    rng = np.random.default_rng(seed_of(name, special))
    model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME)
    for _ in range(4):
        n_p = int(rng.integers(5, 16))
        state, world, q, exact = random_scene(rng, mounting, n_p, special)
        pred = predict(model, exact, q)
        assert pred.features.shape == exact['features'].shape
        np.testing.assert_allclose(pred.features, exact['features'], rtol=0, atol=1e-7)
        np.testing.assert_allclose(pred.depth, exact['depth'], rtol=0, atol=1e-9)
        np.testing.assert_allclose(pred.base_xy, exact['base_xy'], rtol=0, atol=1e-9)
        np.testing.assert_allclose(pred.camera_pose, exact['camera_pose'], rtol=0, atol=1e-9)
        assert pred.d_features is None and pred.d_base_xy is None


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), name=st.sampled_from(EXACT_MODELS),
       special=st.sampled_from((None, 0.0, 1e-12)))
def test_exact_models_equal_simulation_random(seed, name, special):
    rng = np.random.default_rng(seed)
    mounting = Mounting(rng.uniform(0, 0.3), rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1),
                        rng.uniform(0.2, 1.0))
    model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME)
    state, world, q, exact = random_scene(rng, mounting, int(rng.integers(5, 16)), special)
    pred = predict(model, exact, q)
    np.testing.assert_allclose(pred.features, exact['features'], rtol=0, atol=1e-7)
    np.testing.assert_allclose(pred.base_xy, exact['base_xy'], rtol=0, atol=1e-9)
    np.testing.assert_allclose(pred.camera_pose, exact['camera_pose'], rtol=0, atol=1e-9)


@pytest.mark.parametrize('name', MODEL_NAMES)
def test_base_path_and_camera_pose_of_every_model(name):
    """base_xy and camera_pose come from the exact base motion whatever the feature model."""
    rng = np.random.default_rng(11)
    mounting = Mounting(0.2, 0.07, -0.03, 0.8)
    model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME, 4)
    state, world, q, exact = random_scene(rng, mounting, 12, 0.0)
    pred = predict(model, exact, q, derivatives=True)
    np.testing.assert_allclose(pred.base_xy, exact['base_xy'], rtol=0, atol=1e-9)
    np.testing.assert_allclose(pred.camera_pose, exact['camera_pose'], rtol=0, atol=1e-9)


@pytest.mark.parametrize('name', EXACT_MODELS)
def test_pure_translation_hand_computed(name):
    """Pan straight, 0.4 m/s for 2 x 0.5 s: the camera moves 0.2 m along its axis each step."""
    mounting = Mounting(0.1, 0.05, 0.0, 0.5)
    model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME)
    # camera-frame points (x, y, z) = (0.1, 0.5, 4.0) and (-0.2, -0.3, 3.0)
    feats = np.array([[F * 0.1 / 4.0, F * 0.5 / 4.0], [F * -0.2 / 3.0, F * -0.3 / 3.0]])
    pred = model.predict(feats, [4.0, 3.0], 0.0, [[0.4, 0.0, 0.0]] * 2, derivatives=False)
    np.testing.assert_allclose(pred.depth, [[3.8, 2.8], [3.6, 2.6]], atol=1e-12)
    np.testing.assert_allclose(pred.features[0], [[F * 0.1 / 3.8, F * 0.5 / 3.8],
                                                  [F * -0.2 / 2.8, F * -0.3 / 2.8]], atol=1e-10)
    np.testing.assert_allclose(pred.features[1], [[F * 0.1 / 3.6, F * 0.5 / 3.6],
                                                  [F * -0.2 / 2.6, F * -0.3 / 2.6]], atol=1e-10)
    np.testing.assert_allclose(pred.base_xy, [[0.2, 0.0], [0.4, 0.0]], atol=1e-15)
    np.testing.assert_allclose(pred.camera_pose, [[0.35, 0.0, 0.0], [0.55, 0.0, 0.0]], atol=1e-15)


@pytest.mark.parametrize('name', EXACT_MODELS)
def test_pure_pan_rotation_hand_computed(name):
    """Camera on the pan axis (c_x = c_y = 0), pan at 0.1 rad/s: rotation about O_c only.

    Turning left by alpha moves a point on the axis to y = -z sin(alpha), z cos(alpha):
    Y = -f tan(alpha); X scales by 1 / cos(alpha).
    """
    mounting = Mounting(0.3, 0.0, 0.0, 0.5)
    model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME)
    pred = model.predict([[20.0, 0.0]], [5.0], 0.2, [[0.0, 0.0, 0.1]] * 3, derivatives=False)
    alpha = 0.05 * np.arange(1, 4)
    np.testing.assert_allclose(pred.features[:, 0, 1], -F * np.tan(alpha), atol=1e-10)
    np.testing.assert_allclose(pred.features[:, 0, 0], 20.0 / np.cos(alpha), atol=1e-10)
    np.testing.assert_allclose(pred.depth[:, 0], 5.0 * np.cos(alpha), atol=1e-12)
    np.testing.assert_allclose(pred.base_xy, 0.0, atol=1e-15)
    np.testing.assert_allclose(pred.camera_pose, np.column_stack(
        (np.full(3, 0.3), np.zeros(3), 0.2 + alpha)), atol=1e-15)


# -- the local model: an approximation that converges ---------------------------------------

def test_local_model_error_decreases_with_substeps():
    """Moderate scene: the default landmark 5 m ahead, Np = 10, random inputs in the bounds."""
    rng = np.random.default_rng(12)
    mounting = Mounting()
    world = np.array([[5.0, -0.2, 0.3], [5.0, 0.2, 0.3], [5.0, 0.2, 0.7], [5.0, -0.2, 0.7]])
    state = np.array([0.0, 0.3, 0.05, -0.1])
    cases = [random_inputs(rng, 10), random_inputs(rng, 10, 'all_zero'),
             random_inputs(rng, 10, 1e-12)]
    errors = {}
    for substeps in (1, 4, 16, 64):
        model = make_model('local', mounting, INTRINSICS, SAMPLING_TIME, substeps)
        worst = 0.0
        for q in cases:
            exact = simulate(state, world, mounting, q)
            pred = predict(model, exact, q)
            worst = max(worst, float(np.abs(pred.features - exact['features']).max()))
        errors[substeps] = worst
    print('local model max feature error (px) by substeps:',
          ', '.join(f'{k}: {v:.3e}' for k, v in errors.items()))
    values = list(errors.values())
    assert all(a > b for a, b in zip(values, values[1:])), errors
    assert errors[64] < 1.0, errors
    # explicit Euler is first order: 4 times the sub-steps, about a quarter of the error
    assert all(a / b > 3.0 for a, b in zip(values, values[1:])), errors


# -- derivatives against central finite differences ------------------------------------------

@pytest.mark.parametrize('name', MODEL_NAMES)
@pytest.mark.parametrize('special', (None, 0.0, 'all_zero'))
def test_model_derivatives_equal_finite_differences(name, special):
    rng = np.random.default_rng(seed_of(name, special, 'd'))
    for mounting in MOUNTINGS[:2]:
        model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME, 8)
        n_p = int(rng.integers(5, 11))
        state, world, q, exact = random_scene(rng, mounting, n_p, special)
        pred = predict(model, exact, q, derivatives=True)
        nv = exact['features0'].shape[0]
        assert pred.d_features.shape == (n_p, nv, 2, n_p, 3)
        assert pred.d_base_xy.shape == (n_p, 2, n_p, 3)
        fd_feat = central_difference(lambda qq: predict(model, exact, qq).features, q, 1e-6)
        fd_xy = central_difference(lambda qq: predict(model, exact, qq).base_xy, q, 1e-6)
        assert_jacobian_close(pred.d_features, fd_feat, 3 * n_p, 1e-5, f'{name} d_features')
        assert_jacobian_close(pred.d_base_xy, fd_xy, 3 * n_p, 1e-5, f'{name} d_base_xy')
        fd_z = central_difference(lambda qq: predict(model, exact, qq).depth, q, 1e-6)
        assert pred.d_depth.shape == (n_p, nv, n_p, 3)
        assert_jacobian_close(pred.d_depth, fd_z, 3 * n_p, 1e-5, f'{name} d_depth')
        # causality: Q(k+j) cannot change the prediction at k+p for j >= p
        for p in range(1, n_p + 1):
            assert np.all(pred.d_features[p - 1, :, :, p:, :] == 0.0), (name, p)


@pytest.mark.parametrize('name', MODEL_NAMES)
def test_model_derivatives_with_pan_offsets_at_straight_motion(name):
    """Offsets c_y != 0 and omega_r = 0 everywhere, pan moving: the terms that cancel elsewhere."""
    rng = np.random.default_rng(13)
    mounting = Mounting(0.15, 0.1, 0.08, 0.6)
    model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME, 8)
    state, world, q, exact = random_scene(rng, mounting, 6, 'all_zero')
    pred = predict(model, exact, q, derivatives=True)
    fd_feat = central_difference(lambda qq: predict(model, exact, qq).features, q, 1e-6)
    assert_jacobian_close(pred.d_features, fd_feat, 18, 1e-5, f'{name} d_features')


@pytest.mark.parametrize('name', MODEL_NAMES)
@pytest.mark.parametrize('blocks', ('hold_last', 'blocked'))
def test_model_derivatives_with_respect_to_free_inputs(name, blocks):
    """Derivatives for a control horizon (last input held) and for move blocking, against
    central differences of the prediction as a function of the free inputs U, Q(j) = U(free[j])."""
    rng = np.random.default_rng(seed_of(name, blocks, 'free'))
    model = make_model(name, MOUNTINGS[0], INTRINSICS, SAMPLING_TIME, 8)
    n_p = 9
    state, world, q, exact = random_scene(rng, MOUNTINGS[0], n_p)
    free = hold_last(n_p, 4) if blocks == 'hold_last' else np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    m = int(free[-1]) + 1
    u = q[:m]

    def predicted(uu, derivatives=False):
        return model.predict(exact['features0'], exact['depth0'], exact['theta_p'], uu[free], derivatives,
                             free)

    pred = predicted(u, True)
    assert pred.d_features.shape == (n_p, len(world), 2, m, 3)
    for key, d in (('features', pred.d_features), ('base_xy', pred.d_base_xy), ('depth', pred.d_depth)):
        fd = central_difference(lambda uu, k=key: getattr(predicted(uu), k), u, 1e-6)
        assert_jacobian_close(d, fd, 3 * m, 1e-5, f'{name} {blocks} d_{key}')


@pytest.mark.parametrize('blocks', ('one_per_step', 'hold_last', 'blocked'))
def test_compiled_global_model_base_motion_equals_rollout(blocks):
    """The global model's compiled pass integrates the base as kinematics.Rollout does (numpy,
    tested against the exact step and finite differences): same path, derivatives to rounding."""
    rng = np.random.default_rng(seed_of('compiled', blocks))
    model = make_model('global', MOUNTINGS[1], INTRINSICS, SAMPLING_TIME)
    n_p = 9
    _, _, q, exact = random_scene(rng, MOUNTINGS[1], n_p, special=0.0)
    free = {'one_per_step': np.arange(n_p), 'hold_last': hold_last(n_p, 4),
            'blocked': np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])}[blocks]
    q = q[free]
    pred = model.predict(exact['features0'], exact['depth0'], exact['theta_p'], q, True, free)
    roll = Rollout((0.0, 0.0, 0.0, exact['theta_p']), q, SAMPLING_TIME, True, free)
    np.testing.assert_allclose(pred.base_xy, roll.xy, rtol=0, atol=1e-14)
    np.testing.assert_allclose(pred.d_base_xy, roll.dxy_dq, rtol=0, atol=1e-14)
    np.testing.assert_allclose(pred.camera_pose[:, 2], roll.theta_r + roll.theta_p, rtol=0, atol=1e-14)


def test_global_model_rejects_a_bad_free_index():
    model = make_model('global', MOUNTINGS[0], INTRINSICS, SAMPLING_TIME)
    q = np.full((3, 3), 0.1)
    for free in ([0, 2, 2], [1, 1, 1], [0, 1]):
        with pytest.raises(ValueError, match='free must be a non-decreasing index'):
            model.predict([[10.0, 5.0]], [3.0], 0.0, q, True, free)


def assert_gram_blocks(gram_blocks, truth, n_u, n_g, tol):
    """gram_blocks' shapes, and its blocks (i, c), i < c, B_i' W_c and diagonal blocks D_c equal
    those of the Gram matrix ``truth``."""
    b_gen, w_gen, diag = gram_blocks
    m = truth.shape[0] // n_u
    assert b_gen.shape == w_gen.shape == (m, n_g, n_u) and diag.shape == (m, n_u, n_u)
    for i in range(m):
        rows = slice(n_u * i, n_u * i + n_u)
        np.testing.assert_allclose(diag[i], truth[rows, rows], rtol=0, atol=tol)
        for c in range(i + 1, m):
            np.testing.assert_allclose(b_gen[i].T @ w_gen[c], truth[rows, n_u * c:n_u * c + n_u],
                                       rtol=0, atol=tol)


def assert_weighted_gram(predict_with, pred, jac, rng, n_u, n_g):
    """predict_with(weights) (the cost's weight of each step) gives the same prediction as
    ``pred`` and the Gram matrix J' W J, W the weights repeated over each step's rows of J."""
    n_p = pred.features.shape[0]
    weights = rng.uniform(0.01, 2.0, n_p)
    weighted = predict_with(weights)
    for key in ('features', 'depth', 'd_features', 'd_depth', 'd_base_xy'):
        np.testing.assert_array_equal(getattr(weighted, key), getattr(pred, key), err_msg=key)
    truth = jac.T @ (np.repeat(weights, jac.shape[0] // n_p)[:, None] * jac)
    tol = 1e-12 * np.abs(truth).max()
    np.testing.assert_allclose(weighted.feature_gram(), truth, rtol=0, atol=tol)
    assert_gram_blocks(weighted.gram_blocks, truth, n_u, n_g, tol)
    with pytest.raises(ValueError, match='weights must be one per step'):
        predict_with(weights[1:])


@pytest.mark.parametrize('blocks', ('one_per_step', 'hold_last', 'blocked', 'one_input'))
@pytest.mark.parametrize('special', (None, 0.0))
def test_global_model_feature_gram_equals_the_jacobian_product(blocks, special):
    """The compiled pass's J'J (factorised over the steps), assembled from its semi-separable
    form, equals the product of its d_features, themselves checked against finite differences
    above, and so do its blocks (i, c), i < c, B_i' W_c and its diagonal blocks; the other
    models leave it to the solver."""
    rng = np.random.default_rng(seed_of('gram', blocks, special))
    n_p = 12
    free = {'one_per_step': np.arange(n_p), 'hold_last': hold_last(n_p, 5), 'one_input': np.zeros(n_p, int),
            'blocked': np.array([0, 0, 1, 1, 1, 2, 3, 3, 4, 4, 4, 4])}[blocks]
    for mounting in MOUNTINGS:
        model = make_model('global', mounting, INTRINSICS, SAMPLING_TIME)
        _, _, q, exact = random_scene(rng, mounting, n_p, special)
        q = q[free]
        pred = model.predict(exact['features0'], exact['depth0'], exact['theta_p'], q, True, free)
        jac = pred.d_features.reshape(-1, 3 * (int(free[-1]) + 1))
        truth = jac.T @ jac
        tol = 1e-12 * np.abs(truth).max()
        assert pred.feature_gram().shape == truth.shape
        np.testing.assert_allclose(pred.feature_gram(), truth, rtol=0, atol=tol)
        assert_gram_blocks(pred.gram_blocks, truth, 3, 6, tol)
        assert model.predict(exact['features0'], exact['depth0'], exact['theta_p'], q, False,
                             free).gram_blocks is None
        assert_weighted_gram(lambda w: model.predict(exact['features0'], exact['depth0'], exact['theta_p'],
                                                     q, True, free, w), pred, jac, rng, 3, 6)
    for name in set(MODEL_NAMES) - {'global'}:
        model = make_model(name, MOUNTINGS[0], INTRINSICS, SAMPLING_TIME, 4)
        assert predict(model, exact, q, derivatives=True).gram_blocks is None


# -- the tilt joint: the global and local models with the full camera pose ------------------

def random_tilt_scene(rng, mounting, n_p, n_u, special=None, max_tries=200):
    """As random_scene with a tilt theta_t (fixed when n_u = 3, driven by omega_t when 4).

    Landmark points lie within about 25 deg of the tilted optical axis, 2.5-8 m away (some
    high above or below the camera); the truth integrates omega_t and tilts F_c (conftest).
    """
    for _ in range(max_tries):
        state = np.concatenate((rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi, 2),
                                rng.uniform(-0.7, 0.7, 1)))
        origin = np.append(camera_position(state[:4], mounting.delta_rp, mounting.c_x, mounting.c_y),
                           mounting.height)
        nv = int(rng.integers(1, 6))
        bearing = state[2] + state[3] + rng.uniform(-0.4, 0.4, nv)
        down = state[4] + rng.uniform(-0.4, 0.4, nv)
        r = rng.uniform(2.5, 8.0, nv)
        world = origin + r[:, None] * np.column_stack((np.cos(down) * np.cos(bearing),
                                                       np.cos(down) * np.sin(bearing), -np.sin(down)))
        q = random_inputs(rng, n_p, special)
        if n_u == 4:
            q = np.column_stack((q, rng.uniform(-OMEGA_MAX, OMEGA_MAX, n_p)))
        states = integrate(state, q, SAMPLING_TIME)
        feats0, z0 = pinhole(points_in_camera(state, mounting, world), F)
        feats, depth = zip(*(pinhole(points_in_camera(s, mounting, world), F) for s in states))
        if np.min(depth) > 0.5:
            return state, q, dict(features0=feats0, depth0=z0, joints=(state[3], state[4]),
                                  features=np.array(feats), depth=np.array(depth),
                                  base_xy=to_robot_frame(states[:, :2], state))
    raise AssertionError('no valid scene drawn')


@pytest.mark.parametrize('n_u', (3, 4))
@pytest.mark.parametrize('mounting', MOUNTINGS)
@pytest.mark.parametrize('special', (None, 0.0, 1e-12, 'all_zero'))
def test_tilted_global_model_equals_simulation(n_u, mounting, special):
    rng = np.random.default_rng(seed_of('tilt', n_u, special))
    model = make_model('global', mounting, INTRINSICS, SAMPLING_TIME)
    for _ in range(4):
        state, q, exact = random_tilt_scene(rng, mounting, int(rng.integers(1, 12)), n_u, special)
        pred = model.predict(exact['features0'], exact['depth0'], exact['joints'], q, False)
        np.testing.assert_allclose(pred.features, exact['features'], rtol=0, atol=1e-6)
        np.testing.assert_allclose(pred.depth, exact['depth'], rtol=0, atol=1e-9)
        np.testing.assert_allclose(pred.base_xy, exact['base_xy'], rtol=0, atol=1e-9)


@pytest.mark.parametrize('n_u', (3, 4))
def test_tilted_local_model_error_decreases_with_substeps(n_u):
    rng = np.random.default_rng(seed_of('tilt local', n_u))
    mounting = Mounting(0.2, 0.07, -0.03, 0.8)
    state, q, exact = random_tilt_scene(rng, mounting, 6, n_u)
    errors = []
    for substeps in (5, 20, 80):
        model = make_model('local', mounting, INTRINSICS, SAMPLING_TIME, substeps)
        pred = model.predict(exact['features0'], exact['depth0'], exact['joints'], q, False)
        errors.append(np.abs(pred.features - exact['features']).max())
    # explicit Euler: first order, the error about 4 times smaller for 4 times more sub-steps
    assert errors[0] > 2.5 * errors[1] > 6.0 * errors[2], errors
    assert errors[2] < 0.5, errors


@pytest.mark.parametrize('name', ('global', 'local'))
@pytest.mark.parametrize('n_u', (3, 4))
@pytest.mark.parametrize('special', (None, 0.0, 1e-12))
def test_tilted_model_derivatives_equal_finite_differences(name, n_u, special):
    rng = np.random.default_rng(seed_of('tilt d', name, n_u, special))
    mounting = Mounting(0.2, 0.07, -0.03, 0.8)
    model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME, 4)
    n_p, n_c = 7, 4
    free = hold_last(n_p, n_c)
    state, q, exact = random_tilt_scene(rng, mounting, n_p, n_u, special)
    u = q[:n_c]
    pred = model.predict(exact['features0'], exact['depth0'], exact['joints'], u[free], True, free)
    assert pred.d_features.shape == (n_p, len(exact['depth0']), 2, n_c, n_u)
    assert (pred.gram_blocks is None) == (name == 'local')     # the solver's dense path: local

    def field(key):
        return lambda uu: getattr(model.predict(exact['features0'], exact['depth0'], exact['joints'],
                                                uu[free], False), key)

    for key, analytic, h in (('features', pred.d_features, 1e-6), ('depth', pred.d_depth, 1e-6),
                             ('base_xy', pred.d_base_xy, 1e-6)):
        fd = central_difference(field(key), u, h)
        assert_jacobian_close(analytic, fd, n_c * n_u, 1e-5, f'{name} d {key}')
    # d / d omega_t is non-zero exactly when omega_t is an input
    if n_u == 4:
        assert np.abs(pred.d_features[..., 3]).max() > 1.0


@pytest.mark.parametrize('blocks', ('one_per_step', 'hold_last', 'blocked', 'one_input'))
@pytest.mark.parametrize('n_u', (3, 4))
@pytest.mark.parametrize('special', (None, 0.0))
def test_tilted_global_model_feature_gram_equals_the_jacobian_product(blocks, n_u, special):
    """With a tilt (fixed, n_u = 3, or driven by omega_t, n_u = 4) the compiled pass's J'J in
    semi-separable form (n_u + 1 generators), assembled, equals the product of its d_features
    (themselves checked against finite differences above), and so do its blocks; none
    without the derivatives."""
    rng = np.random.default_rng(seed_of('tilt gram', blocks, n_u, special))
    n_p = 12
    free = {'one_per_step': np.arange(n_p), 'hold_last': hold_last(n_p, 5), 'one_input': np.zeros(n_p, int),
            'blocked': np.array([0, 0, 1, 1, 1, 2, 3, 3, 4, 4, 4, 4])}[blocks]
    for mounting in MOUNTINGS:
        model = make_model('global', mounting, INTRINSICS, SAMPLING_TIME)
        for _ in range(2):
            _, q, exact = random_tilt_scene(rng, mounting, n_p, n_u, special)
            q = q[free]
            pred = model.predict(exact['features0'], exact['depth0'], exact['joints'], q, True, free)
            jac = pred.d_features.reshape(-1, n_u * (int(free[-1]) + 1))
            truth = jac.T @ jac
            tol = 1e-12 * np.abs(truth).max()
            assert pred.feature_gram().shape == truth.shape
            np.testing.assert_allclose(pred.feature_gram(), truth, rtol=0, atol=tol)
            assert_gram_blocks(pred.gram_blocks, truth, n_u, n_u + 1, tol)
            assert model.predict(exact['features0'], exact['depth0'], exact['joints'], q, False,
                                 free).gram_blocks is None
            assert_weighted_gram(lambda w: model.predict(exact['features0'], exact['depth0'], exact['joints'],
                                                         q, True, free, w), pred, jac, rng, n_u, n_u + 1)


@pytest.mark.parametrize('name', ('global', 'local'))
def test_no_tilt_is_the_pan_only_path(name):
    """(theta_p, 0.0) with 3 inputs runs the pan-only code bit-for-bit; the tilted code with
    theta_t = 0 agrees with it to round-off (a different path: numpy / the full matrix)."""
    rng = np.random.default_rng(seed_of('tilt 0', name))
    mounting = Mounting(0.2, 0.07, -0.03, 0.8)
    model = make_model(name, mounting, INTRINSICS, SAMPLING_TIME, 6)
    state, world, q, exact = random_scene(rng, mounting, 9)
    free = hold_last(9, 5)
    old = model.predict(exact['features0'], exact['depth0'], exact['theta_p'], q[free], True, free)
    same = model.predict(exact['features0'], exact['depth0'], (exact['theta_p'], 0.0), q[free], True, free)
    for key in ('features', 'depth', 'base_xy', 'camera_pose', 'd_features', 'd_depth', 'd_base_xy'):
        np.testing.assert_array_equal(getattr(same, key), getattr(old, key), err_msg=key)
    tilted = model._predict_tilt(exact['features0'], exact['depth0'], exact['theta_p'], 0.0, q[free],
                                 True, free, np.ones(9))
    np.testing.assert_allclose(tilted[0], old.features, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(tilted[1], old.depth, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(tilted[4], old.d_features, rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(tilted[5], old.d_depth, rtol=1e-9, atol=1e-10)
    # omega_t = 0 as a 4th input predicts the same features, and adds a derivative column
    four = model.predict(exact['features0'], exact['depth0'], exact['theta_p'],
                         np.column_stack((q, np.zeros(len(q))))[free], True, free)
    np.testing.assert_allclose(four.features, old.features, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(four.d_features[..., :3], old.d_features, rtol=1e-9, atol=1e-8)


def test_closed_form_model_refuses_a_tilt():
    rng = np.random.default_rng(3)
    mounting = Mounting()
    model = make_model('closed_form', mounting, INTRINSICS, SAMPLING_TIME)
    state, world, q, exact = random_scene(rng, mounting, 4)
    with_omega_t = np.column_stack((q, np.zeros(len(q))))
    for joints, inputs in (((exact['theta_p'], 0.1), q), (exact['theta_p'], with_omega_t)):
        with pytest.raises(ValueError, match='horizontal optical axis'):
            model.predict(exact['features0'], exact['depth0'], joints, inputs)
