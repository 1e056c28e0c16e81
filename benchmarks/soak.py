"""Soak: many control steps in one process, to tell whether memory or step time grows.

    .venv/bin/python benchmarks/soak.py [--steps 10000] [--config omega07] [--window 1000]
        [--seed 0] [-p name:=value ...] [--memory-bound 20] [--time-ratio 1.5] [--json FILE]

Closed loops (run_closed_loop, the default guarded controller) on the scene,
one after the other, each from a start drawn in the robustness study's region
(benchmarks/robustness_study.py, START_REGION), until --steps control steps
have run.  One controller serves the whole soak, reset at every restart, as in
a long-lived node.

Figures per window of --window steps: median, p95 and max wall time per
control step (ms; the plant step, the measurement and the controller), the
median CPU time of this process per step (ms, time.process_time: insensitive
to other processes on the machine), and the resident set size (RSS, MiB,
from /proc/self/statm).  A run keeps every
step record (with its predictions) until it ends, so RSS inside a run follows
the run's length; the leak indicator is therefore RSS *between runs*: at each
restart the finished run is dropped, freed heap pages are returned to the
system (glibc malloc_trim, where available) and RSS is read; a window reports
the last such reading, and its largest RSS at any step.

Verdict: memory grows when the between-run RSS of the last window exceeds the
first by more than --memory-bound MiB, or its least-squares slope does over
the soak; step time grows when the last window's median CPU time per step
exceeds the first's by more than --time-ratio, or the fitted median does.  Prints a table and the
verdict; --json writes the figures.
"""

import ctypes
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from robustness_study import OneLineParser, draw_start, with_start  # noqa: E402
from machine import machine  # noqa: E402

from vpc_ros.core.closed_loop import make_controller, run_closed_loop  # noqa: E402
from vpc_ros.core.scenario import ConfigError, load_params  # noqa: E402
from vpc_ros.tools.run import resolve_config  # noqa: E402

MIB = 2.0**20


def rss_mib():
    """Resident set size of this process (MiB): /proc/self/statm, else the peak from getrusage."""
    try:
        with open('/proc/self/statm', encoding='ascii') as stream:
            return int(stream.read().split()[1]) * os.sysconf('SC_PAGE_SIZE') / MIB
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # KiB on Linux


def release_free_memory():
    """Return freed heap pages to the system (glibc malloc_trim); False where unavailable."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
        return True
    except (OSError, AttributeError):
        return False


def fit_slope(x, y):
    """Least-squares slope dy/dx (0 for fewer than two points)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x) < 2:
        return 0.0
    return float(np.polyfit(x, y, 1)[0])


def verdict(windows, memory_bound=20.0, time_ratio=1.5, time_key='cpu_median_ms'):
    """Growth figures and verdicts from the window rows (see the module docstring)."""
    ends = np.array([w['end_step'] for w in windows], dtype=float)
    medians = np.array([w[time_key] for w in windows])
    rows = [(w['end_step'], w['rss_between_runs_mib']) for w in windows
            if w['rss_between_runs_mib'] is not None]
    mem_x = [r[0] for r in rows]
    mem = [r[1] for r in rows]
    mem_growth = mem[-1] - mem[0] if mem else 0.0
    mem_fit = fit_slope(mem_x, mem) * (mem_x[-1] - mem_x[0]) if len(mem) > 1 else 0.0
    time_slope = fit_slope(ends, medians)
    fitted_first = medians.mean() + time_slope * (ends[0] - ends.mean())
    fitted_last = medians.mean() + time_slope * (ends[-1] - ends.mean())
    out = {
        'rss_growth_mib': float(mem_growth),
        'rss_fit_growth_mib': float(mem_fit),
        'rss_slope_mib_per_1000_steps': 1000.0 * fit_slope(mem_x, mem),
        'time_ratio_last_first': float(medians[-1] / medians[0]),
        'time_fit_ratio': float(fitted_last / fitted_first) if fitted_first > 0 else float('inf'),
        'time_slope_ms_per_1000_steps': 1000.0 * time_slope,
        'memory_bound_mib': memory_bound,
        'time_ratio_bound': time_ratio,
    }
    out['memory_grows'] = bool(max(mem_growth, mem_fit) > memory_bound)
    out['time_grows'] = bool(max(out['time_ratio_last_first'], out['time_fit_ratio']) > time_ratio)
    return out


def soak(params, steps=10000, window=1000, seed=0, progress=None):
    """Run the soak on flat scenario ``params``; returns {'windows': [...], 'runs': n, ...}.

    Window rows: start_step, end_step, median_ms, p95_ms, max_ms (wall), cpu_median_ms,
    rss_between_runs_mib (None when no run ended in the window), rss_max_mib,
    runs_ended.  Also the raw figures: step_ms and step_cpu_ms (every step's wall
    and CPU time, ms) and rss_between_runs ({steps done when a run ended: RSS MiB}).
    """
    rng = np.random.default_rng(seed)
    base = with_start(params, params['robot.initial_pose'])
    controller = make_controller(base)
    # preallocated, so that the soak's own bookkeeping does not grow with the steps
    times, cpu, rss_step = np.zeros(steps), np.zeros(steps), np.zeros(steps)
    between = {}
    runs = converged = 0
    clock = {'done': 0}

    def on_step(_record):
        now, now_cpu = time.perf_counter(), time.process_time()
        k = clock['done']
        times[k] = 1e3 * (now - clock['last'])
        cpu[k] = 1e3 * (now_cpu - clock['last_cpu'])
        rss_step[k] = rss_mib()
        clock['last'], clock['last_cpu'], clock['done'] = now, now_cpu, k + 1

    started = time.perf_counter()
    while clock['done'] < steps:
        start, _ = draw_start(base, rng)
        scenario = with_start(params, start)
        if hasattr(controller, 'reset'):
            controller.reset()
        budget = min(steps - clock['done'], params['run.max_steps'])
        clock['last'], clock['last_cpu'] = time.perf_counter(), time.process_time()
        run = run_closed_loop(scenario, max_steps=budget, progress=on_step, solver=controller)
        runs += 1
        converged += bool(run.converged)
        del run
        release_free_memory()
        between[clock['done']] = rss_mib()      # RSS after the run ended, keyed by the steps done
        if progress:
            progress(clock['done'], time.perf_counter() - started)
    windows = []
    for lo in range(0, steps, window):
        hi = min(lo + window, steps)
        t = times[lo:hi]
        ended = [k for k in between if lo < k <= hi]
        windows.append({'start_step': lo, 'end_step': hi, 'median_ms': float(np.median(t)),
                        'p95_ms': float(np.percentile(t, 95)), 'max_ms': float(t.max()),
                        'cpu_median_ms': float(np.median(cpu[lo:hi])),
                        'rss_between_runs_mib': between[max(ended)] if ended else None,
                        'rss_max_mib': float(max(rss_step[lo:hi])), 'runs_ended': len(ended)})
    return {'steps': steps, 'window': window, 'runs': runs, 'converged_runs': converged,
            'wall_s': time.perf_counter() - started, 'malloc_trim': release_free_memory(),
            'peak_rss_mib': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            'windows': windows, 'step_ms': times.tolist(), 'step_cpu_ms': cpu.tolist(),
            'rss_between_runs': between}


def parse_args(argv):
    parser = OneLineParser(prog='soak', description=__doc__.split('\n\n')[0])
    parser.add_argument('--steps', type=int, default=10000, help='control steps in all (default 10000)')
    parser.add_argument('--window', type=int, default=1000, help='steps per reported window (default 1000)')
    parser.add_argument('--config', default='omega07', help='params file or shipped scene (default omega07)')
    parser.add_argument('--seed', type=int, default=0, help='seed of the start draws')
    parser.add_argument('-p', dest='overrides', action='append', default=[], metavar='NAME:=VALUE',
                        help='override a parameter, ROS syntax; repeatable')
    parser.add_argument('--memory-bound', type=float, default=20.0,
                        help='MiB of between-run RSS growth that counts as growing (default 20)')
    parser.add_argument('--time-ratio', type=float, default=1.5,
                        help='last / first window median CPU time per step that counts as growing '
                        '(default 1.5)')
    parser.add_argument('--json', help='write the figures to this file')
    args = parser.parse_args(argv)
    if args.window < 1 or args.steps < 2 * args.window:
        parser.error(f'need --window >= 1 and --steps >= 2 windows; got --steps {args.steps} '
                     f'--window {args.window}')
    for name in ('memory_bound', 'time_ratio'):
        value = getattr(args, name)
        if not np.isfinite(value) or value <= 0:
            parser.error(f'--{name.replace("_", "-")} must be a finite number > 0; got {value}')
    if args.json and Path(args.json).is_dir():
        parser.error(f'--json {args.json} is a folder')
    try:
        args.params = load_params(resolve_config(args.config), args.overrides)
        with_start(args.params, args.params['robot.initial_pose'])
    except ConfigError as exc:
        parser.error(str(exc))
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    reported = {'next': args.window}

    def progress(done, wall):
        if done >= reported['next'] or done == args.steps:
            print(f'  {done}/{args.steps} steps, {wall:.0f} s', file=sys.stderr, flush=True)
            reported['next'] = (done // args.window + 1) * args.window

    result = soak(args.params, args.steps, args.window, args.seed, progress)
    result['verdict'] = verdict(result['windows'], args.memory_bound, args.time_ratio)
    v = result['verdict']
    print(f'machine: {machine()}')
    print(f'{args.config}: {args.steps} control steps in {result["runs"]} runs '
          f'({result["converged_runs"]} converged), {result["wall_s"]:.0f} s')
    header = (f'{"steps":>13s} {"median ms":>9s} {"p95 ms":>8s} {"max ms":>8s} {"CPU ms":>7s} '
              f'{"RSS between runs MiB":>20s} {"RSS max MiB":>11s} {"runs":>4s}')
    print(header)
    print('-' * len(header))
    for w in result['windows']:
        between = '-' if w['rss_between_runs_mib'] is None else f'{w["rss_between_runs_mib"]:.1f}'
        print(f'{w["start_step"]:>6d}-{w["end_step"]:<6d} {w["median_ms"]:9.1f} {w["p95_ms"]:8.1f} '
              f'{w["max_ms"]:8.1f} {w["cpu_median_ms"]:7.1f} {between:>20s} {w["rss_max_mib"]:11.1f} '
              f'{w["runs_ended"]:4d}')
    print(f'memory: between-run RSS {v["rss_growth_mib"]:+.1f} MiB first to last window, fit '
          f'{v["rss_slope_mib_per_1000_steps"]:+.2f} MiB per 1000 steps; peak RSS '
          f'{result["peak_rss_mib"]:.0f} MiB -> {"GROWS" if v["memory_grows"] else "no growth"} '
          f'(bound {args.memory_bound:g} MiB)')
    print(f'CPU time per step: last / first window median {v["time_ratio_last_first"]:.2f}, fit '
          f'{v["time_slope_ms_per_1000_steps"]:+.2f} ms per 1000 steps (ratio {v["time_fit_ratio"]:.2f}) '
          f'-> {"GROWS" if v["time_grows"] else "no growth"} (bound {args.time_ratio:g}x)', flush=True)
    if args.json:
        out = {'machine': machine(), 'config': args.config, 'overrides': args.overrides, 'seed': args.seed,
               **{k: v for k, v in result.items() if k not in ('step_ms', 'step_cpu_ms')}}
        Path(args.json).write_text(json.dumps(out, indent=1) + '\n', encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
