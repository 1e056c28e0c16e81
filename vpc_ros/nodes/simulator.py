"""simulator: the kinematic robot + pan-tilt camera, integrated exactly at sampling_time.

Publishes, for each step k at simulated time t_k = k T_s, in this order: /clock,
the synthetic camera (mono8 image, depth image unless `simulator.publish_depth` is
false, camera_info), odom, the laser scan (`scan`, frame base_scan, the true circles
ray-cast exactly, sensing.scan.cast_scan), joint_states (pan_joint and tilt_joint) and
the exact features (features/ground_truth).  The image shows the landmark points as
discs, or (`simulator.landmark_style: marker`) the landmark marker in perspective
(sensing.marker_render.render_marker: its four corners on the landmark points, in
detector order).  Applies
the latest cmd_vel, pan command and, when the tilt is an input
(`robot.tilt_velocity_bounds` not zero), tilt command (tilt_velocity, or the second
entry of pan_controller/commands) over [t_k, t_k+1) (saturated to the robot's
bounds, NaN/Inf rejected).  Modes
(`simulator.mode`): lockstep advances when the commands answering step k have
arrived, and publishes step k again (same state and stamp) when they have not
come within `simulator.lockstep_timeout` (a lost message, a restarted
controller; the controller answers a solved stamp once, so a late answer is never
taken for the next step); realtime advances on a wall-clock timer, and its
watchdog applies zero base, pan and/or tilt velocity over a step whose last command
is older than `simulator.command_timeout`; there, once every command of a step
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
from sensor_msgs.msg import CameraInfo, Image, JointState, LaserScan
from std_msgs.msg import Float64, Float64MultiArray

from vpc_ros.core.closed_loop import measure_features
from vpc_ros.core.kinematics import step
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import (BASE_FRAME, CAMERA_FRAME, ODOM_FRAME, PAN_JOINT, SCAN_FRAME, SCAN_POSE,
                                    TILT_JOINT, features_message, status_message, to_time, yaw_quaternion)
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.parameters import declare_scenario
from vpc_ros.nodes.qos import CLOCK, stream_qos
from vpc_ros.sensing.marker import MarkerGeometry, get_dictionary
from vpc_ros.sensing.marker_render import render_marker
from vpc_ros.sensing.scan import ScanGeometry, cast_scan
from vpc_ros.vision.renderer import depth_to_millimetres, grey_as, render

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
        self.tilt_input = sc.tilt_is_input
        self.commands = ('base', 'pan', 'tilt')[:3 if self.tilt_input else 2]
        self.command = np.zeros(sc.n_inputs)  # latest Q = [v, omega_r, omega_p(, omega_t)] received
        self.applied = np.zeros(sc.n_inputs)  # what was applied over the last period
        self.fresh = [False] * len(self.commands)   # each command received since step k published
        self.last_command_wall = [-np.inf] * len(self.commands)
        self.rng = np.random.default_rng(0)
        self.scan_rng = np.random.default_rng(1)        # scan noise: its own stream, images unchanged
        self.scan_geometry = ScanGeometry(**sc.scan_fields())
        self.scan(self.state, to_time(0.0))     # loads LaserScan's type support now, not at step 0
        self.marker = None
        if p['simulator.landmark_style'] == 'marker':
            self.marker = (MarkerGeometry.from_points(sc.landmark.ravel()),
                           get_dictionary(p['landmark.marker.dictionary'], 'landmark.marker.dictionary'),
                           p['landmark.marker.id'])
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
        self.pub_depth = (self.create_publisher(Image, 'camera/depth/image_raw', stream)
                          if p['simulator.publish_depth'] else None)
        self.pub_info = self.create_publisher(CameraInfo, 'camera/camera_info', stream)
        self.pub_truth = self.create_publisher(PoseArray, 'features/ground_truth', stream)
        self.pub_scan = self.create_publisher(LaserScan, 'scan', stream)
        self.pub_status = self.create_publisher(DiagnosticArray, 'simulator/status', reliable)
        twist = TwistStamped if p['enable_stamped_cmd_vel'] else Twist
        self.create_subscription(twist, 'cmd_vel', self.on_cmd_vel, reliable)
        self.create_subscription(Float64, 'pan_velocity', lambda m: self.on_pan(m.data), reliable)
        self.create_subscription(Float64MultiArray, 'pan_controller/commands', self.on_pan_array,
                                 reliable)
        if self.tilt_input:
            self.create_subscription(Float64, 'tilt_velocity', lambda m: self.on_tilt(m.data), reliable)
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
        """A forward command controller's array: [omega_p] or, with a tilt input, [omega_p, omega_t]."""
        if len(msg.data) != len(self.commands) - 1:
            self.get_logger().warning(
                f'pan_controller/commands: {len(msg.data)} values ignored, expected '
                f'{len(self.commands) - 1} ({", ".join(self.commands[1:])} velocity)',
                throttle_duration_sec=2.0)
            return
        self.on_pan(msg.data[0])
        if self.tilt_input:
            self.on_tilt(msg.data[1])

    def on_pan(self, value):
        self.command[2] = self._accept(2, value, 'pan velocity')
        self._received(1)

    def on_tilt(self, value):
        self.command[3] = self._accept(3, value, 'tilt velocity')
        self._received(2)

    def _received(self, which):
        self.last_command_wall[which] = time.monotonic()
        if which == 0 and self.mode == 'lockstep':
            # cmd_vel opens an answer (vpc_controller publishes it first): a pan or tilt command
            # received before it belongs to an earlier one, e.g. half a stop of a controller just
            # restarted whose cmd_vel publisher this node had not matched yet; pairing it with
            # this cmd_vel would apply every later pan command one step late
            self.fresh = [False] * len(self.commands)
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
        old = [now - wall > timeout for wall in self.last_command_wall]
        command = self.command.copy()
        for name, stopped in zip(self.commands, old):
            if stopped:
                command[{'base': slice(0, 2), 'pan': 2, 'tilt': 3}[name]] = 0.0
        if self.published_wall is None:
            self.publish_step()
            return
        if any(old):
            which = ' and '.join(name for name, stopped in zip(self.commands, old) if stopped)
            self.report(f'watchdog: {which} command older than simulator.command_timeout ({timeout} s); '
                        f'zero velocity over step {self.k}',
                        **{f'{name}_stopped': stopped for name, stopped in zip(self.commands, old)})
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
            missing = ' and '.join(name for name, got in zip(self.commands, self.fresh) if not got)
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
        tilt = nodes(self.get_publishers_info_by_topic('tilt_velocity')) | nodes(
            self.get_publishers_info_by_topic('pan_controller/commands'))
        return bool(matched and controllers & pan and (controllers & tilt or not self.tilt_input)
                    and (wants_extracted or controllers & truth)
                    and (self.count_publishers('features') or not wants_extracted)
                    and (self.count_publishers('obstacles') or not self.scenario.settings.obstacle_enabled))

    def publish_step(self, again=False):
        """Publish everything for the current step k (``again``: a repeat, commands received are kept)."""
        sc = self.scenario
        stamp = to_time(self.k * sc.delta_t)
        if not again:
            self.fresh = [False] * len(self.commands)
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
            if pub is not None:
                pub.publish(msg)
        x, y, theta, pan, tilt = self.state
        odom = Odometry()
        odom.header.stamp, odom.header.frame_id, odom.child_frame_id = stamp, ODOM_FRAME, BASE_FRAME
        odom.pose.pose.position.x, odom.pose.pose.position.y = float(x), float(y)
        q = odom.pose.pose.orientation
        q.x, q.y, q.z, q.w = yaw_quaternion(float(theta))
        odom.twist.twist.linear.x, odom.twist.twist.angular.z = float(self.applied[0]), float(self.applied[1])
        self.pub_odom.publish(odom)
        self.pub_scan.publish(self.scan(self.state, stamp))
        tilt_rate = float(self.applied[3]) if self.tilt_input else 0.0
        joint = JointState(name=[PAN_JOINT, TILT_JOINT], position=[float(pan), float(tilt)],
                           velocity=[float(self.applied[2]), tilt_rate])
        joint.header.stamp = stamp
        self.pub_joint.publish(joint)
        self.pub_truth.publish(features_message(features, depth, stamp))

    def camera(self, state, stamp):
        """(features, depths, image, depth image, camera_info) of the synthetic camera at ``state``."""
        sc, p = self.scenario, self.scenario.params
        features, depth = measure_features(sc, state)
        noise, blur = p['simulator.image_noise'], p['simulator.image_blur']
        if self.marker is None:
            mono, depth_image = render(features, depth, sc.intrinsics, p['simulator.marker_radius'],
                                       noise, blur, self.rng)
        else:
            geometry, dictionary, marker_id = self.marker
            mono = render_marker(geometry, dictionary, marker_id, sc.mounting.camera_matrix(state),
                                 sc.intrinsics, noise_std=noise, blur=blur, rng=self.rng)
            depth_image = None
        depth_msg = None
        if self.pub_depth is not None:
            if depth_image is None:     # marker: the corners' depths on discs, as for the disc landmark
                depth_image = render(features, depth, sc.intrinsics, p['simulator.marker_radius'])[1]
            encoding = p['simulator.depth_encoding']
            if encoding == '16UC1':
                depth_image = depth_to_millimetres(depth_image)
            depth_msg = image_message(depth_image, encoding, stamp)
        camera = p['simulator.image_encoding']
        return (features, depth, image_message(grey_as(mono, camera), camera, stamp), depth_msg,
                camera_info(sc.intrinsics, stamp))

    def scan(self, state, stamp):
        """sensor_msgs/LaserScan from base_scan (messages.SCAN_POSE on the base) at ``state``."""
        g = self.scan_geometry
        ranges = cast_scan(g, SCAN_POSE, self.scenario.obstacles, robot_pose=state[:3],
                           noise_std=self.scenario.params['simulator.scan.range_noise'], rng=self.scan_rng)
        msg = LaserScan(angle_min=float(g.angle_min), angle_increment=float(g.angle_increment),
                        angle_max=float(g.angle_min + (g.count - 1) * g.angle_increment),
                        time_increment=0.0, scan_time=0.0, range_min=float(g.range_min),
                        range_max=float(g.range_max))
        msg.header.stamp, msg.header.frame_id = stamp, SCAN_FRAME
        msg.ranges = py_array('f', ranges.astype(np.float32).tobytes())
        return msg


def image_message(array, encoding, stamp, frame=CAMERA_FRAME):
    """sensor_msgs/Image from a numpy array (H, W) or (H, W, channels), little-endian.

    mono8 uint8, 16UC1 uint16, 32FC1 float32; a camera encoding's channels (renderer.grey_as).
    """
    array = np.ascontiguousarray(array)
    msg = Image(height=array.shape[0], width=array.shape[1], encoding=encoding, is_bigendian=0,
                step=array[0].nbytes)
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
