"""The simulator node with a probe acting as the controller, over real DDS.

Expected states come from the exact kinematics (vpc_ros.core.kinematics.step)
and the exact projection, computed independently of the node.
"""

import time

import numpy as np
import pytest
from rclpy.qos import qos_profile_sensor_data
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, Twist, TwistStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64, Float64MultiArray

from ros_probe import CONFIG, Probe
from vpc_ros.core.closed_loop import measure_features
from vpc_ros.core.kinematics import step
from vpc_ros.core.scenario import load_scenario
from vpc_ros.nodes.messages import features_from_message, quaternion_yaw, stamp_key
from vpc_ros.nodes.qos import RELIABLE
from vpc_ros.nodes.simulator import SimulatorNode
from vpc_ros.vision.renderer import render


def pose_of(odom, reference_yaw=0.0):
    """[x, y, yaw] of an odometry, yaw unwrapped to within pi of ``reference_yaw``."""
    p = odom.pose.pose
    yaw = quaternion_yaw(p.orientation)
    yaw += 2.0 * np.pi * np.round((reference_yaw - yaw) / (2.0 * np.pi))
    return np.array([p.position.x, p.position.y, yaw])


class Controller(Probe):
    """The probe subscribes to the camera side and publishes commands, as vpc_controller does."""

    def __init__(self, node, stamped=False, pan_array=False, tilt=False):
        super().__init__(node)
        for msg_type, topic, qos in ((Odometry, 'odom', 10), (JointState, 'joint_states', 10),
                                     (DiagnosticArray, 'simulator/status', 10),
                                     (PoseArray, 'features/ground_truth', RELIABLE),
                                     (Image, 'camera/image_raw', RELIABLE),
                                     (Image, 'camera/depth/image_raw', RELIABLE),
                                     (CameraInfo, 'camera/camera_info', RELIABLE)):
            self.listen(msg_type, topic, qos)
        self.stamped = stamped
        self.cmd = self.node.create_publisher(TwistStamped if stamped else Twist, 'cmd_vel', 10)
        self.pan_array = pan_array
        self.pan = self.node.create_publisher(Float64MultiArray if pan_array else Float64,
                                              'pan_controller/commands' if pan_array else 'pan_velocity',
                                              10)
        self.tilt = (self.node.create_publisher(Float64, 'tilt_velocity', 10)
                     if tilt and not pan_array else None)

    def wait_heard(self):
        """Until the simulator's command subscriptions are matched to our publishers."""
        self.spin_until(lambda: self.cmd.get_subscription_count() and self.pan.get_subscription_count())

    def send(self, v, w, wp, wt=None):
        """Q = [v, omega_r, omega_p(, omega_t)]: omega_t on tilt_velocity, or the array's second entry."""
        twist = Twist()
        twist.linear.x, twist.angular.z = v, w
        self.cmd.publish(TwistStamped(twist=twist) if self.stamped else twist)
        joints = [wp] if wt is None else [wp, wt]
        if self.tilt is not None and wt is not None:
            self.tilt.publish(Float64(data=wt))
        self.pan.publish(Float64MultiArray(data=joints) if self.pan_array else Float64(data=wp))


def test_lockstep_step_is_the_exact_kinematics(ros):
    ros('--params-file', CONFIG / 'omega03.yaml')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    assert scenario.params['simulator.depth_encoding'] == '32FC1'        # the default
    node = SimulatorNode()
    probe = Controller(node)
    probe.spin_until(lambda: probe.inbox['odom'] and probe.inbox['features/ground_truth']
                     and probe.inbox['camera/depth/image_raw'] and probe.inbox['camera/camera_info'])
    state0 = scenario.initial_state
    np.testing.assert_allclose(pose_of(probe.inbox['odom'][0], state0[2]), state0[:3], atol=1e-12)
    features, depth = features_from_message(probe.inbox['features/ground_truth'][0])
    exact_f, exact_z = measure_features(scenario, state0)
    np.testing.assert_allclose(features, exact_f, atol=1e-9)
    np.testing.assert_allclose(depth, exact_z, atol=1e-12)
    image = probe.inbox['camera/image_raw'][0]
    assert (image.encoding, image.width, image.height) == ('mono8', 640, 480)
    assert_depth_image(probe.inbox['camera/depth/image_raw'][0], '32FC1', exact_z)
    assert probe.inbox['camera/camera_info'][0].k[0] == scenario.intrinsics.focal_length
    # v = 1.0 m/s is outside [0, 0.4]: saturated to 0.4, then integrated exactly over T_s
    probe.wait_heard()
    probe.send(1.0, 0.05, -0.02)
    probe.spin_until(lambda: len(probe.inbox['odom']) >= 2 and len(probe.inbox['joint_states']) >= 2)
    expected = step(state0, [0.4, 0.05, -0.02], scenario.delta_t)
    np.testing.assert_allclose(pose_of(probe.inbox['odom'][1], expected[2]), expected[:3], atol=1e-12)
    assert abs(probe.inbox['joint_states'][1].position[0] - expected[3]) < 1e-12
    stamp = probe.inbox['odom'][1].header.stamp
    assert stamp.sec * 1e9 + stamp.nanosec == round(scenario.delta_t * 1e9)
    node.destroy_node()


def test_stamped_commands_and_forward_command_pan(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'enable_stamped_cmd_vel:=true')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = SimulatorNode()
    probe = Controller(node, stamped=True, pan_array=True)
    probe.spin_until(lambda: probe.inbox['odom'])
    probe.wait_heard()
    probe.send(0.2, float('nan'), 0.07)          # NaN rejected: treated as zero
    probe.spin_until(lambda: len(probe.inbox['odom']) >= 2)
    expected = step(scenario.initial_state, [0.2, 0.0, 0.07], scenario.delta_t)
    np.testing.assert_allclose(pose_of(probe.inbox['odom'][1], expected[2]), expected[:3], atol=1e-12)
    node.destroy_node()


@pytest.mark.parametrize('pan_array', (False, True))
def test_lockstep_with_a_tilt_joint(ros, pan_array):
    """With tilt bounds the tilt is a 4th input: the step waits for it, integrates it exactly
    (tilt_velocity, or the second entry of the forward-command array), publishes tilt_joint and
    renders the tilted camera; an array with one entry is refused (the step is not taken)."""
    overrides = ['robot.tilt_angle:=-0.1', 'robot.tilt_velocity_bounds:=[-0.05, 0.05]']
    ros('--params-file', CONFIG / 'omega03.yaml', *[a for o in overrides for a in ('-p', o)])
    scenario = load_scenario(CONFIG / 'omega03.yaml', overrides)
    node = SimulatorNode()
    probe = Controller(node, pan_array=pan_array, tilt=True)
    probe.spin_until(lambda: probe.inbox['odom'] and probe.inbox['camera/image_raw'])
    state0 = scenario.initial_state
    joint = probe.inbox['joint_states'][0]
    assert list(joint.name) == ['pan_joint', 'tilt_joint']
    np.testing.assert_allclose(joint.position, state0[3:5], atol=1e-12)
    probe.wait_heard()
    probe.send(0.2, 0.05, 0.02)     # no omega_t: the array is refused, or lockstep waits for the tilt
    probe.spin_for(0.5)
    assert len(probe.inbox['odom']) == 1
    probe.send(0.2, 0.05, 0.02, 0.2)                # omega_t saturated to 0.05
    probe.spin_until(lambda: len(probe.inbox['joint_states']) >= 2
                     and len(probe.inbox['camera/image_raw']) >= 2)
    expected = step(state0, [0.2, 0.05, 0.02, 0.05], scenario.delta_t)
    joint = probe.inbox['joint_states'][1]
    np.testing.assert_allclose(joint.position, expected[3:5], atol=1e-12)
    np.testing.assert_allclose(joint.velocity, [0.02, 0.05], atol=1e-12)
    image = probe.inbox['camera/image_raw'][1]
    mono = exact_image(scenario, expected)
    np.testing.assert_array_equal(np.frombuffer(image.data, dtype=np.uint8).reshape(mono.shape), mono)
    untilted = exact_image(scenario, np.append(expected[:4], 0.0))
    assert np.abs(untilted.astype(int) - mono).max() > 0
    node.destroy_node()


def test_lockstep_pairs_a_pan_command_only_with_the_cmd_vel_before_it(ros):
    """Half an answer (a pan command whose cmd_vel was lost: a controller just restarted) is not
    paired with the next answer's cmd_vel: the step applies that answer's own pan command."""
    ros('--params-file', CONFIG / 'omega03.yaml')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = SimulatorNode()
    probe = Controller(node)
    probe.spin_until(lambda: probe.inbox['odom'])
    probe.wait_heard()
    probe.pan.publish(Float64(data=0.0))                  # the stop's pan half, alone
    probe.spin_until(lambda: node.fresh[1])
    assert len(probe.inbox['odom']) == 1                  # half an answer: still step 0
    probe.send(0.3, -0.05, 0.04)
    probe.spin_until(lambda: len(probe.inbox['odom']) >= 2 and len(probe.inbox['joint_states']) >= 2)
    expected = step(scenario.initial_state, [0.3, -0.05, 0.04], scenario.delta_t)
    np.testing.assert_allclose(pose_of(probe.inbox['odom'][1], expected[2]), expected[:3], atol=1e-12)
    assert abs(probe.inbox['joint_states'][1].position[0] - expected[3]) < 1e-12   # its own pan
    node.destroy_node()


def test_lockstep_publishes_an_unanswered_step_again(ros):
    """A lost message or a restarted controller: step k comes again, unchanged, until answered."""
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'simulator.lockstep_timeout:=0.3')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = SimulatorNode()
    probe = Controller(node)
    probe.spin_until(lambda: len(probe.inbox['odom']) >= 3 and len(probe.inbox['features/ground_truth']) >= 3
                     and len(probe.inbox['simulator/status']) >= 2)
    odoms = probe.inbox['odom']
    assert all(o.header.stamp == odoms[0].header.stamp for o in odoms)          # still step 0
    state0 = scenario.initial_state
    for o in odoms:
        np.testing.assert_allclose(pose_of(o, state0[2]), state0[:3], atol=1e-12)
    exact_f, _ = measure_features(scenario, state0)
    for m in probe.inbox['features/ground_truth']:
        np.testing.assert_allclose(features_from_message(m)[0], exact_f, atol=1e-9)
    status = probe.inbox['simulator/status'][0].status[0]
    assert status.level == status.WARN and status.name == 'simulator'
    assert status.message.startswith('no base and pan command for step 0 within simulator.lockstep_timeout')
    assert 'published again' in status.message
    assert {kv.key: kv.value for kv in status.values}['step'] == '0'
    # the answer, however late, is applied to step 0: one exact step, then step 1
    probe.wait_heard()
    probe.send(0.3, -0.05, 0.04)
    probe.spin_until(lambda: any(o.header.stamp != odoms[0].header.stamp for o in probe.inbox['odom']))
    step1 = next(o for o in probe.inbox['odom'] if o.header.stamp != odoms[0].header.stamp)
    expected = step(state0, [0.3, -0.05, 0.04], scenario.delta_t)
    np.testing.assert_allclose(pose_of(step1, expected[2]), expected[:3], atol=1e-12)
    assert step1.header.stamp.sec * 1e9 + step1.header.stamp.nanosec == round(scenario.delta_t * 1e9)
    node.destroy_node()


def test_a_late_clock_subscriber_gets_the_steps_published_before_it(ros):
    """/clock is transient local: a subscription created after steps 0 and 1 were published
    (a tool started late, a discovery that lagged) gets both at once, without a new step; a
    volatile subscription matches too but only hears later steps."""
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from rosgraph_msgs.msg import Clock
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'simulator.lockstep_timeout:=60.0')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = SimulatorNode()
    probe = Controller(node)
    probe.spin_until(lambda: probe.inbox['odom'])
    probe.wait_heard()
    probe.send(0.1, 0.0, 0.0)
    probe.spin_until(lambda: len(probe.inbox['odom']) >= 2)            # step 1 published
    late, volatile = [], []
    probe.node.create_subscription(Clock, '/clock', late.append,
                                   QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    probe.node.create_subscription(Clock, '/clock', volatile.append, 10)
    probe.spin_until(lambda: len(late) >= 2)
    assert [stamp_key(m.clock) for m in late] == [0, round(scenario.delta_t * 1e9)]
    assert len(probe.inbox['odom']) == 2                              # no step since
    assert node.pub_clock.get_subscription_count() >= 2 and volatile == []
    node.destroy_node()


def assert_depth_image(msg, encoding, exact_z):
    """The depth image holds each point's depth on its disc (16UC1: rounded to the mm), nothing else."""
    dtype = np.uint16 if encoding == '16UC1' else np.float32
    row = 640 * np.dtype(dtype).itemsize
    assert (msg.encoding, msg.width, msg.height, msg.step) == (encoding, 640, 480, row)
    values = np.frombuffer(msg.data, dtype=dtype)
    found = np.unique(values[values > 0] if encoding == '16UC1' else values[np.isfinite(values)])
    expected = np.rint(exact_z * 1e3) if encoding == '16UC1' else exact_z.astype(np.float32)
    np.testing.assert_array_equal(found, np.unique(expected))


@pytest.mark.parametrize('encoding', ('bgr8', 'yuv422'))
def test_camera_image_in_a_colour_encoding_when_asked(ros, encoding):
    """simulator.image_encoding: the camera image in that encoding (its channels, the step of a row
    of them), and the feature extractor's grey of it is the exact mono8 image."""
    from vpc_ros.nodes.feature_extractor import image_to_mono8

    ros('--params-file', CONFIG / 'omega03.yaml', '-p', f'simulator.image_encoding:={encoding}')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = SimulatorNode()
    probe = Controller(node)
    probe.spin_until(lambda: probe.inbox['camera/image_raw'])
    image = probe.inbox['camera/image_raw'][0]
    channels = {'bgr8': 3, 'yuv422': 2}[encoding]
    assert (image.encoding, image.width, image.height, image.step) == (encoding, 640, 480, 640 * channels)
    np.testing.assert_array_equal(image_to_mono8(image), exact_image(scenario, scenario.initial_state))
    node.destroy_node()


def test_16uc1_depth_image_when_asked(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'simulator.depth_encoding:=16UC1')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = SimulatorNode()
    probe = Controller(node)
    probe.spin_until(lambda: probe.inbox['camera/depth/image_raw'])
    assert_depth_image(probe.inbox['camera/depth/image_raw'][0], '16UC1',
                       measure_features(scenario, scenario.initial_state)[1])
    node.destroy_node()


def test_realtime_watchdog_stops_the_robot(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'simulator.mode:=realtime',
        '-p', 'sampling_time:=0.05', '-p', 'simulator.command_timeout:=0.3')
    node = SimulatorNode()
    probe = Controller(node)
    probe.spin_until(lambda: probe.inbox['odom'])
    probe.wait_heard()
    probe.send(0.4, 0.0, 0.0)
    sent = time.monotonic()
    probe.spin_until(lambda: time.monotonic() - sent > 2.0, timeout=10.0)
    odoms = list(probe.inbox['odom'])
    # the status of a step may arrive just after its odometry: collect the stragglers
    probe.spin_until(lambda: time.monotonic() - sent > 2.5, timeout=10.0)
    moving = [o for o in odoms if o.twist.twist.linear.x > 0]
    assert moving, 'the command was never applied'
    # after the watchdog fired, the base stands still: the last odometries carry the same pose
    last = [pose_of(o) for o in odoms[-5:]]
    assert all(o.twist.twist.linear.x == 0.0 for o in odoms[-5:])
    np.testing.assert_allclose(last, [last[0]] * 5, atol=1e-12)
    travelled = np.linalg.norm(last[-1][:2] - pose_of(odoms[0])[:2])
    # 0.4 m/s for at most the timeout (0.3 s) plus one period of hold
    assert 0.0 < travelled <= 0.4 * (0.3 + 2 * 0.05) + 1e-9
    # every step run with zero velocity by the watchdog is reported on simulator/status
    reported = {round(float({kv.key: kv.value for kv in m.status[0].values}['stamp']) / 0.05)
                for m in probe.inbox['simulator/status']}
    assert all('watchdog: base and pan command older than simulator.command_timeout' in m.status[0].message
               for m in probe.inbox['simulator/status'])
    stopped = {round((o.header.stamp.sec + o.header.stamp.nanosec * 1e-9) / 0.05) - 1 for o in odoms
               if o.twist.twist.linear.x == 0.0 and o.header.stamp != odoms[0].header.stamp}
    assert stopped and stopped <= reported, (stopped - reported)
    assert not reported & {round((o.header.stamp.sec + o.header.stamp.nanosec * 1e-9) / 0.05) - 1
                           for o in moving}
    node.destroy_node()


def start_realtime(ros, command_timeout):
    """A real-time simulator on omega03 and a probe, just after a step was published (a period ahead).

    Returns (scenario, node, probe, images received, odom of that step, its exact state
    [x, y, theta, pan]).
    """
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'simulator.mode:=realtime',
        '-p', f'simulator.command_timeout:={command_timeout}')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = SimulatorNode()
    probe = Controller(node)
    images = []                                     # best effort in real time, as the node publishes
    probe.node.create_subscription(Image, 'camera/image_raw', images.append, qos_profile_sensor_data)
    probe.spin_until(lambda: probe.inbox['odom'])
    probe.wait_heard()
    count = len(probe.inbox['odom'])
    probe.spin_until(lambda: len(probe.inbox['odom']) > count)
    odom = probe.inbox['odom'][-1]
    probe.spin_until(lambda: probe.inbox['joint_states'][-1].header.stamp == odom.header.stamp)
    state = np.append(pose_of(odom, node.state[2]), probe.inbox['joint_states'][-1].position[:2])
    return scenario, node, probe, images, odom, state


def exact_image(scenario, state):
    """The mono8 image (H, W) of the landmark at ``state`` (omega03: no noise, no blur)."""
    features, depth = measure_features(scenario, state)
    return render(features, depth, scenario.intrinsics, scenario.params['simulator.marker_radius'])[0]


def test_realtime_frame_rendered_ahead_is_that_of_the_command_applied(ros):
    """The camera frame of step k+1, rendered ahead when the commands of step k come, is replaced
    when a later command changes the state: the images published are those of the state published."""
    scenario, node, probe, images, odom, state = start_realtime(ros, 5.0)
    probe.send(0.2, 0.05, 0.0)
    probe.spin_until(lambda: node.ahead is not None)
    first = node.ahead
    probe.send(0.4, -0.1, 0.1)                                       # the same period: replaces it
    probe.spin_until(lambda: node.ahead is not None and node.ahead is not first)
    def later(o):
        return stamp_key(o.header.stamp) > stamp_key(odom.header.stamp)

    probe.spin_until(lambda: any(later(o) for o in probe.inbox['odom']))
    after = next(o for o in probe.inbox['odom'] if later(o))
    expected = step(state, [0.4, -0.1, 0.1], scenario.delta_t)
    np.testing.assert_allclose(pose_of(after, expected[2]), expected[:3], atol=1e-9)
    probe.spin_until(lambda: any(m.header.stamp == after.header.stamp for m in images))
    image = next(m for m in images if m.header.stamp == after.header.stamp)
    mono = exact_image(scenario, expected)
    np.testing.assert_array_equal(np.frombuffer(image.data, dtype=np.uint8).reshape(mono.shape), mono)
    # the first command's frame would differ: the test sees a stale frame
    stale = exact_image(scenario, step(state, [0.2, 0.05, 0.0], scenario.delta_t))
    assert np.abs(stale.astype(int) - mono).max() > 0
    node.destroy_node()


def test_realtime_frame_rendered_ahead_is_dropped_when_the_watchdog_stops(ros):
    """Commands older than simulator.command_timeout at the step: zero velocity is applied, and the
    images published are those of the state that gives, not of the frame rendered for the commands."""
    scenario, node, probe, images, odom, state = start_realtime(ros, 0.2)
    probe.send(0.4, 0.1, 0.1)
    probe.spin_until(lambda: node.ahead is not None)
    np.testing.assert_allclose(node.ahead[1], step(state, [0.4, 0.1, 0.1], scenario.delta_t), atol=1e-9)
    probe.spin_until(lambda: any(m.header.stamp != odom.header.stamp for m in images[-1:]))
    mono = exact_image(scenario, state)                         # the watchdog held the robot
    np.testing.assert_array_equal(np.frombuffer(images[-1].data, dtype=np.uint8).reshape(mono.shape), mono)
    node.destroy_node()
