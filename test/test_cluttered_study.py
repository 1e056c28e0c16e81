"""benchmarks/cluttered_study.py: its scenes against their definition, and the study in short.

Scenes are checked with independent geometry (start and goal clearances, the passage
free for the inflated robot and its length over the straight line); the short study
runs two 8-obstacle scenes both ways, where today's controller parks in the first two
(docs/cluttered.md), with generous bounds on the escape.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

from vpc_ros.core.scenario import build_scenario, load_params, load_scenario

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'benchmarks'))

import cluttered_study as cs  # noqa: E402


@pytest.fixture(scope='module')
def params():
    return load_params(ROOT / 'config' / 'omega07.yaml')


@pytest.mark.parametrize('set_index', [0, 1])
def test_scenes_meet_their_definition(params, set_index):
    _, count, max_ratio = cs.SETS[set_index]
    base = build_scenario(cs.scene_params(params, [], False))
    start, goal = np.array(base.initial_state[:2]), cs.goal_base(base)
    grow = base.settings.robot_radius + base.settings.safety_distance
    straight = np.linalg.norm(goal - start)
    for index in range(3):
        circles, ratio, passage, _ = cs.draw_scene(base, count, max_ratio,
                                                   np.random.default_rng([0, set_index, index]))
        assert circles.shape == (count, 3)
        assert np.all((circles[:, 2] >= cs.RADII[0]) & (circles[:, 2] <= cs.RADII[1]))
        for end in (start, goal):
            assert np.min(np.linalg.norm(circles[:, :2] - end, axis=1) - circles[:, 2] - grow) >= cs.CLEAR
        # the passage: from start to goal, every sample of it outside every inflated circle
        assert np.allclose(passage[0], start) and np.allclose(passage[-1], goal)
        for a, b in zip(passage[:-1], passage[1:]):
            pts = a + np.linspace(0.0, 1.0, 200)[:, None] * (b - a)
            dist = np.linalg.norm(pts[:, None] - circles[None, :, :2], axis=-1) - circles[:, 2]
            assert dist.min() >= grow - 1e-9
        length = np.sum(np.linalg.norm(np.diff(passage, axis=0), axis=1))
        assert ratio == pytest.approx(length / straight) and 1.0 <= ratio <= max_ratio
        # the same seed draws the same scene
        again, _, _, _ = cs.draw_scene(base, count, max_ratio, np.random.default_rng([0, set_index, index]))
        assert np.array_equal(circles, again)


def test_short_study_escape_reaches_the_goal_where_today_parks():
    out = cs.run_study(scenes=(2, 0), seed=0, max_steps=160, overrides=['controller.stall_timeout:=10.0'])
    summary = out['summary']['8 obstacles']
    off, on = summary['disabled'], summary['escape']
    assert off['collisions'] == 0 and on['collisions'] == 0
    assert on['success'] >= max(1, off['success'])
    assert on['escape_adopted'] >= 1 and off['escape_attempts'] == 0
    for scene in out['scenes']:               # the escape's runs converge, or at least get nearer
        assert (scene['conditions']['escape']['final_feature_error_px']
                <= scene['conditions']['disabled']['final_feature_error_px'] + 1.0)
    text = '\n'.join(cs.table_lines({**out, 'conditions': list(cs.CONDITIONS)}))
    assert '8 obstacles' in text and 'escape' in text


def test_export_writes_a_loadable_scene(tmp_path, params):
    path = tmp_path / 'scene.yaml'
    assert cs.main(['--export', '8:1', str(path)]) == 0
    scenario = load_scenario(path)
    base = build_scenario(cs.scene_params(params, [], False))
    circles, _, _, _ = cs.draw_scene(base, 8, 1.25, np.random.default_rng([0, 0, 1]))
    assert np.allclose(scenario.obstacles, circles, atol=1e-4)
    assert scenario.params['vpc.escape.enabled']
    assert scenario.params['vpc.prediction_horizon'] == params['vpc.prediction_horizon']


@pytest.mark.parametrize('argv, message', [
    (['--scenes', 'x'], '--scenes must be a comma list of integers'),
    (['--scenes', '0,0'], '--scenes must be 1 to 2 counts'),
    (['--conditions', 'maybe'], '--conditions must be a comma list of disabled, escape'),
    (['-p', 'vpc.escape.stall_time:=0.0'], 'vpc.escape.stall_time must be a finite number > 0'),
])
def test_bad_arguments_one_line(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        cs.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
