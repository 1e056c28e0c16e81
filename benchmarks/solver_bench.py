"""Solve time per control step: the project solver next to a finite-difference SLSQP reference.

    .venv/bin/python benchmarks/solver_bench.py [--configs omega01,...] [--reference omega03,...]
        [--time-budget 0.015] [--repeats 3] [--reference-repeats 1] [--scaling-steps 20]
        [--no-scaling] [--no-pipeline] [--no-many] [--many-room-steps N] [--pause S] [--spin MS]
        [--busy-cores] [--json FILE] [--report FILE.md]
    .venv/bin/python benchmarks/solver_bench.py --from-json FILE --report FILE.md

configs: each configuration of Table 1, omega07_tilt (the Omega_7 scene with
a tilt joint: robot.tilt_velocity_bounds [-0.1, 0.1], so Q has four inputs, Np =
Nc = 60), omega07_tau (the Omega_7 scene with the cost's weights over the horizon,
vpc.cost_time_constant 1 s) and clutter20 (the Omega_7 scene with 20 circles, clutter_circles, and
Np = Nc = 40, vpc.escape.enabled: the guarded "project" runs include the escape's
attempts, at the cold start and when stalled; the bare "solver" runs have none),
runs its whole closed loop (exact plant,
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
machine may run the solve slower after such a pause.  --spin MS: after each pause,
busy-wait MS ms, untimed too (a core woken and kept running before the solve).
--busy-cores: while the configurations' closed loops run, one process per core
busy-loops at the lowest priority (nice 19), so that no core idles while the
benchmark sleeps.  Both tell a core slow to pick up after idling (the solve is
then fast again) from cold caches (it stays slow).

many obstacles (many_obstacles): obstacles that do not matter.  Omega_7 as vpc_run runs
it with 300 more small circles behind the start (far_circles) against its two alone,
interleaved, the median of steps 1..15 and their ratio (wall clock; CPU time too, since
the machine is shared); and 3000 circles in the room around the path, none within 1 m of
it, through the controller's per-message path (the obstacles MarkerArray serialized, read
as vpc_controller reads it, then the guarded step with vpc.time_budget = --time-budget):
each step's answer time against that budget.

pipeline: image stamp to cmd_vel over DDS with the Omega_6 settings, with the depth
image and then without it (pipeline_bench.WITHOUT_DEPTH: the marker, its corners, their
depths from its pose), and the feature extractor's throughput (benchmarks/pipeline_bench.py).

Hypervisor steal (the time this virtual machine's CPUs waited while the host ran
something else, /proc/stat; in % of one CPU's time) is reported per configuration,
for the scaling and for the pipeline: every timed figure of a moment with steal is
slower by about that much or more.

Prints the tables; --json writes every figure; --report writes docs/performance.md:
the machine, date and command, each target of TARGETS read against this run's
figure (met / NOT MET), and the tables; --from-json makes that report from an
earlier run's --json file without running anything.  A pipeline run that cannot give a figure
(pipeline_bench.PipelineError) is reported on one line, its entry in FILE is {"error": ...},
the other figures are kept and the exit status is 1.
"""

import argparse
import functools
import gc
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, steal_mark, steal_percent, steal_text  # noqa: E402
from reference_solver import FiniteDifferenceSLSQP  # noqa: E402

from vpc_ros.core.closed_loop import make_controller, make_solver, run_closed_loop  # noqa: E402
from vpc_ros.core.scenario import ConfigError, load_scenario  # noqa: E402
from vpc_ros.tools.run import resolve_config, run_summary  # noqa: E402

OMEGA07_CIRCLES = (1.7, -0.8, 0.3, 2.4, -0.8, 0.3)      # config/omega07.yaml's obstacles.circles
OMEGA07_START, OMEGA07_GOAL = (0.0, -1.5), (4.0, 0.0)   # O_r at the start, the goal camera (world, m)


def _segment_distance(points, a, b):
    """Distance (n,) m of points (n, 2) to the segment from a to b."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    t = np.clip((points - a) @ (b - a) / float((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(points - a - t[:, None] * (b - a), axis=1)


def clutter_circles(count, seed=20):
    """Omega_7's two circles and count - 2 more (radii 0.08 to 0.22 m) between start and goal.

    Seeded; each new circle keeps its edge 0.45 m (r_r + d_s + 0.1) from the other circles' (a
    passage for the inflated robot between any two), 0.8 m from the start's O_r and the goal
    camera, and lies in the box x in [-0.5, 5], y in [-3.5, 2] (world, m).
    """
    rng = np.random.default_rng(seed)
    circles = [np.array(OMEGA07_CIRCLES[i:i + 3]) for i in (0, 3)]
    while len(circles) < count:
        c = np.array([rng.uniform(-0.5, 5.0), rng.uniform(-3.5, 2.0), rng.uniform(0.08, 0.22)])
        if (all(np.hypot(*(c[:2] - o[:2])) - c[2] - o[2] >= 0.45 for o in circles)
                and min(np.hypot(*(c[:2] - np.asarray(p))) for p in (OMEGA07_START, OMEGA07_GOAL))
                >= 0.8 + c[2]):
            circles.append(c)
    return np.round(np.array(circles), 3)


def far_circles(count, region, seed, corridor):
    """``count`` circles (radii 0.05 to 0.1 m) in region (x0, x1, y0, y1) (world, m), none near the path.

    Every edge at least ``corridor`` m from the straight line between the start's O_r and the
    goal camera and from Omega_7's two circles; seeded.
    """
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = region
    out = np.zeros((0, 3))
    while len(out) < count:
        c = np.column_stack((rng.uniform(x0, x1, count), rng.uniform(y0, y1, count),
                             rng.uniform(0.05, 0.1, count)))
        keep = _segment_distance(c[:, :2], OMEGA07_START, OMEGA07_GOAL) - c[:, 2] >= corridor
        for i in (0, 3):
            gap = np.hypot(*(c[:, :2] - OMEGA07_CIRCLES[i:i + 2]).T) - c[:, 2] - OMEGA07_CIRCLES[i + 2]
            keep &= gap >= corridor
        out = np.vstack((out, c[keep]))[:count]
    return np.round(out, 3)


def circles_override(circles):
    """The obstacles.circles override of Omega_7's two circles and ``circles`` (n, 3)."""
    values = list(OMEGA07_CIRCLES) + [float(v) for v in np.asarray(circles).reshape(-1)]
    return f'obstacles.circles:={values}'


# rows beyond Table 1: a shipped scene with overrides
VARIANTS = {'omega07_tilt': ('omega07', ('robot.tilt_velocity_bounds:=[-0.1, 0.1]',)),
            'omega07_tau': ('omega07', ('vpc.cost_time_constant:=1.0',)),
            'clutter20': ('omega07', (circles_override(clutter_circles(20)[2:]),
                                      'vpc.prediction_horizon:=40', 'vpc.control_horizon:=40',
                                      'vpc.escape.enabled:=true'))}
ALL_CONFIGS = [f'omega{i:02d}' for i in range(1, 11)] + list(VARIANTS)
SCALING_NP = (10, 20, 40, 60, 100)


def bench_scenario(name, overrides=()):
    """The scenario of a configuration name: a shipped or given file, or one of VARIANTS."""
    base, extra = VARIANTS.get(name, (name, ()))
    return load_scenario(resolve_config(base), [*extra, *overrides])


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
    """``solver``, idle ``pause`` s then busy ``spin`` s before each solve (untimed).

    solve_time_ms stays the solve's own.
    """

    def __init__(self, solver, pause, spin=0.0):
        self._solver, self._pause, self._spin = solver, pause, spin

    def __getattr__(self, name):
        return getattr(self._solver, name)

    def solve(self, *args, **kwargs):
        time.sleep(self._pause)
        end = time.perf_counter() + self._spin
        while time.perf_counter() < end:
            pass
        return self._solver.solve(*args, **kwargs)


def paused(make, args):
    """``make`` itself, or one making its solver Paused by --pause and --spin."""
    if args.pause > 0 or args.spin > 0:
        return lambda: Paused(make(), args.pause, args.spin * 1e-3)
    return make


def busy_cores():
    """One busy-looping process per core at nice 19 (the caller kills them)."""
    loop = 'import os\nos.nice(19)\nwhile True:\n    pass\n'
    return [subprocess.Popen([sys.executable, '-c', loop]) for _ in range(os.cpu_count() or 1)]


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
            print(_scaling_row(rows[-1]), flush=True)
    return rows


def _scaling_row(row):
    return (f'  Np {row["Np"]:3d}  Nc {row["Nc"]:3d}  median {row["median_ms"]:8.2f} ms/step '
            f'{row["ms_per_iteration"]:8.2f} ms/iteration')


def slopes(rows):
    """Per fixed Nc (1 and 10): the least-squares slope of log(time) against log(Np)."""
    out = {}
    for n_c in (1, 10):
        pts = [(r['Np'], r['median_ms']) for r in rows if r['Nc'] == n_c]
        if len(pts) >= 2:
            x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
            out[n_c] = float(np.polyfit(x, y, 1)[0])
    return out


class CpuTimed:
    """``solver`` whose solves' CPU time (s, this process) is kept in ``cpu``."""

    def __init__(self, solver):
        self._solver, self.cpu = solver, []

    def __getattr__(self, name):
        return getattr(self._solver, name)

    def solve(self, *args, **kwargs):
        began = time.process_time()
        result = self._solver.solve(*args, **kwargs)
        self.cpu.append(time.process_time() - began)
        return result


class ThroughMessage:
    """The controller's per-message path, ``answers`` (s) per step.

    The sensed circles as the obstacles MarkerArray the obstacle_sensor publishes, serialized
    (untimed: the publisher's work), then, timed, read as vpc_controller reads it
    (nodes/marker_cdr) and the guarded step, its deadline the read's start plus vpc.time_budget
    (the node's: the callback's start).
    """

    def __init__(self, controller):
        from builtin_interfaces.msg import Time
        from rclpy.serialization import serialize_message

        from vpc_ros.nodes.obstacle_sensor import obstacles_message
        self._controller, self.answers, self.reads = controller, [], []
        self._message = lambda circles, k: serialize_message(
            obstacles_message(circles, range(len(circles)), Time(sec=k)))

    def __getattr__(self, name):
        return getattr(self._controller, name)

    def solve(self, features, depth, joints, obstacles, **kwargs):
        from vpc_ros.nodes.marker_cdr import obstacles_from_serialized
        from vpc_ros.nodes.messages import BASE_FRAME
        raw = self._message(obstacles, len(self.answers))
        began = time.perf_counter()
        _, circles = obstacles_from_serialized(raw, BASE_FRAME)
        read = time.perf_counter()
        budget = self._controller.solver.settings.time_budget    # from the arrival, as the node counts
        if budget > 0:
            kwargs['deadline'] = began + budget
        result = self._controller.solve(features, depth, joints, circles, **kwargs)
        self.answers.append(time.perf_counter() - began)
        self.reads.append(read - began)
        return result


MANY_STEPS = 16     # the 300-circle comparison: steps 0..15, the median over 1..15 (the cold one left out)


def many_obstacles(repeats, time_budget, room_steps=None):
    """Obstacles that do not matter: 300 behind the start, 3000 around the path.

    Omega_7 as vpc_run runs it (guarded, its own settings) with its two circles and with 300
    more behind the start, interleaved, ``repeats`` times: the median wall-clock (and CPU) time
    of steps 1..MANY_STEPS-1, and their ratio; then 3000 circles in the room around (none within
    1 m of the straight path, nor of the two circles) through the controller's per-message path
    (ThroughMessage) with vpc.time_budget = ``time_budget``, its compiled code loaded first as the
    node loads it and the objects made so far frozen as a node freezes its start-up objects, the
    whole closed loop once (or its first ``room_steps`` steps): each step's answer time against
    the budget, and the outcome.
    """
    path = resolve_config('omega07')
    scenes = {'two': load_scenario(path),
              'behind300': load_scenario(path, [circles_override(
                  far_circles(300, (-8.0, -1.0, -5.0, 2.0), 300, 0.5))])}
    runs = {name: [] for name in scenes}
    for _ in range(repeats):
        for name, scenario in scenes.items():
            controller = CpuTimed(make_controller(scenario))
            run = run_closed_loop(scenario, max_steps=MANY_STEPS, solver=controller)
            runs[name].append((float(np.median([rec.result.solve_time_ms for rec in run.steps[1:]])),
                               1e3 * float(np.median(controller.cpu[1:]))))
    out = {name: {'circles': len(scenes[name].obstacles),
                  'median_ms': float(np.median([r[0] for r in values])),
                  'cpu_median_ms': float(np.median([r[1] for r in values]))}
           for name, values in runs.items()}
    out['ratio_300'] = out['behind300']['median_ms'] / out['two']['median_ms']
    out['cpu_ratio_300'] = out['behind300']['cpu_median_ms'] / out['two']['cpu_median_ms']
    room = load_scenario(path, [circles_override(far_circles(2998, (-10.0, 14.0, -10.0, 9.0), 3000, 1.0)),
                                f'vpc.time_budget:={time_budget!r}'])
    from vpc_ros.nodes.node_main import freeze_startup_objects
    controller = make_controller(room)
    controller.solver.load_compiled_code()        # as vpc_controller does at start, before any message
    freeze_startup_objects()                      # and as every node does before it spins
    controller = ThroughMessage(controller)
    try:
        run = run_closed_loop(room, max_steps=room_steps, solver=controller)
    finally:
        gc.unfreeze()                             # this process goes on (a test, the pipeline)
    answers, reads = 1e3 * np.array(controller.answers), 1e3 * np.array(controller.reads)
    out['room3000'] = {'circles': len(room.obstacles), 'steps': len(run.steps), 'converged': run.converged,
                       'time_budget_ms': 1e3 * time_budget, 'sampling_time_ms': 1e3 * room.delta_t,
                       'median_ms': float(np.median(answers)), 'max_ms': float(answers.max()),
                       'read_median_ms': float(np.median(reads)),
                       'over_budget_steps': int(np.sum(answers > 1e3 * time_budget)),
                       'modes': sorted({rec.result.mode for rec in run.steps})}
    return out


def many_lines(result):
    """The many-obstacles table (see many_obstacles)."""
    fig = result['many_obstacles']
    room = fig['room3000']
    return [f'many obstacles (Omega_7 as vpc_run runs it, median over steps 1..{MANY_STEPS - 1}):',
            *(f'  {name:10s} {fig[name]["circles"]:5d} circles  median {fig[name]["median_ms"]:7.2f} '
              f'ms/step  CPU {fig[name]["cpu_median_ms"]:7.2f} ms/step' for name in ('two', 'behind300')),
            f'  300 behind the start / the two alone: {fig["ratio_300"]:.2f}x '
            f'(CPU {fig["cpu_ratio_300"]:.2f}x)',
            f'  {room["circles"]} circles through the per-message path (vpc.time_budget '
            f'{room["time_budget_ms"]:g} ms, T_s {room["sampling_time_ms"]:g} ms): {room["steps"]} steps, '
            f'answer median {room["median_ms"]:.2f} ms (reading the message {room["read_median_ms"]:.2f}), '
            f'max {room["max_ms"]:.2f} ms, {room["over_budget_steps"]} steps over the budget, '
            f'converged {room["converged"]}, modes {", ".join(room["modes"])}',
            f'  hypervisor steal: {steal_text(fig.get("steal_percent"))}']


HEADER = (f'{"config":12s} {"solver":10s} {"steps":>5s} {"iters":>5s} {"median ms":>10s} {"p95 ms":>9s} '
          f'{"max ms":>9s} {"first ms":>9s} {"converged":>9s} {"clearance m":>11s} {"in image":>8s}')


def config_lines(name, entry):
    """The table rows of one configuration's entry, then its ratio line."""
    lines = []
    for who in ('project', 'solver', 'reference'):
        if who in entry:
            e = entry[who]
            cl = e['min_obstacle_clearance_m']
            clear = '-' if cl is None else f'{cl:.3f}'
            inside = '-' if e['features_in_bounds'] is None else str(e['features_in_bounds'])
            lines.append(f'{name:12s} {who:10s} {e["steps"]:5d} {e["iterations"]:5d} {e["median_ms"]:10.2f} '
                         f'{e["p95_ms"]:9.2f} {e["max_ms"]:9.2f} {e["first_ms"]:9.2f} '
                         f'{str(e["converged"]):>9s} {clear:>11s} {inside:>8s}  '
                         f'{e["budget_steps"]} ({e["cold_start_steps"]})')
    if 'median_ratio' in entry:
        lines.append(f'{name:12s} median ratio reference / solver: {entry["median_ratio"]:.1f}x, '
                     f'outcome equal or better: {entry["outcome_equal_or_better"]}')
    return lines


def steal_line(result):
    return 'hypervisor steal during each configuration: ' + ', '.join(
        f"{name} {steal_text(entry.get('steal_percent'))}" for name, entry in result['configs'].items())


def scaling_lines(result):
    """The scaling table: a title, a row per (Np, Nc), the slopes and the steal."""
    lines = [f'scaling (Omega_7 scene, median over warm steps 1..{result.get("scaling_steps", 20)}):']
    lines += [_scaling_row(row) for row in result['scaling']]
    lines += [f'  {key}: time ~ Np^{value:.2f}' for key, value in result['scaling_slope'].items()]
    return lines + [f'  hypervisor steal: {steal_text(result["scaling_steal_percent"])}']


def pipeline_lines(result):
    """The pipeline's headline figures (or its error)."""
    fig = result['pipeline']
    if 'error' in fig:
        return ['pipeline (Omega_6 settings, over DDS):', f'  failed: {fig["error"]}']
    lines = ['pipeline (Omega_6 settings, over DDS):',
             f'  image stamp to cmd_vel: median {fig["latency_ms_median"]:.2f} ms; '
             f'extractor {fig["extractor_images_per_s"]:.0f} images/s']
    other = fig.get('without_depth_image')
    if other:
        lines.append(f'  without a depth image (pipeline_bench.WITHOUT_DEPTH: marker, aruco corners, depths '
                     f'from its pose): median {other["latency_ms_median"]:.2f} ms; depth image / marker '
                     f'pose: features published {fig["to_features_ms_median"]:.2f} / '
                     f'{other["to_features_ms_median"]:.2f} ms after the stamp, solve '
                     f'{fig["solve_ms_median"]:.2f} / {other["solve_ms_median"]:.2f} ms')
    return lines + [f'  hypervisor steal: {steal_text(fig.get("steal_percent"))}']


def _solver(name, key):
    return lambda result: result['configs'][name]['solver'][key]


def _project(name, key):
    return lambda result: result['configs'][name]['project'][key]


# (what, figure of a run's result, bound, at most?): the targets the figures are read against
TARGETS = [
    ('Omega_6 solver median ms', _solver('omega06', 'median_ms'), 2.0, True),
    ('Omega_7 solver median ms', _solver('omega07', 'median_ms'), 3.0, True),
    ('Omega_6 worst step ms', _solver('omega06', 'max_ms'), 20.0, True),
    ('Omega_7 worst step ms', _solver('omega07', 'max_ms'), 20.0, True),
    ('worst step over Table 1 ms', lambda r: max(r['configs'][f'omega{i:02d}']['solver']['max_ms']
                                                 for i in range(1, 11)), 50.0, True),
    ('median ratio reference / solver (least)', lambda r: min(
        e['median_ratio'] for e in r['configs'].values() if 'median_ratio' in e), 50.0, False),
    ('Omega_7 with a tilt joint: solver median ms', _solver('omega07_tilt', 'median_ms'), 3.0, True),
    ('Omega_7 with a tilt joint: worst step ms', _solver('omega07_tilt', 'max_ms'), 20.0, True),
    ('20-obstacle scene (Np = Nc = 40): solver median ms', _solver('clutter20', 'median_ms'), 3.0, True),
    ('20-obstacle scene (Np = Nc = 40): worst step ms', _solver('clutter20', 'max_ms'), 30.0, True),
    ('20-obstacle scene, guarded with the escape: median ms', _project('clutter20', 'median_ms'), 3.0, True),
    ('20-obstacle scene, guarded with the escape: worst step ms', _project('clutter20', 'max_ms'), 30.0,
     True),
    ('300 circles behind the start: median / the two alone', lambda r: r['many_obstacles']['ratio_300'], 2.0,
     True),
    ('3000 circles: steps answered later than the time budget',
     lambda r: r['many_obstacles']['room3000']['over_budget_steps'], 0, True),
    ('pipeline image stamp to cmd_vel median ms', lambda r: r['pipeline']['latency_ms_median'], 10.0, True),
    ('pipeline without a depth image: image stamp to cmd_vel median ms',
     lambda r: r['pipeline']['without_depth_image']['latency_ms_median'], 4.0, True),
    ('feature extraction images/s', lambda r: r['pipeline']['extractor_images_per_s'], 500.0, False),
]


def target_lines(result):
    """One line per target this run measured: the figure, the bound, met or NOT MET."""
    lines = []
    for what, figure, bound, at_most in TARGETS:
        try:
            value = figure(result)
        except (KeyError, ValueError, TypeError):
            continue                                  # not measured in this run
        met = value <= bound if at_most else value >= bound
        lines.append(f'| {what} | {value:.2f} | {"<=" if at_most else ">="} {bound:g} | '
                     f'{"met" if met else "NOT MET"} |')
    if not lines:
        return []
    return ['## Targets', '', '| figure | this run | target | |', '|---|---|---|---|', *lines, '']


def report(result):
    """docs/performance.md from a run's figures (the --json content): machine, date, command, tables."""
    lines = [HEADER + '  budget steps (cold start)', '-' * len(HEADER)]
    for name, entry in result['configs'].items():
        lines += config_lines(name, entry)
    if result['configs']:
        lines.append(steal_line(result))
    if 'many_obstacles' in result:
        lines += many_lines(result)
    if 'scaling' in result:
        lines += scaling_lines(result)
    if 'pipeline' in result:
        lines += pipeline_lines(result)
    return '\n'.join([
        '# Performance', '',
        'Generated by `benchmarks/solver_bench.py` (see its docstring for what each figure is);',
        'every figure is in [performance.json](performance.json). Older runs are in git.', '',
        f'- machine: {result["machine"]}',
        f'- date: {result.get("date", "unknown")}',
        f'- command: `.venv/bin/python {result["command"]}`', '',
        *target_lines(result), '## Tables', '', '```', *lines, '```', ''])


def configs(args, names, reference, scenarios, budgeted, result):
    """The configurations' closed loops: result['configs'][name] for each of ``names``, printed."""
    for name in names:
        started_steal = steal_mark()
        scenario = scenarios[name]
        controller = paused(functools.partial(make_controller, budgeted[name]), args)
        entry = {'project': measure(budgeted[name], controller, args.repeats)}
        solver = paused(functools.partial(make_solver, scenario), args)
        solver_runs = closed_loops(scenario, solver, args.repeats)
        if name in reference:
            started = time.perf_counter()
            reference_solver = paused(reference_factory(scenario), args)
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
        print('\n'.join(config_lines(name, entry)), flush=True)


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
    parser.add_argument('--no-many', action='store_true',
                        help='without the many-obstacles rows (300 circles behind the start, 3000 around)')
    parser.add_argument('--many-room-steps', type=int, default=None,
                        help='the 3000-circle run stops after this many steps (default: the whole run)')
    parser.add_argument('--pause', type=float, default=0.0,
                        help='s of sleep before each step, not timed (as a node between messages)')
    parser.add_argument('--spin', type=float, default=0.0,
                        help='ms of busy wait after each --pause, not timed')
    parser.add_argument('--busy-cores', action='store_true',
                        help='a nice-19 busy loop on every core while the closed loops run')
    parser.add_argument('--json', help='write the figures to this file')
    parser.add_argument('--report', help='write the markdown report (docs/performance.md) to this file')
    parser.add_argument('--from-json', metavar='FILE',
                        help='run nothing: write --report from the figures of an earlier --json')
    args = parser.parse_args(argv)
    if args.many_room_steps is not None and args.many_room_steps < 1:
        parser.error('--many-room-steps must be >= 1')
    for name in ('repeats', 'reference_repeats', 'scaling_steps'):
        if getattr(args, name) < 1:
            parser.error(f'--{name.replace("_", "-")} must be >= 1')
    if not args.time_budget > 0:
        parser.error('--time-budget must be > 0 (s)')
    if not args.pause >= 0:
        parser.error('--pause must be >= 0 (s)')
    if not args.spin >= 0:
        parser.error('--spin must be >= 0 (ms)')
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.from_json:
        if not args.report:
            print('solver_bench: --from-json needs --report FILE', file=sys.stderr)
            return 2
        try:
            result = json.loads(Path(args.from_json).read_text(encoding='utf-8'))
            Path(args.report).write_text(report(result), encoding='utf-8')
        except (OSError, ValueError, KeyError) as exc:
            print(f'solver_bench: cannot make a report from {args.from_json}: {exc}', file=sys.stderr)
            return 2
        return 0
    reference = [c for c in args.reference.split(',') if c]
    names = [c for c in args.configs.split(',') if c]
    try:
        scenarios = {name: bench_scenario(name) for name in set(names) | set(reference)}
        budgeted = {name: bench_scenario(name, [f'vpc.time_budget:={args.time_budget!r}'])
                    for name in names}
    except (ConfigError, OSError) as exc:
        print(f'solver_bench: {exc}', file=sys.stderr)
        return 2
    print(f'machine: {machine()}')
    print(HEADER + '  budget steps (cold start)')
    print('-' * len(HEADER))
    result = {'machine': machine(), 'date': time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
              'command': 'benchmarks/solver_bench.py ' + ' '.join(argv or sys.argv[1:]),
              'time_budget_s': args.time_budget, 'pause_s': args.pause, 'spin_ms': args.spin,
              'busy_cores': args.busy_cores, 'configs': {}}

    spinners = busy_cores() if args.busy_cores and names else []
    try:
        configs(args, names, reference, scenarios, budgeted, result)
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()
    if names:
        print(steal_line(result))
    if not args.no_many:
        started_steal = steal_mark()
        result['many_obstacles'] = many_obstacles(args.repeats, args.time_budget, args.many_room_steps)
        result['many_obstacles']['steal_percent'] = steal_percent(started_steal)
        print('\n'.join(many_lines(result)), flush=True)
    if not args.no_scaling:
        print(f'scaling (Omega_7 scene, median over warm steps 1..{args.scaling_steps}):')
        started_steal = steal_mark()
        result['scaling_steps'] = args.scaling_steps
        result['scaling'] = scaling(args.scaling_steps, args.repeats)
        result['scaling_steal_percent'] = steal_percent(started_steal)
        result['scaling_slope'] = {f'Nc={k}': v for k, v in slopes(result['scaling']).items()}
        print('\n'.join(scaling_lines(result)[1 + len(result['scaling']):]))
    status = 0
    if not args.no_pipeline:
        from pipeline_bench import WITHOUT_DEPTH, PipelineError, pipeline_figures   # starts ROS 2 processes
        print('pipeline (Omega_6 settings, over DDS):', flush=True)
        started_steal = steal_mark()
        try:
            result['pipeline'] = pipeline_figures()
            result['pipeline']['without_depth_image'] = pipeline_figures(extractor=False,
                                                                         overrides=WITHOUT_DEPTH)
        except PipelineError as exc:         # the figures above are kept (in FILE too)
            result['pipeline'] = {'error': str(exc)}
            print(f'solver_bench: pipeline failed: {exc}', file=sys.stderr)
            status = 1
        else:
            result['pipeline']['steal_percent'] = steal_percent(started_steal)
            print('\n'.join(pipeline_lines(result)[1:]))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + '\n', encoding='utf-8')
    if args.report:
        Path(args.report).write_text(report(result), encoding='utf-8')
    return status


if __name__ == '__main__':
    sys.exit(main())
