"""vpc_run: one headless closed-loop run of a scenario, with its record and figures.

    vpc_run CONFIG [--out DIR] [--max-steps N] [-p name:=value ...] [--animate FILE.gif]

CONFIG is a params YAML file, or the name of one shipped in the package's
config/ folder (``omega07``).  Writes DIR/summary.json, DIR/trajectory.csv,
DIR/predictions.csv and the figures, and with --animate an animated GIF of the
run (see :mod:`vpc_ros.tools.animation`).  Exit 0 after a run (converged or not,
see summary.json), 2 on a bad configuration or --animate path.
"""

import argparse
import json
import os
import sys
from importlib import resources
from pathlib import Path

import numpy as np

from vpc_ros.core.closed_loop import run_closed_loop
from vpc_ros.core.kinematics import robot_to_world
from vpc_ros.core.metrics import summarise
from vpc_ros.core.scenario import ConfigError, load_scenario
from vpc_ros.tools.trajectory_file import (INPUTS, PREDICTION_COLUMNS, columns, input_values,
                                           trajectory_header, write_csv)


def config_dirs():
    """Folders holding the shipped scenario files: the source tree, then share/vpc_ros/config."""
    package = Path(resources.files('vpc_ros'))
    yield package.parent / 'config'
    for prefix in (sys.prefix, *os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)):
        if prefix:
            yield Path(prefix) / 'share' / 'vpc_ros' / 'config'


def resolve_config(name):
    """A path to an existing file, or the shipped scenario of that name (with or without .yaml)."""
    if Path(name).is_file():
        return Path(name)
    stem = Path(name).name.removesuffix('.yaml')
    for folder in config_dirs():
        candidate = folder / f'{stem}.yaml'
        if candidate.is_file():
            return candidate
    raise ConfigError(f'config {name!r} is neither a file nor a shipped scenario (omega01 ... omega10)')


def run_rows(run):
    """trajectory.csv and predictions.csv rows of a :class:`~vpc_ros.core.closed_loop.Run`."""
    dt = run.scenario.delta_t
    rows, preds = [], []
    for rec in run.steps:
        r = rec.result
        feasible = '' if r.terminal_feasible is None else int(r.terminal_feasible)
        rows.append([rec.k * dt, rec.k, *rec.state, *input_values(r.command), *rec.features.reshape(-1),
                     rec.feature_error, r.cost, r.terminal_error, feasible, r.occultation_violation,
                     r.obstacle_violation, rec.obstacles_seen, r.iterations, r.solve_time_ms,
                     r.status])
        base = robot_to_world(rec.state, r.prediction.base_xy)
        cam = robot_to_world(rec.state, r.prediction.camera_pose[:, :2])
        theta_c = r.prediction.camera_pose[:, 2] + rec.state[2]
        for p in range(len(base)):
            preds.append([rec.k, p + 1, *base[p], *cam[p], theta_c[p]])
    k = len(run.steps)
    final_error = float(np.linalg.norm(run.final_features - run.desired))
    rows.append([k * dt, k, *run.final_state, *[''] * len(INPUTS), *run.final_features.reshape(-1),
                 final_error, '', '', '', '', '', '', '', '', 'final'])
    return rows, preds


def run_summary(run):
    """summary.json content of a run, without writing anything."""
    rows, _ = run_rows(run)
    return summarise(run.scenario, columns(trajectory_header(len(run.scenario.landmark)), rows))


def write_run(run, out_dir, title='', animate=None):
    """Write trajectory.csv, predictions.csv, summary.json and figures; returns the summary.

    ``animate``: also write the run's GIF to this path (see :mod:`vpc_ros.tools.animation`).
    """
    from vpc_ros.tools.figures import write_figures

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, preds = run_rows(run)
    header = trajectory_header(len(run.scenario.landmark))
    write_csv(out / 'trajectory.csv', header, rows)
    write_csv(out / 'predictions.csv', PREDICTION_COLUMNS, preds)
    table, predictions = columns(header, rows), columns(PREDICTION_COLUMNS, preds)
    summary = summarise(run.scenario, table)
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n', encoding='utf-8')
    write_figures(run.scenario, table, predictions, out, title)
    if animate is not None:
        from vpc_ros.tools.animation import write_animation
        write_animation(run.scenario, table, predictions, animate, title)
    return summary


def _printer(scenario, max_steps, stream):
    tty = stream.isatty()

    def show(rec):
        r = rec.result
        line = (f'step {rec.k + 1:4d}/{max_steps}  error {rec.feature_error:8.2f} px  '
                f'Q=[{" ".join(f"{q:+.3f}" for q in r.command)}]  '
                f'terminal {r.terminal_error:7.1f} px  solve {r.solve_time_ms:6.1f} ms  {r.status}')
        if tty:
            stream.write('\r' + line)
        elif rec.k % 10 == 0:
            stream.write(line + '\n')
        stream.flush()
    return show


def parse_args(argv):
    """Command line of vpc_run."""
    parser = argparse.ArgumentParser(prog='vpc_run', description=__doc__.split('\n\n')[0])
    parser.add_argument('config', help='params YAML file or shipped scenario name (omega01..omega10)')
    parser.add_argument('--out', help='output folder (default: out/<config name>)')
    parser.add_argument('--max-steps', type=int, help='closed-loop step limit (run.max_steps)')
    parser.add_argument('-p', dest='overrides', action='append', default=[], metavar='NAME:=VALUE',
                        help='override a parameter, ROS syntax; repeatable')
    parser.add_argument('--quiet', action='store_true', help='no progress output')
    parser.add_argument('--animate', metavar='FILE.gif', help='also write an animated GIF of the run')
    return parser.parse_args(argv)


def main(argv=None):
    """Entry point of vpc_run; returns the exit code."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        path = resolve_config(args.config)
        overrides = list(args.overrides)
        if args.max_steps is not None:
            overrides.append(f'run.max_steps:={args.max_steps}')
        scenario = load_scenario(path, overrides)
    except ConfigError as exc:
        print(f'vpc_run: error: {exc}', file=sys.stderr)
        return 2
    out = args.out or os.path.join('out', path.stem)
    if Path(out).exists() and not Path(out).is_dir():
        print(f'vpc_run: error: --out {out} exists and is not a folder', file=sys.stderr)
        return 2
    if args.animate is not None:
        from vpc_ros.tools.animation import AnimationPathError, check_path
        try:
            check_path(args.animate)
        except AnimationPathError as exc:
            print(f'vpc_run: error: {exc}', file=sys.stderr)
            return 2
    max_steps = scenario.params['run.max_steps']
    progress = None if args.quiet else _printer(scenario, max_steps, sys.stderr)
    run = run_closed_loop(scenario, progress=progress)
    if progress and sys.stderr.isatty():
        sys.stderr.write('\n')
    if args.animate is None:
        summary = write_run(run, out, title=path.stem)
    else:
        try:
            summary = write_run(run, out, title=path.stem, animate=args.animate)
        except AnimationPathError as exc:   # FILE.gif could not be written after all
            print(f'vpc_run: error: {exc}', file=sys.stderr)
            return 2
    verdict = 'converged' if summary['converged'] else f'did not converge ({summary["last_status"]})'
    if summary['first_step_out_of_image'] is not None:
        verdict += f', the landmark left the image at step {summary["first_step_out_of_image"]}'
    print(f'{path.stem}: {verdict} in {summary["steps"]} steps, final error '
          f'{summary["final_feature_error_px"]:.2f} px, median solve '
          f'{summary["solve_time_ms"]["median"]:.1f} ms -> {out}'
          + (f', {args.animate}' if args.animate else ''))
    return 0


if __name__ == '__main__':
    sys.exit(main())
