"""benchmarks/comparison_study.py: its figures against independent recomputations.

Steps to 1 px are recounted from the features of the recorded states projected
with the conftest pinhole camera; the scene list from the files present; the
choice of the figures' scene from records built by hand.
"""

import sys
from pathlib import Path

import numpy as np

from conftest import pinhole, points_in_camera
from vpc_ros.core.closed_loop import run_closed_loop
from vpc_ros.core.scenario import build_scenario, load_params
from vpc_ros.tools.run import resolve_config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'benchmarks'))

import comparison_study as cs  # noqa: E402


def test_steps_to_1px_and_the_record_of_a_run():
    params = load_params(resolve_config('omega03'), cs.law_overrides('ibvs', 1.0))
    record = cs.run_scene(params, max_steps=60)
    scenario = build_scenario(params)
    run = run_closed_loop(scenario, max_steps=60)
    states = [rec.state for rec in run.steps] + [run.final_state]
    errors = [np.linalg.norm(pinhole(points_in_camera(s, scenario.mounting, scenario.landmark),
                                     scenario.intrinsics.focal_length)[0] - scenario.desired_features())
              for s in states]
    first = next(k for k, e in enumerate(errors) if e < 1.0)
    assert record['steps_to_1px'] == first == cs.steps_to(run, 1.0)
    assert record['converged'] and record['steps_to_goal'] == len(run.steps)
    assert cs.steps_to(run, 1e-9) is None
    assert record['success'] and record['last_status'] == 'ibvs'


def test_named_scenes_include_the_cluttered_files_present(tmp_path):
    assert [n for n, _ in cs.named_scenes(tmp_path)] == cs.TABLE1
    for name in ('cluttered_b', 'cluttered_a', 'other'):
        (tmp_path / f'{name}.yaml').write_text('/**:\n  ros__parameters: {}\n')
    assert [n for n, _ in cs.named_scenes(tmp_path)][-2:] == ['cluttered_a', 'cluttered_b']


def test_the_figures_go_to_the_scene_where_the_laws_differ_most():
    def rec(success, to_1px, collision=False):
        return {'success': success, 'steps_to_1px': to_1px, 'collision': collision}
    scenes = {'a': {'vpc': rec(True, 30), 'ibvs': rec(True, 10)},
              'b': {'vpc': rec(True, 50), 'ibvs': rec(False, None, collision=True)},
              'c': {'vpc': rec(True, 20), 'ibvs': rec(True, 21)}}
    assert cs.most_different(scenes) == 'b'
    del scenes['b']
    assert cs.most_different(scenes) == 'a'


def test_bad_arguments_are_one_line(capsys):
    for argv in (['--gain', '0'], ['--gains', '1.0,x'], ['--starts', '-1']):
        try:
            cs.parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith('comparison_study: error:') and len(err.splitlines()) == 1, err
