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


def test_the_tail_verdict_follows_the_figures():
    tail = {'scene': 'omega03', 'default_cost': 100.0, 'cold_tight_cost': 100.0, 'default_arrival': 35,
            'multi_start_costs': [100.0, 250.0], 'multi_start_statuses': ['solved', 'max_iterations'],
            'early_cost': 117.0, 'ibvs_steps': 16, 'early_arrival': 16, 'early_weight': 100.0}
    scenes = {'omega03': {'vpc': {'steps_to_1px': 35}}}
    verdict = cs.tail_verdict([tail], scenes, 1.0)
    assert verdict.startswith("The VPC solves the paper's cost to its optimum") and 'another cost' in verdict
    assert 'reaches 1 px when that plan predicts it' in verdict
    assert '1 of 2 end at the' in cs._multi_start_text(tail) and 'higher J' in cs._multi_start_text(tail)
    assert 'when that plan' not in cs.tail_verdict([tail], {'omega03': {'vpc': {'steps_to_1px': 30}}}, 1.0)
    assert 'the solver, not the cost' in cs.tail_verdict([{**tail, 'default_cost': 120.0}], scenes, 1.0)
    assert 'the solver, not the cost' in cs.tail_verdict([{**tail, 'multi_start_costs': [90.0]}], scenes, 1.0)
    assert 'another cost' not in cs.tail_verdict([{**tail, 'early_cost': 99.0}], scenes, 1.0)
    assert 'cost_time_constant' not in verdict          # no weighted run among the records
    weighted = {'omega03': {'vpc': {'steps_to_1px': 35}, 'vpc_tau': {'steps_to_1px': 16}}}
    assert '16 steps on omega03, against 16 for the best IBVS: as fast or faster' in \
        cs.tail_verdict([tail], weighted, 1.0)
    weighted['omega03']['vpc_tau']['steps_to_1px'] = 17
    assert cs.tail_verdict([tail], weighted, 1.0).endswith('still slower.')


def test_the_weighted_vpc_runs_with_its_time_constant():
    """The vpc_tau arm is the VPC with vpc.cost_time_constant set; the others leave it at 0."""
    tau = 1.5
    built = {law: build_scenario(load_params(resolve_config('omega03'), cs.law_overrides(law, 1.0, tau)))
             for law in cs.LAWS}
    assert built['vpc_tau'].settings.cost_time_constant == tau
    assert built['vpc'].settings.cost_time_constant == 0.0        # cost (6), though omega03.yaml sets 1 s
    assert built['ibvs'].settings.cost_time_constant == 1.0        # the file's: IBVS has no cost
    assert [built[law].params['controller.law'] for law in cs.LAWS] == ['vpc', 'vpc', 'ibvs']
    assert cs.law_label('vpc_tau', tau) == 'vpc, tau 1.5 s' and cs.law_label('ibvs', tau) == 'ibvs'
    assert cs.law_label('vpc', tau) == 'vpc, cost (6)'


def test_weighted_vpc_reaches_1px_no_later_than_the_best_ibvs():
    """Issue: where IBVS works the VPC must not be slower.  On Omega_3 and Omega_4 (no obstacle)
    the VPC with vpc.cost_time_constant = 1 s reaches 1 px in at most the steps of IBVS at its
    best gain among 0.5 .. 4 1/s, without leaving the image; with the paper's cost (6) it is
    slower (the reason the option exists)."""
    for name in cs.TAIL_SCENES:
        path = resolve_config(name)
        ibvs = min(cs.run_scene(load_params(path, cs.law_overrides('ibvs', gain)))['steps_to_1px']
                   for gain in (0.5, 1.0, 2.0, 4.0))
        weighted = cs.run_scene(load_params(path, cs.law_overrides('vpc_tau', 1.0, 1.0)))
        assert weighted['success'] and not weighted['view_lost']
        assert weighted['steps_to_1px'] <= ibvs, (name, weighted['steps_to_1px'], ibvs)
        plain = cs.run_scene(load_params(path, cs.law_overrides('vpc', 1.0)))
        assert plain['steps_to_1px'] > ibvs, (name, plain['steps_to_1px'], ibvs)
