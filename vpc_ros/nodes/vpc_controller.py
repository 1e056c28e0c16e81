"""vpc_controller: the guarded VPC controller on ROS topics.

For each new feature set (features, or features/ground_truth with
`controller.use_ground_truth`) it waits for the pan angle (joint_states) and,
when the obstacle constraint is on, the sensed obstacles with the same stamp,
runs the guarded controller (vpc_ros.core.safety: VPC, fallback, recovery or
stop) and publishes Q(k): cmd_vel (v, omega_r) and pan_velocity (omega_p), the
predicted camera path and a status with the mode.  The control law needs no
localisation: obstacles come in the robot frame.  S* is the landmark seen
from `goal.camera_pose` (teach by showing) unless `goal.desired_features`
gives it explicitly.  A feature set it cannot use (wrong count, non-finite
values or depths) makes it publish zero velocity and say why in the status,
as it does while the newest features are older than
`controller.feature_timeout` (on the node clock: simulated time under
use_sim_time); it resumes with the next good feature set.

Live parameters (LIVE): a change is validated as a whole with the core's
build_scenario (a bad one is refused with its one-line reason) and applied
between control steps, rebuilding the solver, the guard and S*: no step sees
half-applied parameters.  Change Np and Nc together with
set_parameters_atomically.  The other parameters are read-only (NOTES say why).
"""

import sys
import threading

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, Twist, TwistStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from visualization_msgs.msg import MarkerArray

from vpc_ros.core.closed_loop import make_controller
from vpc_ros.core.scenario import SCHEMA, ConfigError, build_scenario
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import (BASE_FRAME, PAN_JOINT, features_from_message, path_message,
                                    stamp_key, status_message, to_seconds)
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.obstacle_sensor import circles_from_message
from vpc_ros.nodes.parameters import declare_scenario, merged_params
from vpc_ros.nodes.qos import stream_qos

KEEP = 20  # stamps kept while waiting for the matching messages
LEVELS = {'vpc': DiagnosticStatus.OK, 'goal': DiagnosticStatus.OK, 'fallback': DiagnosticStatus.WARN,
          'recovery': DiagnosticStatus.WARN, 'stop': DiagnosticStatus.ERROR}

# what the controller applies live: its model, constraints, bounds, goal and watchdog
LIVE = frozenset(name for name in SCHEMA if name.startswith(('vpc.', 'goal.', 'camera.', 'landmark.'))) | {
    'robot.delta_rp', 'robot.camera_offset', 'robot.camera_height', 'robot.radius',
    'robot.linear_velocity_bounds', 'robot.angular_velocity_bounds', 'robot.pan_velocity_bounds',
    'controller.feature_timeout', 'controller.stall_timeout', 'controller.stall_progress'}
_RESTART = 'read-only: changing it needs a restart of the nodes'
_UNUSED = 'read-only on vpc_controller: not used by this node'
NOTES = {name: _UNUSED for name in SCHEMA if name not in LIVE} | {
    'sampling_time': 'read-only: the control period of every node; needs a restart of all of them',
    'enable_stamped_cmd_vel': _RESTART, 'controller.use_ground_truth': _RESTART}


class VPCControllerNode(LeanNode):
    """Wires the guarded VPC controller to topics and live parameters; see the module docstring."""

    NAME = 'vpc_controller'

    def __init__(self):
        super().__init__('vpc_controller')
        sc = declare_scenario(self, LIVE, NOTES)
        self._install(sc)
        # before the subscriptions (the simulator waits for this node meanwhile): the first
        # control step does not load compiled code
        self.controller.solver.load_compiled_code()
        self.params = dict(sc.params)            # accepted values (applied at the next step)
        self._pending, self._lock = None, threading.Lock()
        self.features, self.pan, self.obstacles = {}, {}, {}
        self.answered = {}                       # stamp -> command published for it
        self.stamped = sc.params['enable_stamped_cmd_vel']
        # subscriptions before publishers: a publisher in the graph means this node listens
        topic = 'features/ground_truth' if sc.params['controller.use_ground_truth'] else 'features'
        self.create_subscription(PoseArray, topic, self.on_features, stream_qos(sc.params))
        self.create_subscription(JointState, 'joint_states', self.on_joint_state, 10)
        self.create_subscription(MarkerArray, 'obstacles', self.on_obstacles, 10)
        self.pub_cmd = self.create_publisher(TwistStamped if self.stamped else Twist, 'cmd_vel', 10)
        self.pub_pan = self.create_publisher(Float64, 'pan_velocity', 10)
        self.pub_path = self.create_publisher(Path, 'vpc/predicted_path', 10)
        self.pub_status = self.create_publisher(DiagnosticArray, 'vpc/status', 10)
        self.latest_stamp = None                 # stamp of the newest feature message
        self.stale = False
        # the age is on the node clock: with use_sim_time it only advances with the simulation,
        # so a lockstep simulator waiting for a command never makes the features look stale;
        # the check runs every T_s / 2 (at most a quarter of any valid feature timeout, >= 2 T_s)
        # of the steady clock: a timer on simulated time would fire on the /clock message of
        # each step, the moment the pipeline is busiest
        self.create_timer(sc.delta_t / 2.0, self.check_staleness,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.add_on_set_parameters_callback(self.on_set_parameters)
        self.add_post_set_parameters_callback(self.on_parameters_set)
        self.get_logger().info(f'{self._describe()}, features from {topic}')

    # -- parameters ----------------------------------------------------------------------

    def _install(self, scenario):
        """Use a validated scenario: guarded controller, S*, obstacle wait, feature timeout."""
        self.scenario = scenario
        self.controller = make_controller(scenario)
        self.s_star = scenario.desired_features()
        self.need_obstacles = scenario.settings.obstacle_enabled
        self.feature_timeout = scenario.params['controller.feature_timeout']   # >= 2 T_s (checked)

    def _describe(self):
        st, model = self.scenario.settings, self.scenario.model_name
        return f'VPC Np = {st.prediction_horizon}, Nc = {st.control_horizon}, model {model}'

    def on_set_parameters(self, parameters):
        """Refuse a change unless the whole merged parameter set is a valid scenario."""
        try:
            build_scenario(merged_params(self.params, parameters))
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def on_parameters_set(self, parameters):
        """Queue the accepted change; it is applied before the next control step."""
        if not any(p.name in SCHEMA for p in parameters):
            return
        merged = merged_params(self.params, parameters)
        scenario = build_scenario(merged)                 # validated by on_set_parameters
        with self._lock:
            self.params, self._pending = merged, scenario

    def _apply_pending(self):
        with self._lock:
            scenario, self._pending = self._pending, None
        if scenario is not None:
            self._install(scenario)
            self.get_logger().info(f'parameters applied: {self._describe()}')

    # -- inputs ------------------------------------------------------------------------

    def on_features(self, msg):
        if self.latest_stamp is None or stamp_key(msg.header.stamp) > stamp_key(self.latest_stamp):
            self.latest_stamp = msg.header.stamp
            self.stale = False
        key = stamp_key(msg.header.stamp)
        if key in self.answered:                 # a duplicate delivery: answered already
            return
        self.features[key] = msg
        self.try_solve()

    def on_joint_state(self, msg):
        if PAN_JOINT in msg.name:
            self.pan[stamp_key(msg.header.stamp)] = msg.position[msg.name.index(PAN_JOINT)]
            self.try_solve()

    def on_obstacles(self, msg):
        stamps = [m.header.stamp for m in msg.markers]
        if stamps:
            self.obstacles[stamp_key(stamps[0])] = circles_from_message(msg)
            self.try_solve()

    # -- solving -----------------------------------------------------------------------

    def try_solve(self):
        """Solve for the newest feature set whose pan angle (and obstacles) have arrived."""
        self._apply_pending()                    # between control steps, never within one
        ready = [k for k in self.features
                 if k in self.pan and (k in self.obstacles or not self.need_obstacles)]
        if not ready:
            self._trim()
            return
        key = max(ready)
        msg = self.features.pop(key)
        for older in [k for k in self.features if k < key]:
            del self.features[older]
        self.solve(msg, self.pan[key], self.obstacles.get(key, np.zeros((0, 3))))
        self._trim()

    def _trim(self):
        for table in (self.features, self.pan, self.obstacles, self.answered):
            for k in sorted(table)[:-KEEP]:
                del table[k]

    def solve(self, msg, theta_p, obstacles):
        features, depth = features_from_message(msg)
        stamp = msg.header.stamp
        why = None
        if features.shape != self.s_star.shape:
            why = f'got {len(features)} features, expected {len(self.s_star)}'
        elif not (np.all(np.isfinite(features)) and np.all(np.isfinite(depth))):
            why = 'non-finite feature or depth'
        elif np.any(depth <= 0):
            why = 'non-positive depth'
        if why:
            self.stop(stamp, why)
            return
        result = self.controller.solve(features, depth, theta_p, obstacles)   # never out of bounds
        if result.mode != 'vpc':
            self.get_logger().warning(result.status, throttle_duration_sec=2.0)
        self.answered[stamp_key(stamp)] = result.command
        self.publish_command(result.command, stamp)
        self.pub_path.publish(path_message(result.prediction.camera_pose, stamp))
        error = float(np.linalg.norm(features - self.s_star))
        self.publish_status(LEVELS[result.mode], result.status, stamp, {
            'mode': result.mode, 'reason': result.reason,
            'cost': result.cost, 'terminal_error': result.terminal_error,
            'terminal_feasible': result.terminal_feasible, 'iterations': result.iterations,
            'solve_time_ms': result.solve_time_ms, 'feature_error': error,
            'obstacles_seen': len(obstacles), 'occultation_violation': result.occultation_violation,
            'obstacle_violation': result.obstacle_violation})

    def check_staleness(self):
        """Zero velocity while the newest features are older than controller.feature_timeout."""
        self._apply_pending()
        if self.latest_stamp is None:
            return
        now = self.get_clock().now()
        age = now.nanoseconds * 1e-9 - to_seconds(self.latest_stamp)
        if age > self.feature_timeout:
            if not self.stale:
                self.get_logger().warning(f'features {age:.2f} s old (> controller.feature_timeout)')
            self.stale = True
            self.stop(now.to_msg(), f'features older than {self.feature_timeout} s ({age:.2f} s)',
                      answers=False)

    def stop(self, stamp, why, answers=True):
        """Publish zero velocity and an ERROR status saying why.

        ``answers``: the stop is the answer to the feature set stamped ``stamp`` (a later
        delivery of it is a duplicate).  A staleness stop is not: under simulated time its
        stamp is the current step's, whose features may still arrive and must be solved.
        """
        self.get_logger().warning(f'stopping: {why}', throttle_duration_sec=2.0)
        if answers:
            self.answered[stamp_key(stamp)] = np.zeros(3)
        self.publish_command(np.zeros(3), stamp)
        self.publish_status(DiagnosticStatus.ERROR, f'stopped: {why}', stamp,
                            {'mode': 'stop', 'reason': why})

    # -- outputs -----------------------------------------------------------------------

    def publish_command(self, command, stamp):
        twist = Twist()
        twist.linear.x, twist.angular.z = float(command[0]), float(command[1])
        if self.stamped:
            msg = TwistStamped(twist=twist)
            msg.header.stamp, msg.header.frame_id = stamp, BASE_FRAME
            self.pub_cmd.publish(msg)
        else:
            self.pub_cmd.publish(twist)
        self.pub_pan.publish(Float64(data=float(command[2])))

    def publish_status(self, level, message, stamp, values):
        self.pub_status.publish(status_message(self.NAME, level, message, stamp,
                                               {'stamp': to_seconds(stamp), **values}))


def main(args=None):
    """Entry point of the vpc_controller executable."""
    return run_node(VPCControllerNode, args)


if __name__ == '__main__':
    sys.exit(main())
