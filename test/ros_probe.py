"""A probe node spun with a node under test, for the node tests (not a test module)."""

import os
import random
import time
from pathlib import Path

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor

from vpc_ros.tools.dds_setup import claim_domain

os.environ.setdefault('ROS_DOMAIN_ID', str(claim_domain()))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
CONFIG = Path(__file__).resolve().parents[1] / 'config'


@pytest.fixture
def ros():
    """rclpy initialised with the given --ros-args; yields a starter, shuts down after."""
    def start(*ros_args):
        rclpy.init(args=['--ros-args', *map(str, ros_args)])
    yield start
    rclpy.try_shutdown()


class Probe:
    """A node collecting messages per topic, spun with the node under test."""

    def __init__(self, node_under_test):
        self.node = rclpy.create_node(f'probe_{random.randrange(1 << 30)}')
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(node_under_test)
        self.executor.add_node(self.node)
        self.inbox = {}

    def listen(self, msg_type, topic, qos=10):
        self.inbox[topic] = []
        self.node.create_subscription(msg_type, topic, self.inbox[topic].append, qos)

    def spin_until(self, condition, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, 'timed out waiting for the node'
            self.executor.spin_once(timeout_sec=0.05)

    def spin_for(self, seconds):
        """Spin both nodes for ``seconds`` (s), whatever arrives."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)

    def wait_matched(self, publisher, timeout=10.0):
        self.spin_until(lambda: publisher.get_subscription_count() > 0, timeout)


