"""vpc_controller: the guarded VPC (or IBVS) controller on ROS topics, its inputs at their own rates.

Each feature set (features, or features/ground_truth with `controller.use_ground_truth`)
is answered with Q(k): cmd_vel (v, omega_r), pan_velocity (omega_p), tilt_velocity
(omega_t, with a tilt joint), the predicted camera path and vpc/status.  The joint angles
at the image stamp come from joint_states by joint name (vpc_ros.core.input_sync), the
obstacles (robot frame, no localisation) are the newest not older than
`controller.obstacle_timeout`; the guarded controller (vpc_ros.core.safety) decides.  A
feature set it cannot use, or whose inputs are missing or too old, is answered with zero
velocity and an ERROR status saying why; a malformed joint_states or obstacles message is
refused (WARN status, counted), the previous good inputs stay in use.  Live parameters are
validated whole (build_scenario) and applied between control steps (LIVE; NOTES: why the
others are read-only).  Topics, QoS, the input synchronisation, the statuses and the live
parameters: docs/interface.md.
"""

import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, Twist, TwistStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.qos import qos_policy_name_from_kind
from sensor_msgs.msg import CameraInfo, JointState
from std_msgs.msg import Float64
from visualization_msgs.msg import MarkerArray

from vpc_ros.core.closed_loop import joints_of, make_controller
from vpc_ros.core.command_history import CommandHistory
from vpc_ros.core.input_sync import JointHistory, ObstacleHistory
from vpc_ros.core.landmark_filter import FilteredController
from vpc_ros.core.scenario import SCHEMA, ConfigError, build_scenario
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import (BASE_FRAME, features_from_message, joint_state_fields,
                                    path_message, stamp_key, status_message, to_seconds, to_time)
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.marker_cdr import obstacles_from_serialized
from vpc_ros.nodes.obstacle_sensor import obstacles_from_message
from vpc_ros.nodes.parameters import declare_scenario, merged_params
from vpc_ros.nodes.qos import named_qos

KEEP = 20           # answered stamps kept (a later delivery of one is a duplicate)
FUTURE = 1.0        # s: a feature stamp further ahead of the node clock is refused
THROTTLE = 2.0      # s between two log lines of the same kind
LEVELS = {'vpc': DiagnosticStatus.OK, 'goal': DiagnosticStatus.OK, 'fallback': DiagnosticStatus.WARN,
          'recovery': DiagnosticStatus.WARN, 'stop': DiagnosticStatus.ERROR}
TOPICS = ('features', 'joint_states', 'obstacles')

# what the controller applies live: its model, constraints, bounds, goal and watchdog
LIVE = frozenset(name for name in SCHEMA if name.startswith(('vpc.', 'goal.', 'camera.', 'landmark.'))) | {
    'robot.delta_rp', 'robot.camera_offset', 'robot.camera_height', 'robot.radius',
    'robot.linear_velocity_bounds', 'robot.angular_velocity_bounds', 'robot.pan_velocity_bounds',
    'controller.feature_timeout', 'controller.stall_timeout', 'controller.stall_progress',
    'controller.joint_state_tolerance', 'controller.obstacle_timeout', 'controller.law',
    'controller.ibvs_gain'} | {name for name in SCHEMA if name.startswith('landmark_filter.')}
_RESTART = 'read-only: changing it needs a restart of the nodes'
_UNUSED = 'read-only on vpc_controller: not used by this node'
NOTES = {name: _UNUSED for name in SCHEMA if name not in LIVE} | {
    'sampling_time': 'read-only: the control period of every node; needs a restart of all of them',
    'enable_stamped_cmd_vel': _RESTART, 'controller.use_ground_truth': _RESTART,
    'controller.feature_qos': _RESTART, 'controller.pan_joint': _RESTART,
    'controller.tilt_joint': _RESTART, 'controller.input_wait': _RESTART,
    'robot.tilt_angle': _RESTART, 'robot.tilt_velocity_bounds': _RESTART}


class VPCControllerNode(LeanNode):
    """Wires the guarded VPC controller to topics and live parameters; see the module docstring."""

    NAME = 'vpc_controller'

    def __init__(self):
        super().__init__('vpc_controller')
        sc = declare_scenario(self, LIVE, NOTES)
        p = sc.params
        self.pan_joint, self.tilt_joint = p['controller.pan_joint'], p['controller.tilt_joint']
        self.joints = JointHistory((self.pan_joint, self.tilt_joint), p['controller.joint_state_tolerance'])
        self.obstacle_track = ObstacleHistory(p['controller.obstacle_timeout'])
        self.commands = CommandHistory()         # what the base was told, for the landmark filter
        self._install(sc)
        # before the subscriptions (the simulator waits for this node meanwhile): the first
        # control step does not load compiled code
        self.controller.solver.load_compiled_code()
        self.params = dict(sc.params)            # accepted values (applied at the next step)
        self._pending, self._lock = None, threading.Lock()
        self.answered = {}                       # stamp (ns) -> command published for it
        self.arrival = time.perf_counter()       # when the callback that may complete a set began
        self.held = None                         # feature set waiting for its inputs (dict)
        self.last_solved = None                  # stamp (ns) of the last feature set the core solved
        self.refused = dict.fromkeys(TOPICS, 0)
        self.qos_problems = {}                   # topic -> the incompatible policy offered
        self.stamped = p['enable_stamped_cmd_vel']
        self.input_wait = p['controller.input_wait']
        # subscriptions before publishers: a publisher in the graph means this node listens
        topic = 'features/ground_truth' if p['controller.use_ground_truth'] else 'features'
        self.feature_topic = topic
        self._subscribe(PoseArray, topic, self.on_features, named_qos(p['controller.feature_qos']))
        self._subscribe(JointState, 'joint_states', self.on_joint_state, 10)
        # serialized: thousands of markers are read in ms (marker_cdr), not formed as messages
        self._subscribe(MarkerArray, 'obstacles', self.on_obstacles, 10, raw=True)
        self.camera_info_checked = None          # None until the first camera_info; then the warning or ''
        self.sub_info = self.create_subscription(CameraInfo, 'camera/camera_info', self.on_camera_info,
                                                 named_qos('sensor'))
        self.pub_cmd = self.create_publisher(TwistStamped if self.stamped else Twist, 'cmd_vel', 10)
        self.pub_pan = self.create_publisher(Float64, 'pan_velocity', 10)
        self.pub_tilt = self.create_publisher(Float64, 'tilt_velocity', 10) if sc.tilt_is_input else None
        self.pub_path = self.create_publisher(Path, 'vpc/predicted_path', 10)
        self.pub_status = self.create_publisher(DiagnosticArray, 'vpc/status', 10)
        self.latest_stamp = None                 # stamp of the newest feature message
        self.clock_start = None                  # first non-zero node clock reading (ns)
        self.stale = False
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        # a feature set waiting for its joint_states / obstacles is released by this one-shot
        # timer (re-armed for each wait) at the latest
        self.hold_timer = None
        if self.input_wait > 0:
            self.hold_timer = self.create_timer(self.input_wait, self.on_hold_expired, clock=steady)
            self.hold_timer.cancel()
        # the age is on the node clock: with use_sim_time it only advances with the simulation,
        # so a lockstep simulator waiting for a command never makes the features look stale;
        # the check runs every T_s / 2 (at most a quarter of any valid feature timeout, >= 2 T_s)
        # of the steady clock: a timer on simulated time would fire on the /clock message of
        # each step, the moment the pipeline is busiest
        self.create_timer(sc.delta_t / 2.0, self.check_staleness, clock=steady)
        self.add_on_set_parameters_callback(self.on_set_parameters)
        self.add_post_set_parameters_callback(self.on_parameters_set)
        self.get_logger().info(f'{self._describe()}, features from {topic}, pan from joint_states '
                               f"'{self.pan_joint}'")

    def on_camera_info(self, msg):
        """Check the first camera_info against camera.* once; warn on a mismatch (the model uses camera.*)."""
        if self.camera_info_checked is not None:
            return
        i = self.scenario.intrinsics
        expected = [i.focal_length, 0.0, i.width / 2.0, 0.0, i.focal_length, i.height / 2.0, 0.0, 0.0, 1.0]
        k = [float(v) for v in msg.k]
        problems = []
        if (msg.width, msg.height) != (i.width, i.height):
            problems.append(f'size {msg.width}x{msg.height} != camera.image_size {[i.width, i.height]}')
        if len(k) != 9 or not np.allclose(k, expected, rtol=0.0, atol=1e-3):
            problems.append(f'K {k} != {expected} (camera.focal_length {i.focal_length}, principal point '
                            'at the image centre)')
        self.camera_info_checked = '; '.join(problems)
        # later ones are not read: each would wake this node in the busiest moment of a step
        self.destroy_subscription(self.sub_info)
        if problems:
            self.get_logger().warning(f'camera/camera_info disagrees with the scenario: '
                                      f'{self.camera_info_checked}; the model uses camera.*')
        else:
            self.get_logger().info('camera/camera_info agrees with camera.*')

    def _subscribe(self, msg_type, topic, callback, qos, raw=False):
        """A subscription whose incompatible-QoS event is an error in the log and in vpc/status.

        ``raw``: the callback is given the serialized message (bytes).
        """
        def incompatible_qos(event):
            policy = qos_policy_name_from_kind(event.last_policy_kind)
            self.qos_problems[topic] = policy
            why = (f"incompatible QoS on '{topic}': a publisher offers an incompatible {policy}; "
                   'no messages will be received from it')
            self.get_logger().error(why)
            self.publish_status(DiagnosticStatus.ERROR, why, self.get_clock().now().to_msg(),
                                {'mode': 'qos', 'reason': why})

        def guarded(msg):
            try:
                callback(msg)
            except Exception as exc:    # noqa: BLE001  (a message must never end the node)
                self._refuse(topic if topic in TOPICS else 'features', f'{type(exc).__name__}: {exc}',
                             self.get_clock().now().to_msg())
        events = SubscriptionEventCallbacks(incompatible_qos=incompatible_qos, use_default_callbacks=False)
        return self.create_subscription(msg_type, topic, guarded, qos, event_callbacks=events, raw=raw)

    # -- parameters ----------------------------------------------------------------------

    def _install(self, scenario):
        """Use a validated scenario: guarded controller, S*, obstacle wait, timeouts."""
        p = scenario.params
        self.scenario = scenario
        self.controller = make_controller(scenario)
        self.s_star = scenario.desired_features()
        self.need_obstacles = self.controller.settings.obstacle_enabled   # IBVS: none
        self.need_tilt = scenario.tilt_is_input
        self.feature_timeout = p['controller.feature_timeout']   # >= 2 T_s (checked)
        self.joints.tolerance = p['controller.joint_state_tolerance']
        self.joints.max_gap = 2.0 * self.joints.tolerance
        self.obstacle_track.timeout = p['controller.obstacle_timeout']

    def _describe(self):
        st, model = self.scenario.settings, self.scenario.model_name
        if self.scenario.params['controller.law'] == 'ibvs':
            return f"IBVS gain {self.scenario.params['controller.ibvs_gain']} 1/s, model {model}"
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

    def _now_ns(self):
        return self.get_clock().now().nanoseconds

    def on_features(self, msg):
        """Check a feature set; answer a bad one with a stop, hold a good one for its inputs."""
        self.arrival = time.perf_counter()
        stamp = msg.header.stamp
        key = stamp_key(stamp)
        if key in self.answered:                 # a duplicate delivery: answered already
            return
        now = self._now_ns()
        if key < 0:
            self._refuse('features', f'negative stamp {to_seconds(stamp):.9f} s', stamp, answer=True)
            return
        if now > 0 and key - now > FUTURE * 1e9:   # (a node clock at 0: no /clock received yet)
            self._refuse('features', f'stamp {(key - now) * 1e-9:.3f} s ahead of the node clock '
                         f'(more than {FUTURE} s)', stamp, answer=True)
            return
        if self.latest_stamp is None or key > stamp_key(self.latest_stamp):
            self.latest_stamp = stamp
            self.stale = False
        if self.last_solved is not None and key < self.last_solved:
            self._refuse('features', f'stamp {to_seconds(stamp):.9f} s older than the feature set '
                         f'answered last ({self.last_solved * 1e-9:.9f} s)', stamp)
            return
        features, depth = features_from_message(msg)
        why = None
        if len(features) == 0:
            why = 'no features (empty PoseArray)'
        elif features.shape != self.s_star.shape:
            why = f'got {len(features)} features, expected {len(self.s_star)}'
        elif not (np.all(np.isfinite(features)) and np.all(np.isfinite(depth))):
            why = 'non-finite feature or depth'
        elif np.any(depth <= 0):
            why = 'non-positive depth'
        if why:
            self.refused['features'] += 1
            self.stop(stamp, why)
            return
        if self.held is not None and self.held['key'] < key:
            self.get_logger().warning(f"feature set at {to_seconds(self.held['stamp']):.3f} s dropped: "
                                      'a newer one came before its inputs', throttle_duration_sec=THROTTLE)
        self.held = {'key': key, 'stamp': stamp, 'features': features, 'depth': depth,
                     'since': time.monotonic()}
        self.try_solve()

    def on_joint_state(self, msg):
        self.arrival = time.perf_counter()
        stamp_ns, names, positions, velocities, efforts = joint_state_fields(msg)
        stored, reasons = self.joints.add(stamp_ns, names, positions, velocities, efforts)
        for why in reasons:
            self._refuse('joint_states', why, msg.header.stamp)
        if stored:
            self.try_solve()

    def on_obstacles(self, msg):
        """An obstacles MarkerArray, serialized (bytes, the subscription's) or as a message."""
        self.arrival = time.perf_counter()      # reading 3000 markers takes ms: the budget counts them
        try:
            if isinstance(msg, (bytes, bytearray, memoryview)):
                stamp_ns, circles = obstacles_from_serialized(msg, BASE_FRAME)
            else:
                stamp_ns, circles = obstacles_from_message(msg)
        except ValueError as exc:
            self._refuse('obstacles', str(exc), self.get_clock().now().to_msg())
            return
        why = self.obstacle_track.add(stamp_ns, circles)
        if why:
            self._refuse('obstacles', why, to_time(stamp_ns * 1e-9) if stamp_ns >= 0
                         else self.get_clock().now().to_msg())
            return
        self.try_solve()

    def _refuse(self, topic, why, stamp, answer=False):
        """Count and report a refused message; ``answer``: a feature set, answered with a stop."""
        self.refused[topic] += 1
        if answer:
            self.stop(stamp, f'{topic} refused: {why}')
            return
        self.get_logger().warning(f'{topic} refused: {why}', throttle_duration_sec=THROTTLE)
        self.publish_status(DiagnosticStatus.WARN, f'{topic} refused: {why}', stamp,
                            {'mode': 'refused', 'reason': why})

    # -- solving -----------------------------------------------------------------------

    def _covered(self, key):
        """Whether every input of the held feature set stamped ``key`` has come at or after it."""
        names = (self.pan_joint, self.tilt_joint) if self.need_tilt else (self.pan_joint,)
        # (a stamp of 0, step 0's, is a stamp: compare with None, not by truth value)
        if any(self.joints.newest(n) is None or self.joints.newest(n) < key for n in names):
            return False
        return not self.need_obstacles or (self.obstacle_track.stamp is not None
                                           and self.obstacle_track.stamp >= key)

    def try_solve(self, expired=False):
        """Solve the held feature set once its inputs cover its stamp (or its wait is over)."""
        self._apply_pending()                    # between control steps, never within one
        held = self.held
        if held is None:
            return
        if not (expired or self.input_wait <= 0 or self._covered(held['key'])):
            if self.hold_timer is not None and self.hold_timer.is_canceled():
                self.hold_timer.reset()
            return
        self.held = None
        if self.hold_timer is not None:
            self.hold_timer.cancel()
        self.solve(held)

    def on_hold_expired(self):
        """The wait of a held feature set is over: solve it with the newest inputs."""
        self.arrival = time.perf_counter()
        self.hold_timer.cancel()
        if self.held is not None and time.monotonic() - self.held['since'] >= 0.999 * self.input_wait:
            self.try_solve(expired=True)
        elif self.held is not None:
            self.hold_timer.reset()

    def _inputs(self, key):
        """(joints, obstacles, '') at the image stamp ``key`` (ns), or (None, None, what is missing)."""
        pan, why = self.joints.at(self.pan_joint, key)
        if why:
            return None, None, why
        tilt = self.scenario.initial_state[4]                  # a fixed tilt: robot.tilt_angle
        if self.need_tilt:
            tilt, why = self.joints.at(self.tilt_joint, key)
            if why:
                return None, None, why
        joints = joints_of(self.scenario, pan, tilt)
        obstacles = np.zeros((0, 3))
        if self.need_obstacles:
            obstacles, why = self.obstacle_track.at(key)
            if why:
                return None, None, why
        return joints, obstacles, ''

    def solve(self, held):
        stamp, key = held['stamp'], held['key']
        features, depth = held['features'], held['depth']
        joints, obstacles, why = self._inputs(key)
        if why:
            self.stop(stamp, why)
            return
        elapsed = None if self.last_solved is None else (key - self.last_solved) * 1e-9
        more = {}
        if isinstance(self.controller, FilteredController):   # predicts with the commands applied
            more['motion'] = [] if self.last_solved is None else self.commands.motion(self.last_solved, key)
        budget = self.scenario.settings.time_budget       # from the callback that completed the set
        if budget > 0:
            more['deadline'] = self.arrival + budget
        # never out of bounds
        result = self.controller.solve(features, depth, joints, obstacles, elapsed, **more)
        self.last_solved = key
        if result.mode not in ('vpc', 'goal'):
            self.get_logger().warning(result.status, throttle_duration_sec=THROTTLE)
        self.answered[key] = result.command
        self._trim()
        self.publish_command(result.command, stamp)
        self.pub_path.publish(path_message(result.prediction.camera_pose, stamp))
        error = float(np.linalg.norm(features - self.s_star))
        pan, tilt = joints if isinstance(joints, tuple) else (joints, 0.0)
        self.publish_status(LEVELS.get(result.mode, DiagnosticStatus.ERROR), result.status, stamp, {
            'mode': result.mode, 'reason': result.reason,
            'cost': result.cost, 'terminal_error': result.terminal_error,
            'terminal_feasible': result.terminal_feasible, 'iterations': result.iterations,
            'solve_time_ms': result.solve_time_ms, 'feature_error': error,
            'obstacles_seen': len(obstacles), 'occultation_violation': result.occultation_violation,
            'obstacle_violation': result.obstacle_violation, 'theta_p': pan, 'theta_t': tilt,
            'elapsed': '' if elapsed is None else elapsed, 'escape': getattr(result, 'escape', None) or '',
            **self._filter_values()})

    def _filter_values(self):
        """Status values of the landmark filter (when enabled): its last NIS and resets."""
        if not isinstance(self.controller, FilteredController):
            return {}
        nis = self.controller.filter.nis
        return {'filter_nis': '' if nis is None else nis, 'filter_resets': self.controller.filter.resets}

    def _trim(self):
        for k in sorted(self.answered)[:-KEEP]:
            del self.answered[k]

    def check_staleness(self):
        """Zero velocity while features are missing or older than controller.feature_timeout."""
        self._apply_pending()
        now = self.get_clock().now()
        if self.clock_start is None and now.nanoseconds > 0:
            self.clock_start = now.nanoseconds
        if self.latest_stamp is None:
            if (self.clock_start is not None
                    and (now.nanoseconds - self.clock_start) * 1e-9 > self.feature_timeout):
                self.stop(now.to_msg(), f"waiting for features on '{self.feature_topic}'")
            return
        age = now.nanoseconds * 1e-9 - to_seconds(self.latest_stamp)
        if age > self.feature_timeout:
            if not self.stale:
                self.get_logger().warning(f'features {age:.2f} s old (> controller.feature_timeout)')
            self.stale = True
            self.stop(now.to_msg(), f'features older than {self.feature_timeout} s ({age:.2f} s)')

    def stop(self, stamp, why):
        """Publish zero velocity and an ERROR status saying why.

        A stop is not remembered as the answer to the feature set stamped ``stamp``: a later
        delivery of that stamp is evaluated again (lockstep publishes a step again when its
        answer was lost, e.g. one sent by a controller just restarted, before the simulator's
        subscriptions matched it); zero velocity applied twice is harmless.  Only a solved
        step is answered once.
        """
        self.get_logger().warning(f'stopping: {why}', throttle_duration_sec=THROTTLE)
        self.publish_command(np.zeros(self.scenario.n_inputs), stamp)
        self.publish_status(DiagnosticStatus.ERROR, f'stopped: {why}', stamp,
                            {'mode': 'stop', 'reason': why})

    # -- outputs -----------------------------------------------------------------------

    def publish_command(self, command, stamp):
        # applied from now on (never before the stamp it answers): the landmark filter's motion
        self.commands.add(max(self._now_ns(), stamp_key(stamp)), command[0], command[1])
        twist = Twist()
        twist.linear.x, twist.angular.z = float(command[0]), float(command[1])
        if self.stamped:
            msg = TwistStamped(twist=twist)
            msg.header.stamp, msg.header.frame_id = stamp, BASE_FRAME
            self.pub_cmd.publish(msg)
        else:
            self.pub_cmd.publish(twist)
        self.pub_pan.publish(Float64(data=float(command[2])))
        if self.pub_tilt is not None:
            self.pub_tilt.publish(Float64(data=float(command[3])))

    def publish_status(self, level, message, stamp, values):
        counts = {f'refused_{t}': n for t, n in self.refused.items()}
        counts['ignored_joint_states'] = self.joints.ignored
        if self.qos_problems:
            counts['incompatible_qos'] = ', '.join(f'{t}: {p}' for t, p in sorted(self.qos_problems.items()))
        self.pub_status.publish(status_message(self.NAME, level, message, stamp,
                                               {'stamp': to_seconds(stamp), **values, **counts}))


def main(args=None):
    """Entry point of the vpc_controller executable."""
    return run_node(VPCControllerNode, args)


if __name__ == '__main__':
    sys.exit(main())
