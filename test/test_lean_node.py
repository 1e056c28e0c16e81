"""LeanNode: one event handler per subscription, none per publisher, the QoS warning kept."""

import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from vpc_ros.nodes.lean_node import LeanNode


class Recorder:
    """A logger that keeps the warnings."""

    def __init__(self):
        self.warnings = []

    def warning(self, message, **kwargs):
        self.warnings.append(message)


class RecordingNode(LeanNode):
    def __init__(self, name, recorder):
        self.recorder = recorder
        super().__init__(name)

    def get_logger(self):
        return self.recorder


def entities(node):
    """Two subscriptions and two publishers on the node; its waitables (event handlers) after."""
    for i in range(2):
        node.create_subscription(Float64, f'in{i}', lambda m: None, 10)
        node.create_publisher(Float64, f'out{i}', 10)
    return len(list(node.waitables))


def test_lean_node_has_one_event_handler_per_subscription(ros):
    ros()
    plain, lean = Node('plain_node'), LeanNode('lean_node')
    try:
        before = len(list(lean.waitables))       # its own /parameter_events publisher: none
        assert before == 0
        assert entities(lean) == 2
        assert entities(plain) > 2 + len(list(Node('another').waitables))   # rclpy's defaults: more
    finally:
        plain.destroy_node()
        lean.destroy_node()


def test_incompatible_qos_is_still_reported(ros):
    """A reliable subscription meeting a best-effort publisher warns with rclpy's words."""
    ros()
    recorder = Recorder()
    node = RecordingNode('lean_listener', recorder)
    talker = rclpy.create_node('best_effort_talker')
    node.create_subscription(Float64, 'qos_topic', lambda m: None,
                             QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    talker.create_publisher(Float64, 'qos_topic',
                            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    executor = rclpy.executors.SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + 10.0
    try:
        while not recorder.warnings and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
        talker.destroy_node()
        node.destroy_node()
    assert recorder.warnings, 'no incompatible-QoS warning within 10 s'
    assert recorder.warnings[0] == ("New publisher discovered on topic 'qos_topic', offering "
                                    'incompatible QoS. No messages will be received from it. '
                                    'Last incompatible policy: RELIABILITY')
