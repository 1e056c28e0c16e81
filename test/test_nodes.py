"""Node unit tests: each node with a probe node in one executor, over real DDS.

The probe publishes the node's inputs and waits (spinning, no fixed sleeps)
for its outputs; expected values come from the core, computed independently.
"""


import numpy as np
from builtin_interfaces.msg import Time
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray, Twist
from nav_msgs.msg import Odometry, Path as PathMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from visualization_msgs.msg import MarkerArray

from ros_probe import CONFIG, Probe
from vpc_ros.core.closed_loop import make_controller, measure_features, sense_obstacles
from vpc_ros.core.scenario import load_scenario
from vpc_ros.nodes.messages import PAN_JOINT, features_message, to_time, yaw_quaternion
from vpc_ros.nodes.qos import RELIABLE
from vpc_ros.nodes.obstacle_sensor import ObstacleSensorNode, circles_from_message, obstacles_message
from vpc_ros.nodes.vpc_controller import VPCControllerNode



def test_obstacle_sensor_reports_circles_in_range_in_the_robot_frame(ros):
    ros('--params-file', CONFIG / 'omega09.yaml',           # 1 m range, two circles:
        '-p', 'obstacles.circles:=[1.5, -1.0, 0.2, 2.9, -0.35, 0.2]')
    node = ObstacleSensorNode()
    probe = Probe(node)
    probe.listen(MarkerArray, 'obstacles')
    pub = probe.node.create_publisher(Odometry, 'odom', 10)
    probe.wait_matched(pub)
    odom = Odometry()
    odom.header.stamp = to_time(2.5)
    odom.pose.pose.position.x, odom.pose.pose.position.y = 1.0, -1.2
    q = odom.pose.pose.orientation
    q.x, q.y, q.z, q.w = yaw_quaternion(np.pi / 2)
    pub.publish(odom)
    probe.spin_until(lambda: probe.inbox['obstacles'])
    msg = probe.inbox['obstacles'][0]
    # circle 0 at (1.5, -1.0), r 0.2: 0.34 m from its edge, in range; circle 1 is 2.1 m away.
    # Robot heading +90 deg: world offset (0.5, 0.2) is (0.2, -0.5) in base_link.
    np.testing.assert_allclose(circles_from_message(msg), [[0.2, -0.5, 0.2]], atol=1e-12)
    assert all(m.header.stamp == odom.header.stamp for m in msg.markers)
    assert all(m.header.frame_id == 'base_link' for m in msg.markers)
    node.destroy_node()


def test_obstacle_sensor_refuses_odometry_it_cannot_use(ros):
    ros('--params-file', CONFIG / 'omega09.yaml', '-p', 'obstacles.circles:=[1.5, -1.0, 0.2]')
    node = ObstacleSensorNode()
    probe = Probe(node)
    probe.listen(MarkerArray, 'obstacles')
    pub = probe.node.create_publisher(Odometry, 'odom', 10)
    probe.wait_matched(pub)

    def odom(t, x=1.0, quaternion=(0.0, 0.0, 0.0, 1.0), sec=None):
        msg = Odometry()
        msg.header.stamp = to_time(t) if sec is None else Time(sec=sec)
        msg.pose.pose.position.x, msg.pose.pose.position.y = x, -1.2
        q = msg.pose.pose.orientation
        q.x, q.y, q.z, q.w = quaternion
        return msg
    for bad in (odom(1.0, x=float('nan')), odom(1.5, quaternion=(0.0, 0.0, 0.0, 0.0)),
                odom(2.0, quaternion=(0.0, 0.0, float('inf'), 1.0)), odom(0.0, sec=-3)):
        pub.publish(bad)
    good = odom(2.5)
    pub.publish(good)
    probe.spin_until(lambda: probe.inbox['obstacles'])
    # nothing was published for the bad ones (not even an empty set): only the good one's answer
    assert [m.markers[0].header.stamp for m in probe.inbox['obstacles']] == [good.header.stamp]
    assert node.refused == 4
    # heading 0: world offset (0.5, 0.2) of the circle is (0.5, 0.2) in base_link
    np.testing.assert_allclose(circles_from_message(probe.inbox['obstacles'][0]), [[0.5, 0.2, 0.2]],
                               atol=1e-12)
    node.destroy_node()


def _controller_inputs(scenario, stamp):
    state = scenario.initial_state
    features, depth = measure_features(scenario, state)
    seen = sense_obstacles(scenario.obstacles, scenario.sensor_range, state)
    joint = JointState(name=[PAN_JOINT], position=[float(state[3])], velocity=[0.0])
    joint.header.stamp = stamp
    return features, depth, seen, joint


def test_controller_publishes_the_core_solution(ros):
    ros('--params-file', CONFIG / 'omega08.yaml', '-p', 'controller.use_ground_truth:=true')
    scenario = load_scenario(CONFIG / 'omega08.yaml')
    node = VPCControllerNode()
    probe = Probe(node)
    for msg_type, topic in ((Twist, 'cmd_vel'), (Float64, 'pan_velocity'),
                            (DiagnosticArray, 'vpc/status'), (PathMsg, 'vpc/predicted_path')):
        probe.listen(msg_type, topic)
    pub_f = probe.node.create_publisher(PoseArray, 'features/ground_truth', RELIABLE)
    pub_j = probe.node.create_publisher(JointState, 'joint_states', 10)
    pub_o = probe.node.create_publisher(MarkerArray, 'obstacles', 10)
    for pub in (pub_f, pub_j, pub_o):
        probe.wait_matched(pub)
    stamp = to_time(0.0)
    features, depth, seen, joint = _controller_inputs(scenario, stamp)
    pub_j.publish(joint)
    pub_o.publish(obstacles_message(seen, range(len(seen)), stamp))
    pub_f.publish(features_message(features, depth, stamp))
    probe.spin_until(lambda: probe.inbox['cmd_vel'] and probe.inbox['pan_velocity']
                     and probe.inbox['vpc/status'] and probe.inbox['vpc/predicted_path'])
    expected = make_controller(scenario).solve(features, depth, scenario.initial_state[3], seen)
    assert expected.mode == 'vpc', expected.status
    cmd, pan = probe.inbox['cmd_vel'][0], probe.inbox['pan_velocity'][0]
    np.testing.assert_allclose([cmd.linear.x, cmd.angular.z, pan.data], expected.command, atol=1e-9)
    status = probe.inbox['vpc/status'][0].status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert float(values['stamp']) == 0.0 and int(values['iterations']) == expected.iterations
    assert status.level == DiagnosticStatus.OK and values['mode'] == 'vpc'
    assert status.message == expected.status
    assert abs(float(values['cost']) - expected.cost) <= 1e-6 * expected.cost
    path = probe.inbox['vpc/predicted_path'][0]
    assert len(path.poses) == scenario.settings.prediction_horizon
    np.testing.assert_allclose([path.poses[-1].pose.position.x, path.poses[-1].pose.position.y],
                               expected.prediction.camera_pose[-1, :2], atol=1e-9)
    node.destroy_node()


def test_controller_stops_on_a_wrong_feature_count(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'controller.use_ground_truth:=true')
    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = VPCControllerNode()
    probe = Probe(node)
    probe.listen(Twist, 'cmd_vel')
    probe.listen(DiagnosticArray, 'vpc/status')
    pub_f = probe.node.create_publisher(PoseArray, 'features/ground_truth', RELIABLE)
    pub_j = probe.node.create_publisher(JointState, 'joint_states', 10)
    for pub in (pub_f, pub_j):
        probe.wait_matched(pub)
    stamp = to_time(0.5)
    features, depth, _, joint = _controller_inputs(scenario, stamp)
    pub_j.publish(joint)
    pub_f.publish(features_message(features[:3], depth[:3], stamp))
    probe.spin_until(lambda: probe.inbox['cmd_vel'] and probe.inbox['vpc/status'])
    cmd = probe.inbox['cmd_vel'][0]
    assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
    status = probe.inbox['vpc/status'][0].status[0]
    assert status.level == DiagnosticStatus.ERROR
    assert 'got 3 features, expected 4' in status.message
    node.destroy_node()


def test_controller_stops_when_features_go_stale_and_resumes(ros):
    ros('--params-file', CONFIG / 'omega03.yaml', '-p', 'controller.use_ground_truth:=true',
        '-p', 'use_sim_time:=true', '-p', 'controller.feature_timeout:=1.0')
    from rosgraph_msgs.msg import Clock

    scenario = load_scenario(CONFIG / 'omega03.yaml')
    node = VPCControllerNode()
    probe = Probe(node)
    probe.listen(Twist, 'cmd_vel')
    probe.listen(DiagnosticArray, 'vpc/status')
    pub_c = probe.node.create_publisher(Clock, '/clock', 10)
    pub_f = probe.node.create_publisher(PoseArray, 'features/ground_truth', RELIABLE)
    pub_j = probe.node.create_publisher(JointState, 'joint_states', 10)
    for pub in (pub_c, pub_f, pub_j):
        probe.wait_matched(pub)

    def send(t):
        stamp = to_time(t)
        pub_c.publish(Clock(clock=stamp))
        features, depth, _, joint = _controller_inputs(scenario, stamp)
        pub_j.publish(joint)
        pub_f.publish(features_message(features, depth, stamp))

    def statuses():
        return [s.status[0] for s in probe.inbox['vpc/status']]

    send(10.0)
    probe.spin_until(lambda: statuses())
    assert statuses()[0].level != DiagnosticStatus.ERROR and probe.inbox['cmd_vel'][0].linear.x > 0
    # simulated time runs on without features: beyond the timeout the controller stops
    pub_c.publish(Clock(clock=to_time(11.5)))
    probe.spin_until(lambda: any('features older than 1.0 s' in s.message for s in statuses()))
    assert probe.inbox['cmd_vel'][-1].linear.x == 0.0 and probe.inbox['cmd_vel'][-1].angular.z == 0.0
    # good data again: it solves again
    count = len(statuses())
    send(12.0)
    probe.spin_until(lambda: any(s.level != DiagnosticStatus.ERROR for s in statuses()[count:]))
    assert probe.inbox['cmd_vel'][-1].linear.x > 0
    node.destroy_node()


def test_a_runtime_error_from_spin_during_the_signal_shutdown_is_a_clean_stop(monkeypatch):
    """rclpy raises RuntimeError from a message take when SIGINT lands in it, sometimes just
    before the context reports the shutdown: run_node waits for it and exits 0; a RuntimeError
    without a shutdown still propagates."""
    import threading

    import rclpy

    from vpc_ros.nodes import node_main

    class Quiet(rclpy.node.Node):
        NAME = 'quiet'

        def __init__(self):
            super().__init__('quiet_node')

    def spin_then_fail(node):
        threading.Timer(0.2, rclpy.try_shutdown).start()      # the signal handler, a bit later
        raise RuntimeError('Unable to convert call argument')

    monkeypatch.setattr(node_main, '_spin', spin_then_fail)
    assert node_main.run_node(Quiet, []) == 0

    def spin_fail(node):
        raise RuntimeError('a real error')

    monkeypatch.setattr(node_main, '_spin', spin_fail)
    monkeypatch.setattr(node_main, 'SHUTDOWN_WAIT', 0.3)
    with pytest.raises(RuntimeError, match='a real error'):
        node_main.run_node(Quiet, [])


def test_sigint_while_the_node_is_built_leaves_the_shutdown_to_rclpy(monkeypatch):
    """The KeyboardInterrupt of a SIGINT while the node is built can precede the shutdown of the
    context by rclpy's signal handler thread; run_node waits for it (shutting the context down
    itself would race it: "rcl_shutdown already called") and exits 0."""
    import threading

    import rclpy

    from vpc_ros.nodes import node_main

    still_ok = []

    def signal_thread():
        still_ok.append(rclpy.ok())
        rclpy.try_shutdown()

    class Interrupted(rclpy.node.Node):
        NAME = 'interrupted'

        def __init__(self):
            super().__init__('interrupted_node')
            threading.Timer(0.2, signal_thread).start()     # the signal handler, a bit later
            raise KeyboardInterrupt

    assert node_main.run_node(Interrupted, []) == 0
    assert still_ok == [True]           # the handler thread found the context up: nobody raced it
    assert not rclpy.ok()


UNWOKEN_NODE = """
import sys, threading
from rclpy.node import Node
from vpc_ros.nodes import node_main

class Quiet(Node):
    NAME = 'quiet'

    def __init__(self):
        super().__init__('quiet_node')
        context = self.context           # shut down at the C level: no callback wakes the executor
        threading.Timer(0.3, lambda: context._Context__context.shutdown()).start()

sys.exit(node_main.run_node(Quiet, []))
"""


def test_a_shutdown_that_does_not_wake_the_executor_still_ends_the_spin():
    """The context shut down at the C level, without rclpy's shutdown callbacks (nothing wakes
    the executor: how a node once hung after SIGINT until the teardown watch ended it, exit
    -SIGALRM): the node exits 0 within a few SPIN_WAKE, long before the watch's grace."""
    import subprocess
    import sys
    import time

    from vpc_ros.nodes import node_main
    started = time.monotonic()
    result = subprocess.run([sys.executable, '-c', UNWOKEN_NODE], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert time.monotonic() - started < node_main.TEARDOWN_GRACE


SIGINT_NODE = """
import sys, time
from rclpy.node import Node
from vpc_ros.nodes import node_main

def say(word):
    print(word, flush=True)

class Busy(Node):
    NAME = 'busy'

    def __init__(self):
        super().__init__('busy_node')
        if sys.argv[1] == 'building':
            say('building')
            time.sleep(30)
        self.create_timer(0.01, self.work)

    def work(self):
        say('working')
        end = time.monotonic() + 1.0
        while time.monotonic() < end:       # Python bytecode all along: where a signal lands
            pass
        say('finished')

sys.exit(node_main.run_node(Busy, []))
"""


@pytest.mark.parametrize('when', ('building', 'working'))
def test_sigint_stops_the_node_without_interrupting_its_code(when):
    """SIGINT while the node spins ends the spin through rclpy's shutdown once the running
    callback returns (no KeyboardInterrupt raised inside it or inside the executor); before the
    spin (the node still being built) it is a clean stop too: exit 0, no traceback either way."""
    import signal
    import subprocess
    import sys
    import time
    proc = subprocess.Popen([sys.executable, '-c', SIGINT_NODE, when], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == when
        proc.send_signal(signal.SIGINT)
        sent = time.monotonic()
        out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert 'Traceback' not in err, err
    assert time.monotonic() - sent < 5.0
    if when == 'working':
        assert out.split() == ['finished'], out     # the callback ran to its end, no other began


STUCK_TEARDOWN = """
import atexit, ctypes, sys, time
from rclpy.node import Node
from vpc_ros.nodes import node_main

HANG = 60                                    # s, far beyond the grace
with_gil = ctypes.PyDLL(None).sleep          # libc sleep(), the GIL held: no Python thread runs

class Stuck(Node):
    NAME = 'stuck'

    def __init__(self):
        super().__init__('stuck_node')

    def destroy_node(self):
        if sys.argv[1] in ('clean', 'error'):
            time.sleep(HANG)                 # a DDS teardown that hangs
        if sys.argv[1] == 'gil':
            with_gil(HANG)                   # ... in C, the GIL held
        super().destroy_node()

def spin(node):
    if sys.argv[1] == 'error':
        raise RuntimeError('a real error')   # not a shutdown: the teardown (hanging) comes first
    if sys.argv[1] == 'in_spin':
        node.context.try_shutdown()          # the signal's shutdown, then spin never returns
        time.sleep(HANG)

if sys.argv[1] == 'at_exit':
    atexit.register(with_gil, HANG)          # a hang in the interpreter's finalization
node_main._spin = spin
node_main.TEARDOWN_GRACE, node_main.SHUTDOWN_WAIT = 1, 0.1
sys.exit(node_main.run_node(Stuck, []))
"""


@pytest.mark.parametrize('stop, where', (('clean', 'destroy_node'), ('error', 'destroy_node'),
                                         ('gil', 'destroy_node'), ('in_spin', 'spin'),
                                         ('at_exit', None)))
def test_a_hanging_shutdown_ends_the_node_after_the_grace(stop, where):
    """A node whose shutdown hangs (spin not returning after the context's shutdown, the teardown
    in destroy_node, with or without the GIL, or the interpreter's finalization) writes every
    thread's stack after node_main.TEARDOWN_GRACE and ends by SIGALRM a second later."""
    import signal
    import subprocess
    import sys
    import time
    started = time.monotonic()
    result = subprocess.run([sys.executable, '-c', STUCK_TEARDOWN, stop], capture_output=True,
                            text=True, timeout=60)
    assert time.monotonic() - started < 30.0
    assert result.returncode == -signal.SIGALRM, result.stderr
    assert 'Timeout (0:00:01)!' in result.stderr, result.stderr
    if where is not None:
        assert f' in {where}\n' in result.stderr, result.stderr     # the hang's place, in its stack


def test_a_node_that_stops_in_time_is_not_cut_short():
    """The deadline armed at the stop does not outlive a prompt exit: exit 0, no stack dump."""
    import subprocess
    import sys
    code = STUCK_TEARDOWN.replace('HANG = 60', 'HANG = 0')
    result = subprocess.run([sys.executable, '-c', code, 'clean'], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert 'Timeout' not in result.stderr, result.stderr


def test_run_node_leaves_the_start_up_objects_out_of_later_collections(monkeypatch):
    """Once the node is built, run_node collects and freezes what start-up made: a later full
    collection walks only what the node makes while it runs."""
    import gc

    import rclpy

    from vpc_ros.nodes import node_main

    seen = {}

    class Quiet(rclpy.node.Node):
        NAME = 'quiet'

        def __init__(self):
            super().__init__('quiet_node')
            self.made = [object() for _ in range(1000)]      # start-up objects of the node's own

    def spin(node):
        seen['frozen'] = gc.get_freeze_count()
        seen['tracked'] = len(gc.get_objects())
        seen['made'] = any(o is node.made for o in gc.get_objects())
        rclpy.try_shutdown()

    monkeypatch.setattr(node_main, '_spin', spin)
    try:
        assert node_main.run_node(Quiet, []) == 0
    finally:
        gc.unfreeze()
    assert seen['frozen'] > 10 * seen['tracked'], seen
    assert not seen['made']                            # the node's own list is frozen too
