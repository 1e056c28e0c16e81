"""The Jazzy main() of every vpc_ros node: init, build, spin, shut down cleanly."""

import faulthandler
import gc
import signal
import sys
import threading
import time

import rclpy
from rclpy.executors import ExternalShutdownException

from vpc_ros.core.scenario import ConfigError, parse_override, read_yaml_file

# s a RuntimeError from spin, or the KeyboardInterrupt of a SIGINT while the node is built, may
# precede the shutdown of the context by rclpy's signal handler thread
SHUTDOWN_WAIT = 2.0
SPIN_WAKE = 0.2       # s, longest wait of the spin between two checks of the context
# s (whole: an alarm) the process gets to end once stopped (its context shut down by SIGINT or
# SIGTERM, or the teardown begun); a node has hung for over 30 s there when all the processes
# of a run stopped at once, twice in our runs, out of reach of a Python thread (TeardownWatch)
TEARDOWN_GRACE = 10


class TeardownWatch:
    """Ends the process if it is still there ``TEARDOWN_GRACE`` s after the stop.

    The stop: the rclpy context shut down (SIGINT, SIGTERM) or stopping() (the teardown
    begins); a daemon thread polls the context (10 Hz) for the first.  A hang after the stop
    may hold the GIL (rclpy calls into the DDS teardown with it held) or come after Python's
    finalization (the middleware's static destructors), where no Python code runs, so the
    deadline is kept outside Python: at the grace faulthandler's C thread writes the stack of
    every thread to stderr ("Timeout (0:00:10)!"), one second later the kernel's SIGALRM
    (default action) ends the process: exit status -SIGALRM, "Alarm clock" in a shell.
    A process that ends in time is not affected.
    """

    def __init__(self, context=None):
        self._context = context or rclpy.get_default_context()
        self._armed, self._lock = False, threading.Lock()
        threading.Thread(target=self._watch, name='teardown_watch', daemon=True).start()

    def stopping(self):
        """The teardown begins: the deadline starts now unless the context's shutdown started it."""
        with self._lock:
            if not self._armed:
                self._armed = True
                faulthandler.dump_traceback_later(TEARDOWN_GRACE, file=sys.stderr)
                signal.alarm(TEARDOWN_GRACE + 1)

    def _watch(self):
        while self._context.ok() and not self._armed:
            time.sleep(0.1)
        self.stopping()


class SigintWhileSpinning:
    """SIGINT ends the spin through rclpy alone, without a KeyboardInterrupt.

    rclpy.init installs a C handler that shuts the context down (which ends the spin) and then
    calls the handler it found, Python's: by default that raises KeyboardInterrupt at whatever
    bytecode the main thread is running, inside the executor too, where it can leave an object
    half built (an rclpy Task whose ``__del__`` then prints a traceback).  Installed before
    rclpy.init, this handler raises only while nothing spins; ``restore()`` puts back the one
    it replaced.
    """

    def __init__(self):
        self.spinning = False
        self._previous = signal.signal(signal.SIGINT, self._on_sigint)

    def _on_sigint(self, signum, frame):
        if not self.spinning:
            raise KeyboardInterrupt

    def restore(self):
        signal.signal(signal.SIGINT, self._previous)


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
    sigint = SigintWhileSpinning()
    try:
        return _init_and_spin(node_class, args, sigint)
    except KeyboardInterrupt:               # SIGINT before the spin: a clean stop too
        # rclpy's own handler thread shuts the context down too: a shutdown racing it fails
        # ("rcl_shutdown already called"), so let it finish first
        await_signal_shutdown()
        rclpy.try_shutdown()
        return 0
    finally:
        sigint.restore()


def await_signal_shutdown():
    """Wait (at most SHUTDOWN_WAIT s) for the rclpy context to be shut down."""
    deadline = time.monotonic() + SHUTDOWN_WAIT
    while rclpy.ok() and time.monotonic() < deadline:
        time.sleep(0.01)


def freeze_startup_objects():
    """Collect the start-up garbage, then leave every object made so far out of later collections.

    The imports (numba, scipy, rclpy) and the node make objects that live as long as the
    process; a full collection would walk them all, in the middle of whatever callback it
    interrupts (a solve, an extraction).  gc.freeze() keeps them out of it.
    """
    gc.collect()
    gc.freeze()


def _spin(node):
    """rclpy.spin(node) with its waits bounded by SPIN_WAKE.

    A shutdown of the context that does not wake the executor still ends the spin: the signal
    handler thread's, at the C level, rarely does not (the node then waited until TeardownWatch
    ended it, exit status -SIGALRM).
    """
    executor = rclpy.get_global_executor()
    executor.add_node(node)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_WAKE)
    finally:
        executor.remove_node(node)


def _init_and_spin(node_class, args, sigint):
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
    freeze_startup_objects()
    watch = TeardownWatch()
    try:
        sigint.spinning = True
        _spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # SIGINT landing inside a message take surfaces as a RuntimeError from the C
        # layer, sometimes before the context reports its shutdown: once the signal has
        # shut it down (give it a moment), that is a clean stop
        await_signal_shutdown()
        if rclpy.ok():
            raise
    finally:
        watch.stopping()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
