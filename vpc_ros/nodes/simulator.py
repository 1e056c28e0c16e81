"""simulator: the kinematic robot + pan camera, integrated exactly at sampling_time.

Publishes, for each step k at simulated time t_k = k T_s, in this order: /clock,
the synthetic camera (mono8 image, depth image, camera_info), odom, joint_states
and the exact features (features/ground_truth).  Applies the latest cmd_vel and pan command
over [t_k, t_k+1) (saturated to the robot's bounds, NaN/Inf rejected).  Modes
(`simulator.mode`): lockstep advances when the commands answering step k have
arrived, and publishes step k again (same state and stamp) when they have not
come within `simulator.lockstep_timeout` (a lost message, a restarted
controller; the controller answers a stamp once, so a late answer is never
taken for the next step); realtime advances on a wall-clock timer, and its
watchdog applies zero base and/or pan velocity over a step whose last command
is older than `simulator.command_timeout`; there, once both commands of a step
have come, the camera frame of step k+1 is rendered ahead for the state they
give, and published as it is at t_k+1 unless the command applied differs (a
later command, the watchdog).  Both modes say so on simulator/status
(DiagnosticArray, WARN, stamp t_k of the step concerned).
The simulator keeps its own clock: it publishes /clock (transient local: a subscriber
that matches late gets the current time at once, qos.CLOCK) and never uses sim time.
"""

import sys
import time
from array import array as py_array

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64, Float64MultiArray

from vpc_ros.core.closed_loop import measure_features
from vpc_ros.core.kinematics import step
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import (BASE_FRAME, CAMERA_FRAME, ODOM_FRAME, PAN_JOINT,
                                    features_message, status_message, to_time, yaw_quaternion)
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.parameters import declare_scenario
from vpc_ros.nodes.qos import CLOCK, stream_qos
from vpc_ros.vision.renderer import depth_to_millimetres, render

# Lockstep starts no earlier than this after the simulator came up (s): Fast DDS announces a
# new participant in a burst, then every 3 s; a participant that missed the burst (seen on a
# loaded machine: the bag recorder) is found 3 s later, and the simulator cannot see it before.
DISCOVERY_PERIOD = 3.5

class SimulatorNode(LeanNode):
    """Wires the exact plant to topics; see the module docstring."""

    NAME = 'simulator'

    def __init__(self):
        super().__init__('simulator')
        self.scenario = sc = declare_scenario(self)
        p = sc.params
        self.mode = p['simulator.mode']
        self.lower = np.asarray(sc.settings.bounds.lower, dtype=float)
        self.upper = np.asarray(sc.settings.bounds.upper, dtype=float)
        self.state = np.array(sc.initial_state, dtype=float)
        self.k = 0
        self.command = np.zeros(3)           # latest [v, omega_r, omega_p] received
        self.applied = np.zeros(3)           # what was applied over the last period
        self.fresh = [False, False]          # base / pan command received since step k published
        self.last_command_wall = [-np.inf, -np.inf]
        self.rng = np.random.default_rng(0)
        self.published_wall = None
        self.ahead = None                    # (k, state, camera messages) rendered ahead (realtime)
        self.connected_since = None
        self.created = time.monotonic()

        reliable = 10
        stream = stream_qos(p)
        self.pub_clock = self.create_publisher(Clock, '/clock', CLOCK)
        self.pub_odom = self.create_publisher(Odometry, 'odom', reliable)
        self.pub_joint = self.create_publisher(JointState, 'joint_states', reliable)
        self.pub_image = self.create_publisher(Image, 'camera/image_raw', stream)
        self.pub_depth = self.create_publisher(Image, 'camera/depth/image_raw', stream)
        self.pub_info = self.create_publisher(CameraInfo, 'camera/camera_info', stream)
        self.pub_truth = self.create_publisher(PoseArray, 'features/ground_truth', stream)
        self.pub_status = self.create_publisher(DiagnosticArray, 'simulator/status', reliable)
        twist = TwistStamped if p['enable_stamped_cmd_vel'] else Twist
        self.create_subscription(twist, 'cmd_vel', self.on_cmd_vel, reliable)
        self.create_subscription(Float64, 'pan_velocity', lambda m: self.on_pan(m.data), reliable)
        self.create_subscription(Float64MultiArray, 'pan_controller/commands', self.on_pan_array,
                                 reliable)
        if self.mode == 'realtime':
            self.create_timer(sc.delta_t, self.on_realtime_tick)
        else:
            self.create_timer(0.05, self.on_lockstep_watch)
        self.get_logger().info(
            f'{self.mode} simulation, T_s = {sc.delta_t} s, start {np.round(self.state, 3).tolist()}')

    # -- commands ----------------------------------------------------------------------

    def _accept(self, index, value, name):
        """Check one command component; returns the value to hold (0 if rejected)."""
        if not np.isfinite(value):
            self.get_logger().warning(f'{name} = {value} rejected (not finite); using 0',
                                      throttle_duration_sec=2.0)
            return 0.0
        clipped = float(np.clip(value, self.lower[index], self.upper[index]))
        if clipped != value:
            self.get_logger().warning(
                f'{name} = {value:.4f} outside [{self.lower[index]}, {self.upper[index]}]; saturated',
                throttle_duration_sec=2.0)
        return clipped

    def on_cmd_vel(self, msg):
        twist = msg.twist if isinstance(msg, TwistStamped) else msg
        self.command[0] = self._accept(0, twist.linear.x, 'cmd_vel linear.x')
        self.command[1] = self._accept(1, twist.angular.z, 'cmd_vel angular.z')
        self._received(0)

    def on_pan_array(self, msg):
        if len(msg.data) < 1:
            self.get_logger().warning('pan_controller/commands: empty data ignored',
                                      throttle_duration_sec=2.0)
            return
        self.on_pan(msg.data[0])

    def on_pan(self, value):
        self.command[2] = self._accept(2, value, 'pan velocity')
        self._received(1)

    def _received(self, which):
        self.last_command_wall[which] = time.monotonic()
        self.fresh[which] = True
        if self.published_wall is None or not all(self.fresh):
            return
        if self.mode == 'lockstep':
            self.advance(self.command)
        else:   # the state at t_k+1 is known unless another command comes: its camera frame now
            dt = self.scenario.delta_t
            state = step(self.state, self.command, dt)
            self.ahead = (self.k + 1, state, self.camera(state, to_time((self.k + 1) * dt)))

    # -- stepping ----------------------------------------------------------------------

    def advance(self, command):
        """Apply ``command`` over one period, then publish step k+1."""
        self.state = step(self.state, command, self.scenario.delta_t)
        self.applied = np.array(command, dtype=float)
        self.k += 1
        self.publish_step()

    def on_realtime_tick(self):
        timeout = self.scenario.params['simulator.command_timeout']
        now = time.monotonic()
        base, pan = (now - self.last_command_wall[i] > timeout for i in (0, 1))
        command = self.command.copy()
        if base:
            command[:2] = 0.0
        if pan:
            command[2] = 0.0
        if self.published_wall is None:
            self.publish_step()
            return
        if base or pan:
            which = 'base and pan' if base and pan else 'base' if base else 'pan'
            self.report(f'watchdog: {which} command older than simulator.command_timeout ({timeout} s); '
                        f'zero velocity over step {self.k}', base_stopped=base, pan_stopped=pan)
        self.advance(command)

    def on_lockstep_watch(self):
        """Publish step 0 once the whole chain is connected; then publish an unanswered step again."""
        if self.published_wall is None:
            # connected for a moment: links between the other nodes (extractor -> controller),
            # which the simulator cannot see matched, have had time to match too
            if not self.chain_connected():
                self.connected_since = None
            elif self.connected_since is None:
                self.connected_since = time.monotonic()
            elif (time.monotonic() - self.connected_since > 0.5
                  and time.monotonic() - self.created > DISCOVERY_PERIOD):
                self.publish_step()
            return
        timeout = self.scenario.params['simulator.lockstep_timeout']
        if time.monotonic() - self.published_wall > timeout:
            missing = ' and '.join(name for name, got in zip(('base', 'pan'), self.fresh) if not got)
            self.report(f'no {missing} command for step {self.k} within simulator.lockstep_timeout '
                        f'({timeout} s): step {self.k} published again (is vpc_controller running?)')
            self.publish_step(again=True)

    def report(self, message, **values):
        """Log ``message`` and publish it on simulator/status (WARN) for the current step k."""
        self.get_logger().warning(message, throttle_duration_sec=2.0)
        t_k = self.k * self.scenario.delta_t
        self.pub_status.publish(status_message(self.NAME, DiagnosticStatus.WARN, message, to_time(t_k),
                                               {'stamp': t_k, 'step': self.k, **values},
                                               hardware_id='simulator'))

    def chain_connected(self):
        """True when the controller (the node publishing cmd_vel) and what it reads are up.

        Nodes create their subscriptions before their publishers, so a publisher in
        the graph means its node listens.  Read from the graph, by node, so that
        passive listeners (a bag recorder) do not stand in for the controller; but
        every subscription the graph shows must be matched, so a recorder started
        first misses nothing.
        """
        def nodes(infos):
            return {(i.node_name, i.node_namespace) for i in infos}

        controllers = nodes(self.get_publishers_info_by_topic('cmd_vel'))
        pan = nodes(self.get_publishers_info_by_topic('pan_velocity')) | nodes(
            self.get_publishers_info_by_topic('pan_controller/commands'))
        readers = nodes(self.get_subscriptions_info_by_topic('features'))
        truth = nodes(self.get_subscriptions_info_by_topic('features/ground_truth'))
        wants_extracted = bool(controllers & readers)
        # every subscription in the graph (a recorder's too) is matched to our publishers
        matched = all(pub.get_subscription_count() >= self.count_subscribers(pub.topic_name)
                      for pub in self.publishers)
        return bool(matched and controllers & pan
                    and (wants_extracted or controllers & truth)
                    and (self.count_publishers('features') or not wants_extracted)
                    and (self.count_publishers('obstacles') or not self.scenario.settings.obstacle_enabled))

    def publish_step(self, again=False):
        """Publish everything for the current step k (``again``: a repeat, commands received are kept)."""
        sc = self.scenario
        stamp = to_time(self.k * sc.delta_t)
        if not again:
            self.fresh = [False, False]
        self.published_wall = time.monotonic()
        ahead, self.ahead = self.ahead, None
        if ahead is not None and ahead[0] == self.k and np.array_equal(ahead[1], self.state):
            camera = ahead[2]
        else:
            camera = self.camera(self.state, stamp)
        self.pub_clock.publish(Clock(clock=stamp))
        # the camera first: the images are what the rest of the chain waits for longest
        features, depth, *messages = camera
        for pub, msg in zip((self.pub_image, self.pub_depth, self.pub_info), messages):
            pub.publish(msg)
        x, y, theta, pan = self.state[:4]
        odom = Odometry()
        odom.header.stamp, odom.header.frame_id, odom.child_frame_id = stamp, ODOM_FRAME, BASE_FRAME
        odom.pose.pose.position.x, odom.pose.pose.position.y = float(x), float(y)
        q = odom.pose.pose.orientation
        q.x, q.y, q.z, q.w = yaw_quaternion(float(theta))
        odom.twist.twist.linear.x, odom.twist.twist.angular.z = float(self.applied[0]), float(self.applied[1])
        self.pub_odom.publish(odom)
        joint = JointState(name=[PAN_JOINT], position=[float(pan)], velocity=[float(self.applied[2])])
        joint.header.stamp = stamp
        self.pub_joint.publish(joint)
        self.pub_truth.publish(features_message(features, depth, stamp))

    def camera(self, state, stamp):
        """(features, depths, image, depth image, camera_info) of the synthetic camera at ``state``."""
        sc, p = self.scenario, self.scenario.params
        features, depth = measure_features(sc, state)
        mono, depth_image = render(features, depth, sc.intrinsics, p['simulator.marker_radius'],
                                   p['simulator.image_noise'], p['simulator.image_blur'], self.rng)
        encoding = p['simulator.depth_encoding']
        if encoding == '16UC1':
            depth_image = depth_to_millimetres(depth_image)
        return (features, depth, image_message(mono, 'mono8', stamp),
                image_message(depth_image, encoding, stamp), camera_info(sc.intrinsics, stamp))


def image_message(array, encoding, stamp, frame=CAMERA_FRAME):
    """sensor_msgs/Image from a 2-D numpy array (mono8 uint8, 16UC1 uint16, 32FC1 float32), little-endian."""
    array = np.ascontiguousarray(array)
    msg = Image(height=array.shape[0], width=array.shape[1], encoding=encoding, is_bigendian=0,
                step=array.shape[1] * array.itemsize)
    msg.header.stamp, msg.header.frame_id = stamp, frame
    data = py_array('B')
    data.frombytes(memoryview(array).cast('B'))     # from the array's buffer, no bytes object between
    msg.data = data
    return msg


def camera_info(intrinsics, stamp, frame=CAMERA_FRAME):
    """sensor_msgs/CameraInfo of the pinhole camera (no distortion, principal point at the centre)."""
    f, cu, cv = intrinsics.focal_length, intrinsics.width / 2.0, intrinsics.height / 2.0
    msg = CameraInfo(width=intrinsics.width, height=intrinsics.height, distortion_model='plumb_bob')
    msg.header.stamp, msg.header.frame_id = stamp, frame
    msg.d = [0.0] * 5
    msg.k = [f, 0.0, cu, 0.0, f, cv, 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [f, 0.0, cu, 0.0, 0.0, f, cv, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


def main(args=None):
    """Entry point of the simulator executable."""
    return run_node(SimulatorNode, args)


if __name__ == '__main__':
    sys.exit(main())
