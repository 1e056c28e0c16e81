"""IBVS, the baseline law: against a numerical Jacobian of the exact kinematics, in closed loop,
and through vpc_run.

The reference Jacobian of S with respect to Q is the central difference of the
landmark projected (conftest.pinhole) from the state integrated (conftest.integrate_for)
for +-h seconds under each unit input: it shares no code with camera.py's
interaction matrices nor with the robot Jacobian (16).
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import integrate_for, pinhole, points_in_camera
from vpc_ros.core.closed_loop import make_controller, measure_features, run_closed_loop
from vpc_ros.core.ibvs import bounded_command, feature_jacobian
from vpc_ros.core.scenario import ConfigError, load_scenario
from vpc_ros.tools.run import resolve_config
from vpc_ros.tools.trajectory_file import read_csv

BIN = Path(sys.executable).parent


def numerical_jacobian(scenario, state, h=1e-5):
    """d S / dt per input (2 Nv, n_u), central differences through the exact kinematics."""
    n_u = scenario.n_inputs
    cols = []
    for i in range(n_u):
        q = np.zeros(n_u)
        q[i] = 1.0
        ends = []
        for t in (h, -h):
            s = integrate_for(state if n_u == 4 else state[:4], q, t)
            full = np.append(s, state[4]) if len(s) == 4 else s
            ends.append(pinhole(points_in_camera(full, scenario.mounting, scenario.landmark),
                                scenario.intrinsics.focal_length)[0].reshape(-1))
        cols.append((ends[0] - ends[1]) / (2.0 * h))
    return np.column_stack(cols)


def hand_law(jac, error, gain, lower, upper):
    """-gain J^+ e with v held at 0 when the law asks v < 0 = its lower bound, scaled into the box."""
    q = -gain * np.linalg.lstsq(jac, error, rcond=None)[0]
    if q[0] < 0.0 and lower[0] == 0.0:
        q = np.concatenate(([0.0], -gain * np.linalg.lstsq(jac[:, 1:], error, rcond=None)[0]))
    scale = min([1.0] + [hi / x for x, hi in zip(q, upper) if x > hi]
                + [lo / x for x, lo in zip(q, lower) if x < lo])
    return q * scale


def scene(*overrides):
    return load_scenario(resolve_config('omega03'), ['controller.law:=ibvs', *overrides])


@pytest.mark.parametrize('state', [
    [3.9, -0.9, 3.0, -2.3, 0.0],      # omega03's scene, part way
    [4.3, -1.0, 3.14, -2.18, 0.0],    # omega03's start
    [3.0, -1.2, 0.3, 0.2, 0.0],       # driving toward the landmark
])
def test_feature_jacobian_is_the_derivative_of_the_projection_through_the_kinematics(state):
    sc = scene()
    state = np.array(state)
    feats, depth = measure_features(sc, state)
    analytic = feature_jacobian(feats, depth, state[3], sc.mounting, sc.intrinsics.focal_length)
    numeric = numerical_jacobian(sc, state)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())


def test_feature_jacobian_with_a_tilt_joint():
    sc = load_scenario(resolve_config('pan_tilt'), ['controller.law:=ibvs'])
    assert sc.n_inputs == 4
    state = np.array([1.0, 0.3, 0.2, 0.1, -0.25])
    feats, depth = measure_features(sc, state)
    analytic = feature_jacobian(feats, depth, (state[3], state[4]), sc.mounting,
                                sc.intrinsics.focal_length, n_u=4)
    numeric = numerical_jacobian(sc, state)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6 * np.abs(numeric).max())


@pytest.mark.parametrize('state, gain, case', [
    ([3.333, -1.11, 0.6, -0.02, 0.0], 0.2, 'free'),    # behind the goal: the law within the bounds
    ([4.3, -1.0, 3.14, -2.18, 0.0], 1.0, 'scaled'),    # omega03's start: scaled into the bounds
    ([3.417, -1.055, 0.588, 0.0, 0.0], 0.2, 'v held'),  # ahead of the goal: the law asks v < 0
])
def test_first_command_of_the_guarded_controller_is_the_law_by_hand(state, gain, case):
    sc = scene(f'controller.ibvs_gain:={gain}')
    state = np.array(state)
    feats, depth = measure_features(sc, state)
    lower, upper = np.array(sc.settings.bounds.lower), np.array(sc.settings.bounds.upper)
    error = (feats - sc.desired_features()).reshape(-1)
    jac = numerical_jacobian(sc, state)
    raw = -gain * np.linalg.lstsq(jac, error, rcond=None)[0]
    within = bool(np.all(raw >= lower) and np.all(raw <= upper))
    assert case == ('free' if within else 'v held' if raw[0] < 0 else 'scaled')
    expected = hand_law(jac, error, gain, lower, upper)
    result = make_controller(sc).solve(feats, depth, state[3], np.zeros((0, 3)))
    assert result.mode == 'vpc' and result.status == 'ibvs', result.status
    np.testing.assert_allclose(result.command, expected, atol=1e-7)
    assert np.all(result.command >= lower - 1e-12) and np.all(result.command <= upper + 1e-12)


def test_bounded_command_keeps_the_direction_and_the_sign_bounds():
    jac = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 4.0], [1.0, 1.0, 1.0]])
    lower, upper = np.array([0.0, -0.1, -0.1]), np.array([0.4, 0.1, 0.1])
    q_free = -np.linalg.pinv(jac) @ np.array([-2.0, 0.1, -0.2, 0.0])
    q = bounded_command(jac, np.array([-2.0, 0.1, -0.2, 0.0]), 1.0, lower, upper)
    assert q_free[0] > 0.4                                      # saturated: scaled as a whole
    np.testing.assert_allclose(np.cross(q, q_free), 0.0, atol=1e-12)
    assert np.isclose(np.max(np.maximum(q / upper, q / np.where(lower < 0, lower, -np.inf))), 1.0)
    # exactly within the bounds whatever the round-off of the scaling
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = bounded_command(rng.normal(size=(8, 3)), rng.normal(size=8) * 100.0, 1.0, lower, upper)
        assert np.all(q >= lower) and np.all(q <= upper)
    # a pan bound [0, 0]: the pan is not an input, the law is least squares over the others
    q = bounded_command(jac, np.array([-0.1, 0.1, -0.2, 0.05]), 1.0, lower, np.array([0.4, 0.1, 0.0]))
    held = -np.linalg.pinv(jac[:, :2]) @ np.array([-0.1, 0.1, -0.2, 0.05])
    assert q[2] == 0.0
    np.testing.assert_allclose(q[:2], held * min(1.0, 0.1 / abs(held[1])), atol=1e-12)


def test_ibvs_converges_on_an_obstacle_free_scene_at_its_gain():
    gain = 0.5
    sc = scene(f'controller.ibvs_gain:={gain}', 'run.max_steps:=120')
    run = run_closed_loop(sc)
    assert run.converged and len(run.steps) < 120
    errors = np.array([r.feature_error for r in run.steps])
    commands = np.array([r.result.command for r in run.steps])
    upper = np.array(sc.settings.bounds.upper)
    assert np.all(commands <= upper + 1e-12) and np.all(commands[:, 0] >= 0.0)
    # unsaturated near the goal, S - S* decays as exp(-gain t) to first order
    tail = [k for k in range(len(errors) - 1)
            if np.all(np.abs(commands[k]) < 0.99 * upper) and errors[k] < 5.0]
    assert len(tail) >= 3
    ratios = errors[np.array(tail) + 1] / errors[tail]
    np.testing.assert_allclose(ratios, np.exp(-gain * sc.delta_t), rtol=0.05)


@pytest.mark.parametrize('override, needle', [
    ('controller.ibvs_gain:=0.0', 'controller.ibvs_gain must be a finite number > 0'),
    ('controller.ibvs_gain:=-1.0', 'controller.ibvs_gain must be a finite number > 0'),
    ('controller.law:=mpc', 'controller.law must be one of vpc, ibvs'),
    ('robot.linear_velocity_bounds:=[0.1, 0.4]', 'robot.linear_velocity_bounds must contain 0.0'),
])
def test_bad_law_parameters_are_one_clear_line(override, needle):
    with pytest.raises(ConfigError) as info:
        scene(override)
    assert needle in str(info.value) and '\n' not in str(info.value)


def test_vpc_run_switches_the_law(tmp_path):
    out = tmp_path / 'ibvs'
    result = subprocess.run([str(BIN / 'vpc_run'), 'omega03', '--out', str(out), '--quiet',
                             '-p', 'controller.law:=ibvs', '-p', 'controller.ibvs_gain:=2.0'],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / 'summary.json').read_text())
    table = read_csv(out / 'trajectory.csv')
    assert summary['converged'] and set(table['status'][:-1]) == {'ibvs'}
    sc = scene('controller.ibvs_gain:=2.0')
    lower, upper = np.array(sc.settings.bounds.lower), np.array(sc.settings.bounds.upper)
    for k in (0, len(table['k']) // 2):
        state = np.array([table[c][k] for c in ('x_r', 'y_r', 'theta_r', 'theta_p', 'theta_t')])
        feats, _ = measure_features(sc, state)
        error = (feats - sc.desired_features()).reshape(-1)
        expected = hand_law(numerical_jacobian(sc, state), error, 2.0, lower, upper)
        np.testing.assert_allclose([table[c][k] for c in ('v', 'omega_r', 'omega_p')], expected, atol=1e-7)
    bad = subprocess.run([str(BIN / 'vpc_run'), 'omega03', '--out', str(tmp_path / 'x'),
                          '-p', 'controller.ibvs_gain:=0.0'], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and 'controller.ibvs_gain' in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and 'Traceback' not in bad.stderr
