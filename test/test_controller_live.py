"""vpc_controller over real rclpy: the guard's modes in vpc/status and live parameters.

Parameters are changed as `ros2 param set` does, through the node's parameter
services from a probe node (rclpy's AsyncParameterClient).  Expected commands
come from the core, computed independently of the node; S* and feature errors
from the test's own pinhole projection.
"""

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, Twist
from nav_msgs.msg import Path as PathMsg
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from visualization_msgs.msg import MarkerArray

from conftest import camera_axes, pinhole, points_in_camera, to_robot_frame
from ros_probe import CONFIG, Probe
from vpc_ros.core.closed_loop import make_controller
from vpc_ros.core.scenario import load_scenario
from vpc_ros.nodes.messages import PAN_JOINT, features_message, to_time
from vpc_ros.nodes.obstacle_sensor import obstacles_message
from vpc_ros.nodes.qos import RELIABLE
from vpc_ros.nodes.vpc_controller import VPCControllerNode

HORIZONS = ['vpc.prediction_horizon:=20', 'vpc.control_horizon:=20']


class ControllerProbe(Probe):
    """The controller node, its outputs, input publishers and a parameter client."""

    def __init__(self, config, overrides, obstacles=False):
        self.scenario = load_scenario(CONFIG / config, overrides)
        self.controller = VPCControllerNode()
        super().__init__(self.controller)
        for msg_type, topic in ((Twist, 'cmd_vel'), (Float64, 'pan_velocity'),
                                (DiagnosticArray, 'vpc/status'), (PathMsg, 'vpc/predicted_path')):
            self.listen(msg_type, topic)
        self.pub_f = self.node.create_publisher(PoseArray, 'features/ground_truth', RELIABLE)
        self.pub_j = self.node.create_publisher(JointState, 'joint_states', 10)
        pubs = [self.pub_f, self.pub_j]
        if obstacles:
            self.pub_o = self.node.create_publisher(MarkerArray, 'obstacles', 10)
            pubs.append(self.pub_o)
        for pub in pubs:
            self.wait_matched(pub)
        self.client = AsyncParameterClient(self.node, 'vpc_controller')
        self.spin_until(self.client.services_are_ready)

    def call(self, future):
        self.spin_until(future.done)
        return future.result()

    def set_atomically(self, **values):
        params = [Parameter(name.replace('__', '.'), value=v) for name, v in values.items()]
        return self.call(self.client.set_parameters_atomically(params)).result

    def send(self, t, state, circles=None):
        """Measured features, pan angle (and obstacles, robot frame) of ``state`` at t; the answer."""
        stamp = to_time(t)
        sc = self.scenario
        feats, depth = pinhole(points_in_camera(state, sc.mounting, sc.landmark), sc.intrinsics.focal_length)
        joint = JointState(name=[PAN_JOINT], position=[float(state[3])], velocity=[0.0])
        joint.header.stamp = stamp
        self.pub_j.publish(joint)
        if circles is not None:
            self.pub_o.publish(obstacles_message(circles, range(len(circles)), stamp))
        self.pub_f.publish(features_message(feats, depth, stamp))
        status, command = self.answer(t)
        return status, command, feats, depth

    def answer(self, t):
        """The status and command answering the feature set stamped t (s), once they arrived.

        Every status but a refusal's ('refused', 'qos') comes with one command, published
        first: the i-th such status goes with the i-th cmd_vel and pan_velocity.
        """
        def carrying():
            return [m.status[0] for m in self.inbox['vpc/status']
                    if key_values(m.status[0])['mode'] not in ('refused', 'qos')]

        def index():     # (a staleness stop is stamped with the node clock, wall time here)
            return next((i for i, st in enumerate(carrying()) if float(key_values(st)['stamp']) == t), None)
        self.spin_until(lambda: index() is not None and len(self.inbox['cmd_vel']) > index()
                        and len(self.inbox['pan_velocity']) > index())
        i = index()
        if key_values(carrying()[i])['mode'] != 'stop':
            self.spin_until(lambda: any(p.header.stamp == to_time(t)
                                        for p in self.inbox['vpc/predicted_path']))
        cmd, pan = self.inbox['cmd_vel'][i], self.inbox['pan_velocity'][i]
        return carrying()[i], np.array([cmd.linear.x, cmd.angular.z, pan.data])


def key_values(status):
    return {kv.key: kv.value for kv in status.values}


# -- the guard's modes on vpc/status ---------------------------------------------------------------

def test_recovery_and_guard_stop_are_reported(ros):
    ros('--params-file', CONFIG / 'omega08.yaml', '-p', 'controller.use_ground_truth:=true')
    probe = ControllerProbe('omega08.yaml', [], obstacles=True)
    state = probe.scenario.initial_state
    # a circle 0.3 m to the left of O_r: inside its safety zone (0.1 + 0.2 + 0.25 m)
    circles = np.array([[0.0, 0.3, 0.2]])
    status, command, feats, depth = probe.send(0.0, state, circles)
    expected = make_controller(probe.scenario).solve(feats, depth, state[3], circles)
    assert expected.mode == 'recovery'
    assert status.level == DiagnosticStatus.WARN
    assert status.message == expected.status and status.message.startswith('recovery: inside the safety')
    assert key_values(status)['mode'] == 'recovery' and key_values(status)['reason'] == expected.reason
    np.testing.assert_allclose(command, expected.command, atol=1e-12)
    assert command[2] == 0.0 and command[0] == 0.0 and command[1] < 0     # turning right, away
    # a non-finite obstacle: refused at the input (WARN, counted); the circles of 0.0, 0.5 s old
    # (controller.obstacle_timeout), stay in use: recovery again
    status, command, _, _ = probe.send(0.5, state, np.array([[np.nan, 1.0, 0.2]]))
    refusals = [m.status[0] for m in probe.inbox['vpc/status']
                if key_values(m.status[0])['mode'] == 'refused']
    assert len(refusals) == 1 and refusals[0].level == DiagnosticStatus.WARN
    assert refusals[0].message == 'obstacles refused: non-finite obstacle position or radius'
    assert key_values(status)['refused_obstacles'] == '1'
    assert key_values(status)['mode'] == 'recovery' and int(key_values(status)['obstacles_seen']) == 1
    assert command[0] == 0.0 and command[1] < 0
    # good data: the VPC again, level OK
    status, command, _, _ = probe.send(1.0, state, np.zeros((0, 3)))
    assert status.level == DiagnosticStatus.OK and key_values(status)['mode'] == 'vpc', status.message
    assert command[0] > 0
    probe.controller.destroy_node()


# -- live parameters -------------------------------------------------------------------------------

def test_descriptors_say_which_parameters_are_live(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'controller.use_ground_truth:=true')
    probe = ControllerProbe('omega03.yaml', [])
    names = ['vpc.prediction_horizon', 'vpc.terminal_constraint.threshold', 'goal.camera_pose',
             'robot.linear_velocity_bounds', 'controller.feature_timeout',
             'sampling_time', 'controller.use_ground_truth', 'enable_stamped_cmd_vel', 'simulator.mode',
             'robot.initial_pose', 'obstacles.circles']
    described = probe.call(probe.client.describe_parameters(names)).descriptors
    read_only = {d.name: d.read_only for d in described}
    assert read_only == {n: i >= 5 for i, n in enumerate(names)}, read_only
    for d in described:
        assert ('read-only' in d.description) == d.read_only, (d.name, d.description)
    assert 'restart' in next(d for d in described if d.name == 'sampling_time').description
    assert 'not used by this node' in next(d for d in described if d.name == 'simulator.mode').description
    result = probe.set_atomically(sampling_time=0.25)
    assert not result.successful and 'sampling_time' in result.reason
    probe.controller.destroy_node()


def test_bad_live_values_are_refused_with_the_core_reason(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'controller.use_ground_truth:=true',
        *[a for o in HORIZONS for a in ('-p', o)])
    probe = ControllerProbe('omega03.yaml', HORIZONS)
    for values, name in (({'vpc__control_horizon': 21}, 'vpc.control_horizon'),     # Nc > Np
                         ({'vpc__prediction_horizon': 10}, 'vpc.control_horizon'),  # Np < Nc
                         ({'vpc__prediction_horizon': 0, 'vpc__control_horizon': 0},
                          'vpc.prediction_horizon'),
                         ({'robot__angular_velocity_bounds': [0.1, -0.1]}, 'robot.angular_velocity_bounds'),
                         ({'vpc__terminal_constraint__threshold': 0.0}, 'vpc.terminal_constraint.threshold'),
                         ({'goal__camera_pose': [4.0, 0.0]}, 'goal.camera_pose'),
                         ({'vpc__prediction_model': 'spline'}, 'vpc.prediction_model'),
                         ({'goal__camera_pose': [6.0, 0.0, 0.0]}, 'goal.camera_pose'),    # landmark behind
                         ({'controller__feature_timeout': 0.5}, 'controller.feature_timeout')):
        result = probe.set_atomically(**values)
        assert not result.successful, values
        assert name in result.reason and '\n' not in result.reason, (values, result.reason)
    # nothing was applied: the node still plans over Np = 20 with the old values
    got = probe.call(probe.client.get_parameters(['vpc.prediction_horizon', 'vpc.control_horizon']))
    assert [v.integer_value for v in got.values] == [20, 20]
    status, _, _, _ = probe.send(0.0, probe.scenario.initial_state)
    assert status.level != DiagnosticStatus.ERROR, status.message
    assert len(probe.inbox['vpc/predicted_path'][-1].poses) == 20
    probe.controller.destroy_node()


def test_a_good_change_is_applied_at_the_next_step(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'controller.use_ground_truth:=true',
        *[a for o in HORIZONS for a in ('-p', o)])
    probe = ControllerProbe('omega03.yaml', HORIZONS)
    state = probe.scenario.initial_state
    probe.send(0.0, state)
    assert len(probe.inbox['vpc/predicted_path'][-1].poses) == 20
    goal = [3.6, -0.4, 0.1]
    result = probe.set_atomically(vpc__prediction_horizon=12, vpc__control_horizon=6, goal__camera_pose=goal)
    assert result.successful, result.reason
    status, command, feats, depth = probe.send(0.5, state)
    path = probe.inbox['vpc/predicted_path'][-1]
    assert len(path.poses) == 12
    # the same step through the core with the new values (a fresh controller)
    new = load_scenario(CONFIG / 'omega03.yaml', ['vpc.prediction_horizon:=12', 'vpc.control_horizon:=6',
                                                  f'goal.camera_pose:={goal}'])
    expected = make_controller(new).solve(feats, depth, state[3], ())
    np.testing.assert_allclose(command, expected.command, atol=1e-9)
    np.testing.assert_allclose([path.poses[-1].pose.position.x, path.poses[-1].pose.position.y],
                               expected.prediction.camera_pose[-1, :2], atol=1e-9)
    # S* rebuilt: the reported feature error is against the view from the new goal
    origin = np.array([goal[0], goal[1], new.mounting.height])
    s_star = pinhole((new.landmark - origin) @ camera_axes(goal[2]), new.intrinsics.focal_length)[0]
    error = float(key_values(status)['feature_error'])
    assert abs(error - np.linalg.norm(feats - s_star)) < 1e-9 * max(1.0, error)
    probe.controller.destroy_node()


def test_the_obstacle_constraint_can_be_switched_on_live(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'controller.use_ground_truth:=true',
        *[a for o in HORIZONS for a in ('-p', o)])
    probe = ControllerProbe('omega03.yaml', HORIZONS, obstacles=True)
    state = probe.scenario.initial_state
    circle = np.array([[3.0, -1.2, 0.3]])                     # world, 1.3 m behind the start
    seen = np.column_stack((to_robot_frame(circle[:, :2], state), circle[:, 2]))
    assert probe.set_atomically(vpc__obstacle_constraint__enabled=True).successful
    status, command, feats, depth = probe.send(0.0, state, seen)          # now waits for obstacles
    assert int(key_values(status)['obstacles_seen']) == 1
    new = load_scenario(CONFIG / 'omega03.yaml', HORIZONS + ['vpc.obstacle_constraint.enabled:=true'])
    expected = make_controller(new).solve(feats, depth, state[3], seen)
    np.testing.assert_allclose(command, expected.command, atol=1e-9)
    assert float(key_values(status)['obstacle_violation']) <= 1e-6
    probe.controller.destroy_node()
