"""benchmarks/soak.py: thousands of control steps in one process, memory and step time per window.

The soak runs omega07 with a short horizon (Np = Nc = 10 instead of 60) so that
2000 steps take well under a minute; the full soak (10 000 steps, Np = 60) is
the benchmark's default.  Bounds are generous, to catch a leak or a slowdown,
not noise: between-run RSS growth < 50 MiB and the last window's median step
time < 3 x the first's (CPU time of the process, so that other processes on
the machine do not count; the wall time is reported too).  The window figures
are recomputed from the raw per-step times.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

from vpc_ros.core.scenario import load_params

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'benchmarks'))

import soak  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'omega07.yaml'
STEPS, WINDOW = 2000, 400


@pytest.fixture(scope='module')
def result():
    params = load_params(CONFIG, ['vpc.prediction_horizon:=10', 'vpc.control_horizon:=10'])
    return soak.soak(params, STEPS, WINDOW, seed=1)


def test_soak_runs_every_step_and_restarts(result):
    assert len(result['step_ms']) == len(result['step_cpu_ms']) == STEPS
    assert result['runs'] >= 2 and result['converged_runs'] >= 1
    ends = sorted(result['rss_between_runs'])
    assert ends[-1] == STEPS and len(ends) == result['runs']
    assert [(w['start_step'], w['end_step']) for w in result['windows']] == \
        [(lo, lo + WINDOW) for lo in range(0, STEPS, WINDOW)]


def test_window_figures_from_the_raw_times(result):
    t, cpu = np.asarray(result['step_ms']), np.asarray(result['step_cpu_ms'])
    between = result['rss_between_runs']
    for w in result['windows']:
        chunk = t[w['start_step']:w['end_step']]
        assert w['median_ms'] == pytest.approx(np.median(chunk))
        assert w['p95_ms'] == pytest.approx(np.percentile(chunk, 95))
        assert w['max_ms'] == chunk.max()
        assert w['cpu_median_ms'] == pytest.approx(np.median(cpu[w['start_step']:w['end_step']]))
        ended = [k for k in between if w['start_step'] < k <= w['end_step']]
        assert w['runs_ended'] == len(ended)
        assert w['rss_between_runs_mib'] == (between[max(ended)] if ended else None)
        assert w['rss_max_mib'] > 0


def test_no_growth_of_memory_or_step_time(result):
    mem = [w['rss_between_runs_mib'] for w in result['windows'] if w['rss_between_runs_mib'] is not None]
    assert len(mem) >= 2
    assert mem[-1] - mem[0] < 50.0, mem
    medians = [w['cpu_median_ms'] for w in result['windows']]
    assert medians[-1] < 3.0 * medians[0], medians
    v = soak.verdict(result['windows'], memory_bound=50.0, time_ratio=3.0)
    assert not v['memory_grows'] and not v['time_grows'], v


def test_verdict_on_constructed_windows():
    """Linear RSS growth of 10 MiB per 1000 steps and a step time doubling over the soak."""
    windows = [{'end_step': 1000 * (i + 1), 'cpu_median_ms': 10.0 * (1 + i / 9),
                'rss_between_runs_mib': 100.0 + 10.0 * i} for i in range(10)]
    v = soak.verdict(windows, memory_bound=50.0, time_ratio=1.5)
    assert v['rss_growth_mib'] == pytest.approx(90.0)
    assert v['rss_fit_growth_mib'] == pytest.approx(90.0)
    assert v['rss_slope_mib_per_1000_steps'] == pytest.approx(10.0)
    assert v['time_ratio_last_first'] == pytest.approx(2.0)
    assert v['time_fit_ratio'] == pytest.approx(2.0)
    assert v['memory_grows'] and v['time_grows']
    flat = [dict(w, cpu_median_ms=10.0, rss_between_runs_mib=100.0) for w in windows]
    flat[3]['rss_between_runs_mib'] = None                  # a window in which no run ended
    v = soak.verdict(flat, memory_bound=50.0, time_ratio=1.5)
    assert v['rss_growth_mib'] == 0.0 and v['time_ratio_last_first'] == 1.0
    assert not v['memory_grows'] and not v['time_grows']


@pytest.mark.parametrize('args, needle', [
    (['--steps', '10', '--window', '10'], '--steps >= 2 windows'),
    (['--window', '0'], '--window >= 1'),
    (['--memory-bound', '-1'], '--memory-bound must be'),
    (['--config', 'no_such_scene'], 'neither a file nor a shipped scenario'),
    (['--steps', 'many'], "invalid int value: 'many'"),
])
def test_bad_arguments_are_one_line_and_exit_2(capsys, args, needle):
    with pytest.raises(SystemExit) as exc:
        soak.main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and needle in err and err.startswith('soak: error: ')
