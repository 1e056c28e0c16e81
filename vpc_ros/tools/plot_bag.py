"""vpc_plot: vpc_run's record (summary, tables, figures) of a run of the nodes recorded in a bag.

    vpc_plot BAG CONFIG [--out DIR] [--namespace NS] [-p name:=value ...] [--animate FILE.gif]

BAG is a rosbag2 folder (or the storage file inside it), CONFIG the params file the
nodes ran with, or the name of a shipped one (``omega07``).  Writes DIR/summary.json,
DIR/trajectory.csv, DIR/predictions.csv and the figures, as vpc_run does (see
:mod:`vpc_ros.tools.bag_report` for how messages become steps), and with --animate
the run's GIF drawn from those tables (see :mod:`vpc_ros.tools.animation`).  Exit 0,
or 2 on a bad bag, configuration or --animate path.
"""

import argparse
import os
import sys
from pathlib import Path

from vpc_ros.core.scenario import ConfigError, load_scenario
from vpc_ros.tools.animation import AnimationPathError, check_path, write_animation
from vpc_ros.tools.bag_report import BagError, write_report
from vpc_ros.tools.run import resolve_config
from vpc_ros.tools.trajectory_file import read_csv


def parse_args(argv):
    """Command line of vpc_plot."""
    parser = argparse.ArgumentParser(prog='vpc_plot', description=__doc__.split('\n\n')[0])
    parser.add_argument('bag', help='rosbag2 folder')
    parser.add_argument('config', help='params YAML file or shipped scenario name (omega01..omega10)')
    parser.add_argument('--out', help='output folder (default: out/<bag name>)')
    parser.add_argument('--namespace', default='', help='namespace of the nodes\' topics (default: none)')
    parser.add_argument('-p', dest='overrides', action='append', default=[], metavar='NAME:=VALUE',
                        help='override a parameter, ROS syntax; repeatable')
    parser.add_argument('--animate', metavar='FILE.gif', help='also write an animated GIF of the run')
    return parser.parse_args(argv)


def main(argv=None):
    """Entry point of vpc_plot; returns the exit code."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    bag = Path(args.bag)
    name = (bag.parent if bag.is_file() else bag).resolve().name
    out = args.out or os.path.join('out', name)
    try:
        if args.animate is not None:
            check_path(args.animate)
        scenario = load_scenario(resolve_config(args.config), args.overrides)
        summary = write_report(bag, scenario, out, title=name, namespace=args.namespace)
        if args.animate is not None:
            write_animation(scenario, read_csv(Path(out) / 'trajectory.csv'),
                            read_csv(Path(out) / 'predictions.csv'), args.animate, title=name)
    except (ConfigError, BagError, AnimationPathError) as exc:
        print(f'vpc_plot: error: {exc}', file=sys.stderr)
        return 2
    verdict = 'converged' if summary['converged'] else 'did not converge'
    print(f'{name}: {verdict} in {summary["steps"]} steps, final error '
          f'{summary["final_feature_error_px"]:.2f} px -> {out}'
          + (f', {args.animate}' if args.animate else ''))
    return 0


if __name__ == '__main__':
    sys.exit(main())
