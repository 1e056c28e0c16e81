"""A robot that never left its start: cold starts and infeasible warm starts under the occultation
constraint.  Every start has a plan meeting it (zero inputs keep the features where they are),
so the solver must find one: checked against the exact kinematics and the pinhole camera."""

import numpy as np
import pytest

from conftest import integrate, pinhole, points_in_camera
from vpc_ros.core.closed_loop import make_solver, run_closed_loop, sense_obstacles
from vpc_ros.core.safety import planning_settings
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.run import resolve_config

# goal 0.5 m from the landmark (S* 160 px high), 10 px inside the boundary of a 70 px margin
TIGHT = ['goal.camera_pose:=[4.5,0.0,0.0]', 'obstacles.circles:=[3.9,-1.0,0.2]',
         'vpc.occultation_constraint.enabled:=true', 'vpc.occultation_constraint.margin:=70.0']
STUCK = [3.0, -2.5, 0.0, 0.934]      # the start that stood at qp_failed


def scene(start):
    return load_scenario(resolve_config('omega05'), [f'robot.initial_pose:={list(start)}'] + TIGHT)


def measure(sc, state):
    return pinhole(points_in_camera(state, sc.mounting, sc.landmark), sc.intrinsics.focal_length)


def exact_features(sc, state, plan):
    """Features (Np, Nv, 2) px over the horizon of a plan (Nc, 3), last input held, exact plant."""
    n_p = sc.settings.prediction_horizon
    q = np.vstack((plan, np.repeat(plan[-1:], n_p - len(plan), axis=0)))
    return np.array([measure(sc, s)[0] for s in integrate(state, q, sc.delta_t)])


def inside(sc, feats, tol=1e-6):
    return bool(np.all(feats >= np.asarray(sc.settings.s_min) - tol)
                and np.all(feats <= np.asarray(sc.settings.s_max) + tol))


def test_an_infeasible_warm_start_still_gives_a_plan_inside_the_boundary():
    """Step 1 of the stuck start: the previous plan, shifted, crosses the boundary (its repeated
    last input); from there the SQP used to end 2 px outside and then fail every QP.  Now the
    plan returned meets the constraint over the exact horizon, and so does the next one."""
    sc = scene(STUCK)
    solver = make_solver(sc, planning_settings(sc.settings))
    state = np.array(STUCK)
    first = solver.solve(*measure(sc, state), state[3], sense_obstacles(sc.obstacles, 0.0, state))
    assert inside(sc, exact_features(sc, state, first.sequence))
    state = integrate(state, [first.command], sc.delta_t)[0]
    shifted = np.vstack((first.sequence[1:], first.sequence[-1:]))
    assert not inside(sc, exact_features(sc, state, shifted))     # the warm start is infeasible
    for _ in range(2):
        result = solver.solve(*measure(sc, state), state[3], sense_obstacles(sc.obstacles, 0.0, state))
        assert result.status != 'qp_failed'
        assert inside(sc, exact_features(sc, state, result.sequence)), result.status
        assert result.occultation_violation <= 1e-6       # against the tightened boundary
        state = integrate(state, [result.command], sc.delta_t)[0]


def test_hold_plan_keeps_the_features_where_they_are():
    """The plan the restart begins from: zero inputs, so the exact horizon shows S(k) throughout."""
    sc = scene(STUCK)
    solver = make_solver(sc, planning_settings(sc.settings))
    hold = solver.hold_plan()
    assert hold.shape == (sc.settings.control_horizon, 3) and not hold.any()
    feats = exact_features(sc, np.array(STUCK), hold)
    np.testing.assert_allclose(feats, np.broadcast_to(measure(sc, np.array(STUCK))[0], feats.shape),
                               atol=1e-9)


def test_the_stuck_start_now_leaves_and_converges():
    """The guarded loop from the start that stood still for 58 steps: every step applies a plan,
    the measured features never leave the tightened boundary, the safety distance is kept."""
    sc = scene(STUCK)
    run = run_closed_loop(sc, max_steps=300)
    modes = [r.result.mode for r in run.steps]
    assert 'stop' not in modes, {r.result.status for r in run.steps if r.result.mode == 'stop'}
    assert run.converged and np.linalg.norm(measure(sc, run.final_state)[0] - run.desired) < 1.0
    assert inside(sc, np.array([measure(sc, r.state)[0] for r in run.steps]))
    xy = np.array([r.state[:2] for r in run.steps])
    clearance = np.linalg.norm(xy - sc.obstacles[0, :2], axis=1) - sc.obstacles[0, 2] \
        - sc.settings.robot_radius
    assert clearance.min() >= sc.settings.safety_distance - 1e-6


def random_starts(seed, count):
    """Starts far to the side of the goal with the landmark in view (camera turned toward it)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        x, y, theta = rng.uniform(2.0, 3.6), rng.uniform(-3.0, -1.8), rng.uniform(-0.3, 0.3)
        yield [x, y, theta, float(np.arctan2(-y, 5.0 - x) - theta + rng.uniform(-0.15, 0.15))]


@pytest.mark.parametrize('start', list(random_starts(0, 8)), ids=lambda s: f'{s[0]:.2f},{s[1]:.2f}')
def test_random_starts_never_persist_in_a_failed_solve_and_make_progress(start):
    """Seeded starts like the stuck one (two of these eight stood still before): no step is a
    stop (a failed solve with no fallback, or the stall watchdog), the robot moves and the
    error falls to under a tenth of its start within 80 steps, inside the boundary."""
    sc = scene(start)
    run = run_closed_loop(sc, max_steps=80)
    stops = [r.result.status for r in run.steps if r.result.mode == 'stop']
    assert not stops, stops[:3]
    assert not any(r.result.solver_status == 'qp_failed' for r in run.steps)
    errors = [np.linalg.norm(measure(sc, r.state)[0] - run.desired) for r in run.steps]
    final = np.linalg.norm(measure(sc, run.final_state)[0] - run.desired)
    assert min(errors + [final]) < 0.1 * errors[0], (errors[0], min(errors))
    assert np.linalg.norm(run.final_state[:2] - np.asarray(start[:2])) > 0.5
    assert inside(sc, np.array([measure(sc, r.state)[0] for r in run.steps]))
