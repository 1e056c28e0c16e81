"""Bag tools: recording over real DDS into real bags, reading them back, a run's tables from a bag, vpc_echo.

The nodes do not exist yet: a probe node publishes some of the project's message types
(reliable and best effort), and a run's bag is written directly, message by message,
from a headless closed-loop run, as the nodes will publish it.
"""

import json
import math
import os
import random
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest
import yaml

from vpc_ros.core.closed_loop import measure_features, run_closed_loop
from vpc_ros.core.metrics import summarise
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.bag_report import bag_to_tables, read_bag
from vpc_ros.tools.run import resolve_config, run_rows
from vpc_ros.tools.trajectory_file import PREDICTION_COLUMNS, columns, read_csv, trajectory_header

DOMAIN_ID = random.randint(100, 200)
N_MESSAGES = 20
PROBE_TOPICS = ('odom', 'camera/image_raw', 'features/ground_truth', 'clock')   # in the probe namespace


def ros_env():
    return {**os.environ, 'ROS_DOMAIN_ID': str(DOMAIN_ID), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def quaternion(yaw):
    from geometry_msgs.msg import Quaternion
    return Quaternion(z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def stamp(sec, nanosec=0):
    from builtin_interfaces.msg import Time
    return Time(sec=int(sec), nanosec=int(nanosec))


def make_odom(i):
    from nav_msgs.msg import Odometry
    msg = Odometry(child_frame_id='base_link')
    msg.header.stamp, msg.header.frame_id = stamp(i, 7 * i), 'odom'
    msg.pose.pose.position.x, msg.pose.pose.position.y = 0.1 * i, -0.2 * i
    msg.pose.pose.orientation = quaternion(0.01 * i)
    msg.pose.covariance = np.arange(36, dtype=float) * i
    msg.twist.twist.linear.x, msg.twist.twist.angular.z = 0.3, -0.05
    return msg


def make_image(i):
    from sensor_msgs.msg import Image
    width, height = 160, 120
    data = ((np.arange(width * height) + i) % 251).astype(np.uint8)
    msg = Image(height=height, width=width, encoding='mono8', step=width, data=data.tobytes())
    msg.header.stamp, msg.header.frame_id = stamp(i), 'camera_optical_frame'
    return msg


def make_features(i):
    from geometry_msgs.msg import Pose, PoseArray
    msg = PoseArray(poses=[Pose() for _ in range(4)])
    msg.header.stamp, msg.header.frame_id = stamp(i), 'camera_optical_frame'
    for j, pose in enumerate(msg.poses):
        pose.position.x, pose.position.y, pose.position.z = i + 0.25 * j, -12.5 * j, 4.0 + j
    return msg


def make_clock(i):
    from rosgraph_msgs.msg import Clock
    return Clock(clock=stamp(i, 500))


def make_joints(i):
    from sensor_msgs.msg import JointState
    msg = JointState(name=['pan_joint'], position=[0.01 * i], velocity=[0.1])
    msg.header.stamp = stamp(i)
    return msg


MAKERS = dict(zip(PROBE_TOPICS, (make_odom, make_image, make_features, make_clock)))


def message_id(msg):
    """The index i a probe message was made from."""
    return (msg.clock if hasattr(msg, 'clock') else msg.header.stamp).sec


def assert_same(sent, got, where=''):
    """An rclpy message and a deserialized one (rosbags or YAML dict) hold the same values."""
    for name in sent.get_fields_and_field_types():
        a = getattr(sent, name)
        b = got[name] if isinstance(got, dict) else getattr(got, name)
        if hasattr(a, 'get_fields_and_field_types'):
            assert_same(a, b, f'{where}.{name}')
        elif isinstance(a, list) and a and hasattr(a[0], 'get_fields_and_field_types'):
            assert len(a) == len(b), f'{where}.{name}'
            for x, y in zip(a, b):
                assert_same(x, y, f'{where}.{name}[]')
        elif isinstance(a, str):
            assert a == b, f'{where}.{name}'
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f'{where}.{name}')


@pytest.fixture(scope='module')
def ros():
    """An rclpy context on a test domain with a probe node publishing the project's message types."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        import rclpy
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, qos_profile_sensor_data

        context = rclpy.Context()
        rclpy.init(context=context, domain_id=DOMAIN_ID)
        namespace = f'/vpc_probe_{uuid.uuid4().hex[:12]}'
        node = Node('probe', namespace=namespace, context=context)
        types = {'odom': 'nav_msgs/msg/Odometry', 'camera/image_raw': 'sensor_msgs/msg/Image',
                 'features/ground_truth': 'geometry_msgs/msg/PoseArray', 'clock': 'rosgraph_msgs/msg/Clock'}
        pubs = {}
        for topic, maker in MAKERS.items():
            qos = qos_profile_sensor_data if topic in ('camera/image_raw', 'features/ground_truth') \
                else QoSProfile(depth=10)
            pubs[node.resolve_topic_name(topic)] = node.create_publisher(type(maker(0)), topic, qos)
        try:
            yield {'context': context, 'node': node, 'namespace': namespace, 'pubs': pubs,
                   'makers': {node.resolve_topic_name(t): m for t, m in MAKERS.items()},
                   'types': {node.resolve_topic_name(t): v for t, v in types.items()}}
        finally:
            node.destroy_node()
            rclpy.try_shutdown(context=context)


def wait_for(condition, timeout, what):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f'timed out waiting for {what}'
        time.sleep(0.01)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_recorder_records_every_message_into_a_ros2_bag(ros, tmp_path, storage):
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile

    from vpc_ros.tools.bag_recorder import BagRecorder

    context, probe = ros['context'], ros['node']
    recorder_node = Node('recorder', context=context)
    executor = MultiThreadedExecutor(num_threads=4, context=context)
    executor.add_node(recorder_node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    bag = tmp_path / 'bag'
    recorder = BagRecorder(recorder_node, bag, storage=storage)
    # a topic that appears after the recorder started: found by the periodic discovery
    late = probe.create_publisher(type(make_joints(0)), 'joint_states', QoSProfile(depth=10))
    pubs = {**ros['pubs'], probe.resolve_topic_name('joint_states'): late}
    makers = {**ros['makers'], probe.resolve_topic_name('joint_states'): make_joints}
    try:
        wait_for(lambda: all(recorder.matched_publishers(t) and p.get_subscription_count()
                             for t, p in pubs.items()), 20.0, 'the recorder to match every publisher')
        sent = {t: [] for t in pubs}
        for i in range(N_MESSAGES):
            for topic, pub in pubs.items():
                msg = makers[topic](i)
                pub.publish(msg)
                sent[topic].append(msg)
        wait_for(lambda: all(recorder.counts.get(t, 0) >= N_MESSAGES for t in pubs), 20.0,
                 f'{N_MESSAGES} messages per topic')
        for topic in pubs:                                # the newest taken, deserialized
            assert message_id(recorder.last_message(topic)) == N_MESSAGES - 1, topic
        assert recorder.last_message('no_such_topic') is None
        recorder.close()                                  # while the executor still spins
        counts = recorder.counts
        pubs[probe.resolve_topic_name('odom')].publish(make_odom(99))
        assert recorder.counts == counts                  # closed: nothing more written
    finally:
        recorder.close()
        probe.destroy_publisher(late)
        executor.shutdown()
        spinner.join(timeout=10)
        recorder_node.destroy_node()

    assert all(counts[t] == N_MESSAGES for t in pubs), counts       # nothing lost
    recorded = read_bag(bag)
    assert {t: len(m) for t, m in recorded.items()} == {t: n for t, n in counts.items() if n}
    for topic in pubs:
        got = [msg for _, msg in recorded[topic]]
        assert [message_id(m) for m in got] == list(range(N_MESSAGES)), topic     # in order
        for a, b in zip(sent[topic], got):
            assert_same(a, b, topic)
    stamps = [ts for msgs in recorded.values() for ts, _ in msgs]
    assert all(ts > 0 for ts in stamps)

    # metadata.yaml as `ros2 bag info` reads it (rosbag2 Jazzy, version 9)
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == storage
    assert info['relative_file_paths'] == [f for f in os.listdir(bag) if f != 'metadata.yaml']
    assert info['relative_file_paths'][0].endswith('.mcap' if storage == 'mcap' else '.db3')
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert {name: t['message_count'] for name, t in topics.items()} == counts
    assert info['message_count'] == sum(counts.values()) == info['files'][0]['message_count']
    assert info['starting_time']['nanoseconds_since_epoch'] == min(stamps)
    assert info['duration']['nanoseconds'] == max(stamps) - min(stamps)
    types = {**ros['types'], probe.resolve_topic_name('joint_states'): 'sensor_msgs/msg/JointState'}
    for topic, type_name in types.items():
        meta = topics[topic]['topic_metadata']
        assert meta['type'] == type_name and meta['serialization_format'] == 'cdr'
        hashes = {str(i.topic_type_hash) for i in probe.get_publishers_info_by_topic(topic)}
        assert hashes in ({meta['type_description_hash']}, set())        # the type hash ROS computes
        best_effort = topic.endswith(('image_raw', 'ground_truth'))
        assert [q['reliability'] for q in meta['offered_qos_profiles']] == \
            ['best_effort' if best_effort else 'reliable']


def test_recorder_listed_topic_with_reliable_then_best_effort_publishers(ros, tmp_path):
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, qos_profile_sensor_data

    from vpc_ros.tools.bag_recorder import BagRecorder

    context, probe = ros['context'], ros['node']
    recorder_node = Node('recorder_listed', context=context)
    executor = MultiThreadedExecutor(context=context)
    executor.add_node(recorder_node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    topic = f'{ros["namespace"]}/features'
    reliable = probe.create_publisher(type(make_features(0)), topic, QoSProfile(depth=10))
    best_effort = None
    try:
        with BagRecorder(recorder_node, tmp_path / 'bag', topics=[topic]) as recorder:
            wait_for(lambda: recorder.matched_publishers(topic) == 1, 20.0, 'the reliable publisher')
            # a reliable reader cannot match this one: the recorder subscribes again, best effort
            best_effort = probe.create_publisher(type(make_features(0)), topic, qos_profile_sensor_data)
            wait_for(lambda: recorder.matched_publishers(topic) == 2 and best_effort.get_subscription_count(),
                     20.0, 'the recorder to match both publishers')
            for i in range(N_MESSAGES):
                reliable.publish(make_features(i))
                best_effort.publish(make_features(100 + i))
            wait_for(lambda: recorder.counts[topic] >= 2 * N_MESSAGES, 20.0, 'both publishers\' messages')
        assert recorder.counts == {topic: 2 * N_MESSAGES}          # the listed topic only
    finally:
        for pub in (reliable, best_effort):
            if pub is not None:
                probe.destroy_publisher(pub)
        executor.shutdown()
        spinner.join(timeout=10)
        recorder_node.destroy_node()
    ids = sorted(message_id(m) for _, m in read_bag(tmp_path / 'bag')[topic])
    assert ids == [*range(N_MESSAGES), *range(100, 100 + N_MESSAGES)]


def write_run_bag(path, scenario, run, stamped=False, pan_topic='pan_velocity', with_status=True,
                  refusals=False):
    """The bag the nodes would record for a run, written directly with rosbags.

    Every message of step k is received at t_k (a recorder on simulated time);
    step 3 is published twice (a lockstep repeat).  ``refusals``: before each
    odd step's answer, a status of a refused joint_states message stamped t_k,
    which the controller publishes without a command.
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Pose, PoseArray, PoseStamped, Twist, TwistStamped
    from nav_msgs.msg import Odometry, Path
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray

    from rosbags.serde import SerdeError

    typestore = get_typestore(Stores.ROS2_JAZZY)
    dt_ns = round(scenario.delta_t * 1e9)

    def wire_bytes(msg, type_name):
        """CDR of a message as it travels: rclpy's serialize_message may append up to 8 spare bytes."""
        data = serialize_message(msg)
        while True:
            try:
                typestore.deserialize_cdr(data, type_name)
                return data
            except SerdeError:
                data = data[:-4]

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}

        def write(topic, msg, t_ns):
            cls = type(msg)
            type_name = f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, type_name, typestore=typestore)
            writer.write(conns[topic], t_ns, wire_bytes(msg, type_name))

        def publish_state(k, state):
            t = k * dt_ns
            odom = Odometry(child_frame_id='base_link')
            odom.header.stamp, odom.header.frame_id = stamp(*divmod(t, 10**9)), 'odom'
            odom.pose.pose.position.x, odom.pose.pose.position.y = float(state[0]), float(state[1])
            odom.pose.pose.orientation = quaternion(state[2])
            write('/odom', odom, t)
            joints = JointState(name=['pan_joint'], position=[float(state[3])], velocity=[0.0])
            joints.header.stamp = odom.header.stamp
            write('/joint_states', joints, t)
            features, depth = measure_features(scenario, state)
            truth = PoseArray(poses=[Pose() for _ in features])
            truth.header.stamp, truth.header.frame_id = odom.header.stamp, 'camera_optical_frame'
            for pose, (x, y), z in zip(truth.poses, features, depth):
                pose.position.x, pose.position.y, pose.position.z = float(x), float(y), float(z)
            write('/features/ground_truth', truth, t)
            return odom.header.stamp

        for rec in run.steps:
            t, r = rec.k * dt_ns, rec.result
            header_stamp = publish_state(rec.k, rec.state)
            if rec.k == 3:
                publish_state(rec.k, rec.state)
            v, w, wp = (float(q) for q in r.command)
            twist = Twist()
            twist.linear.x, twist.angular.z = v, w
            if stamped:
                twist = TwistStamped(twist=twist)
                twist.header.stamp = header_stamp
            write('/cmd_vel', twist, t)
            write(f'/{pan_topic}', Float64(data=wp) if pan_topic == 'pan_velocity'
                  else Float64MultiArray(data=[wp]), t)
            if refusals and rec.k % 2:
                refused = DiagnosticStatus(level=DiagnosticStatus.WARN, name='vpc_controller',
                                           message='joint_states refused: NaN position',
                                           values=[KeyValue(key='stamp', value=repr(t / 1e9)),
                                                   KeyValue(key='mode', value='refused'),
                                                   KeyValue(key='cost', value='1e9')])
                array = DiagnosticArray(status=[refused])
                array.header.stamp = header_stamp
                write('/vpc/status', array, t)
            if with_status:
                values = {'stamp': repr(t / 1e9), 'cost': repr(r.cost),
                          'terminal_error': repr(r.terminal_error),
                          'terminal_feasible': '' if r.terminal_feasible is None
                          else str(bool(r.terminal_feasible)).lower(),
                          'iterations': str(r.iterations), 'solve_time_ms': repr(r.solve_time_ms),
                          'feature_error': repr(rec.feature_error), 'obstacles_seen': str(rec.obstacles_seen),
                          'occultation_violation': repr(r.occultation_violation),
                          'obstacle_violation': repr(r.obstacle_violation)}
                status = DiagnosticStatus(level=DiagnosticStatus.OK, name='vpc_controller', message=r.status,
                                          values=[KeyValue(key=k, value=v) for k, v in values.items()])
                array = DiagnosticArray(status=[status])
                array.header.stamp = header_stamp
                write('/vpc/status', array, t)
            path_msg = Path()
            path_msg.header.stamp, path_msg.header.frame_id = header_stamp, 'base_link'
            for x, y, theta in r.prediction.camera_pose:
                pose = PoseStamped()
                pose.header = path_msg.header
                pose.pose.position.x, pose.pose.position.y = float(x), float(y)
                pose.pose.position.z = scenario.mounting.height
                pose.pose.orientation = quaternion(theta)
                path_msg.poses.append(pose)
            write('/vpc/predicted_path', path_msg, t)
        publish_state(len(run.steps), run.final_state)


@pytest.fixture(scope='module')
def omega08_run():
    scenario = load_scenario(resolve_config('omega08'))
    return scenario, run_closed_loop(scenario, max_steps=10)


def reference_tables(scenario, run):
    rows, preds = run_rows(run)
    return (columns(trajectory_header(len(scenario.landmark)), rows), columns(PREDICTION_COLUMNS, preds))


@pytest.mark.parametrize('stamped, pan_topic, with_status, refusals', [
    (False, 'pan_velocity', True, False),
    (True, 'pan_controller/commands', True, False),
    (False, 'pan_velocity', False, False),          # no status: commands matched by bag order
    (False, 'pan_velocity', True, True),            # statuses without a command are left out
])
def test_bag_to_tables_reproduces_vpc_run(omega08_run, tmp_path, stamped, pan_topic, with_status, refusals):
    scenario, run = omega08_run
    bag = tmp_path / 'run'
    write_run_bag(bag, scenario, run, stamped, pan_topic, with_status, refusals)
    table, predictions = bag_to_tables(bag, scenario)
    ref, ref_predictions = reference_tables(scenario, run)
    assert len(table['k']) == len(run.steps) + 1 == 11
    measured = ['time', 'k', 'x_r', 'y_r', 'theta_r', 'theta_p', 'v', 'omega_r', 'omega_p',
                *[f'{a}{j}' for j in range(1, 5) for a in 'XY'], 'feature_error']
    for name in measured:
        np.testing.assert_allclose(table[name], ref[name], rtol=0, atol=1e-9, equal_nan=True, err_msg=name)
    for name in ('k', 'p', 'x_c', 'y_c', 'theta_c'):
        np.testing.assert_allclose(predictions[name], ref_predictions[name], rtol=0, atol=1e-9, err_msg=name)
    assert np.all(np.isnan(predictions['x_r'])) and np.all(np.isnan(predictions['y_r']))
    if with_status:
        assert list(table['status']) == list(ref['status'])
        for name in ('cost', 'terminal_error', 'terminal_feasible', 'occultation_violation',
                     'obstacle_violation', 'obstacles_seen', 'iterations', 'solve_time_ms'):
            np.testing.assert_array_equal(table[name], ref[name], err_msg=name)
        assert summarise(scenario, table) == summarise(scenario, ref)
    else:
        assert np.all(np.isnan(table['cost']))


def test_bag_table_stops_where_vpc_run_would(omega08_run, tmp_path):
    scenario, run = omega08_run
    errors = [rec.feature_error for rec in run.steps]
    threshold = 0.5 * (errors[2] + errors[3])          # reached at step 3, as vpc_run would stop
    converging = load_scenario(resolve_config('omega08'), [f'run.convergence_threshold:={threshold!r}'])
    bag = tmp_path / 'run'
    write_run_bag(bag, scenario, run)
    table, predictions = bag_to_tables(bag, converging)
    assert list(table['k']) == [0, 1, 2, 3] and list(table['status'][-1:]) == ['final']
    assert np.isnan(table['v'][-1]) and set(predictions['k']) == {0, 1, 2}
    assert summarise(converging, table)['converged']
    limited = load_scenario(resolve_config('omega08'), ['run.max_steps:=4'])
    table, _ = bag_to_tables(bag, limited)              # vpc_run --max-steps 4 stops there too
    assert list(table['k']) == [0, 1, 2, 3, 4] and np.isnan(table['v'][-1])
    assert summarise(limited, table)['steps'] == 4


def test_vpc_plot_writes_the_vpc_run_record(omega08_run, tmp_path, capsys):
    from vpc_ros.tools.plot_bag import main

    scenario, run = omega08_run
    bag = tmp_path / 'run'
    write_run_bag(bag, scenario, run)
    out = tmp_path / 'report'
    assert main([str(bag), 'omega08', '--out', str(out)]) == 0
    ref, ref_predictions = reference_tables(scenario, run)
    summary = json.loads((out / 'summary.json').read_text())
    assert summary == json.loads(json.dumps(summarise(scenario, ref)))
    table = read_csv(out / 'trajectory.csv')
    assert list(table) == trajectory_header(4) and len(table['k']) == 11
    np.testing.assert_allclose(table['x_r'], ref['x_r'], atol=1e-9)
    assert list(read_csv(out / 'predictions.csv')) == list(PREDICTION_COLUMNS)
    for fig in ('top_view', 'image_plane', 'inputs'):
        assert (out / f'{fig}.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    capsys.readouterr()

    assert main([str(tmp_path / 'no_such_bag'), 'omega08', '--out', str(tmp_path / 'x')]) == 2
    err = capsys.readouterr().err
    assert 'no_such_bag' in err and err.count('\n') == 1
    assert main([str(bag), 'no_such_config', '--out', str(tmp_path / 'x')]) == 2
    err = capsys.readouterr().err
    assert 'neither a file nor a shipped scenario' in err and err.count('\n') == 1
    (tmp_path / 'not_a_bag').mkdir()
    assert main([str(tmp_path / 'not_a_bag'), 'omega08', '--out', str(tmp_path / 'x')]) == 2
    assert capsys.readouterr().err.count('\n') == 1
    assert not (tmp_path / 'x').exists()


def run_echo(ros, topic, *args, timeout=60.0):
    """vpc_echo in a subprocess while the probe publishes ``topic``; returns the finished process."""
    proc = subprocess.Popen([sys.executable, '-m', 'vpc_ros.tools.echo', topic, *args], env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    full = ros['node'].resolve_topic_name(topic)
    deadline, i = time.monotonic() + timeout, 0
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            if full in ros['pubs']:
                ros['pubs'][full].publish(ros['makers'][full](i))
                i += 1
            time.sleep(0.05)                    # publishing rate
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err


def test_echo_prints_a_message_as_yaml(ros):
    code, out, err = run_echo(ros, f'{ros["namespace"]}/odom', '--once')
    assert code == 0, err
    assert out.endswith('---\n')
    docs = [d for d in yaml.safe_load_all(out) if d]
    assert len(docs) == 1
    assert_same(make_odom(docs[0]['header']['stamp']['sec']), docs[0])
    assert '  covariance: [0.0, ' in out                   # numbers on one line


def test_echo_abbreviates_byte_arrays_with_sensor_qos(ros):
    code, out, err = run_echo(ros, f'{ros["namespace"]}/camera/image_raw', '--count', '2', '--qos', 'sensor')
    assert code == 0, err
    docs = [d for d in yaml.safe_load_all(out) if d]
    assert len(docs) == 2
    assert docs[0]['data'] == '<sequence type: uint8, length: 19200>'
    assert (docs[0]['height'], docs[0]['width'], docs[0]['encoding']) == (120, 160, 'mono8')
    assert docs[0]['header']['frame_id'] == 'camera_optical_frame'


def test_echo_unknown_topic_exits_2(ros):
    code, out, err = run_echo(ros, f'/vpc_no_such_topic_{uuid.uuid4().hex[:8]}', '--wait', '1')
    assert code == 2 and out == ''
    assert 'not found' in err and err.count('\n') == 1
