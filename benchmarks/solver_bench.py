"""Solve time per control step: the project solver next to a finite-difference SLSQP reference.

    .venv/bin/python benchmarks/solver_bench.py [--configs omega01,...] [--reference omega03,...]
        [--time-budget 0.015] [--repeats 3] [--reference-repeats 1] [--scaling-steps 20]
        [--no-scaling] [--no-pipeline] [--pause S] [--json FILE]

configs: each configuration of Table 1 runs its whole closed loop (exact plant,
every step counted, the cold first step included), `--repeats` times; per run
the median, p95 and max of the wall-clock solve time and the SQP iterations of
all its steps (iters; SLSQP's for the reference) are taken, then the median
over the runs.  The project runs twice: as the nodes run it ("project":
guarded, core/safety.py, with ``vpc.time_budget`` = --time-budget; the steps
that ran out of it are counted, budget_steps, and among them cold_start_steps,
answered without the solver's plan because the cold start was unfinished), and
as the bare solver ("solver": no guard, no budget, every step solved to
convergence as in the paper), which is what the reference is compared with:
SciPy SLSQP with forward finite-difference gradients, same model, constraints
and warm start, no guard, in the same process on the same machine, so both see
the same load; where the reference runs (minutes), the solver runs `--repeats`
times before it and as many times after it, the median taken over all of them,
so that both sample the same span of the machine's speed.  Outcomes are
compared too: converged, least obstacle clearance (against d_s), features
inside the image bounds when the occultation constraint is on.

scaling: the Omega_7 scene (terminal constraint and two obstacles) with Np in
10, 20, 40, 60, 100 and Nc in 1, 10, Np: the median solve time (and time per
SQP iteration) over the warm steps 1..`--scaling-steps` of the closed loop,
and per Nc the log-log slope of time against Np (1 = linear).

--pause S: in the configurations' closed loops (not the scaling) every solver,
and the reference, sleeps S s before each step, outside the timed solve, as a
node's process idles between its messages (a step every T_s = 0.5 s); the
machine may run the solve slower after such a pause.

pipeline: image stamp to cmd_vel over DDS with the Omega_6 settings and the
feature extractor's throughput (benchmarks/pipeline_bench.py).

Hypervisor steal (the time this virtual machine's CPUs waited while the host ran
something else, /proc/stat; in % of one CPU's time) is reported per configuration,
for the scaling and for the pipeline: every timed figure of a moment with steal is
slower by about that much or more.

Prints the tables; --json writes every figure.  A pipeline run that cannot give a figure
(pipeline_bench.PipelineError) is reported on one line, its entry in FILE is {"error": ...},
the other figures are kept and the exit status is 1.
"""

import argparse
import functools
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from reference_solver import FiniteDifferenceSLSQP  # noqa: E402

from vpc_ros.core.closed_loop import make_controller, make_solver, run_closed_loop  # noqa: E402
from vpc_ros.core.scenario import ConfigError, load_scenario  # noqa: E402
from vpc_ros.tools.run import resolve_config, run_summary  # noqa: E402

ALL_CONFIGS = [f'omega{i:02d}' for i in range(1, 11)]
SCALING_NP = (10, 20, 40, 60, 100)


def machine(cpuinfo='/proc/cpuinfo'):
    """One line naming the CPU, core count and library versions.

    On Linux the CPU is the first processor's model name with its family, model and
    clock (MHz) from ``cpuinfo``: machines sold under one name ("AMD EPYC") differ
    by up to 2x in these benchmarks, and these tell them apart.
    """
    cpu = platform.processor() or platform.machine()
    info = {}
    try:
        with open(cpuinfo, encoding='utf-8') as stream:
            for line in stream:
                key, _, value = line.partition(':')
                if not key.strip():
                    break                        # the end of the first processor's block
                info.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    if 'model name' in info:
        details = [f'{name} {info[key]}' for name, key in (('family', 'cpu family'), ('model', 'model'))
                   if key in info]
        if 'cpu MHz' in info:
            details.append(f'{float(info["cpu MHz"]):.0f} MHz')
        cpu = info['model name'] + (f' ({", ".join(details)})' if details else '')
    return f'{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}'


def steal_mark(path='/proc/stat'):
    """(hypervisor steal time of all CPUs so far in s, time.monotonic()): None off Linux.

    Steal is the time a virtual machine's CPU wanted to run while the hypervisor ran
    something else (the eighth field of the ``cpu`` line of /proc/stat, in clock ticks);
    it slows every timed figure of that moment.
    """
    try:
        with open(path, encoding='ascii') as stream:
            fields = stream.readline().split()
        return int(fields[8]) / os.sysconf('SC_CLK_TCK'), time.monotonic()
    except (OSError, ValueError, IndexError):
        return None


def steal_percent(since, now=None):
    """Steal from ``since`` to ``now`` (steal_mark()s; default: now) in % of one CPU's time, or None."""
    now = steal_mark() if now is None else now
    if since is None or now is None or now[1] <= since[1]:
        return None
    return 100.0 * (now[0] - since[0]) / (now[1] - since[1])


def steal_text(percent):
    """A steal_percent() for the tables."""
    return 'unknown' if percent is None else f'{percent:.1f} % of a CPU'


def run_figures(scenario, solver, max_steps=None):
    """One closed loop with ``solver``: solve-time statistics (ms) and outcomes."""
    run = run_closed_loop(scenario, max_steps=max_steps, solver=solver)
    times = np.array([rec.result.solve_time_ms for rec in run.steps])
    summary = run_summary(run)
    return {'median_ms': float(np.median(times)), 'p95_ms': float(np.percentile(times, 95)),
            'max_ms': float(times.max()), 'first_ms': float(times[0]), 'steps': summary['steps'],
            'iterations': sum(int(rec.result.iterations) for rec in run.steps),
            'converged': summary['converged'],
            'min_obstacle_clearance_m': summary['min_obstacle_clearance_m'],
            'features_in_bounds': (summary['features_in_bounds_always']
                                   if scenario.settings.occultation_enabled else None),
            'statuses': sorted({getattr(rec.result, 'solver_status', None) or rec.result.status
                                for rec in run.steps}),
            'budget_steps': sum(getattr(rec.result, 'solver_status', rec.result.status)
                                in ('time_budget', 'cold_start') for rec in run.steps),
            'cold_start_steps': sum(getattr(rec.result, 'solver_status', rec.result.status) == 'cold_start'
                                    for rec in run.steps)}


class Paused:
    """``solver``, idle ``pause`` s before each solve (untimed: solve_time_ms is the solve's own)."""

    def __init__(self, solver, pause):
        self._solver, self._pause = solver, pause

    def __getattr__(self, name):
        return getattr(self._solver, name)

    def solve(self, *args, **kwargs):
        time.sleep(self._pause)
        return self._solver.solve(*args, **kwargs)


def closed_loops(scenario, make, repeats):
    """``repeats`` closed loops (run_figures), each with a fresh solver from ``make()``."""
    return [run_figures(scenario, make()) for _ in range(repeats)]


def measure(scenario, make, repeats):
    """Medians of the statistics of ``repeats`` closed loops (see closed_loops)."""
    return summarise(closed_loops(scenario, make, repeats))


def summarise(runs):
    """Medians over closed-loop runs (run_figures) of their statistics; outcomes over all runs."""
    out = {k: float(np.median([r[k] for r in runs])) for k in ('median_ms', 'p95_ms', 'max_ms', 'first_ms')}
    # outcomes must hold in every run
    out['converged'] = all(r['converged'] for r in runs)
    clearances = [r['min_obstacle_clearance_m'] for r in runs if r['min_obstacle_clearance_m'] is not None]
    out['min_obstacle_clearance_m'] = min(clearances) if clearances else None
    bounds = [r['features_in_bounds'] for r in runs]
    out['features_in_bounds'] = None if bounds[0] is None else all(bounds)
    for key in ('steps', 'iterations', 'budget_steps', 'cold_start_steps'):
        out[key] = int(np.median([r[key] for r in runs]))
    out['statuses'] = sorted({s for r in runs for s in r['statuses']})
    return out


def reference_factory(scenario):
    project = make_solver(scenario)
    return lambda: FiniteDifferenceSLSQP(project.problem.model, scenario.settings, project.problem.s_star)


def outcome_ok(entry, scenario):
    """Converged, clearance >= d_s (1e-6 m), features in bounds where the occultation constraint is on."""
    d_s = scenario.settings.safety_distance
    clear = entry['min_obstacle_clearance_m']
    return (entry['converged'] and (clear is None or clear >= d_s - 1e-6)
            and entry['features_in_bounds'] is not False)


def scaling(steps, repeats, base='omega07'):
    """Per (Np, Nc): median solve time (ms) and time per SQP iteration over the warm steps 1..steps."""
    rows = []
    path = resolve_config(base)
    for n_p in SCALING_NP:
        for n_c in sorted({1, 10, n_p}):
            scenario = load_scenario(path, [f'vpc.prediction_horizon:={n_p}', f'vpc.control_horizon:={n_c}'])
            per_step, per_iteration = [], []
            for _ in range(repeats):
                run = run_closed_loop(scenario, max_steps=steps + 1, solver=make_solver(scenario))
                warm = [rec.result for rec in run.steps[1:]]
                per_step.append(np.median([r.solve_time_ms for r in warm]))
                per_iteration.append(np.median([r.solve_time_ms / max(1, r.iterations) for r in warm]))
            rows.append({'Np': n_p, 'Nc': n_c, 'median_ms': float(np.median(per_step)),
                         'ms_per_iteration': float(np.median(per_iteration))})
            print(f'  Np {n_p:3d}  Nc {n_c:3d}  median {rows[-1]["median_ms"]:8.2f} ms/step '
                  f'{rows[-1]["ms_per_iteration"]:8.2f} ms/iteration', flush=True)
    return rows


def slopes(rows):
    """Per fixed Nc (1 and 10): the least-squares slope of log(time) against log(Np)."""
    out = {}
    for n_c in (1, 10):
        pts = [(r['Np'], r['median_ms']) for r in rows if r['Nc'] == n_c]
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            out[n_c] = float(np.polyfit(x, y, 1)[0])
    return out


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--configs', default=','.join(ALL_CONFIGS))
    parser.add_argument('--reference', default='omega03,omega06,omega07,omega08',
                        help='configurations also solved by the reference ("" for none)')
    parser.add_argument('--time-budget', type=float, default=0.015,
                        help='vpc.time_budget (s) of the "project" runs')
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--reference-repeats', type=int, default=1)
    parser.add_argument('--scaling-steps', type=int, default=20)
    parser.add_argument('--no-scaling', action='store_true')
    parser.add_argument('--no-pipeline', action='store_true')
    parser.add_argument('--pause', type=float, default=0.0,
                        help='s of sleep before each step, not timed (as a node between messages)')
    parser.add_argument('--json', help='write the figures to this file')
    args = parser.parse_args(argv)
    for name in ('repeats', 'reference_repeats', 'scaling_steps'):
        if getattr(args, name) < 1:
            parser.error(f'--{name.replace("_", "-")} must be >= 1')
    if not args.time_budget > 0:
        parser.error('--time-budget must be > 0 (s)')
    if not args.pause >= 0:
        parser.error('--pause must be >= 0 (s)')
    return args


def main(argv=None):
    args = parse_args(argv)
    reference = [c for c in args.reference.split(',') if c]
    names = [c for c in args.configs.split(',') if c]
    try:
        scenarios = {name: load_scenario(resolve_config(name)) for name in set(names) | set(reference)}
        budgeted = {name: load_scenario(resolve_config(name), [f'vpc.time_budget:={args.time_budget!r}'])
                    for name in names}
    except (ConfigError, OSError) as exc:
        print(f'solver_bench: {exc}', file=sys.stderr)
        return 2
    print(f'machine: {machine()}')
    header = (f'{"config":8s} {"solver":10s} {"steps":>5s} {"iters":>5s} {"median ms":>10s} {"p95 ms":>9s} '
              f'{"max ms":>9s} {"first ms":>9s} {"converged":>9s} {"clearance m":>11s} {"in image":>8s}')
    print(header + '  budget steps (cold start)')
    print('-' * len(header))
    result = {'machine': machine(), 'command': 'benchmarks/solver_bench.py ' + ' '.join(argv or sys.argv[1:]),
              'time_budget_s': args.time_budget, 'pause_s': args.pause, 'configs': {}}

    def paused(make):
        return (lambda: Paused(make(), args.pause)) if args.pause > 0 else make

    for name in names:
        started_steal = steal_mark()
        scenario = scenarios[name]
        controller = paused(functools.partial(make_controller, budgeted[name]))
        entry = {'project': measure(budgeted[name], controller, args.repeats)}
        solver = paused(functools.partial(make_solver, scenario))
        solver_runs = closed_loops(scenario, solver, args.repeats)
        if name in reference:
            started = time.perf_counter()
            reference_solver = paused(reference_factory(scenario))
            entry['reference'] = measure(scenario, reference_solver, args.reference_repeats)
            entry['reference']['wall_s'] = time.perf_counter() - started
            # as many solver runs after the reference as before: both span the same minutes
            solver_runs += closed_loops(scenario, solver, args.repeats)
        entry['solver'] = summarise(solver_runs)
        entry['solver']['runs'] = len(solver_runs)
        if name in reference:
            entry['median_ratio'] = entry['reference']['median_ms'] / entry['solver']['median_ms']
            entry['outcome_equal_or_better'] = all(outcome_ok(entry[who], scenario)
                                                   for who in ('project', 'solver')) \
                or not outcome_ok(entry['reference'], scenario)
        entry['steal_percent'] = steal_percent(started_steal)
        result['configs'][name] = entry
        for who in ('project', 'solver', 'reference'):
            if who in entry:
                e = entry[who]
                cl = e['min_obstacle_clearance_m']
                clear = '-' if cl is None else f'{cl:.3f}'
                inside = '-' if e['features_in_bounds'] is None else str(e['features_in_bounds'])
                print(f'{name:8s} {who:10s} {e["steps"]:5d} {e["iterations"]:5d} {e["median_ms"]:10.2f} '
                      f'{e["p95_ms"]:9.2f} {e["max_ms"]:9.2f} {e["first_ms"]:9.2f} {str(e["converged"]):>9s} '
                      f'{clear:>11s} {inside:>8s}  {e["budget_steps"]} ({e["cold_start_steps"]})', flush=True)
        if 'median_ratio' in entry:
            print(f'{name:8s} median ratio reference / solver: {entry["median_ratio"]:.1f}x, outcome equal '
                  f'or better: {entry["outcome_equal_or_better"]}', flush=True)
    if names:
        print('hypervisor steal during each configuration: ' + ', '.join(
            f'{name} {steal_text(result["configs"][name]["steal_percent"])}' for name in names))
    if not args.no_scaling:
        print(f'scaling (Omega_7 scene, median over warm steps 1..{args.scaling_steps}):')
        started_steal = steal_mark()
        result['scaling'] = scaling(args.scaling_steps, args.repeats)
        result['scaling_steal_percent'] = steal_percent(started_steal)
        result['scaling_slope'] = {f'Nc={k}': v for k, v in slopes(result['scaling']).items()}
        for key, value in result['scaling_slope'].items():
            print(f'  {key}: time ~ Np^{value:.2f}')
        print(f'  hypervisor steal: {steal_text(result["scaling_steal_percent"])}')
    status = 0
    if not args.no_pipeline:
        from pipeline_bench import PipelineError, pipeline_figures      # starts ROS 2 processes
        print('pipeline (Omega_6 settings, over DDS):', flush=True)
        started_steal = steal_mark()
        try:
            result['pipeline'] = pipeline_figures()
        except PipelineError as exc:         # the figures above are kept (in FILE too)
            result['pipeline'] = {'error': str(exc)}
            print(f'solver_bench: pipeline failed: {exc}', file=sys.stderr)
            status = 1
        else:
            print(f'  image stamp to cmd_vel: median {result["pipeline"]["latency_ms_median"]:.2f} ms; '
                  f'extractor {result["pipeline"]["extractor_images_per_s"]:.0f} images/s')
            result['pipeline']['steal_percent'] = steal_percent(started_steal)
            print(f'  hypervisor steal: {steal_text(result["pipeline"]["steal_percent"])}')
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + '\n', encoding='utf-8')
    return status


if __name__ == '__main__':
    sys.exit(main())
