"""The command-line tools as a user runs them: vpc_run and vpc_table1 (installed entry points)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vpc_ros.core.camera import project, world_to_camera
from vpc_ros.core.kinematics import step
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.trajectory_file import read_csv

BIN = Path(sys.executable).parent
SUMMARY_KEYS = {'converged', 'steps', 'final_feature_error_px', 'terminal_feasible_at_start',
                'features_in_bounds_always', 'min_obstacle_clearance_m', 'collision', 'forward_stops',
                'solve_time_ms'}


def run_tool(name, *args, cwd=None):
    return subprocess.run([str(BIN / name), *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_vpc_run_writes_a_consistent_record(tmp_path):
    out = tmp_path / 'o8'
    result = run_tool('vpc_run', 'omega08', '--out', out, '--max-steps', '12',
                      '-p', 'vpc.prediction_horizon:=8', '-p', 'vpc.control_horizon:=8')
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / 'summary.json').read_text())
    assert SUMMARY_KEYS <= summary.keys()
    assert set(summary['solve_time_ms']) == {'median', 'p95', 'max'}
    table = read_csv(out / 'trajectory.csv')
    assert summary['steps'] == 12 and len(table['k']) == 13       # 12 steps and the final state
    # the record is the exact plant: replaying the logged inputs reproduces the logged states,
    # and the logged features are the landmark projected from those states
    scenario = load_scenario(Path(__file__).resolve().parents[1] / 'config' / 'omega08.yaml')
    state = np.array([table[c][0] for c in ('x_r', 'y_r', 'theta_r', 'theta_p')])
    for k in range(12):
        logged = np.array([table[c][k] for c in ('x_r', 'y_r', 'theta_r', 'theta_p')])
        np.testing.assert_allclose(logged, state, atol=1e-9)
        feats, _ = project(world_to_camera(scenario.mounting.camera_matrix(state), scenario.landmark),
                           scenario.intrinsics.focal_length)
        logged_feats = np.array([[table[f'{a}{j + 1}'][k] for a in 'XY'] for j in range(4)])
        np.testing.assert_allclose(logged_feats, feats, atol=1e-6)
        q = np.array([table[c][k] for c in ('v', 'omega_r', 'omega_p')])
        assert np.all(q >= np.array([0.0, -0.1, -0.1]) - 1e-12) and np.all(q <= [0.4, 0.1, 0.1])
        state = step(state, q, scenario.delta_t)
    preds = read_csv(out / 'predictions.csv')
    assert len(preds['k']) == 12 * 8
    for fig in ('top_view', 'image_plane', 'inputs'):
        assert (out / f'{fig}.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


@pytest.mark.parametrize('args, needle', [
    (['no_such_file.yaml'], 'neither a file nor a shipped scenario'),
    (['omega03', '-p', 'vpc.no_such_parameter:=1'], "unknown parameter 'vpc.no_such_parameter'"),
    (['omega03', '-p', 'sampling_time:=1'], 'write 1.0, not 1'),
    (['omega03', '-p', 'vpc.control_horizon:=50'], 'vpc.control_horizon must be in [1'),
    (['omega03', '-p', 'vpc.prediction_model:=magic'], 'vpc.prediction_model must be one of'),
    (['omega03', '-p', 'goal.camera_pose:=[1.0, 2.0]'], 'goal.camera_pose must have 3 values'),
])
def test_vpc_run_bad_configuration_is_one_clear_line(args, needle, tmp_path):
    result = run_tool('vpc_run', *args, '--out', tmp_path / 'x')
    assert result.returncode == 2
    assert needle in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and 'Traceback' not in result.stderr
    assert not (tmp_path / 'x').exists()


def test_vpc_run_malformed_yaml(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    sampling_time: [0.5\n')
    result = run_tool('vpc_run', bad, '--out', tmp_path / 'x')
    assert result.returncode == 2
    assert 'not valid YAML' in result.stderr and 'Traceback' not in result.stderr


def test_vpc_table1_reports_one_configuration(tmp_path):
    result = run_tool('vpc_table1', '--out', tmp_path, '--only', 'omega03', '--jobs', '1')
    assert result.returncode == 0, result.stderr
    report = (tmp_path / 'table1.md').read_text()
    summary = json.loads((tmp_path / 'table1' / 'omega03' / 'summary.json').read_text())
    row = next(line for line in report.splitlines() if line.startswith('| Omega_3 | 40 | 40'))
    assert f'| {summary["steps"]} |' in row
    verdict = next(line for line in report.splitlines() if line.startswith('| Omega_3 | goal'))
    expected = summary['converged'] and summary['terminal_reachable_at_start']
    assert verdict.endswith('| yes |' if expected else '| **no** |')
    assert (tmp_path / 'table1' / 'omega03' / 'top_view.png').exists()


def test_vpc_table1_rejects_unknown_configuration(tmp_path):
    result = run_tool('vpc_table1', '--out', tmp_path, '--only', 'omega11')
    assert result.returncode == 2 and 'omega11' in result.stderr and 'Traceback' not in result.stderr


def test_vpc_demo_counts_a_node_cut_short_at_the_stop_as_stopped():
    """nodes.json's verdicts: 0, -SIGINT and -SIGALRM (the node's own teardown deadline) are
    stops; the controller killed on purpose is marked; anything else crashed."""
    import signal

    from vpc_ros.tools.demo import Restart, node_exits
    restart = Restart(kill_step=20, after=2.0, killed_at_step=20, restarted_at_step=24)
    codes = [('simulator', -signal.SIGALRM), ('obstacle_sensor', -signal.SIGINT),
             ('feature_extractor', 1), ('vpc_controller', -signal.SIGKILL), ('vpc_controller', 0)]
    processes, crashed = node_exits(codes, restart)
    assert crashed == {'feature_extractor': 1}
    assert [p['killed'] for p in processes] == [False, False, False, True, False]
    assert [p['exit_code'] for p in processes] == [c for _, c in codes]
    # without the restart, the SIGKILL is a crash
    assert node_exits(codes)[1] == {'feature_extractor': 1, 'vpc_controller': -signal.SIGKILL}
