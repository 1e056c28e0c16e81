"""Pipeline latency over DDS: image stamp to cmd_vel, the four nodes as separate processes.

    .venv/bin/python benchmarks/pipeline_bench.py [--config omega06] [--steps 60] [--repeats 3]
        [--domain-id N] [--logs DIR] [--no-extractor] [--json FILE] [-p NAME:=VALUE ...]
        [--without-depth-image]

Each run starts obstacle_sensor, feature_extractor (OpenCV extraction of the
rendered images) and vpc_controller, then the simulator, each its own process
(vpc_demo's start_nodes: the CONFIG params file, ``simulator.mode:=realtime``,
``enable_stamped_cmd_vel:=true``, after the -p overrides, which every node gets
too: ``-p simulator.depth_encoding:=16UC1``), on a free random ROS_DOMAIN_ID with
discovery on localhost; the rest of the environment is passed on (a Fast DDS
profile in FASTRTPS_DEFAULT_PROFILES_FILE applies to every node and is named in
the figures).  A probe node in this process subscribes to cmd_vel
(TwistStamped, the stamp of the features it answers, which is the stamp of the
image), vpc/status (solve_time_ms), features, feature_extractor/status,
camera/camera_info, joint_states, obstacles and /clock, and takes the DDS
sample times of each message (source timestamp: published; reception
timestamp: received; system clock).  It
takes its messages half a period after each stamp, not as they come, so that it
does not compete with the nodes for the cores while they answer the step.

The stamp's wall-clock instant: the realtime simulator stamps step k with the
simulated time t_k = k T_s (README, "Time"), not a system-clock time, so the
controller runs with use_sim_time as vpc_demo runs it.  The simulator takes
the stamp and publishes /clock with it first, before it publishes the images
(rendered then, or ahead once the commands of the step before had come: the
simulator's docstring), so the publish time of that /clock message is when the
stamp was taken.  A stamp that is itself on the system clock (within 60 s of the
command's publish time) is used as it is.

Per answered step (ms after the stamp): latency = cmd_vel received by the
probe (one DDS hop more than the publish: an upper bound of it); publish =
cmd_vel published (the requirement's quantity); solve = the controller's
solve_time_ms (and its SQP iterations, also in vpc/status); transport =
latency - solve (rendering, image transport, extraction, feature transport,
waiting for the pan angle and obstacles, the last hop); to_images =
camera_info published (after both images); to_features = features
published; extraction = the extractor's extraction_ms (with the marker, its status also says
whether the tracked pass answered: marker_tracked_share of the steps); to_pan = joint_states
published (the simulator's pan angle); to_obstacles = obstacles published (the
sensor's answer to odom): the controller solves once the features, the pan
angle and the obstacles of a stamp have all come (either can be missing in the
first steps: volatile topics, the probe's subscription still being matched).
The steps counted are the --steps steps from the first one the controller answers (its
cold solve, counted with the others and also reported apart); steps published
before it are start-up (discovery).  The probe takes /clock transient local, as
the simulator offers it, so a /clock published before the probe's subscription
matched (its discovery lagging on a loaded machine) still arrives; a run in
which the controller answered a step whose /clock the probe never heard would
miss the cold solve: it is made again, up to 5 attempts (runs_made_again).
Unanswered steps are counted, with their causes: the image pair never reached
the extractor (sensor QoS is best effort in real time), or the controller
stopped on stale features (such a stop carries the newest step's stamp but
answers no image, so it is not a sample).
A run ends after those steps or at convergence; every node gets SIGINT and
must exit with 0 without a traceback in its log.  Per-run median, p95 and max;
the figures are the medians over the runs.  Also measures the feature
extraction throughput (extractor_bench.throughput) while no node runs.  CPU
per step: the CPU time (user + system, all threads, from /proc on Linux) each
node process, and this benchmark's process with the probe, used from the first
step the probe saw to the end of the run, divided by the steps published in
between: how much work a step gives a machine with few cores (not when in the
step it is done; /proc counts in clock ticks, 10 ms, so a run of a few steps
rounds a light node's share).  Prints a table; --json writes the figures;
pipeline_figures() returns them to other benchmarks.

--without-depth-image: then the same runs without a depth camera (WITHOUT_DEPTH: the
landmark as a marker, its corners by the aruco detector, their depths from the marker's pose,
no depth image published), printed beside the depth-image run and in the JSON under
``without_depth_image`` (the same fields).
"""

import argparse
import json
import math
import os
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from extractor_bench import throughput  # noqa: E402
from machine import machine, steal_mark, steal_percent, steal_text  # noqa: E402

from vpc_ros.core.scenario import ConfigError, load_scenario, parse_override  # noqa: E402
from vpc_ros.tools.demo import STOPPED, start_nodes, stop_nodes  # noqa: E402
from vpc_ros.tools.dds_setup import claim_domain, with_transport_profile  # noqa: E402
from vpc_ros.tools.run import config_dirs, resolve_config  # noqa: E402

OVERRIDES = ('simulator.mode:=realtime', 'enable_stamped_cmd_vel:=true')
CONSUMERS = ('obstacle_sensor', 'feature_extractor', 'vpc_controller')   # started before the simulator
STATS = ('latency', 'publish', 'solve', 'transport', 'to_images', 'to_features', 'extraction', 'to_pan',
         'to_obstacles')
STALE = 'features older than'
SYSTEM_CLOCK_WINDOW_NS = 60 * 1_000_000_000


class PipelineError(RuntimeError):
    """A run that cannot give a figure (a node died, nothing answered, a busy domain); one line."""


class ColdStepMissed(PipelineError):
    """A step answered before the probe heard its /clock: the cold solve would go unmeasured.

    The probe was still discovering the simulator; the run is made again.
    """


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr, exit code 2."""

    def error(self, message):
        self.exit(2, f'{self.prog}: error: {message}\n')


def _key(stamp):
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _times(info):
    """(source, received) DDS timestamps (ns, system clock) of a sample; received 0 if unknown."""
    return int(info['source_timestamp']), int(info.get('received_timestamp') or 0)


class Probe:
    """The benchmark's node: DDS times of /clock, features, cmd_vel and vpc/status by stamp (ns).

    It takes its messages between steps, not as they come: a thread drains the
    subscriptions half a period after each step's stamp (the /clock publish
    times give the phase), so the probe does not compete for the cores in the
    milliseconds it measures.  The times are those DDS recorded for each sample
    (published, received), not when the probe took it.
    """

    def __init__(self, context, period):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, TwistStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import CameraInfo, JointState
        from visualization_msgs.msg import MarkerArray

        from vpc_ros.nodes.lean_node import LeanNode

        self.name = f'pipeline_probe_{random.randrange(1 << 30)}'
        self.node = LeanNode(self.name, context=context)
        self.period_ns = int(period * 1e9)
        self.clock = {}            # stamp -> publish time of the /clock message carrying it
        self.published = []        # stamps of /clock in arrival order
        self.features = {}         # stamp -> publish time of the features
        self.images = {}           # stamp -> publish time of camera_info (published after both images)
        self.pan = {}              # stamp -> publish time of joint_states
        self.obstacles = {}        # stamp -> publish time of obstacles
        self.commands = {}         # stamp -> (publish, receive) of the first cmd_vel
        self.repeated = 0          # cmd_vel for a stamp answered already
        self.status = {}           # stamp -> {key: value} of vpc/status
        self.extraction = {}       # stamp -> (message, {key: value}) of feature_extractor/status
        self.taken = 0             # messages taken (the drain stops when a pass takes none)
        # deep enough for the messages of a few steps between two drains
        sensor = QoSProfile(depth=20, reliability=ReliabilityPolicy.BEST_EFFORT)
        reliable = QoSProfile(depth=20)
        # transient local, as the simulator offers it: a /clock published before this
        # subscription matched the simulator (discovery lagging) still arrives
        clock = QoSProfile(depth=20, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        topics = (('/clock', Clock, self.on_clock, clock),
                  ('camera/camera_info', CameraInfo, self._first_of(self.images), sensor),
                  ('features', PoseArray, self._first_of(self.features), sensor),
                  ('joint_states', JointState, self._first_of(self.pan), reliable),
                  ('obstacles', MarkerArray, self.on_obstacles, reliable),
                  ('feature_extractor/status', DiagnosticArray, self.on_extraction, reliable),
                  ('cmd_vel', TwistStamped, self.on_cmd_vel, reliable),
                  ('vpc/status', DiagnosticArray, self.on_status, reliable))
        self.subs = {topic: self.node.create_subscription(kind, topic, self._counted(callback), qos)
                     for topic, kind, callback, qos in topics}
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._drain_between_steps, name='probe', daemon=True)
        self.thread.start()

    def _counted(self, callback):
        def counted(msg, info):
            self.taken += 1
            callback(msg, info)
        return counted

    def _drain_between_steps(self):
        """Until close(): at mid-period after the last stamp seen (every half period before one), drain."""
        while not self.stopping.is_set():
            now = time.time_ns()
            if self.published:
                last = self.clock[self.published[-1]]
                due = last + self.period_ns // 2
                while due <= now:
                    due += self.period_ns
            else:
                due = now + self.period_ns // 2
            if self.stopping.wait((due - now) / 1e9):
                break
            idle = 0
            while idle < 2 and not self.stopping.is_set():    # two passes in a row take nothing
                before = self.taken
                self.executor.spin_once(timeout_sec=0.0)
                idle = idle + 1 if self.taken == before else 0

    def on_clock(self, msg, info):
        key = _key(msg.clock)
        if key not in self.clock:
            self.clock[key] = _times(info)[0]
            self.published.append(key)

    @staticmethod
    def _first_of(table):
        """A callback keeping in ``table`` the publish time of the first message of each header stamp."""
        def record(msg, info):
            table.setdefault(_key(msg.header.stamp), _times(info)[0])
        return record

    def on_obstacles(self, msg, info):
        if msg.markers:                  # stamped like every marker (the first is DELETEALL)
            self.obstacles.setdefault(_key(msg.markers[0].header.stamp), _times(info)[0])

    def on_cmd_vel(self, msg, info):
        key = _key(msg.header.stamp)
        if key in self.commands:
            self.repeated += 1
            return
        self.commands[key] = _times(info)

    def on_status(self, msg, info):
        for status in msg.status:
            self.status.setdefault(_key(msg.header.stamp), {v.key: v.value for v in status.values})

    def on_extraction(self, msg, info):
        for status in msg.status:
            self.extraction.setdefault(_key(msg.header.stamp),
                                       (status.message, {v.key: v.value for v in status.values}))

    def answered(self, key):
        """Step ``key`` has a cmd_vel answering its image."""
        return key in self.commands and not is_stale_stop(self.status.get(key, {}))

    def window(self, steps):
        """(index of the first answered step, the ``steps`` published steps from it)."""
        published = list(self.published)
        first = next((i for i, k in enumerate(published) if self.answered(k)), len(published))
        return first, published[first:first + steps]

    def all_matched(self):
        """The probe hears the controller and the extractor (they start before the simulator)."""
        return all(self.subs[topic].get_publisher_count() > 0
                   for topic in ('features', 'feature_extractor/status', 'cmd_vel', 'vpc/status'))

    def others(self):
        """Names of the other nodes in the domain."""
        return sorted(set(self.node.get_node_names()) - {self.name})

    def close(self):
        self.stopping.set()
        self.thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()


def _float(text):
    try:
        value = float(text)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _stats(values):
    values = np.asarray([v for v in values if v is not None], dtype=float)
    if values.size == 0:
        return {'median': None, 'p95': None, 'max': None}
    return {'median': float(np.median(values)), 'p95': float(np.percentile(values, 95)),
            'max': float(values.max())}


PROBE = 'benchmark (probe)'


def process_cpu_s(pid=None):
    """CPU time (s, user + system, all threads) of process ``pid`` (None: this one); None if unknown."""
    if pid is None:
        t = os.times()
        return t.user + t.system
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')    # utime, stime


def cpu_sample(procs):
    """{name: CPU s} of the node processes ``procs`` and of this process (PROBE)."""
    return {**{name: process_cpu_s(proc.pid) for name, proc in procs.items()}, PROBE: process_cpu_s()}


def cpu_per_step(before, after, steps):
    """{name: CPU ms per step} between two cpu_sample()s over ``steps`` steps (None if unknown)."""
    return {name: (None if steps < 1 or before.get(name) is None or after.get(name) is None
                   else 1e3 * (after[name] - before[name]) / steps) for name in after}


def is_stale_stop(status):
    """A stop for features older than controller.feature_timeout: no answer to the image of its stamp."""
    return status.get('mode') == 'stop' and (status.get('reason') or '').startswith(STALE)


def _ms_after(table, key, t0):
    """ms from t0 (ns) to the publish time ``table`` holds for step ``key`` (None: not heard)."""
    return (table[key] - t0) / 1e6 if key in table else None


def analyse(probe, steps):
    """Per-step figures (ms) of the first ``steps`` published steps from the first answered one.

    A step is answered by its cmd_vel unless that is a stale-features stop, which the
    controller stamps with its clock (under sim time: the newest step's stamp); those
    are counted apart, as are the steps whose image pair never reached the extractor.
    """
    first, window = probe.window(steps)
    rows, reference, stale = [], None, 0
    for key in window:
        if not probe.answered(key):
            stale += key in probe.commands
            continue
        source, received = probe.commands[key]
        on_system_clock = abs(source - key) < SYSTEM_CLOCK_WINDOW_NS
        reference = 'header stamp' if on_system_clock else '/clock publish time'
        t0 = key if on_system_clock else probe.clock[key]
        status = probe.status.get(key, {})
        extraction = probe.extraction.get(key, (None, {}))[1]
        row = {'stamp_ns': key, 'mode': status.get('mode'), 'reason': status.get('reason'),
               'latency': (received - t0) / 1e6 if received else None, 'publish': (source - t0) / 1e6,
               'solve': _float(status.get('solve_time_ms')), 'iterations': _float(status.get('iterations')),
               'feature_error': _float(status.get('feature_error')),
               'to_images': _ms_after(probe.images, key, t0),
               'to_features': _ms_after(probe.features, key, t0),
               'to_pan': _ms_after(probe.pan, key, t0), 'to_obstacles': _ms_after(probe.obstacles, key, t0),
               'extraction': _float(extraction.get('extraction_ms')),
               'marker_pass': extraction.get('marker_pass')}
        row['transport'] = None if None in (row['solve'], row['latency']) else row['latency'] - row['solve']
        rows.append(row)
    modes = {}
    for row in rows:
        modes[row['mode'] or 'no status'] = modes.get(row['mode'] or 'no status', 0) + 1
    out = {'samples': len(rows), 'steps_counted': len(window), 'unanswered_steps': len(window) - len(rows),
           'stale_stops': stale, 'image_pairs_missing': sum(k not in probe.extraction for k in window),
           'startup_steps': first, 'stamp_reference': reference, 'modes': modes,
           'other_commands': probe.repeated + len(set(probe.commands) - set(probe.clock)),
           'first_step': ({k: rows[0][k] for k in ('latency', 'publish', 'solve')} if rows else None),
           'final_feature_error_px': rows[-1]['feature_error'] if rows else None,
           'marker_passes': {p: sum(r['marker_pass'] == p for r in rows) for p in ('tracked', 'full')}}
    for name in STATS:
        out[name] = _stats(r[name] for r in rows)
    out['iterations'] = _stats(r['iterations'] for r in rows)
    out['rows'] = rows
    return out


def run_once(config, steps, domain_id, logs, scenario, overrides=(), startup_timeout=90.0):
    """One run on ROS_DOMAIN_ID ``domain_id``: start, measure, stop; the analysis and exit codes."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    convergence_px, delta_t = scenario.params['run.convergence_threshold'], scenario.delta_t
    obstacles = scenario.settings.obstacle_enabled
    env = dict(with_transport_profile(os.environ, config_dirs()), ROS_DOMAIN_ID=str(domain_id))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    probe, procs, codes = None, {}, {}
    try:
        probe = Probe(context, delta_t)
        time.sleep(1.0)                           # discovery: anyone else on this domain shows up
        if probe.others():
            raise PipelineError(f'ROS_DOMAIN_ID {domain_id} is in use (nodes {", ".join(probe.others())})')
        overrides = (*overrides, *OVERRIDES)
        procs = start_nodes(CONSUMERS, config, overrides, logs, env, ground_truth=False)
        deadline = time.monotonic() + startup_timeout
        while not (probe.all_matched() and (probe.node.count_publishers('obstacles') or not obstacles)):
            _check_alive(procs, logs)
            if time.monotonic() > deadline:
                raise PipelineError(f'the nodes were not up after {startup_timeout:.0f} s')
            time.sleep(0.05)
        time.sleep(0.5)                           # links between the nodes match too
        procs.update(start_nodes(['simulator'], config, overrides, logs, env, ground_truth=False))
        cpu_before, cpu_from = None, 0            # CPU times when the first step was seen
        limit = startup_timeout + 2.0 * steps * delta_t
        deadline = time.monotonic() + limit
        end = None
        while True:
            time.sleep(0.05)
            _check_alive(procs, logs)
            if cpu_before is None and probe.published:
                cpu_before, cpu_from = cpu_sample(procs), len(probe.published)
            _, window = probe.window(steps)
            errors = [_float(probe.status.get(k, {}).get('feature_error')) for k in window]
            if end is None and (len(window) >= steps or any(e is not None and e < convergence_px
                                                            for e in errors)):
                end = time.monotonic() + 2.0 * delta_t    # the answers to the last steps
            if end is not None and (all(k in probe.commands for k in window) or time.monotonic() > end):
                break
            if probe.node.count_publishers('cmd_vel') > 1 or probe.node.count_publishers('/clock') > 1:
                raise PipelineError(f'another cmd_vel or /clock publisher joined ROS_DOMAIN_ID {domain_id}')
            if time.monotonic() > deadline:
                raise PipelineError(f'{len(window)} of {steps} steps measured after {limit:.0f} s')
        cpu = cpu_per_step(cpu_before or {}, cpu_sample(procs), len(probe.published) - cpu_from)
    finally:
        codes = stop_nodes(procs) if procs else {}
        if probe is not None:
            probe.close()
        rclpy.try_shutdown(context=context)
    answered = [k for k in probe.commands if probe.answered(k)]
    if answered and min(answered) not in probe.clock:
        raise ColdStepMissed(f'the controller answered t = {min(answered) / 1e9:.1f} s before the probe '
                             'heard the /clock of that step (discovery)')
    result = analyse(probe, steps)
    result['converged'] = any(r['feature_error'] is not None and r['feature_error'] < convergence_px
                              for r in result['rows'])
    result['cpu_ms_per_step'] = cpu
    result['processes'] = [{'node': name, 'exit_code': code, 'traceback': _traceback(logs, name)}
                           for name, code in codes.items()]
    bad = [p for p in result['processes'] if p['exit_code'] not in STOPPED or p['traceback']]
    if bad:
        raise PipelineError('; '.join(f'{p["node"]} exited with {p["exit_code"]}'
                                      f'{" after a traceback" if p["traceback"] else ""}: '
                                      f'{_last_line(logs, p["node"])}' for p in bad))
    if not result['samples']:
        raise PipelineError(f'no cmd_vel answered a published step ({len(probe.published)} published, '
                            f'{len(probe.commands)} commands)')
    return result


def _traceback(logs, name):
    path = logs / f'{name}.log'
    return path.is_file() and 'Traceback' in path.read_text(encoding='utf-8', errors='replace')


def _last_line(logs, name):
    path = logs / f'{name}.log'
    lines = path.read_text(encoding='utf-8', errors='replace').strip().splitlines() if path.is_file() else []
    return lines[-1] if lines else '(no output)'


def _check_alive(procs, logs):
    dead = {name: proc.returncode for name, proc in procs.items() if proc.poll() is not None}
    if dead:
        raise PipelineError('; '.join(f'{name} died with {code}: {_last_line(logs, name)}'
                                      for name, code in dead.items()))


def _median(values):
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def pipeline_figures(config='omega06', steps=60, repeats=3, domain_id=None, logs=None, extractor=True,
                     progress=None, overrides=()):
    """Pipeline figures over DDS (see the module docstring): a JSON-ready dict.

    ``latency_ms_*`` (stamp to cmd_vel received), ``publish_ms_*`` (stamp to
    cmd_vel published), ``solve_ms_*``, ``transport_ms_*``, ``to_features_ms_median``,
    ``iterations_median`` (SQP iterations per step, vpc/status):
    medians over the ``repeats`` runs of each run's statistic; ``samples``: answered
    steps measured over all runs; ``extractor_images_per_s`` (extractor_bench,
    measured while no node runs; None when ``extractor`` is false); ``runs``: per
    run.  ``domain_id`` None: a free random one per run.  ``logs``: keep the node
    logs in this folder (else a temporary one).  ``overrides``: ``name:=value`` for
    every node, after CONFIG.  Raises ConfigError for a bad
    configuration and PipelineError when a run cannot give a figure.
    """
    if steps < 1 or repeats < 1:
        raise ValueError(f'steps and repeats must be >= 1; got {steps}, {repeats}')
    path = resolve_config(config)
    for name in (parse_override(o)[0] for o in overrides):
        if any(o.startswith(f'{name}:=') for o in OVERRIDES):
            raise ConfigError(f'parameter {name} is set by the benchmark ({", ".join(OVERRIDES)})')
    scenario = load_scenario(path, list(overrides))
    # the probe in this process discovers like the nodes (the variable is read at rclpy init)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    runs, retried = [], 0
    with tempfile.TemporaryDirectory(prefix='pipeline_bench_') as scratch:
        for repeat in range(repeats):
            folder = Path(logs or scratch) / f'run{repeat + 1}'
            folder.mkdir(parents=True, exist_ok=True)
            for attempt in range(5):
                domain = claim_domain(domain_id)
                try:
                    run = run_once(path, steps, domain, folder, scenario, overrides)
                    break
                except ColdStepMissed:
                    if attempt == 4:
                        raise
                    retried += 1
                except PipelineError as exc:
                    if domain_id is not None or 'is in use' not in str(exc) or attempt == 4:
                        raise
            run['domain_id'] = domain
            runs.append(run)
            if progress:
                progress(repeat + 1, run)
    out = {'config': path.stem, 'steps': steps, 'repeats': repeats,
           'stamp_reference': runs[0]['stamp_reference'],
           'samples': sum(r['samples'] for r in runs)}
    for name in STATS:
        for stat in ('median', 'p95', 'max'):
            if name in STATS[:4] or stat == 'median':
                out[f'{name}_ms_{stat}'] = _median(r[name][stat] for r in runs)
    out['iterations_median'] = _median(r['iterations']['median'] for r in runs)
    out['runs_made_again'] = retried         # ColdStepMissed
    out['overrides'] = list(overrides)
    out['latency_ms_max_all_runs'] = max(r['latency']['max'] for r in runs)
    for name in ('steps_counted', 'unanswered_steps', 'stale_stops', 'image_pairs_missing', 'startup_steps'):
        out[name] = sum(r[name] for r in runs)
    passes = {p: sum(r['marker_passes'][p] for r in runs) for p in ('tracked', 'full')}
    out['marker_tracked_share'] = passes['tracked'] / sum(passes.values()) if sum(passes.values()) else None
    out['fastdds_profile'] = os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE')
    out['first_step_latency_ms'] = [r['first_step']['latency'] for r in runs]
    out['first_step_solve_ms'] = [r['first_step']['solve'] for r in runs]
    out['cpu_ms_per_step'] = {name: _median(r['cpu_ms_per_step'][name] for r in runs)
                              for name in runs[0]['cpu_ms_per_step']}
    out['step_period_ms'] = 1e3 * scenario.delta_t
    out['extractor_images_per_s'] = throughput()['images_per_s'] if extractor else None
    out['runs'] = runs
    return out


WITHOUT_DEPTH = ('simulator.landmark_style:=marker', 'feature_extractor.detector:=aruco',
                 'feature_extractor.depth_source:=marker_pose', 'simulator.publish_depth:=false')


def _fmt(value, width=7):
    return f'{"-":>{width}s}' if value is None else f'{value:{width}.1f}'


def print_table(fig):
    header = (f'{"run":>3s} {"answered":>9s} {"pairs lost":>10s} {"stale stops":>11s} {"latency med":>11s} '
              f'{"p95":>7s} {"max":>7s} {"publish med":>11s} {"solve med":>9s} {"transport med":>13s} '
              f'{"first latency":>13s} {"first solve":>11s}')
    print(header)
    print('-' * len(header))
    for i, r in enumerate(fig['runs'], 1):
        first = r['first_step']
        answered = f'{r["samples"]}/{r["steps_counted"]}'
        print(f'{i:3d} {answered:>9s} {r["image_pairs_missing"]:10d} {r["stale_stops"]:11d} '
              f'{_fmt(r["latency"]["median"], 11)} {_fmt(r["latency"]["p95"])} {_fmt(r["latency"]["max"])} '
              f'{_fmt(r["publish"]["median"], 11)} {_fmt(r["solve"]["median"], 9)} '
              f'{_fmt(r["transport"]["median"], 13)} {_fmt(first["latency"], 13)} {_fmt(first["solve"], 11)}')
    print(f'{fig["config"]}: image stamp -> cmd_vel received over DDS: median '
          f'{_fmt(fig["latency_ms_median"], 0)} ms, p95 {_fmt(fig["latency_ms_p95"], 0)} ms, max '
          f'{_fmt(fig["latency_ms_max"], 0)} ms (medians over {fig["repeats"]} runs of {fig["steps"]} steps; '
          f'{fig["samples"]} of {fig["steps_counted"]} steps answered and measured, the cold first steps '
          f'included; worst step of all runs {_fmt(fig["latency_ms_max_all_runs"], 0)} ms)')
    print(f'  image stamp -> cmd_vel published: median {_fmt(fig["publish_ms_median"], 0)} ms = solve median '
          f'{_fmt(fig["solve_ms_median"], 0)} ms ({_fmt(fig["iterations_median"], 0)} SQP iterations) + the '
          f'rest; transport and the rest (latency - solve) median '
          f'{_fmt(fig["transport_ms_median"], 0)} ms')
    share = fig.get('marker_tracked_share')
    tracked = '' if share is None else f'; the marker tracked in {100 * share:.0f} % of the steps'
    print(f'  after the stamp, median: images published {_fmt(fig["to_images_ms_median"], 0)} ms, '
          f'features published {_fmt(fig["to_features_ms_median"], 0)} ms (extraction '
          f'{_fmt(fig["extraction_ms_median"], 0)} ms of it{tracked}), pan angle '
          f'{_fmt(fig["to_pan_ms_median"], 0)} ms, obstacles {_fmt(fig["to_obstacles_ms_median"], 0)} ms; '
          f'stamp reference: {fig["stamp_reference"]}')
    cpu = fig['cpu_ms_per_step']
    if all(v is not None for v in cpu.values()):
        each = ', '.join(f'{name} {value:.1f} ms' for name, value in cpu.items())
        print(f'  CPU per step (all threads; step period {fig["step_period_ms"]:.0f} ms, '
              f'{os.cpu_count()} cores): {each}; total {sum(cpu.values()):.1f} ms')
    if fig['runs_made_again']:
        print(f'  runs made again: {fig["runs_made_again"]} (the probe had missed the /clock of the '
              'first answered step)')
    if fig['unanswered_steps']:
        print(f'  unanswered steps: {fig["unanswered_steps"]}; of the {fig["steps_counted"]} steps, '
              f'{fig["image_pairs_missing"]} image pairs never reached the extractor and '
              f'{fig["stale_stops"]} got a stale-features stop instead of an answer')
    if fig['extractor_images_per_s'] is not None:
        print(f'feature extraction: {fig["extractor_images_per_s"]:.0f} images/s (640x480 mono8, '
              f'extractor_bench)')


def parse_args(argv):
    parser = OneLineParser(prog='pipeline_bench', description=__doc__.split('\n\n')[0])
    parser.add_argument('--config', default='omega06',
                        help='params YAML or shipped scenario (default omega06)')
    parser.add_argument('--steps', type=int, default=60, help='control steps measured per run (default 60)')
    parser.add_argument('--repeats', type=int, default=3, help='runs (default 3)')
    parser.add_argument('--domain-id', type=int,
                        help='ROS_DOMAIN_ID (default: a free random one in 100..199)')
    parser.add_argument('--logs', help='keep the node logs in this folder (runN/<node>.log)')
    parser.add_argument('--no-extractor', action='store_true', help='skip the extraction throughput')
    parser.add_argument('--json', help='write the figures to this file')
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='a parameter for every node, after CONFIG (repeatable)')
    parser.add_argument('--without-depth-image', action='store_true',
                        help='then the same runs with the marker and its pose for depths, no depth image')
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f'--steps must be >= 1; got {args.steps}')
    if args.repeats < 1:
        parser.error(f'--repeats must be >= 1; got {args.repeats}')
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        parser.error(f'--domain-id must be in 0..232; got {args.domain_id}')
    if args.json and (Path(args.json).is_dir() or not Path(args.json).resolve().parent.is_dir()):
        parser.error(f'--json {args.json}: not a file in an existing folder')
    try:
        resolve_config(args.config)
    except ConfigError as exc:
        parser.error(str(exc))
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)

    def progress(done, run):
        print(f'  run {done}/{args.repeats}: {run["samples"]} steps measured, latency median '
              f'{_fmt(run["latency"]["median"], 0)} ms', file=sys.stderr, flush=True)

    started_steal = steal_mark()
    try:
        fig = pipeline_figures(args.config, args.steps, args.repeats, args.domain_id, args.logs,
                               not args.no_extractor, progress, args.param)
        if args.without_depth_image:
            logs = str(Path(args.logs) / 'without_depth_image') if args.logs else None
            fig['without_depth_image'] = pipeline_figures(
                args.config, args.steps, args.repeats, args.domain_id, logs, False, progress,
                [*args.param, *WITHOUT_DEPTH])
    except ConfigError as exc:
        print(f'pipeline_bench: error: {exc}', file=sys.stderr)
        return 2
    except PipelineError as exc:
        print(f'pipeline_bench: failed: {exc}', file=sys.stderr)
        return 1
    fig['machine'] = machine()
    fig['steal_percent'] = steal_percent(started_steal)
    print(f'machine: {fig["machine"]}; hypervisor steal during the runs: {steal_text(fig["steal_percent"])}')
    print_table(fig)
    other = fig.get('without_depth_image')
    if other:
        print('without a depth image (marker, aruco corners, depths from its pose):')
        print_table(other)
        print(f'image stamp -> cmd_vel received, median: depth image {_fmt(fig["latency_ms_median"], 0)} ms, '
              f'marker pose {_fmt(other["latency_ms_median"], 0)} ms; features published '
              f'{_fmt(fig["to_features_ms_median"], 0)} / {_fmt(other["to_features_ms_median"], 0)} ms')
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=1) + '\n', encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
