"""vpc_controller with inputs at their own rates, over DDS: the joining, the waits, the refusals.

Stamps are on the wall clock (the node runs without use_sim_time unless said):
the test's times t are seconds after a whole second BASE a little in the past,
stamped exactly in nanoseconds.  Expected commands come from the core (a fresh guarded
controller) given the pan angle the test computes by hand from the
joint_states it sent (interpolation, extrapolation with the velocity).
"""

import math
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, Twist
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Header
from visualization_msgs.msg import Marker, MarkerArray

from conftest import pinhole, points_in_camera
from ros_probe import CONFIG, Probe
from vpc_ros.core.closed_loop import make_controller
from vpc_ros.core.scenario import load_scenario
from builtin_interfaces.msg import Time

from vpc_ros.nodes.messages import features_message, stamp_key, to_time
from vpc_ros.nodes.obstacle_sensor import obstacles_message
from vpc_ros.nodes.qos import RELIABLE
from vpc_ros.nodes.vpc_controller import VPCControllerNode

HORIZONS = ['vpc.prediction_horizon:=10', 'vpc.control_horizon:=10', 'controller.feature_timeout:=10.0']
NS = 1_000_000_000


def values(status):
    return {kv.key: kv.value for kv in status.values}


class Rig(Probe):
    """The controller fed by this test's publishers; its answers found by stamp."""

    def __init__(self, ros, overrides=(), features_qos=RELIABLE, sim_time=False):
        self.overrides = [*HORIZONS, *overrides]
        ros('--params-file', CONFIG / 'omega03.yaml', *[a for o in self.overrides for a in ('-p', o)],
            *(['-p', 'use_sim_time:=true'] if sim_time else []))
        self.scenario = load_scenario(CONFIG / 'omega03.yaml', self.overrides)
        self.controller = VPCControllerNode()
        super().__init__(self.controller)
        for msg_type, topic in ((Twist, 'cmd_vel'), (Float64, 'pan_velocity'),
                                (DiagnosticArray, 'vpc/status')):
            self.listen(msg_type, topic)
        self.pub_f = self.node.create_publisher(PoseArray, 'features', features_qos)
        self.pub_j = self.node.create_publisher(JointState, 'joint_states', 10)
        self.pub_o = self.node.create_publisher(MarkerArray, 'obstacles', 10)
        for pub in (self.pub_f, self.pub_j, self.pub_o):
            self.wait_matched(pub)
        self.state = self.scenario.initial_state
        self.base = int(time.time()) - 2           # whole seconds: exact stamps

    def now(self):
        """The test time (s after self.base) of the wall clock, to the millisecond."""
        return round(time.time() - self.base, 3)

    def stamp(self, t):
        """builtin_interfaces/Time of test time t (s), exact to the nanosecond."""
        ns = self.base * NS + round(t * NS)
        return Time(sec=ns // NS, nanosec=ns % NS)

    def joints(self, t, names, positions, velocities=()):
        msg = JointState(name=list(names), position=[float(p) for p in positions],
                         velocity=[float(v) for v in velocities])
        msg.header.stamp = self.stamp(t)
        self.pub_j.publish(msg)

    def features(self, t, theta_p=None):
        """Publish the exact features of the start pose (pan theta_p) at t; (features, depth)."""
        state = self.state.copy()
        if theta_p is not None:
            state[3] = theta_p
        sc = self.scenario
        feats, depth = pinhole(points_in_camera(state, sc.mounting, sc.landmark), sc.intrinsics.focal_length)
        self.pub_f.publish(features_message(feats, depth, self.stamp(t)))
        return feats, depth

    def statuses(self, mode=None):
        return [m for m in self.inbox['vpc/status'] if mode is None or values(m.status[0])['mode'] == mode]

    def answer(self, t, timeout=10.0):
        """(status, command) answering the feature set stamped t: the i-th command-carrying status
        (all but 'refused' and 'qos') goes with the i-th cmd_vel and pan_velocity."""
        key = stamp_key(self.stamp(t))

        def carrying():
            return [m for m in self.inbox['vpc/status']
                    if values(m.status[0])['mode'] not in ('refused', 'qos')]

        def index():
            return next((i for i, m in enumerate(carrying()) if stamp_key(m.header.stamp) == key), None)
        self.spin_until(lambda: index() is not None and len(self.inbox['cmd_vel']) > index()
                        and len(self.inbox['pan_velocity']) > index(), timeout)
        i = index()
        cmd, pan = self.inbox['cmd_vel'][i], self.inbox['pan_velocity'][i]
        return carrying()[i].status[0], np.array([cmd.linear.x, cmd.angular.z, pan.data])

    def refusal(self, count_before, timeout=10.0):
        """The first 'refused' status after ``count_before`` of them."""
        self.spin_until(lambda: len(self.statuses('refused')) > count_before, timeout)
        return self.statuses('refused')[count_before].status[0]

    def expected(self, feats, depth, theta_p, obstacles=()):
        return make_controller(self.scenario).solve(feats, depth, theta_p, obstacles)


def test_the_pan_angle_is_interpolated_at_the_image_stamp_among_other_joints(ros):
    rig = Rig(ros, ['controller.pan_joint:=head_pan', 'controller.input_wait:=2.0'])
    t0 = rig.now()
    names = ['wheel_left', 'pan_joint', 'head_pan', 'wheel_right']     # 'pan_joint' is not ours here
    p0 = rig.state[3]                                                    # the start's pan angle
    rig.joints(t0, names, [3.0, 0.9, p0, -3.0], [1.0, 0.0, 0.0, 1.0])
    rig.joints(t0 + 0.1, names, [3.1, 0.9, p0 + 0.1, -2.9], [1.0, 0.0, 0.0, 1.0])
    theta = p0 + 0.1 * 0.4                                               # at t0 + 0.04
    feats, depth = rig.features(t0 + 0.04, theta)
    status, command = rig.answer(t0 + 0.04)
    expected = rig.expected(feats, depth, theta)
    assert status.level == DiagnosticStatus.OK and values(status)['mode'] == 'vpc', status.message
    assert abs(float(values(status)['theta_p']) - theta) < 1e-12
    np.testing.assert_allclose(command, expected.command, atol=1e-9)
    # the plan's cost tells the angle used (the first input may be saturated): not a neighbour's
    cost = float(values(status)['cost'])
    assert abs(cost - expected.cost) <= 1e-9 * expected.cost
    for neighbour in (p0, p0 + 0.1):
        assert abs(rig.expected(feats, depth, neighbour).cost - cost) > 1e-6 * cost
    rig.controller.destroy_node()


def test_beyond_the_newest_joint_state_the_angle_is_extrapolated_within_the_tolerance(ros):
    rig = Rig(ros, ['controller.input_wait:=0.05', 'controller.joint_state_tolerance:=0.1'])
    t0 = rig.now()
    p0 = rig.state[3]
    rig.joints(t0, ['pan_joint'], [p0], [0.5])
    theta = p0 + 0.5 * 0.06
    rig.spin_until(lambda: rig.controller.joints.newest('pan_joint') is not None)
    feats, depth = rig.features(t0 + 0.06, theta)          # waits 0.05 s for a newer joint_states
    status, command = rig.answer(t0 + 0.06)
    assert values(status)['mode'] == 'vpc', status.message
    assert abs(float(values(status)['theta_p']) - theta) < 1e-12
    np.testing.assert_allclose(command, rig.expected(feats, depth, theta).command, atol=1e-9)
    # 0.15 s beyond the newest: older than the tolerance, a stop naming the joint
    rig.features(t0 + 0.15)
    status, command = rig.answer(t0 + 0.15)
    assert status.level == DiagnosticStatus.ERROR
    assert status.message.startswith("stopped: joint_states 'pan_joint' older than 0.1 s")
    np.testing.assert_array_equal(command, np.zeros(3))
    rig.controller.destroy_node()


def test_a_joint_state_without_the_pan_joint_is_ignored_and_the_controller_waits(ros):
    rig = Rig(ros, ['controller.input_wait:=0.05'])
    t0 = rig.now()
    rig.joints(t0, ['wheel_left', 'wheel_right'], [1.0, 2.0])
    rig.spin_until(lambda: rig.controller.joints.ignored == 1)
    rig.features(t0)
    status, command = rig.answer(t0)
    assert status.level == DiagnosticStatus.ERROR
    assert status.message == "stopped: waiting for joint_states 'pan_joint'"
    assert values(status)['ignored_joint_states'] == '1' and values(status)['refused_joint_states'] == '0'
    np.testing.assert_array_equal(command, np.zeros(3))
    rig.controller.destroy_node()


def test_stale_or_missing_obstacles_stop_the_controller(ros):
    rig = Rig(ros, ['vpc.obstacle_constraint.enabled:=true', 'controller.obstacle_timeout:=0.5',
                    'controller.input_wait:=0.05'])
    t0 = rig.now()
    rig.joints(t0, ['pan_joint'], [rig.state[3]], [0.0])
    rig.features(t0)
    status, command = rig.answer(t0)
    assert status.message == 'stopped: waiting for obstacles'
    far = np.array([[-3.0, 3.0, 0.2]])                       # robot frame, behind and left
    rig.pub_o.publish(obstacles_message(far, [0], rig.stamp(t0 + 0.1)))
    rig.joints(t0 + 0.7, ['pan_joint'], [rig.state[3]], [0.0])
    rig.features(t0 + 0.7)                                    # obstacles 0.6 s old
    status, command = rig.answer(t0 + 0.7)
    assert status.level == DiagnosticStatus.ERROR
    assert status.message.startswith('stopped: obstacles older than 0.5 s (0.600 s')
    np.testing.assert_array_equal(command, np.zeros(3))
    rig.pub_o.publish(obstacles_message(far, [0], rig.stamp(t0 + 0.8)))
    rig.joints(t0 + 0.8, ['pan_joint'], [rig.state[3]], [0.0])
    feats, depth = rig.features(t0 + 0.8)                     # fresh: solved with them
    status, command = rig.answer(t0 + 0.8)
    assert values(status)['mode'] == 'vpc' and values(status)['obstacles_seen'] == '1', status.message
    np.testing.assert_allclose(command, rig.expected(feats, depth, rig.state[3], far).command, atol=1e-9)
    rig.controller.destroy_node()


def test_without_features_the_controller_says_it_waits_on_the_wall_clock(ros):
    rig = Rig(ros, ['controller.feature_timeout:=1.0'])
    rig.spin_until(lambda: any('waiting for features' in m.status[0].message for m in rig.statuses()), 5.0)
    st = next(m.status[0] for m in rig.statuses() if 'waiting for features' in m.status[0].message)
    assert st.level == DiagnosticStatus.ERROR and st.message == "stopped: waiting for features on 'features'"
    assert rig.inbox['cmd_vel'][-1].linear.x == 0.0 and rig.inbox['pan_velocity'][-1].data == 0.0
    rig.controller.destroy_node()


def test_without_features_the_controller_says_it_waits_under_sim_time(ros):
    from rosgraph_msgs.msg import Clock
    rig = Rig(ros, ['controller.feature_timeout:=1.0'], sim_time=True)
    pub_c = rig.node.create_publisher(Clock, '/clock', 10)
    rig.wait_matched(pub_c)
    pub_c.publish(Clock(clock=to_time(10.0)))
    t_end = time.monotonic() + 1.0                 # simulated time stands: no waiting status
    while time.monotonic() < t_end:
        rig.executor.spin_once(timeout_sec=0.05)
    assert not rig.statuses()
    pub_c.publish(Clock(clock=to_time(11.5)))      # 1.5 s of simulated time without features
    rig.spin_until(lambda: any('waiting for features' in m.status[0].message for m in rig.statuses()), 5.0)
    rig.controller.destroy_node()


def test_an_incompatible_qos_is_reported_in_the_status(ros):
    rig = Rig(ros, ['controller.feature_qos:=reliable'], features_qos=RELIABLE)
    rig.node.create_publisher(PoseArray, 'features', qos_profile_sensor_data)     # best effort
    rig.spin_until(lambda: rig.statuses('qos'))
    st = rig.statuses('qos')[0].status[0]
    assert st.level == DiagnosticStatus.ERROR
    assert st.message.startswith("incompatible QoS on 'features'") and 'RELIABILITY' in st.message
    rig.controller.destroy_node()


def _markers(rig, stamp, edit):
    msg = obstacles_message(np.array([[-3.0, 3.0, 0.2]]), [0], rig.stamp(stamp))
    edit(msg)
    return msg


def test_each_malformed_message_is_refused_and_good_input_still_answered(ros):
    rig = Rig(ros, ['vpc.obstacle_constraint.enabled:=true', 'controller.input_wait:=1.0'])
    t = rig.now()
    far = np.array([[-3.0, 3.0, 0.2]])

    def good(t):
        rig.joints(t, ['pan_joint'], [rig.state[3]], [0.0])
        rig.pub_o.publish(obstacles_message(far, [0], rig.stamp(t)))
        rig.features(t)
        status, command = rig.answer(t)
        assert values(status)['mode'] == 'vpc' and status.level == DiagnosticStatus.OK, status.message
        assert command[0] > 0
        return status

    good(t)
    bad_joints = [
        (lambda s: rig.joints(s, ['pan_joint'], []), '0 positions for 1 names'),
        (lambda s: rig.joints(s, ['pan_joint'], [math.nan]), 'non-finite position'),
        (lambda s: rig.joints(s, ['pan_joint'], [rig.state[3]], [0.0, 1.0]), '2 velocities for 1 names'),
        (lambda s: rig.pub_j.publish(JointState(header=Header(stamp=Time(sec=-1)), name=['pan_joint'],
                                                position=[0.0])), 'negative stamp'),
        (lambda s: rig.joints(s - 0.5, ['pan_joint'], [0.0]), 'older stamp'),
    ]
    bad_obstacles = [
        (lambda s: rig.pub_o.publish(MarkerArray()), 'no markers'),
        (lambda s: rig.pub_o.publish(_markers(rig, s, lambda m: setattr(m.markers[1].scale, 'x', math.nan))),
         'non-finite'),
        (lambda s: rig.pub_o.publish(_markers(rig, s, lambda m: [setattr(x.header, 'frame_id', 'odom')
                                                           for x in m.markers])), "frame 'odom'"),
        (lambda s: rig.pub_o.publish(_markers(rig, s, lambda m: setattr(
            m.markers[1], 'type', Marker.SPHERE))), 'expected CYLINDER'),
        (lambda s: rig.pub_o.publish(_markers(rig, s, lambda m: setattr(
            m.markers[1].header, 'stamp', rig.stamp(s + 0.01)))), 'different stamps'),
    ]
    topic_counts = {'joint_states': 0, 'obstacles': 0}
    for topic, cases in (('joint_states', bad_joints), ('obstacles', bad_obstacles)):
        for send, words in cases:
            t = max(t + 0.01, rig.now() - 1.0)     # (stamps keep behind the wall clock)
            before = len(rig.statuses('refused'))
            send(t)
            st = rig.refusal(before)
            topic_counts[topic] += 1
            assert st.level == DiagnosticStatus.WARN, st.message
            assert st.message.startswith(f'{topic} refused: '), st.message
            assert words in st.message, (words, st.message)
            assert values(st)[f'refused_{topic}'] == str(topic_counts[topic])
            status = good(t + 0.005)
            assert values(status)[f'refused_{topic}'] == str(topic_counts[topic])
    # feature sets: each answered by a stop saying why, then good input is solved again
    sc = rig.scenario
    feats, depth = pinhole(points_in_camera(rig.state, sc.mounting, sc.landmark), sc.intrinsics.focal_length)
    nan = feats.copy()
    nan[1, 0] = math.nan
    cases = [(features_message(nan, depth, None), 'non-finite feature or depth'),
             (features_message(np.zeros((0, 2)), np.zeros(0), None), 'no features (empty PoseArray)'),
             (features_message(feats[:3], depth[:3], None), 'got 3 features, expected 4'),
             (features_message(feats, -depth, None), 'non-positive depth'),
             (features_message(feats, depth, None), 'ahead of the node clock')]
    for i, (msg, words) in enumerate(cases):
        t = max(t + 0.01, rig.now() - 1.0)
        stamp = t + (5.0 if words.startswith('ahead') else 0.0)
        msg.header.stamp = rig.stamp(stamp)
        rig.joints(t, ['pan_joint'], [rig.state[3]], [0.0])
        rig.pub_o.publish(obstacles_message(far, [0], rig.stamp(t)))
        rig.pub_f.publish(msg)
        status, command = rig.answer(stamp)
        assert status.level == DiagnosticStatus.ERROR and words in status.message, status.message
        assert values(status)['refused_features'] == str(i + 1)
        np.testing.assert_array_equal(command, np.zeros(3))
        good(t + 0.005)
    assert rig.controller.context.ok()
    rig.controller.destroy_node()


def test_the_core_mode_goal_is_reported_ok_with_its_zero_command(ros):
    import dataclasses

    rig = Rig(ros, ['controller.input_wait:=1.0'])
    core = rig.controller.controller
    solve = core.solve

    def at_goal(*args, **kwargs):          # the core's answer at the goal (a goal threshold given)
        result = solve(*args, **kwargs)
        return dataclasses.replace(result, mode='goal', reason='goal reached', status='goal reached',
                                   command=np.zeros(3))
    core.solve = at_goal
    t = rig.now() - 1.0
    rig.joints(t, ['pan_joint'], [rig.state[3]], [0.0])
    rig.features(t)
    status, command = rig.answer(t)
    assert status.level == DiagnosticStatus.OK and status.message == 'goal reached'
    assert values(status)['mode'] == 'goal'
    np.testing.assert_array_equal(command, np.zeros(3))
    rig.controller.destroy_node()


def test_the_time_between_image_stamps_is_the_elapsed_time_of_the_step(ros):
    from vpc_ros.nodes.vpc_controller import CORE_TAKES_ELAPSED

    rig = Rig(ros, ['controller.input_wait:=1.0'])
    core = rig.controller.controller
    solve, calls = core.solve, []

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return solve(*args, **kwargs)
    core.solve = spy
    t = rig.now() - 1.0
    for dt in (0.0, 0.3, 1.25):                 # features at 3.3 Hz, then at 0.8 Hz
        rig.joints(t + dt, ['pan_joint'], [rig.state[3]], [0.0])
        rig.features(t + dt)
        status, _ = rig.answer(t + dt)
        assert values(status)['mode'] == 'vpc', status.message
        got = values(status)['elapsed']
        expected = {0.0: '', 0.3: 0.3, 1.25: 0.95}[dt]
        assert got == expected if expected == '' else abs(float(got) - expected) < 1e-9, (dt, got)
        if CORE_TAKES_ELAPSED:
            assert calls[-1]['elapsed'] == (None if expected == '' else float(got))
        else:
            assert 'elapsed' not in calls[-1]
    rig.controller.destroy_node()
