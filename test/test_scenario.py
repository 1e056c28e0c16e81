"""Scenario parameters (schema, params files, overrides, errors) and the headless closed loop."""

import numpy as np
import pytest

from conftest import camera_axes, integrate, pinhole, points_in_camera
from vpc_ros.core.closed_loop import measure_features, run_closed_loop, sense_obstacles
from vpc_ros.core.scenario import SCHEMA, ConfigError, load_params, load_scenario

# The default landmark seen from the default goal camera pose [4, 0, 0] at 0.5 m height:
# the points are 1 m ahead, 0.2 m left/right and 0.2 m above/below the optical axis.
DEFAULT_S_STAR = np.array([[80.0, -80.0], [80.0, 80.0], [-80.0, 80.0], [-80.0, -80.0]])


def write(tmp_path, text, name='scenario.yaml'):
    path = tmp_path / name
    path.write_text(text, encoding='utf-8')
    return path


# -- building scenarios --------------------------------------------------------------------

def test_defaults_build():
    sc = load_scenario(None, [])
    assert sc.delta_t == 0.5
    assert sc.settings.prediction_horizon == 40 and sc.settings.control_horizon == 40
    assert sc.model_name == 'global'
    assert sc.settings.bounds.lower == (0.0, -0.1, -0.1)
    assert sc.settings.bounds.upper == (0.4, 0.1, 0.1)
    np.testing.assert_array_equal(sc.initial_state, [0.0, 0.0, 0.0, 0.0, 0.0])   # theta_t appended
    assert sc.landmark.shape == (4, 3) and sc.obstacles.shape == (0, 3)
    np.testing.assert_allclose(sc.desired_features(), DEFAULT_S_STAR, atol=1e-12)
    assert (sc.intrinsics.width, sc.intrinsics.height, sc.intrinsics.focal_length) == (640, 480, 400.0)
    assert not (sc.settings.terminal_enabled or sc.settings.occultation_enabled
                or sc.settings.obstacle_enabled)
    # every schema default is a value of its declared type
    params = load_params(None, [])
    assert set(params) == set(SCHEMA)


def test_params_file_with_wildcard_section_and_nested_keys(tmp_path):
    path = write(tmp_path, """\
/**:
  ros__parameters:
    sampling_time: 0.25
    robot:
      initial_pose: [0.5, -0.2, 0.1, 0.0]
      linear_velocity_bounds: [0.0, 0.3]
    vpc:
      prediction_horizon: 12
      control_horizon: 4
      prediction_model: closed_form
      terminal_constraint:
        enabled: true
        threshold: 2.5
    obstacles:
      circles: [2.0, 0.5, 0.2]
""")
    sc = load_scenario(path, [])
    assert sc.delta_t == 0.25
    np.testing.assert_array_equal(sc.initial_state, [0.5, -0.2, 0.1, 0.0, 0.0])
    assert sc.settings.bounds.upper[0] == 0.3
    assert (sc.settings.prediction_horizon, sc.settings.control_horizon) == (12, 4)
    assert sc.model_name == 'closed_form'
    assert sc.settings.terminal_enabled is True and sc.settings.terminal_threshold == 2.5
    np.testing.assert_array_equal(sc.obstacles, [[2.0, 0.5, 0.2]])
    # untouched parameters keep their defaults
    assert sc.settings.robot_radius == 0.25


def test_node_section_and_overrides_take_precedence(tmp_path):
    path = write(tmp_path, """\
vpc_run:
  ros__parameters:
    vpc:
      prediction_horizon: 20
/**:
  ros__parameters:
    vpc:
      prediction_horizon: 10
      control_horizon: 5
""")
    assert load_params(path)['vpc.prediction_horizon'] == 20
    params = load_params(path, ['vpc.prediction_horizon:=30', 'vpc.prediction_model:=local',
                                'vpc.obstacle_constraint.enabled:=true',
                                'goal.camera_pose:=[3.5, 0.1, 0.05]'])
    assert params['vpc.prediction_horizon'] == 30
    assert params['vpc.control_horizon'] == 5
    assert params['vpc.prediction_model'] == 'local'
    assert params['vpc.obstacle_constraint.enabled'] is True
    assert params['goal.camera_pose'] == [3.5, 0.1, 0.05]


def test_overrides_apply():
    sc = load_scenario(None, ['vpc.prediction_horizon:=12', 'vpc.control_horizon:=3',
                              'robot.initial_pose:=[0.0, -1.5, 0.0, 0.3]',
                              'vpc.local_model_substeps:=7', 'vpc.prediction_model:=local'])
    assert (sc.settings.prediction_horizon, sc.settings.control_horizon) == (12, 3)
    np.testing.assert_array_equal(sc.initial_state, [0.0, -1.5, 0.0, 0.3, 0.0])
    assert sc.local_substeps == 7 and sc.model_name == 'local'


# -- errors --------------------------------------------------------------------------------

def expect_error(names, path=None, overrides=()):
    with pytest.raises(ConfigError) as info:
        load_scenario(path, overrides)
    message = str(info.value)
    assert message and '\n' not in message, repr(message)
    names = (names,) if isinstance(names, str) else names
    assert any(n in message for n in names), (names, message)
    return message


@pytest.mark.parametrize('overrides, name', [
    (['vpc.control_horizon:=41'], 'vpc.control_horizon'),
    (['vpc.prediction_horizon:=5', 'vpc.control_horizon:=6'], 'vpc.control_horizon'),
    (['vpc.prediction_horizon:=0'], 'vpc.prediction_horizon'),
    (['vpc.prediction_horizon:=-3', 'vpc.control_horizon:=1'], 'vpc.prediction_horizon'),
    (['sampling_time:=1'], 'sampling_time'),
    (['vpc.no_such_parameter:=1.0'], 'vpc.no_such_parameter'),
    (['goal.camera_pose:=[4.0, 0.0]'], 'goal.camera_pose'),
    (['vpc.prediction_model:=spline'], 'vpc.prediction_model'),
    (['robot.linear_velocity_bounds:=[0.4, 0.0]'], 'robot.linear_velocity_bounds'),
    (['robot.angular_velocity_bounds:=[0.1, -0.1]'], 'robot.angular_velocity_bounds'),
    (['vpc.terminal_constraint.threshold:=0.0'], 'vpc.terminal_constraint.threshold'),
    (['vpc.terminal_constraint.threshold:=-1.0'], 'vpc.terminal_constraint.threshold'),
    (['vpc.prediction_horizon:=10.0'], 'vpc.prediction_horizon'),
    (['vpc.min_depth:=0.0'], 'vpc.min_depth'),
    (['vpc.time_budget:=-0.01'], 'vpc.time_budget'),
    (['vpc.time_budget:=.inf'], 'vpc.time_budget'),
    (['robot.initial_pose:=[0, 0, 0, 0]'], 'robot.initial_pose'),
    (['simulator.depth_encoding:=mono16'], 'simulator.depth_encoding'),
    (['simulator.image_encoding:=bayer_rggb8'], 'simulator.image_encoding'),
    (['simulator.image_encoding:=yuv422', 'camera.image_size:=[641, 480]'], 'simulator.image_encoding'),
    (['feature_extractor.threads:=-1'], 'feature_extractor.threads'),
])
def test_bad_override_is_a_one_line_config_error(overrides, name):
    expect_error(name, overrides=overrides)


@pytest.mark.parametrize('body, name', [
    ('sampling_time: 1', 'sampling_time'),
    ('vpc:\n      control_horizon: 50', 'vpc.control_horizon'),
    ('vpc:\n      prediction_horizon: 0', 'vpc.prediction_horizon'),
    ('robot:\n      radiuss: 0.3', 'robot.radiuss'),
    ('goal:\n      camera_pose: [4.0, 0.0]', 'goal.camera_pose'),
    ('vpc:\n      prediction_model: exact', 'vpc.prediction_model'),
    ('robot:\n      pan_velocity_bounds: [0.4, 0.0]', 'robot.pan_velocity_bounds'),
    ('vpc:\n      terminal_constraint:\n        threshold: 0.0', 'vpc.terminal_constraint.threshold'),
])
def test_bad_params_file_is_a_one_line_config_error(tmp_path, body, name):
    path = write(tmp_path, f'/**:\n  ros__parameters:\n    {body}\n')
    expect_error(name, path)


def test_landmark_behind_the_camera():
    # in front of the goal camera, behind the start camera turned to look along -x
    expect_error(('landmark.points', 'robot.initial_pose'),
                 overrides=['robot.initial_pose:=[0.0, 0.0, 3.14159, 0.0]'])
    # behind both
    expect_error(('landmark.points', 'robot.initial_pose', 'goal.camera_pose'),
                 overrides=['landmark.points:=[-5.0, 0.0, 0.5]'])
    # in front at the start, behind the goal camera at x = 4
    msg = expect_error(('landmark.points', 'goal.camera_pose'),
                       overrides=['landmark.points:=[3.0, 0.0, 0.5]'])
    assert 'behind' in msg


def test_malformed_yaml(tmp_path):
    path = write(tmp_path, '/**:\n  ros__parameters:\n    sampling_time: [0.5\n')
    expect_error(str(path), path)


def test_params_file_without_ros_parameters(tmp_path):
    path = write(tmp_path, '/**:\n  sampling_time: 0.5\n')
    expect_error('ros__parameters', path)


def test_missing_file(tmp_path):
    path = tmp_path / 'does_not_exist.yaml'
    expect_error(str(path), path)


def test_malformed_override():
    expect_error('vpc.prediction_horizon', overrides=['vpc.prediction_horizon=12'])


# -- closed loop ----------------------------------------------------------------------------

def test_measure_features_is_the_pinhole_view():
    sc = load_scenario(None, [])
    state = np.array([0.4, -0.3, 0.2, -0.1])
    feats, depth = measure_features(sc, state)
    ref, ref_depth = pinhole(points_in_camera(state, sc.mounting, sc.landmark), 400.0)
    np.testing.assert_allclose(feats, ref, atol=1e-10)
    np.testing.assert_allclose(depth, ref_depth, atol=1e-12)


def test_sense_obstacles_in_the_robot_frame_with_range():
    state = np.array([1.0, 2.0, np.pi / 2, 0.3])      # heading +y: forward is +y, left is -x
    world = np.array([[1.0, 3.0, 0.2],      # 1 m ahead, edge at 0.8 m
                      [0.0, 2.0, 0.3],      # 1 m to the left, edge at 0.7 m
                      [1.0, 3.5, 0.2],      # ahead, edge at 1.3 m: out of range
                      [3.0, 2.0, 0.1],      # 2 m to the right, edge at 1.9 m: out of range
                      [1.0, 0.8, 0.4]])     # 1.2 m behind, edge at 0.8 m: in range
    seen = sense_obstacles(world, 1.0, state)
    np.testing.assert_allclose(seen, [[1.0, 0.0, 0.2], [0.0, 1.0, 0.3], [-1.2, 0.0, 0.4]],
                               atol=1e-15)
    everything = sense_obstacles(world, 0.0, state)
    np.testing.assert_allclose(everything, [[1.0, 0.0, 0.2], [0.0, 1.0, 0.3], [1.5, 0.0, 0.2],
                                            [0.0, -2.0, 0.1], [-1.2, 0.0, 0.4]], atol=1e-15)
    assert sense_obstacles(np.zeros((0, 3)), 1.0, state).shape == (0, 3)
    assert sense_obstacles(world, 0.5, state).shape == (0, 3)


def test_short_closed_loop_reduces_the_feature_error():
    sc = load_scenario(None, ['robot.initial_pose:=[0.0, -1.5, 0.0, 0.3]'])
    f = sc.intrinsics.focal_length

    def error(state):
        feats = pinhole(points_in_camera(state, sc.mounting, sc.landmark), f)[0]
        return float(np.linalg.norm(feats - DEFAULT_S_STAR))

    run = run_closed_loop(sc, max_steps=6)
    assert len(run.steps) == 6 and not run.converged
    start = np.array([0.0, -1.5, 0.0, 0.3, 0.0])
    np.testing.assert_array_equal(run.steps[0].state, start)
    # the plant is exact: each recorded state follows from the previous command
    for before, after in zip(run.steps, run.steps[1:] + [None]):
        nxt = integrate(before.state, [before.result.command], sc.delta_t)[0]
        np.testing.assert_allclose(after.state if after else run.final_state, nxt, atol=1e-9)
        assert before.feature_error == pytest.approx(error(before.state), rel=1e-12)
    assert error(run.final_state) < error(start), (error(start), error(run.final_state))
    np.testing.assert_allclose(run.final_features,
                               pinhole(points_in_camera(run.final_state, sc.mounting,
                                                        sc.landmark), f)[0], atol=1e-10)


# -- the tilt joint ---------------------------------------------------------------------------

def test_tilt_parameters_build_the_state_and_the_inputs():
    sc = load_scenario(None, [])
    assert not sc.tilt_is_input and sc.n_inputs == 3 and len(sc.settings.bounds.lower) == 3
    sc = load_scenario(None, ['robot.tilt_angle:=-0.05', 'robot.tilt_velocity_bounds:=[-0.1, 0.2]',
                              'robot.initial_pose:=[0.0, -1.5, 0.0, 0.3]'])
    assert sc.tilt_is_input and sc.n_inputs == 4
    np.testing.assert_array_equal(sc.initial_state, [0.0, -1.5, 0.0, 0.3, -0.05])
    assert sc.settings.bounds.lower == (0.0, -0.1, -0.1, -0.1)
    assert sc.settings.bounds.upper == (0.4, 0.1, 0.1, 0.2)
    # the measured view is the tilted camera's (conftest: a rotation about y_c)
    feats, depth = measure_features(sc, sc.initial_state)
    ref, ref_depth = pinhole(points_in_camera(sc.initial_state, sc.mounting, sc.landmark), 400.0)
    np.testing.assert_allclose(feats, ref, atol=1e-10)
    np.testing.assert_allclose(depth, ref_depth, atol=1e-12)
    # a fixed mounting angle: 3 inputs, theta_t in the state
    sc = load_scenario(None, ['robot.tilt_angle:=0.1'])
    assert not sc.tilt_is_input and sc.n_inputs == 3 and sc.initial_state[4] == 0.1


@pytest.mark.parametrize('overrides, name', [
    (['robot.tilt_angle:=1.6'], 'robot.tilt_angle'),
    (['robot.tilt_angle:=-1.6'], 'robot.tilt_angle'),
    (['robot.tilt_angle:=.nan'], 'robot.tilt_angle'),
    (['robot.tilt_angle:=0'], 'robot.tilt_angle'),
    (['robot.tilt_velocity_bounds:=[0.1, -0.1]'], 'robot.tilt_velocity_bounds'),
    (['robot.tilt_velocity_bounds:=[-0.1]'], 'robot.tilt_velocity_bounds'),
    (['robot.tilt_velocity_bounds:=[-.inf, 0.1]'], 'robot.tilt_velocity_bounds'),
    (['robot.tilt_angle:=1.55'], 'robot.tilt_angle'),         # the landmark behind the camera
])
def test_bad_tilt_parameter_is_a_one_line_config_error(overrides, name):
    expect_error(name, overrides=overrides)


@pytest.mark.parametrize('overrides', (['robot.tilt_angle:=0.05'],
                                       ['robot.tilt_velocity_bounds:=[-0.1, 0.1]']))
def test_closed_form_is_refused_with_a_tilt(overrides):
    msg = expect_error('vpc.prediction_model', overrides=['vpc.prediction_model:=closed_form', *overrides])
    assert 'robot.tilt_angle' in msg and 'robot.tilt_velocity_bounds' in msg
    load_scenario(None, ['vpc.prediction_model:=closed_form'])          # no tilt: accepted


@pytest.mark.parametrize('overrides, name', [
    (['controller.feature_qos:=best_effort'], 'controller.feature_qos'),
    (['feature_extractor.image_qos:=RELIABLE'], 'feature_extractor.image_qos'),
    (['controller.pan_joint:=" "'], 'controller.pan_joint'),
    (['controller.tilt_joint:=pan_joint'], 'controller.tilt_joint'),
    (['controller.joint_state_tolerance:=0.0'], 'controller.joint_state_tolerance'),
    (['controller.joint_state_tolerance:=.nan'], 'controller.joint_state_tolerance'),
    (['controller.obstacle_timeout:=-0.5'], 'controller.obstacle_timeout'),
    (['controller.obstacle_timeout:=.inf'], 'controller.obstacle_timeout'),
    (['controller.input_wait:=-0.01'], 'controller.input_wait'),
    (['controller.input_wait:=.inf'], 'controller.input_wait'),
])
def test_bad_input_parameter_is_a_one_line_config_error(overrides, name):
    expect_error(name, overrides=overrides)


def test_input_parameters_default_to_a_real_robot():
    p = load_scenario(None).params
    assert (p['controller.feature_qos'], p['feature_extractor.image_qos']) == ('sensor', 'sensor')
    assert (p['controller.pan_joint'], p['controller.tilt_joint']) == ('pan_joint', 'tilt_joint')
    sc = load_scenario(None, ['controller.feature_qos:=reliable', 'controller.input_wait:=0.0',
                              'controller.pan_joint:=head_pan'])
    assert sc.params['controller.feature_qos'] == 'reliable' and sc.params['controller.input_wait'] == 0.0


def test_the_goal_view_is_that_of_the_tilted_camera():
    """S* is the landmark seen from goal.camera_pose with the goal tilt: its 4th value with a tilt
    joint, else the fixed robot.tilt_angle (a fixed tilt cannot reach another)."""
    wall = [5.0, -0.3, 2.0, 5.0, 0.3, 2.0, 5.0, 0.3, 2.4, 5.0, -0.3, 2.4]
    landmark = np.reshape(wall, (-1, 3))
    for overrides, tilt in ((['goal.camera_pose:=[3.0, 0.0, 0.0, -0.5]',
                              'robot.tilt_velocity_bounds:=[-0.1, 0.1]'], -0.5),
                            (['goal.camera_pose:=[3.0, 0.0, 0.0]', 'robot.tilt_angle:=-0.3',
                              'robot.initial_pose:=[0.0, 0.0, 0.0, 0.0]'], -0.3)):
        sc = load_scenario(None, [f'landmark.points:={wall}', *overrides])
        expected = pinhole((landmark - [3.0, 0.0, 0.5]) @ camera_axes(0.0, tilt), 400.0)[0]
        np.testing.assert_allclose(sc.desired_features(), expected, atol=1e-9)
        assert sc.goal_tilt == tilt and list(sc.goal_pose) == [3.0, 0.0, 0.0]
    level = load_scenario(None, [f'landmark.points:={wall}', 'goal.camera_pose:=[3.0, 0.0, 0.0]',
                                 'robot.initial_pose:=[0.0, 0.0, 0.0, 0.0]'])
    assert np.abs(level.desired_features() - expected).max() > 50.0     # the tilt matters here
    expect_error('goal.camera_pose', overrides=['goal.camera_pose:=[4.0, 0.0, 0.0, 0.2]'])   # fixed tilt 0
    expect_error('goal.camera_pose', overrides=['goal.camera_pose:=[4.0, 0.0]'])
    expect_error('goal.camera_pose', overrides=['goal.camera_pose:=[4.0, 0.0, 0.0, 1.6]',
                                                'robot.tilt_velocity_bounds:=[-0.1, 0.1]'])
