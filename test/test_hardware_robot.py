"""vpc_controller alone on a hardware-like robot (test/hardware_robot.py) over DDS, wall clock.

No simulator: the robot integrates the exact kinematics at 100 Hz, publishes joint_states at
50 Hz with two wheel joints in a shuffled order, features at 2 Hz or 10 Hz stamped at capture
and published 30 ms later, obstacles at 10 Hz with their own stamps; nothing shares a stamp.
The 2 Hz run sends cmd_vel as TwistStamped (enable_stamped_cmd_vel), the others as Twist.
The truths are the robot's own trajectory file (its true state and applied command at 100 Hz
and at each command's arrival) and this file's independent geometry (conftest: pinhole
projection, robot frame, ODE integration), never the controller's view of itself.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, Twist, TwistStamped
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from visualization_msgs.msg import Marker, MarkerArray

from conftest import camera_axes, integrate_for, pinhole, points_in_camera, to_robot_frame
from vpc_ros.core.scenario import load_scenario

HERE = Path(__file__).resolve().parent
CONFIG = HERE.parent / 'config' / 'omega07.yaml'
BIN = Path(sys.executable).parent
LATENCY = 0.03          # s, capture to publication of the features
TIMEOUT = 0.5           # s, the robot's command watchdog
ACTUATION = 0.02        # s, a command's publication to its effect on the robot
# s, a controller's answer to a feature set (solve and DDS): omega07's solves take 3 ms
# (median) to 42 ms (max) headless
ANSWER_TIME = 0.1


# what a robot's controller needs beyond the scene: features with the camera's sensor QoS (the
# default, said explicitly) and room in the plan for executing it in 0.1 s pieces, late
# (vpc.obstacle_planning_margin); the node clock is the wall clock (no use_sim_time)
CONTROLLER = ['-p', 'controller.feature_qos:=sensor', '-p', 'vpc.obstacle_planning_margin:=0.02']


def start_robot(run, trajectory, feature_rate, *overrides, config=CONFIG):
    run.start('hardware_robot', sys.executable, HERE / 'hardware_robot.py', '--trajectory', trajectory,
              '--feature-rate', feature_rate, '--latency', LATENCY, '--command-timeout', TIMEOUT,
              '--actuation-latency', ACTUATION, '--ros-args', '--params-file', config,
              *[a for o in overrides for a in ('-p', o)])


def read_trajectory(path):
    """({column: values, 'state': (N, n_x), 'command': (N, n_u)}, the whole record)."""
    record = json.loads(Path(path).read_text())
    rows, columns = np.array(record['rows']), record['columns']
    table = {name: rows[:, i] for i, name in enumerate(columns)}
    table['state'], table['command'] = rows[:, 1:columns.index('v')], rows[:, columns.index('v'):]
    return table, record


def state_of(table, i):
    return table['state'][i]


def command_of(table, i):
    return table['command'][i]


def true_state_at(table, t):
    """The robot's true state at t (s after its start): its row before t, integrated (ODE) to t."""
    i = int(np.searchsorted(table['t'], t, side='right')) - 1
    return integrate_for(state_of(table, i), command_of(table, i), t - table['t'][i])


def feature_error(scenario, state):
    """||S - S*|| (px) by the test's own pinhole projection, S* seen from goal.camera_pose."""
    f = scenario.intrinsics.focal_length
    s = pinhole(points_in_camera(state, scenario.mounting, scenario.landmark), f)[0]
    x_c, y_c, theta_c = scenario.goal_pose
    goal = np.array([x_c, y_c, scenario.mounting.height])
    s_star = pinhole((scenario.landmark - goal) @ camera_axes(theta_c, scenario.goal_tilt), f)[0]
    return float(np.linalg.norm(s - s_star))


def clearances(scenario, table):
    """Base-to-circle clearance (m) of every row (rows, No): centre distance minus r_o + r_r."""
    xy = np.column_stack((table['x_r'], table['y_r']))
    circles = scenario.obstacles
    centre = np.linalg.norm(xy[:, None, :] - circles[None, :, :2], axis=2)
    return centre - circles[None, :, 2] - scenario.params['robot.radius']


def seconds(record, stamp):
    """A builtin_interfaces/Time as seconds after the trajectory's start (exact in integers)."""
    return (stamp.sec * 1_000_000_000 + stamp.nanosec - record['start_ns']) * 1e-9


# -- the robot alone: what the end-to-end runs lean on ----------------------------------------------

def test_the_robot_integrates_exactly_and_publishes_like_hardware(dds_run, tmp_path):
    scenario = load_scenario(CONFIG)
    run, path = dds_run, tmp_path / 'trajectory.json'
    start_robot(run, path, 10.0)
    run.listen(JointState, 'joint_states')
    run.listen(PoseArray, 'features', qos_profile_sensor_data)
    run.listen(MarkerArray, 'obstacles')
    cmd = run.node.create_publisher(Twist, 'cmd_vel', 10)
    pan = run.node.create_publisher(Float64, 'pan_velocity', 10)
    run.spin_until(lambda: cmd.get_subscription_count() and pan.get_subscription_count()
                   and all(run.inbox[t] for t in ('joint_states', 'features', 'obstacles')), 20.0,
                   'the robot')
    sent = []                                   # wall times (s) of the commands

    def drive(v, omega, omega_p, duration):
        for _ in range(round(duration / 0.05)):
            twist = Twist()
            twist.linear.x, twist.angular.z = v, omega
            cmd.publish(twist)
            pan.publish(Float64(data=omega_p))
            sent.append(time.time())
            run.spin_for(0.05)
    drive(0.3, 0.08, -0.05, 1.5)                # sent[0:30]
    drive(1.0, 0.05, 0.5, 1.0)                  # sent[30:50]: v and omega_p saturate
    drive(float('nan'), 0.0, 0.0, 0.3)          # sent[50:56]: the base command refused, held
    drive(0.2, -0.3, -0.05, 1.0)                # sent[56:76]: omega_r saturates
    driven = len(run.inbox['joint_states'])
    run.spin_for(2 * TIMEOUT)                   # no command: the watchdog stops the robot
    assert run.stop() == {'hardware_robot': 0}
    assert 'Traceback' not in run.log('hardware_robot')
    table, record = read_trajectory(path)
    sent = np.array(sent) - record['start_ns'] * 1e-9

    # exact integration between the rows (an ODE, not the robot's closed form): 100 Hz ticks,
    # commands and watchdog stops (the first row is the start, before the spin; the last the stop)
    t, dt = table['t'], np.diff(table['t'])
    assert len(t) - 2 >= 0.98 * 100.0 * (t[-2] - t[1]) and np.percentile(dt[1:-1], 99) < 0.02
    # a command takes effect ACTUATION after its publication (a row then), unless it came later
    on_time = [c for c in record['commands'] if c[2] - c[1] < ACTUATION]
    assert len(on_time) >= 0.9 * len(record['commands']) == 0.9 * (2 * len(sent) - 6)   # 6 NaN refused
    rows = set(np.round(t, 6))
    assert all(round(c[1] + ACTUATION, 6) in rows for c in on_time)
    for i in np.linspace(1, len(dt) - 2, 25).astype(int):
        np.testing.assert_allclose(integrate_for(state_of(table, i), command_of(table, i), dt[i]),
                                   state_of(table, i + 1), atol=1e-9)
    # saturated to the bounds, a NaN base command refused (the last one held), the watchdog
    applied = np.column_stack([table[n] for n in ('v', 'omega_r', 'omega_p')])
    for first, last, want in ((0, 29, [0.3, 0.08, -0.05]), (30, 49, [0.4, 0.05, 0.1]),
                              (50, 55, [0.4, 0.05, 0.0]), (56, 75, [0.2, -0.1, -0.05])):
        np.testing.assert_array_equal(np.unique(applied[(t > sent[first] + 0.1) & (t < sent[last])],
                                                axis=0), [want])
    assert np.all(applied[(t > sent[-1]) & (t < sent[-1] + TIMEOUT - 0.05)] != 0.0)
    assert np.all(applied[t > sent[-1] + TIMEOUT + 0.05] == 0.0)

    # joint_states: 50 Hz, stamped at publication, pan and wheels by name, not always pan first
    joints = [m for _, m in run.inbox['joint_states']]
    stamps = np.array([seconds(record, m.header.stamp) for m in joints])
    assert 45 < (len(stamps) - 1) / (stamps[-1] - stamps[0]) < 52
    assert {tuple(sorted(m.name)) for m in joints} == {('left_wheel_joint', 'pan_joint', 'right_wheel_joint')}
    assert len({m.name.index('pan_joint') for m in joints}) == 3
    for m, s in list(zip(joints, stamps))[5:driven:10]:
        assert abs(m.position[m.name.index('pan_joint')] - true_state_at(table, s)[3]) < 1e-9
    # the wheels accumulate (v -+ omega b / 2) / r: their difference times r / b is the heading
    m, s = joints[driven - 1], stamps[driven - 1]
    left, right = (m.position[m.name.index(n)] for n in ('left_wheel_joint', 'right_wheel_joint'))
    heading = true_state_at(table, s)[2] - scenario.initial_state[2]
    assert abs(heading) > 0.05 and abs((right - left) * 0.1 / 0.4 - heading) < 1e-9

    # features: stamped at capture, published LATENCY later, the exact view at the stamp
    stamps = np.array([seconds(record, m.header.stamp) for _, m in run.inbox['features']])
    delay = np.array([w for w, _ in run.inbox['features']]) - record['start_ns'] * 1e-9 - stamps
    assert np.all(delay >= LATENCY) and np.median(delay) < LATENCY + 0.01, (delay.min(), np.median(delay))
    assert 9 < (len(stamps) - 1) / (stamps[-1] - stamps[0]) < 10.5
    for (_, m), s in list(zip(run.inbox['features'], stamps))[::7]:
        truth = true_state_at(table, s)
        want, depth = pinhole(points_in_camera(truth, scenario.mounting, scenario.landmark),
                              scenario.intrinsics.focal_length)
        got = np.array([[p.position.x, p.position.y, p.position.z] for p in m.poses])
        np.testing.assert_allclose(got, np.column_stack((want, depth)), atol=1e-6)
    # obstacles: their own stamps, the circles in base_link at the stamp
    for _, m in run.inbox['obstacles'][-30::10]:
        markers = [k for k in m.markers if k.action == Marker.ADD]
        truth = true_state_at(table, seconds(record, markers[0].header.stamp))
        got = np.array([[k.pose.position.x, k.pose.position.y, k.scale.x / 2.0] for k in markers])
        want = np.column_stack((to_robot_frame(scenario.obstacles[:, :2], truth), scenario.obstacles[:, 2]))
        np.testing.assert_allclose(got, want, atol=1e-9)
    assert record['pauses'] == []


def test_a_driven_tilt_is_a_joint_of_the_robot(dds_run, tmp_path):
    overrides = ['robot.tilt_velocity_bounds:=[-0.1, 0.1]', 'robot.tilt_angle:=0.05']
    scenario = load_scenario(CONFIG, overrides)
    assert scenario.tilt_is_input
    run, path = dds_run, tmp_path / 'trajectory.json'
    start_robot(run, path, 10.0, *overrides)
    run.listen(JointState, 'joint_states')
    run.listen(PoseArray, 'features', qos_profile_sensor_data)
    tilt = run.node.create_publisher(Float64, 'tilt_velocity', 10)
    run.spin_until(lambda: tilt.get_subscription_count() and run.inbox['features'], 20.0, 'the robot')
    for omega_t in [0.05] * 20 + [0.5] * 20:               # the second saturates to 0.1 rad/s
        tilt.publish(Float64(data=omega_t))
        run.spin_for(0.05)
    assert run.stop() == {'hardware_robot': 0}
    table, record = read_trajectory(path)
    assert record['columns'][4:6] == ['theta_p', 'theta_t'] and table['command'].shape[1] == 4
    dt = np.diff(table['t'])
    assert table['theta_t'][0] == 0.05
    assert abs(table['theta_t'][-1] - 0.05 - np.sum(table['omega_t'][:-1] * dt)) < 1e-12
    assert set(table['omega_t']) == {0.0, 0.05, 0.1}
    for i in np.linspace(1, len(dt) - 2, 10).astype(int):
        np.testing.assert_allclose(integrate_for(state_of(table, i), command_of(table, i), dt[i]),
                                   state_of(table, i + 1), atol=1e-9)
    joints = [m for _, m in run.inbox['joint_states']]
    assert {tuple(sorted(m.name)) for m in joints} == {
        ('left_wheel_joint', 'pan_joint', 'right_wheel_joint', 'tilt_joint')}
    for m in joints[::25]:
        truth = true_state_at(table, seconds(record, m.header.stamp))
        assert abs(m.position[m.name.index('tilt_joint')] - truth[4]) < 1e-9
    # the features are the tilted camera's view (conftest: the rotation about y_c)
    for _, m in run.inbox['features'][::10]:
        truth = true_state_at(table, seconds(record, m.header.stamp))
        want, depth = pinhole(points_in_camera(truth, scenario.mounting, scenario.landmark),
                              scenario.intrinsics.focal_length)
        got = np.array([[p.position.x, p.position.y, p.position.z] for p in m.poses])
        np.testing.assert_allclose(got, np.column_stack((want, depth)), atol=1e-6)


# -- vpc_controller on the robot ---------------------------------------------------------------------

def drive_to_goal(run, tmp_path, feature_rate, pause=None, stamped=False, config=CONFIG):
    """Robot and controller on ``config`` until an OK 'goal reached'.

    ``pause``: (after s, for s) of joint_states; ``stamped``: cmd_vel as TwistStamped
    (enable_stamped_cmd_vel on both).  run.inbox['cmd_vel'] holds Twists either way.
    """
    path = tmp_path / 'trajectory.json'
    stamping = [f'enable_stamped_cmd_vel:={str(stamped).lower()}']
    start_robot(run, path, feature_rate, *stamping, config=config)
    run.start('vpc_controller', BIN / 'vpc_controller', '--ros-args', '--params-file', config,
              *CONTROLLER, '-p', *stamping)
    run.listen(TwistStamped if stamped else Twist, 'cmd_vel')
    run.listen(DiagnosticArray, 'vpc/status')
    status = run.inbox['vpc/status']
    run.spin_until(lambda: status, 40.0, 'the first status of vpc_controller')
    if pause:
        trigger = run.node.create_publisher(Float64, 'hardware_robot/pause_joint_states', 10)
        run.spin_until(lambda: trigger.get_subscription_count(), 10.0, 'the pause topic')
        run.spin_for(pause[0])
        trigger.publish(Float64(data=float(pause[1])))

    def reached():
        last = status[-1][1].status[0] if status else None
        return last is not None and last.level == DiagnosticStatus.OK and last.message == 'goal reached'
    run.spin_until(reached, 90.0, lambda: "vpc_controller's 'goal reached', last status: "
                   + str([s.status[0].message for _, s in status[-3:]]))
    run.spin_for(0.5)
    assert run.stop() == {'hardware_robot': 0, 'vpc_controller': 0}
    for name in ('hardware_robot', 'vpc_controller'):
        assert 'Traceback' not in run.log(name), run.log(name)[-3000:]
    if stamped:
        assert run.inbox['cmd_vel'] and all(m.header.frame_id == 'base_link' for _, m in run.inbox['cmd_vel'])
        run.inbox['cmd_vel'] = [(w, m.twist) for w, m in run.inbox['cmd_vel']]
    return read_trajectory(path)


def final_stop(scenario, table):
    """How the robot stopped: ||S - S*|| (px) when the first of base and pan stopped, and the
    time (s) between the two stops (they come on two topics)."""
    moving = np.any(table['command'] != 0.0, axis=1)
    base = np.nonzero(np.any(table['command'][:, :2] != 0.0, axis=1))[0][-1] + 1
    pan = np.nonzero(table['command'][:, 2] != 0.0)[0][-1] + 1
    first = len(moving) - 1 if moving[-1] else min(base, pan)
    return feature_error(scenario, state_of(table, first)), abs(table['t'][pan] - table['t'][base])


def assert_reached_safely(run, scenario, table):
    final = state_of(table, -1)
    error = feature_error(scenario, final)
    at_stop, gap = final_stop(scenario, table)
    assert error < scenario.params['run.convergence_threshold'], (
        f'final ||S - S*|| {error:.3f} px; {at_stop:.3f} px as the first of base and pan stopped, '
        f'the other {gap * 1e3:.1f} ms later; final state {final}')
    assert np.linalg.norm(final[:2] - scenario.initial_state[:2]) > 3.0
    clearance = clearances(scenario, table)
    assert clearance.min() > 0.0, f'collision: clearance {clearance.min():.4f} m'
    last = run.inbox['vpc/status'][-1][1].status[0]
    assert (last.level, last.message) == (DiagnosticStatus.OK, 'goal reached')
    commands = np.array([[m.linear.x, m.angular.z] for _, m in run.inbox['cmd_vel']])
    bounds = scenario.settings.bounds
    lower, upper = np.asarray(bounds.lower)[:2], np.asarray(bounds.upper)[:2]
    assert np.all(commands >= lower) and np.all(commands <= upper)


@pytest.mark.parametrize('feature_rate, stamped', [(2.0, True), (10.0, False)])
def test_the_controller_drives_the_robot_to_the_goal(dds_run, tmp_path, feature_rate, stamped):
    scenario = load_scenario(CONFIG)
    table, _ = drive_to_goal(dds_run, tmp_path, feature_rate, stamped=stamped)
    assert_reached_safely(dds_run, scenario, table)


def test_the_controller_drives_the_pan_tilt_robot_to_the_goal(dds_run, tmp_path):
    """The pan-tilt scene (a landmark high on a wall): the controller drives the tilt joint too
    (tilt_velocity), read back from the robot's tilt_joint, and turns the camera up to S*."""
    config = HERE.parent / 'config' / 'pan_tilt.yaml'
    scenario = load_scenario(config)
    table, _ = drive_to_goal(dds_run, tmp_path, 10.0, config=config)
    assert_reached_safely(dds_run, scenario, table)
    assert table['command'].shape[1] == 4 and np.any(table['command'][:, 3] != 0.0)
    assert abs(state_of(table, -1)[4] - scenario.goal_tilt) < 0.05      # the camera turned up


def test_the_controller_stops_without_joint_states_and_resumes(dds_run, tmp_path):
    scenario = load_scenario(CONFIG)
    rate = 10.0
    table, record = drive_to_goal(dds_run, tmp_path, rate, pause=(8.0, 2.0))
    assert_reached_safely(dds_run, scenario, table)
    (paused, resumed), = record['pauses']
    start = record['start_ns'] * 1e-9           # every time below: s after the robot's start
    commands = [(w - start, m.linear.x, m.angular.z) for w, m in dds_run.inbox['cmd_vel']]
    # zero velocity within one feature period once the pan angle is unknown: the controller may
    # extrapolate the last joint_states for controller.joint_state_tolerance; the first set
    # captured after that is published LATENCY later and answered by a stop
    tolerance = scenario.params['controller.joint_state_tolerance']
    stops = [w for w, v, omega in commands if w > paused and v == 0.0 and omega == 0.0]
    assert stops and stops[0] - paused <= tolerance + 1.0 / rate + LATENCY + ANSWER_TIME, stops[:1]
    statuses = [(w - start, s.status[0]) for w, s in dds_run.inbox['vpc/status']]
    errors = [(w, s) for w, s in statuses if paused < w < resumed]
    assert errors and all(s.level == DiagnosticStatus.ERROR and 'joint_states' in s.message
                          for w, s in errors if w > stops[0]), [s.message for _, s in errors]
    # no motion command while paused, and the robot stands still (its own watchdog-free truth)
    assert all(v == 0.0 and omega == 0.0 for w, v, omega in commands if stops[0] <= w < resumed)
    still = (table['t'] > stops[0] + ACTUATION + 0.01) & (table['t'] < resumed)
    assert np.ptp(table['x_r'][still]) < 1e-12 and np.ptp(table['y_r'][still]) < 1e-12
    # it moves again once joint_states are back
    moving = [w for w, v, omega in commands if w > resumed and (v != 0.0 or omega != 0.0)]
    assert moving and moving[0] - resumed <= 1.0 / rate + LATENCY + ANSWER_TIME, moving[:1]
