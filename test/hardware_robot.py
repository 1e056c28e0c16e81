"""hardware_robot: a test robot that speaks the standard topics the way hardware drivers do.

Not a product executable: a fixture of the end-to-end tests, run as its own process::

    python test/hardware_robot.py --trajectory FILE [--feature-rate HZ] [--latency S] ...
        --ros-args --params-file config/omega07.yaml

Unlike the lockstep simulator it keeps wall time only (never publishes /clock) and
nothing it publishes shares a stamp:

- the plant: the exact kinematics (vpc_ros.core.kinematics.step) integrated at 100 Hz over
  the wall time elapsed, with the latest cmd_vel (Twist, or TwistStamped with
  ``enable_stamped_cmd_vel``) and joint velocity commands (pan_velocity, std_msgs/Float64),
  saturated to the scenario's bounds, NaN/Inf refused; each takes effect
  ``--actuation-latency`` (20 ms) after its publication, and a watchdog gives zero velocity
  to a part (base or joint) whose last command is ``--command-timeout`` (0.5 s) old, both
  at their exact instants;
- joint_states (reliable) at ``--joint-rate`` (50 Hz), stamped at publish time: the camera
  joints (position rad, velocity rad/s) and two wheel joints (left_wheel_joint,
  right_wheel_joint, accumulating positions of wheels of WHEEL_RADIUS on a WHEEL_TRACK),
  in a new random order in every message; none while paused by a std_msgs/Float64 of
  seconds on ``hardware_robot/pause_joint_states``;
- features (geometry_msgs/PoseArray of messages.features_message, sensor data QoS) at
  ``--feature-rate``: the exact projection of the landmark (closed_loop.measure_features),
  stamped at capture and published ``--latency`` s later;
- obstacles (visualization_msgs/MarkerArray in base_link, obstacle_sensor.obstacles_message,
  reliable) at ``--obstacle-rate`` (10 Hz), stamped at sensing, range-limited as the scenario
  says (closed_loop.sense_obstacles).

The camera joints are a list (ARM_JOINTS): joint i is state[3 + i], driven by input[2 + i];
the scenario's input bounds say how many there are (the tilt when it is driven; a fixed tilt
is a mounting angle, in the state but not a joint).

On SIGINT the node writes its true trajectory to the ``--trajectory`` JSON file:
``start_ns`` (wall clock, ns since the epoch), ``columns`` [t (s after start_ns), the state,
the command applied from t on], one row per 100 Hz tick, per command taking effect and per
watchdog stop, ``pauses`` [[start, end]] (s after start_ns) of the joint_states pauses,
``features`` [[capture, publish]] (s after start_ns), ``commands`` [[part, publication,
arrival]] (part 0: base, 1 + i: arm joint i; s after start_ns) and ``late_commands`` (how
many came after their effective time).
"""

import argparse
import heapq
import json
import sys

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseArray, Twist, TwistStamped
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from visualization_msgs.msg import MarkerArray

from vpc_ros.core.closed_loop import measure_features, sense_obstacles
from vpc_ros.core.kinematics import step
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import PAN_JOINT, features_message
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.obstacle_sensor import obstacles_message
from vpc_ros.nodes.parameters import declare_scenario
from vpc_ros.nodes.qos import RELIABLE

CONTROL_RATE = 100.0                     # Hz, integration and command update
# (joint name, velocity command topic): joint i is state[3 + i], driven by input[2 + i]
ARM_JOINTS = ((PAN_JOINT, 'pan_velocity'), ('tilt_joint', 'tilt_velocity'))
WHEEL_JOINTS = ('left_wheel_joint', 'right_wheel_joint')
WHEEL_RADIUS, WHEEL_TRACK = 0.1, 0.4     # m
BASE_COLUMNS = ('x_r', 'y_r', 'theta_r')
ARM_STATE, ARM_INPUTS = ('theta_p', 'theta_t'), ('omega_p', 'omega_t')


def stamp(ns):
    """builtin_interfaces/Time of a wall-clock time in integer nanoseconds."""
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def parse_settings(argv):
    """The robot's own settings (the arguments before --ros-args)."""
    parser = argparse.ArgumentParser(prog='hardware_robot', description=__doc__.splitlines()[0])
    parser.add_argument('--trajectory', required=True, help='JSON file written on SIGINT')
    parser.add_argument('--feature-rate', type=float, default=10.0, help='Hz, features captured')
    parser.add_argument('--latency', type=float, default=0.03, help='s, capture to publication')
    parser.add_argument('--joint-rate', type=float, default=50.0, help='Hz, joint_states')
    parser.add_argument('--obstacle-rate', type=float, default=10.0, help='Hz, obstacle markers')
    parser.add_argument('--command-timeout', type=float, default=0.5, help='s, command watchdog')
    parser.add_argument('--actuation-latency', type=float, default=0.02,
                        help='s from a command\'s publication to its effect')
    parser.add_argument('--seed', type=int, default=0, help='of the joint order in joint_states')
    settings = parser.parse_args(argv)
    for name in ('feature_rate', 'joint_rate', 'obstacle_rate', 'command_timeout'):
        if not getattr(settings, name) > 0:
            parser.error(f'--{name.replace("_", "-")} must be > 0')
    if not 0 <= settings.actuation_latency < settings.command_timeout:
        parser.error('--actuation-latency must be in [0, --command-timeout)')
    if not 0 <= settings.latency < 1.0 / settings.feature_rate:
        parser.error('--latency must be in [0, 1 / --feature-rate)')
    return settings


class HardwareRobot(LeanNode):
    """The plant and its drivers; see the module docstring.  SETTINGS: parse_settings()."""

    NAME = 'hardware_robot'
    SETTINGS = None

    def __init__(self):
        super().__init__(self.NAME)
        self.settings = s = self.SETTINGS
        self.scenario = sc = declare_scenario(self)
        self.lower = np.asarray(sc.settings.bounds.lower, dtype=float)
        self.upper = np.asarray(sc.settings.bounds.upper, dtype=float)
        self.state = np.array(sc.initial_state, dtype=float)
        self.arm = ARM_JOINTS[:len(self.lower) - 2]         # the driven camera joints
        self.wheels = np.zeros(2)                  # rad, wheel joint positions
        self.applied = np.zeros(len(self.lower))   # command applied since state_ns
        self.actuation_ns = round(s.actuation_latency * 1e9)
        self.pending, self.sequence = [], 0        # heap of (effective ns, n, part, values)
        self.effective_ns = [None] * (1 + len(self.arm))   # last command of: base, each arm joint
        self.late = 0                              # commands that came after their effective time
        self.state_ns = self.start_ns = self.now_ns()
        self.pause_until_ns = self.state_ns
        self.rows, self.pauses, self.published, self.commands = [], [], [], []
        self.rng = np.random.default_rng(s.seed)
        twist = TwistStamped if sc.params['enable_stamped_cmd_vel'] else Twist
        self.create_subscription(twist, 'cmd_vel', self.on_cmd_vel, RELIABLE)
        for i, (_, topic) in enumerate(self.arm):
            self.create_subscription(Float64, topic, lambda m, info, i=i: self.on_joint_command(i, m, info),
                                     RELIABLE)
        self.create_subscription(Float64, 'hardware_robot/pause_joint_states', self.on_pause, RELIABLE)
        self.pub_joints = self.create_publisher(JointState, 'joint_states', RELIABLE)
        self.pub_features = self.create_publisher(PoseArray, 'features', qos_profile_sensor_data)
        self.pub_obstacles = self.create_publisher(MarkerArray, 'obstacles', RELIABLE)
        self.record()
        self.create_timer(1.0 / CONTROL_RATE, self.on_control)
        self.create_timer(1.0 / s.joint_rate, self.on_joint_states)
        self.create_timer(1.0 / s.feature_rate, self.on_capture)
        self.create_timer(1.0 / s.obstacle_rate, self.on_obstacles)
        self.get_logger().info(f'start {np.round(self.state, 3).tolist()}, features at '
                               f'{s.feature_rate} Hz ({s.latency * 1e3:.0f} ms latency), joint_states at '
                               f'{s.joint_rate} Hz, obstacles at {s.obstacle_rate} Hz')

    # -- time and state ----------------------------------------------------------------

    def now_ns(self):
        return self.get_clock().now().nanoseconds

    def state_at(self, ns):
        """(state, wheel positions) at wall time ``ns``, exact under the applied command."""
        dt = max(0.0, (ns - self.state_ns) * 1e-9)
        v, omega = self.applied[:2]
        rates = np.array([v - omega * WHEEL_TRACK / 2.0, v + omega * WHEEL_TRACK / 2.0]) / WHEEL_RADIUS
        return step(self.state, self.applied, dt), self.wheels + rates * dt

    def since_start(self, ns):
        """Seconds after start_ns (float seconds since the epoch would keep only 0.2 us)."""
        return (ns - self.start_ns) * 1e-9

    def record(self):
        self.rows.append([self.since_start(self.state_ns), *self.state.tolist(), *self.applied.tolist()])

    # -- commands ----------------------------------------------------------------------

    def accept(self, index, value, name):
        """A command component saturated to its bounds; None (refused) if not finite."""
        if not np.isfinite(value):
            self.get_logger().warning(f'{name} = {value} refused (not finite)', throttle_duration_sec=2.0)
            return None
        return float(np.clip(value, self.lower[index], self.upper[index]))

    def on_cmd_vel(self, msg, info):
        twist = msg.twist if isinstance(msg, TwistStamped) else msg
        v = self.accept(0, twist.linear.x, 'cmd_vel linear.x')
        omega = self.accept(1, twist.angular.z, 'cmd_vel angular.z')
        if v is not None and omega is not None:
            self.queue(0, (v, omega), info)

    def on_joint_command(self, i, msg, info):
        accepted = self.accept(2 + i, msg.data, self.arm[i][1])
        if accepted is not None:
            self.queue(1 + i, (accepted,), info)

    def queue(self, part, values, info):
        """Apply ``values`` to ``part`` (0: base, 1 + i: arm joint i) ``--actuation-latency``
        after the command's publication (its DDS source timestamp, the same wall clock).

        A fixed delay from publication, not from arrival: cmd_vel and pan_velocity, published
        together, take effect together however the machine's load spaces their arrivals (at
        the goal the base turns at +0.1 rad/s against the pan: 9 ms between the two arrivals
        turned the camera 0.9 mrad and moved S by 0.4 px).  One arriving later than that is
        applied at once and counted (``late``).
        """
        now = self.now_ns()
        sent = min(info.get('source_timestamp') or now, now)
        self.commands.append([part, self.since_start(sent), self.since_start(now)])
        effective = sent + self.actuation_ns
        if effective < self.state_ns:
            self.late += 1
            effective = self.state_ns
        heapq.heappush(self.pending, (effective, self.sequence, part, values))
        self.sequence += 1
        self.advance(now)

    def part(self, part):
        return slice(0, 2) if part == 0 else slice(1 + part, 2 + part)

    def advance(self, until):
        """Integrate up to ``until`` (ns), applying each queued command and each watchdog stop
        (a part's last command ``--command-timeout`` old) at its instant, a row for each."""
        timeout = round(self.settings.command_timeout * 1e9)
        while True:
            expiries = [(e + timeout, p) for p, e in enumerate(self.effective_ns) if e is not None]
            expiry, stale = min(expiries) if expiries else (np.inf, None)
            command = self.pending[0][0] if self.pending else np.inf
            if min(expiry, command) > until:
                break
            if command <= expiry:
                effective, _, part, values = heapq.heappop(self.pending)
                self.integrate_to(effective)
                self.applied[self.part(part)] = values
                self.effective_ns[part] = effective
            else:
                self.integrate_to(expiry)
                self.applied[self.part(stale)] = 0.0
                self.effective_ns[stale] = None
            self.record()
        self.integrate_to(until)

    def integrate_to(self, ns):
        self.state, self.wheels = self.state_at(ns)
        self.state_ns = max(self.state_ns, ns)

    def on_control(self):
        """The 100 Hz tick: integrate (commands and watchdog at their instants), a row."""
        self.advance(self.now_ns())
        self.record()

    # -- sensors -----------------------------------------------------------------------

    def on_pause(self, msg):
        if not (np.isfinite(msg.data) and msg.data > 0):
            self.get_logger().warning(f'hardware_robot/pause_joint_states: {msg.data} refused (seconds > 0)')
            return
        now = self.now_ns()
        self.pause_until_ns = now + int(msg.data * 1e9)
        self.pauses.append([self.since_start(now), self.since_start(self.pause_until_ns)])
        self.get_logger().info(f'joint_states paused for {msg.data} s')

    def on_joint_states(self):
        now = self.now_ns()
        if now < self.pause_until_ns:
            return
        self.advance(now)
        state, wheels = self.state, self.wheels
        v, omega = self.applied[:2]
        names = [name for name, _ in self.arm] + list(WHEEL_JOINTS)
        position = [*state[3:3 + len(self.arm)], *wheels]
        velocity = [*self.applied[2:], (v - omega * WHEEL_TRACK / 2.0) / WHEEL_RADIUS,
                    (v + omega * WHEEL_TRACK / 2.0) / WHEEL_RADIUS]
        order = self.rng.permutation(len(names))
        msg = JointState(name=[names[j] for j in order], position=[float(position[j]) for j in order],
                         velocity=[float(velocity[j]) for j in order])
        msg.header.stamp = stamp(now)
        self.pub_joints.publish(msg)

    def on_capture(self):
        """Capture the features now; publish them ``latency`` later (a one-shot timer)."""
        now = self.now_ns()
        self.advance(now)
        features, depth = measure_features(self.scenario, self.state)
        msg = features_message(features, depth, stamp(now))
        if self.settings.latency <= 0:
            self.publish_features(msg, now)
            return
        timer = None

        def deliver():
            self.destroy_timer(timer)
            self.publish_features(msg, now)
        timer = self.create_timer(self.settings.latency, deliver)

    def publish_features(self, msg, captured_ns):
        self.pub_features.publish(msg)
        self.published.append([self.since_start(captured_ns), self.since_start(self.now_ns())])

    def on_obstacles(self):
        now = self.now_ns()
        self.advance(now)
        sc = self.scenario
        circles, ids = sense_obstacles(sc.obstacles, sc.sensor_range, self.state, with_indices=True)
        self.pub_obstacles.publish(obstacles_message(circles, ids, stamp(now)))

    # -- the record --------------------------------------------------------------------

    def trajectory(self):
        """The JSON record of the module docstring."""
        columns = ['t', *BASE_COLUMNS, *ARM_STATE[:len(self.state) - 3], 'v', 'omega_r',
                   *ARM_INPUTS[:len(self.arm)]]
        return {'start_ns': self.start_ns, 'columns': columns, 'rows': self.rows, 'pauses': self.pauses,
                'features': self.published, 'commands': self.commands, 'late_commands': self.late}

    def destroy_node(self):
        self.advance(self.now_ns())
        self.record()
        with open(self.settings.trajectory, 'w', encoding='utf-8') as out:
            json.dump(self.trajectory(), out)
        super().destroy_node()


def main(argv=None):
    """Parse the robot's settings, then run the node on the --ros-args that follow them."""
    argv = list(sys.argv if argv is None else argv)
    ros = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    node_class = type('ConfiguredHardwareRobot', (HardwareRobot,),
                      {'SETTINGS': parse_settings(argv[1:ros])})
    return run_node(node_class, [argv[0], *argv[ros:]])


if __name__ == '__main__':
    sys.exit(main())
