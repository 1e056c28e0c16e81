"""Robustness of the VPC on the two-obstacle scene: randomised starts and noisy measurements.

    .venv/bin/python benchmarks/robustness_study.py [--runs 100] [--seed 0] [--jobs 2]
        [--config omega07] [--conditions noisy] [--controller guarded] [--feature-noise 1.0]
        [--depth-noise 0.05] [--max-steps N] [-p name:=value ...] [--json FILE] [--report FILE.md]
    .venv/bin/python benchmarks/robustness_study.py --from-json A.json B.json ... --report FILE.md

docs/robustness.md is the report, written with --from-json, of one run per seed with
the landmark filter and the escape (-p landmark_filter.enabled:=true -p
vpc.escape.enabled:=true; seed 0 --conditions noisy,exact,feature,depth, seeds 1 and 7
noisy,exact) and of runs with neither (seed 0: all four conditions, seed 1: noisy,exact).

Every run starts from a pose drawn uniformly in START_REGION (world frame:
x_r in [-0.5, 0.5] m, y_r in [-2, -1] m, theta_r in [-0.4, 0.4] rad, theta_p in
[-0.4, 1.0] rad); a draw is rejected, and counted, when a landmark point is
outside the image or less than ``vpc.min_depth`` in front of the camera
('view'), or when O_r is inside a safety zone, clearance < d_s ('safety').
Run i draws its start from the generator seeded (seed, i), so results do not
depend on --jobs.

Conditions, on the same starts: 'noisy' (the default) feeds the controller
features with Gaussian noise of --feature-noise px (each coordinate, each
step) and depths times (1 + N(0, --depth-noise)); 'exact' (--conditions
noisy,exact adds it as a baseline) feeds the exact measurements; 'feature'
the feature noise alone, 'depth' the depth noise alone (they act differently:
the depths scale the predicted motion of the points).  The plant, the
obstacle sensing and every reported figure stay exact.  With
``-p landmark_filter.enabled:=true`` the controller is fed the landmark
filter's estimate (vpc_ros.core.landmark_filter); the study then reports the
estimate's error against the exact measurement beside the raw measurement's
(per point and step: pixel error ||S_j - S_j(exact)||, relative depth error).  The
controller is the closed loop's default, the guarded one (make_controller:
fallback, recovery, stop), or with --controller bare the VPC solver alone
(make_solver).

Per run: converged (||S - S*|| < run.convergence_threshold, exact features),
steps, final feature error (px), least clearance (m) to the obstacles at the
sampling instants and along the executed arcs (centre distance minus r_o + r_r;
the arcs sampled ARC_SAMPLES times per period), collision (the arc clearance
< 0: the discs overlap), safety zone entered (clearance at the sampling
instants, where constraint (10) applies, below d_s by more than 1 um), forward
stops (as in summary.json), steps per guard mode (vpc, fallback, recovery,
stop), steps whose solver status was 'qp_failed' or
'constraints_violated', whether the landmark left the image, and the SQP
iterations (all steps, and the most in one step, a cold start's coarse levels
included), steps stopped by the stall watchdog, the landmark filter's resets,
and the measurement errors (raw and estimate: median and p95).  Success =
converged without collision; within 2 px: the final ||S - S*|| < 2 px
(exact features) without collision.  Prints a table per condition; --json writes the
summary and every run; --report writes the printed result as docs/robustness.md
(machine, date, command).
"""

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, map_jobs  # noqa: E402

from vpc_ros.core.closed_loop import (make_controller, make_solver, measure_features,  # noqa: E402
                                      run_closed_loop)
from vpc_ros.core.kinematics import step  # noqa: E402
from vpc_ros.core.metrics import forward_stops  # noqa: E402
from vpc_ros.core.scenario import ConfigError, build_scenario, load_params  # noqa: E402
from vpc_ros.tools.run import resolve_config  # noqa: E402

# Uniform start region (world frame): name -> (low, high), m or rad.
START_REGION = {'x_r': (-0.5, 0.5), 'y_r': (-2.0, -1.0), 'theta_r': (-0.4, 0.4), 'theta_p': (-0.4, 1.0)}
ARC_SAMPLES = 10            # clearance samples per sampling period (both ends included)
ZONE_TOLERANCE = 1e-6       # m: clearance below d_s by more than this counts as entering the zone
FAILED_STATUSES = ('qp_failed', 'constraints_violated')
CONDITIONS = ('noisy', 'exact', 'feature', 'depth')
WITHIN_PX = 2.0             # px: the 'within 2 px' rate counts final errors below this
CONTROLLERS = {'guarded': make_controller, 'bare': make_solver}
MODES = ('vpc', 'fallback', 'recovery', 'stop')


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr, exit code 2."""

    def error(self, message):
        self.exit(2, f'{self.prog}: error: {message}\n')


class NoisyMeasurements:
    """Solver wrapper: noisy features and depths to the controller, the real solver behind.

    features (Nv, 2) px get N(0, feature_sigma) on each coordinate; depths (Nv,)
    m are multiplied by (1 + N(0, depth_sigma)).  Any other attribute is the
    wrapped solver's.
    """

    def __init__(self, solver, feature_sigma, depth_sigma, rng):
        self.solver = solver
        self.feature_sigma = float(feature_sigma)
        self.depth_sigma = float(depth_sigma)
        self.rng = rng
        # per step: pixel error (Nv,) px and relative depth error (Nv,) of what was measured
        # and of what the controller was fed (its 'estimate', when it has one)
        self.errors = {'raw_px': [], 'raw_depth': [], 'estimate_px': [], 'estimate_depth': []}

    def solve(self, features, depth, theta_p, obstacles=()):
        features = np.asarray(features, dtype=float)
        depth = np.asarray(depth, dtype=float)
        noisy_features = features + self.rng.normal(0.0, self.feature_sigma, features.shape)
        noisy_depth = depth * (1.0 + self.rng.normal(0.0, self.depth_sigma, depth.shape))
        result = self.solver.solve(noisy_features, noisy_depth, theta_p, obstacles)
        self._record(features, depth, 'raw', noisy_features, noisy_depth)
        estimate = getattr(self.solver, 'estimate', None)
        if estimate is not None:
            self._record(features, depth, 'estimate', *estimate)
        return result

    def _record(self, features, depth, name, seen_features, seen_depth):
        if np.shape(seen_features) == features.shape and np.shape(seen_depth) == depth.shape:
            self.errors[f'{name}_px'].append(np.linalg.norm(np.asarray(seen_features) - features, axis=-1))
            self.errors[f'{name}_depth'].append(np.abs(np.asarray(seen_depth) / depth - 1.0))

    def error_figures(self):
        """Median and p95 of each recorded error (px, or relative for depths); None when not recorded."""
        return {f'{name}_{q}': (float(np.percentile(np.concatenate(values), pc)) if values else None)
                for name, values in self.errors.items() for q, pc in (('median', 50), ('p95', 95))}

    def __getattr__(self, name):
        if name == 'solver':                      # not yet set (copy, unpickling)
            raise AttributeError(name)
        return getattr(self.solver, name)


def clearances(obstacles, robot_radius, xy):
    """Centre distance minus r_o + r_r (m) of positions xy (..., 2) to every obstacle: (..., No)."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    dist = np.linalg.norm(np.asarray(xy, dtype=float)[..., None, :] - obstacles[:, :2], axis=-1)
    return dist - obstacles[:, 2] - robot_radius


def start_problem(scenario, state):
    """Why a start state [x_r, y_r, theta_r, theta_p] is rejected: 'view', 'safety', or None."""
    features, depth = measure_features(scenario, state)
    s_min, s_max = scenario.intrinsics.image_bounds()
    if np.any(depth < scenario.settings.min_depth) or np.any(features < s_min) or np.any(features > s_max):
        return 'view'
    if len(scenario.obstacles):
        cl = clearances(scenario.obstacles, scenario.settings.robot_radius, state[:2])
        if cl.min() < scenario.settings.safety_distance:
            return 'safety'
    return None


def draw_start(scenario, rng, region=START_REGION, max_draws=10000):
    """The first acceptable uniform draw in ``region`` and the count of rejected draws by reason."""
    low = np.array([r[0] for r in region.values()])
    high = np.array([r[1] for r in region.values()])
    rejected = Counter()
    for _ in range(max_draws):
        state = rng.uniform(low, high)
        why = start_problem(scenario, state)
        if why is None:
            return state, rejected
        rejected[why] += 1
    raise RuntimeError(f'no acceptable start in {max_draws} draws of the region {region}')


def arc_clearance(obstacles, robot_radius, states, commands, delta_t, final_state, samples=ARC_SAMPLES):
    """Least clearance (m) over the executed motion, or None without obstacles.

    states (n, 4) before each step and commands (n, 3) applied over delta_t (s);
    every arc is sampled at ``samples`` + 1 instants, ends included (samples = 0:
    the states at the sampling instants only), and the final state is included,
    so a run of zero steps is its start state.
    """
    if not len(np.asarray(obstacles).reshape(-1, 3)):
        return None
    states = np.asarray(states, dtype=float).reshape(-1, 4)
    commands = np.asarray(commands, dtype=float).reshape(-1, 3)
    xy = [np.asarray(final_state, dtype=float)[None, :2]]
    if len(states):
        times = np.linspace(0.0, delta_t, samples + 1) if samples else [0.0]
        xy += [step(states, commands, t)[:, :2] for t in times]
    return float(clearances(obstacles, robot_radius, np.vstack(xy)).min())


def with_start(params, start):
    """The scenario of ``params`` starting from ``start`` [x_r, y_r, theta_r, theta_p]."""
    return build_scenario({**params, 'robot.initial_pose': [float(v) for v in start]})


def run_record(scenario, run):
    """The per-run figures of a finished closed loop (see the module docstring)."""
    st = scenario.settings
    states = np.array([rec.state[:4] for rec in run.steps]).reshape(-1, 4)
    commands = np.array([rec.result.command for rec in run.steps]).reshape(-1, 3)
    clearance = arc_clearance(scenario.obstacles, st.robot_radius, states, commands, scenario.delta_t,
                              run.final_state)
    at_steps = arc_clearance(scenario.obstacles, st.robot_radius, states, commands, scenario.delta_t,
                             run.final_state, samples=0)
    s_min, s_max = scenario.intrinsics.image_bounds()
    seen = [rec.features for rec in run.steps] + [run.final_features]
    view_lost = any(np.any(f < s_min) or np.any(f > s_max) for f in seen)
    statuses = Counter(getattr(rec.result, 'solver_status', rec.result.status) for rec in run.steps)
    modes = Counter(getattr(rec.result, 'mode', 'vpc') for rec in run.steps)
    iterations = [int(rec.result.iterations) for rec in run.steps]
    return {
        'converged': bool(run.converged),
        'within_2px': bool(float(np.linalg.norm(run.final_features - run.desired)) < WITHIN_PX
                           and not (clearance is not None and clearance < 0.0)),
        'stall_steps': sum(str(getattr(rec.result, 'reason', '')).startswith('stalled') for rec in run.steps),
        'steps': len(run.steps),
        'final_state': [float(v) for v in run.final_state],
        'final_feature_error_px': float(np.linalg.norm(run.final_features - run.desired)),
        'min_clearance_m': at_steps,
        'min_arc_clearance_m': clearance,
        'collision': bool(clearance is not None and clearance < 0.0),
        'safety_zone_entered': bool(at_steps is not None and at_steps < st.safety_distance - ZONE_TOLERANCE),
        'forward_stops': forward_stops(commands[:, 0], scenario.params['run.forward_stop_speed']),
        'failed_solves': sum(statuses[s] for s in FAILED_STATUSES),
        'modes': {m: modes[m] for m in MODES},
        'view_lost': bool(view_lost),
        'solver_statuses': {str(k): v for k, v in statuses.items()},
        'sqp_iterations': sum(iterations),
        'max_step_iterations': max(iterations, default=0),
    }


_WORKER = {}


def _init_worker(config, overrides):
    path = resolve_config(config)
    _WORKER['params'] = load_params(path, overrides)


def run_start(index, seed, conditions, feature_noise, depth_noise, max_steps=None, controller='guarded'):
    """Run ``index``: draw its start, run every condition; a dict per run (worker side)."""
    params = _WORKER['params']
    base = with_start(params, params['robot.initial_pose'])
    rng = np.random.default_rng([seed, index])
    start, rejected = draw_start(base, rng)
    scenario = with_start(params, start)
    noise_seed = int(rng.integers(2**63))
    out = {'index': index, 'start': start.tolist(), 'rejected': dict(rejected), 'noise_seed': noise_seed,
           'conditions': {}}
    for condition in conditions:
        inner = CONTROLLERS[controller](scenario)
        sigmas = condition_noise(condition, feature_noise, depth_noise)
        solver = NoisyMeasurements(inner, *sigmas, np.random.default_rng(noise_seed))
        started = time.perf_counter()
        run = run_closed_loop(scenario, max_steps=max_steps, solver=solver)
        record = run_record(scenario, run)
        record['wall_s'] = time.perf_counter() - started
        record['measurement_errors'] = solver.error_figures()
        record['_step_errors'] = {k: np.concatenate(v).tolist() if v else []
                                  for k, v in solver.errors.items()}
        estimator = getattr(inner, 'filter', None)
        record['filter_resets'] = None if estimator is None else int(estimator.resets)
        out['conditions'][condition] = record
    return out


def condition_noise(condition, feature_noise, depth_noise):
    """(feature std px, relative depth std) of a condition: noisy, exact, feature or depth."""
    return {'noisy': (feature_noise, depth_noise), 'exact': (0.0, 0.0), 'feature': (feature_noise, 0.0),
            'depth': (0.0, depth_noise)}[condition]


def _run_start(job):
    return run_start(*job)


def summarise(records, safety_distance):
    """Aggregate figures of one condition over its per-run records."""
    n = len(records)
    converged = np.array([r['converged'] for r in records])
    collision = np.array([r['collision'] for r in records])
    clear = [r['min_clearance_m'] for r in records if r['min_clearance_m'] is not None]
    arc = [r['min_arc_clearance_m'] for r in records if r['min_arc_clearance_m'] is not None]
    steps = np.array([r['steps'] for r in records])
    final = np.array([r['final_feature_error_px'] for r in records])
    stops = np.array([r['forward_stops'] for r in records])
    errors = {}
    for name in ('raw_px', 'raw_depth', 'estimate_px', 'estimate_depth'):
        values = [v for r in records for v in r.get('_step_errors', {}).get(name, [])]
        for q, pc in (('median', 50), ('p95', 95)):
            errors[f'{name}_{q}'] = float(np.percentile(values, pc)) if values else None
    return {
        'runs': n,
        'success_rate': float(np.mean(converged & ~collision)),
        'within_2px_rate': float(np.mean([r.get('within_2px', False) for r in records])),
        'within_2px': int(sum(r.get('within_2px', False) for r in records)),
        'runs_with_stall_stop': int(sum(r.get('stall_steps', 0) > 0 for r in records)),
        'filter_resets': (None if any(r.get('filter_resets') is None for r in records)
                          else int(sum(r['filter_resets'] for r in records))),
        'measurement_errors': errors,
        'converged': int(converged.sum()),
        'collisions': int(collision.sum()),
        'safety_zone_entered': int(sum(r['safety_zone_entered'] for r in records)),
        'min_clearance_m': float(min(clear)) if clear else None,
        'median_min_clearance_m': float(np.median(clear)) if clear else None,
        'min_arc_clearance_m': float(min(arc)) if arc else None,
        'safety_distance_m': safety_distance,
        'steps_median': float(np.median(steps)),
        'steps_max': int(steps.max()),
        'final_error_px_median': float(np.median(final)),
        'final_error_px_p95': float(np.percentile(final, 95)),
        'final_error_px_max': float(final.max()),
        'forward_stops_mean': float(stops.mean()),
        'forward_stops_max': int(stops.max()),
        'runs_with_failed_solves': int(sum(r['failed_solves'] > 0 for r in records)),
        **{f'runs_with_{m}': int(sum(r['modes'][m] > 0 for r in records)) for m in MODES[1:]},
        **{f'{m}_steps': int(sum(r['modes'][m] for r in records)) for m in MODES},
        'view_lost': int(sum(r['view_lost'] for r in records)),
        'sqp_iterations_per_step': float(sum(r['sqp_iterations'] for r in records) / max(1, steps.sum())),
        'max_step_iterations': int(max(r['max_step_iterations'] for r in records)),
        'wall_s_per_run': float(np.mean([r['wall_s'] for r in records])),
    }


def run_study(config='omega07', runs=100, seed=0, jobs=1, conditions=('noisy', 'exact'), feature_noise=1.0,
              depth_noise=0.05, max_steps=None, overrides=(), progress=None, controller='guarded'):
    """Run the study; returns {'runs': [...], 'summary': {condition: {...}}, 'rejected': {...}}."""
    overrides = list(overrides)
    jobs_list = [(i, seed, tuple(conditions), feature_noise, depth_noise, max_steps, controller)
                 for i in range(runs)]
    results = map_jobs(_run_start, jobs_list, jobs, _init_worker, (config, overrides), progress)
    safety_distance = _scenario_params(config, overrides)['vpc.safety_distance']
    rejected = Counter()
    for r in results:
        rejected.update(r['rejected'])
    summary = {c: summarise([r['conditions'][c] for r in results], safety_distance)
               for c in conditions}
    for r in results:                     # the per-step errors are summarised, not kept
        for record in r['conditions'].values():
            record.pop('_step_errors', None)
    return {'runs': results, 'summary': summary, 'rejected': dict(rejected),
            'draws': runs + sum(rejected.values())}


def _scenario_params(config, overrides):
    return load_params(resolve_config(config), list(overrides))


HEADER = (f'{"condition":9s} {"runs":>4s} {"success":>7s} {"conv":>4s} {"coll":>4s} {"in d_s":>6s} '
          f'{"clear m":>7s} {"arc m":>6s} {"steps":>7s} {"final px":>17s} {"fwd stops":>9s} '
          f'{"fb/rec/stop":>11s} {"lost":>4s} {"< 2 px":>6s}')


def table_row(condition, s):
    """One printed line of the table for a condition summary."""
    clear = '-' if s['min_clearance_m'] is None else f'{s["min_clearance_m"]:.3f}'
    arc = '-' if s['min_arc_clearance_m'] is None else f'{s["min_arc_clearance_m"]:.3f}'
    final = (f'{s["final_error_px_median"]:.2f}/{s["final_error_px_p95"]:.2f}/'
             f'{s["final_error_px_max"]:.1f}')
    guard = f'{s["runs_with_fallback"]}/{s["runs_with_recovery"]}/{s["runs_with_stop"]}'
    within = f'{100 * s["within_2px_rate"]:.0f}%' if 'within_2px_rate' in s else '-'
    return (f'{condition:9s} {s["runs"]:4d} {100 * s["success_rate"]:6.0f}% {s["converged"]:4d} '
            f'{s["collisions"]:4d} {s["safety_zone_entered"]:6d} {clear:>7s} {arc:>6s} '
            f'{s["steps_median"]:>3.0f}/{s["steps_max"]:<3d} {final:>17s} '
            f'{s["forward_stops_mean"]:>4.1f}/{s["forward_stops_max"]:<4d} {guard:>11s} {s["view_lost"]:4d} '
            f'{within:>6s}')


LEGEND = """success: converged without collision; conv: converged; coll: robot and obstacle discs overlap
on an executed arc; in d_s: clearance at a sampling instant < d_s = {d_s:g} m; clear / arc: least
clearance of all runs at the sampling instants / along the arcs; steps: median/max; final px:
||S - S*|| at the end, median/p95/max; fwd stops: mean/max per run; fb/rec/stop: runs where the
guard fell back / recovered / stopped; lost: runs where the landmark left the image; < 2 px: runs
ending within 2 px of S* (exact features) without collision"""


def error_line(condition, s):
    """The measurement errors of a condition summary: raw and fed to the VPC, median/p95 (one line)."""
    e = s.get('measurement_errors') or {}

    def pair(name, scale=1.0, unit=' px'):
        med, p95 = e.get(f'{name}_median'), e.get(f'{name}_p95')
        return '-' if med is None else f'{scale * med:.2f}/{scale * p95:.2f}{unit}'

    fed = ('the filter estimate ' + pair('estimate_px') + ', depth ' + pair('estimate_depth', 100, ' %')
           if e.get('estimate_px_median') is not None else 'no filter')
    resets = '' if s.get('filter_resets') is None else f', {s["filter_resets"]} filter resets'
    return (f'{condition}: error vs exact, median/p95 per point and step: measured '
            f'{pair("raw_px")}, depth {pair("raw_depth", 100, " %")}; {fed}{resets}; '
            f'{s.get("runs_with_stall_stop", 0)} runs stopped by the stall watchdog')


def _features(out):
    """(landmark filter on, escape on) of a study, from its -p overrides."""
    overrides = [o.replace(' ', '') for o in out.get('overrides', [])]
    return 'landmark_filter.enabled:=true' in overrides, 'vpc.escape.enabled:=true' in overrides


def _with(out):
    """'with the landmark filter and the escape', ..., or 'without the filter' (headings)."""
    names = [name for name, on in zip(('the landmark filter', 'the escape'), _features(out)) if on]
    return 'with ' + ' and '.join(names) if names else 'without the filter'


def result_lines(out):
    """The printed result of a study (its --json content): machine, starts, the table, the legend."""
    region = ', '.join(f'{k} in [{lo:g}, {hi:g}]' for k, (lo, hi) in out['start_region'].items())
    rejected = ', '.join(f'{n} {why}' for why, n in sorted(out['rejected'].items())) or 'none'
    d_s = next(iter(out['summary'].values()))['safety_distance_m']
    label = _with(out)
    label = '' if label == 'without the filter' else ' ' + label
    return [f'machine: {out["machine"]}',
            f'{out["config"]}: {len(out["runs"])} starts ({region}); {out["draws"]} draws, '
            f'rejected: {rejected}',
            f'controller {out["controller"]}{label}; noise (noisy): features '
            f'{out["feature_noise_px"]:g} px, depth {100 * out["depth_noise"]:g} %; seed {out["seed"]}; '
            f'{out["jobs"]} jobs; {out["wall_s"]:.0f} s',
            HEADER, '-' * len(HEADER),
            *(table_row(condition, summary) for condition, summary in out['summary'].items()),
            LEGEND.format(d_s=d_s),
            *(error_line(condition, summary) for condition, summary in out['summary'].items()),
            '; '.join(f'{c}: {v["wall_s_per_run"]:.1f} s per run, {v["runs_with_failed_solves"]} runs with a '
                      f'failed solve, {v["sqp_iterations_per_step"]:.2f} SQP iterations per step (at most '
                      f'{v["max_step_iterations"]} in one)' for c, v in out['summary'].items())]


def overview(outs):
    """Markdown table of several studies (per seed and condition) and the runs missing 2 px.

    Columns: the 1 px and 2 px counts, collisions, the estimate's and the measurement's errors.
    """
    lines = ['| seed | filter | escape | condition | runs | converged (< 1 px) | within 2 px | collisions | '
             'estimate px | measured px | estimate depth % | measured depth % |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|']
    misses = []
    for out in outs:
        filtered, escaping = _features(out)
        for condition, s in out['summary'].items():
            e = s.get('measurement_errors') or {}
            pair = {name: '-' if e.get(f'{name}_median') is None else
                    f'{scale * e[f"{name}_median"]:.2f}/{scale * e[f"{name}_p95"]:.2f}'
                    for name, scale in (('estimate_px', 1), ('raw_px', 1), ('estimate_depth', 100),
                                        ('raw_depth', 100))}
            within = s.get('within_2px')
            lines.append(f'| {out["seed"]} | {"yes" if filtered else "no"} | {"yes" if escaping else "no"} | '
                         f'{condition} | {s["runs"]} | '
                         f'{s["converged"]} ({100 * s["success_rate"]:.0f} %) | '
                         f'{"-" if within is None else within} | {s["collisions"]} | '
                         f'{pair["estimate_px"]} | {pair["raw_px"]} | {pair["estimate_depth"]} | '
                         f'{pair["raw_depth"]} |')
            missed = [f'start {r["index"]} at {c["final_feature_error_px"]:.1f} px'
                      + (f' ({c["stall_steps"]} steps stopped by the stall watchdog)' if c.get('stall_steps')
                         else '')
                      for r in out['runs'] for c in [r['conditions'][condition]]
                      if not c.get('within_2px', c['converged'])]
            if missed:
                misses.append(f'- seed {out["seed"]}, {_with(out)}, '
                              f'{condition}: ' + '; '.join(missed))
    legend = ('Errors: median/p95 over every point and step of the estimate fed to the VPC and of the '
              'measurement, against the exact one (pixel: ||S_j - S_j(exact)||; depth: relative). '
              'Runs not ending within 2 px of S*:')
    return lines + ['', legend, '', *(misses or ['- none'])]


def report(out, *more):
    """docs/robustness.md from studies' --json content: machine, date, command, the table of each.

    With several studies (e.g. one per seed) an overview table comes first.
    """
    outs = [out, *more]
    lines = ['# Robustness', '',
             'Generated by `benchmarks/robustness_study.py` (its docstring says what each figure is).',
             'Older runs are in git.', '']
    if more:
        lines += [*overview(outs), '']
    for one in outs:
        heading = f'## Seed {one["seed"]}, {_with(one)}: '
        lines += [heading + ', '.join(one['summary']), ''] if more else []
        lines += [f'- machine: {one["machine"]}', f'- date: {one["date"]}',
                  f'- command: `.venv/bin/python {one["command"].strip()}`', '',
                  '```', *result_lines(one), '```', '']
    return '\n'.join(lines)


def parse_args(argv):
    parser = OneLineParser(prog='robustness_study', description=__doc__.split('\n\n')[0])
    parser.add_argument('--runs', type=int, default=100, help='number of starts (default 100)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--jobs', type=int, default=2, help='worker processes (default 2)')
    parser.add_argument('--config', default='omega07', help='params file or shipped scene (default omega07)')
    parser.add_argument('--conditions', default='noisy',
                        help='comma list of noisy (default), exact, feature (feature noise alone), '
                        'depth (depth noise alone)')
    parser.add_argument('--controller', choices=sorted(CONTROLLERS), default='guarded',
                        help='guarded (the closed loop default) or bare (the VPC solver alone)')
    parser.add_argument('--feature-noise', type=float, default=1.0, help='feature noise std (px)')
    parser.add_argument('--depth-noise', type=float, default=0.05, help='relative depth noise std')
    parser.add_argument('--max-steps', type=int, help='closed-loop step limit (default run.max_steps)')
    parser.add_argument('-p', dest='overrides', action='append', default=[], metavar='NAME:=VALUE',
                        help='override a parameter, ROS syntax; repeatable')
    parser.add_argument('--json', help='write the summary and every run to this file')
    parser.add_argument('--report', help='write the markdown report (docs/robustness.md) to this file')
    parser.add_argument('--from-json', nargs='+', metavar='FILE',
                        help='run nothing: write --report from these --json files (e.g. one per seed)')
    args = parser.parse_args(argv)
    conditions = [c for c in args.conditions.split(',') if c]
    if not conditions or any(c not in CONDITIONS for c in conditions):
        parser.error(f'--conditions must be a comma list of {", ".join(CONDITIONS)}; got {args.conditions!r}')
    args.conditions = conditions
    for name in ('runs', 'jobs'):
        if getattr(args, name) < 1:
            parser.error(f'--{name} must be >= 1; got {getattr(args, name)}')
    if args.max_steps is not None and args.max_steps < 1:
        parser.error(f'--max-steps must be >= 1; got {args.max_steps}')
    for name in ('feature_noise', 'depth_noise'):
        value = getattr(args, name)
        if not np.isfinite(value) or value < 0:
            parser.error(f'--{name.replace("_", "-")} must be a finite number >= 0; got {value}')
    for name in ('json', 'report'):
        if getattr(args, name) and Path(getattr(args, name)).is_dir():
            parser.error(f'--{name} {getattr(args, name)} is a folder')
    if args.from_json:
        if not args.report:
            parser.error('--from-json needs --report')
        try:
            args.studies = [json.loads(Path(f).read_text(encoding='utf-8')) for f in args.from_json]
        except (OSError, ValueError) as exc:
            parser.error(f'--from-json: {exc}')
        return args
    try:
        params = _scenario_params(args.config, args.overrides)
        with_start(params, params['robot.initial_pose'])
    except ConfigError as exc:
        parser.error(str(exc))
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    if args.from_json:
        Path(args.report).write_text(report(*args.studies), encoding='utf-8')
        return 0
    started = time.perf_counter()
    done = []

    def progress(result):
        done.append(result)
        if len(done) % 10 == 0 or len(done) == args.runs:
            print(f'  {len(done)}/{args.runs} starts, {time.perf_counter() - started:.0f} s', file=sys.stderr,
                  flush=True)

    study = run_study(args.config, args.runs, args.seed, args.jobs, args.conditions, args.feature_noise,
                      args.depth_noise, args.max_steps, args.overrides, progress, args.controller)
    wall = time.perf_counter() - started
    out = {'config': args.config, 'overrides': args.overrides, 'seed': args.seed, 'jobs': args.jobs,
           'controller': args.controller,
           'feature_noise_px': args.feature_noise, 'depth_noise': args.depth_noise,
           'start_region': START_REGION, 'arc_samples': ARC_SAMPLES, 'wall_s': wall,
           'machine': machine(), 'date': time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
           'command': 'benchmarks/robustness_study.py ' + ' '.join(sys.argv[1:] if argv is None else argv),
           **study}
    print('\n'.join(result_lines(out)), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + '\n', encoding='utf-8')
    if args.report:
        Path(args.report).write_text(report(out), encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
