"""docs/parameters.md: the parameter reference, generated from the schema.

    .venv/bin/python -m vpc_ros.tools.parameter_table [FILE]

Writes the table of every parameter of vpc_ros.core.scenario.SCHEMA (name, type,
unit, default, meaning), grouped by its first name part, to FILE (default
docs/parameters.md beside the package). A test checks that the file is what this
command writes, so the reference never drifts from the schema.
"""

import argparse
import sys
from pathlib import Path

from vpc_ros.core.scenario import SCHEMA

DEFAULT_FILE = Path(__file__).resolve().parents[2] / 'docs' / 'parameters.md'
INTRO = """\
# Parameters

Generated from the schema (`vpc_ros/core/scenario.py`) by
`.venv/bin/python -m vpc_ros.tools.parameter_table`; do not edit by hand.

Every tool and node reads ROS 2 params files (`/**:` then `ros__parameters:`; nested keys
are dotted names). Types are ROS-strict: write doubles as `1.0`, not `1`. `vpc_run`,
`vpc_table1` and `vpc_demo` merge every section of the file (`/**` first); a node reads the
`/**` section and its own. Every node declares the whole schema with descriptors
(`ros2 param describe`), and uses the parameters of its own concern; nodes read them once at
start, except the controller's live ones ([interface.md](interface.md), "Live parameters").
A bad value is refused with one line naming the parameter.
"""


def _default(value):
    return f'`{value!r}`'.replace("'", '') if not isinstance(value, str) else f"`'{value}'`"


def markdown():
    """The whole of docs/parameters.md."""
    lines = [INTRO]
    group = None
    for name, p in SCHEMA.items():
        head = name.split('.')[0] if '.' in name else 'general'
        if head != group:
            group = head
            lines += ['', f'## {group}', '', '| Name | Type | Unit | Default | Meaning |',
                      '|---|---|---|---|---|']
        meaning = p.description.replace('|', '\\|')
        lines.append(f'| `{name}` | {p.kind} | {p.unit or "-"} | {_default(p.default)} | {meaning} |')
    return '\n'.join(lines) + '\n'


def main(argv=None):
    """Write the table; returns the exit code (2 for a bad command line)."""
    parser = argparse.ArgumentParser(prog='parameter_table', description=__doc__.split('\n\n')[0])
    parser.add_argument('file', nargs='?', type=Path, default=DEFAULT_FILE,
                        help='where to write the table (default: docs/parameters.md)')
    path = parser.parse_args(sys.argv[1:] if argv is None else argv).file
    path.write_text(markdown(), encoding='utf-8')
    print(f'{len(SCHEMA)} parameters -> {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
