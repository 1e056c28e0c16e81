"""The Jazzy main() of every vpc_ros node: init, build, spin, shut down cleanly."""

import sys

import rclpy
from rclpy.executors import ExternalShutdownException

from vpc_ros.core.scenario import ConfigError


def run_node(node_class, args=None):
    """Build ``node_class()`` and spin it; returns the exit code (2 on a bad configuration)."""
    try:
        rclpy.init(args=args)
    except RuntimeError as exc:             # rcl could not parse --ros-args (e.g. a params file)
        reason = str(exc).splitlines()[0].split(', at ')[0]
        print(f'{node_class.NAME}: error: {reason}', file=sys.stderr)
        return 2
    try:
        node = node_class()
    except ConfigError as exc:
        print(f'{node_class.NAME}: error: {exc}', file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # SIGINT landing inside a message take surfaces as a RuntimeError from the C
        # layer; once the context is shut down by the signal, that is a clean stop
        if rclpy.ok():
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
