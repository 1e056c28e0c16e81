"""The landmark filter against the exact simulation: motion, bias, variance, consistency.

Truth is independent of the code under test: robot states from the ODE of eq. (2)
(conftest.integrate), the camera frame from its definition and the pinhole model
(conftest.points_in_camera, pinhole), the landmark in the robot frame from the world
geometry.  The noise is the model's: N(0, sigma_f) px on X and Y, depth times
(1 + N(0, sigma_z)).
"""

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import chi2

from conftest import integrate, pinhole, points_in_camera
from vpc_ros.core.closed_loop import make_controller
from vpc_ros.core.command_history import CommandHistory
from vpc_ros.core.landmark_filter import FilteredController, LandmarkFilter
from vpc_ros.core.scenario import ConfigError, build_scenario, load_params, load_scenario

CONFIG = Path(__file__).resolve().parents[1] / 'config'
SIGMA_F, SIGMA_Z = 1.0, 0.05


@pytest.fixture(scope='module')
def scene():
    return load_scenario(CONFIG / 'omega07.yaml')


def measure(sc, state):
    """Exact (features (Nv, 2) px, depths (Nv,) m) of the landmark for a state (4 or 5 values)."""
    return pinhole(points_in_camera(state, sc.mounting, sc.landmark), sc.intrinsics.focal_length)


def in_robot_frame(sc, state):
    """The landmark points (Nv, 3) in the robot frame of ``state``: O_r on the ground, x forward."""
    c, s = np.cos(state[2]), np.sin(state[2])
    d = sc.landmark - np.array([state[0], state[1], 0.0])
    return np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]))


def joints(state):
    return (state[3], state[4]) if len(state) > 4 else state[3]


def new_filter(sc, process_noise=0.0):
    return LandmarkFilter(sc.mounting, sc.intrinsics.focal_length, SIGMA_F, SIGMA_Z, process_noise)


INPUTS = [[0.4, 0.0, 0.0, 0.0], [0.3, 0.1, -0.1, 0.05], [0.0, -0.1, 0.1, -0.05], [0.25, -0.07, 0.0, 0.0]]


@pytest.mark.parametrize('tilt', [0.0, 0.3])
def test_the_prediction_is_the_exact_motion_of_the_points(scene, tilt):
    """Initialised from an exact measurement, predicted over four periods of the inputs above
    (pan and tilt moving too): the points are the exact ones in the robot frame, the estimate
    the exact image at each new state, to round-off."""
    flt = new_filter(scene)
    state = np.array([0.1, -1.4, 0.2, 0.25, tilt])
    flt.correct(*measure(scene, state), joints(state))
    np.testing.assert_allclose(flt.points, in_robot_frame(scene, state), atol=1e-12)
    for q in INPUTS:
        state = integrate(state, [q], scene.delta_t)[-1]
        flt.predict(q[0], q[1], scene.delta_t)
        np.testing.assert_allclose(flt.points, in_robot_frame(scene, state), atol=1e-9)
        features, depth = flt.estimate(joints(state))
        true_f, true_z = measure(scene, state)
        np.testing.assert_allclose(features, true_f, atol=1e-7)
        np.testing.assert_allclose(depth, true_z, atol=1e-9)
        flt.correct(true_f, true_z, joints(state))            # exact measurements leave it exact
        np.testing.assert_allclose(flt.points, in_robot_frame(scene, state), atol=1e-9)
    assert flt.resets == 0


def test_the_measurement_jacobian_is_the_finite_difference_one(scene):
    flt = new_filter(scene)
    state = np.array([0.0, -1.5, 0.1, 0.3, 0.2])
    flt.correct(*measure(scene, state), joints(state))
    h, jac = flt.measure(joints(state))
    for j in range(len(h)):
        num = np.zeros((3, 3))
        for i in range(3):
            step = np.zeros_like(flt.points)
            step[j, i] = 1e-6
            plus = flt.measure(joints(state), flt.points + step)[0][j]
            minus = flt.measure(joints(state), flt.points - step)[0][j]
            num[:, i] = (plus - minus) / 2e-6
        np.testing.assert_allclose(jac[j], num, rtol=1e-6, atol=1e-6)


def monte_carlo(sc, runs, steps, seed, tilt=0.0):
    """Final errors (runs, Nv, 3) m and covariances of the filter, and the raw and filtered
    pixel errors (runs, Nv) of the last step, over random inputs from omega07's start."""
    rng = np.random.default_rng(seed)
    errors, covariances, raw_px, est_px = [], [], [], []
    for _ in range(runs):
        flt = new_filter(sc)
        state = np.append(sc.initial_state[:4], tilt)
        for k in range(steps):
            features, depth = measure(sc, state)
            noisy_f = features + rng.normal(0.0, SIGMA_F, features.shape)
            noisy_z = depth * (1.0 + rng.normal(0.0, SIGMA_Z, depth.shape))
            flt.correct(noisy_f, noisy_z, joints(state))
            if k == steps - 1:
                break
            q = [rng.uniform(0.0, 0.4), rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.0]
            state = integrate(state, [q], sc.delta_t)[-1]
            flt.predict(q[0], q[1], sc.delta_t)
        errors.append(flt.points - in_robot_frame(sc, state))
        covariances.append(flt.covariance)
        raw_px.append(np.linalg.norm(noisy_f - features, axis=1))
        est_px.append(np.linalg.norm(flt.estimate(joints(state))[0] - features, axis=1))
    return np.array(errors), np.array(covariances), np.array(raw_px), np.array(est_px)


@pytest.mark.parametrize('tilt', [0.0, 0.2])
def test_bias_variance_and_consistency_against_the_exact_simulation(scene, tilt):
    """300 runs of 20 steps: the errors are unbiased (each coordinate's mean within 4 standard
    errors of 0), consistent (the NEES sum within the 99.9 % two-sided chi-square interval
    of its 3 Nv runs degrees of freedom) and smaller than a single measurement's."""
    runs = 300
    err, cov, raw_px, est_px = monte_carlo(scene, runs, 20, seed=11, tilt=tilt)
    mean, std = err.mean(axis=0), err.std(axis=0, ddof=1)
    assert np.all(np.abs(mean) < 4.0 * std / np.sqrt(runs)), (mean, std)
    nees = float(np.einsum('rni,rnij,rnj->', err, np.linalg.inv(cov), err))
    dof = 3 * err.shape[0] * err.shape[1]
    assert chi2.ppf(0.0005, dof) < nees < chi2.ppf(0.9995, dof), (nees, dof)
    # the empirical spread matches the filter's own covariance (per coordinate, pooled)
    ratio = err.var(axis=0, ddof=1) / cov.mean(axis=0).diagonal(axis1=-2, axis2=-1)
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio
    assert np.sqrt(np.mean(est_px**2)) < 0.5 * np.sqrt(np.mean(raw_px**2))


def test_a_measurement_the_estimate_cannot_explain_reinitialises(scene):
    flt = new_filter(scene)
    state = np.array([0.0, -1.5, 0.0, 0.3])
    for _ in range(3):
        flt.correct(*measure(scene, state), joints(state))
    assert flt.resets == 0 and flt.nis < 1e-9
    moved = state + [0.3, 0.2, 0.1, 0.0]                     # the robot was carried, unknown to it
    features, depth = measure(scene, moved)
    flt.correct(features, depth, joints(moved))
    assert flt.resets == 1 and flt.nis > chi2.isf(1e-6, 12)
    np.testing.assert_allclose(flt.points, in_robot_frame(scene, moved), atol=1e-12)


def test_the_filtered_controller_predicts_with_its_last_command_and_passes_bad_input_on(scene):
    """The controller sees the estimate; a NaN measurement goes to it unchanged (it stops and says
    why) and the filter keeps its points."""
    seen = []
    inner = SimpleNamespace(solve=lambda f, z, j, o, e: seen.append((f, z, j, e)) or SimpleNamespace(
        command=np.array([0.4, 0.1, 0.0])), reset=lambda: seen.clear())
    ctl = FilteredController(inner, new_filter(scene), scene.delta_t)
    state = np.array([0.0, -1.5, 0.0, 0.3])
    ctl.solve(*measure(scene, state), state[3])
    state = integrate(state, [[0.4, 0.1, 0.0]], scene.delta_t)[-1]
    true_f, true_z = measure(scene, state)
    ctl.solve(true_f + 0.3, true_z, state[3])                # 0.3 px off: the estimate is closer
    assert np.all(np.abs(seen[-1][0] - true_f) < 0.3)
    points = ctl.filter.points.copy()
    bad = true_f.copy()
    bad[0, 0] = np.nan
    ctl.solve(bad, true_z, state[3], (), 0.0)
    assert np.isnan(seen[-1][0][0, 0]) and seen[-1][3] == 0.0
    np.testing.assert_array_equal(ctl.filter.points, points)
    ctl.reset()
    assert ctl.filter.points is None and seen == []


def test_make_controller_filters_when_enabled_and_bad_parameters_are_one_line():
    params = load_params(CONFIG / 'omega07.yaml')
    assert not isinstance(make_controller(build_scenario(params)), FilteredController)
    ctl = make_controller(build_scenario({**params, 'landmark_filter.enabled': True,
                                          'landmark_filter.feature_noise': 0.5}))
    assert isinstance(ctl, FilteredController) and ctl.filter.feature_noise == 0.5
    for name, value, allowed in [('landmark_filter.feature_noise', 0.0, '> 0'),
                                 ('landmark_filter.depth_noise', -0.1, '> 0'),
                                 ('landmark_filter.process_noise', float('nan'), '>= 0')]:
        with pytest.raises(ConfigError) as exc:
            build_scenario({**params, name: value})
        assert str(exc.value) == f'parameter {name} must be {allowed}; got {value}'
    with pytest.raises(ConfigError, match='landmark_filter.enabled must be a bool'):
        load_params(CONFIG / 'omega07.yaml', ['landmark_filter.enabled:=3'])


def test_the_command_history_replays_the_motion_between_stamps():
    history = CommandHistory()
    history.add(1_000_000_000, 0.4, 0.1)
    history.add(1_200_000_000, 0.0, 0.0)
    history.add(1_100_000_000, 0.2, -0.1)                   # out of order: applies from 1.2 s
    segments = history.motion(900_000_000, 1_500_000_000)
    expected = [(0.0, 0.0, 0.1), (0.4, 0.1, 0.2), (0.0, 0.0, 0.0), (0.2, -0.1, 0.3)]
    expected = [s for s in expected if s[2] > 0]
    assert [(v, w) for v, w, _ in segments] == [(v, w) for v, w, _ in expected]
    np.testing.assert_allclose([d for *_, d in segments], [d for *_, d in expected], atol=1e-12)
    assert history.motion(1_500_000_000, 1_500_000_000) == []
    assert history.motion(1_300_000_000, 1_400_000_000) == [(0.2, -0.1, pytest.approx(0.1))]


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'benchmarks'))
import robustness_study as rs  # noqa: E402


def test_with_the_filter_a_noisy_run_converges_where_without_it_stops_short():
    """Seed 0, start 36 of the robustness study (1 px, 5 % noise): raw measurements end held by
    the stall watchdog more than 2 px from S*; with the filter the run converges (< 1 px)."""
    rs._init_worker('omega07', [])
    raw = rs.run_start(36, 0, ('noisy',), 1.0, 0.05)['conditions']['noisy']
    rs._init_worker('omega07', ['landmark_filter.enabled:=true'])
    filtered = rs.run_start(36, 0, ('noisy',), 1.0, 0.05)['conditions']['noisy']
    assert not raw['converged'] and raw['final_feature_error_px'] > 2.0 and raw['stall_steps'] > 0
    assert filtered['converged'] and filtered['final_feature_error_px'] < 1.0 and not filtered['collision']
    errors = filtered['measurement_errors']
    assert errors['estimate_px_median'] < errors['raw_px_median']
    assert errors['estimate_depth_median'] < 0.5 * errors['raw_depth_median']


def test_the_motion_noise_grows_with_the_distance_and_the_angle_turned(scene):
    """Hand computation: over one period the variance of each coordinate grows by
    k^2 (c^2 + a^2 r^2) + q^2 dt (c the chord, a the angle turned, r the point's horizontal
    distance from O_r after the motion), nothing at rest without process noise."""
    k, q = 0.02, 0.001
    flt = LandmarkFilter(scene.mounting, scene.intrinsics.focal_length, SIGMA_F, SIGMA_Z, q, k)
    state = np.array([0.0, -1.5, 0.0, 0.3])
    flt.correct(*measure(scene, state), joints(state))
    for v, w in ((0.4, 0.0), (0.3, 0.1), (0.0, -0.1), (0.0, 0.0)):
        before = flt.covariance.copy()
        a = w * scene.delta_t
        rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        chord = 2.0 * v / w * np.sin(a / 2.0) if w else v * scene.delta_t
        flt.predict(v, w, scene.delta_t)
        r2 = np.sum(flt.points[:, :2]**2, axis=1)
        added = k**2 * (chord**2 + a**2 * r2) + q**2 * scene.delta_t
        expected = rot.T @ before @ rot + added[:, None, None] * np.eye(3)
        np.testing.assert_allclose(flt.covariance, expected, rtol=1e-12, atol=1e-18)
    flt.process_noise = 0.0
    before = flt.covariance.copy()
    flt.predict(0.0, 0.0, scene.delta_t)
    np.testing.assert_array_equal(flt.covariance, before)


def test_a_goal_latch_the_refined_estimate_disowns_is_released():
    """The guard latched the goal on an estimate within 1 px; a later estimate 1.5 px from S* lets
    the VPC plan again (and forgets the stall watchdog's best error)."""
    sc = load_scenario(CONFIG / 'omega07.yaml', ['landmark_filter.enabled:=true'])
    ctl = make_controller(sc)
    s_star = sc.desired_features()
    ctl.controller._goal = True                              # as after a step within the threshold
    ctl.controller.stall.best = 0.9
    close = s_star + 0.2                                     # 0.57 px from S*: stays at the goal
    assert ctl._release_goal(close) is None and ctl.controller.at_goal
    far = s_star + np.array([0.75, 0.0])                     # 1.5 px: released
    ctl._release_goal(far)
    assert not ctl.controller.at_goal and ctl.controller.stall.best == np.inf


def test_the_stall_watchdog_counts_progress_towards_the_goal_latch():
    """With goal = 1 px, a run at 1.4 px closing in at 0.01 px/s is not stopped (it needs half its
    distance to the goal, 0.2 px, then 0.1 px, within the 30 s); without a goal it needs 0.5 px
    and is stopped."""
    from vpc_ros.core.safety import Stall
    desired = np.zeros((1, 2))
    errors = np.linspace(1.4, 1.1, 61) - 1e-9               # 0.3 px in 30 s (T_s = 0.5 s)
    with_goal, without = Stall(30.0, 0.5, desired, goal=1.0), Stall(30.0, 0.5, desired)
    stops = [[s.check(np.array([[e, 0.0]]), 0.5) for e in errors] for s in (with_goal, without)]
    assert not any(stops[0])
    assert any(stops[1])


def test_exact_measurements_through_the_filter_leave_the_tilt_joint_run_unchanged():
    """config/pan_tilt.yaml (a tilt joint, 5-value states, n_u = 4): fed exact measurements, the
    filtered loop follows the unfiltered one: the same steps, the final state within 1e-3 m and
    rad (the estimate equals the measurement to round-off, and the SQP, which stops at its
    tolerances, turns a round-off difference of its input into one of that order over 64 steps)."""
    from vpc_ros.core.closed_loop import run_closed_loop
    runs = [run_closed_loop(load_scenario(CONFIG / 'pan_tilt.yaml', extra)) for extra in
            ([], ['landmark_filter.enabled:=true'])]
    assert runs[0].converged and runs[1].converged
    assert len(runs[0].steps) == len(runs[1].steps)
    np.testing.assert_allclose(runs[1].final_state, runs[0].final_state, atol=1e-3)
    assert len(runs[1].final_state) == 5
