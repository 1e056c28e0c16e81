"""Malformed messages sent to the four running product nodes over DDS; none may fall over.

simulator (realtime), feature_extractor, obstacle_sensor and vpc_controller run as the
installed executables on a domain of their own, closing the loop on omega07.  Every input
topic of theirs then gets malformed messages (NaN, empty, mismatched lengths, bad stamps,
malformed images ...), stamped near the current simulated time so that they compete with the
good ones.  Afterwards every process must still run with no traceback in its output, and
still answer good input: the controller the simulator's next feature sets (a VPC command,
status OK, no stop, every obstacle seen), the extractor the next images (features), the
obstacle sensor the next odometry, the simulator the next commands (it keeps stepping within
the bounds).
"""

import sys
import time
from pathlib import Path

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import Pose, PoseArray, Twist
from nav_msgs.msg import Odometry
from rclpy.qos import qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64, Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from vpc_ros.core.closed_loop import measure_features
from vpc_ros.core.scenario import load_scenario
from vpc_ros.nodes.messages import PAN_JOINT, features_message, to_seconds, to_time
from vpc_ros.nodes.obstacle_sensor import obstacles_message
from vpc_ros.nodes.qos import CLOCK
from vpc_ros.nodes.simulator import image_message
from vpc_ros.vision.renderer import render

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'omega07.yaml'
BIN = Path(sys.executable).parent
NODES = ('simulator', 'feature_extractor', 'obstacle_sensor', 'vpc_controller')
NAN, INF = float('nan'), float('inf')
IMAGE_PAIRS = 8     # malformed image pairs, stamped now + 0.02 + 0.001 k s: camera, then depth
WATCH = 3.0         # s of simulated time watched after the malformed messages


def joint_state(stamp, names, position, velocity=None):
    msg = JointState(name=names, position=position, velocity=velocity or [])
    msg.header.stamp = stamp
    return msg


def poses(stamp, rows):
    msg = PoseArray()
    msg.header.stamp, msg.header.frame_id = stamp, 'camera_optical_frame'
    for x, y, z in rows:
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = x, y, z
        msg.poses.append(pose)
    return msg


def raw_image(stamp, encoding, width, height, step, size):
    msg = Image(width=width, height=height, encoding=encoding, step=step, data=bytes(size))
    msg.header.stamp = stamp
    return msg


def twist(v, omega):
    msg = Twist()
    msg.linear.x, msg.angular.z = v, omega
    return msg


def odometry(stamp, x, y, qz, qw):
    msg = Odometry()
    msg.header.stamp = stamp
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = qz, qw
    return msg


def markers(stamp, rows):
    """A MarkerArray of CYLINDERs [x, y, diameter] (no DELETEALL first)."""
    msg = MarkerArray()
    for i, (x, y, d) in enumerate(rows):
        m = Marker(type=Marker.CYLINDER, action=Marker.ADD, id=i, ns='obstacles')
        m.header.stamp, m.header.frame_id = stamp, 'base_link'
        m.pose.position.x, m.pose.position.y = x, y
        m.scale.x = m.scale.y = d
        msg.markers.append(m)
    return msg


def malformed(scenario, now):
    """(topic, message) pairs: every malformed input of the module docstring at sim time ``now``."""
    t = to_time(now + 0.01)                      # between two steps: a join by time may use it
    ahead, back = to_time(now + 5.0), to_time(now - 2.0)
    features, depth = measure_features(scenario, scenario.initial_state)
    good = np.column_stack((features, depth))
    mono, _ = render(features, depth, scenario.intrinsics, 4.0)
    width, height = scenario.intrinsics.width, scenario.intrinsics.height
    js = 'joint_states'
    yield js, joint_state(t, [PAN_JOINT], [NAN], [0.0])
    yield js, joint_state(t, [PAN_JOINT], [], [])
    yield js, joint_state(t, [PAN_JOINT, 'left_wheel_joint'], [0.3], [0.0, 0.0, 0.0])
    yield js, joint_state(t, ['left_wheel_joint', PAN_JOINT], [0.1, 0.3], [INF])
    yield js, joint_state(Time(sec=-5, nanosec=0), [PAN_JOINT], [0.3], [0.0])
    yield js, joint_state(t, [PAN_JOINT], [0.3], [0.0])
    yield js, joint_state(back, [PAN_JOINT], [0.3], [0.0])     # older than the one before
    yield js, joint_state(t, [PAN_JOINT, PAN_JOINT], [0.3, 1.0], [0.0, 0.0])
    yield 'features', poses(t, [[NAN, NAN, NAN]] * len(good))
    yield 'features', poses(t, [[x, y, NAN] for x, y, _ in good])
    yield 'features', poses(t, [])
    yield 'features', poses(t, good[:-1].tolist())
    yield 'features', poses(ahead, good.tolist())
    yield 'features', poses(Time(sec=-5, nanosec=0), good.tolist())
    # images: each malformed one paired with a well-formed partner of the same stamp
    for k, (bad, partner) in enumerate((
            (raw_image(t, 'rgb8', width, height, 3 * width, 3 * width * height), 'depth'),
            (raw_image(t, 'mono8', width, height, width, width * height - 1), 'depth'),
            (raw_image(t, 'mono8', 0, 0, 0, 0), 'depth'),
            (raw_image(t, 'mono8', width, height, width - 1, width * height), 'depth'),
            (raw_image(t, 'mono16', 8, 8, 16, 128), 'image'),
            (raw_image(t, '32FC1', width, height, 4 * width, 4 * width * height - 4), 'image'),
            (raw_image(t, '32FC1', 0, 0, 0, 0), 'image'),
            (raw_image(t, '16UC1', 8, 8, 4, 128), 'image'))):
        stamp = to_time(now + 0.02 + 0.001 * k)           # a stamp of their own: a pair
        bad.header.stamp = stamp
        if partner == 'depth':                   # a bad camera image, a (small, odd) depth image
            yield 'camera/image_raw', bad
            yield 'camera/depth/image_raw', raw_image(stamp, '32FC1', 4, 4, 16, 64)
        else:                                    # a good camera image, a bad depth image
            yield 'camera/image_raw', image_message(mono, 'mono8', stamp)
            yield 'camera/depth/image_raw', bad
    yield 'camera/camera_info', CameraInfo(width=0, height=0)
    yield 'obstacles', markers(t, [[NAN, 0.5, 0.6], [1.0, NAN, 0.6]])
    yield 'obstacles', markers(t, [[1.0, 0.5, -0.6]])
    yield 'obstacles', markers(t, [[1.0, 0.5, INF]])
    yield 'obstacles', MarkerArray()
    yield 'obstacles', obstacles_message(np.zeros((0, 3)), [], ahead)
    yield 'odom', odometry(t, NAN, 0.0, 0.0, 1.0)
    yield 'odom', odometry(t, 0.0, 0.0, NAN, NAN)
    yield 'odom', odometry(t, INF, -INF, 0.0, 0.0)
    yield 'cmd_vel', twist(NAN, 0.0)
    yield 'cmd_vel', twist(0.1, INF)
    yield 'cmd_vel', twist(-INF, NAN)
    yield 'pan_velocity', Float64(data=NAN)
    yield 'pan_velocity', Float64(data=-INF)
    yield 'pan_controller/commands', Float64MultiArray(data=[])
    yield 'pan_controller/commands', Float64MultiArray(data=[NAN, 1.0])
    # and, last, a good feature set the controller must answer normally when it can
    yield 'features', features_message(features, depth, to_time(now + 0.03))


TYPES = {'joint_states': JointState, 'features': PoseArray, 'camera/image_raw': Image,
         'camera/depth/image_raw': Image, 'camera/camera_info': CameraInfo, 'obstacles': MarkerArray,
         'odom': Odometry, 'cmd_vel': Twist, 'pan_velocity': Float64,
         'pan_controller/commands': Float64MultiArray}
SENSOR = {'features', 'camera/image_raw', 'camera/depth/image_raw', 'camera/camera_info'}


def test_malformed_messages_leave_every_node_running_and_answering(dds_run):
    run = dds_run
    scenario = load_scenario(CONFIG, ['simulator.mode:=realtime'])
    common = ['--ros-args', '--params-file', CONFIG, '-p', 'simulator.mode:=realtime']
    for name in NODES:
        sim_time = ['-p', 'use_sim_time:=true'] if name == 'vpc_controller' else []
        run.start(name, BIN / name, *common, *sim_time)
    run.listen(Clock, '/clock', CLOCK)
    run.listen(DiagnosticArray, 'vpc/status')
    run.listen(PoseArray, 'features', qos_profile_sensor_data)
    run.listen(MarkerArray, 'obstacles')
    run.listen(Odometry, 'odom')
    run.listen(Twist, 'cmd_vel')
    run.listen(DiagnosticArray, 'feature_extractor/status')
    publishers = {topic: run.node.create_publisher(kind, topic, qos_profile_sensor_data if topic in SENSOR
                                                   else 10) for topic, kind in TYPES.items()}

    def answered(after, since=0.0):
        """Every node has answered good input stamped after ``after`` (sim time s), received
        after ``since`` (wall time s: the probe hears its own malformed messages too)."""
        def new(topic):
            return [m for w, m in run.inbox[topic] if w > since]
        status = [m.status[0] for m in new('vpc/status') if to_seconds(m.header.stamp) > after]
        return (any(s.level == DiagnosticStatus.OK and {v.key: v.value for v in s.values}['mode'] == 'vpc'
                    for s in status)
                and any(to_seconds(m.header.stamp) > after for m in new('features'))
                and any(to_seconds(m.markers[0].header.stamp) > after for m in new('obstacles') if m.markers)
                and any(to_seconds(m.header.stamp) > after for m in new('odom')))
    run.spin_until(lambda: answered(0.0), 60.0, 'the closed loop')
    run.spin_until(lambda: all(p.get_subscription_count() for p in publishers.values()
                               if p.topic_name != '/camera/camera_info'), 10.0, 'the input topics')
    start = to_seconds(run.inbox['/clock'][-1][1].clock)
    for topic, msg in malformed(scenario, start):
        for _ in range(2):
            publishers[topic].publish(msg)
            run.spin_for(0.02)
        run.spin_for(0.1)
    after, since = to_seconds(run.inbox['/clock'][-1][1].clock), time.time() + 0.2
    run.spin_until(lambda: answered(after, since), 20.0, 'good answers after the malformed messages')
    # and for WATCH s of simulated time more: no stop, every obstacle seen (none of the malformed
    # messages, the future-stamped ones included, still stands for an input)
    run.spin_until(lambda: to_seconds(run.inbox['/clock'][-1][1].clock) > after + WATCH, 20.0,
                   'the simulated time')
    later = [m.status[0] for _, m in run.inbox['vpc/status'] if to_seconds(m.header.stamp) > after]
    values = [{v.key: v.value for v in s.values} for s in later]
    assert len(later) >= WATCH / scenario.delta_t - 1
    assert all(s.level != DiagnosticStatus.ERROR for s in later), [s.message for s in later]
    assert all(int(v['obstacles_seen']) == len(scenario.obstacles) for v in values), values
    alive = {name: run.alive(name) for name in NODES}
    codes = run.stop()
    logs = {name: run.log(name) for name in NODES}
    assert alive == dict.fromkeys(NODES, True), {n: logs[n][-3000:] for n in NODES if not alive[n]}
    assert codes == dict.fromkeys(NODES, 0), codes
    for name in NODES:
        assert 'Traceback' not in logs[name], logs[name][-3000:]
    # the malformed messages did arrive (a QoS mismatch would drop them silently): refused,
    # counted (controller), reported (extractor: each malformed pair, WARN) or logged
    counts = {v.key: v.value for v in run.inbox['vpc/status'][-1][1].status[0].values}
    assert all(int(counts[f'refused_{t}']) > 0 for t in ('joint_states', 'features', 'obstacles')), counts
    # (best effort: a copy may be lost, so one pair of each kind, bad camera image / bad depth)
    pairs = {round((to_seconds(m.header.stamp) - start - 0.02) / 0.001) for _, m in
             run.inbox['feature_extractor/status'] if m.status[0].level == DiagnosticStatus.WARN}
    assert pairs & set(range(IMAGE_PAIRS // 2)) and pairs & set(range(IMAGE_PAIRS // 2, IMAGE_PAIRS)), pairs
    assert 'odom refused' in logs['obstacle_sensor'], logs['obstacle_sensor'][-2000:]
    assert 'rejected (not finite)' in logs['simulator'], logs['simulator'][-2000:]
    # the simulator kept to the bounds: the robot never moved backwards nor turned too fast
    odom = [m.twist.twist for _, m in run.inbox['odom']]
    assert all(0.0 <= o.linear.x <= 0.4 and abs(o.angular.z) <= 0.1 for o in odom)
