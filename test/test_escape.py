"""The escape from local minima (vpc_ros.core.escape) and the free passages it plans on.

Geometry against hand truths (tangent-and-arc lengths, the pinhole camera of conftest,
the exact kinematics), the solver's state hooks against a solver that never left its
warm start, and the closed loop on scenes with a known local minimum: the two-obstacle
Omega_7 scene from a start heading at the first obstacle, and a pocket of three
circles on the way, where the controller without the escape parks and with it reaches
the goal.
"""

import copy
from pathlib import Path

import numpy as np
import pytest

from conftest import integrate, pinhole, points_in_camera, to_robot_frame
from vpc_ros.core import escape
from vpc_ros.core.closed_loop import make_controller, make_solver, measure_features, run_closed_loop
from vpc_ros.core.passage import path_length, segment_clearance, shortest_passage
from vpc_ros.core.problem import InputBounds
from vpc_ros.core.scenario import ConfigError, load_scenario

CONFIG = Path(__file__).resolve().parents[1] / 'config' / 'omega07.yaml'


def tangent_arc_length(distance, radius):
    """Shortest path between two points at ``distance`` either side of a circle's centre (on a line)."""
    tangent = np.sqrt(distance ** 2 - radius ** 2)
    return 2.0 * tangent + radius * (np.pi - 2.0 * np.arccos(radius / distance))


# -- passages ------------------------------------------------------------------------------

@pytest.mark.parametrize('radius', [0.3, 0.6, 1.0])
def test_passage_around_one_circle_is_the_tangent_and_arc_path(radius):
    circles = np.array([[0.0, 0.0, radius - 0.25]])
    path = shortest_passage([-2.0, 0.0], [2.0, 0.0], circles, 0.25, resolution=0.02)
    exact = tangent_arc_length(2.0, radius)
    assert np.allclose(path[0], [-2.0, 0.0]) and np.allclose(path[-1], [2.0, 0.0])
    for a, b in zip(path[:-1], path[1:]):      # free for the inflated circle
        assert segment_clearance(a, b, [[0.0, 0.0, radius]])[0] >= -1e-12
    assert exact - 1e-9 <= path_length(path) <= 1.03 * exact


def test_passage_straight_when_free_and_none_when_walled_in():
    assert np.allclose(shortest_passage([0, 0], [3, 0], [[1.5, 2.0, 0.2]], 0.3), [[0, 0], [3, 0]])
    ring = np.array([[2.0 * np.cos(a), 2.0 * np.sin(a), 0.3] for a in np.linspace(0, 2 * np.pi, 24,
                                                                                    endpoint=False)])
    assert shortest_passage([0, 0], [4, 0], ring, 0.3) is None
    assert shortest_passage([0, 0], [4, 0], [[0.1, 0.0, 0.2]], 0.3) is None    # start inside


def test_grid_masks_and_nearest_cells_against_brute_force():
    from vpc_ros.core.passage import NEAREST, _free_cells, _nearest_cells

    rng = np.random.default_rng(3)
    for resolution in (0.02, 0.05, 0.2):
        xs, ys = -1.3 + resolution * np.arange(120), -2.1 + resolution * np.arange(90)
        circles = np.column_stack((rng.uniform(-2, 2, 30), rng.uniform(-3, 3, 30), rng.uniform(0, 0.6, 30)))
        circles[0] = [xs[40], ys[30], 10 * resolution]        # grid points exactly on an edge: free
        gx, gy = np.meshgrid(xs, ys, indexing='ij')
        brute = np.all((gx[..., None] - circles[:, 0]) ** 2 + (gy[..., None] - circles[:, 1]) ** 2
                       >= circles[:, 2] ** 2, axis=-1)
        np.testing.assert_array_equal(_free_cells(xs, ys, circles), brute)
        cells = np.column_stack((gx.ravel(), gy.ravel()))
        for p in [rng.uniform([xs[0], ys[0]], [xs[-1], ys[-1]]) for _ in range(20)] + [cells[0] - 0.3]:
            dist = np.linalg.norm(cells - p, axis=1)
            got = _nearest_cells(p, xs, ys, cells, resolution)
            assert len(got) == NEAREST and np.all(np.diff(dist[got]) >= 0)
            assert dist[got[-1]] <= np.sort(dist)[NEAREST - 1]       # the NEAREST nearest of all


def side_of(path, centre):
    """+1 when the polyline passes left of ``centre`` (seen along the path), -1 right."""
    gaps = [(segment_clearance(a, b, [[*centre, 0.0]])[0], a, b) for a, b in zip(path[:-1], path[1:])]
    _, a, b = min(gaps, key=lambda g: g[0])
    rel = np.asarray(centre) - a
    return -np.sign((b - a)[0] * rel[1] - (b - a)[1] * rel[0])


def test_candidate_paths_pass_the_obstacle_on_both_sides():
    obstacles = np.array([[1.5, 0.1, 0.2], [3.0, -0.2, 0.15]])
    paths = escape.candidate_paths(np.array([4.5, 0.0]), obstacles, 0.35)
    names = [name for name, _ in paths]
    assert names[0] == 'shortest path' and 'obstacle 0 on its other side' in names
    shortest, flipped = paths[0][1], dict(paths)['obstacle 0 on its other side']
    assert side_of(shortest, obstacles[0, :2]) == -side_of(flipped, obstacles[0, :2])
    assert path_length(flipped) >= path_length(shortest)
    for _, path in paths:                      # every one free with the paths' margin
        for a, b in zip(path[:-1], path[1:]):
            grown = obstacles + [0.0, 0.0, 0.35 + escape.PATH_MARGIN[0] - 1e-9]
            assert np.all(segment_clearance(a, b, grown) >= 0.0)


# -- what is measured, and the goal estimate -----------------------------------------------

@pytest.fixture(scope='module')
def scenario():
    return load_scenario(CONFIG)


def test_landmark_points_and_goal_estimate_against_the_pinhole_camera(scenario):
    state = np.array([0.3, -1.2, 0.25, 0.2])
    m, f = scenario.mounting, scenario.intrinsics.focal_length
    features, depth = pinhole(points_in_camera(state, m, scenario.landmark), f)
    points = escape.landmark_points(features, depth, state[3], m, f)
    truth = np.column_stack((to_robot_frame(scenario.landmark[:, :2], state), scenario.landmark[:, 2]))
    assert np.allclose(points, truth, atol=1e-9)
    pose, rms = escape.goal_camera_pose(points, scenario.desired_features(), m, f)
    goal = scenario.goal_pose                     # [x_c, y_c, theta_c] world
    assert rms < 1e-6
    assert np.allclose(pose[:2], to_robot_frame(goal[:2], state), atol=1e-6)
    assert abs((pose[2] - (goal[2] - state[2]) + np.pi) % (2 * np.pi) - np.pi) < 1e-6
    # the base behind it with the pan at 0: its camera is that pose
    base = escape.base_behind(pose, m)
    cam = np.array([base[0] + (m.delta_rp + m.c_x) * np.cos(pose[2]),
                    base[1] + (m.delta_rp + m.c_x) * np.sin(pose[2])])
    assert np.allclose(cam, pose[:2], atol=1e-12)


def test_track_follows_the_path_within_the_bounds():
    bounds = InputBounds((0.0, -0.1, -0.1), (0.4, 0.1, 0.1))
    path = np.array([[0.0, 0.0], [1.5, 0.6], [3.0, 0.6]])
    target = np.array([5.0, 0.0])
    plan = escape.track(path, target, 0.3, bounds, 0.5, 60)
    assert np.all(plan >= np.array(bounds.lower) - 1e-12) and np.all(plan <= np.array(bounds.upper) + 1e-12)
    states = integrate([0.0, 0.0, 0.0, 0.3], plan, 0.5)   # the exact motion of the plan
    assert np.linalg.norm(states[-1, :2] - path[-1]) < 0.1
    # it stays near the path: every state within 0.25 m of the polyline
    for s in states:
        gap = min(segment_clearance(a, b, [[*s[:2], 0.0]])[0] for a, b in zip(path[:-1], path[1:]))
        assert gap < 0.25
    # and the optical axis turns towards the target (pan within its bounds)
    bearing = np.arctan2(target[1] - states[-1, 1], target[0] - states[-1, 0])
    assert abs(states[-1, 2] + states[-1, 3] - bearing) < 0.15


def test_due_at_a_cold_start_and_after_stall_time_without_progress(scenario):
    st = scenario.settings
    e = escape.Escape(scenario.mounting, 400.0, np.zeros((1, 2)), 0.5, st, stall_time=2.0, progress=0.5)
    assert e.due([[100.0, 0.0]], 0.5, cold=True)
    assert not e.due([[99.0, 0.0]], 0.5, cold=False)       # progress
    assert [e.due([[99.0, 0.0]], 0.5, cold=False) for _ in range(4)] == [False, False, False, True]
    assert [e.due([[99.0, 0.0]], 0.5, cold=False) for _ in range(4)] == [False, False, False, True]


def test_better_ranks_acceptable_then_terminal_then_cost():
    from types import SimpleNamespace as R
    ok = lambda r: r.ok                                            # noqa: E731
    a = R(ok=True, terminal_feasible=False, terminal_error=160.0, cost=1.5e6)
    assert escape.Escape.better(R(ok=True, terminal_feasible=True, terminal_error=9.0, cost=9e9), a, ok)
    assert not escape.Escape.better(R(ok=False, terminal_feasible=True, terminal_error=0.0, cost=0.0), a, ok)
    assert escape.Escape.better(R(ok=True, terminal_feasible=False, terminal_error=27.0, cost=1.8e6), a, ok)
    worse_end = R(ok=True, terminal_feasible=False, terminal_error=200.0, cost=1.0)
    assert not escape.Escape.better(worse_end, a, ok)
    same = R(ok=True, terminal_feasible=False, terminal_error=159.0, cost=1.5e6 - 2.0)
    assert not escape.Escape.better(same, a, ok)                   # a tie stays with the warm start
    assert escape.Escape.better(R(ok=True, terminal_feasible=False, terminal_error=159.0, cost=1.0e6), a, ok)


def test_attempts_that_keep_the_warm_start_back_off(scenario):
    e = escape.Escape(scenario.mounting, 400.0, np.zeros((1, 2)), 0.5, scenario.settings, 2.0, 0.5)
    e.due([[100.0, 0.0]], 0.5, cold=True)
    solver = type('Solver', (), {'state': lambda self: {}, 'restore': lambda self, s: None})()
    e.plans = lambda *args: []                  # no candidate: the attempt keeps the warm start
    e.improve(solver, (), None, None)
    assert e.wait == 4.0
    for _ in range(5):
        e.improve(solver, (), None, None)
    assert e.wait == escape.BACKOFF * 2.0
    assert not e.due([[100.0, 0.0]], 15.0, cold=False) and e.due([[100.0, 0.0]], 1.0, cold=False)
    e.due([[90.0, 0.0]], 0.5, cold=False)      # progress: back to stall_time
    assert e.wait == 2.0


# -- the solver's hooks --------------------------------------------------------------------

def test_restore_brings_back_the_warm_start(scenario):
    state = np.array(scenario.initial_state)
    features, depth = measure_features(scenario, state)
    args = (features, depth, state[3], scenario.obstacles - [*state[:2], 0.0])
    solver = make_solver(scenario)
    first = solver.solve(*args)
    twin = copy.deepcopy(solver)
    saved = solver.state()
    other = solver.solve_from(np.zeros_like(first.sequence), *args)
    assert other.cost != pytest.approx(first.cost)     # it did start elsewhere
    solver.restore(saved)
    again, reference = solver.solve(*args, shift=0), twin.solve(*args, shift=0)
    assert np.array_equal(again.sequence, reference.sequence)


# -- closed loop on known local minima -----------------------------------------------------

HEADING_AT_FIRST = ['robot.initial_pose:=[0.5, -1.2, 0.32, 0.3]']
POCKET = ['obstacles.circles:=[2.3, -0.75, 0.2, 2.0, -0.3, 0.2, 2.0, -1.2, 0.2]']


def least_clearance(scenario, run):
    xy = np.array([rec.state[:2] for rec in run.steps] + [run.final_state[:2]])
    dist = np.linalg.norm(xy[:, None] - scenario.obstacles[None, :, :2], axis=-1)
    return float((dist - scenario.obstacles[:, 2] - scenario.settings.robot_radius).min())


@pytest.mark.parametrize('scene', [HEADING_AT_FIRST, POCKET], ids=['heading at the first obstacle', 'pocket'])
def test_known_local_minimum_escaped(scene):
    parked = load_scenario(CONFIG, scene + ['controller.stall_timeout:=10.0'])
    run = run_closed_loop(parked, max_steps=90)
    assert not run.converged
    assert np.linalg.norm(run.final_features - run.desired) > 100.0       # parked far from S*
    assert run.steps[-1].result.mode == 'stop' and 'stalled' in run.steps[-1].result.reason
    escaping = load_scenario(CONFIG, scene + ['controller.stall_timeout:=10.0', 'vpc.escape.enabled:=true'])
    run = run_closed_loop(escaping, max_steps=200)
    assert run.converged
    assert least_clearance(escaping, run) >= escaping.settings.safety_distance - 1e-6
    notes = [rec.result.escape for rec in run.steps if rec.result.escape]
    assert any(note.startswith('adopted') for note in notes)
    assert len(notes) < len(run.steps) / 4                   # tried at times, not at every step


def test_escape_parameters_validated():
    with pytest.raises(ConfigError, match='vpc.escape.stall_time must be a finite number > 0'):
        load_scenario(CONFIG, ['vpc.escape.stall_time:=0.0'])
    with pytest.raises(ConfigError, match=r'vpc.escape.stall_time must be < controller.stall_timeout'):
        load_scenario(CONFIG, ['vpc.escape.enabled:=true', 'vpc.escape.stall_time:=30.0'])
    load_scenario(CONFIG, ['vpc.escape.enabled:=true', 'controller.stall_timeout:=0.0',
                           'vpc.escape.stall_time:=30.0'])        # no stall stop: any wait


def test_controller_without_escape_is_unchanged(scenario):
    assert make_controller(scenario).escape is None
    assert isinstance(make_controller(load_scenario(CONFIG, ['vpc.escape.enabled:=true'])).escape,
                      escape.Escape)



# -- the escape within a time budget -------------------------------------------------------

class FakeClock:
    """time.perf_counter for the escape module: advanced by hand (s)."""

    def __init__(self):
        self.now = 100.0

    def perf_counter(self):
        return self.now


class FakeSolver:
    """The solver hooks the escape uses; solves take ``solve_time`` s of the fake clock."""

    def __init__(self, clock, statuses, solve_time=0.004):
        self.clock, self.statuses, self.solve_time = clock, list(statuses), solve_time
        self.longest_iteration, self.calls, self.label = 0.001, [], 'main'

    def state(self):
        return {'label': self.label}

    def restore(self, state):
        self.label = state['label']

    def _result(self, label):
        from types import SimpleNamespace
        self.clock.now += self.solve_time
        self.label = label
        return SimpleNamespace(status=self.statuses.pop(0), cost=1.0, terminal_feasible=True,
                               terminal_error=0.0)

    def solve_from(self, plan, *args, deadline=None):
        self.calls.append(('solve_from', np.array(plan), deadline))
        return self._result('candidate')


def pieces(clock, plan, piece=0.004):
    """Escape.plans' generator: the goal estimate, then one path and its plan, each ``piece`` s."""
    for made in ('goal', 'path', ('shortest path', plan)):
        clock.now += piece
        yield made


def warm_start_result():
    """The result of the step's own solve: the terminal constraint not met (a candidate beats it)."""
    from types import SimpleNamespace
    return SimpleNamespace(status='solved', cost=5.0, terminal_feasible=False, terminal_error=10.0)


@pytest.fixture
def budgeted(scenario, monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr(escape, 'time', clock)
    e = escape.Escape(scenario.mounting, 400.0, np.zeros((1, 2)), 0.5, scenario.settings, 2.0, 0.5)
    return clock, e


def test_budgeted_escape_makes_its_plans_in_turn_and_shifts_them(budgeted):
    clock, e = budgeted
    plan = np.arange(12.0).reshape(6, 2)
    e.plans = lambda *args: pieces(clock, plan)
    solver = FakeSolver(clock, ['solved'])
    solver.longest_iteration = 0.008
    main = warm_start_result()
    # 11 ms a step: each kind of piece is expected to take PIECE_PRIOR (10 ms) until one is timed,
    # so one piece a step (4 ms each here), then the solve (8 ms expected) waits for a step of its own
    notes = [e.improve(solver, (), main, lambda r: True, deadline=clock.now + 0.011, shift=1)[1]
             for _ in range(3)]
    assert notes == ['under way: 0 plans made, 0 solved'] * 2 + ['under way: 1 plans made, 0 solved']
    assert clock.now == pytest.approx(100.012) and not solver.calls and e.pending
    result, note = e.improve(solver, (), main, lambda r: True, deadline=clock.now + 0.011, shift=2)
    # made two steps after the attempt began, solved two steps later: shifted by 2
    kind, started, _ = solver.calls[0]
    assert kind == 'solve_from'
    np.testing.assert_array_equal(started, np.vstack((plan[2:], plan[-1:], plan[-1:])))
    assert result.status == 'solved' and note.startswith('adopted the plan along the shortest path')
    assert solver.label == 'candidate' and not e.pending and e.wait == 2.0   # no other path: done


def test_budgeted_solves_cut_short_compete_and_the_worse_is_dropped(budgeted):
    clock, e = budgeted
    e.plans = lambda *args: pieces(clock, np.ones((6, 2)), piece=0.0)
    solver = FakeSolver(clock, ['time_budget'], solve_time=0.012)      # to the deadline
    main = warm_start_result()
    result, note = e.improve(solver, (), main, lambda r: True, deadline=clock.now + 0.012)
    # cut short, but better than the warm start: adopted, the solver goes on from it
    assert result.status == 'time_budget' and note.startswith('adopted the plan along the shortest path')
    assert solver.label == 'candidate' and e.pending             # no time left to see the end
    result, note = e.improve(solver, (), main, lambda r: True, deadline=clock.now + 0.012)
    assert result is main and note == 'tried 1 plans, one adopted at an earlier step' and not e.pending
    e.reset()
    solver.statuses, solver.label = ['time_budget'], 'main'
    only_main = lambda r: r is main                                # noqa: E731
    notes = [e.improve(solver, (), main, only_main, deadline=clock.now + 0.012)[1] for _ in range(2)]
    assert notes[1].startswith('tried 1 plans, kept the warm start')
    assert solver.label == 'main'                              # back to the warm start


def test_budgeted_escape_without_time_gives_up(budgeted):
    clock, e = budgeted
    e.plans = lambda *args: pieces(clock, np.ones((6, 2)))
    solver = FakeSolver(clock, [])
    main = warm_start_result()
    notes = [e.improve(solver, (), main, lambda r: True, deadline=clock.now - 1e-3)[1]
             for _ in range(escape.STARVED)]
    assert notes[:-1] == ['under way: 0 plans made, 0 solved'] * (escape.STARVED - 1)
    assert notes[-1].startswith(f'given up: {escape.STARVED} steps without time') and not e.pending


def test_known_local_minimum_escaped_within_a_time_budget():
    scenario = load_scenario(CONFIG, POCKET + ['controller.stall_timeout:=10.0', 'vpc.escape.enabled:=true',
                                               'vpc.time_budget:=0.05'])
    run = run_closed_loop(scenario, max_steps=200)
    notes = [rec.result.escape for rec in run.steps if rec.result.escape]
    assert run.converged and any(note.startswith('adopted') for note in notes)
