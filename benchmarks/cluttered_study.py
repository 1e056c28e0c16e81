"""Navigation in clutter: random circles between start and goal, without and with the escape.

    .venv/bin/python benchmarks/cluttered_study.py [--seed 0] [--scenes 20,10] [--jobs 2]
        [--config omega07] [--max-steps N] [-p name:=value ...] [--json FILE] [--report FILE.md]
        [--figures DIR] [--export COUNT:INDEX FILE.yaml ...]

Scenes are variants of the base config (omega07: the start, the landmark, S* and the
VPC settings): SETS lists (name, obstacle count, largest detour ratio).  Each circle
has a radius drawn in RADII (m) and a centre drawn uniformly in the band between the
start's and the goal's base positions (a fraction FRACTION of the way along the
segment, LATERAL m either side of it).  A scene is kept when the start and the goal
base positions are CLEAR m outside every inflated circle (r_o + r_r + d_s) and a
collision-free passage for the inflated robot exists
(:func:`vpc_ros.core.passage.shortest_passage`, grid RESOLUTION m) whose length
is at most the set's ratio times the straight line; its detour ratio is reported.
Scene i of a set is drawn from the generator seeded (seed, set index, i), so scenes do
not depend on --jobs, and draws rejected on the way are counted.

Every scene runs twice in the same process, the escape disabled (today's controller,
``vpc.escape.enabled: false``) and enabled, with the guarded controller of the headless
loop (exact measurements, every obstacle known).  Per run: converged (||S - S*|| <
run.convergence_threshold), collision (robot and obstacle discs overlap on an executed
arc, sampled 10 times per period), least clearance (m), steps, final ||S - S*|| (px),
path length over the straight line, escape attempts and plans adopted, and the
step time (ms, escape included: median and worst of the steps that solved after the
first, and the first, cold, step).  Success = converged without collision.
--figures DIR also runs the shipped scenes SHIPPED (config/cluttered_8.yaml, cluttered_12.yaml)
both ways, as vpc_run does, writes each run's record and figures to
DIR/cluttered/<scene>/<condition>/ and adds them to the report.  --export writes scene
INDEX of the set of COUNT obstacles as a params file (the base config with its circles
and the escape enabled): that is how the shipped scenes were made.
"""

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))

from machine import machine, map_jobs  # noqa: E402
from robustness_study import arc_clearance  # noqa: E402

from vpc_ros.core.closed_loop import make_controller, run_closed_loop  # noqa: E402
from vpc_ros.core.passage import path_length, shortest_passage  # noqa: E402
from vpc_ros.core.scenario import ConfigError, build_scenario, load_params  # noqa: E402
from vpc_ros.tools.run import resolve_config, write_run  # noqa: E402

SETS = (('8 obstacles', 8, 1.25), ('12 obstacles', 12, 1.6))
RADII = (0.08, 0.22)          # m, range of the circle radii
FRACTION = (0.1, 0.9)         # of the way from the start's to the goal's base position
LATERAL = 1.0                 # m either side of the start-goal segment
CLEAR = 0.05                  # m: start and goal this far outside every inflated circle
RESOLUTION = 0.025            # m, grid of the passage
CONDITIONS = ('disabled', 'escape')
SHIPPED = ('cluttered_8', 'cluttered_12')
FIGURE_ROWS = (('converged', 'converged', '{}'), ('steps', 'steps', '{}'),
               ('final feature error (px)', 'final_feature_error_px', '{:.2f}'),
               ('least obstacle clearance (m)', 'min_obstacle_clearance_m', '{:.3f}'),
               ('last status', 'last_status', '{}'))
MAX_DRAWS = 20000


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr, exit code 2."""

    def error(self, message):
        self.exit(2, f'{self.prog}: error: {message}\n')


def goal_base(scenario):
    """The base position (2,) m at the goal camera pose with the pan at 0 (the goal's base, roughly)."""
    x_c, y_c, th = scenario.goal_pose
    back = scenario.mounting.delta_rp + scenario.mounting.c_x
    return np.array([x_c - back * np.cos(th), y_c - back * np.sin(th)])


def inflation(scenario):
    """r_r + d_s (m): what each circle grows by for the point robot."""
    return scenario.settings.robot_radius + scenario.settings.safety_distance


def draw_scene(scenario, count, max_ratio, rng, max_draws=MAX_DRAWS):
    """(circles (count, 3) world m, detour ratio, passage (n, 2), rejected Counter) of one kept scene."""
    start, goal = np.asarray(scenario.initial_state[:2], dtype=float), goal_base(scenario)
    along = goal - start
    straight = float(np.linalg.norm(along))
    normal = np.array([-along[1], along[0]]) / straight
    grow = inflation(scenario)
    rejected = Counter()
    for _ in range(max_draws):
        t = rng.uniform(*FRACTION, count)
        n = rng.uniform(-LATERAL, LATERAL, count)
        r = rng.uniform(*RADII, count)
        centres = start + t[:, None] * along + n[:, None] * normal
        circles = np.column_stack((centres, r))
        ends = np.array([start, goal])
        gap = np.linalg.norm(ends[:, None] - centres[None], axis=-1) - (r + grow)
        if gap.min() < CLEAR:
            rejected['start or goal not clear'] += 1
            continue
        passage = shortest_passage(start, goal, circles, grow, resolution=RESOLUTION)
        if passage is None:
            rejected['no passage'] += 1
            continue
        ratio = path_length(passage) / straight
        if ratio > max_ratio:
            rejected['detour too long'] += 1
            continue
        return circles, ratio, passage, rejected
    raise RuntimeError(f'no acceptable scene of {count} obstacles in {max_draws} draws')


def scene_params(params, circles, escape):
    """The base params with these circles and vpc.escape.enabled = escape."""
    return {**params, 'obstacles.circles': [round(float(v), 4) for v in np.ravel(circles)],
            'vpc.escape.enabled': bool(escape)}


def run_record(scenario, run):
    """The per-run figures of a finished closed loop (module docstring)."""
    st = scenario.settings
    states = np.array([rec.state[:4] for rec in run.steps]).reshape(-1, 4)
    commands = np.array([rec.result.command[:3] for rec in run.steps]).reshape(-1, 3)
    clearance = arc_clearance(scenario.obstacles, st.robot_radius, states, commands, scenario.delta_t,
                              run.final_state)
    xy = np.vstack((states[:, :2], run.final_state[None, :2]))
    straight = float(np.linalg.norm(goal_base(scenario) - scenario.initial_state[:2]))
    times = [float(rec.result.solve_time_ms) for rec in run.steps[1:]
             if getattr(rec.result, 'mode', 'vpc') != 'stop']      # solving steps, the cold one apart
    modes = Counter(getattr(rec.result, 'mode', 'vpc') for rec in run.steps)
    escapes = [getattr(rec.result, 'escape', None) for rec in run.steps]
    return {
        'converged': bool(run.converged),
        'collision': bool(clearance is not None and clearance < 0.0),
        'min_arc_clearance_m': clearance,
        'steps': len(run.steps),
        'final_feature_error_px': float(np.linalg.norm(run.final_features - run.desired)),
        'path_ratio': path_length(xy) / straight,
        'escape_attempts': sum(e is not None for e in escapes),
        'escape_adopted': sum(bool(e is not None and e.startswith('adopted')) for e in escapes),
        'modes': dict(modes),
        'solve_ms_median': float(np.median(times)) if times else 0.0,
        'solve_ms_max': float(max(times, default=0.0)),
        'cold_start_ms': float(run.steps[0].result.solve_time_ms) if run.steps else 0.0,
    }


_WORKER = {}


def _init_worker(config, overrides):
    _WORKER['params'] = load_params(resolve_config(config), overrides)


def run_scene(set_index, index, seed, conditions, max_steps=None):
    """Scene ``index`` of set ``set_index``: draw it, run every condition (worker side)."""
    params = _WORKER['params']
    name, count, max_ratio = SETS[set_index]
    base = build_scenario(scene_params(params, [], False))
    rng = np.random.default_rng([seed, set_index, index])
    circles, ratio, _, rejected = draw_scene(base, count, max_ratio, rng)
    out = {'set': name, 'index': index, 'circles': circles.round(4).tolist(), 'detour_ratio': ratio,
           'rejected': dict(rejected), 'conditions': {}}
    for condition in conditions:
        scenario = build_scenario(scene_params(params, circles, condition == 'escape'))
        started = time.perf_counter()
        run = run_closed_loop(scenario, max_steps=max_steps, solver=make_controller(scenario))
        record = run_record(scenario, run)
        record['wall_s'] = time.perf_counter() - started
        out['conditions'][condition] = record
    return out


def _run_scene(job):
    return run_scene(*job)


def summarise(records):
    """Aggregate figures of one condition of one set."""
    ok = [r['converged'] and not r['collision'] for r in records]
    done = [r for r, good in zip(records, ok) if good]
    return {
        'scenes': len(records),
        'success': int(sum(ok)),
        'success_rate': float(np.mean(ok)) if records else 0.0,
        'collisions': int(sum(r['collision'] for r in records)),
        'min_arc_clearance_m': float(min(r['min_arc_clearance_m'] for r in records)),
        'steps_median': float(np.median([r['steps'] for r in done])) if done else None,
        'path_ratio_median': float(np.median([r['path_ratio'] for r in done])) if done else None,
        'final_error_px_failed': sorted(round(r['final_feature_error_px'], 1)
                                        for r, good in zip(records, ok) if not good),
        'escape_attempts': int(sum(r['escape_attempts'] for r in records)),
        'escape_adopted': int(sum(r['escape_adopted'] for r in records)),
        'solve_ms_median': float(np.median([r['solve_ms_median'] for r in records])),
        'solve_ms_max': float(max(r['solve_ms_max'] for r in records)),
        'cold_start_ms_median': float(np.median([r['cold_start_ms'] for r in records])),
    }


def run_study(config='omega07', scenes=(20, 10), seed=0, jobs=1, conditions=CONDITIONS, max_steps=None,
              overrides=(), progress=None):
    """Run the study; {'scenes': [...], 'summary': {set: {condition: {...}}}, 'rejected': {...}}."""
    overrides = list(overrides)
    jobs_list = [(s, i, seed, tuple(conditions), max_steps) for s, n in enumerate(scenes) for i in range(n)]
    results = map_jobs(_run_scene, jobs_list, jobs, _init_worker, (config, overrides), progress)
    summary, rejected = {}, Counter()
    for name, _, _ in SETS:
        mine = [r for r in results if r['set'] == name]
        if not mine:
            continue
        for r in mine:
            rejected.update(r['rejected'])
        summary[name] = {c: summarise([r['conditions'][c] for r in mine]) for c in conditions}
        summary[name]['detour_ratio'] = [float(min(r['detour_ratio'] for r in mine)),
                                         float(np.median([r['detour_ratio'] for r in mine])),
                                         float(max(r['detour_ratio'] for r in mine))]
    return {'scenes': results, 'summary': summary, 'rejected': dict(rejected)}


HEADER = (f'{"scenes":14s} {"n":>3s} {"detour":>16s} {"escape":>8s} {"success":>8s} {"coll":>4s} '
          f'{"clear m":>7s} {"steps":>5s} {"path":>5s} {"esc/adopt":>9s} {"ms med/max":>11s}  '
          'failed: final px')


def table_lines(out):
    """The table: one row per set and condition."""
    lines = [HEADER, '-' * len(HEADER)]
    for name, by in out['summary'].items():
        lo, med, hi = by['detour_ratio']
        for condition in out['conditions']:
            s = by[condition]
            steps = '-' if s['steps_median'] is None else f'{s["steps_median"]:.0f}'
            path = '-' if s['path_ratio_median'] is None else f'{s["path_ratio_median"]:.2f}'
            detour = f'{lo:.2f}/{med:.2f}/{hi:.2f}'
            success = f'{s["success"]}/{s["scenes"]}'
            escapes = f'{s["escape_attempts"]}/{s["escape_adopted"]}'
            times = f'{s["solve_ms_median"]:.1f}/{s["solve_ms_max"]:.0f}'
            failed = ', '.join(f'{v:g}' for v in s['final_error_px_failed']) or '-'
            lines.append(f'{name:14s} {s["scenes"]:3d} {detour:>16s} {condition:>8s} {success:>8s} '
                         f'{s["collisions"]:4d} {s["min_arc_clearance_m"]:7.3f} {steps:>5s} {path:>5s} '
                         f'{escapes:>9s} {times:>11s} {s["cold_start_ms_median"]:7.0f}  {failed}')
    return lines


LEGEND = """n: scenes; detour: passage length over the straight line (min/median/max); escape: disabled
(today's controller) or escape (vpc.escape.enabled); success: converged without collision; coll: robot
and obstacle discs overlap on an executed arc; clear m: least clearance (centre distance - r_o - r_r)
of all runs along the executed arcs (d_s = {d_s:g} m); steps, path: median over the successful runs of
the steps and of the executed path over the straight line; esc/adopt: escape attempts / plans adopted
(all runs); ms med/max: median of the runs' median solve times and the worst step, over the steps
that solved (not stopped) after the first; cold ms: median time of the first step (escape included);
failed: final ||S - S*|| of the runs that did not succeed"""


def result_lines(out):
    """The printed result (and the report's body)."""
    rejected = ', '.join(f'{n} {why}' for why, n in sorted(out['rejected'].items())) or 'none'
    return [f'machine: {out["machine"]}',
            f'{out["config"]} variants; seed {out["seed"]}; {out["jobs"]} jobs; {out["wall_s"]:.0f} s; '
            f'draws rejected: {rejected}',
            *table_lines(out), LEGEND.format(d_s=out['safety_distance_m'])]


def run_figures(folder):
    """{scene: {condition: summary}}: the shipped scenes run both ways, records and figures in folder."""
    out = {}
    for stem in SHIPPED:
        out[stem] = {}
        for condition in CONDITIONS:
            switch = f'vpc.escape.enabled:={str(condition == "escape").lower()}'
            scenario = build_scenario(load_params(resolve_config(stem), [switch]))
            out[stem][condition] = write_run(run_closed_loop(scenario), Path(folder) / 'cluttered' / stem /
                                             condition, title=f'{stem}, {condition}')
            s = out[stem][condition]
            print(f'{stem} {condition}: converged {s["converged"]}, {s["steps"]} steps, final '
                  f'{s["final_feature_error_px"]:.2f} px', file=sys.stderr)
    return out


def figure_lines(figures):
    """The report's section on the shipped scenes: a table per scene and its figures."""
    lines = []
    for stem, runs in figures.items():
        lines += ['', f'## config/{stem}.yaml', '', '| | ' + ' | '.join(runs) + ' |',
                  '|---|' + '---|' * len(runs)]
        for label, key, fmt in FIGURE_ROWS:
            cells = ['-' if runs[c][key] is None else fmt.format(runs[c][key]).replace('|', '\\|')
                     for c in runs]
            lines.append(f'| {label} | ' + ' | '.join(cells) + ' |')
        for condition in runs:
            lines += ['', f'{stem}, {condition}:', '']
            lines += [f'![{stem} {condition} {fig}](cluttered/{stem}/{condition}/{fig}.png)'
                      for fig in ('top_view', 'image_plane')]
    return lines


def report(out):
    """docs/cluttered.md from a study's --json content."""
    return '\n'.join([
        '# Navigation in clutter', '',
        'Generated by `benchmarks/cluttered_study.py` (its docstring says how scenes are drawn and what '
        'each figure is). Older runs are in git.', '',
        f'- machine: {out["machine"]}', f'- date: {out["date"]}',
        f'- command: `.venv/bin/python {out["command"].strip()}`', '',
        '```', *result_lines(out), '```', *figure_lines(out.get('figures', {})), ''])


def export_scene(params, config_text, spec, path, seed):
    """Write scene SET:INDEX (e.g. 8:3, the set of 8 obstacles) as a params file at ``path``."""
    count, _, index = spec.partition(':')
    set_index = next((i for i, s in enumerate(SETS) if str(s[1]) == count), None)
    if set_index is None or not index.isdigit():
        raise ConfigError(f'--export {spec}: expected COUNT:INDEX with COUNT one of '
                          f'{", ".join(str(s[1]) for s in SETS)}')
    base = build_scenario(scene_params(params, [], False))
    _, count, max_ratio = SETS[set_index]
    circles, ratio, _, _ = draw_scene(base, count, max_ratio, np.random.default_rng([seed, set_index,
                                                                                     int(index)]))
    doc = yaml.safe_load(config_text)
    body = doc['/**']['ros__parameters']
    body['obstacles']['circles'] = [round(float(v), 4) for v in circles.ravel()]
    body['vpc'].setdefault('escape', {})['enabled'] = True
    head = (f'# A cluttered scene: {count} circles between start and goal, passage {ratio:.2f} x the\n'
            f'# straight line. Scene {index} of cluttered_study.py --seed {seed}, exported with\n'
            f'#   .venv/bin/python benchmarks/cluttered_study.py --seed {seed} --export {spec} {path}\n'
            f'# (the omega07 scene and settings with these obstacles; vpc.escape enabled).\n')
    Path(path).write_text(head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100),
                          encoding='utf-8')
    print(f'wrote {path}: {count} circles, detour ratio {ratio:.3f}')


def parse_args(argv):
    parser = OneLineParser(prog='cluttered_study', description=__doc__.split('\n\n')[0])
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--scenes', default='20,10',
                        help='scenes per set (8 then 12 obstacles), comma list (default 20,10)')
    parser.add_argument('--jobs', type=int, default=2, help='worker processes (default 2)')
    parser.add_argument('--config', default='omega07', help='base params file or shipped scene')
    parser.add_argument('--conditions', default='disabled,escape', help='disabled, escape or both')
    parser.add_argument('--max-steps', type=int, help='closed-loop step limit (default run.max_steps)')
    parser.add_argument('-p', dest='overrides', action='append', default=[], metavar='NAME:=VALUE')
    parser.add_argument('--json', help='write the summary and every run to this file')
    parser.add_argument('--report', help='write the markdown report (docs/cluttered.md) to this file')
    parser.add_argument('--figures', help='run the shipped scenes both ways, records and figures here')
    parser.add_argument('--export', nargs=2, action='append', default=[], metavar=('COUNT:INDEX', 'FILE'),
                        help='write that scene as a params file and exit; repeatable')
    args = parser.parse_args(argv)
    try:
        args.scenes = [int(v) for v in args.scenes.split(',')]
    except ValueError:
        parser.error(f'--scenes must be a comma list of integers; got {args.scenes!r}')
    if not 1 <= len(args.scenes) <= len(SETS) or min(args.scenes) < 0 or not sum(args.scenes):
        parser.error(f'--scenes must be 1 to {len(SETS)} counts >= 0, not all 0; got {args.scenes}')
    args.conditions = [c for c in args.conditions.split(',') if c]
    if not args.conditions or any(c not in CONDITIONS for c in args.conditions):
        parser.error(f'--conditions must be a comma list of {", ".join(CONDITIONS)}')
    if args.jobs < 1:
        parser.error(f'--jobs must be >= 1; got {args.jobs}')
    if args.max_steps is not None and args.max_steps < 1:
        parser.error(f'--max-steps must be >= 1; got {args.max_steps}')
    try:
        args.params = load_params(resolve_config(args.config), args.overrides)
        build_scenario(scene_params(args.params, [], False))
    except ConfigError as exc:
        parser.error(str(exc))
    return args


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    if args.export:
        text = resolve_config(args.config).read_text(encoding='utf-8')
        try:
            for spec, path in args.export:
                export_scene(args.params, text, spec, path, args.seed)
        except ConfigError as exc:
            print(f'cluttered_study: error: {exc}', file=sys.stderr)
            return 2
        return 0
    started = time.perf_counter()
    total, done = sum(args.scenes), []

    def progress(result):
        done.append(result)
        print(f'  {len(done)}/{total} scenes, {time.perf_counter() - started:.0f} s: {result["set"]} '
              f'#{result["index"]} ' + ' '.join(f'{c} {"ok" if v["converged"] else "FAIL"}'
                                                for c, v in result['conditions'].items()),
              file=sys.stderr, flush=True)

    study = run_study(args.config, args.scenes, args.seed, args.jobs, args.conditions, args.max_steps,
                      args.overrides, progress)
    out = {'config': args.config, 'overrides': args.overrides, 'seed': args.seed, 'jobs': args.jobs,
           'conditions': args.conditions, 'sets': [list(s) for s in SETS], 'radii_m': list(RADII),
           'safety_distance_m': args.params['vpc.safety_distance'],
           'wall_s': time.perf_counter() - started, 'machine': machine(),
           'date': time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime()),
           'command': 'benchmarks/cluttered_study.py ' + ' '.join(argv), **study}
    if args.figures:
        out['figures'] = run_figures(args.figures)
    print('\n'.join(result_lines(out)), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + '\n', encoding='utf-8')
    if args.report:
        Path(args.report).write_text(report(out), encoding='utf-8')
        print(f'wrote {args.report}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
