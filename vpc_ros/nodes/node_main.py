"""The Jazzy main() of every vpc_ros node: init, build, spin, shut down cleanly."""

import os
import sys
import threading
import time

import rclpy
from rclpy.executors import ExternalShutdownException

from vpc_ros.core.scenario import ConfigError, parse_override, read_yaml_file

SHUTDOWN_WAIT = 2.0   # s a RuntimeError from spin may precede the signal's shutdown of the context
# s the node and its DDS participant get to tear down once spinning has ended; Fast DDS has
# taken over 10 s (and once over 30 s) when all the processes of a run stopped at once
TEARDOWN_GRACE = 10.0


def exit_if_teardown_hangs(name, code):
    """A started daemon timer that ends the process with ``code`` after TEARDOWN_GRACE, saying why.

    Cancel it when the teardown has finished.
    """
    grace = TEARDOWN_GRACE

    def expire():
        print(f'{name}: the DDS teardown did not finish within {grace:g} s of the stop; '
              f'exiting without it', file=sys.stderr, flush=True)
        os._exit(code)
    timer = threading.Timer(grace, expire)
    timer.daemon = True
    timer.start()
    return timer


def check_ros_args(args):
    """ConfigError (one line) for a bad ``--params-file`` or ``-p`` after ``--ros-args``.

    Bad: a file that cannot be read or is not YAML, an override that is not
    ``name:=value`` with a YAML value.  rcl reports these too, but on two lines;
    the structure of a params file stays rcl's to judge (nested namespaces).
    """
    args = list(sys.argv if args is None else args)
    ros = False
    for flag, value in zip(args, args[1:] + [None]):
        if flag == '--ros-args':
            ros = True
        elif flag == '--':
            ros = False
        elif ros and value is not None and flag == '--params-file':
            read_yaml_file(value)
        elif ros and value is not None and flag in ('-p', '--param'):
            parse_override(value)


def run_node(node_class, args=None):
    """Build ``node_class()`` and spin it; returns the exit code (2 on a bad configuration)."""
    try:
        check_ros_args(args)
    except ConfigError as exc:
        print(f'{node_class.NAME}: error: {exc}', file=sys.stderr)
        return 2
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
    clean = False
    try:
        rclpy.spin(node)
        clean = True
    except (KeyboardInterrupt, ExternalShutdownException):
        clean = True
    except RuntimeError:
        # SIGINT landing inside a message take surfaces as a RuntimeError from the C
        # layer, sometimes before the context reports its shutdown: once the signal has
        # shut it down (give it a moment), that is a clean stop
        deadline = time.monotonic() + SHUTDOWN_WAIT
        while rclpy.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
        if rclpy.ok():
            raise
        clean = True
    finally:
        timer = exit_if_teardown_hangs(node_class.NAME, 0 if clean else 1)
        node.destroy_node()
        rclpy.try_shutdown()
        timer.cancel()
    return 0
