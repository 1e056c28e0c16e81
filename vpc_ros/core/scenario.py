"""Scenario parameters: the schema shared by every node and tool, YAML loading and validation.

A scenario file is a ROS 2 params file: a ``/**:`` (or node name) section with
``ros__parameters:``; nested keys become dotted parameter names
(``vpc.terminal_constraint.enabled``).  Types are as strict as ROS 2: a double
must be written ``1.0``, not ``1``.  Every problem is reported as a
:class:`ConfigError` whose message is one line naming the parameter.
"""

from dataclasses import dataclass

import numpy as np
import yaml

from vpc_ros.core.camera import Intrinsics, Mounting, pose_matrix, project, world_to_camera
from vpc_ros.core.prediction import MODEL_NAMES
from vpc_ros.core.problem import InputBounds, VPCSettings


SIMULATOR_MODES = ('lockstep', 'realtime')
QOS_CHOICES = ('sensor', 'reliable')
DEPTH_ENCODINGS = ('32FC1', '16UC1')
# camera images the feature extractor reads (ROS image_encodings; yuv422: UYVY, yuv422_yuy2: YUYV)
CAMERA_ENCODINGS = ('mono8', '8UC1', 'rgb8', 'bgr8', 'rgba8', 'bgra8', 'yuv422', 'yuv422_yuy2')
LANDMARK_STYLES = ('discs', 'marker')
DETECTORS = ('blobs', 'aruco')
DEPTH_SOURCES = ('depth_image', 'marker_pose')
OBSTACLE_SOURCES = ('ground_truth', 'scan')
LAWS = ('vpc', 'ibvs')              # controller.law
# vpc.cost_time_constant: the first prediction's weight exp(-(Np - 1) T_s / tau) may be this small at
# least (e^-30, 1e-13 of the last one's: below, the Gauss-Newton Hessian loses it)
LEAST_WEIGHT_EXPONENT = 30.0


class ConfigError(ValueError):
    """A bad scenario file or parameter value; the message names the parameter."""


@dataclass(frozen=True)
class Param:
    """One parameter: kind (double, int, bool, string, double[], int[]), default, unit, meaning."""

    kind: str
    default: object
    unit: str
    description: str


P = Param
SCHEMA = {
    'sampling_time': P('double', 0.5, 's', 'control period T_s; inputs are held constant over it'),
    'robot.initial_pose': P('double[]', [0.0, 0.0, 0.0, 0.0], 'm, m, rad, rad',
                            'start state [x_r, y_r, theta_r, theta_p] in the world frame'),
    'robot.delta_rp': P('double', 0.1, 'm', 'Delta_rp: pan axis O_p ahead of O_r along the base heading'),
    'robot.camera_offset': P('double[]', [0.05, 0.0], 'm',
                             '[c_x, c_y]: O_c along the pan forward and left axes'),
    'robot.camera_height': P('double', 0.5, 'm', 'height of O_c above the ground'),
    'robot.radius': P('double', 0.25, 'm', 'r_r: radius of the mobile base'),
    'robot.linear_velocity_bounds': P('double[]', [0.0, 0.4], 'm/s', '[min, max] of v'),
    'robot.angular_velocity_bounds': P('double[]', [-0.1, 0.1], 'rad/s', '[min, max] of omega_r'),
    'robot.pan_velocity_bounds': P('double[]', [-0.1, 0.1], 'rad/s', '[min, max] of omega_p'),
    'robot.tilt_angle': P('double', 0.0, 'rad',
                          'theta_t at the start: optical axis turned down by it (negative: up)'),
    'robot.tilt_velocity_bounds': P('double[]', [0.0, 0.0], 'rad/s',
                                    '[min, max] of omega_t; [0.0, 0.0]: fixed tilt, Q = [v, omega_r, '
                                    'omega_p]; else omega_t is a 4th input'),
    'camera.focal_length': P('double', 400.0, 'px', 'f: focal length; principal point at the image centre'),
    'camera.image_size': P('int[]', [640, 480], 'px', '[width, height] of the image'),
    'landmark.points': P('double[]', [5.0, -0.2, 0.3, 5.0, 0.2, 0.3, 5.0, 0.2, 0.7, 5.0, -0.2, 0.7],
                         'm', '[x, y, z, ...] world coordinates of the N_v landmark points'),
    'landmark.marker.dictionary': P('string', 'DICT_APRILTAG_36h11', '',
                                    "OpenCV marker dictionary of the landmark marker (DICT_4X4_50, ...)"),
    'landmark.marker.id': P('int', 0, '', 'id of the landmark marker in landmark.marker.dictionary'),
    'landmark.marker.size': P('double', 0.0, 'm',
                              'side of the black square; 0.0: that of the square of landmark.points '
                              '(its four corners in detector order)'),
    'goal.camera_pose': P('double[]', [4.0, 0.0, 0.0], 'm, m, rad',
                          '[x_c, y_c, theta_c] or [x_c, y_c, theta_c, theta_t]: camera pose whose view '
                          'defines S*; without theta_t the goal tilt is robot.tilt_angle'),
    'goal.desired_features': P('double[]', [], 'px',
                               'explicit S* [X1, Y1, ...]; empty: teach by showing from goal.camera_pose'),
    'obstacles.circles': P('double[]', [], 'm', '[x, y, r, ...] world circles (static)'),
    'obstacles.sensor_range': P('double', 0.0, 'm',
                                'obstacles are known within this distance of O_r; <= 0: unlimited'),
    'vpc.prediction_horizon': P('int', 40, 'steps', 'N_p'),
    'vpc.control_horizon': P('int', 40, 'steps', 'N_c: free inputs; the last one repeats to N_p'),
    'vpc.prediction_model': P('string', 'global', '', 'global, local or closed_form (section 4)'),
    'vpc.local_model_substeps': P('int', 10, '', 'Euler sub-steps per period of the local model'),
    'vpc.terminal_constraint.enabled': P('bool', False, '', 'terminal constraint (8)'),
    'vpc.terminal_constraint.threshold': P('double', 10.0, 'px', 'delta_tc'),
    'vpc.occultation_constraint.enabled': P('bool', False, '', 'occultation constraint (9)'),
    'vpc.occultation_constraint.margin': P('double', 0.0, 'px',
                                           'S_min/S_max are the image bounds shrunk by this margin'),
    'vpc.obstacle_constraint.enabled': P('bool', False, '', 'obstacle constraint (10)'),
    'vpc.safety_distance': P('double', 0.1, 'm', 'd_s; delta_s = d_s + r_o + r_r'),
    'vpc.obstacle_planning_margin': P('double', 0.0, 'm',
                                      'the solver plans d_s + this from each obstacle, the guard checks d_s: '
                                      'room for the arcs between sampling instants and a robot executing '
                                      'the plan late or faster than T_s (0.02 on a robot)'),
    'vpc.min_depth': P('double', 0.1, 'm',
                       'predicted landmark points stay this far in front of the camera'),
    'vpc.max_iterations': P('int', 30, '', 'SQP iterations per control step (per level of a cold start)'),
    'vpc.cost_time_constant': P('double', 0.0, 's',
                                'tau: the prediction t s ahead enters the cost weighted '
                                'exp((t - N_p T_s) / tau), the last one 1; the plan finishes the '
                                'task sooner (1.0: docs/design.md); 0: every prediction alike, '
                                "the paper's cost (6)"),
    'vpc.time_budget': P('double', 0.0, 's',
                         'compute time per control step; an unfinished solve answers with its '
                         'current plan (status time_budget) and goes on at the next step; an '
                         'escape attempt has as much again per step, after the solve; 0: none'),
    'vpc.escape.enabled': P('bool', False, '',
                            'escape local minima at obstacles: at a cold start and when progress stalls, '
                            'also solve from initial plans along coarse free paths through the sensed '
                            'circles and keep the best (vpc_ros.core.escape)'),
    'vpc.escape.stall_time': P('double', 3.0, 's',
                               'an escape is tried when ||S - S*|| has not improved by '
                               'controller.stall_progress for this long (< controller.stall_timeout)'),
    'enable_stamped_cmd_vel': P('bool', False, '',
                                'cmd_vel as geometry_msgs/TwistStamped instead of Twist (Nav2 name)'),
    'simulator.mode': P('string', 'lockstep', '',
                        'lockstep (advance when the commands for the step arrive) or realtime'),
    'simulator.command_timeout': P('double', 0.5, 's', 'realtime watchdog: stop when commands are older'),
    'simulator.lockstep_timeout': P('double', 5.0, 's',
                                    'lockstep: publish a step again when no command answered it within this'),
    'simulator.image_noise': P('double', 0.0, 'grey levels', 'std of Gaussian pixel noise'),
    'simulator.image_blur': P('int', 0, 'px', 'Gaussian blur kernel size (odd; 0 = none)'),
    'simulator.marker_radius': P('double', 4.0, 'px', 'radius of the discs drawn for landmark points'),
    'simulator.image_encoding': P('string', 'mono8', '',
                                  'camera/image_raw as mono8 or 8UC1, or the grey image as a colour camera '
                                  'sends it: rgb8, bgr8, rgba8, bgra8, yuv422 (UYVY), yuv422_yuy2 (YUYV)'),
    'simulator.depth_encoding': P('string', '32FC1', '',
                                  'camera/depth/image_raw as 32FC1 (m, NaN: none) or 16UC1 (mm, 0: none)'),
    'simulator.landmark_style': P('string', 'discs', '',
                                  'discs (one per landmark point) or marker (the landmark marker in '
                                  'perspective)'),
    'simulator.publish_depth': P('bool', True, '', 'publish camera/depth/image_raw'),
    'simulator.scan.range_max': P('double', 8.0, 'm',
                                  'range_max of the scan when obstacles.sensor_range is unlimited (<= 0)'),
    'simulator.scan.range_min': P('double', 0.05, 'm', 'range_min of the scan'),
    'simulator.scan.angle_increment': P('double', 0.008726646259971648, 'rad',
                                        'angular resolution of the scan (0.5 deg)'),
    'simulator.scan.field_of_view': P('double', 6.283185307179586, 'rad',
                                      'field of view of the scan, centred on the base heading (2 pi: all '
                                      'round)'),
    'simulator.scan.range_noise': P('double', 0.0, 'm', 'std of the Gaussian noise of every scan return'),
    'feature_extractor.threshold': P('int', 128, 'grey levels', 'binarisation threshold of the blobs'),
    'feature_extractor.min_area': P('int', 3, 'px', 'smaller blobs are ignored'),
    'feature_extractor.threads': P('int', 1, '',
                                   "OpenCV threads of the extraction; 0: OpenCV's default (one per core)"),
    'feature_extractor.image_qos': P('string', 'sensor', '',
                                     'reliability of the image subscriptions and of features: sensor '
                                     '(best effort, matches any publisher) or reliable'),
    'feature_extractor.detector': P('string', 'blobs', '',
                                    'blobs (one disc per landmark point) or aruco (the four corners of '
                                    'the landmark marker)'),
    'feature_extractor.marker_tracking': P('bool', True, '',
                                           'aruco: after a detection, search the next image scaled down '
                                           'first (faster; a second marker under half the tracked '
                                           "one's side is not seen then)"),
    'feature_extractor.depth_source': P('string', 'depth_image', '',
                                        'depth_image (camera/depth/image_raw) or marker_pose (z of the '
                                        "corners from the marker's pose, no depth image; needs aruco)"),
    'obstacle_sensor.source': P('string', 'ground_truth', '',
                                'ground_truth (obstacles.circles within range, from odom) or scan '
                                '(circles fitted to the laser scan, tracked in odom)'),
    'obstacle_sensor.scan_qos': P('string', 'sensor', '',
                                  'reliability of the scan subscription: sensor (best effort, matches any '
                                  'publisher) or reliable'),
    'obstacle_sensor.range_noise': P('double', 0.01, 'm',
                                     "std of the scanner's range noise, told to the circle fit "
                                     '(source scan; at least 0.01 is used)'),
    'obstacle_sensor.radius_prior': P('double', 0.3, 'm',
                                      'expected post radius of the circle fit (source scan; std '
                                      'obstacle_sensor.radius_prior_std, bounds 0.05-1.0 m)'),
    'obstacle_sensor.radius_prior_std': P('double', 0.1, 'm',
                                          'std of the radius prior of the circle fit (source scan): '
                                          'small when every post has the radius_prior (a post seen on '
                                          'a short arc is then placed much better: '
                                          'docs/scan_fit_accuracy.md), large when radii vary'),
    'obstacle_sensor.track_gate': P('double', 0.3, 'm',
                                    'a fitted post keeps the id of the track within this distance '
                                    '(odom frame; source scan)'),
    'controller.law': P('string', 'vpc', '',
                        'control law: vpc (the paper\'s predictive control) or ibvs (Q = -lambda '
                        '(L_s J_r)^+ (S - S*), no constraints; the baseline)'),
    'controller.ibvs_gain': P('double', 1.0, '1/s', 'lambda of the ibvs law: S - S* decays as '
                              'exp(-lambda t) while no input bound is reached'),
    'controller.feature_timeout': P('double', 1.0, 's', 'stop when the last features are older'),
    'controller.stall_timeout': P('double', 30.0, 's',
                                  'stop when ||S - S*|| has not improved by controller.stall_progress '
                                  'for this long (<= 0: never)'),
    'controller.stall_progress': P('double', 0.5, 'px', 'least improvement of ||S - S*|| that counts'),
    'controller.use_ground_truth': P('bool', False, '',
                                     'subscribe to features/ground_truth instead of features'),
    'controller.feature_qos': P('string', 'sensor', '',
                                'reliability of the feature subscription: sensor (best effort, matches '
                                'any publisher) or reliable'),
    'controller.pan_joint': P('string', 'pan_joint', '', 'joint_states name of the pan joint (theta_p)'),
    'controller.tilt_joint': P('string', 'tilt_joint', '',
                               'joint_states name of the tilt joint, read when the tilt is an input'),
    'controller.joint_state_tolerance': P('double', 0.1, 's',
                                          'longest extrapolation of a joint angle past its newest '
                                          'joint_states (reported velocity); interpolation gaps up to '
                                          'twice this'),
    'controller.obstacle_timeout': P('double', 0.5, 's',
                                     'obstacles older than this before the image stamp are not used'),
    'controller.input_wait': P('double', 0.05, 's',
                               'a feature set waits this long (steady clock) for joint_states and '
                               'obstacles stamped at or after it, then uses the newest; 0: no wait'),
    'landmark_filter.enabled': P('bool', False, '',
                                 'feed the VPC the estimate of a filter over the landmark points (an EKF '
                                 'in the robot frame, predicted with the applied inputs) instead of each '
                                 'raw measurement'),
    'landmark_filter.feature_noise': P('double', 1.0, 'px', 'std of the measured X and Y told to the filter'),
    'landmark_filter.depth_noise': P('double', 0.05, '',
                                     'std of the measured depth told to the filter, relative (0.05: 5 %)'),
    'landmark_filter.motion_noise': P('double', 0.005, '',
                                      'std of the executed base motion relative to the commanded one '
                                      '(distance and angle turned; slip, input errors), told to the filter'),
    'landmark_filter.process_noise': P('double', 0.0, 'm/sqrt(s)',
                                       'std of the random walk of each landmark coordinate in the robot '
                                       'frame, also at rest (e.g. a landmark that sways)'),
    'fault_injector.drop_probability': P('double', 0.0, '', 'probability of dropping a feature message'),
    'fault_injector.pixel_noise_std': P('double', 0.0, 'px', 'std of the Gaussian noise added to X and Y'),
    'fault_injector.depth_noise_fraction': P('double', 0.0, '',
                                             'std of the relative Gaussian depth noise (0.05: 5 %)'),
    'fault_injector.delay_steps': P('int', 0, 'steps',
                                    'the features delivered at step k are those of step k - delay_steps'),
    'fault_injector.nan_steps': P('int[]', [], 'steps', 'steps k whose X and Y are replaced by NaN'),
    'fault_injector.short_steps': P('int[]', [], 'steps', 'steps k whose last point is removed'),
    'fault_injector.seed': P('int', 0, '', 'seed of the random faults (drops, noise)'),
    'run.max_steps': P('int', 400, 'steps', 'closed-loop step limit'),
    'run.convergence_threshold': P('double', 1.0, 'px', 'converged when the norm of S - S* falls below this'),
    'run.forward_stop_speed': P('double', 0.02, 'm/s',
                                'a forward stop: v below this after moving, then moving again'),
}
del P


def _flatten(tree, prefix=''):
    out = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(_flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def read_yaml_file(path):
    """The parsed YAML of a params file; ConfigError (one line) if it cannot be read or parsed."""
    try:
        with open(path, encoding='utf-8') as stream:
            return yaml.safe_load(stream)
    except OSError as exc:
        raise ConfigError(f'cannot read params file {path}: {exc.strerror}') from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark else ''
        raise ConfigError(f'params file {path} is not valid YAML{where}') from None


def read_params_file(path):
    """Flat {name: value} from a ROS 2 params file (all sections merged, ``/**`` first)."""
    doc = read_yaml_file(path)
    if not isinstance(doc, dict):
        raise ConfigError(f'params file {path}: expected a "/**:" section with ros__parameters')
    flat = {}
    for section in sorted(doc, key=lambda s: s != '/**'):
        body = doc[section]
        if not isinstance(body, dict) or not isinstance(body.get('ros__parameters'), dict):
            raise ConfigError(f'params file {path}: section {section!r} has no ros__parameters mapping')
        flat.update(_flatten(body['ros__parameters']))
    return flat


def parse_override(text):
    """``name:=value`` (ROS -p syntax) to (name, value); the value is parsed as YAML."""
    name, sep, value = text.partition(':=')
    if not sep or not name:
        raise ConfigError(f'override {text!r} must look like name:=value')
    try:
        return name, yaml.safe_load(value)
    except yaml.YAMLError:
        raise ConfigError(f'override {name}: value {value!r} is not valid YAML') from None


def check_type(name, value):
    """Value checked against the schema type, ROS-strict; returns it as a Python value."""
    if name not in SCHEMA:
        raise ConfigError(f'unknown parameter {name!r} (see the README for the list)')
    kind = SCHEMA[name].kind
    scalar = {'double': float, 'int': int, 'bool': bool, 'string': str}

    def ok(v, k):
        if k == 'double':
            return isinstance(v, float)
        if k == 'int':
            return isinstance(v, int) and not isinstance(v, bool)
        return isinstance(v, scalar[k])

    if kind.endswith('[]'):
        base = kind[:-2]
        if not isinstance(value, list) or not all(ok(v, base) for v in value):
            hint = ' (write doubles as 1.0, not 1)' if base == 'double' else ''
            raise ConfigError(f'parameter {name} must be a list of {base}s{hint}; got {value!r}')
        return list(value)
    if not ok(value, kind):
        hint = ' (write 1.0, not 1)' if kind == 'double' and isinstance(value, int) else ''
        raise ConfigError(f'parameter {name} must be a {kind}{hint}; got {value!r}')
    return value


def load_params(path=None, overrides=()):
    """Schema defaults, then the params file, then ``name:=value`` overrides; all type-checked."""
    params = {name: p.default for name, p in SCHEMA.items()}
    given = read_params_file(path) if path else {}
    given.update(dict(parse_override(o) for o in overrides))
    for name, value in given.items():
        params[name] = check_type(name, value)
    return params


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: the world, the robot and the VPC settings.

    landmark (Nv, 3) and obstacles (No, 3) [x, y, r] in the world (m);
    initial_state [x_r, y_r, theta_r, theta_p, theta_t] (robot.initial_pose and
    robot.tilt_angle); goal_pose [x_c, y_c, theta_c] and goal_tilt theta_t (rad) of the
    camera that defines S*.  tilt_is_input: omega_t is the 4th input of Q (non-zero
    robot.tilt_velocity_bounds).
    """

    params: dict
    delta_t: float
    initial_state: np.ndarray
    mounting: Mounting
    intrinsics: Intrinsics
    landmark: np.ndarray
    goal_pose: np.ndarray
    obstacles: np.ndarray
    sensor_range: float
    settings: VPCSettings
    model_name: str
    local_substeps: int
    tilt_is_input: bool = False
    goal_tilt: float = 0.0

    @property
    def n_inputs(self):
        """n_u: 3 (Q = [v, omega_r, omega_p]) or 4 (with omega_t)."""
        return 4 if self.tilt_is_input else 3

    def uses_marker(self):
        """True when a node needs the landmark as a marker (simulator style, detector or depth source)."""
        p = self.params
        return (p['simulator.landmark_style'] == 'marker' or p['feature_extractor.detector'] == 'aruco'
                or p['feature_extractor.depth_source'] == 'marker_pose')

    def scan_fields(self):
        """The LaserScan fields of the simulated scanner (frame base_scan), as a dict.

        angle_min, angle_increment (rad), count, range_min, range_max (m).

        range_max is obstacles.sensor_range when limited (> 0), else simulator.scan.range_max;
        the rays cover simulator.scan.field_of_view centred on the base heading.
        """
        p = self.params
        inc = p['simulator.scan.angle_increment']
        count = max(int(round(p['simulator.scan.field_of_view'] / inc)), 1)
        range_max = self.sensor_range if self.sensor_range > 0 else p['simulator.scan.range_max']
        return {'angle_min': -0.5 * count * inc, 'angle_increment': inc, 'count': count,
                'range_min': p['simulator.scan.range_min'], 'range_max': float(range_max)}

    def goal_matrix(self):
        """World <- camera (4, 4) of the goal camera pose, with its tilt."""
        return pose_matrix(self.goal_pose, self.mounting.height, self.goal_tilt)

    def desired_features(self):
        """S* (Nv, 2) px: ``goal.desired_features`` if given, else the landmark seen from the goal pose."""
        explicit = self.params['goal.desired_features']
        if explicit:
            return np.asarray(explicit, dtype=float).reshape(-1, 2)
        pts = world_to_camera(self.goal_matrix(), self.landmark)
        return project(pts, self.intrinsics.focal_length)[0]


def _list_of(params, name, length=None, multiple=None):
    value = np.asarray(params[name], dtype=float)
    if length is not None and value.size != length:
        raise ConfigError(f'parameter {name} must have {length} values; got {value.size}')
    if multiple is not None and value.size % multiple:
        raise ConfigError(f'parameter {name} must have a multiple of {multiple} values; got {value.size}')
    return value


def _bounds(params, name):
    lo, hi = _list_of(params, name, 2)
    if not lo <= hi:
        raise ConfigError(f'parameter {name} must be [min, max] with min <= max; got [{lo}, {hi}]')
    return lo, hi


def _positive(params, name, allow_zero=False):
    value = params[name]
    if not (value > 0 or (allow_zero and value == 0)) or not np.isfinite(value):
        raise ConfigError(f'parameter {name} must be {">= 0" if allow_zero else "> 0"}; got {value}')
    return value


def _check_inputs(p):
    """The controller's and feature extractor's input parameters (QoS, joint names, time bounds)."""
    for name in ('controller.feature_qos', 'feature_extractor.image_qos', 'obstacle_sensor.scan_qos'):
        if p[name] not in QOS_CHOICES:
            raise ConfigError(f"parameter {name} must be one of {', '.join(QOS_CHOICES)}; got {p[name]!r}")
    for name in ('controller.pan_joint', 'controller.tilt_joint'):
        if not p[name].strip():
            raise ConfigError(f'parameter {name} must be a non-empty joint name')
    if p['controller.pan_joint'] == p['controller.tilt_joint']:
        raise ConfigError('parameter controller.tilt_joint must differ from controller.pan_joint; '
                          f"both are {p['controller.pan_joint']!r}")
    for name in ('controller.joint_state_tolerance', 'controller.obstacle_timeout'):
        if not (np.isfinite(p[name]) and p[name] > 0):
            raise ConfigError(f'parameter {name} must be a finite number > 0; got {p[name]}')
    if not (np.isfinite(p['controller.input_wait']) and p['controller.input_wait'] >= 0):
        raise ConfigError(f"parameter controller.input_wait must be a finite number >= 0; "
                          f"got {p['controller.input_wait']}")


def build_scenario(params):
    """Validate a flat parameter dict and build the :class:`Scenario`."""
    p = params
    delta_t = _positive(p, 'sampling_time')
    _check_numbers(p, delta_t)
    c_x, c_y = _list_of(p, 'robot.camera_offset', 2)
    width, height = (int(v) for v in _list_of(p, 'camera.image_size', 2))
    if width < 2 or height < 2:
        raise ConfigError(f'parameter camera.image_size must be [width, height] >= 2 px; '
                          f'got {[width, height]}')
    if width % 2 and p['simulator.image_encoding'].startswith('yuv422'):
        raise ConfigError(f"parameter simulator.image_encoding {p['simulator.image_encoding']} needs an even "
                          f'image width (camera.image_size); got {width}')
    margin = p['vpc.occultation_constraint.margin']
    if 2 * margin >= min(width, height):
        raise ConfigError(f'parameter vpc.occultation_constraint.margin must be < half the image size; '
                          f'got {margin}')
    bounds = [_bounds(p, f'robot.{k}_velocity_bounds') for k in ('linear', 'angular', 'pan')]
    tilt, tilt_is_input = _check_tilt(p)
    if tilt_is_input:
        bounds.append(_bounds(p, 'robot.tilt_velocity_bounds'))
    mounting = Mounting(p['robot.delta_rp'], c_x, c_y, p['robot.camera_height'])
    intrinsics = Intrinsics(p['camera.focal_length'], width, height)
    s_min, s_max = intrinsics.image_bounds(margin)
    landmark = _list_of(p, 'landmark.points', multiple=3).reshape(-1, 3)
    if len(landmark) < 1:
        raise ConfigError('parameter landmark.points must hold at least one point [x, y, z]')
    obstacles = _list_of(p, 'obstacles.circles', multiple=3).reshape(-1, 3)
    if np.any(obstacles[:, 2] <= 0):
        raise ConfigError('parameter obstacles.circles: every radius (third value) must be > 0')
    goal, goal_tilt = _goal_pose(p, tilt, tilt_is_input)
    initial = np.append(_list_of(p, 'robot.initial_pose', 4), tilt)
    for name, value in (('landmark.points', landmark), ('goal.camera_pose', goal),
                        ('robot.initial_pose', initial), ('obstacles.circles', obstacles)):
        if not np.all(np.isfinite(value)):
            raise ConfigError(f'parameter {name} must be finite numbers')
    settings = _vpc_settings(p, bounds, s_min, s_max)
    scenario = Scenario(dict(p), delta_t, initial, mounting, intrinsics, landmark, goal, obstacles,
                        p['obstacles.sensor_range'], settings, p['vpc.prediction_model'],
                        p['vpc.local_model_substeps'], tilt_is_input, goal_tilt)
    explicit = p['goal.desired_features']
    if explicit and (len(explicit) != 2 * len(landmark) or not np.all(np.isfinite(explicit))):
        raise ConfigError(f'parameter goal.desired_features must hold 2 x {len(landmark)} finite values '
                          f'(X, Y per landmark point) or be empty; got {len(explicit)}')
    _check_sensors(p, scenario)
    _check_visible(scenario, 'robot.initial_pose' + (' with robot.tilt_angle' if tilt else ''),
                   mounting.camera_matrix(initial))
    _check_visible(scenario, 'goal.camera_pose', scenario.goal_matrix())
    return scenario



def _check_numbers(p, delta_t):
    """The scalar parameters: horizons, choices, counts, the ones that must be > 0 or >= 0."""
    n_p, n_c = p['vpc.prediction_horizon'], p['vpc.control_horizon']
    if n_p < 1:
        raise ConfigError(f'parameter vpc.prediction_horizon must be >= 1; got {n_p}')
    if not 1 <= n_c <= n_p:
        raise ConfigError(f'parameter vpc.control_horizon must be in [1, vpc.prediction_horizon={n_p}]; '
                          f'got {n_c}')
    if p['vpc.prediction_model'] not in MODEL_NAMES:
        raise ConfigError(f"parameter vpc.prediction_model must be one of {', '.join(MODEL_NAMES)}; "
                          f"got {p['vpc.prediction_model']!r}")
    if p['feature_extractor.threads'] < 0:
        raise ConfigError(f"parameter feature_extractor.threads must be >= 0 (0: OpenCV's default); "
                          f"got {p['feature_extractor.threads']}")
    for name in ('vpc.local_model_substeps', 'vpc.max_iterations', 'run.max_steps'):
        if p[name] < 1:
            raise ConfigError(f'parameter {name} must be >= 1; got {p[name]}')
    if p['simulator.mode'] not in SIMULATOR_MODES:
        raise ConfigError(f"parameter simulator.mode must be one of {', '.join(SIMULATOR_MODES)}; "
                          f"got {p['simulator.mode']!r}")
    if p['simulator.image_encoding'] not in CAMERA_ENCODINGS:
        raise ConfigError(f"parameter simulator.image_encoding must be one of {', '.join(CAMERA_ENCODINGS)}; "
                          f"got {p['simulator.image_encoding']!r}")
    if p['simulator.depth_encoding'] not in DEPTH_ENCODINGS:
        raise ConfigError(f"parameter simulator.depth_encoding must be one of {', '.join(DEPTH_ENCODINGS)}; "
                          f"got {p['simulator.depth_encoding']!r}")
    blur = p['simulator.image_blur']
    if blur < 0 or (blur and blur % 2 == 0):
        raise ConfigError(f'parameter simulator.image_blur must be 0 or an odd number; got {blur}')
    for name in ('simulator.command_timeout', 'simulator.lockstep_timeout', 'simulator.marker_radius'):
        _positive(p, name)
    if not p['controller.feature_timeout'] >= 2.0 * delta_t:
        raise ConfigError(f"parameter controller.feature_timeout must be >= 2 x sampling_time "
                          f"({2.0 * delta_t} s); got {p['controller.feature_timeout']}")
    _positive(p, 'controller.stall_progress')
    _check_law(p)
    _check_escape(p)
    _check_inputs(p)
    _check_faults(p)
    _check_filter(p)
    _check_cost_time_constant(p, delta_t, n_p)
    if not np.isfinite(p['obstacles.sensor_range']):
        raise ConfigError('parameter obstacles.sensor_range must be a finite number (<= 0: unlimited)')
    for name in ('robot.delta_rp', 'robot.radius', 'vpc.safety_distance', 'vpc.obstacle_planning_margin',
                 'simulator.image_noise',
                 'vpc.time_budget',
                 'vpc.occultation_constraint.margin', 'run.forward_stop_speed'):
        _positive(p, name, allow_zero=True)
    for name in ('robot.camera_height', 'camera.focal_length', 'vpc.terminal_constraint.threshold',
                 'vpc.min_depth',
                 'run.convergence_threshold'):
        _positive(p, name)


def _vpc_settings(p, bounds, s_min, s_max):
    """The VPCSettings of validated parameters; bounds [(low, high)] per input, S_min / S_max px."""
    return VPCSettings(
        prediction_horizon=p['vpc.prediction_horizon'], control_horizon=p['vpc.control_horizon'],
        bounds=InputBounds(tuple(b[0] for b in bounds), tuple(b[1] for b in bounds)),
        terminal_enabled=p['vpc.terminal_constraint.enabled'],
        terminal_threshold=p['vpc.terminal_constraint.threshold'],
        occultation_enabled=p['vpc.occultation_constraint.enabled'],
        s_min=tuple(s_min), s_max=tuple(s_max),
        obstacle_enabled=p['vpc.obstacle_constraint.enabled'],
        safety_distance=p['vpc.safety_distance'], robot_radius=p['robot.radius'],
        min_depth=p['vpc.min_depth'],
        max_iterations=p['vpc.max_iterations'], time_budget=p['vpc.time_budget'],
        cost_time_constant=p['vpc.cost_time_constant'])


def _check_cost_time_constant(p, delta_t, n_p):
    """vpc.cost_time_constant: 0, or large enough that no weight underflows (LEAST_WEIGHT_EXPONENT)."""
    tau = p['vpc.cost_time_constant']
    least = (n_p - 1) * delta_t / LEAST_WEIGHT_EXPONENT
    if not (np.isfinite(tau) and (tau == 0.0 or tau >= least)):
        raise ConfigError(f'parameter vpc.cost_time_constant must be 0 (off) or a number >= (N_p - 1) T_s / '
                          f'{LEAST_WEIGHT_EXPONENT:g} = {least:.3g} s; got {tau}')


def _check_law(p):
    """controller.law and controller.ibvs_gain; IBVS needs input bounds that contain 0."""
    _choice(p, 'controller.law', LAWS)
    gain = p['controller.ibvs_gain']
    if not (np.isfinite(gain) and gain > 0):
        raise ConfigError(f'parameter controller.ibvs_gain must be a finite number > 0 (1/s); got {gain}')
    if p['controller.law'] != 'ibvs':
        return
    names = ['robot.linear_velocity_bounds', 'robot.angular_velocity_bounds', 'robot.pan_velocity_bounds']
    if p['robot.tilt_velocity_bounds'] != [0.0, 0.0]:
        names.append('robot.tilt_velocity_bounds')
    for name in names:
        lo, hi = _bounds(p, name)
        if not lo <= 0.0 <= hi:
            raise ConfigError(f'parameter {name} must contain 0.0 with controller.law ibvs '
                              f'(its command is scaled toward 0); got [{lo}, {hi}]')


def _goal_pose(p, tilt, tilt_is_input):
    """([x_c, y_c, theta_c], theta_t) of goal.camera_pose; theta_t is robot.tilt_angle if not given."""
    name = 'goal.camera_pose'
    value = _list_of(p, name)
    if value.size not in (3, 4):
        raise ConfigError(f'parameter {name} must have 3 values [x_c, y_c, theta_c] or 4 with theta_t; '
                          f'got {value.size}')
    if value.size == 3:
        return value, tilt
    goal_tilt = float(value[3])
    if not abs(goal_tilt) < np.pi / 2:
        raise ConfigError(f'parameter {name}: theta_t must be within (-pi/2, pi/2) rad; got {goal_tilt}')
    if not tilt_is_input and goal_tilt != tilt:
        raise ConfigError(f'parameter {name}: theta_t {goal_tilt} differs from the fixed tilt '
                          f'robot.tilt_angle {tilt}; give 3 values or a tilt joint '
                          f'(robot.tilt_velocity_bounds)')
    return value[:3], goal_tilt


def _check_tilt(p):
    """(theta_t at the start, whether omega_t is an input) from the robot.tilt_* parameters."""
    tilt = p['robot.tilt_angle']
    if not (np.isfinite(tilt) and abs(tilt) < np.pi / 2):
        raise ConfigError(f'parameter robot.tilt_angle must be in (-pi/2, pi/2) rad; got {tilt}')
    lo, hi = _bounds(p, 'robot.tilt_velocity_bounds')
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise ConfigError(f'parameter robot.tilt_velocity_bounds must be finite; got [{lo}, {hi}]')
    tilt_is_input = bool(lo != 0.0 or hi != 0.0)
    if p['vpc.prediction_model'] == 'closed_form' and (tilt != 0.0 or tilt_is_input):
        raise ConfigError(f'parameter vpc.prediction_model closed_form (eq. 19) needs a horizontal '
                          f'optical axis: robot.tilt_angle must be 0.0 and robot.tilt_velocity_bounds '
                          f'[0.0, 0.0]; got {tilt} and [{lo}, {hi}] (use global or local)')
    return float(tilt), tilt_is_input


def _check_escape(p):
    """The vpc.escape.* parameters (vpc_ros.core.escape)."""
    wait, stall = p['vpc.escape.stall_time'], p['controller.stall_timeout']
    if not (np.isfinite(wait) and wait > 0):
        raise ConfigError(f'parameter vpc.escape.stall_time must be a finite number > 0; got {wait}')
    if p['vpc.escape.enabled'] and stall > 0 and not wait < stall:
        raise ConfigError(f'parameter vpc.escape.stall_time must be < controller.stall_timeout ({stall} s), '
                          f'so that an escape is tried before the stall stop; got {wait}')


def _check_faults(p):
    """The fault_injector.* parameters (see vpc_ros.core.faults)."""
    drop = p['fault_injector.drop_probability']
    if not 0.0 <= drop <= 1.0:
        raise ConfigError(f'parameter fault_injector.drop_probability must be in [0, 1]; got {drop}')
    for name in ('fault_injector.pixel_noise_std', 'fault_injector.depth_noise_fraction'):
        _positive(p, name, allow_zero=True)
    for name in ('fault_injector.delay_steps', 'fault_injector.seed'):
        if p[name] < 0:
            raise ConfigError(f'parameter {name} must be >= 0; got {p[name]}')
    for name in ('fault_injector.nan_steps', 'fault_injector.short_steps'):
        if any(k < 0 for k in p[name]):
            raise ConfigError(f'parameter {name} must list steps >= 0; got {p[name]}')


def _check_filter(p):
    """The landmark_filter.* parameters (see vpc_ros.core.landmark_filter)."""
    for name in ('landmark_filter.feature_noise', 'landmark_filter.depth_noise'):
        _positive(p, name)
    for name in ('landmark_filter.process_noise', 'landmark_filter.motion_noise'):
        _positive(p, name, allow_zero=True)


def _choice(p, name, allowed):
    if p[name] not in allowed:
        raise ConfigError(f"parameter {name} must be one of {', '.join(allowed)}; got {p[name]!r}")


def _check_sensors(p, scenario):
    """The marker, scan and obstacle-sensor parameters (vpc_ros.sensing front-ends)."""
    _choice(p, 'simulator.landmark_style', LANDMARK_STYLES)
    _choice(p, 'feature_extractor.detector', DETECTORS)
    _choice(p, 'feature_extractor.depth_source', DEPTH_SOURCES)
    _choice(p, 'obstacle_sensor.source', OBSTACLE_SOURCES)
    if p['feature_extractor.depth_source'] == 'marker_pose' and p['feature_extractor.detector'] != 'aruco':
        raise ConfigError("parameter feature_extractor.depth_source marker_pose needs "
                          f"feature_extractor.detector aruco; got {p['feature_extractor.detector']!r}")
    _positive(p, 'landmark.marker.size', allow_zero=True)
    for name in ('simulator.scan.range_min', 'simulator.scan.range_noise'):
        _positive(p, name, allow_zero=True)
    for name in ('simulator.scan.angle_increment', 'simulator.scan.range_max', 'obstacle_sensor.range_noise',
                 'obstacle_sensor.track_gate'):
        _positive(p, name)
    fov = p['simulator.scan.field_of_view']
    if not 0 < fov <= 2 * np.pi + 1e-9:
        raise ConfigError(f'parameter simulator.scan.field_of_view must be in (0, 2 pi] rad; got {fov}')
    if not p['simulator.scan.angle_increment'] <= fov:
        raise ConfigError(f"parameter simulator.scan.angle_increment must be <= simulator.scan.field_of_view "
                          f"({fov}); got {p['simulator.scan.angle_increment']}")
    fields = scenario.scan_fields()
    if not fields['range_max'] > fields['range_min']:
        which = 'obstacles.sensor_range' if scenario.sensor_range > 0 else 'simulator.scan.range_max'
        raise ConfigError(f"parameter simulator.scan.range_min must be < the scan's range_max ({which} = "
                          f"{fields['range_max']}); got {fields['range_min']}")
    if not 0.05 <= p['obstacle_sensor.radius_prior'] <= 1.0:
        raise ConfigError(f"parameter obstacle_sensor.radius_prior must be in [0.05, 1.0] m; "
                          f"got {p['obstacle_sensor.radius_prior']}")
    if not p['obstacle_sensor.radius_prior_std'] > 0:
        raise ConfigError(f"parameter obstacle_sensor.radius_prior_std must be > 0 m; "
                          f"got {p['obstacle_sensor.radius_prior_std']}")
    if scenario.uses_marker():
        from vpc_ros.sensing.marker import MarkerGeometry, check_marker   # OpenCV only when needed
        geometry = MarkerGeometry.from_points(scenario.landmark.ravel(), 'landmark.points')
        size = p['landmark.marker.size'] or geometry.side
        check_marker(geometry, p['landmark.marker.dictionary'], p['landmark.marker.id'], size,
                     prefix='landmark.marker')


def _check_visible(scenario, name, camera_matrix):
    pts = world_to_camera(camera_matrix, scenario.landmark)
    if np.any(pts[:, 2] <= 1e-3):
        raise ConfigError(f'parameter {name}: a landmark point is behind the camera (depth <= 0)')


def load_scenario(path=None, overrides=()):
    """Params file plus overrides to a validated :class:`Scenario`."""
    return build_scenario(load_params(path, overrides))
