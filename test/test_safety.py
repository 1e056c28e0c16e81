"""The guarded controller (vpc_ros.core.safety): fallback, stop, recovery, final guard.

Truth is independent of the code under test: exact states from an ODE
integration of eq. (2) (conftest.integrate), features from the pinhole model,
distances from plain geometry.  Faulty solvers are stubs around a real
VPCSolver that break its result in one documented way.
"""

from dataclasses import replace

import numpy as np
import pytest

from conftest import camera_axes, integrate, integrate_for, pinhole, points_in_camera, to_robot_frame
from vpc_ros.core import safety
from vpc_ros.core.closed_loop import make_controller, make_solver, run_closed_loop
from vpc_ros.core.kinematics import step
from vpc_ros.core.safety import SafeController, planning_settings
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.run import resolve_config

START = [0.0, -1.5, 0.0, 0.3]
MODES = ('vpc', 'fallback', 'recovery', 'stop')


def scenario(*overrides, n_p=10, n_c=5):
    return load_scenario(None, [f'vpc.prediction_horizon:={n_p}', f'vpc.control_horizon:={n_c}',
                                f'robot.initial_pose:={START}', 'vpc.obstacle_constraint.enabled:=true',
                                *overrides])


def measure(sc, state):
    return pinhole(points_in_camera(state, sc.mounting, sc.landmark), sc.intrinsics.focal_length)


def desired(sc):
    """S* seen from the goal camera pose, from the definition of the camera frame."""
    x, y, theta = sc.goal_pose
    origin = np.array([x, y, sc.mounting.height])
    return pinhole((sc.landmark - origin) @ camera_axes(theta), sc.intrinsics.focal_length)[0]


def local(world_circles, state):
    world_circles = np.asarray(world_circles, dtype=float).reshape(-1, 3)
    return np.column_stack((to_robot_frame(world_circles[:, :2], state), world_circles[:, 2]))


def exact_horizon(sc, state, plan):
    """Exact states (Np, 4) of a plan (Nc, 3), its last input held to Np."""
    n_p = sc.settings.prediction_horizon
    q = np.vstack((plan, np.repeat(plan[-1:], n_p - len(plan), axis=0)))
    return integrate(state, q, sc.delta_t)


class FaultySolver:
    """A real VPCSolver whose result is broken by the next fault of ``faults`` (None: intact)."""

    def __init__(self, sc, faults):
        self.inner = make_solver(sc, planning_settings(sc.settings))
        self.settings, self.problem = self.inner.settings, self.inner.problem
        self.faults = list(faults)

    @property
    def _previous(self):
        return self.inner._previous

    @_previous.setter
    def _previous(self, plan):
        self.inner._previous = plan

    def reset(self):
        self.inner.reset()

    def solve(self, features, depth, theta_p, obstacles=()):
        fault = self.faults.pop(0) if self.faults else None
        if fault == 'raise':
            raise FloatingPointError('the QP solver blew up\nsecond line')
        if fault == 'blind':                # plans as if nothing were sensed, and says 'solved'
            return replace(self.inner.solve(features, depth, theta_p, ()), status='solved')
        result = self.inner.solve(features, depth, theta_p, obstacles)
        plan = result.sequence.copy()
        if fault in ('qp_failed', 'cold_start', 'time_budget'):
            return replace(result, status=fault)
        if fault == 'nan':
            plan[0, 1] = np.nan
        elif fault == 'out_of_bounds':
            plan[0, 0] = self.settings.bounds.upper[0] + 0.05
        elif fault is not None:
            raise AssertionError(fault)
        return replace(result, command=plan[0].copy(), sequence=plan, status='solved')


def guarded(sc, faults):
    return SafeController(FaultySolver(sc, faults), sc.delta_t, sc.settings)


def assert_well_formed(result, sc):
    lo, hi = np.asarray(sc.settings.bounds.lower), np.asarray(sc.settings.bounds.upper)
    assert result.mode in MODES
    assert np.all(np.isfinite(result.command)), result.command
    if result.mode == 'stop':
        np.testing.assert_array_equal(result.command, np.zeros(3))
        assert result.status.startswith('stopped: ')
    else:
        assert np.all(result.command >= lo) and np.all(result.command <= hi), result.command
    assert '\n' not in result.status and '\n' not in result.reason


# -- fallback ------------------------------------------------------------------------------

@pytest.mark.parametrize('fault, words', [('qp_failed', 'qp_failed'), ('nan', 'non-finite'),
                                          ('out_of_bounds', 'outside the input bounds'),
                                          ('raise', 'FloatingPointError: the QP solver blew up')])
def test_a_failed_solve_falls_back_to_the_shifted_previous_plan(fault, words):
    sc = scenario()
    obstacles = np.array([[2.0, -0.8, 0.25]])                          # world, far from the start
    controller = guarded(sc, [None, fault, None])
    s0 = np.array(START)
    first = controller.solve(*measure(sc, s0), s0[3], local(obstacles, s0))
    assert first.mode == 'vpc', first.status
    s1 = integrate(s0, [first.command], sc.delta_t)[0]
    second = controller.solve(*measure(sc, s1), s1[3], local(obstacles, s1))
    assert second.mode == 'fallback', second.status
    assert second.status.startswith('fallback: solver ') and words in second.status
    shifted = np.vstack((first.sequence[1:], first.sequence[-1:]))
    np.testing.assert_array_equal(second.command, first.sequence[1])
    np.testing.assert_array_equal(second.sequence, shifted)
    np.testing.assert_array_equal(controller.solver._previous, shifted)   # the warm start
    # what it reports is the shifted plan re-evaluated from the new state: exact path and cost
    states = exact_horizon(sc, s1, shifted)
    np.testing.assert_allclose(second.prediction.base_xy, to_robot_frame(states[:, :2], s1), atol=1e-9)
    exact = np.array([measure(sc, s)[0] for s in states])
    assert second.cost == pytest.approx(float(((exact - desired(sc)) ** 2).sum()), rel=1e-8)
    assert_well_formed(second, sc)
    # and the solver is used again as soon as it works
    s2 = integrate(s1, [second.command], sc.delta_t)[0]
    third = controller.solve(*measure(sc, s2), s2[3], local(obstacles, s2))
    assert third.mode == 'vpc', third.status


def newly_sensed_obstacle_on(sc, state, plan, radius=0.2):
    """A circle whose safety zone the exact path of ``plan`` from ``state`` crosses, away from O_r."""
    states = exact_horizon(sc, state, plan)
    delta_s = sc.settings.safety_distance + radius + sc.settings.robot_radius
    far = np.linalg.norm(states[:, :2] - state[:2], axis=1) > delta_s + 0.1
    p = int(np.argmax(far))
    assert far[p], 'the plan does not go far enough for the test'
    return np.array([[*states[p, :2], radius]]), delta_s


@pytest.mark.parametrize('fault', ('qp_failed', 'blind'))
def test_a_shifted_plan_that_crosses_a_newly_sensed_obstacle_is_refused_and_the_robot_stops(fault):
    sc = scenario()
    s0 = np.array(START)
    controller = guarded(sc, [None, fault])
    first = controller.solve(*measure(sc, s0), s0[3], ())
    assert first.mode == 'vpc', first.status
    s1 = integrate(s0, [first.command], sc.delta_t)[0]
    shifted = np.vstack((first.sequence[1:], first.sequence[-1:]))
    circle, delta_s = newly_sensed_obstacle_on(sc, s1, shifted)
    # geometry: O_r is outside the new zone, the shifted plan's exact path enters it
    assert np.linalg.norm(s1[:2] - circle[0, :2]) > delta_s
    assert np.linalg.norm(exact_horizon(sc, s1, shifted)[:, :2] - circle[0, :2], axis=1).min() < delta_s
    result = controller.solve(*measure(sc, s1), s1[3], local(circle, s1))
    assert result.mode == 'stop', result.status
    np.testing.assert_array_equal(result.command, np.zeros(3))
    assert 'the shifted previous plan predicts obstacle 0 safety zone entered' in result.status
    assert_well_formed(result, sc)
    # control: without the new obstacle the same failure falls back to the same plan
    controller = guarded(sc, [None, fault])
    controller.solve(*measure(sc, s0), s0[3], ())
    assert controller.solve(*measure(sc, s1), s1[3], ()).mode == ('fallback' if fault == 'qp_failed'
                                                                  else 'vpc')


def test_a_failure_without_a_previous_plan_stops_and_keeps_a_sound_warm_start():
    sc = scenario()
    s0 = np.array(START)
    controller = guarded(sc, ['qp_failed'])
    result = controller.solve(*measure(sc, s0), s0[3], ())
    assert result.mode == 'stop' and 'no fallback: no previous plan' in result.status
    assert controller.solver._previous is not None     # the robot stands: the iterate is a fine guess
    controller = guarded(sc, ['raise'])
    controller.solver._previous = np.full((5, 3), np.nan)
    assert controller.solve(*measure(sc, s0), s0[3], ()).mode == 'stop'
    assert controller.solver._previous is None          # a broken warm start is dropped


def test_an_unfinished_cold_start_is_refused_and_its_iterate_kept():
    """cold_start: the plan is the coarse levels' (no terminal constraint), not one for the
    problem; refused, with the previous plan shifted as the fallback, while the solver keeps
    its own unfinished iterate as the warm start.  A time_budget plan meeting the
    constraints is used."""
    sc = scenario()
    controller = guarded(sc, [None, 'cold_start', 'time_budget'])
    s0 = np.array(START)
    first = controller.solve(*measure(sc, s0), s0[3], ())
    s1 = integrate(s0, [first.command], sc.delta_t)[0]
    second = controller.solve(*measure(sc, s1), s1[3], ())
    assert second.mode == 'fallback' and 'cold_start: the time budget ran out' in second.status
    own = controller.solver._previous
    assert not np.array_equal(own, second.sequence)        # not overwritten by the fallback plan
    s2 = integrate(s1, [second.command], sc.delta_t)[0]
    third = controller.solve(*measure(sc, s2), s2[3], ())
    assert third.mode == 'vpc' and third.status == 'time_budget'
    assert_well_formed(second, sc)
    controller = guarded(sc, ['cold_start'])
    assert controller.solve(*measure(sc, s0), s0[3], ()).mode == 'stop'


def test_fallbacks_end_when_the_plan_is_used_up():
    sc = scenario(n_p=6, n_c=3)
    controller = SafeController(FaultySolver(sc, [None] + ['qp_failed'] * 10), sc.delta_t, sc.settings,
                                max_fallbacks=4)
    state, modes = np.array(START), []
    for _ in range(7):
        result = controller.solve(*measure(sc, state), state[3], ())
        modes.append(result.mode)
        state = step(state, result.command, sc.delta_t)
    assert modes == ['vpc'] + ['fallback'] * 4 + ['stop'] * 2, modes


def test_terminal_infeasibility_alone_is_accepted():
    """Omega_8: the terminal constraint cannot be met at the start; the robot drives on."""
    sc = load_scenario(None, ['robot.initial_pose:=[0.0, -1.5, 0.0, 0.3]', 'vpc.prediction_horizon:=10',
                              'vpc.control_horizon:=10', 'vpc.terminal_constraint.enabled:=true'])
    s0 = np.array(START)
    result = make_controller(sc).solve(*measure(sc, s0), s0[3], ())
    assert result.terminal_feasible is False and result.terminal_error > sc.settings.terminal_threshold
    assert result.mode == 'vpc' and result.command[0] > 0


# -- recovery --------------------------------------------------------------------------------

def zone(sc, circle):
    return sc.settings.safety_distance + circle[2] + sc.settings.robot_radius


def run_with(circles, *overrides, max_steps=40):
    flat = ', '.join(str(float(v)) for v in np.ravel(circles))
    sc = scenario(f'obstacles.circles:=[{flat}]', *overrides)
    return sc, run_closed_loop(sc, max_steps=max_steps)


def check_recovery(sc, run, violated, min_steps=1):
    """Distances to the violated circle never decrease during the recovery, which ends outside
    the zone; afterwards the VPC runs and no zone is entered.  Returns the recovery records."""
    circle = sc.obstacles[violated]
    modes = [rec.result.mode for rec in run.steps]
    n = modes.index('vpc') if 'vpc' in modes else len(modes)
    assert n >= min_steps and set(modes[:n]) == {'recovery'}, modes
    assert 'recovery' not in modes[n:] and 'stop' not in modes[n:], modes
    assert np.linalg.norm(run.steps[0].state[:2] - circle[:2]) < zone(sc, circle)      # started inside
    previous = -np.inf
    for rec in run.steps[:n]:
        q = rec.result.command
        assert q[2] == 0.0 and sc.settings.bounds.lower[0] <= q[0] <= sc.settings.bounds.upper[0]
        for t in np.linspace(0.0, sc.delta_t, 11):             # within the step, exact ODE
            d = np.linalg.norm(integrate_for(rec.state, q, t)[:2] - circle[:2])
            assert d >= previous - 1e-12, (rec.k, t, d, previous)
            previous = d
    after = run.steps[n].state if n < len(run.steps) else run.final_state
    assert np.linalg.norm(after[:2] - circle[:2]) >= zone(sc, circle)                  # now outside
    assert n < len(run.steps) - 5, 'the VPC did not resume'
    later = np.array([rec.state[:2] for rec in run.steps[n:]] + [run.final_state[:2]])
    for c in sc.obstacles:
        assert np.linalg.norm(later - c[:2], axis=1).min() >= zone(sc, c) - 1e-6
    return run.steps[:n]


def test_recovery_drives_straight_out_when_the_heading_already_points_away():
    # circle behind and to the left: O_r is 0.34 m from its centre, inside delta_s = 0.55 m
    sc, run = run_with([-0.3, -1.35, 0.2])
    steps = check_recovery(sc, run, 0)
    assert all(rec.result.command[0] > 0 and rec.result.command[1] == 0.0 for rec in steps)
    assert steps[0].result.status.startswith("recovery: inside the safety zone of obstacle 0")


def test_recovery_turns_in_place_then_drives_out():
    # circle to the left: moving forward would not increase the distance, so it turns first
    sc, run = run_with([0.1, -1.2, 0.2])
    steps = check_recovery(sc, run, 0)
    turning = [rec.result.command[1] != 0.0 for rec in steps]
    assert turning[0] and not turning[-1] and turning == sorted(turning, reverse=True), turning
    assert all(rec.result.command[0] == 0.0 for rec in steps if rec.result.command[1] != 0.0)
    assert steps[0].result.command[1] < 0       # away from a circle on the left: turn right


def test_recovery_resets_the_warm_start():
    sc = scenario()
    s0 = np.array(START)
    controller = make_controller(sc)
    assert controller.solve(*measure(sc, s0), s0[3], ()).mode == 'vpc'
    assert controller.solver._previous is not None
    result = controller.solve(*measure(sc, s0), s0[3], local([[0.1, -1.2, 0.2]], s0))
    assert result.mode == 'recovery' and controller.solver._previous is None


def test_recovery_does_not_drive_into_another_zone():
    sc, run = run_with([0.1, -1.2, 0.2])
    steps = check_recovery(sc, run, 0)
    # a second circle whose zone holds the end of that way out, but not the start
    end = run.steps[len(steps)].state[:2]
    way = (end - steps[0].state[:2]) / np.linalg.norm(end - steps[0].state[:2])
    second = np.array([*(end + 0.45 * way), 0.2])
    assert np.linalg.norm(second[:2] - np.array(START[:2])) > zone(sc, second)
    assert np.linalg.norm(second[:2] - end) < zone(sc, second)
    sc2, run2 = run_with(np.concatenate((sc.obstacles[0], second)))
    steps2 = check_recovery(sc2, run2, 0)         # checks every later state against both zones
    for rec in steps2:                            # and during the recovery, within every step
        for t in np.linspace(0.0, sc.delta_t, 11):
            xy = integrate_for(rec.state, rec.result.command, t)[:2]
            assert np.linalg.norm(xy - second[:2]) >= zone(sc2, second)
    assert not np.allclose(run2.steps[len(steps2)].state[:2], end, atol=0.05)   # another way out


def test_recovery_backs_out_when_reversing_is_allowed():
    # circle straight ahead, v in [-0.2, 0.4]: straight back increases the distance
    sc, run = run_with([0.35, -1.5, 0.2], 'robot.linear_velocity_bounds:=[-0.2, 0.4]')
    steps = check_recovery(sc, run, 0)
    assert all(rec.result.command[0] < 0 and rec.result.command[1] == 0.0 for rec in steps)


def test_surrounded_robot_stops():
    s0 = np.array(START)
    angles = np.radians([0.0, 120.0, 240.0])
    world = np.column_stack((s0[0] + 0.3 * np.cos(angles), s0[1] + 0.3 * np.sin(angles), np.full(3, 0.1)))
    sc = scenario()
    assert np.all(np.linalg.norm(world[:, :2] - s0[:2], axis=1) < zone(sc, world[0]))
    result = make_controller(sc).solve(*measure(sc, s0), s0[3], local(world, s0))
    assert result.mode == 'stop' and 'surrounded' in result.status
    np.testing.assert_array_equal(result.command, np.zeros(3))


def test_recovery_needs_zero_within_the_bounds():
    sc = scenario('robot.pan_velocity_bounds:=[0.01, 0.1]')
    s0 = np.array(START)
    result = make_controller(sc).solve(*measure(sc, s0), s0[3], local([[0.1, -1.2, 0.2]], s0))
    assert result.mode == 'stop' and 'recovery needs 0 within' in result.status


def test_disabled_obstacle_constraint_means_no_recovery():
    sc = load_scenario(None, ['vpc.prediction_horizon:=10', 'vpc.control_horizon:=5',
                              f'robot.initial_pose:={START}'])
    s0 = np.array(START)
    result = make_controller(sc).solve(*measure(sc, s0), s0[3], local([[0.1, -1.2, 0.2]], s0))
    assert result.mode == 'vpc'


# -- the final guard ---------------------------------------------------------------------------

def test_final_guard_turns_an_out_of_bound_command_into_a_stop(monkeypatch):
    monkeypatch.setattr(safety, 'recovery_command', lambda *a: (np.array([5.0, 0.0, 0.0]), 'bogus'))
    sc = scenario()
    s0 = np.array(START)
    result = make_controller(sc).solve(*measure(sc, s0), s0[3], local([[0.1, -1.2, 0.2]], s0))
    assert result.mode == 'stop' and result.status.startswith('stopped: final guard: recovery command')
    np.testing.assert_array_equal(result.command, np.zeros(3))


class RandomSolver:
    """Half of the time intact; otherwise raises or breaks the command, plan, status or prediction."""

    def __init__(self, sc, rng):
        self.real = make_solver(sc, planning_settings(sc.settings))
        self.settings, self.problem, self.rng = self.real.settings, self.real.problem, rng
        self._previous = None

    def reset(self):
        self._previous = None

    def solve(self, features, depth, theta_p, obstacles=()):
        rng = self.rng
        self.real._previous = self._previous
        result = self.real.solve(features, depth, theta_p, obstacles)
        self._previous = self.real._previous
        fault = rng.integers(12)
        plan = result.sequence.copy()
        if fault == 0:
            raise ValueError('garbage')
        if fault == 1:
            plan[rng.integers(len(plan)), rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
        if fault == 2:
            plan += rng.normal(scale=0.5, size=plan.shape)
        if fault == 3:
            return replace(result, command=rng.normal(size=3))
        if fault == 4:
            return replace(result, prediction=replace(result.prediction,
                                                      base_xy=result.prediction.base_xy * np.nan))
        if fault == 5:
            return replace(result, status=str(rng.choice(['qp_failed', 'constraints_violated'])),
                           obstacle_violation=float(rng.choice([0.0, np.nan, 1.0])))
        return replace(result, command=plan[0].copy(), sequence=plan)


def test_nothing_out_of_bounds_or_non_finite_ever_leaves_the_guard():
    sc = scenario('vpc.occultation_constraint.enabled:=true')
    rng = np.random.default_rng(7)
    controller = SafeController(RandomSolver(sc, rng), sc.delta_t, sc.settings)
    state = np.array(START)
    seen = set()
    for _ in range(150):
        features, depth = measure(sc, state)
        if rng.random() < 0.05:
            features = features * np.nan
        bearing, distance = rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 2.5)
        obstacles = local([[state[0] + distance * np.cos(bearing), state[1] + distance * np.sin(bearing),
                            0.2]], state)
        if rng.random() < 0.03:
            obstacles[0, 0] = np.inf
        result = controller.solve(features, depth, state[3], obstacles)
        assert_well_formed(result, sc)
        seen.add(result.mode)
        state = step(state, result.command, sc.delta_t)
    assert seen == set(MODES), seen          # every path was exercised


# -- the stall watchdog ------------------------------------------------------------------------

def test_stall_stops_after_the_timeout_without_progress_and_resumes_when_moved():
    desired = np.zeros((1, 2))
    stall = safety.Stall(timeout=2.0, progress=0.5, desired=desired)
    at = [np.array([[x, 0.0]]) for x in (10.0, 9.0, 8.8, 8.6, 8.7, 8.55, 8.6)]
    # 10 -> 9 is progress; 8.8 .. 8.55 never beat 9 - 0.5: stalled after 2 s = 4 steps of 0.5 s
    reasons = [stall.check(f, 0.5) for f in at]
    assert reasons[:5] == [None] * 5 and reasons[5] and 'stalled' in reasons[5]
    assert '2.0 s' in reasons[5] and 'controller.stall_timeout' in reasons[5]
    assert reasons[6]                       # still stopped
    for _ in range(3):                      # at rest: the error settles at 8.6 px
        assert stall.check(at[6], 0.5)
    assert stall.check(np.array([[12.0, 0.0]]), 0.5) is None     # moved away: watching again
    assert safety.Stall(0.0, 0.5, desired).check(at[0], 0.5) is None


def test_stall_stop_waits_for_late_features_to_settle():
    """Delayed features still show the robot moving after the stop: that does not release it."""
    stall = safety.Stall(timeout=1.0, progress=0.5, desired=np.zeros((1, 2)))
    for e in (5.0, 5.2, 4.9, 5.1):
        stall.check(np.array([[e, 0.0]]), 0.5)
    assert stall.stopped
    for e in (5.1, 6.0, 6.9, 7.0, 7.05, 7.0, 7.02):   # the late features catch up, then rest
        assert stall.check(np.array([[e, 0.0]]), 0.5), e
    assert stall.settled == 7.0          # 6.9, 7.0, 7.05, 7.0: within 0.25 px
    assert stall.check(np.array([[7.8, 0.0]]), 0.5) is None    # now moved by more than 0.5 px


def test_stall_progress_resets_the_timer():
    stall = safety.Stall(timeout=1.0, progress=0.1, desired=np.zeros((1, 2)))
    errors = 10.0 - 0.2 * np.arange(50)      # steady progress of 0.2 px per step
    assert all(stall.check(np.array([[e, 0.0]]), 0.5) is None for e in errors)


def test_guarded_loop_stops_a_stalled_robot_with_a_reason():
    """Omega_1 ends in a local minimum: the guard stops it after controller.stall_timeout."""
    scenario = load_scenario(resolve_config('omega01'), ['controller.stall_timeout:=10.0'])
    run = run_closed_loop(scenario, max_steps=200)
    stops = [rec for rec in run.steps if rec.result.mode == 'stop']
    assert stops and all('stalled' in rec.result.reason for rec in stops)
    first = stops[0].k
    assert all(rec.result.mode == 'stop' for rec in run.steps[first:])    # it stays stopped
    assert all(np.all(rec.result.command == 0.0) for rec in stops)
    errors = [rec.feature_error for rec in run.steps[:first]]
    # no improvement of 0.5 px over the last 10 s (20 steps) before the stop
    assert min(errors[-20:]) > min(errors[:-20]) - 0.5


# -- features at another rate than T_s: the elapsed time ---------------------------------------

def spy_warm_starts(controller):
    """Record the warm-start guesses (flat) the solver starts from at each solve."""
    seen = []
    real = controller.solver.warm_start

    def warm_start(*args, **kwargs):
        guesses = real(*args, **kwargs)
        seen.append([g.copy() for g in guesses])
        return guesses

    controller.solver.warm_start = warm_start
    return seen


@pytest.mark.parametrize('elapsed_steps', (0.1, 0.4, 1.0, 1.6, 2.0, 3.0))
def test_elapsed_time_shifts_the_warm_start_by_whole_steps(elapsed_steps):
    sc = scenario(n_p=10, n_c=10)
    controller = make_controller(sc)
    seen = spy_warm_starts(controller)
    s0 = np.array(sc.initial_state)
    first = controller.solve(*measure(sc, s0), s0[3], ())
    assert first.mode == 'vpc'
    plan = first.sequence
    previous = controller.solver._previous.copy()     # the plan, or with its final QP step (solver)
    # the plant runs the plan for the elapsed time (exact ODE), the next features are seen then
    n = int(round(elapsed_steps))
    done, t_left, state = 0, elapsed_steps * sc.delta_t, s0.copy()
    while t_left > 1e-12:
        dt = min(sc.delta_t, t_left)
        state = integrate_for(state, plan[min(done, len(plan) - 1)], dt)
        t_left -= dt
        done += 1
    result = controller.solve(*measure(sc, state), state[3], (), elapsed=elapsed_steps * sc.delta_t)
    assert result.mode == 'vpc'
    expected = previous if n == 0 else np.vstack((previous[n:], np.repeat(previous[-1:], n, axis=0)))
    guesses = seen[-1]
    assert any(np.array_equal(g, expected.reshape(-1)) for g in guesses), (n, len(guesses))
    if n == 0:                    # faster than T_s: the same plan is the warm start again
        assert len(guesses) == 1


@pytest.mark.parametrize('elapsed_steps', (0.2, 1.0, 2.0, 3.4))
def test_fallback_plan_is_shifted_by_the_elapsed_time(elapsed_steps):
    sc = scenario()
    controller = guarded(sc, [None, 'qp_failed'])
    s0 = np.array(START)
    plan = controller.solve(*measure(sc, s0), s0[3], ()).sequence
    n = int(round(elapsed_steps))
    state = integrate(s0, plan[:max(n, 1)], sc.delta_t)[-1] if n else s0
    result = controller.solve(*measure(sc, state), state[3], (), elapsed=elapsed_steps * sc.delta_t)
    assert result.mode == 'fallback', result.status
    expected = plan if n == 0 else np.vstack((plan[n:], np.repeat(plan[-1:], n, axis=0)))
    np.testing.assert_array_equal(result.sequence, expected)
    np.testing.assert_array_equal(result.command, expected[0])


@pytest.mark.parametrize('elapsed', (0.05, 0.5, 1.5))
def test_stall_watchdog_counts_elapsed_seconds(elapsed):
    sc = scenario('controller.stall_timeout:=2.0', n_p=6, n_c=3)
    controller = make_controller(sc)
    s0 = np.array(START)
    feats, depth = measure(sc, s0)
    calls = 0
    while controller.solve(feats, depth, s0[3], (), elapsed=elapsed).mode != 'stop':
        calls += 1
        assert calls < 100
    # the first call sets the best error; the stop comes once 2 s have elapsed without progress
    assert calls == int(np.ceil(2.0 / elapsed - 1e-9)), calls


def test_a_bad_elapsed_time_stops():
    sc = scenario()
    controller = make_controller(sc)
    s0 = np.array(START)
    for bad in (-0.1, float('nan'), float('inf')):
        result = controller.solve(*measure(sc, s0), s0[3], (), elapsed=bad)
        assert result.mode == 'stop' and 'elapsed' in result.reason
        np.testing.assert_array_equal(result.command, np.zeros(3))


# -- the goal latch ------------------------------------------------------------------------------

@pytest.mark.parametrize('tilt', (False, True))
def test_goal_is_latched_with_zero_command_until_reset(tilt):
    extra = ['robot.tilt_velocity_bounds:=[-0.1, 0.1]'] if tilt else []
    sc = scenario(*extra)
    n_u = 4 if tilt else 3
    controller = make_controller(sc)
    assert controller.goal_threshold == sc.params['run.convergence_threshold'] == 1.0
    s0 = np.array(sc.initial_state)
    feats, depth = measure(sc, s0)
    star = desired(sc)
    joints = (s0[3], s0[4])
    assert controller.solve(feats, depth, joints, ()).mode == 'vpc'
    near = star + np.array([0.5, 0.5]) / np.sqrt(2.0 * len(star))       # ||S - S*|| = 0.5 px
    result = controller.solve(near, depth, joints, ())
    assert result.mode == 'goal' and result.status == 'goal reached'
    np.testing.assert_array_equal(result.command, np.zeros(n_u))
    assert result.sequence.shape == (sc.settings.control_horizon, n_u)
    for later in (feats, near + 50.0):                                  # whatever comes next
        again = controller.solve(later, depth, joints, ())
        assert again.mode == 'goal' and again.status == 'goal reached'
        np.testing.assert_array_equal(again.command, np.zeros(n_u))
    controller.reset()
    assert controller.solve(feats, depth, joints, ()).mode == 'vpc'
    # just outside the threshold: no goal
    outside = star + np.array([1.01, 1.01]) / np.sqrt(2.0 * len(star))
    assert controller.solve(outside, depth, joints, ()).mode != 'goal'
    assert SafeController(controller.solver, sc.delta_t).solve(near, depth, joints, ()).mode != 'goal'


# -- four inputs: the tilt velocity ---------------------------------------------------------------

def test_recovery_and_stop_give_zero_tilt_velocity():
    sc, run = run_with([-0.3, -1.35, 0.2], 'robot.tilt_velocity_bounds:=[-0.1, 0.1]')
    steps = check_recovery(sc, run, 0)
    assert all(rec.result.command.shape == (4,) and rec.result.command[3] == 0.0 for rec in steps)
    assert all(rec.result.sequence.shape == (5, 4) for rec in run.steps)
    controller = make_controller(sc)
    s0 = np.array(sc.initial_state)
    feats, depth = measure(sc, s0)
    stop = controller.solve(feats * np.nan, depth, (s0[3], s0[4]), ())
    assert stop.mode == 'stop' and 'joint angle' in stop.reason
    np.testing.assert_array_equal(stop.command, np.zeros(4))
    assert controller.solve(feats, depth, (s0[3], float('nan')), ()).mode == 'stop'
    assert not controller.in_bounds(np.zeros(3)) and controller.in_bounds(np.zeros(4))


def test_the_obstacle_planning_margin_keeps_the_plans_further_out():
    """vpc.obstacle_planning_margin: the solver plans d_s + margin from each circle while the guard
    still checks d_s; on Omega_7 (whose path rides the safety boundary) the least clearance at the
    sampling instants moves out by the margin, and the run still converges."""
    def least_clearance(overrides):
        sc = load_scenario(resolve_config('omega07'), overrides)
        run = run_closed_loop(sc)
        xy = np.array([rec.state[:2] for rec in run.steps] + [run.final_state[:2]])
        centre = np.linalg.norm(xy[:, None] - sc.obstacles[None, :, :2], axis=-1)
        return run.converged, float((centre - sc.obstacles[None, :, 2] - sc.settings.robot_radius).min())

    converged, plain = least_clearance([])
    assert converged and 0.1 - 1e-6 <= plain < 0.1 + 1e-3
    converged, wide = least_clearance(['vpc.obstacle_planning_margin:=0.02'])
    assert converged and 0.12 - 1e-6 <= wide < 0.12 + 1e-3


@pytest.mark.parametrize('law', ['vpc', 'ibvs'])
def test_a_deadline_given_to_the_guard_reaches_the_solver(law):
    """The node passes the message's arrival plus vpc.time_budget: a deadline already past
    leaves the VPC's cold start unfinished (status cold_start, a stop), while without one it
    solves; IBVS, a law without a deadline, answers as before."""
    import time

    from vpc_ros.core.closed_loop import measure_features
    sc = load_scenario(resolve_config('omega07'), [f'controller.law:={law}'])
    state = np.array(sc.initial_state)
    args = (*measure_features(sc, state), state[3], sc.obstacles - [*state[:2], 0.0])
    late = make_controller(sc).solve(*args, deadline=time.perf_counter() - 1.0)
    free = make_controller(sc).solve(*args)
    if law == 'vpc':
        assert late.solver_status == 'cold_start' and late.mode == 'stop'
        assert free.solver_status == 'solved' and free.mode == 'vpc'
    else:
        assert late.mode == free.mode == 'vpc'
        np.testing.assert_array_equal(late.command, free.command)
