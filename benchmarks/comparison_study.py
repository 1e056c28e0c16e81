"""IBVS beside the VPC: the same scenes, the same plant, the same guard; docs/comparison.md.

    .venv/bin/python benchmarks/comparison_study.py [--starts 100] [--seed 0] [--jobs 2]
        [--gain 1.0] [--gains 0.5,1.0,2.0,4.0] [--cost-time-constant 1.0] [--max-steps N]
        [--figures DIR] [--report FILE.md] [--json FILE]

Scenes: the ten of Table 1 (config/omega01..10.yaml), every config/cluttered_*.yaml
present, and the robustness study's random starts on Omega_7 (its start generator,
benchmarks/robustness_study.py: start i drawn from the generator seeded (seed, i)).
Each scene runs headless three times: the VPC with the paper's cost (6), the VPC
with the cost's exponential weights over the horizon (``vpc.cost_time_constant`` =
--cost-time-constant), and IBVS (``controller.law`` ibvs, ``controller.ibvs_gain`` =
--gain), with exact measurements and the guarded controller of each law (goal latch,
stall watchdog, stops).

Per run: converged (||S - S*|| < run.convergence_threshold); steps to the goal
(the closed loop's steps when converged); steps to 1 px (first k with
||S(k) - S*|| < 1 px; None if never); collision (the robot disc overlaps an
obstacle disc anywhere on the executed arcs, sampled as the robustness study
does; IBVS knows no obstacles, the VPC only those its constraint is given);
safety zone entered (clearance < d_s at a sampling instant); the landmark leaving
the image (a point outside the image bounds at any step; the headless camera
keeps projecting it, a real camera would lose it); success = converged, no
collision, the landmark always in the image.

On Omega_3 and Omega_4 (no obstacle, plain convergence in the paper) IBVS also runs
for every gain of --gains, and the VPC's slow tail is analysed at k = 0: the
optimum of the paper's cost (6) from a cold start, from --gains-many random
plans and with a tight tolerance, the step its plan reaches 1 px, and the least
cost (6) of a plan that reaches 1 px as early as the best IBVS (found by bounded
least squares with the steps from there on weighted TAIL_WEIGHTS times, the
cheapest under the paper's unweighted cost of those that arrive in time).

Figures of the named scene where the two laws differ most (success first, then
the difference in steps to 1 px) are written to --figures (default: beside the
report, comparison/<scene>/<law>/).  --report writes docs/comparison.md
(machine, date, command, tables).
"""

import dataclasses
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine  # noqa: E402
from robustness_study import OneLineParser, START_REGION, draw_start, run_record, with_start  # noqa: E402

from vpc_ros.core.closed_loop import (joints_of, make_solver, measure_features,  # noqa: E402
                                      run_closed_loop)
from vpc_ros.core.scenario import ConfigError, build_scenario, load_params  # noqa: E402
from vpc_ros.tools.run import resolve_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = [f'omega{i:02d}' for i in range(1, 11)]
LAWS = ('vpc', 'vpc_tau', 'ibvs')   # the VPC with cost (6), with vpc.cost_time_constant, IBVS
ONE_PX = 1.0
TAIL_SCENES = ('omega03', 'omega04')
TAIL_WEIGHTS = (10.0, 30.0, 100.0, 300.0, 1000.0)   # on the steps from the best IBVS's on
ROBUSTNESS_CONFIG = 'omega07'


def named_scenes(folder=ROOT / 'config'):
    """Table 1's scenes and every cluttered_*.yaml present in ``folder``, as (name, path)."""
    scenes = [(name, resolve_config(name)) for name in TABLE1]
    scenes += [(path.stem, path) for path in sorted(Path(folder).glob('cluttered_*.yaml'))]
    return scenes


def law_overrides(law, gain, tau=None):
    """The -p overrides of one of LAWS; ``tau``: vpc_tau's vpc.cost_time_constant (s).

    vpc is the paper's cost (6) on every scene, whatever the scene's file sets.
    """
    weights = []
    if law == 'vpc':
        weights = ['vpc.cost_time_constant:=0.0']
    elif law == 'vpc_tau':
        weights = [f'vpc.cost_time_constant:={float(tau)!r}']
    return [f"controller.law:={'ibvs' if law == 'ibvs' else 'vpc'}", f'controller.ibvs_gain:={float(gain)}',
            *weights]


def law_label(law, tau):
    """How the report names one of LAWS."""
    return {'vpc': 'vpc, cost (6)', 'vpc_tau': f'vpc, tau {tau:g} s'}.get(law, law)


def steps_to(run, threshold):
    """First step k with ||S(k) - S*|| < threshold px (the final state counts), or None."""
    errors = [rec.feature_error for rec in run.steps]
    errors.append(float(np.linalg.norm(run.final_features - run.desired)))
    below = [k for k, e in enumerate(errors) if e < threshold]
    return below[0] if below else None


def run_scene(params, max_steps=None):
    """One closed loop of a parameter dict: the robustness study's record plus the comparison's."""
    scenario = build_scenario(params)
    run = run_closed_loop(scenario, max_steps=max_steps)
    record = run_record(scenario, run)
    record['steps_to_1px'] = steps_to(run, ONE_PX)
    record['steps_to_goal'] = record['steps'] if record['converged'] else None
    record['success'] = bool(record['converged'] and not record['collision'] and not record['view_lost'])
    record['last_status'] = run.steps[-1].result.status if run.steps else None
    return record


def _job(job):
    kind, name, law, params, max_steps = job
    started = time.perf_counter()
    record = run_scene(params, max_steps)
    record['wall_s'] = time.perf_counter() - started
    return kind, name, law, params['controller.ibvs_gain'], record


def jobs_of(args):
    """Every closed loop of the study, as (kind, name, law, params, max_steps)."""
    jobs = []
    tau = args.cost_time_constant
    for name, path in named_scenes():
        for law in LAWS:
            jobs.append(('scene', name, law, load_params(path, law_overrides(law, args.gain, tau)),
                         args.max_steps))
    for name in TAIL_SCENES:
        for gain in args.gains:
            if gain != args.gain:
                jobs.append(('gain', name, 'ibvs',
                             load_params(resolve_config(name), law_overrides('ibvs', gain)), args.max_steps))
    base = load_params(resolve_config(ROBUSTNESS_CONFIG))
    base_scenario = with_start(base, base['robot.initial_pose'])
    for i in range(args.starts):
        start, _ = draw_start(base_scenario, np.random.default_rng([args.seed, i]))
        for law in LAWS:
            params = {**load_params(resolve_config(ROBUSTNESS_CONFIG), law_overrides(law, args.gain, tau)),
                      'robot.initial_pose': [float(v) for v in start]}
            jobs.append(('start', f'start {i}', law, params, args.max_steps))
    return jobs


def tail_analysis(name, ibvs_steps, random_starts, seed):
    """The VPC's plan at k = 0 on ``name``: its optimum of cost (6) and the cost of an earlier arrival."""
    from scipy.optimize import least_squares

    scenario = build_scenario(load_params(resolve_config(name), law_overrides('vpc', 1.0)))   # cost (6)
    st = scenario.settings
    n_p, n_c, n_u = st.prediction_horizon, st.control_horizon, scenario.n_inputs
    tight = dataclasses.replace(st, tolerance=1e-10, max_iterations=500)
    args = (*measure_features(scenario, scenario.initial_state),
            joints_of(scenario, *scenario.initial_state[3:5]), np.zeros((0, 3)))
    s_star = scenario.desired_features()

    def arrival(features):
        errors = np.linalg.norm(np.asarray(features) - s_star, axis=(1, 2))
        below = np.flatnonzero(errors < ONE_PX)
        return int(below[0]) + 1 if below.size else None

    default = make_solver(scenario).solve(*args)
    cold = make_solver(scenario, tight).solve(*args)
    lower = np.tile(st.bounds.lower, (n_c, 1))
    upper = np.tile(st.bounds.upper, (n_c, 1))
    rng = np.random.default_rng(seed)
    multi = []
    for _ in range(random_starts):
        solver = make_solver(scenario, tight)
        solver._previous = lower + rng.random(lower.shape) * (upper - lower)
        result = solver.solve(*args, shift=0)
        multi.append((result.cost, result.status))
    out = {'scene': name, 'default_cost': default.cost, 'default_status': default.status,
           'default_arrival': arrival(default.prediction.features), 'cold_tight_cost': cold.cost,
           'cold_tight_arrival': arrival(cold.prediction.features),
           'multi_start_costs': [c for c, _ in multi], 'multi_start_statuses': [s for _, s in multi],
           'random_starts': random_starts, 'ibvs_steps': ibvs_steps}
    if ibvs_steps is None or not 1 <= ibvs_steps <= n_p:
        return out
    problem = make_solver(scenario).problem
    best = None
    for tail_weight in TAIL_WEIGHTS:
        weight = np.ones(n_p)
        weight[ibvs_steps - 1:] = np.sqrt(tail_weight)
        rows = np.repeat(weight, 2 * len(s_star))

        def residual(u, rows=rows):
            return rows * problem.evaluate(u.reshape(n_c, n_u), *args, derivatives=False).residual

        def jacobian(u, rows=rows):
            return rows[:, None] * problem.evaluate(u.reshape(n_c, n_u), *args).d_residual

        fit = least_squares(residual, np.clip(cold.sequence, lower, upper).reshape(-1), jac=jacobian,
                            bounds=(lower.reshape(-1), upper.reshape(-1)), xtol=1e-12, ftol=1e-12,
                            max_nfev=2000)
        early = problem.evaluate(fit.x.reshape(n_c, n_u), *args, derivatives=False)
        reach = arrival(early.prediction.features)
        if reach is not None and reach <= ibvs_steps and (best is None or early.cost < best[0]):
            best = (early.cost, reach, tail_weight)
    if best is not None:
        out.update(early_cost=best[0], early_arrival=best[1], early_weight=best[2])
    return out


def run_study(args, progress=None):
    jobs = jobs_of(args)
    results = []
    with multiprocessing.get_context('spawn').Pool(args.jobs) as pool:
        for result in pool.imap(_job, jobs):
            results.append(result)
            if progress:
                progress(result)
    scenes, gains, starts = {}, {}, {}
    for kind, name, law, gain, record in results:
        if kind == 'scene':
            scenes.setdefault(name, {})[law] = record
            if law == 'ibvs' and name in TAIL_SCENES:
                gains.setdefault(name, {})[gain] = record
        elif kind == 'gain':
            gains.setdefault(name, {})[gain] = record
        else:
            starts.setdefault(name, {})[law] = record
    tails = []
    for name in TAIL_SCENES:
        if name in gains:
            best = [r['steps_to_1px'] for r in gains[name].values() if r['steps_to_1px'] is not None]
            tails.append(tail_analysis(name, min(best) if best else None, args.random_starts, args.seed))
    return {'scenes': scenes, 'gains': {n: {str(g): r for g, r in v.items()} for n, v in gains.items()},
            'starts': starts, 'tails': tails}


def most_different(scenes):
    """The named scene where VPC and IBVS differ most: success first, then steps to 1 px."""
    def score(item):
        vpc, ibvs = item[1]['vpc'], item[1]['ibvs']
        a, b = vpc['steps_to_1px'], ibvs['steps_to_1px']
        gap = abs(a - b) if a is not None and b is not None else 1000
        return (vpc['success'] != ibvs['success'], vpc['collision'] != ibvs['collision'], gap)
    return max(scenes.items(), key=score)[0]


def write_figures(name, gain, tau, folder, max_steps=None):
    """summary.json, trajectory.csv and the figures of every law on scene ``name``."""
    from vpc_ros.tools.run import write_run

    path = dict(named_scenes())[name]
    for law in LAWS:
        scenario = build_scenario(load_params(path, law_overrides(law, gain, tau)))
        out = Path(folder) / name / law
        write_run(run_closed_loop(scenario, max_steps=max_steps), out, title=f'{name} {law}')
        (out / 'predictions.csv').unlink(missing_ok=True)


def _short(status):
    """A status up to its second colon ('stopped: stalled'), '-' for none."""
    return '-' if status is None else ':'.join(str(status).split(':')[:2]).strip()


def _cell(value, fmt='{}'):
    return '-' if value is None else fmt.format(value)


def _clearance(record):
    if record['min_arc_clearance_m'] is None:
        return '-'
    return f"{record['min_arc_clearance_m']:.3f}" + (' **collision**' if record['collision'] else '')


def scene_rows(scenes, tau):
    lines = ['| Scene | Law | Success | Converged | Steps to the goal | Steps to 1 px | Final error (px) '
             '| Min clearance on the arcs (m) | Safety zone entered | Landmark left the image '
             '| Last status |',
             '|---|---|---|---|---|---|---|---|---|---|---|']
    for name, laws in scenes.items():
        for law in LAWS:
            r = laws[law]
            lines.append(f"| {name} | {law_label(law, tau)} | {'yes' if r['success'] else '**no**'} | "
                         f"{'yes' if r['converged'] else 'no'} | {_cell(r['steps_to_goal'])} | "
                         f"{_cell(r['steps_to_1px'])} | {r['final_feature_error_px']:.2f} | "
                         f"{_clearance(r)} | "
                         f"{'yes' if r['safety_zone_entered'] else 'no'} | "
                         f"{'yes' if r['view_lost'] else 'no'} | {_short(r['last_status'])} |")
    return lines


def start_rows(starts, tau):
    lines = ['| Law | Starts | Success | Converged | Collisions | Safety zone entered '
             '| Landmark left the image | Steps to 1 px, median (converged runs) | Least arc clearance (m) |',
             '|---|---|---|---|---|---|---|---|---|']
    for law in LAWS:
        records = [v[law] for v in starts.values()]
        n = len(records)
        to_1px = [r['steps_to_1px'] for r in records if r['steps_to_1px'] is not None]
        clear = [r['min_arc_clearance_m'] for r in records if r['min_arc_clearance_m'] is not None]
        lines.append(f"| {law_label(law, tau)} | {n} | {sum(r['success'] for r in records)} | "
                     f"{sum(r['converged'] for r in records)} | {sum(r['collision'] for r in records)} | "
                     f"{sum(r['safety_zone_entered'] for r in records)} | "
                     f"{sum(r['view_lost'] for r in records)} | "
                     f"{_cell(float(np.median(to_1px)) if to_1px else None, '{:.0f}')} | "
                     f"{_cell(min(clear) if clear else None, '{:.3f}')} |")
    lines.append('')
    for law in LAWS[:-1]:
        both = [(v[law]['steps_to_1px'], v['ibvs']['steps_to_1px']) for v in starts.values()
                if v[law]['steps_to_1px'] is not None and v['ibvs']['steps_to_1px'] is not None]
        faster = sum(a < b for a, b in both)
        slower = sum(a > b for a, b in both)
        lines.append(f'- Starts where {law_label(law, tau)} and ibvs both reach 1 px: {len(both)}; the VPC '
                     f'is faster on {faster}, slower on {slower}, as fast on {len(both) - faster - slower}.')
    return lines


def gain_rows(gains, scenes, tau):
    """Steps to 1 px of IBVS at each gain, then of the VPC with each cost, on the tail scenes."""
    names = sorted(gains)
    values = sorted({float(g) for n in names for g in gains[n]})
    lines = ['| Law | ' + ' | '.join(f'{n}: steps to 1 px' for n in names) + ' |',
             '|---|' + '---|' * len(names)]
    for g in values:
        lines.append(f'| ibvs, gain {g:g} 1/s | ' + ' | '.join(
            _cell(gains[n].get(str(g), {}).get('steps_to_1px')) for n in names) + ' |')
    for law in LAWS[:-1]:
        lines.append(f'| {law_label(law, tau)} | ' + ' | '.join(
            _cell(scenes.get(n, {}).get(law, {}).get('steps_to_1px')) for n in names) + ' |')
    return lines


def _multi_start_text(t):
    costs = np.asarray(t['multi_start_costs'], dtype=float)
    if not costs.size:
        return ''
    same = np.abs(costs - t['cold_tight_cost']) <= 1e-4 * t['cold_tight_cost']
    text = (f"; from {costs.size} random plans: least J = {costs.min():.1f}, {int(same.sum())} of "
            f"{costs.size} end at the cold start's optimum")
    others = sorted({s for s, ok in zip(t['multi_start_statuses'], same) if not ok})
    if not others:
        return text
    higher = bool(np.all(costs[~same] > t['cold_tight_cost']))
    return text + f" (the others: {', '.join(others)}{', higher J' if higher else ''})"


def tail_rows(tails):
    lines = []
    for t in tails:
        lines.append(f"- {t['scene']}: the VPC's plan at k = 0 has cost (6) J = {t['default_cost']:.1f} px^2 "
                     f"({t['default_status']}) and reaches 1 px at predicted step "
                     f"{_cell(t['default_arrival'])}; "
                     f"from a cold start with tolerance 1e-10: J = {t['cold_tight_cost']:.1f}, 1 px at step "
                     f"{_cell(t['cold_tight_arrival'])}"
                     + _multi_start_text(t) + '.')
        if 'early_cost' in t:
            more = 100 * (t['early_cost'] / t['cold_tight_cost'] - 1)
            lines.append(f"  The cheapest plan found that reaches 1 px by step {t['ibvs_steps']} (the best "
                         f"IBVS) has J = {t['early_cost']:.1f} px^2, {more:.0f} % more (it reaches 1 px at "
                         f"step {_cell(t['early_arrival'])}; later steps weighted {t['early_weight']:g} in "
                         f"its fit).")
    return lines


def tail_verdict(tails, scenes, tau):
    """What the tail analysis shows, from its figures (one paragraph)."""
    optimal = all(abs(t['default_cost'] - t['cold_tight_cost']) <= 1e-4 * t['cold_tight_cost']
                  and min(t['multi_start_costs'], default=np.inf) >= t['cold_tight_cost'] * (1 - 1e-4)
                  for t in tails)

    def follows_plan(t):
        closed = scenes.get(t['scene'], {}).get('vpc', {}).get('steps_to_1px')
        planned = t['default_arrival']
        return closed is not None and planned is not None and abs(closed - planned) <= 1

    follows = all(follows_plan(t) for t in tails)
    dearer = all('early_cost' in t and t['early_cost'] > t['cold_tight_cost'] for t in tails)
    if not optimal:
        return ('The default solve stops short of the optimum of cost (6) on at least one scene '
                '(above): the solver, not the cost, slows the tail there.')
    text = ('The VPC solves the paper\'s cost to its optimum: the default solve, a cold start at a '
            'tolerance of 1e-10 agree, and no random initial plan ends lower' + (
                ', and the closed loop reaches 1 px when that plan predicts it. ' if follows else '. ')
            + 'The optimum drives fast at first (most of cost (6) is the large early error) and leaves a '
            'few pixels that only the slow lateral motion of the camera removes (Delta_rp omega_r: the '
            'base turning at its bound while the pan compensates).')
    if dearer:
        text += (' A plan that reaches 1 px as early as the best IBVS exists, but cost (6) ranks it '
                 'lower: a faster tail needs another cost (a weight on the later predictions), not '
                 'another solver or stopping rule.')
    weighted = [(t['scene'], scenes.get(t['scene'], {}).get('vpc_tau', {}).get('steps_to_1px'),
                 t['ibvs_steps']) for t in tails]
    if weighted and all(w is not None and b is not None for _, w, b in weighted):
        as_fast = all(w <= b for _, w, b in weighted)
        text += (" With the cost's exponential weights over the horizon "
                 f'(vpc.cost_time_constant = {tau:g} s) '
                 'the VPC reaches 1 px in ' + ', '.join(f'{w} steps on {n}' for n, w, _ in weighted)
                 + ', against ' + ', '.join(f'{b}' for _, _, b in weighted) + ' for the best IBVS: '
                 + ('as fast or faster, with its constraints kept.' if as_fast else 'still slower.'))
    return text


def report(out):
    scenes, starts, tau = out['scenes'], out['starts'], out['cost_time_constant']
    differ = out['figures_scene']
    rel = out['figures_rel']
    region = ', '.join(f'{k} in [{lo:g}, {hi:g}]' for k, (lo, hi) in START_REGION.items())
    lines = [
        '# IBVS beside the VPC', '',
        'Generated by `benchmarks/comparison_study.py` (its docstring says what each figure is). '
        'The laws run headless on the exact plant with exact measurements, each behind the guarded '
        "controller (goal latch, stall watchdog, stops): the VPC with the paper's cost (6) (vpc), the VPC "
        f"with the cost weighted exp((t - N_p T_s) / tau) over the horizon (`vpc.cost_time_constant`, "
        f"tau = {tau:g} s) and IBVS. IBVS is Q = -lambda (L_s J_r)^+ (S - S*) "
        '(`controller.law: ibvs`, vpc_ros/core/ibvs.py), scaled into the input bounds with its direction '
        'kept; it knows no obstacle and no image boundary.', '',
        f"- machine: {out['machine']}", f"- date: {out['date']}",
        f"- command: `.venv/bin/python {out['command'].strip()}`",
        f"- IBVS gain lambda = {out['gain']:g} 1/s; wall time {out['wall_s']:.0f} s", '',
        '## Table 1 scenes' + (' and cluttered scenes' if any(n.startswith('cluttered') for n in scenes)
                               else ''),
        '', *scene_rows(scenes, tau), '',
        'Success: converged, no collision, the landmark always in the image. A collision is counted '
        'wherever the robot and an obstacle disc overlap on the executed arcs, whether or not the law was '
        'told about the obstacle.', '',
        f'## Random starts ({ROBUSTNESS_CONFIG}, the robustness study\'s start region: {region}; '
        f"seed {out['seed']})", '', *start_rows(starts, tau), '',
        '## IBVS gain and the VPC\'s tail (obstacle-free scenes)', '',
        *gain_rows(out['gains'], scenes, tau), '',
        *tail_rows(out['tails']), '', tail_verdict(out['tails'], out['scenes'], tau), '',
        f'## Where the laws differ most: {differ}', '',
        *[f'![{differ} {law} {fig}]({rel}/{differ}/{law}/{fig}.png)' for law in LAWS
          for fig in ('top_view', 'image_plane', 'inputs')], '']
    return '\n'.join(lines)


def parse_args(argv):
    parser = OneLineParser(prog='comparison_study', description=__doc__.split('\n\n')[0])
    parser.add_argument('--starts', type=int, default=100, help='random starts on omega07 (default 100)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--jobs', type=int, default=2)
    parser.add_argument('--gain', type=float, default=1.0, help='IBVS gain lambda (1/s) of the main tables')
    parser.add_argument('--gains', default='0.5,1.0,2.0,4.0', help='IBVS gains tried on Omega_3 and Omega_4')
    parser.add_argument('--cost-time-constant', type=float, default=1.0,
                        help="the weighted VPC's vpc.cost_time_constant tau (s, > 0; default 1.0)")
    parser.add_argument('--random-starts', type=int, default=8, help='random plans of the tail analysis')
    parser.add_argument('--max-steps', type=int, help='closed-loop step limit (default run.max_steps)')
    parser.add_argument('--figures', help='figure folder (default: comparison/ beside the report)')
    parser.add_argument('--report', help='write the markdown report (docs/comparison.md)')
    parser.add_argument('--json', help='write every record to this file')
    args = parser.parse_args(argv)
    try:
        args.gains = [float(g) for g in args.gains.split(',') if g]
    except ValueError:
        parser.error(f'--gains must be a comma list of numbers; got {args.gains!r}')
    for name in ('gain', 'cost_time_constant'):
        value = getattr(args, name)
        if not (np.isfinite(value) and value > 0):
            parser.error(f'--{name.replace("_", "-")} must be a finite number > 0; got {value}')
    if not all(np.isfinite(g) and g > 0 for g in args.gains):
        parser.error(f'--gains must be finite numbers > 0; got {args.gains}')
    if args.gain not in args.gains:
        args.gains.append(args.gain)
    for name in ('starts', 'random_starts'):
        if getattr(args, name) < 0:
            parser.error(f'--{name.replace("_", "-")} must be >= 0; got {getattr(args, name)}')
    if args.jobs < 1 or (args.max_steps is not None and args.max_steps < 1):
        parser.error('--jobs and --max-steps must be >= 1')
    try:
        for _, path in named_scenes():
            for law in LAWS:
                build_scenario(load_params(path, law_overrides(law, args.gain, args.cost_time_constant)))
    except ConfigError as exc:
        parser.error(str(exc))
    return args


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    started = time.perf_counter()
    print(f'machine: {machine()}', flush=True)

    def progress(result):
        kind, name, law, gain, r = result
        print(f"{kind:5s} {name:12s} {law:7s} gain {gain:g}: converged {r['converged']}, steps "
              f"{r['steps']}, to 1 px {r['steps_to_1px']}, collision {r['collision']}, image lost "
              f"{r['view_lost']} ({r['wall_s']:.1f} s)", flush=True)

    out = run_study(args, progress)
    out['figures_scene'] = most_different(out['scenes'])
    report_dir = Path(args.report).parent if args.report else Path('.')
    figures = Path(args.figures) if args.figures else report_dir / 'comparison'
    write_figures(out['figures_scene'], args.gain, args.cost_time_constant, figures, args.max_steps)
    command = ' '.join(['benchmarks/comparison_study.py', *(sys.argv[1:] if argv is None else argv)])
    out.update(machine=machine(), date=time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()), command=command,
               gain=args.gain, cost_time_constant=args.cost_time_constant, seed=args.seed,
               wall_s=time.perf_counter() - started,
               figures_rel=str(Path(figures).resolve().relative_to(report_dir.resolve()))
               if Path(figures).resolve().is_relative_to(report_dir.resolve()) else str(figures))
    for t in out['tails']:
        print(t, flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float) + '\n', encoding='utf-8')
    if args.report:
        Path(args.report).write_text(report(out), encoding='utf-8')
        print(f'report -> {args.report}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
