"""vpc_demo: the whole system over DDS, as a launch file would bring it up.

    vpc_demo [CONFIG] [--out DIR] [--timeout S] [--domain-id N] [--ground-truth]
             [--faults FILE] [--kill-controller STEP [--restart-after S]]

Starts simulator, obstacle_sensor, feature_extractor and vpc_controller as
separate processes on an isolated ROS_DOMAIN_ID (discovery kept on
localhost), records every topic to DIR/bag (rosbag2, readable by `ros2 bag
info` / `ros2 bag play`), stops when the measured feature error falls below
`run.convergence_threshold`, after `run.max_steps` steps or at the timeout,
stops every process cleanly, and writes DIR/summary.json, trajectory.csv,
predictions.csv and the figures computed from the bag, DIR/logs/<node>.log and
DIR/nodes.json (the exit code of every node process).
Exit 0 when the run finished (see summary.json), 1 if a node died, 2 on a bad
configuration.

Faults: when a `fault_injector.*` parameter asks for a fault (CONFIG, the extra
params file --faults, -p), the fault_injector node runs between the feature
extractor (remapped to publish features/raw) and the controller.
--kill-controller STEP kills vpc_controller (SIGKILL) once the simulator has
published step STEP and starts it again --restart-after seconds later.  In
lockstep a step left unanswered (a dropped message, the controller down) is
published again after `simulator.lockstep_timeout`.
"""

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpc_ros.core.faults import FaultSettings
from vpc_ros.core.scenario import (ConfigError, build_scenario, check_type, load_params, parse_override,
                                   read_params_file)
from vpc_ros.tools.dds_setup import claim_domain, shm_warning, with_transport_profile
from vpc_ros.tools.run import config_dirs, resolve_config

NODES = ('simulator', 'obstacle_sensor', 'feature_extractor', 'fault_injector', 'vpc_controller')
# The nodes that read their clock (the controller's feature timeout) run on the simulator's
# /clock (use_sim_time); the others stamp what they publish with the stamps of what they
# read, so they need no clock, and without use_sim_time they do not wake for every /clock
# message (CPU each step, in the milliseconds the pipeline works: README, Performance).
CLOCK_READERS = ('vpc_controller',)
# The exit status of a node whose shutdown hung and was ended by its own deadline
# (vpc_ros.nodes.node_main.TeardownWatch); at the end of a run nothing of the run is lost.
CUT_SHORT = -signal.SIGALRM
# The exit statuses of a node stopped by SIGINT: 0, -SIGINT (the signal came before rclpy's
# handler), CUT_SHORT.
STOPPED = (0, -signal.SIGINT, CUT_SHORT)


def bringup_overrides(params):
    """The -p overrides the bring-up adds before the user's: lockstep needs reliable streams.

    In lockstep every message of a step must arrive (the run is deterministic and equals
    vpc_run): the controller's and the feature extractor's subscriptions are reliable, and a
    feature set waits for the step's joint_states and obstacles as long as the simulator
    waits for its answer (its node clock, simulated time, stands still meanwhile).
    """
    if params['simulator.mode'] != 'lockstep':
        return []
    return ['controller.feature_qos:=reliable', 'feature_extractor.image_qos:=reliable',
            'obstacle_sensor.scan_qos:=reliable',
            f"controller.input_wait:={float(params['simulator.lockstep_timeout'])}"]


def load_demo_scenario(config, faults=None, overrides=()):
    """The scenario of CONFIG, then the params file ``faults`` (if any), then the -p overrides."""
    params = load_params(config)
    given = read_params_file(faults) if faults else {}
    given.update(dict(parse_override(o) for o in overrides))
    for name, value in given.items():
        params[name] = check_type(name, value)
    return build_scenario(params)


def start_nodes(names, config, overrides, logs, env, ground_truth, faults=None, injector=False,
                append=False):
    """Start the node processes ``names``; returns {name: Popen}.

    faults: an extra params file for every node; injector: the fault injector runs, so the
    feature extractor publishes features/raw; append: add to the nodes' logs (a restart).
    """
    procs = {}
    extra = [a for o in overrides for a in ('-p', o)]
    files = [str(config)] + ([str(faults)] if faults else [])
    for name in names:
        args = [sys.executable, '-m', f'vpc_ros.nodes.{name}', '--ros-args',
                *[a for f in files for a in ('--params-file', f)], *extra]
        if name in CLOCK_READERS:
            args += ['-p', 'use_sim_time:=true']
        if ground_truth and name == 'vpc_controller':
            args += ['-p', 'controller.use_ground_truth:=true']
        if injector and name == 'feature_extractor':
            args += ['-r', 'features:=features/raw']
        log = open(logs / f'{name}.log', 'a' if append else 'w', encoding='utf-8')   # noqa: SIM115
        if append:
            log.write(f'--- vpc_demo: {name} restarted ---\n')
            log.flush()
        procs[name] = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()                               # the child has its own descriptor
    return procs


def stop_nodes(procs, grace=30.0):
    """SIGINT every process, then wait; kill what is left after ``grace`` seconds.

    A node normally exits within a second and always within node_main.TEARDOWN_GRACE + 1 s
    (exit status CUT_SHORT); the kill is the last resort for a process that is not a node.
    """
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + grace
    for proc in procs.values():
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return {name: proc.returncode for name, proc in procs.items()}


def interface_topics(scenario, injector=False):
    """{topic: (type, QoS)} of the README's ROS 2 interface, recorded from the first message."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from vpc_ros.nodes.qos import named_qos, stream_qos

    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    stream = stream_qos(scenario.params)
    extracted = named_qos(scenario.params['feature_extractor.image_qos'])
    twist = 'geometry_msgs/msg/TwistStamped' if scenario.params['enable_stamped_cmd_vel'] \
        else 'geometry_msgs/msg/Twist'
    topics = {
        '/clock': ('rosgraph_msgs/msg/Clock', reliable),
        'odom': ('nav_msgs/msg/Odometry', reliable),
        'joint_states': ('sensor_msgs/msg/JointState', reliable),
        'camera/image_raw': ('sensor_msgs/msg/Image', stream),
        'camera/depth/image_raw': ('sensor_msgs/msg/Image', stream),
        'camera/camera_info': ('sensor_msgs/msg/CameraInfo', stream),
        'features/ground_truth': ('geometry_msgs/msg/PoseArray', stream),
        'features': ('geometry_msgs/msg/PoseArray', extracted),
        'feature_extractor/status': ('diagnostic_msgs/msg/DiagnosticArray', reliable),
        'obstacles': ('visualization_msgs/msg/MarkerArray', reliable),
        'cmd_vel': (twist, reliable),
        'pan_velocity': ('std_msgs/msg/Float64', reliable),
        'vpc/predicted_path': ('nav_msgs/msg/Path', reliable),
        'vpc/status': ('diagnostic_msgs/msg/DiagnosticArray', reliable),
        'simulator/status': ('diagnostic_msgs/msg/DiagnosticArray', reliable),
    }
    topics['scan'] = ('sensor_msgs/msg/LaserScan', stream)
    if not scenario.params['simulator.publish_depth']:
        del topics['camera/depth/image_raw']
    if scenario.params['obstacle_sensor.source'] == 'scan':
        topics['obstacle_sensor/status'] = ('diagnostic_msgs/msg/DiagnosticArray', reliable)
    if scenario.tilt_is_input:
        topics['tilt_velocity'] = ('std_msgs/msg/Float64', reliable)
    if injector:
        topics['features/raw'] = ('geometry_msgs/msg/PoseArray', extracted)
        topics['fault_injector/status'] = ('diagnostic_msgs/msg/DiagnosticArray', reliable)
    return topics


@dataclass
class Restart:
    """Kill vpc_controller (SIGKILL) once step ``kill_step`` is published; start it ``after`` s later."""

    kill_step: int
    after: float
    killed_at_step: int = None
    restarted_at_step: int = None


def monitor(scenario, bag_path, launch, timeout, ground_truth, injector=False, restart=None):
    """Record a run: start recording, ``launch(names, append=False)`` the nodes, stop at the end.

    The run ends at convergence, the step limit, a dead node (but the controller killed
    by ``restart``, a :class:`Restart`) or the timeout.  Returns (reason, recorder,
    [(node, exit code)] in start order).
    """
    import rclpy
    from geometry_msgs.msg import PoseArray
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data

    from vpc_ros.nodes.messages import features_from_message, to_seconds
    from vpc_ros.tools.bag_recorder import BagRecorder

    rclpy.init()
    node = rclpy.create_node('vpc_demo_monitor')
    # the recorder must keep up with every topic: spin in a thread of its own, all callbacks
    # taken as they come, while this thread watches the run
    executor = MultiThreadedExecutor(num_threads=2)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, name='recorder', daemon=True)
    recorder = BagRecorder(node, bag_path, declared=interface_topics(scenario, injector))
    spinner.start()
    s_star = scenario.desired_features()
    dt = scenario.delta_t
    latest = [None]                       # (step, feature error px), replaced atomically
    published = [0]                       # steps published, repeats included

    def on_truth(msg):
        feats, _ = features_from_message(msg)
        latest[0] = (int(round(to_seconds(msg.header.stamp) / dt)),
                     float(np.linalg.norm(feats - s_star)))
        published[0] += 1

    node.create_subscription(PoseArray, 'features/ground_truth', on_truth, qos_profile_sensor_data)
    p = scenario.params
    # Nothing may be missed: the nodes start after the recorder subscribed, and the
    # simulator (which drives the run) only once the recorder matched the others.
    names = [n for n in NODES[1:] if (n != 'feature_extractor' or not ground_truth)
             and (n != 'fault_injector' or injector)]
    procs = launch(names)
    started_order = list(procs.items())
    outputs = _node_outputs(scenario, ground_truth, injector)
    deadline = time.monotonic() + 60.0
    while not all(recorder.matched_publishers(t) for t in outputs) and time.monotonic() < deadline:
        time.sleep(0.02)
    procs.update(launch(['simulator']))
    started_order.append(('simulator', procs['simulator']))
    tty = sys.stderr.isatty()
    try:
        reason, shown = _watch(procs, started_order, latest, p, timeout, launch, restart, tty)
        _catch_up(recorder, shown, published[0], dt)
    finally:
        stop_nodes(procs)
        recorder.close()
        executor.shutdown()
        spinner.join(timeout=5.0)
        node.destroy_node()
        rclpy.try_shutdown()
        if tty:
            print(file=sys.stderr)
    for _, proc in started_order:
        proc.wait()                               # the killed controller: reaped
    return reason, recorder, [(name, proc.returncode) for name, proc in started_order]


def _node_outputs(scenario, ground_truth, injector):
    """The topics the recorder must have matched before the simulator starts the run."""
    outputs = ['cmd_vel', 'pan_velocity', 'vpc/status', 'vpc/predicted_path', 'obstacles']
    if scenario.tilt_is_input:
        outputs.append('tilt_velocity')
    if not ground_truth:
        outputs += ['features', 'feature_extractor/status']
    if scenario.params['obstacle_sensor.source'] == 'scan':
        outputs.append('obstacle_sensor/status')
    if injector:
        outputs += ['features/raw', 'fault_injector/status']
    return outputs


def _watch(procs, started_order, latest, p, timeout, launch, restart, tty):
    """Watch a started run until it ends: (reason, the last step shown).

    latest: [(step, feature error px) or None], set by the ground-truth subscription; the
    controller is killed and restarted as ``restart`` asks (its new process appended to
    started_order).
    """
    started = time.monotonic()
    reason, shown, killed_wall = 'timeout', -1, None
    while time.monotonic() - started < timeout:
        time.sleep(0.02)
        dead = [n for n, proc in procs.items() if proc.poll() is not None]
        if dead:
            return f'node(s) {", ".join(dead)} exited', shown
        if latest[0] is not None and latest[0][0] != shown:
            shown, error = latest[0]
            if tty or shown % 10 == 0:
                print(f'{chr(13) if tty else ""}step {shown:4d}  error {error:8.2f} px',
                      end='' if tty else '\n', file=sys.stderr, flush=True)
            if error < p['run.convergence_threshold']:
                return 'converged', shown
            if shown >= p['run.max_steps']:
                return 'step limit', shown
        if restart and restart.killed_at_step is None and shown >= restart.kill_step:
            procs.pop('vpc_controller').kill()
            restart.killed_at_step, killed_wall = shown, time.monotonic()
            print(f'vpc_demo: vpc_controller killed (SIGKILL) at step {shown}', file=sys.stderr)
        if killed_wall is not None and time.monotonic() - killed_wall >= restart.after:
            procs.update(launch(['vpc_controller'], append=True))
            started_order.append(('vpc_controller', procs['vpc_controller']))
            restart.restarted_at_step, killed_wall = shown, None
            print(f'vpc_demo: vpc_controller restarted at step {shown}', file=sys.stderr)
    return reason, shown


def _catch_up(recorder, shown, published, dt, wait=5.0):
    """Let the bag catch up with what the monitor saw (at most ``wait`` s).

    Steps 0..shown of the simulator's topics (a step published again counts again:
    ``published`` ground-truth messages) and the answers to steps 0..shown-1: the newest
    vpc/status taken answers step shown - 1 or later (a recorder that stalled still takes its
    backlog, in order, after the counts are reached: stops add statuses of their own).
    """
    seen = max(shown + 1, published)

    def recorded():
        counts = recorder.counts
        if not (all(counts.get(t, 0) >= seen for t in ('/odom', '/joint_states', '/features/ground_truth'))
                and counts.get('/vpc/status', 0) >= shown):
            return False
        status = recorder.last_message('vpc/status')
        values = {kv.key: kv.value for kv in status.status[0].values} if status and status.status else {}
        try:
            return round(float(values['stamp']) / dt) >= shown - 1
        except (KeyError, ValueError):
            return shown <= 0

    end = time.monotonic() + wait
    while not recorded() and time.monotonic() < end:
        time.sleep(0.02)


def node_exits(codes, restart=None):
    """(nodes.json's processes, {node: exit code} of those that crashed) from monitor()'s codes.

    The first vpc_controller is the one ``restart`` killed, when it did; a stopped node
    (STOPPED) did not crash.
    """
    processes, crashed = [], {}
    for name, code in codes:
        killed = bool(restart and name == 'vpc_controller' and restart.killed_at_step is not None
                      and not any(p['node'] == name for p in processes))
        processes.append({'node': name, 'exit_code': code, 'killed': killed})
        if code not in STOPPED and not killed:
            crashed[name] = code
    return processes, crashed


def parse_args(argv):
    """Command line of vpc_demo."""
    parser = argparse.ArgumentParser(prog='vpc_demo', description=__doc__.split('\n\n')[0])
    parser.add_argument('config', nargs='?', default='omega07',
                        help='params YAML or shipped scenario (default omega07: two obstacles)')
    parser.add_argument('--out', help='output folder (default out/demo_<config>)')
    parser.add_argument('--timeout', type=float, default=300.0, help='wall-clock limit (s)')
    parser.add_argument('--domain-id', type=int,
                        help='ROS_DOMAIN_ID (default: a free one in 100..199, see tools/dds_setup.py)')
    parser.add_argument('--ground-truth', action='store_true',
                        help='controller on the exact features, no feature extractor')
    parser.add_argument('-p', dest='overrides', action='append', default=[], metavar='NAME:=VALUE',
                        help='parameter override for every node; repeatable')
    parser.add_argument('--faults', metavar='FILE',
                        help='extra params file for every node, after CONFIG (e.g. fault_injector.* values)')
    parser.add_argument('--kill-controller', type=int, metavar='STEP',
                        help='SIGKILL vpc_controller once step STEP is published, then restart it')
    parser.add_argument('--restart-after', type=float, default=2.0, metavar='S',
                        help='seconds between the kill and the restart (default 2)')
    return parser.parse_args(argv)


def main(argv=None):
    """Entry point of vpc_demo; returns the exit code."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.kill_controller is not None and args.kill_controller < 0:
            raise ConfigError(f'--kill-controller must be a step >= 0; got {args.kill_controller}')
        if not 0.0 <= args.restart_after < float('inf'):
            raise ConfigError(f'--restart-after must be a duration >= 0 s; got {args.restart_after}')
        config = resolve_config(args.config)
        faults = Path(args.faults) if args.faults else None
        scenario = load_demo_scenario(config, faults, args.overrides)
        overrides = bringup_overrides(scenario.params) + list(args.overrides)
        scenario = load_demo_scenario(config, faults, overrides)
    except ConfigError as exc:
        print(f'vpc_demo: error: {exc}', file=sys.stderr)
        return 2
    injector = FaultSettings.from_params(scenario.params).active
    if injector and args.ground_truth:
        print('vpc_demo: error: --ground-truth bypasses the fault injector (a fault_injector.* parameter '
              'is set)', file=sys.stderr)
        return 2
    out = Path(args.out or os.path.join('out', f'demo_{config.stem}'))
    logs = out / 'logs'
    logs.mkdir(parents=True, exist_ok=True)
    bag = out / 'bag'
    if bag.exists():
        import shutil
        shutil.rmtree(bag)
    domain = claim_domain(args.domain_id)
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.update(with_transport_profile(os.environ, config_dirs()))   # this process records too
    env = dict(os.environ)
    warning = shm_warning(env)
    if warning:
        print(f'vpc_demo: warning: {warning}', file=sys.stderr)
    print(f'vpc_demo: {config.stem} on ROS_DOMAIN_ID={domain}, recording to {bag}', file=sys.stderr)
    restart = (Restart(args.kill_controller, args.restart_after) if args.kill_controller is not None
               else None)

    def launch(names, append=False):
        return start_nodes(names, config, overrides, logs, env, args.ground_truth, faults, injector,
                           append)

    reason, recorder, codes = monitor(scenario, bag, launch, args.timeout, args.ground_truth, injector,
                                      restart)
    from vpc_ros.nodes.node_main import TEARDOWN_GRACE
    from vpc_ros.tools.bag_report import BagError, write_report

    processes, crashed = node_exits(codes, restart)
    for p in processes:
        if p['exit_code'] == CUT_SHORT:
            print(f'vpc_demo: {p["node"]} did not end within {TEARDOWN_GRACE} s of its stop (a hung '
                  f'DDS teardown) and was ended by its deadline; its stacks are in '
                  f'{logs / (p["node"] + ".log")}', file=sys.stderr)
    record = {'processes': processes, 'reason': reason, 'fault_injector': injector,
              'controller_killed_at_step': restart.killed_at_step if restart else None,
              'controller_restarted_at_step': restart.restarted_at_step if restart else None}
    (out / 'nodes.json').write_text(json.dumps(record, indent=2) + '\n', encoding='utf-8')
    for name in crashed:
        lines = (logs / f'{name}.log').read_text(encoding='utf-8').strip().splitlines()
        print(f'vpc_demo: {name} exited with {crashed[name]}: {lines[-1] if lines else "(no output)"}',
              file=sys.stderr)
    try:
        summary = write_report(bag, scenario, out)
    except BagError as exc:
        print(f'vpc_demo: error: {exc}', file=sys.stderr)
        return 2 if 2 in crashed.values() else 1
    verdict = 'converged' if summary['converged'] else 'did not converge'
    print(f'{config.stem}: {reason}; {verdict} in {summary["steps"]} steps, final error '
          f'{summary["final_feature_error_px"]:.2f} px; {sum(recorder.counts.values())} messages '
          f'recorded -> {out}')
    if crashed:
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
