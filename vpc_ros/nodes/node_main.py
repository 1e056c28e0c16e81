"""The Jazzy main() of every vpc_ros node: init, build, spin, shut down cleanly."""

import os
import sys
import threading
import time

import rclpy
from rclpy.executors import ExternalShutdownException

from vpc_ros.core.scenario import ConfigError, parse_override, read_yaml_file

SHUTDOWN_WAIT = 2.0   # s a RuntimeError from spin may precede the signal's shutdown of the context
# s the process gets to end once stopped (its context shut down by SIGINT, or the teardown
# begun); a node has once hung for over 30 s there when all the processes of a run stopped at once
TEARDOWN_GRACE = 10.0


class TeardownWatch:
    """Ends the process ``TEARDOWN_GRACE`` s after the stop unless done() comes first.

    The stop: the rclpy context shut down (SIGINT) or stopping() (the teardown begins).  A
    daemon thread polls the context (10 Hz) so that a hang anywhere after the stop, in spin's
    return or in the DDS teardown, ends with one line on stderr and exit code ``code``.
    """

    def __init__(self, name, context=None):
        self.name, self.code = name, 0
        self._context = context or rclpy.get_default_context()
        self._stopping, self._done = threading.Event(), threading.Event()
        threading.Thread(target=self._watch, name='teardown_watch', daemon=True).start()

    def stopping(self):
        self._stopping.set()

    def done(self):
        self._done.set()

    def _watch(self):
        while self._context.ok() and not self._stopping.wait(0.1):
            pass
        if self._done.wait(TEARDOWN_GRACE):
            return
        print(f'{self.name}: the shutdown (spin, DDS teardown) did not finish within '
              f'{TEARDOWN_GRACE:g} s of the stop; exiting without it', file=sys.stderr, flush=True)
        os._exit(self.code)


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
    watch = TeardownWatch(node_class.NAME)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # SIGINT landing inside a message take surfaces as a RuntimeError from the C
        # layer, sometimes before the context reports its shutdown: once the signal has
        # shut it down (give it a moment), that is a clean stop
        deadline = time.monotonic() + SHUTDOWN_WAIT
        while rclpy.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
        if rclpy.ok():
            watch.code = 1
            raise
    finally:
        watch.stopping()
        try:
            node.destroy_node()
            rclpy.try_shutdown()
        finally:
            watch.done()              # also when the teardown raises: that propagates as it is
    return 0
