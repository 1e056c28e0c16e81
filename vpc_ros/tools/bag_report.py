"""The record of a run of the nodes, from a rosbag2 bag: vpc_run's tables, summary and figures.

:func:`bag_to_tables` rebuilds trajectory.csv and predictions.csv (same columns, see
:mod:`vpc_ros.tools.trajectory_file`) from the topics of the README ("ROS 2 interface"):

- step k is a stamp t_k of ``odom`` (the first message of each stamp; lockstep may
  publish a step again): x_r, y_r (m, world ``odom`` frame), theta_r (rad, from the
  quaternion, unwrapped and taken nearest to the scenario's start); theta_p and theta_t
  are the ``pan_joint`` and ``tilt_joint`` positions of ``joint_states`` at t_k (theta_t:
  ``robot.tilt_angle`` when no tilt joint is published); X, Y (px) are the positions of
  ``features/ground_truth`` at t_k, else of ``features``.
- the input of step k: the controller publishes ``cmd_vel`` (Twist or TwistStamped),
  ``pan_velocity`` (or ``pan_controller/commands``), with a tilt input ``tilt_velocity``
  (or the second entry of ``pan_controller/commands``; omega_t is 0 without one), and
  ``vpc/status`` once per solve on
  reliable topics, so when the three counts agree the i-th of each belong together and
  the status key ``stamp`` gives t_k (the first answer to a stamp is the one applied); the
  statuses of refused messages and incompatible QoS (modes NO_COMMAND_MODES) publish no
  command and are left out.
  Otherwise the input of step k is the first command after the step-k odometry and
  before step k+1's, in bag order (receive time, then write order).
- cost, terminal_error, terminal_feasible, iterations, solve_time_ms, obstacles_seen,
  violations and status (the DiagnosticStatus message) come from ``vpc/status`` at t_k.
- predictions: the ``vpc/predicted_path`` stamped t_k (camera poses p = 1..Np in
  ``base_link`` at k) moved to the world with the step-k pose; x_c, y_c (m), theta_c
  (rad). The Path holds no base positions: x_r, y_r of predictions are empty (NaN).

The table ends, like vpc_run's, with the last state and no input: at the first step whose
feature error is below ``run.convergence_threshold`` or after ``run.max_steps`` steps
(vpc_run stops there; ``stop_at_convergence=False`` keeps going), else at the last
odometry of the bag.
"""

import bisect
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, TypesysError, get_typestore

from vpc_ros.core.kinematics import robot_to_world
from vpc_ros.core.metrics import summarise
from vpc_ros.nodes.messages import PAN_JOINT, TILT_JOINT, quaternion_yaw, stamp_key
from vpc_ros.tools.trajectory_file import (INPUTS, PREDICTION_COLUMNS, columns, input_values,
                                           trajectory_header, write_csv)

TOPICS = {'odom': 'odom', 'joints': 'joint_states', 'truth': 'features/ground_truth', 'features': 'features',
          'cmd': 'cmd_vel', 'pan': 'pan_velocity', 'pan_array': 'pan_controller/commands',
          'tilt': 'tilt_velocity',
          'status': 'vpc/status', 'path': 'vpc/predicted_path'}
STATUS_NAME = 'vpc_controller'
NO_COMMAND_MODES = ('refused', 'qos')   # vpc/status modes that publish no command
_FEASIBLE = {'true': 1, '1': 1, 'false': 0, '0': 0}


class BagError(ValueError):
    """A bag that cannot be read or holds no run; the message is one line."""


def _bag_dir(path):
    path = Path(path)
    if path.is_file() and (path.parent / 'metadata.yaml').is_file():
        return path.parent                     # the storage file inside a bag folder
    if not path.exists():
        raise BagError(f'bag {path} does not exist')
    return path


def read_messages(path, topics=None):
    """[(topic, receive time ns, message)] of a bag in bag order; ``topics``: names to keep."""
    path = _bag_dir(path)
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            conns = [c for c in reader.connections if topics is None or c.topic in topics]
            if not conns:
                return []
            return [(c.topic, ts, reader.deserialize(raw, c.msgtype))
                    for c, ts, raw in reader.messages(connections=conns)]
    except (AnyReaderError, OSError, SerdeError, TypesysError, ValueError) as exc:
        line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BagError(f'cannot read bag {path}: {line}') from None


def read_bag(path, topics=None):
    """{topic: [(receive time ns, message)]} of a bag (rosbags messages), each in bag order."""
    out = defaultdict(list)
    for topic, ts, msg in read_messages(path, topics):
        out[topic].append((ts, msg))
    return dict(out)


def heading(q):
    """Heading (rad) of the viewing axis of an orientation: its x axis, or z for an optical frame (x down)."""
    x, y, z, w = q.x, q.y, q.z, q.w
    if abs(2.0 * (x * z - w * y)) > 0.5:                       # x axis mostly vertical: optical frame
        return math.atan2(2.0 * (y * z - w * x), 2.0 * (x * z + w * y))
    return quaternion_yaw(q)


def _topic(namespace, name):
    return '/' + '/'.join(p for p in (namespace.strip('/'), name) if p)


def _status(msg):
    """(stamp ns or None, {key: value}, message) of the controller's DiagnosticStatus."""
    if not msg.status:
        return None, {}, ''
    st = next((s for s in msg.status if STATUS_NAME in s.name), msg.status[0])
    values = {kv.key: kv.value for kv in st.values}
    try:
        stamp = round(float(values['stamp']) * 1e9)
    except (KeyError, ValueError):
        stamp = stamp_key(msg.header.stamp)
    return stamp, values, st.message


def _number(values, key, kind=float):
    try:
        return kind(float(values[key]))
    except (KeyError, ValueError, TypeError, OverflowError):
        return ''


def _tail(status):
    """trajectory.csv columns cost .. status (after feature_error) from a status, '' where unknown."""
    if status is None:
        return [''] * 9
    values, message = status
    return [_number(values, 'cost'), _number(values, 'terminal_error'),
            _FEASIBLE.get(str(values.get('terminal_feasible', '')).strip().lower(), ''),
            _number(values, 'occultation_violation'), _number(values, 'obstacle_violation'),
            _number(values, 'obstacles_seen', int), _number(values, 'iterations', int),
            _number(values, 'solve_time_ms'), message]


def _first_between(items, lo, hi):
    """The value of the first (position, value) of ``items`` with lo < position < hi, or None."""
    i = bisect.bisect_right(items, lo, key=lambda item: item[0])
    return items[i][1] if i < len(items) and items[i][0] < hi else None


def _inputs(steps, cmds, pans, statuses):
    """{stamp ns: (v, omega_r, omega_p(, omega_t))}; steps: [(stamp, bag position)] sorted by stamp.

    pans: [(bag position, omega_p or (omega_p, omega_t))], one per pan (and tilt) command.

    The controller publishes one command pair and one status per solve, on reliable
    topics, so the i-th of each belong together (a recording that stops mid-solve
    leaves the last ones unpaired).  Without statuses: the first command after the
    step's odometry, in bag order.
    """
    if statuses:
        answers = {}
        for (_, stamp, _), (_, c), (_, p) in zip(statuses, cmds, pans):
            answers.setdefault(stamp, (*c, *np.atleast_1d(p)))
        return answers
    answers = {}
    for j, (stamp, pos) in enumerate(steps):
        nxt = steps[j + 1][1] if j + 1 < len(steps) else math.inf
        c, p = _first_between(cmds, pos, nxt), _first_between(pans, pos, nxt)
        if c is not None:
            answers[stamp] = (*c, *(np.atleast_1d(p) if p is not None else [math.nan]))
    return answers


def bag_rows(bag_path, scenario, namespace='', stop_at_convergence=True):
    """trajectory.csv and predictions.csv rows of a bag, as :func:`vpc_ros.tools.run.run_rows`."""
    names = {key: _topic(namespace, name) for key, name in TOPICS.items()}
    by_topic = defaultdict(list)
    for pos, (topic, _, msg) in enumerate(read_messages(bag_path, set(names.values()))):
        by_topic[topic].append((pos, msg))
    odom = {}
    for pos, m in by_topic[names['odom']]:
        odom.setdefault(stamp_key(m.header.stamp), (pos, m.pose.pose))
    if not odom:
        raise BagError(f'no {names["odom"]} messages in bag {bag_path}')
    joint_angles = {PAN_JOINT: {}, TILT_JOINT: {}}
    for _, m in by_topic[names['joints']]:
        for joint, angles in joint_angles.items():
            if joint in list(m.name) and len(m.position) == len(m.name):
                angles.setdefault(stamp_key(m.header.stamp), float(m.position[list(m.name).index(joint)]))
    features = {}
    for key in ('truth', 'features'):
        for _, m in by_topic[names[key]]:
            features.setdefault(stamp_key(m.header.stamp),
                                np.array([[p.position.x, p.position.y] for p in m.poses], dtype=float))
    cmds = [(pos, (float(getattr(m, 'twist', m).linear.x), float(getattr(m, 'twist', m).angular.z)))
            for pos, m in by_topic[names['cmd']]]
    pans = [(pos, float(m.data)) for pos, m in by_topic[names['pan']]]
    if scenario.tilt_is_input and pans:                  # the i-th pan and tilt commands together
        tilts = [float(m.data) for _, m in by_topic[names['tilt']]]
        pans = [(pos, (p, t)) for (pos, p), t in zip(pans, tilts)]
    pans = pans or [(pos, tuple(float(v) for v in m.data) if scenario.tilt_is_input else float(m.data[0]))
                    for pos, m in by_topic[names['pan_array']] if len(m.data)]
    # statuses answering a feature set: a refused message or an incompatible QoS comes without a command
    statuses = [(pos, *_status(m)) for pos, m in by_topic[names['status']]]
    statuses = [s for s in statuses if s[2].get('mode') not in NO_COMMAND_MODES]
    status_at = {}
    for _, stamp, values, message in statuses:
        status_at.setdefault(stamp, (values, message))
    statuses = [(pos, stamp, values) for pos, stamp, values, _ in statuses]

    stamps = sorted(odom)
    inputs = _inputs([(s, odom[s][0]) for s in stamps], cmds, pans, statuses)
    paths = {}
    path_msgs = by_topic[names['path']]
    for i, (_, m) in enumerate(path_msgs):
        stamp = stamp_key(m.header.stamp)
        if stamp not in odom and len(path_msgs) == len(statuses):
            stamp = statuses[i][1]
        paths.setdefault(stamp, m)

    n_points, dt = len(scenario.landmark), scenario.delta_t
    desired = scenario.desired_features()
    theta = np.unwrap([quaternion_yaw(odom[s][1].orientation) for s in stamps])
    theta += 2.0 * np.pi * np.round((scenario.initial_state[2] - theta[0]) / (2.0 * np.pi))
    threshold, max_steps = scenario.params['run.convergence_threshold'], scenario.params['run.max_steps']
    rows, preds = [], []
    for j, stamp in enumerate(stamps):
        t = stamp / 1e9
        k = int(round(t / dt))
        pose = odom[stamp][1]
        state = [float(pose.position.x), float(pose.position.y), float(theta[j]),
                 joint_angles[PAN_JOINT].get(stamp, math.nan),
                 joint_angles[TILT_JOINT].get(stamp, scenario.initial_state[4])]
        s = features.get(stamp, np.full((n_points, 2), np.nan))
        error = float(np.linalg.norm(s - desired)) if s.shape == desired.shape else math.nan
        if j == len(stamps) - 1 or (stop_at_convergence and (error < threshold or j == max_steps)):
            rows.append([t, k, *state, *[''] * len(INPUTS), *s.reshape(-1), error, *[''] * 8, 'final'])
            break
        q = inputs.get(stamp)
        rows.append([t, k, *state, *(input_values(q) if q else [''] * len(INPUTS)), *s.reshape(-1), error,
                     *_tail(status_at.get(stamp))])
        if q and stamp in paths:
            preds.extend(_prediction_rows(k, state, paths[stamp], scenario.settings.prediction_horizon))
    return rows, preds


def _prediction_rows(k, state, path, horizon):
    """predictions.csv rows of a Path of camera poses in base_link at step k."""
    poses = [p.pose for p in path.poses]
    if len(poses) == horizon + 1:
        poses = poses[1:]                     # the current camera pose came first
    theta_c = np.unwrap([heading(p.orientation) for p in poses]) + state[2] if poses else []
    world = robot_to_world(state, [[p.position.x, p.position.y] for p in poses]).reshape(-1, 2)
    return [[k, p + 1, '', '', float(x), float(y), float(th)]
            for p, ((x, y), th) in enumerate(zip(world, theta_c))]


def bag_to_tables(bag_path, scenario, namespace='', stop_at_convergence=True):
    """(trajectory table, predictions) as column dicts in vpc_run's format (see the module doc)."""
    rows, preds = bag_rows(bag_path, scenario, namespace, stop_at_convergence)
    return (columns(trajectory_header(len(scenario.landmark)), rows), columns(PREDICTION_COLUMNS, preds))


def write_report(bag_path, scenario, out_dir, title='', namespace=''):
    """Write summary.json, trajectory.csv, predictions.csv and the figures of a bag; returns the summary."""
    from vpc_ros.tools.figures import write_figures

    rows, preds = bag_rows(bag_path, scenario, namespace)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    header = trajectory_header(len(scenario.landmark))
    write_csv(out / 'trajectory.csv', header, rows)
    write_csv(out / 'predictions.csv', PREDICTION_COLUMNS, preds)
    table, predictions = columns(header, rows), columns(PREDICTION_COLUMNS, preds)
    summary = summarise(scenario, table)
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n', encoding='utf-8')
    write_figures(scenario, table, predictions, out, title)
    return summary
