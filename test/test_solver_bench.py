"""The solver benchmark's figures file: one configuration with the reference, short."""

import json
import subprocess
import sys
from pathlib import Path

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


def test_the_solver_runs_before_and_after_the_reference(figures):
    fig, _ = figures
    assert fig['configs']['omega09']['solver']['runs'] == 2
    assert 'runs' not in fig['configs']['omega09']['project']
