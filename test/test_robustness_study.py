"""benchmarks/robustness_study.py: its figures against independent recomputations.

Clearance and collisions are recomputed from the hand geometry of the motion
(straight segments and circular arcs, densely sampled), features with the
conftest pinhole camera, forward stops by counting the definition on the
commands; the closed loops are replayed from the recorded starts and noise seeds.
A small horizon (Np = Nc = 8) and 40 steps keep the runs short.
"""

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import pinhole, points_in_camera
from vpc_ros.core.closed_loop import Run, StepRecord, make_controller, run_closed_loop
from vpc_ros.core.scenario import load_params

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'benchmarks'))

import robustness_study as rs  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'omega07.yaml'
SMALL = ['vpc.prediction_horizon:=8', 'vpc.control_horizon:=8']


@pytest.fixture(scope='module')
def params():
    return load_params(CONFIG, SMALL)


@pytest.fixture(scope='module')
def scene(params):
    return rs.with_start(params, params['robot.initial_pose'])


# -- independent geometry ------------------------------------------------------------------

def path_points(state, q, delta_t, n=20000):
    """O_r along one period of constant input, from the circle (or line) it follows (n + 1 points)."""
    x, y, th = state[:3]
    v, w = q[0], q[1]
    t = np.linspace(0.0, delta_t, n + 1)
    if w == 0.0:
        return np.column_stack((x + v * t * np.cos(th), y + v * t * np.sin(th)))
    radius = v / w                                   # signed: the centre is to the left for w > 0
    cx, cy = x - radius * np.sin(th), y + radius * np.cos(th)
    return np.column_stack((cx + radius * np.sin(th + w * t), cy - radius * np.cos(th + w * t)))


def true_clearance(states, commands, delta_t, obstacles, robot_radius):
    pts = np.vstack([path_points(s, q, delta_t) for s, q in zip(states, commands)])
    d = np.linalg.norm(pts[:, None, :] - np.asarray(obstacles)[None, :, :2], axis=-1)
    return float((d - np.asarray(obstacles)[None, :, 2] - robot_radius).min())


def end_of(state, q, delta_t):
    p = path_points(state, q, delta_t, 1)[-1]
    return np.array([p[0], p[1], state[2] + q[1] * delta_t, state[3] + q[2] * delta_t])


def count_forward_stops(v, stop_speed):
    """The definition: v below stop_speed after exceeding 5 stop_speed, then above it again."""
    stops, state = 0, 'idle'
    for value in v:
        if value > 5 * stop_speed:
            stops += state == 'stopped'
            state = 'moving'
        elif value < stop_speed and state == 'moving':
            state = 'stopped'
    return stops


# -- arc clearance ---------------------------------------------------------------------------

def test_straight_pass_between_samples_is_a_collision():
    """0.4 m/s along +x for two periods; a small disc at x = 0.3 m, half-way through the second one.

    At the sampling instants (x = 0, 0.2, 0.4) the discs are 9 mm apart; at x = 0.3
    they overlap by 1 cm (centre distance 0.25 m < r_o + r_r = 0.26 m).
    """
    obstacles = np.array([[0.3, 0.25, 0.01]])
    q = np.array([[0.4, 0.0, 0.0]] * 2)
    states = np.array([[0.0, 0.0, 0.0, 0.0], [0.2, 0.0, 0.0, 0.0]])
    final = np.array([0.4, 0.0, 0.0, 0.0])
    at_steps = rs.arc_clearance(obstacles, 0.25, states, q, 0.5, final, samples=0)
    assert at_steps == pytest.approx(np.hypot(0.1, 0.25) - 0.26, abs=1e-12)
    assert at_steps > 0
    along = rs.arc_clearance(obstacles, 0.25, states, q, 0.5, final)
    assert along == pytest.approx(-0.01, abs=1e-12)                      # x = 0.3 is a sample
    assert true_clearance(states, q, 0.5, obstacles, 0.25) == pytest.approx(-0.01, abs=1e-9)


@pytest.mark.parametrize('omega', [0.1, -0.1, 1.0, 1e-9])
def test_arc_clearance_against_dense_geometry(omega):
    rng = np.random.default_rng(3)
    state = np.array([0.2, -0.4, 0.3, 0.1])
    states, commands = [], []
    for _ in range(6):
        q = np.array([rng.uniform(0.1, 0.4), omega, 0.05])
        states.append(state)
        commands.append(q)
        state = end_of(state, q, 0.5)
    obstacles = np.array([[1.0, 0.2, 0.3], [0.5, -1.0, 0.2], [2.0, 0.5, 0.1]])
    got = rs.arc_clearance(obstacles, 0.25, states, commands, 0.5, state)
    truth = true_clearance(states, commands, 0.5, obstacles, 0.25)
    # samples every v T / 10 along the path: the least clearance is missed by at most half of that
    assert truth - 1e-9 <= got <= truth + 0.4 * 0.5 / (2 * rs.ARC_SAMPLES)
    at_steps = rs.arc_clearance(obstacles, 0.25, states, commands, 0.5, state, samples=0)
    xy = np.vstack([np.array(states)[:, :2], state[:2]])
    exact = (np.linalg.norm(xy[:, None] - obstacles[None, :, :2], axis=-1) - obstacles[:, 2] - 0.25).min()
    assert at_steps == pytest.approx(exact, abs=1e-9)


def test_arc_clearance_without_steps_or_obstacles():
    obstacles = np.array([[1.0, 0.0, 0.2]])
    assert rs.arc_clearance(obstacles, 0.25, [], [], 0.5, [0.0, 0.0, 0.0, 0.0]) == pytest.approx(0.55)
    assert rs.arc_clearance(np.zeros((0, 3)), 0.25, [], [], 0.5, [0.0, 0.0, 0.0, 0.0]) is None


# -- per-run record on a constructed trajectory -------------------------------------------------

def test_run_record_on_a_constructed_run(scene):
    """Straight along y = -0.8 m into the first obstacle of omega07 (centre (1.7, -0.8), r 0.3 m)."""
    v = [0.4, 0.4, 0.01, 0.01, 0.4, 0.4, 0.0]          # one forward stop: slowed, then moved again
    modes = ['vpc', 'vpc', 'fallback', 'fallback', 'vpc', 'recovery', 'stop']
    solver = ['solved', 'max_iterations', 'qp_failed', 'constraints_violated', 'solved', None, 'qp_failed']
    state = np.array([0.6, -0.8, 0.0, 0.0])
    run = Run(scene, scene.desired_features())
    for k, (vk, mode, status) in enumerate(zip(v, modes, solver)):
        q = np.array([vk, 0.0, 0.0])
        feats = pinhole(points_in_camera(state, scene.mounting, scene.landmark),
                        scene.intrinsics.focal_length)[0]
        if k == 3:
            feats = feats + [0.0, 400.0]                   # a measurement outside the image
        result = SimpleNamespace(command=q, status=f'{mode}: x', mode=mode, solver_status=status,
                                 iterations=k % 3)
        run.steps.append(StepRecord(k, state.copy(), feats, 0.0, 2, result))
        state = end_of(state, q, scene.delta_t)
    run.final_state = state
    run.final_features = pinhole(points_in_camera(state, scene.mounting, scene.landmark),
                                 scene.intrinsics.focal_length)[0]
    rec = rs.run_record(scene, run)
    states = [r.state for r in run.steps]
    commands = [r.result.command for r in run.steps]
    arc = true_clearance(states, commands, scene.delta_t, scene.obstacles, 0.25)
    assert rec['min_arc_clearance_m'] == pytest.approx(arc, abs=0.4 * 0.5 / (2 * rs.ARC_SAMPLES))
    xy = np.vstack([np.array(states)[:, :2], state[:2]])
    at_steps = (np.linalg.norm(xy[:, None] - scene.obstacles[None, :, :2], axis=-1)
                - scene.obstacles[:, 2] - 0.25).min()
    assert rec['min_clearance_m'] == pytest.approx(at_steps, abs=1e-12)
    assert arc < 0 and rec['collision']             # O_r ends 0.29 m from the centre, < r_o + r_r
    assert rec['safety_zone_entered']
    assert rec['steps'] == 7 and rec['converged'] is False and rec['final_state'] == list(state)
    error = np.linalg.norm(run.final_features - scene.desired_features())
    assert rec['final_feature_error_px'] == pytest.approx(error, rel=1e-12)
    assert rec['forward_stops'] == count_forward_stops(v, scene.params['run.forward_stop_speed']) == 1
    assert rec['modes'] == {'vpc': 3, 'fallback': 2, 'recovery': 1, 'stop': 1}
    assert rec['failed_solves'] == 3
    assert rec['view_lost'] is True
    assert rec['sqp_iterations'] == 0 + 1 + 2 + 0 + 1 + 2 + 0 and rec['max_step_iterations'] == 2


def test_summarise_counts_and_statistics():
    def rec(conv, coll, zone, clear, steps, final, stops, modes, failed=0, lost=False):
        return {'converged': conv, 'collision': coll, 'safety_zone_entered': zone, 'min_clearance_m': clear,
                'min_arc_clearance_m': None if clear is None else clear - 0.01, 'steps': steps,
                'final_feature_error_px': final, 'forward_stops': stops, 'failed_solves': failed,
                'modes': dict(zip(rs.MODES, modes)), 'view_lost': lost, 'wall_s': 2.0,
                'sqp_iterations': 2 * steps, 'max_step_iterations': steps // 10}
    records = [rec(True, False, False, 0.12, 50, 0.9, 0, (50, 0, 0, 0)),
               rec(True, True, True, -0.02, 60, 0.5, 2, (55, 5, 0, 0), failed=5),
               rec(False, False, True, 0.05, 400, 30.0, 1, (390, 0, 8, 2), lost=True),
               rec(False, False, False, 0.3, 400, 12.0, 3, (400, 0, 0, 0))]
    s = rs.summarise(records, 0.1)
    assert s['runs'] == 4 and s['success_rate'] == 0.25 and s['converged'] == 2
    assert s['collisions'] == 1 and s['safety_zone_entered'] == 2
    assert s['min_clearance_m'] == -0.02 and s['median_min_clearance_m'] == pytest.approx(0.085)
    assert s['min_arc_clearance_m'] == pytest.approx(-0.03)
    assert s['steps_median'] == 230 and s['steps_max'] == 400
    assert s['final_error_px_median'] == pytest.approx(6.45) and s['final_error_px_max'] == 30.0
    assert s['final_error_px_p95'] == pytest.approx(12.0 + 0.85 * 18.0)      # linear interpolation
    assert s['forward_stops_mean'] == 1.5 and s['forward_stops_max'] == 3
    assert (s['runs_with_fallback'], s['runs_with_recovery'], s['runs_with_stop']) == (1, 1, 1)
    assert s['stop_steps'] == 2 and s['recovery_steps'] == 8 and s['vpc_steps'] == 895
    assert s['runs_with_failed_solves'] == 1 and s['view_lost'] == 1
    assert s['sqp_iterations_per_step'] == 2.0 and s['max_step_iterations'] == 40
    row = rs.table_row('noisy', s)
    assert row.split()[:6] == ['noisy', '4', '25%', '2', '1', '2']


# -- start draws and noise --------------------------------------------------------------------

def in_view_and_clear(scene, state):
    """Independent acceptance: every point in the image and in front, O_r outside the safety zones."""
    feats, depth = pinhole(points_in_camera(state, scene.mounting, scene.landmark),
                           scene.intrinsics.focal_length)
    half = np.array([scene.intrinsics.height, scene.intrinsics.width]) / 2.0
    if np.any(depth < scene.settings.min_depth) or np.any(np.abs(feats) > half):
        return 'view'
    dist = np.linalg.norm(scene.obstacles[:, :2] - state[:2], axis=1) - scene.obstacles[:, 2] - 0.25
    return 'safety' if dist.min() < scene.settings.safety_distance else None


@pytest.mark.parametrize('seed', range(6))
def test_draw_start_is_the_first_acceptable_uniform_draw(scene, seed):
    start, rejected = rs.draw_start(scene, np.random.default_rng(seed))
    replay = np.random.default_rng(seed)
    low = [r[0] for r in rs.START_REGION.values()]
    high = [r[1] for r in rs.START_REGION.values()]
    expected = {}
    while True:
        state = replay.uniform(low, high)
        why = in_view_and_clear(scene, state)
        if why is None:
            break
        expected[why] = expected.get(why, 0) + 1
    np.testing.assert_array_equal(start, state)
    assert dict(rejected) == expected
    assert np.all(start >= low) and np.all(start <= high)


def test_safety_zone_starts_are_rejected(scene):
    inside = np.array([1.7 - 0.3 - 0.25 - 0.05, -0.8, 0.0, 0.15])    # 5 cm from the disc, < d_s
    assert in_view_and_clear(scene, inside) == 'safety' == rs.start_problem(scene, inside)
    behind = np.array([0.0, -1.5, np.pi, 0.0])
    assert rs.start_problem(scene, behind) == 'view'


def test_noisy_measurements_statistics():
    seen = []
    inner = SimpleNamespace(solve=lambda f, z, thp, obs: seen.append((f, z, thp, obs)) or 'result',
                            settings='inner settings')
    noisy = rs.NoisyMeasurements(inner, 1.0, 0.05, np.random.default_rng(1))
    features, depth, obstacles = np.zeros((4, 2)), np.full(4, 3.0), np.array([[1.0, 2.0, 0.3]])
    for _ in range(2000):
        assert noisy.solve(features, depth, 0.25, obstacles) == 'result'
    f = np.array([s[0] for s in seen])
    z = np.array([s[1] for s in seen]) / 3.0 - 1.0
    assert abs(f.mean()) < 0.05 and abs(f.std() - 1.0) < 0.05        # 8000 samples: ~5 sigma bounds
    assert abs(z.mean()) < 0.0025 and abs(z.std() - 0.05) < 0.0025
    assert abs(np.corrcoef(f[:, 0, 0], f[:, 1, 1])[0, 1]) < 0.1         # independent coordinates
    assert all(s[2] == 0.25 and s[3] is obstacles for s in seen)
    assert np.all(features == 0.0) and np.all(depth == 3.0)              # inputs untouched
    assert noisy.settings == 'inner settings'                            # other attributes delegate


# -- the study end to end ----------------------------------------------------------------------

def test_run_study_against_replayed_runs(params):
    study = rs.run_study(str(CONFIG), runs=3, seed=5, jobs=1, max_steps=40, overrides=SMALL)
    assert study['draws'] == 3 + sum(study['rejected'].values())
    for result in study['runs']:
        scenario = rs.with_start(params, result['start'])
        for condition, rec in result['conditions'].items():
            controller = make_controller(scenario)
            if condition == 'noisy':
                controller = rs.NoisyMeasurements(controller, 1.0, 0.05,
                                                  np.random.default_rng(result['noise_seed']))
            run = run_closed_loop(scenario, max_steps=40, solver=controller)
            states = [r.state for r in run.steps]
            commands = [r.result.command for r in run.steps]
            final = pinhole(points_in_camera(run.final_state, scenario.mounting, scenario.landmark),
                            scenario.intrinsics.focal_length)[0]
            error = float(np.linalg.norm(final - scenario.desired_features()))
            assert rec['steps'] == len(run.steps) <= 40
            assert rec['final_feature_error_px'] == pytest.approx(error, abs=1e-6)
            assert rec['converged'] == (error < scenario.params['run.convergence_threshold'])
            assert rec['within_2px'] == (error < 2.0 and not rec['collision'])
            stalled = sum(str(r.result.reason).startswith('stalled') for r in run.steps)
            assert rec['stall_steps'] == stalled and rec['filter_resets'] is None
            arc = true_clearance(states, commands, scenario.delta_t, scenario.obstacles, 0.25)
            assert rec['min_arc_clearance_m'] == pytest.approx(arc, abs=0.4 * 0.5 / (2 * rs.ARC_SAMPLES))
            assert rec['collision'] == (rec['min_arc_clearance_m'] < 0)
            v = [q[0] for q in commands]
            assert rec['forward_stops'] == count_forward_stops(v, scenario.params['run.forward_stop_speed'])
            assert sum(rec['modes'].values()) == rec['steps']
            iterations = [r.result.iterations for r in run.steps]
            assert (rec['sqp_iterations'], rec['max_step_iterations']) == (sum(iterations), max(iterations))
    for condition, summary in study['summary'].items():
        records = [r['conditions'][condition] for r in study['runs']]
        assert summary['runs'] == 3
        assert summary['converged'] == sum(r['converged'] for r in records)
        assert summary['success_rate'] == pytest.approx(
            np.mean([r['converged'] and not r['collision'] for r in records]))
        assert summary['final_error_px_max'] == max(r['final_feature_error_px'] for r in records)


def test_results_do_not_depend_on_jobs():
    one = rs.run_study(str(CONFIG), runs=2, seed=7, jobs=1, conditions=('exact',), max_steps=6,
                       overrides=SMALL)
    two = rs.run_study(str(CONFIG), runs=2, seed=7, jobs=2, conditions=('exact',), max_steps=6,
                       overrides=SMALL)
    for a, b in zip(one['runs'], two['runs']):
        assert a['start'] == b['start'] and a['noise_seed'] == b['noise_seed']
        ra, rb = ({k: v for k, v in r['conditions']['exact'].items() if k != 'wall_s'} for r in (a, b))
        assert ra == rb


@pytest.mark.parametrize('args, needle', [
    (['--runs', '0'], '--runs must be >= 1'),
    (['--jobs', '0'], '--jobs must be >= 1'),
    (['--conditions', 'noisy,foggy'], '--conditions must be'),
    (['--feature-noise', '-1'], '--feature-noise must be'),
    (['--depth-noise', 'nan'], '--depth-noise must be'),
    (['--config', 'no_such_scene'], 'neither a file nor a shipped scenario'),
    (['-p', 'vpc.no_such:=1'], "unknown parameter 'vpc.no_such'"),
    (['--controller', 'fancy'], 'invalid choice'),
    (['--from-json', 'no_such.json'], '--from-json needs --report'),
    (['--from-json', 'no_such.json', '--report', 'r.md'], '--from-json: [Errno 2]'),
])
def test_bad_arguments_are_one_line_and_exit_2(capsys, args, needle):
    with pytest.raises(SystemExit) as exc:
        rs.main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and needle in err and err.startswith('robustness_study: error: ')


def test_the_report_is_the_printed_result(tmp_path, capsys):
    """--json and --report of one short run: the report holds the machine, date, command and
    exactly the lines the run printed, made from the JSON's figures."""
    import json

    out, md = tmp_path / 'study.json', tmp_path / 'robustness.md'
    args = ['--config', str(CONFIG), '--runs', '2', '--jobs', '1', '--conditions', 'exact',
            '--max-steps', '4', '--json', str(out), '--report', str(md),
            *[a for o in SMALL for a in ('-p', o)]]
    assert rs.main(args) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    study = json.loads(out.read_text())
    text = md.read_text()
    assert f'- machine: {study["machine"]}' in text and f'- date: {study["date"]}' in text
    assert '--runs 2' in text and all(line in text for line in printed)
    row = next(line for line in printed if line.startswith('exact '))
    assert row == rs.table_row('exact', study['summary']['exact'])


def test_each_condition_has_its_noise_and_the_errors_are_recorded():
    """feature: pixel noise alone (depths untouched, bit for bit), depth: depth noise alone; the
    recorded errors are the measured and fed values minus the exact ones, by hand."""
    assert rs.condition_noise('noisy', 1.0, 0.05) == (1.0, 0.05)
    assert rs.condition_noise('exact', 1.0, 0.05) == (0.0, 0.0)
    assert rs.condition_noise('feature', 1.0, 0.05) == (1.0, 0.0)
    assert rs.condition_noise('depth', 1.0, 0.05) == (0.0, 0.05)
    seen = []
    fed = (np.full((4, 2), 0.5), np.full(4, 2.2))             # what a filter would feed the VPC
    inner = SimpleNamespace(solve=lambda f, z, thp, obs: seen.append((f, z)) or 'r', estimate=fed)
    features, depth = np.zeros((4, 2)), np.full(4, 2.0)
    only_f = rs.NoisyMeasurements(inner, *rs.condition_noise('feature', 1.0, 0.05), np.random.default_rng(3))
    only_f.solve(features, depth, 0.0, ())
    np.testing.assert_array_equal(seen[-1][1], depth)
    assert np.all(seen[-1][0] != 0.0)
    only_z = rs.NoisyMeasurements(inner, *rs.condition_noise('depth', 1.0, 0.05), np.random.default_rng(3))
    only_z.solve(features, depth, 0.0, ())
    np.testing.assert_array_equal(seen[-1][0], features)
    assert np.all(seen[-1][1] != depth)
    e = only_z.errors
    np.testing.assert_allclose(e['raw_px'][0], 0.0)
    np.testing.assert_allclose(e['raw_depth'][0], np.abs(seen[-1][1] / depth - 1.0))
    np.testing.assert_allclose(e['estimate_px'][0], np.hypot(0.5, 0.5))
    np.testing.assert_allclose(e['estimate_depth'][0], 0.1)
    figures = only_z.error_figures()
    assert figures['estimate_depth_median'] == pytest.approx(0.1)
    assert figures['raw_px_p95'] == 0.0


def test_a_report_of_several_studies(tmp_path, capsys):
    """--from-json: an overview row per study and condition, then each study's printed table."""
    import json

    files = []
    for seed in (2, 3):
        out = tmp_path / f'study{seed}.json'
        args = ['--config', str(CONFIG), '--runs', '1', '--jobs', '1', '--conditions', 'exact,depth',
                '--seed', str(seed), '--max-steps', '3', '--json', str(out),
                *[a for o in [*SMALL, 'landmark_filter.enabled:=true'] for a in ('-p', o)]]
        assert rs.main(args) == 0
        files.append(out)
    printed = capsys.readouterr().out
    md = tmp_path / 'robustness.md'
    assert rs.main(['--from-json', *map(str, files), '--report', str(md)]) == 0
    text = md.read_text()
    studies = [json.loads(f.read_text()) for f in files]
    for study in studies:
        assert f'## Seed {study["seed"]}, with the landmark filter: exact, depth' in text
        for condition, s in study['summary'].items():
            assert f'| {study["seed"]} | yes | no | {condition} | 1 | {s["converged"]} ' in text
            assert rs.table_row(condition, s) in text and rs.table_row(condition, s) in printed
    assert 'with the landmark filter' in text
    # a study with the escape too is labelled so in its heading and its row
    studies[0]['overrides'] = [*studies[0].get('overrides', []), 'vpc.escape.enabled:=true']
    text = rs.report(*studies)
    assert f'## Seed {studies[0]["seed"]}, with the landmark filter and the escape: exact, depth' in text
    assert f'| {studies[0]["seed"]} | yes | yes | exact | 1 |' in text
    assert f'| {studies[1]["seed"]} | yes | no | exact | 1 |' in text
