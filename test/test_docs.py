"""The documentation: the parameter reference is the schema's, and every link resolves."""

import re
from pathlib import Path

from vpc_ros.core.scenario import SCHEMA
from vpc_ros.tools.parameter_table import DEFAULT_FILE, markdown

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r'\]\(([^)\s]+)\)')


def test_the_parameter_reference_is_generated_from_the_schema():
    """docs/parameters.md is what `python -m vpc_ros.tools.parameter_table` writes, and lists
    every parameter once (regenerate it after changing the schema)."""
    text = DEFAULT_FILE.read_text(encoding='utf-8')
    assert text == markdown(), 'docs/parameters.md is stale: run python -m vpc_ros.tools.parameter_table'
    for name in SCHEMA:
        assert text.count(f'| `{name}` |') == 1, name


def documents():
    return [ROOT / 'README.md', *sorted((ROOT / 'docs').glob('*.md'))]


def test_every_relative_link_in_the_readme_and_docs_resolves():
    """Links to files (and to images) from README.md and docs/*.md point at files that exist."""
    broken = []
    for doc in documents():
        for target in LINK.findall(doc.read_text(encoding='utf-8')):
            if re.match(r'[a-z]+://|#|mailto:', target):
                continue
            path = (doc.parent / target.split('#')[0]).resolve()
            if not path.exists():
                broken.append(f'{doc.relative_to(ROOT)} -> {target}')
    assert not broken, broken


def test_the_link_check_sees_a_broken_link(tmp_path):
    """The pattern finds markdown links and images (so the check above can fail)."""
    text = 'see [the report](docs/missing.md) and ![a figure](pan_tilt/x.png) but not http://x'
    assert LINK.findall(text) == ['docs/missing.md', 'pan_tilt/x.png']


def test_parameter_table_writes_the_file_it_is_given_and_no_other(tmp_path, monkeypatch, capsys):
    """parameter_table FILE writes the reference there; --help and an unknown option write no
    file (--help exits 0, the option 2 with a one-line usage error)."""
    import pytest

    from vpc_ros.tools.parameter_table import main

    monkeypatch.chdir(tmp_path)
    assert main([str(tmp_path / 'table.md')]) == 0
    assert (tmp_path / 'table.md').read_text(encoding='utf-8') == markdown()
    for argv, code in ((['--help'], 0), (['--out', 'x.md'], 2)):
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == code, argv
    assert capsys.readouterr().err.splitlines()[-1] == 'parameter_table: error: unrecognized arguments: --out'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['table.md']
