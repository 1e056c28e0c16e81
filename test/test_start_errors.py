"""Bad input at start: every executable prints one line naming the culprit and exits 2.

The cases of the "faults and bad input" list that test_scenario.py (core) and
test_tools.py (vpc_run) do not already cover, run as a user runs them: the
installed executables in a subprocess.
"""

import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
CONFIG = Path(__file__).resolve().parents[1] / 'config'
MALFORMED = '/**:\n  ros__parameters:\n    sampling_time: [0.5\n'


def run(name, *args):
    env = {**os.environ, 'ROS_DOMAIN_ID': str(random.randrange(100, 200)),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    return subprocess.run([str(BIN / name), *map(str, args)], capture_output=True, text=True, env=env,
                          timeout=120)


def assert_one_line(result, program, needle):
    assert result.returncode == 2, (result.returncode, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and 'Traceback' not in result.stderr, result.stderr
    assert lines[0].startswith(f'{program}: error: ') and needle in lines[0], lines[0]


@pytest.mark.parametrize('override, needle', [
    ('vpc.prediction_horizon:=0', 'parameter vpc.prediction_horizon must be >= 1; got 0'),
    ('robot.linear_velocity_bounds:=[0.4, 0.0]',
     'parameter robot.linear_velocity_bounds must be [min, max] with min <= max; got [0.4, 0.0]'),
    ('robot.radius:=-0.1', 'parameter robot.radius must be >= 0; got -0.1'),
    ('vpc.terminal_constraint.threshold:=0.0', 'parameter vpc.terminal_constraint.threshold must be > 0'),
    ('goal.camera_pose:=[6.0, 0.0, 0.0]', 'parameter goal.camera_pose: a landmark point is behind'),
])
def test_vpc_run_rejects_bad_values(override, needle, tmp_path):
    result = run('vpc_run', 'omega07', '--out', tmp_path / 'x', '-p', override)
    assert_one_line(result, 'vpc_run', needle)
    assert not (tmp_path / 'x').exists()


@pytest.mark.parametrize('program', ('vpc_plot', 'vpc_demo'))
def test_tools_reject_a_missing_or_malformed_file_and_an_unknown_name(program, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(MALFORMED)
    lead = [tmp_path / 'no_bag'] if program == 'vpc_plot' else []
    out = ['--out', tmp_path / 'out']
    assert_one_line(run(program, *lead, tmp_path / 'missing.yaml', *out), program,
                    'is neither a file nor a shipped scenario')
    assert_one_line(run(program, *lead, bad, *out), program, f'params file {bad} is not valid YAML')
    assert_one_line(run(program, *lead, 'omega07', '-p', 'vpc.no_such:=1.0', *out), program,
                    "unknown parameter 'vpc.no_such'")
    assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize('args, needle', [
    (['--params-file', CONFIG / 'omega07.yaml', '-p', 'vpc.control_horizon:=61'],
     'parameter vpc.control_horizon must be in [1, vpc.prediction_horizon=60]; got 61'),
    (['--params-file', CONFIG / 'omega07.yaml', '-p', 'vpc.no_such:=1.0'], "unknown parameter 'vpc.no_such'"),
    (['--params-file', 'MISSING'], 'cannot read params file'),
    (['--params-file', 'MALFORMED'], 'is not valid YAML'),
    (['--params-file', CONFIG / 'omega07.yaml', '-p', 'vpc.prediction_horizon:=['],
     "override vpc.prediction_horizon: value '[' is not valid YAML"),
])
def test_the_controller_node_rejects_bad_parameters(args, needle, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(MALFORMED)
    args = [{'MISSING': tmp_path / 'missing.yaml', 'MALFORMED': bad}.get(a, a) for a in args]
    assert_one_line(run('vpc_controller', '--ros-args', *args), 'vpc_controller', needle)
