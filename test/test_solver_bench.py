"""The solver benchmark's figures file: one configuration with the reference, short."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
KEYS = ('median_ms', 'p95_ms', 'max_ms', 'converged', 'min_obstacle_clearance_m')


@pytest.fixture(scope='module')
def figures(tmp_path_factory):
    out = tmp_path_factory.mktemp('solver_bench') / 'performance.json'
    args = ['--configs', 'omega09', '--reference', 'omega09', '--repeats', '1', '--no-scaling',
            '--no-pipeline', '--json', str(out)]
    result = subprocess.run([sys.executable, str(ROOT / 'benchmarks' / 'solver_bench.py'), *args], cwd=ROOT,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(out.read_text()), result.stdout


def test_the_figures_carry_the_issue_keys_and_a_consistent_ratio(figures):
    fig, stdout = figures
    entry = fig['configs']['omega09']
    for who in ('project', 'solver', 'reference'):
        assert set(KEYS) <= set(entry[who]), who
        assert 0 < entry[who]['median_ms'] <= entry[who]['p95_ms'] <= entry[who]['max_ms'], who
    ratio = entry['reference']['median_ms'] / entry['solver']['median_ms']
    assert entry['median_ratio'] == pytest.approx(ratio)
    assert 'median ratio reference / solver' in stdout
    assert entry['steal_percent'] is None or entry['steal_percent'] >= 0.0
    assert 'hypervisor steal during each configuration: omega09 ' in stdout


def test_steal_is_read_from_proc_stat_as_a_share_of_one_cpu(tmp_path, monkeypatch):
    """steal_mark reads the steal ticks of /proc/stat's cpu line; steal_percent is their growth
    over the wall time between two marks, in % of one CPU; unreadable: None."""
    import os
    monkeypatch.syspath_prepend(str(ROOT / 'benchmarks'))
    from machine import steal_mark, steal_percent
    hz = os.sysconf('SC_CLK_TCK')
    stat = tmp_path / 'stat'
    stat.write_text(f'cpu  4705 0 1338 9870 50 0 12 {3 * hz} 0 0\ncpu0 1 2 3 4 5 6 7 8 9 10\n')
    steal, _ = steal_mark(stat)
    assert steal == pytest.approx(3.0)
    assert steal_percent((2.0, 10.0), (2.5, 12.0)) == pytest.approx(25.0)
    assert steal_mark(tmp_path / 'absent') is None and steal_percent(None, (2.5, 12.0)) is None
    (tmp_path / 'short').write_text('cpu  1 2 3\n')
    assert steal_mark(tmp_path / 'short') is None


def test_the_machine_line_names_the_first_cpus_family_model_and_clock(tmp_path, monkeypatch):
    """machine() takes the first processor's block of /proc/cpuinfo (not the last one's)."""
    monkeypatch.syspath_prepend(str(ROOT / 'benchmarks'))
    from machine import machine
    block = 'processor\t: {}\ncpu family\t: {}\nmodel\t\t: 2\nmodel name\t: AMD EPYC\ncpu MHz\t\t: {}\n'
    info = tmp_path / 'cpuinfo'
    info.write_text(block.format(0, 26, '2695.948') + '\n' + block.format(1, 25, '2000.000') + '\n')
    assert machine(info).startswith('AMD EPYC (family 26, model 2, 2696 MHz), ')
    (tmp_path / 'bare').write_text('processor\t: 0\nmodel name\t: Some CPU\n')
    assert machine(tmp_path / 'bare').startswith('Some CPU, ')
    assert 'cores, Python' in machine(tmp_path / 'absent')


def test_the_solver_runs_before_and_after_the_reference(figures):
    fig, _ = figures
    assert fig['configs']['omega09']['solver']['runs'] == 2
    assert 'runs' not in fig['configs']['omega09']['project']


def test_the_iterations_are_those_of_the_closed_loop(figures):
    """iters: the SQP iterations of all the steps, the cold start's coarse levels included, as
    the same closed loop run here counts them (deterministic); SLSQP's at least one per step."""
    from vpc_ros.core.closed_loop import make_solver, run_closed_loop
    from vpc_ros.core.scenario import load_scenario
    from vpc_ros.tools.run import resolve_config

    fig, _ = figures
    entry = fig['configs']['omega09']
    scenario = load_scenario(resolve_config('omega09'))
    run = run_closed_loop(scenario, solver=make_solver(scenario))
    assert entry['solver']['iterations'] == sum(rec.result.iterations for rec in run.steps)
    assert entry['reference']['iterations'] >= entry['reference']['steps']


def test_pause_idles_before_each_step_outside_the_timed_solve(tmp_path):
    """--pause S sleeps S s before every step of the project and solver loops, untimed: the run
    lasts at least steps x S per loop, while the medians stay far below S; a negative S is a usage
    error."""
    import time
    out, pause = tmp_path / 'paused.json', 0.2        # s: 14 s over the two loops' 69 steps
    args = ['--configs', 'omega03', '--reference', '', '--repeats', '1', '--no-scaling', '--no-pipeline',
            '--pause', str(pause), '--json', str(out)]
    started = time.monotonic()
    result = subprocess.run([sys.executable, str(ROOT / 'benchmarks' / 'solver_bench.py'), *args], cwd=ROOT,
                            capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - started
    assert result.returncode == 0, result.stdout + result.stderr
    fig = json.loads(out.read_text())
    assert fig['pause_s'] == pause
    entry = fig['configs']['omega03']
    assert wall >= pause * (entry['project']['steps'] + entry['solver']['steps'])
    for who in ('project', 'solver'):
        assert entry[who]['median_ms'] < 1e3 * pause / 2, who
    bad = subprocess.run([sys.executable, str(ROOT / 'benchmarks' / 'solver_bench.py'), '--pause', '-1'],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and '--pause must be >= 0' in bad.stderr, bad.stderr


def test_spin_busy_waits_after_the_pause_outside_the_timed_solve(monkeypatch):
    """Paused(solver, S, B) sleeps S s, then keeps the core busy B s (CPU time, not sleep), before
    it calls the solver, which gets the arguments as given."""
    import time
    monkeypatch.syspath_prepend(str(ROOT / 'benchmarks'))
    import solver_bench

    calls = []

    class Solver:
        def solve(self, *args, **kwargs):
            calls.append((time.monotonic(), time.process_time(), args, kwargs))
            return 'result'

    pause, spin = 0.05, 0.1
    wall0, cpu0 = time.monotonic(), time.process_time()
    assert solver_bench.Paused(Solver(), pause, spin).solve(1, deadline=2) == 'result'
    (wall, cpu, args, kwargs), = calls
    assert (args, kwargs) == ((1,), {'deadline': 2})
    assert wall - wall0 >= pause + spin
    # busy, not asleep: a sleep of that long takes next to no CPU time, the spin at least half of
    # it even when other processes share the core
    assert cpu - cpu0 >= spin / 2
    assert cpu - cpu0 < spin + pause / 2      # the pause itself is sleep
    bad = subprocess.run([sys.executable, str(ROOT / 'benchmarks' / 'solver_bench.py'), '--spin', '-1'],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and '--spin must be >= 0' in bad.stderr, bad.stderr


def test_busy_cores_loop_at_the_lowest_priority_and_end_with_the_loops(monkeypatch):
    """--busy-cores: one nice-19 busy process per core while the closed loops run, killed after
    them even when they fail."""
    import os
    monkeypatch.syspath_prepend(str(ROOT / 'benchmarks'))
    import solver_bench

    made, seen, original = [], {}, solver_bench.busy_cores

    def busy_cores():
        made.extend(original())
        return made

    def configs(*args):
        import time
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not all(os.getpriority(os.PRIO_PROCESS, p.pid) == 19
                                                      for p in made):
            time.sleep(0.05)
        seen['nice'] = [os.getpriority(os.PRIO_PROCESS, p.pid) for p in made]
        seen['running'] = [p.poll() is None for p in made]
        raise RuntimeError('the loops failed')

    monkeypatch.setattr(solver_bench, 'busy_cores', busy_cores)
    monkeypatch.setattr(solver_bench, 'configs', configs)
    with pytest.raises(RuntimeError, match='the loops failed'):
        solver_bench.main(['--configs', 'omega03', '--reference', '', '--no-scaling', '--no-pipeline',
                           '--no-many', '--busy-cores'])
    assert len(made) == (os.cpu_count() or 1)
    assert seen == {'nice': [19] * len(made), 'running': [True] * len(made)}
    assert all(p.poll() is not None for p in made)


def test_a_failed_pipeline_run_keeps_the_other_figures(tmp_path, monkeypatch, capsys):
    """When the pipeline cannot give a figure (pipeline_bench.PipelineError), the run says so on
    one line, exits 1 and still writes the closed-loop figures, with the pipeline's error."""
    monkeypatch.syspath_prepend(str(ROOT / 'benchmarks'))
    import pipeline_bench
    import solver_bench

    def fail(*args, **kwargs):
        raise pipeline_bench.ColdStepMissed('the probe missed the first /clock five times')

    monkeypatch.setattr(pipeline_bench, 'pipeline_figures', fail)
    out = tmp_path / 'performance.json'
    code = solver_bench.main(['--configs', 'omega02', '--reference', '', '--repeats', '1', '--no-scaling',
                              '--json', str(out)])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ['solver_bench: pipeline failed: the probe missed the first /clock five times']
    fig = json.loads(out.read_text())
    assert fig['pipeline'] == {'error': 'the probe missed the first /clock five times'}
    assert fig['configs']['omega02']['solver']['converged']


def test_the_report_is_made_from_the_figures_file(figures, tmp_path):
    """--from-json FILE --report MD writes the markdown report (machine, date, command, the table
    rows as printed during the run) from a run's figures, and reads each measured target against
    its bound: a figure past it is NOT MET."""
    fig, stdout = figures
    source = tmp_path / 'performance.json'
    fig['configs']['omega06'] = {who: dict(fig['configs']['omega09'][who], median_ms=2.5)
                                 for who in ('project', 'solver')}
    source.write_text(json.dumps(fig))
    md = tmp_path / 'performance.md'
    script = str(ROOT / 'benchmarks' / 'solver_bench.py')
    result = subprocess.run([sys.executable, script, '--from-json', str(source), '--report', str(md)],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    text = md.read_text()
    assert f'- machine: {fig["machine"]}' in text and f'- date: {fig["date"]}' in text
    rows = [line for line in stdout.splitlines() if line.startswith('omega09 ')]
    assert rows and all(row in text for row in rows)
    assert '| Omega_6 solver median ms | 2.50 | <= 2 | NOT MET |' in text
    ratio = fig['configs']['omega09']['median_ratio']
    assert f'| median ratio reference / solver (least) | {ratio:.2f} | >= 50 | ' \
           f'{"met" if ratio >= 50 else "NOT MET"} |' in text
    bad = subprocess.run([sys.executable, script, '--from-json', str(tmp_path / 'missing.json'),
                          '--report', str(md)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith('solver_bench: cannot make a report'), bad.stderr


def test_the_clutter_and_far_circles_are_as_described(monkeypatch):
    """clutter_circles: Omega_7's two and the others with edges 0.45 m from every other circle's,
    0.8 m from the start's O_r and the goal camera; far_circles: every edge ``corridor`` from the
    straight path and the two."""
    monkeypatch.syspath_prepend(str(ROOT / 'benchmarks'))
    import solver_bench
    circles = solver_bench.clutter_circles(20)
    assert circles.shape == (20, 3) and np.all((circles[2:, 2] >= 0.08) & (circles[2:, 2] <= 0.22))
    np.testing.assert_array_equal(circles[:2].reshape(-1), solver_bench.OMEGA07_CIRCLES)
    gaps = np.hypot(*(circles[:, None, :2] - circles[None, :, :2]).transpose(2, 0, 1)) \
        - circles[:, None, 2] - circles[None, :, 2]
    gaps[0, 1] = gaps[1, 0] = np.inf                  # Omega_7's own two are 0.1 m apart
    assert gaps[~np.eye(20, dtype=bool)].min() >= 0.45 - 1e-3      # rounded to the mm
    for point in ((0.0, -1.5), (4.0, 0.0)):
        assert (np.hypot(*(circles[2:, :2] - point).T) - circles[2:, 2]).min() >= 0.8 - 1e-3
    far = solver_bench.far_circles(500, (-8.0, -1.0, -5.0, 2.0), 1, 0.5)
    assert far.shape == (500, 3) and far[:, 0].max() <= -1.0
    t = np.clip((far[:, :2] - (0.0, -1.5)) @ (4.0, 1.5) / (4.0**2 + 1.5**2), 0.0, 1.0)
    along = np.hypot(*(far[:, :2] - (0.0, -1.5) - t[:, None] * (4.0, 1.5)).T)
    assert (along - far[:, 2]).min() >= 0.5 - 1e-3


@pytest.fixture(scope='module')
def many(tmp_path_factory):
    out = tmp_path_factory.mktemp('solver_bench_many') / 'performance.json'
    args = ['--configs', 'clutter20', '--reference', '', '--repeats', '1', '--no-scaling', '--no-pipeline',
            '--many-room-steps', '3', '--json', str(out)]
    result = subprocess.run([sys.executable, str(ROOT / 'benchmarks' / 'solver_bench.py'), *args], cwd=ROOT,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(out.read_text()), result.stdout


def test_the_20_obstacle_row_and_the_many_obstacles_figures(many):
    """Short form: the 20-obstacle scene (Np = Nc = 40) runs its closed loop to the goal without
    entering a safety zone; the 300-circle ratio is that of its medians; the 3000-circle run
    answers each of its steps, reading the message taking part of the answer."""
    fig, stdout = many
    entry = fig['configs']['clutter20']
    for who in ('project', 'solver'):
        assert entry[who]['converged'] and entry[who]['min_obstacle_clearance_m'] >= 0.1 - 1e-6, who
        assert 0 < entry[who]['median_ms'] <= entry[who]['max_ms'], who
    many_fig = fig['many_obstacles']
    assert (many_fig['two']['circles'], many_fig['behind300']['circles']) == (2, 302)
    medians = (many_fig['behind300']['median_ms'], many_fig['two']['median_ms'])
    assert many_fig['ratio_300'] == pytest.approx(medians[0] / medians[1])
    room = many_fig['room3000']
    assert room['circles'] == 3000 and room['steps'] == 3 and room['time_budget_ms'] == 15.0
    assert 0 < room['read_median_ms'] < room['median_ms'] <= room['max_ms']
    assert 0 <= room['over_budget_steps'] <= 3
    assert 'clutter20    solver' in stdout and '300 behind the start / the two alone' in stdout


def test_the_pipeline_without_a_depth_image_is_read_against_its_target(monkeypatch):
    """The run without a depth image is printed beside the depth-image run and read against its
    4 ms target; a run without it (an older figures file) has no such row."""
    monkeypatch.syspath_prepend(str(ROOT / 'benchmarks'))
    import solver_bench

    fig = {'latency_ms_median': 4.9, 'extractor_images_per_s': 3000.0, 'to_features_ms_median': 2.2,
           'solve_ms_median': 1.7}
    fig['without_depth_image'] = {'latency_ms_median': 4.6, 'to_features_ms_median': 2.1,
                                  'solve_ms_median': 1.8}
    lines = solver_bench.pipeline_lines({'pipeline': fig})
    assert 'without a depth image' in lines[2] and 'median 4.60 ms' in lines[2]
    assert 'features published 2.20 / 2.10 ms' in lines[2] and 'solve 1.70 / 1.80 ms' in lines[2]
    rows = [r for r in solver_bench.target_lines({'pipeline': fig}) if 'without a depth image' in r]
    assert rows == ['| pipeline without a depth image: image stamp to cmd_vel median ms | 4.60 | <= 4 | '
                    'NOT MET |']
    fig['without_depth_image']['latency_ms_median'] = 3.9
    assert any(r.endswith('| 3.90 | <= 4 | met |') for r in solver_bench.target_lines({'pipeline': fig}))
    del fig['without_depth_image']
    assert len(solver_bench.pipeline_lines({'pipeline': fig})) == 3
    assert not [r for r in solver_bench.target_lines({'pipeline': fig}) if 'without a depth image' in r]
