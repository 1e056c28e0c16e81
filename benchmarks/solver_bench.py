"""Solve time per control step: the project solver next to a finite-difference SLSQP reference.

    .venv/bin/python benchmarks/solver_bench.py [--configs omega03,omega06,omega07]
        [--reference omega03,omega06,omega07] [--repeats 3] [--reference-repeats 1] [--json FILE]

Each configuration runs its whole closed loop (every step counted, the cold
first step included); the per-run median, p95 and max of the solve time are
taken, then the median over the repeats.  The reference solves the same
problem (same model, constraints and warm start) with SciPy SLSQP and forward
finite-difference gradients, in the same process, so both see the same
machine load.  Prints a table; --json writes the figures.
"""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_solver import FiniteDifferenceSLSQP  # noqa: E402

from vpc_ros.core.closed_loop import make_solver, run_closed_loop  # noqa: E402
from vpc_ros.core.scenario import load_scenario  # noqa: E402
from vpc_ros.tools.run import resolve_config, run_summary  # noqa: E402


def machine():
    """One line naming the CPU, core count and library versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as stream:
            cpu = next(line.split(':', 1)[1].strip() for line in stream if line.startswith('model name'))
    except (OSError, StopIteration):
        pass
    return f'{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}'


def measure(scenario, make, repeats):
    """Closed-loop runs with solvers from ``make()``; the median over runs of each statistic."""
    stats = []
    for _ in range(repeats):
        run = run_closed_loop(scenario, solver=make())
        times = np.array([rec.result.solve_time_ms for rec in run.steps])
        summary = run_summary(run)
        stats.append({'median_ms': float(np.median(times)), 'p95_ms': float(np.percentile(times, 95)),
                      'max_ms': float(times.max()), 'converged': summary['converged'],
                      'steps': summary['steps'],
                      'min_obstacle_clearance_m': summary['min_obstacle_clearance_m']})
    out = {k: float(np.median([s[k] for s in stats])) for k in ('median_ms', 'p95_ms', 'max_ms')}
    out['converged'] = all(s['converged'] for s in stats)
    out['steps'] = stats[0]['steps']
    out['min_obstacle_clearance_m'] = stats[0]['min_obstacle_clearance_m']
    return out


def reference_factory(scenario):
    project = make_solver(scenario)
    return lambda: FiniteDifferenceSLSQP(project.problem.model, scenario.settings,
                                         project.problem.s_star)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--configs', default='omega03,omega06,omega07')
    parser.add_argument('--reference', default='omega03,omega06,omega07',
                        help='configurations also solved by the reference ("" for none)')
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--reference-repeats', type=int, default=1)
    parser.add_argument('--json', help='write the figures to this file')
    args = parser.parse_args(argv)
    reference = [c for c in args.reference.split(',') if c]
    print(f'machine: {machine()}')
    header = (f'{"config":8s} {"solver":10s} {"steps":>5s} {"median ms":>10s} {"p95 ms":>9s} '
              f'{"max ms":>9s} {"converged":>9s} {"clearance m":>11s}')
    print(header)
    print('-' * len(header))
    result = {'machine': machine(), 'configs': {}}
    for name in args.configs.split(','):
        scenario = load_scenario(resolve_config(name))
        entry = {'project': measure(scenario, lambda sc=scenario: make_solver(sc), args.repeats)}
        if name in reference:
            started = time.perf_counter()
            entry['reference'] = measure(scenario, reference_factory(scenario), args.reference_repeats)
            entry['reference']['wall_s'] = time.perf_counter() - started
            entry['median_ratio'] = entry['reference']['median_ms'] / entry['project']['median_ms']
        result['configs'][name] = entry
        for who in ('project', 'reference'):
            if who in entry:
                e = entry[who]
                cl = e['min_obstacle_clearance_m']
                clear = '-' if cl is None else f'{cl:.3f}'
                print(f'{name:8s} {who:10s} {e["steps"]:5d} {e["median_ms"]:10.1f} {e["p95_ms"]:9.1f} '
                      f'{e["max_ms"]:9.1f} {str(e["converged"]):>9s} {clear:>11s}', flush=True)
        if 'median_ratio' in entry:
            print(f'{name:8s} median ratio reference / project: {entry["median_ratio"]:.1f}x', flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + '\n', encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
