"""Smoke tests: the ROS 2 middleware works and the package is laid out for ROS."""

import configparser
from importlib import metadata
import os
from pathlib import Path
import sys
import time
import uuid
import xml.etree.ElementTree as ET

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = ('simulator', 'feature_extractor', 'obstacle_sensor', 'vpc_controller', 'fault_injector',
               'vpc_demo', 'vpc_echo', 'vpc_plot', 'vpc_run', 'vpc_table1')


@pytest.fixture
def ros_context(monkeypatch):
    """Yield an initialised rclpy context of our own, shut down afterwards."""
    if not os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE'):
        # Keep DDS discovery on loopback.
        monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


def test_publish_to_self_over_dds(ros_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import String

    # A unique topic, so that concurrent runs on this machine cannot interfere.
    tag = uuid.uuid4().hex
    topic = f'vpc_smoke_{tag}'
    received = []

    node = Node('vpc_smoke', context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    try:
        executor.add_node(node)
        node.create_subscription(
            String, topic, lambda msg: received.append(msg.data), 10)
        publisher = node.create_publisher(String, topic, 10)

        deadline = time.monotonic() + 10.0
        while not received and time.monotonic() < deadline:
            publisher.publish(String(data=tag))
            executor.spin_once(timeout_sec=0.05)
        assert received, 'no std_msgs/String received on own topic within 10 s'
        assert received[0] == tag
        assert node.count_publishers(topic) == 1
        assert node.count_subscribers(topic) == 1
    finally:
        executor.shutdown()
        node.destroy_node()


def test_image_roundtrip_with_installed_numpy():
    """sensor_msgs/Image <-> numpy works with the pinned numpy (2.x)."""
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import Image

    rgb = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    msg = Image(height=4, width=5, encoding='rgb8', step=15, data=rgb.tobytes())
    back = deserialize_message(serialize_message(msg), Image)
    decoded = np.frombuffer(back.data, dtype=np.uint8).reshape(
        back.height, back.width, 3)
    np.testing.assert_array_equal(decoded, rgb)


def test_package_xml_is_format3_vpc_ros():
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert root.tag == 'package'
    assert root.get('format') == '3'
    assert root.findtext('name') == 'vpc_ros'
    assert root.findtext('export/build_type') == 'ament_python'


def test_package_xml_declares_what_the_code_imports_and_the_tests_use():
    """Every ROS package imported under vpc_ros/ is an exec_depend; test_depends are what test/ uses."""
    import re

    root = ET.parse(ROOT / 'package.xml').getroot()
    imported = set()
    for path in (ROOT / 'vpc_ros').rglob('*.py'):
        imported |= set(re.findall(r'^\s*(?:from|import) (\w+(?:_msgs|_interfaces)|rclpy)\b',
                                   path.read_text(encoding='utf-8'), re.MULTILINE))
    assert imported and imported <= {e.text for e in root.findall('exec_depend')}
    used = set()
    for path in (ROOT / 'test').rglob('*.py'):
        used |= set(re.findall(r'^\s*(?:from|import) (\w+)', path.read_text(encoding='utf-8'), re.MULTILINE))
    for dep in root.findall('test_depend'):
        assert dep.text.removeprefix('python3-') in used, f'test_depend {dep.text} is used by no test'


def test_setup_cfg_puts_scripts_in_lib_vpc_ros():
    cfg = configparser.ConfigParser(interpolation=None)
    cfg.read(ROOT / 'setup.cfg')
    assert cfg.get('develop', 'script_dir') == '$base/lib/vpc_ros'
    assert cfg.get('install', 'install_scripts') == '$base/lib/vpc_ros'
    assert (ROOT / 'resource' / 'vpc_ros').is_file()


def test_console_scripts_installed_in_venv_bin():
    """The venv install exposes the executables by name in <prefix>/bin."""
    scripts = {
        ep.name: ep.value
        for ep in metadata.distribution('vpc_ros').entry_points
        if ep.group == 'console_scripts'
    }
    assert scripts == {
        'simulator': 'vpc_ros.nodes.simulator:main',
        'feature_extractor': 'vpc_ros.nodes.feature_extractor:main',
        'obstacle_sensor': 'vpc_ros.nodes.obstacle_sensor:main',
        'vpc_controller': 'vpc_ros.nodes.vpc_controller:main',
        'fault_injector': 'vpc_ros.nodes.fault_injector:main',
        'vpc_demo': 'vpc_ros.tools.demo:main',
        'vpc_echo': 'vpc_ros.tools.echo:main',
        'vpc_plot': 'vpc_ros.tools.plot_bag:main',
        'vpc_run': 'vpc_ros.tools.run:main',
        'vpc_table1': 'vpc_ros.tools.table1:main',
    }
    bindir = Path(sys.prefix) / 'bin'
    for name in EXECUTABLES:
        path = bindir / name
        assert path.is_file() and os.access(path, os.X_OK), path
