"""The pipeline benchmark: the four nodes over DDS in real time, a few steps, and its argument errors."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from vpc_ros.tools.demo import STOPPED

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / 'benchmarks' / 'pipeline_bench.py'
NODES = {'simulator', 'obstacle_sensor', 'feature_extractor', 'vpc_controller'}
STEPS = 20          # /proc counts CPU in 10 ms ticks: enough steps for each node to show some


def bench(*args, timeout=150):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def positive(value):
    return value is not None and math.isfinite(value) and value > 0


@pytest.fixture(scope='module')
def figures(tmp_path_factory):
    out = tmp_path_factory.mktemp('pipeline') / 'pipeline.json'
    # the 16UC1 depth images through DDS too (the default, 32FC1, runs in the end-to-end tests)
    # up to 5 attempts of about 30 s (a run whose cold step the probe missed is made again)
    result = bench('--steps', STEPS, '--repeats', 1, '--json', out, '-p', 'simulator.depth_encoding:=16UC1',
                   timeout=400)
    assert result.returncode == 0, result.stdout + result.stderr
    return json.loads(out.read_text()), result.stdout


def test_the_json_carries_the_pipeline_figures(figures):
    fig, stdout = figures
    for key in ('latency_ms_median', 'latency_ms_p95', 'latency_ms_max', 'publish_ms_median',
                'solve_ms_median', 'transport_ms_median', 'extractor_images_per_s'):
        assert positive(fig[key]), (key, fig[key])
    assert fig['latency_ms_median'] <= fig['latency_ms_p95'] <= fig['latency_ms_max']
    assert 0 < fig['samples'] <= STEPS
    assert fig['iterations_median'] >= 1 and fig['overrides'] == ['simulator.depth_encoding:=16UC1']
    assert fig['samples'] + fig['unanswered_steps'] == fig['steps_counted'] <= STEPS
    assert 'image stamp -> cmd_vel received' in stdout


def test_every_node_ran_in_its_own_process_and_exited_cleanly(figures):
    fig, _ = figures
    (run,) = fig['runs']
    assert {p['node'] for p in run['processes']} == NODES
    for p in run['processes']:
        assert p['exit_code'] in STOPPED and not p['traceback'], p


def test_each_step_is_consistent_in_time(figures):
    """Stamp <= features, pan angle and obstacles published <= cmd_vel published <= received (the
    controller answers a stamp once all three have come, omega06 senses obstacles, or it stops
    naming the first it waited for, in the order it checks them, features, joint_states,
    obstacles: then that one and those after it may come later); the solve fits inside."""
    fig, _ = figures
    (run,) = fig['runs']
    assert len(run['rows']) == fig['samples']
    stamps = [row['stamp_ns'] for row in run['rows']]
    assert stamps == sorted(set(stamps))
    for row in run['rows']:
        assert math.isfinite(row['latency']) and row['publish'] > 0, row
        assert row['publish'] <= row['latency'], row
        waited = row.get('reason') or '' if row.get('mode') == 'stop' else ''
        late = False                             # an input the stop named, or one checked after it
        for before, topic in (('to_features', 'features'), ('to_pan', 'joint_states'),
                              ('to_obstacles', 'obstacles')):
            late = late or f'waiting for {topic}' in waited
            if row[before] is not None and not late:
                assert 0 < row[before] < row['publish'], (before, row)
        if row['solve'] is not None:
            assert 0 < row['solve'] < row['publish'], row
            assert row['transport'] == pytest.approx(row['latency'] - row['solve'])
    # volatile topics: the probe may miss the first steps' while its subscriptions are matched
    heard = [row['to_pan'] is not None and row['to_obstacles'] is not None for row in run['rows']]
    assert heard[-1] and heard == sorted(heard), heard
    for key in ('to_pan_ms_median', 'to_obstacles_ms_median'):
        assert positive(fig[key]), key
    # the first answered step (the cold solve) is measured with the others
    assert run['first_step']['latency'] == run['rows'][0]['latency']


def test_cpu_per_step_is_counted_for_every_process(figures):
    """Each node and the probe use CPU; together no more than the cores give in a step period.

    /proc counts in clock ticks (10 ms on Linux): over 6 steps the obstacle sensor and the
    extractor (2 to 4 ms a step) showed none once in 12 runs; over STEPS they show several."""
    import os
    fig, stdout = figures
    cpu = fig['cpu_ms_per_step']
    assert set(cpu) == NODES | {'benchmark (probe)'}
    assert all(positive(value) for value in cpu.values()), cpu
    # steps are published every period from the simulator's start: a bound on the CPU available
    assert sum(cpu.values()) <= os.cpu_count() * fig['step_period_ms'] * 1.05, cpu
    assert 'CPU per step' in stdout


@pytest.mark.parametrize('args, words', [
    (['--steps', '0'], '--steps must be >= 1'),
    (['--repeats', 'x'], 'invalid int value'),
    (['--config', 'omega99'], 'omega99'),
    (['--domain-id', '300'], '--domain-id must be in 0..232'),
    (['-p', 'simulator.depth_encoding:=mono16'], 'simulator.depth_encoding must be one of'),
    (['-p', 'simulator.mode:=lockstep'], 'simulator.mode is set by the benchmark'),
    (['-p', 'vpc.prediction_horizon'], 'must look like name:=value'),
])
def test_bad_arguments_are_one_line_and_exit_2(args, words):
    result = bench(*args, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and lines[0].startswith('pipeline_bench: error:'), lines


def test_without_depth_image_adds_a_row_beside_the_depth_image_run(tmp_path):
    """--without-depth-image: the same runs on the marker and its pose, under without_depth_image
    with the same fields; the depth-image figures keep their names; the marker is tracked."""
    out = tmp_path / 'pipeline.json'
    result = bench('--config', 'omega07', '--steps', 6, '--repeats', 1, '--no-extractor',
                   '--without-depth-image', '--json', out, timeout=400)
    assert result.returncode == 0, result.stdout + result.stderr
    fig = json.loads(out.read_text())
    other = fig['without_depth_image']
    assert set(other) <= set(fig) and 'latency_ms_median' in fig
    for figures in (fig, other):
        assert positive(figures['latency_ms_median']) and figures['samples'] > 0
    assert other['overrides'] == ['simulator.landmark_style:=marker', 'feature_extractor.detector:=aruco',
                                  'feature_extractor.depth_source:=marker_pose',
                                  'simulator.publish_depth:=false']
    assert 'without a depth image' in result.stdout
    # the extractor's status says which marker pass answered: after the first image, the tracked one
    assert fig['marker_tracked_share'] is None and other['marker_tracked_share'] > 0
    assert 'the marker tracked in' in result.stdout
