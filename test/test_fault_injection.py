"""The fault-injection harness: the pure FaultInjector, then one DDS run of the nodes per fault.

Unit part: statistics of the injected faults against their definition (binomial and
chi-square bounds computed here, not tuned), delay and NaN / short placement, seeds.

End-to-end part: vpc_demo on omega07 (two obstacles) with the fault_injector between
the OpenCV feature extractor and the controller, every node its own process over DDS,
in lockstep.  Each run must end with the robot at the goal or stopped, no collision,
no crashed node, and every stop explained by a status; the checks read the bag (the
simulator's odometry is the ground truth of the robot, its odometry twist and joint
velocity at t_k+1 what was applied over step k) through vpc_ros.tools.bag_report.
"""

import dataclasses
import json
import math
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vpc_ros.core.closed_loop import run_closed_loop
from vpc_ros.core.faults import FaultInjector, FaultSettings
from vpc_ros.core.scenario import load_scenario
from vpc_ros.nodes.messages import features_from_message, to_seconds
from vpc_ros.tools.bag_report import NO_COMMAND_MODES, read_messages
from vpc_ros.tools.demo import STOPPED
from vpc_ros.tools.run import resolve_config
from vpc_ros.tools.trajectory_file import read_csv

BIN = Path(sys.executable).parent
S = np.array([[10.0, -20.0], [12.0, 30.0], [-40.0, 31.0], [-41.0, -22.0]])   # px
Z = np.array([3.0, 3.1, 3.2, 2.9])                                            # m


def run(settings, steps, trials=1):
    """Deliveries of ``steps`` messages (each step ``trials`` times) of features that encode the step."""
    injector = FaultInjector(settings)
    out = []
    for k in range(steps):
        for _ in range(trials):
            out.append(injector.push(k, S + k, Z + k))
    return injector, out


def binomial_bounds(n, p, z=5.0):
    """Counts outside these have probability < 1e-6 under Binomial(n, p) (normal approximation)."""
    sd = math.sqrt(n * p * (1.0 - p))
    return n * p - z * sd, n * p + z * sd


def test_pass_through_by_default():
    injector, out = run(FaultSettings(), 5)
    assert not FaultSettings().active
    for k, d in enumerate(out):
        assert d.faults == () and d.source == k
        np.testing.assert_array_equal(d.features, S + k)
        np.testing.assert_array_equal(d.depth, Z + k)
    assert injector.counts['received'] == injector.counts['delivered'] == 5


def test_drop_rate_is_twenty_percent_over_many_messages():
    n = 20000
    injector, out = run(FaultSettings(drop_probability=0.2, seed=7), n)
    dropped = sum(d.features is None for d in out)
    lo, hi = binomial_bounds(n, 0.2)
    assert lo < dropped < hi, dropped
    assert injector.counts['dropped'] == dropped
    assert injector.counts['delivered'] == n - dropped
    assert all(d.faults == ('dropped',) for d in out if d.features is None)
    # the drops are independent of the step: no two halves differ beyond chance
    first = sum(d.features is None for d in out[:n // 2])
    lo, hi = binomial_bounds(n // 2, 0.2)
    assert lo < first < hi
    # delivered messages are unchanged
    for d in out:
        if d.features is not None:
            np.testing.assert_array_equal(d.features, S + d.step)


def test_same_seed_same_faults_other_seed_other_faults():
    settings = FaultSettings(drop_probability=0.2, pixel_noise_std=1.0, depth_noise_fraction=0.05, seed=3)
    _, a = run(settings, 200)
    _, b = run(settings, 200)
    _, c = run(dataclasses.replace(settings, seed=4), 200)
    drops = [[d.features is None for d in out] for out in (a, b, c)]
    assert drops[0] == drops[1] and drops[0] != drops[2]
    for x, y in zip(a, b):
        if x.features is not None:
            np.testing.assert_array_equal(x.features, y.features)
            np.testing.assert_array_equal(x.depth, y.depth)


def test_faults_of_a_step_do_not_depend_on_what_came_before():
    settings = FaultSettings(drop_probability=0.3, pixel_noise_std=1.0, seed=11)
    _, whole = run(settings, 50)
    late = FaultInjector(settings)                # a restarted injector, from step 30 on
    for k in range(30, 50):
        d = late.push(k, S + k, Z + k)
        ref = whole[k]
        assert (d.features is None) == (ref.features is None), k
        if d.features is not None:
            np.testing.assert_array_equal(d.features, ref.features)


def test_a_step_sent_again_is_a_new_trial():
    """A lockstep simulator repeats an unanswered step: the repeat is dropped with the same odds."""
    n, trials = 4000, 3
    _, out = run(FaultSettings(drop_probability=0.5, seed=5), n, trials)
    by_step = np.array([d.features is None for d in out]).reshape(n, trials)
    all_dropped = int(by_step.all(axis=1).sum())
    lo, hi = binomial_bounds(n, 0.5 ** trials)     # independent trials: 1/8 of the steps lose all three
    assert lo < all_dropped < hi, all_dropped
    assert [d.step for d in out[:3]] == [0, 0, 0]


def test_noise_has_the_asked_statistics():
    n = 5000
    settings = FaultSettings(pixel_noise_std=1.0, depth_noise_fraction=0.05, seed=2)
    injector, out = run(settings, n)
    err_xy = np.array([d.features - (S + d.step) for d in out]).reshape(-1)
    ratio = np.array([d.depth / (Z + d.step) for d in out]).reshape(-1)
    m = err_xy.size                                    # 40000 samples: the std is known to 0.4 %
    assert abs(err_xy.mean()) < 5.0 / math.sqrt(m)
    assert abs(err_xy.std() - 1.0) < 5.0 * math.sqrt(0.5 / m)
    assert abs(ratio.mean() - 1.0) < 5.0 * 0.05 / math.sqrt(ratio.size)
    assert abs((ratio - 1.0).std() - 0.05) < 5.0 * 0.05 * math.sqrt(0.5 / ratio.size)
    # Gaussian: the fraction beyond 2 sigma is 4.55 %
    beyond = np.mean(np.abs(err_xy) > 2.0)
    lo, hi = binomial_bounds(m, 0.0455)
    assert lo / m < beyond < hi / m
    # X and Y noise and points independent: no correlation between coordinates
    e = np.array([d.features - (S + d.step) for d in out]).reshape(n, -1)
    corr = np.corrcoef(e, rowvar=False)
    assert np.all(np.abs(corr[~np.eye(corr.shape[0], dtype=bool)]) < 5.0 / math.sqrt(n))
    assert injector.counts['noisy'] == n
    assert all(d.faults == ('noisy',) for d in out)


def test_delay_delivers_the_features_of_an_earlier_step():
    injector, out = run(FaultSettings(delay_steps=2), 8)
    # steps 0 and 1 have no step two before them: the first step's features
    assert [d.source for d in out] == [0, 0, 0, 1, 2, 3, 4, 5]
    for d in out:
        np.testing.assert_array_equal(d.features, S + d.source)
        np.testing.assert_array_equal(d.depth, Z + d.source)
        assert d.faults == ('delayed',)
    assert injector.counts['delayed'] == injector.counts['delivered'] == 8


def test_delay_over_a_gap_and_a_repeat_uses_the_newest_step_before():
    injector = FaultInjector(FaultSettings(delay_steps=1))
    sources = [injector.push(k, S + k, Z + k).source for k in (0, 1, 1, 2, 5, 6)]
    assert sources == [0, 0, 0, 1, 2, 5]          # step 4 never came: 2 is the newest before it


def test_nan_and_short_only_where_asked():
    settings = FaultSettings(nan_steps=(3,), short_steps=(5, 6, 7))
    injector, out = run(settings, 10)
    for d in out:
        if d.step == 3:
            assert d.faults == ('nan',)
            assert np.all(np.isnan(d.features)) and np.array_equal(d.depth, Z + 3)
        elif d.step in (5, 6, 7):
            assert d.faults == ('short',)
            assert d.features.shape == (3, 2) and d.depth.shape == (3,)
            np.testing.assert_array_equal(d.features, (S + d.step)[:3])
        else:
            assert d.faults == ()
            np.testing.assert_array_equal(d.features, S + d.step)
    assert injector.counts['nan'] == 1 and injector.counts['short'] == 3


def test_settings_from_the_scenario_parameters():
    from vpc_ros.core.scenario import ConfigError

    config = resolve_config('omega07')
    settings = FaultSettings.from_params(load_scenario(config, [
        'fault_injector.drop_probability:=0.2', 'fault_injector.nan_steps:=[4, 9]',
        'fault_injector.seed:=12']).params)
    assert settings == FaultSettings(drop_probability=0.2, nan_steps=(4, 9), seed=12)
    assert settings.active and not FaultSettings.from_params(load_scenario(config).params).active
    for override, name in (('fault_injector.drop_probability:=1.5', 'fault_injector.drop_probability'),
                           ('fault_injector.pixel_noise_std:=-1.0', 'fault_injector.pixel_noise_std'),
                           ('fault_injector.delay_steps:=-1', 'fault_injector.delay_steps'),
                           ('fault_injector.short_steps:=[2, -3]', 'fault_injector.short_steps'),
                           ('fault_injector.seed:=0.5', 'fault_injector.seed'),
                           ('fault_injector.drop:=0.2', 'fault_injector.drop')):
        with pytest.raises(ConfigError, match=name.replace('.', r'\.')) as info:
            load_scenario(config, [override])
        assert '\n' not in str(info.value)



# -- the node, in process, with a probe over DDS ------------------------------------------------

def test_the_node_delivers_the_pure_class_faults_with_the_input_stamps(ros):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray
    from ros_probe import CONFIG, Probe

    from vpc_ros.nodes.fault_injector import FaultInjectorNode
    from vpc_ros.nodes.messages import features_message, to_time
    from vpc_ros.nodes.qos import RELIABLE

    args = ['fault_injector.delay_steps:=1', 'fault_injector.nan_steps:=[2]',
            'fault_injector.short_steps:=[3]', 'fault_injector.pixel_noise_std:=0.5',
            'fault_injector.seed:=9',
            'feature_extractor.image_qos:=reliable']     # the feature stream's QoS, as in lockstep
    ros('--params-file', CONFIG / 'omega07.yaml', *[a for o in args for a in ('-p', o)])
    node = FaultInjectorNode()
    probe = Probe(node)
    probe.listen(PoseArray, 'features', RELIABLE)
    probe.listen(DiagnosticArray, 'fault_injector/status')
    pub = probe.node.create_publisher(PoseArray, 'features/raw', RELIABLE)
    probe.wait_matched(pub)
    dt = load_scenario(CONFIG / 'omega07.yaml').delta_t
    reference = FaultInjector(FaultSettings(delay_steps=1, nan_steps=(2,), short_steps=(3,),
                                            pixel_noise_std=0.5, seed=9))
    for k in range(5):
        pub.publish(features_message(S + k, Z + k, to_time(k * dt)))
        expected = reference.push(k, S + k, Z + k)
        probe.spin_until(lambda: len(probe.inbox['features']) > k
                         and len(probe.inbox['fault_injector/status']) > k)
        msg = probe.inbox['features'][k]
        assert msg.header.stamp == to_time(k * dt) and msg.header.frame_id == 'camera_optical_frame'
        f, z = features_from_message(msg)
        np.testing.assert_allclose(f, expected.features, rtol=0, atol=1e-12)
        np.testing.assert_allclose(z, expected.depth, rtol=0, atol=1e-12)
        assert expected.source == max(0, k - 1)
        status = probe.inbox['fault_injector/status'][k].status[0]
        values = {kv.key: kv.value for kv in status.values}
        assert status.message == ', '.join(expected.faults) and status.level == status.WARN
        assert (int(values['step']), int(values['source_step'])) == (k, expected.source)
    assert np.all(np.isnan(features_from_message(probe.inbox['features'][2])[0]))
    assert len(probe.inbox['features'][3].poses) == 3
    node.destroy_node()


def test_the_node_rejects_an_unknown_or_bad_fault_parameter(ros):
    from ros_probe import CONFIG

    from vpc_ros.core.scenario import ConfigError
    from vpc_ros.nodes.fault_injector import FaultInjectorNode

    ros('--params-file', CONFIG / 'omega07.yaml', '-p', 'fault_injector.drop_probability:=2.0')
    with pytest.raises(ConfigError, match=r'fault_injector\.drop_probability must be in \[0, 1\]'):
        FaultInjectorNode()


# -- vpc_demo's fault options -------------------------------------------------------------------

def test_demo_faults_file_comes_between_the_config_and_the_overrides(tmp_path):
    from vpc_ros.core.scenario import ConfigError
    from vpc_ros.tools.demo import load_demo_scenario

    faults = tmp_path / 'faults.yaml'
    faults.write_text('/**:\n  ros__parameters:\n    fault_injector:\n      drop_probability: 0.2\n'
                      '      seed: 4\n    simulator:\n      lockstep_timeout: 1.5\n')
    config = resolve_config('omega07')
    p = load_demo_scenario(config, faults, ['fault_injector.seed:=5']).params
    assert (p['fault_injector.drop_probability'], p['fault_injector.seed'], p['simulator.lockstep_timeout']) \
        == (0.2, 5, 1.5)
    assert p['vpc.prediction_horizon'] == 60                     # the rest from the config
    faults.write_text('/**:\n  ros__parameters:\n    fault_injector:\n      drop_rate: 0.2\n')
    with pytest.raises(ConfigError, match="unknown parameter 'fault_injector.drop_rate'"):
        load_demo_scenario(config, faults)


@pytest.mark.parametrize('args, needle', [
    (['--kill-controller', '-1'], '--kill-controller must be a step >= 0; got -1'),
    (['--kill-controller', '5', '--restart-after', '-2'], '--restart-after must be a duration >= 0 s'),
    (['--ground-truth', '-p', 'fault_injector.nan_steps:=[3]'], '--ground-truth bypasses the fault injector'),
    (['--faults', 'MISSING'], 'cannot read params file'),
    (['-p', 'fault_injector.drop_probability:=1.5'],
     'parameter fault_injector.drop_probability must be in [0, 1]; got 1.5'),
])
def test_demo_rejects_bad_fault_options_in_one_line(args, needle, tmp_path):
    args = [str(tmp_path / 'missing.yaml') if a == 'MISSING' else a for a in args]
    result = subprocess.run([str(BIN / 'vpc_demo'), 'omega07', '--out', str(tmp_path / 'out'), *args],
                            capture_output=True, text=True, timeout=120)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert lines[0].startswith('vpc_demo: error: ') and needle in lines[0], lines[0]
    assert not (tmp_path / 'out').exists()

# -- over DDS: one vpc_demo run per fault --------------------------------------------------------

# every run: an unanswered step is published again after 1 s (a late answer is still
# applied to its own step, so this costs nothing but time); at most 150 steps (the
# fault-free run converges in about 56)
COMMON = ['-p', 'simulator.lockstep_timeout:=1.0', '-p', 'run.max_steps:=150']
FAULTS = {
    'drop': ['-p', 'fault_injector.drop_probability:=0.2', '-p', 'fault_injector.seed:=1'],
    'noise': ['-p', 'fault_injector.pixel_noise_std:=1.0', '-p', 'fault_injector.depth_noise_fraction:=0.05',
              '-p', 'fault_injector.seed:=1'],
    'delay': ['-p', 'fault_injector.delay_steps:=1', '-p', 'run.max_steps:=140'],
    'nan': ['-p', 'fault_injector.nan_steps:=[12]'],
    'short': ['-p', 'fault_injector.short_steps:=[18, 19, 20, 21, 22]'],
    'kill': ['--kill-controller', '20', '--restart-after', '2'],
}


def _step(stamp, dt):
    return int(round(stamp / dt))


class Recording:
    """What one vpc_demo run left: the bag's topics by step, the summary, the node exit codes."""

    def __init__(self, out, scenario, result):
        self.out, self.scenario, self.result = out, scenario, result
        self.summary = json.loads((out / 'summary.json').read_text())
        self.nodes = json.loads((out / 'nodes.json').read_text())
        self.logs = {p.name: p.read_text() for p in (out / 'logs').glob('*.log')}
        dt = scenario.delta_t
        self.odom, self.joints, self.truth = {}, {}, {}
        self.odom_all, self.raw, self.delivered = [], [], []
        self.answers, self.repeats, self.injected = [], [], []
        self.no_command = []                     # vpc/status entries that answer nothing (NO_COMMAND_MODES)
        self.received = {}                       # (topic, step) -> first receive time (ns)
        for topic, ts, m in read_messages(out / 'bag'):
            if topic in ('/odom', '/joint_states', '/features/ground_truth', '/features/raw', '/features'):
                k = _step(to_seconds(m.header.stamp), dt)
            if topic == '/odom':
                self.odom.setdefault(k, m)
                self.received.setdefault((topic, k), ts)
                self.odom_all.append((m.pose.pose.position.x, m.pose.pose.position.y))
            elif topic == '/joint_states':
                self.joints.setdefault(k, m)
            elif topic == '/features/ground_truth':
                self.truth.setdefault(k, features_from_message(m)[0])
            elif topic in ('/features/raw', '/features'):
                target = self.raw if topic == '/features/raw' else self.delivered
                target.append((k, *features_from_message(m)))
            elif topic.endswith('/status') and topic != '/feature_extractor/status':
                st = m.status[0]
                values = {kv.key: kv.value for kv in st.values}
                entry = (_step(float(values['stamp']), dt), st.level, st.message, values)
                if topic == '/vpc/status' and values.get('mode') in NO_COMMAND_MODES:
                    self.no_command.append(entry)    # a refused message or a QoS problem: no answer
                    continue
                self.received.setdefault((topic, entry[0]), ts)
                {'/vpc/status': self.answers, '/simulator/status': self.repeats,
                 '/fault_injector/status': self.injected}[topic].append(entry)
        assert min(self.odom) == 0 and min(self.joints) == 0, \
            f'the bag starts at step {min(self.odom)}: the recorder missed the first steps'
        # the run ends where bag_report ends its table: at convergence, the step limit or the last step
        self.last = int(read_csv(out / 'trajectory.csv')['k'][-1])

    def applied(self, k):
        """[v, omega_r, omega_p] applied over step k: the odometry twist and pan velocity at t_k+1."""
        odom, joint = self.odom[k + 1], self.joints[k + 1]
        return np.array([odom.twist.twist.linear.x, odom.twist.twist.angular.z, joint.velocity[0]])

    def first_answer(self, k):
        return next(a for a in self.answers if a[0] == k)


def record(tmp_path_factory, name):
    out = tmp_path_factory.mktemp(f'faults_{name}') / 'demo'
    args = [str(BIN / 'vpc_demo'), 'omega07', '--out', str(out), '--timeout', '240', *COMMON, *FAULTS[name]]
    result = subprocess.run(args, capture_output=True, text=True, timeout=330)
    assert result.returncode == 0, result.stdout + result.stderr
    scenario = load_scenario(resolve_config('omega07'), [a for a in COMMON + FAULTS[name] if ':=' in a])
    return Recording(out, scenario, result)


@pytest.fixture(scope='module')
def runs(tmp_path_factory):
    """runs(name): the recording of the fault run ``name``, made once per module."""
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = record(tmp_path_factory, name)
        return cache[name]
    return get


def check_requirements(rec, final=True, unrecorded=(), resent=()):
    """The issue's requirements for every fault run; returns the steps the robot was stopped.

    No node crashed (the controller killed on purpose excepted); no collision, and more:
    the clearance of every recorded pose (all odometries, repeats included) is at least
    d_s, since every applied command is the first input of a plan checked against the
    true obstacles for the state it is applied at, or zero; one answer per step; every
    step run at zero velocity is explained by an ERROR 'stopped: <reason>' status for it,
    and every such status was applied; at the end the robot is at the goal or stopped.
    ``unrecorded``: steps whose answers the bag may lack; the robot must have moved over them.
    ``resent``: steps whose answer may follow stops the simulator never got (a controller just
    restarted stops while it waits for its inputs, before the simulator's subscriptions matched
    it; vpc_controller.stop: a stop is not the answer): the last answer is the one applied.
    """
    sc = rec.scenario
    for p in rec.nodes['processes']:
        assert p['exit_code'] in STOPPED or (p['killed'] and p['exit_code'] == -signal.SIGKILL), p
    for name, text in rec.logs.items():
        assert 'Traceback' not in text, (name, text)
    # clearance from the simulator's ground truth
    xy = np.array(rec.odom_all)
    centres, radii = sc.obstacles[:, :2], sc.obstacles[:, 2]
    clearance = np.linalg.norm(xy[:, None, :] - centres[None], axis=-1) - radii - sc.settings.robot_radius
    assert clearance.min() >= 0.0, 'collision'
    d_s = sc.settings.safety_distance
    assert clearance.min() >= d_s - 1e-6, (clearance.min(), d_s)
    # one answer per step, every step answered
    stamps = [a[0] for a in rec.answers]
    by_step = {}
    for a in rec.answers:
        by_step.setdefault(a[0], []).append(a)
    twice = [a for k, answers in by_step.items() if len(answers) > 1
             and not (k in resent and all(x[3].get('mode') == 'stop' for x in answers[:-1])) for a in answers]
    assert not twice, f'a step answered twice: {[(a[0], a[2], a[3].get("mode")) for a in twice]}'
    missing = set(range(rec.last)) - set(stamps)
    assert missing <= set(unrecorded), (sorted(missing - set(unrecorded)),
                                        [e[:3] for e in rec.no_command if e[0] in missing],
                                        {n: t[-2000:] for n, t in rec.logs.items()})
    stopped = set()
    for k in range(rec.last):
        if k in missing:
            assert not np.all(rec.applied(k) == 0.0), f'step {k}: a stop without a recorded status'
            continue
        _, level, message, values = by_step[k][-1]
        if np.all(rec.applied(k) == 0.0):
            stopped.add(k)
            assert level == 2 and message.startswith('stopped: ') and len(message) > len('stopped: '), \
                (k, message)
            assert values.get('mode') == 'stop' and values.get('reason'), (k, values)
        if message.startswith('stopped'):
            assert k in stopped, (k, message, rec.applied(k))
    if final:
        error = np.linalg.norm(rec.truth[rec.last] - sc.desired_features())
        at_goal = error < sc.params['run.convergence_threshold']
        assert at_goal or np.all(rec.applied(rec.last - 1) == 0.0), (error, rec.applied(rec.last - 1))
        assert at_goal == rec.summary['converged']
    return stopped


def replay(rec):
    """The pure FaultInjector fed with the recorded features/raw in order: its deliveries."""
    injector = FaultInjector(FaultSettings.from_params(rec.scenario.params))
    return [injector.push(k, f, z) for k, f, z in rec.raw]


def assert_delivered_as_replayed(rec):
    """Every message the node delivered is what the pure class delivers for the same input."""
    expected = [d for d in replay(rec) if d.features is not None]
    # the bag may stop between the last features/raw message and its delivery
    assert len(expected) - 1 <= len(rec.delivered) <= len(expected), (len(expected), len(rec.delivered))
    for d, (k, f, z) in zip(expected, rec.delivered):
        assert d.step == k
        np.testing.assert_allclose(f, d.features, rtol=0, atol=1e-12)
        np.testing.assert_allclose(z, d.depth, rtol=0, atol=1e-12)
    return expected


@pytest.fixture(scope='module')
def headless():
    scenario = load_scenario(resolve_config('omega07'))
    run = run_closed_loop(scenario)
    return np.array([r.state for r in run.steps] + [run.final_state])


def test_dds_dropped_feature_messages_are_published_again(runs, headless):
    rec = runs('drop')
    assert check_requirements(rec) == set()
    assert rec.summary['converged']
    outcomes = replay(rec)
    # the bag may stop between the last features/raw message and the injector's status for it
    n = len(rec.injected)
    assert n <= len(outcomes) <= n + 1, (n, len(outcomes))
    dropped = [d.step for d in outcomes[:n] if d.features is None]
    assert [i[2] == 'dropped' for i in rec.injected] == [d.features is None for d in outcomes[:n]]
    lo, hi = binomial_bounds(n, 0.2)
    assert max(3, lo) <= len(dropped) <= hi, (len(dropped), len(outcomes))
    assert_delivered_as_replayed(rec)
    # each step of the run that lost a message was published again by the simulator, which said so
    repeated = {k for k, _, message, _ in rec.repeats if 'published again' in message}
    lost = {k for k in dropped if k < rec.last}          # after the last step the nodes were stopped
    assert lost and lost <= repeated, sorted(lost - repeated)
    # and the closed loop is the fault-free one: the same states as vpc_run (extraction: < 1 mm)
    states = np.array([[rec.odom[k].pose.pose.position.x, rec.odom[k].pose.pose.position.y]
                       for k in range(rec.last + 1)])
    assert len(states) == len(headless)
    np.testing.assert_allclose(states, headless[:, :2], atol=1e-3)


def test_dds_feature_noise(runs):
    rec = runs('noise')
    check_requirements(rec)
    assert rec.summary['converged']
    assert_delivered_as_replayed(rec)
    raw = {}
    for k, f, z in rec.raw:
        raw.setdefault(k, (f, z))
    err = np.concatenate([(f - raw[k][0]).ravel() for k, f, _ in rec.delivered])
    rel = np.concatenate([(z / raw[k][1] - 1.0) for k, _, z in rec.delivered])
    n, m = err.size, rel.size
    # 5-sigma bounds of the sample mean and std of n Gaussian samples
    assert abs(err.std() - 1.0) < 5.0 * math.sqrt(0.5 / n) and abs(err.mean()) < 5.0 / math.sqrt(n)
    assert abs(rel.std() - 0.05) < 5.0 * 0.05 * math.sqrt(0.5 / m)
    assert abs(rel.mean()) < 5.0 * 0.05 / math.sqrt(m)


def test_dds_one_step_delay(runs):
    rec = runs('delay')
    stopped = check_requirements(rec, final=False)
    # the stall watchdog fired in the limit cycle, and said why
    assert stopped and all(rec.first_answer(k)[2].startswith('stopped: stalled') for k in stopped), \
        [rec.first_answer(k)[2] for k in stopped]
    raw = {}
    for k, f, z in rec.raw:
        raw.setdefault(k, (f, z))
    first = min(raw)
    for k, f, z in rec.delivered:              # the features of the step before, stamped now
        source = max(first, k - 1)
        np.testing.assert_array_equal(f, raw[source][0])
        np.testing.assert_array_equal(z, raw[source][1])
    assert len({k for k, _, _ in rec.delivered}) >= rec.last


def test_dds_one_step_delay_ends_at_the_goal_or_stopped(runs):
    rec = runs('delay')
    error = np.linalg.norm(rec.truth[rec.last] - rec.scenario.desired_features())
    stopped = np.all(rec.applied(rec.last - 1) == 0.0)
    assert error < rec.scenario.params['run.convergence_threshold'] or stopped


def test_dds_nan_feature_message(runs):
    rec = runs('nan')
    assert check_requirements(rec) == {12}
    assert rec.summary['converged']
    assert rec.first_answer(12)[2] == 'stopped: non-finite feature or depth'
    assert {i[0] for i in rec.injected if 'nan' in i[2]} == {12}
    assert_delivered_as_replayed(rec)


def test_dds_burst_of_short_feature_messages(runs):
    rec = runs('short')
    burst = {18, 19, 20, 21, 22}
    assert check_requirements(rec) == burst
    assert rec.summary['converged']
    for k in burst:
        assert rec.first_answer(k)[2] == 'stopped: got 3 features, expected 4'
    assert {i[0] for i in rec.injected if 'short' in i[2]} == burst
    assert all(len(f) == 3 for k, f, _ in rec.delivered if k in burst)


def test_dds_controller_killed_and_restarted(runs):
    rec = runs('kill')
    killed, restarted = rec.nodes['controller_killed_at_step'], rec.nodes['controller_restarted_at_step']
    assert 20 <= killed <= restarted          # the demo polls: the first step >= 20 it sees
    # a process joining mid-run can be found by the bag recorder up to one DDS announcement
    # period (3 s) late, so the first answers of the restarted controller may be missing from
    # the bag (not from the run: the simulator got them, the robot moved, see below)
    first = min(a[0] for a in rec.answers if a[0] >= restarted)
    gap = set(range(restarted, first))
    late = (rec.received[('/vpc/status', first)] - rec.received[('/odom', restarted)]) * 1e-9
    # found at all, and soon: the restart delay (2 s), the controller's start (a few s under
    # load), the simulator's next repeat of the waiting step and one announcement period
    assert late < 15.0, (late, sorted(gap))
    # the demo polls every 20 ms, so the killed controller may answer a few steps past
    # `killed` before the SIGKILL lands; it can land between a command and its status: the
    # simulator then moved on and waits at `restarted`, the robot moved over the step before
    # (checked) but the bag may lack that step's answer. Every other step is answered.
    solved = min(a[0] for a in rec.answers if a[0] >= restarted and a[3].get('mode') != 'stop')
    check_requirements(rec, unrecorded=gap | {restarted - 1}, resent=set(range(restarted, solved + 1)))
    assert rec.summary['converged']
    procs = [p for p in rec.nodes['processes'] if p['node'] == 'vpc_controller']
    assert [(p['exit_code'], p['killed']) for p in procs] == [(-signal.SIGKILL, True), (0, False)]
    # while it was down the simulator kept publishing the step it waited at, and said so
    waiting = {k for k, _, message, _ in rec.repeats if 'published again' in message and k >= killed}
    assert waiting, rec.repeats
    assert rec.logs['vpc_controller.log'].count('--- vpc_demo: vpc_controller restarted ---') == 1
    assert not rec.injected                   # no fault_injector in this run
