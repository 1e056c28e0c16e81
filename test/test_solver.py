"""The VPC problem (eqs. 6, 8, 9, 10) and its solver, checked against the exact simulation."""

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from conftest import (assert_jacobian_close, bounds_only_step, camera_axes, central_difference, integrate,
                      pinhole, points_in_camera, to_robot_frame)
from vpc_ros.core.camera import Intrinsics, Mounting
from vpc_ros.core.closed_loop import make_solver, measure_features, run_closed_loop, sense_obstacles
from vpc_ros.core.prediction import MODEL_NAMES, make_model
from vpc_ros.core.problem import VPCProblem, VPCSettings, expand_controls
from vpc_ros.core.scenario import ConfigError, load_scenario
from vpc_ros.core.solver import VPCSolver
from vpc_ros.tools.run import resolve_config

LANDMARK = np.array([[5.0, -0.2, 0.3], [5.0, 0.2, 0.3], [5.0, 0.2, 0.7], [5.0, -0.2, 0.7]])


def view_from_camera_pose(pose, height, world, f):
    """Features (Nv, 2) seen from a camera at [x_c, y_c, theta_c] (teach by showing)."""
    origin = np.array([pose[0], pose[1], height])
    return pinhole((world - origin) @ camera_axes(pose[2]), f)[0]


def exact_horizon(scenario, state, sequence):
    """Exact states and features over Np for the Nc free inputs (last one repeated)."""
    n_p, n_c = scenario.settings.prediction_horizon, scenario.settings.control_horizon
    sequence = np.asarray(sequence, dtype=float).reshape(n_c, 3)
    q = np.vstack((sequence, np.repeat(sequence[-1:], n_p - n_c, axis=0)))
    states = integrate(state, q, scenario.delta_t)
    feats = np.array([pinhole(points_in_camera(s, scenario.mounting, scenario.landmark),
                              scenario.intrinsics.focal_length)[0] for s in states])
    return states, feats


def measure(scenario, state):
    return pinhole(points_in_camera(state, scenario.mounting, scenario.landmark),
                   scenario.intrinsics.focal_length)


def solver_for(scenario):
    model = make_model(scenario.model_name, scenario.mounting, scenario.intrinsics,
                       scenario.delta_t, scenario.local_substeps)
    s_star = view_from_camera_pose(scenario.goal_pose, scenario.mounting.height,
                                   scenario.landmark, scenario.intrinsics.focal_length)
    return VPCSolver(model, scenario.settings, s_star), s_star


def horizons(n_p, n_c):
    return [f'vpc.prediction_horizon:={n_p}', f'vpc.control_horizon:={n_c}']


# -- expand_controls -----------------------------------------------------------------------

def test_expand_controls_repeats_the_last_free_input():
    u = np.arange(9.0).reshape(3, 3)
    q = expand_controls(u, 7)
    assert q.shape == (7, 3)
    np.testing.assert_array_equal(q[:3], u)
    np.testing.assert_array_equal(q[3:], np.tile(u[2], (4, 1)))
    np.testing.assert_array_equal(expand_controls(u.reshape(-1), 7), q)     # flat U
    np.testing.assert_array_equal(expand_controls(u, 3), u)                 # Nc = Np
    np.testing.assert_array_equal(expand_controls(u[:1], 4), np.tile(u[0], (4, 1)))  # Nc = 1
    np.testing.assert_array_equal(expand_controls(u, 1), u[:1])             # first input only


def problem_scene(seed, n_p=8, n_c=3):
    rng = np.random.default_rng(seed)
    mounting = Mounting(0.15, 0.06, 0.02, 0.5)
    intr = Intrinsics(400.0, 640, 480)
    state = np.array([rng.uniform(-0.5, 1.0), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3),
                      rng.uniform(-0.3, 0.3)])
    feats, depth = pinhole(points_in_camera(state, mounting, LANDMARK), 400.0)
    s_star = view_from_camera_pose([4.0, 0.0, 0.0], 0.5, LANDMARK, 400.0)
    u = np.column_stack((rng.uniform(0.05, 0.4, n_c), rng.uniform(-0.1, 0.1, n_c),
                         rng.uniform(-0.1, 0.1, n_c)))
    u[0, 1] = 0.0                                       # one straight step
    obstacles = np.array([[1.5, 0.4, 0.2], [2.5, -0.6, 0.3]])   # robot frame at k
    settings_ = VPCSettings(prediction_horizon=n_p, control_horizon=n_c)
    return mounting, intr, state, feats, depth, s_star, u, obstacles, settings_


@pytest.mark.parametrize('name', MODEL_NAMES)
@pytest.mark.parametrize('n_c', (1, 3, 8))
@pytest.mark.parametrize('tau', (0.0, 1.0))
def test_problem_jacobians_equal_finite_differences(name, n_c, tau):
    mounting, intr, state, feats, depth, s_star, u, obs, settings_ = problem_scene(21 + n_c, 8, n_c)
    settings_ = dataclasses.replace(settings_, cost_time_constant=tau)
    problem = VPCProblem(make_model(name, mounting, intr, 0.5, 6), settings_, s_star)
    ev = problem.evaluate(u, feats, depth, state[3], obs)

    def field(key):
        return lambda uu: getattr(problem.evaluate(uu, feats, depth, state[3], obs, False), key)

    n = 3 * n_c
    for key, analytic in (('residual', ev.d_residual), ('clearance', ev.d_clearance),
                          ('lower_margin', ev.d_features), ('upper_margin', -ev.d_features),
                          ('depth_margin', ev.d_depth)):
        fd = central_difference(field(key), u, 1e-6).reshape(np.shape(analytic))
        assert_jacobian_close(analytic, fd, n, 1e-5, f'{name} Nc={n_c} {key}')


def test_problem_values_equal_exact_simulation():
    """Cost (6), terminal error (8), margins (9), clearance (10) from the exact horizon."""
    mounting, intr, state, feats, depth, s_star, u, obs, settings_ = problem_scene(31)
    problem = VPCProblem(make_model('global', mounting, intr, 0.5), settings_, s_star)
    ev = problem.evaluate(u, feats, depth, state[3], obs, derivatives=False)
    q = np.vstack((u, np.repeat(u[-1:], 5, axis=0)))
    states = integrate(state, q, 0.5)
    exact = np.array([pinhole(points_in_camera(s, mounting, LANDMARK), 400.0)[0] for s in states])
    err = exact - s_star
    assert ev.cost == pytest.approx(float((err**2).sum()), rel=1e-10)
    assert ev.terminal_error == pytest.approx(float(np.linalg.norm(err[-1])), rel=1e-10)
    np.testing.assert_allclose(ev.lower_margin, exact - np.array([-240.0, -320.0]), atol=1e-7)
    np.testing.assert_allclose(ev.upper_margin, np.array([240.0, 320.0]) - exact, atol=1e-7)
    base = to_robot_frame(states[:, :2], state)
    dist = np.linalg.norm(base[None] - obs[:, None, :2], axis=-1)
    np.testing.assert_allclose(ev.clearance, dist - (0.1 + obs[:, 2:3] + 0.25), atol=1e-9)
    depth = np.array([points_in_camera(s, mounting, LANDMARK)[:, 2] for s in states])
    np.testing.assert_allclose(ev.depth_margin, depth - settings_.min_depth, atol=1e-9)


@pytest.mark.parametrize('tau', (0.5, 1.0, 4.0))
def test_weighted_cost_equals_exact_simulation(tau):
    """With vpc.cost_time_constant tau, J = sum_p exp((p - Np) T_s / tau) ||S(p) - S*||^2 from the
    exact horizon; the terminal error and the residual's last block are unweighted (w_Np = 1),
    and its Gauss-Newton Hessian (the global model's J'WJ) is that of the weighted residual."""
    mounting, intr, state, feats, depth, s_star, u, obs, settings_ = problem_scene(41)
    weighted = dataclasses.replace(settings_, cost_time_constant=tau)
    problem = VPCProblem(make_model('global', mounting, intr, 0.5), weighted, s_star)
    ev = problem.evaluate(u, feats, depth, state[3], obs)
    q = np.vstack((u, np.repeat(u[-1:], 5, axis=0)))
    states = integrate(state, q, 0.5)
    exact = np.array([pinhole(points_in_camera(s, mounting, LANDMARK), 400.0)[0] for s in states])
    err = exact - s_star
    weights = np.exp((np.arange(1, 9) - 8) * 0.5 / tau)
    assert ev.cost == pytest.approx(float((weights[:, None, None] * err ** 2).sum()), rel=1e-10)
    assert ev.terminal_error == pytest.approx(float(np.linalg.norm(err[-1])), rel=1e-10)
    np.testing.assert_array_equal(ev.residual[-err[-1].size:],
                                  (ev.prediction.features[-1] - s_star).reshape(-1))
    plain = VPCProblem(make_model('global', mounting, intr, 0.5), settings_, s_star)
    ev_plain = plain.evaluate(u, feats, depth, state[3], obs)
    assert ev.cost < ev_plain.cost
    for key in ('lower_margin', 'clearance', 'depth_margin'):       # the constraints do not change
        np.testing.assert_array_equal(getattr(ev, key), getattr(ev_plain, key))
    gram = ev.prediction.feature_gram()
    np.testing.assert_allclose(gram, ev.d_residual.T @ ev.d_residual, rtol=0, atol=1e-12 * np.abs(gram).max())


def test_cost_time_constant_is_checked_at_start():
    """0 or a tau no weight underflows with (exp(-(Np - 1) T_s / tau) >= e^-30); one line otherwise."""
    assert load_scenario(None, ['vpc.cost_time_constant:=1.0']).settings.cost_time_constant == 1.0
    assert load_scenario(None).settings.cost_time_constant == 0.0
    for bad in ('0.1', '-1.0', '.nan'):
        with pytest.raises(ConfigError) as info:
            load_scenario(None, [f'vpc.cost_time_constant:={bad}'])
        assert str(info.value).startswith('parameter vpc.cost_time_constant must be 0 (off) or a number >= ')
        assert '\n' not in str(info.value)


# -- solver ----------------------------------------------------------------------------------

BOUNDED = load_scenario(None, horizons(10, 5) + [
    'robot.linear_velocity_bounds:=[0.05, 0.3]', 'robot.angular_velocity_bounds:=[-0.05, 0.08]',
    'robot.pan_velocity_bounds:=[-0.1, 0.02]', 'obstacles.circles:=[2.0, 0.2, 0.3]',
    'vpc.terminal_constraint.enabled:=true', 'vpc.occultation_constraint.enabled:=true',
    'vpc.obstacle_constraint.enabled:=true'])
PLAIN = load_scenario(None, horizons(10, 10))


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-1.0, 1.5), y=st.floats(-1.5, 1.5), th_r=st.floats(-0.5, 0.5),
       th_p=st.floats(-0.5, 0.5), constrained=st.booleans())
def test_solver_never_leaves_the_input_bounds(x, y, th_r, th_p, constrained):
    scenario = BOUNDED if constrained else PLAIN
    state = np.array([x, y, th_r, th_p])
    feats, depth = measure(scenario, state)
    assume(depth.min() > 0.5)
    solver, _ = solver_for(scenario)
    lo = np.asarray(scenario.settings.bounds.lower)
    hi = np.asarray(scenario.settings.bounds.upper)
    obstacles = np.column_stack((to_robot_frame(scenario.obstacles[:, :2], state),
                                 scenario.obstacles[:, 2])) if len(scenario.obstacles) else ()
    for _ in range(2):                 # the second solve starts from the shifted warm start
        result = solver.solve(feats, depth, state[3], obstacles)
        assert result.sequence.shape == (scenario.settings.control_horizon, 3)
        assert np.all(result.sequence >= lo) and np.all(result.sequence <= hi), result.sequence
        assert np.all(result.command >= lo) and np.all(result.command <= hi), result.command
        np.testing.assert_array_equal(result.command, result.sequence[0])
        assert np.all(np.isfinite(result.sequence))


def test_a_violation_no_step_can_repair_ends_the_solve(recwarn):
    """Features 500 px outside the occultation bounds and a terminal constraint out of reach:
    once the sub-problem's step vanishes the solve stops and reports the violation, instead of
    repeating the same null step (0/0 gain ratios) until vpc.max_iterations."""
    state = np.array([0.5924042183036358, -0.6906398587083891, -0.4590264760638053, -0.4834723644714709])
    feats, depth = measure(BOUNDED, state)
    solver, _ = solver_for(BOUNDED)
    obstacles = np.column_stack((to_robot_frame(BOUNDED.obstacles[:, :2], state), BOUNDED.obstacles[:, 2]))
    result = solver.solve(feats, depth, state[3], obstacles)
    assert result.status == 'constraints_violated'
    assert result.occultation_violation > 100.0
    assert result.iterations < BOUNDED.settings.max_iterations
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


@pytest.mark.parametrize('n', (20, 40))
@pytest.mark.parametrize('start', ([0.0, 0.0, 0.0, 0.0], [0.3, -0.4, 0.25, -0.2]))
def test_obstacle_constraint_keeps_the_predicted_path_clear(n, start):
    world_obstacle = np.array([[2.0, 0.1, 0.3]])
    delta_s = 0.1 + 0.3 + 0.25
    scenario = load_scenario(None, horizons(n, n) + ['obstacles.circles:=[2.0, 0.1, 0.3]'])
    start = np.array(start)
    feats, depth = measure(scenario, start)
    local = np.column_stack((to_robot_frame(world_obstacle[:, :2], start), world_obstacle[:, 2]))
    # without the constraint the predicted path runs through the obstacle
    free, _ = solver_for(scenario)
    states, _ = exact_horizon(scenario, start, free.solve(feats, depth, start[3], local).sequence)
    assert np.linalg.norm(states[:, :2] - world_obstacle[0, :2], axis=1).min() < delta_s
    scenario = load_scenario(None, horizons(n, n) + ['obstacles.circles:=[2.0, 0.1, 0.3]',
                                                     'vpc.obstacle_constraint.enabled:=true'])
    solver, _ = solver_for(scenario)
    result = solver.solve(feats, depth, start[3], local)
    assert result.obstacle_violation <= 1e-6   # the documented constraint tolerance
    # the returned prediction, in the robot frame at k
    dist = np.linalg.norm(result.prediction.base_xy - local[0, :2], axis=1)
    assert dist.min() - delta_s >= -1e-6, dist.min() - delta_s
    # and the exact path of the returned inputs, in the world
    states, _ = exact_horizon(scenario, start, result.sequence)
    dist = np.linalg.norm(states[:, :2] - world_obstacle[0, :2], axis=1)
    assert dist.min() - delta_s >= -1e-6, dist.min() - delta_s
    np.testing.assert_allclose(result.prediction.base_xy, to_robot_frame(states[:, :2], start),
                               atol=1e-9)


def test_occultation_constraint_keeps_predicted_features_in_the_image():
    starts = ([0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [2.0, 0.3, 0.0, 0.0],
              [1.5, -0.5, 0.2, -0.1], [0.5, 0.5, -0.1, 0.0])
    active_and_solved = 0
    for margin in (170.0, 190.0):
        scenario = load_scenario(None, horizons(20, 20) + [
            'vpc.occultation_constraint.enabled:=true',
            f'vpc.occultation_constraint.margin:={margin}'])
        s_min = np.array([-240.0 + margin, -320.0 + margin])
        s_max = np.array([240.0 - margin, 320.0 - margin])
        np.testing.assert_array_equal(scenario.settings.s_min, s_min)
        np.testing.assert_array_equal(scenario.settings.s_max, s_max)
        for start in starts:
            start = np.array(start)
            feats, depth = measure(scenario, start)
            assert np.all(feats > s_min) and np.all(feats < s_max)
            solver, _ = solver_for(scenario)
            result = solver.solve(feats, depth, start[3])
            if result.status != 'solved':
                continue
            _, exact = exact_horizon(scenario, start, result.sequence)
            for predicted in (result.prediction.features, exact):
                margin_left = min((predicted - s_min).min(), (s_max - predicted).min())
                assert margin_left >= -1e-6, (margin, start, margin_left)
            assert result.occultation_violation <= 1e-6   # the documented constraint tolerance
            active_and_solved += margin_left < 1.0
    # the check is not vacuous: the constraint was active in solved cases
    assert active_and_solved >= 1


def test_first_solve_beats_zero_input_and_reports_its_cost():
    scenario = load_scenario(None, [])
    assert scenario.settings.prediction_horizon == scenario.settings.control_horizon == 40
    state = scenario.initial_state
    feats, depth = measure(scenario, state)
    solver, s_star = solver_for(scenario)
    result = solver.solve(feats, depth, state[3])
    # zero input: the robot stands still and S_hat(p) = S(k) for every p
    zero_cost = 40 * float(((feats - s_star) ** 2).sum())
    assert result.cost < zero_cost, (result.cost, zero_cost)
    # the reported cost and terminal error are those of the returned inputs
    _, exact = exact_horizon(scenario, state, result.sequence)
    assert result.cost == pytest.approx(float(((exact - s_star) ** 2).sum()), rel=1e-9)
    assert result.terminal_error == pytest.approx(float(np.linalg.norm(exact[-1] - s_star)),
                                                  rel=1e-9, abs=1e-7)
    assert result.terminal_feasible is None


def test_terminal_constraint_infeasible_with_a_tiny_horizon():
    scenario = load_scenario(None, horizons(3, 3) + [
        'vpc.terminal_constraint.enabled:=true', 'vpc.terminal_constraint.threshold:=1.0'])
    state = scenario.initial_state
    feats, depth = measure(scenario, state)
    solver, s_star = solver_for(scenario)
    # 3 x 0.5 s at <= 0.4 m/s cannot cover the 3.85 m to the goal
    assert np.linalg.norm(feats - s_star) > 100.0
    result = solver.solve(feats, depth, state[3])
    assert result.terminal_feasible is False
    assert result.status == 'terminal_infeasible'
    assert result.terminal_error > 1.0
    lo, hi = np.asarray(scenario.settings.bounds.lower), np.asarray(scenario.settings.bounds.upper)
    assert np.all(result.command >= lo) and np.all(result.command <= hi)
    assert result.command[0] > 0.1, result.command        # it still drives towards the goal
    _, exact = exact_horizon(scenario, state, result.sequence)
    assert result.terminal_error == pytest.approx(float(np.linalg.norm(exact[-1] - s_star)),
                                                  rel=1e-9)


def test_terminal_constraint_met_when_the_unconstrained_optimum_meets_it():
    """Omega_4 (Np = 40, Nc = 20, terminal constraint) in the default scene.

    The unconstrained first solve ends within the threshold (delta_tc = 10 px),
    so a feasible sequence exists that is also cheaper; enabling the constraint
    must not turn the first step terminal-infeasible.
    """
    base = horizons(40, 20)
    scenario = load_scenario(None, base)
    state = scenario.initial_state
    feats, depth = measure(scenario, state)
    solver, s_star = solver_for(scenario)
    free = solver.solve(feats, depth, state[3])
    _, exact = exact_horizon(scenario, state, free.sequence)
    witness_error = float(np.linalg.norm(exact[-1] - s_star))
    assert witness_error <= 10.0
    scenario = load_scenario(None, base + ['vpc.terminal_constraint.enabled:=true'])
    solver, _ = solver_for(scenario)
    result = solver.solve(feats, depth, state[3])
    assert result.terminal_feasible is True, (
        f'terminal error {result.terminal_error:.2f} px > 10 px (status {result.status}, cost '
        f'{result.cost:.0f}); the unconstrained solution reaches {witness_error:.2f} px at cost '
        f'{free.cost:.0f}')


@pytest.mark.parametrize('start', ([0.0, 0.0, 0.0, 0.0], [0.0, -1.5, 0.0, 0.3]))
def test_warm_start_does_not_raise_the_cost(start):
    scenario = load_scenario(None, [])
    start = np.array(start)
    feats, depth = measure(scenario, start)
    solver, _ = solver_for(scenario)
    first = solver.solve(feats, depth, start[3])
    second = solver.solve(feats, depth, start[3])
    assert second.cost <= first.cost, (first.cost, second.cost, first.status, second.status)


@pytest.mark.parametrize('extra', ([], ['vpc.terminal_constraint.enabled:=true',
                                        'vpc.terminal_constraint.threshold:=10.0'],
                                   ['vpc.terminal_constraint.enabled:=true',
                                    'vpc.terminal_constraint.threshold:=50.0'],
                                   ['vpc.cost_time_constant:=1.0']))
def test_solved_with_inactive_constraints_is_a_local_minimum(extra):
    """'solved' with the terminal constraint inactive must be a stationary point of J (weighted
    over the horizon with vpc.cost_time_constant).

    Probe: short steps along the projected negative gradient (kept inside the
    bounds and the terminal threshold); the exact simulation must not show a
    decrease of J larger than 1e-4 J.
    """
    scenario = load_scenario(None, extra)
    state = scenario.initial_state
    feats, depth = measure(scenario, state)
    solver, s_star = solver_for(scenario)
    result = solver.solve(feats, depth, state[3])
    assert result.status == 'solved', result.status
    st_ = scenario.settings
    if st_.terminal_enabled and result.terminal_error > st_.terminal_threshold - 1e-3:
        return       # the terminal constraint is active: stationarity needs its multiplier
    ev = solver.problem.evaluate(result.sequence, feats, depth, state[3], ())
    grad = 2.0 * ev.d_residual.T @ ev.residual
    u = result.sequence.reshape(-1)
    lb = np.tile(st_.bounds.lower, st_.control_horizon)
    ub = np.tile(st_.bounds.upper, st_.control_horizon)
    free = ~(((u <= lb) & (grad > 0)) | ((u >= ub) & (grad < 0)))
    direction = -np.where(free, grad, 0.0) / np.linalg.norm(grad)
    best = 0.0
    for length in (1e-5, 1e-4, 1e-3, 1e-2):
        trial = np.clip(u + length * direction, lb, ub)
        _, exact = exact_horizon(scenario, state, trial)
        if st_.terminal_enabled and np.linalg.norm(exact[-1] - s_star) > st_.terminal_threshold:
            continue
        ahead = (np.arange(1, len(exact) + 1) - len(exact)) * scenario.delta_t     # s, <= 0
        weights = np.exp(ahead / st_.cost_time_constant) if st_.cost_time_constant else np.ones(len(exact))
        best = min(best, float((weights[:, None, None] * (exact - s_star) ** 2).sum()) - result.cost)
    assert best >= -1e-4 * result.cost, (
        f'a step of the projected gradient lowers J by {-best:.1f} px^2 from {result.cost:.1f} '
        f'(terminal error {result.terminal_error:.2f} px)')


# -- the QP in least-distance form, and the cold start ---------------------------------------

def grown_qp(form, hess, grad, lo, hi, weights):
    """An empty QP of the solver in ``form``: least-distance (given R) or direct (given H)."""
    from vpc_ros.core.solver import _cholesky, _DirectQP, _LeastDistanceQP
    if form == 'direct':
        return _DirectQP(hess.copy(), grad, lo, hi, weights)
    return _LeastDistanceQP(_cholesky(hess.copy()), grad, lo, hi, weights)


def obstacle_across_step(scenario, u, ev, damping):
    """A small obstacle (1, 3) across the last predicted base position after the QP step at
    ``ev`` (evaluated without a binding obstacle): with it, the obstacle's row binds."""
    st_ = scenario.settings
    d_free, _, _ = make_solver(scenario)._qp(u, ev, 10.0, damping, 1.0, elastic=False)
    p0 = ev.prediction.base_xy[-1]
    dp = ev.prediction.d_base_xy.reshape(-1, 2, u.size)[-1] @ d_free
    reach = st_.safety_distance + st_.robot_radius + 0.05
    centre = p0 + (reach + 0.5 * np.linalg.norm(dp)) * dp / np.linalg.norm(dp)
    return np.array([[centre[0], centre[1], 0.05]])


@pytest.mark.parametrize('form', ('least_distance', 'direct'))
@pytest.mark.parametrize('seed', range(4))
def test_grown_qp_equals_the_qp_solved_at_once(seed, form):
    """_LeastDistanceQP (LAPACK factorisation, DAQP on rows A R^-1) and _DirectQP (DAQP on H):
    rows added later, slacks, a row with a lower bound only, against DAQP given H, g and A
    of the whole QP at once."""
    import daqp
    rng = np.random.default_rng(seed)
    n = 12
    jac = rng.standard_normal((30, n)) * 10.0 ** rng.uniform(-2, 3)
    hess, grad = jac.T @ jac + 1e-3 * np.eye(n), rng.standard_normal(n) * 50.0
    lo, hi = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
    rows, up = rng.standard_normal((6, n)), rng.uniform(-0.3, 0.3, 6)
    soft_row, soft_up, weight = rng.standard_normal(n), -2.0, 40.0     # elastic: a'd - s <= -2
    floor_row, floor_low = rng.standard_normal(n), 1.5                 # elastic: b'd + s >= 1.5
    qp = grown_qp(form, hess, grad, lo, hi, [weight])
    qp.add_rows(rows[:3], np.full(3, -1e30), up[:3])
    first, _ = qp.solve()
    qp.add_rows(rows[3:], np.full(3, -1e30), up[3:])
    qp.add_rows(soft_row[None], np.array([-1e30]), np.array([soft_up]), slack=0)
    qp.add_rows(floor_row[None], np.array([floor_low]), None, slack=0)
    d, slacks = qp.solve()
    # the same QP in the original variables [d, s]
    h_full = np.zeros((n + 1, n + 1))
    h_full[:n, :n] = hess
    h_full[n, n] = 1e-6 * weight
    a_full = np.vstack((np.hstack((rows, np.zeros((6, 1)))), np.append(soft_row, -1.0)[None],
                        np.append(-floor_row, -1.0)[None]))
    x, _, flag, _ = daqp.solve(h_full, np.append(grad, weight), a_full,
                               np.concatenate((hi, [1e30], up, [soft_up, -floor_low])),
                               np.concatenate((lo, [0.0], np.full(8, -1e30))),
                               np.zeros(n + 9, dtype=np.int32))
    assert flag == 1
    np.testing.assert_allclose(d, x[:n], atol=1e-7)
    np.testing.assert_allclose(slacks, x[n:], atol=1e-7)
    assert np.all(d >= lo - 1e-9) and np.all(d <= hi + 1e-9) and np.all(rows @ d <= up + 1e-7)
    assert floor_row @ d + slacks[0] >= floor_low - 1e-7
    assert first is not None


@pytest.mark.parametrize('form', ('least_distance', 'direct'))
@pytest.mark.parametrize('seed', range(3))
def test_rebound_qp_equals_the_qp_set_up_with_those_bounds(seed, form):
    """rebound() gives a grown QP other row bounds and another terminal cut: solved from its
    last active set, it equals the QP set up afresh with them (rows, cut, slack)."""
    rng = np.random.default_rng(seed)
    n, m = 10, 8
    jac = rng.standard_normal((25, n))
    hess, grad = jac.T @ jac + 1e-2 * np.eye(n), rng.standard_normal(n) * 20.0
    lo, hi = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
    rows, j_n, e_n = rng.standard_normal((m, n)), rng.standard_normal((4, n)), rng.standard_normal(4)

    def grown(low, up, direction, target):
        qp = grown_qp(form, hess, grad, lo, hi, [30.0])
        qp.add_rows(rows[:5], low[:5], up[:5], None, (0, np.arange(5)))
        qp.add_cut(direction, j_n, e_n, target)
        qp.add_rows(rows[5:], low[5:], None, None, (1, np.arange(5, m)))
        return qp

    qp = grown(np.full(m, -1e30), rng.uniform(0.5, 1.0, m), np.ones(4) / 2.0, 1e3)
    qp.solve()
    low = -rng.uniform(0.0, 0.3, m)                                   # binding rows now
    up = low + rng.uniform(0.05, 0.4, m)
    direction = rng.standard_normal(4)
    direction /= np.linalg.norm(direction)
    target = direction @ e_n - 0.5                                    # the cut binds at d = 0
    qp.rebound(lambda tag: (low[tag[1]], up[tag[1]] if tag[0] == 0 else np.full(tag[1].size, 1e30)),
               direction, j_n, e_n, target)
    d, slacks = qp.solve()
    d_new, slacks_new = grown(low, np.where(np.arange(m) < 5, up, 1e30), direction, target).solve()
    assert d_new is not None
    np.testing.assert_allclose(d, d_new, atol=1e-8)
    np.testing.assert_allclose(slacks, slacks_new, atol=1e-8)
    assert direction @ (e_n + j_n @ d) <= target + slacks[0] + 1e-8
    assert np.any(rows[:5] @ d >= up[:5] - 1e-8) or np.any(rows @ d <= low + 1e-8)   # a row binds


@pytest.mark.parametrize('radius', (1.0, 0.05))
@pytest.mark.parametrize('seed', range(3))
@pytest.mark.parametrize('model, remembered, n_c, box, tilt', (
    ('global', False, 12, False, None), ('closed_form', False, 12, False, None),
    ('global', True, 12, False, None), ('global', False, 8, False, None), ('global', False, 12, True, None),
    ('global', True, 12, True, None), ('global', False, 12, True, 'robot.tilt_angle:=0.15'),
    ('global', True, 12, True, 'robot.tilt_velocity_bounds:=[-0.1, 0.1]'),
    ('global', False, 8, False, 'robot.tilt_velocity_bounds:=[-0.1, 0.1]')))
def test_qp_step_with_inputs_at_their_bounds_equals_the_whole_qp(model, remembered, n_c, box, tilt, seed,
                                                                 radius, monkeypatch):
    """The sub-problem solved over the inputs not at a bound (those at a bound fixed, freed when
    their multiplier has the wrong sign) equals the whole box-constrained QP solved by DAQP,
    the box being the input bounds within the trust region (radius times their width), with
    the Hessian from the global model's J'J (gram_blocks) or formed by the solver (closed_form),
    and with some inputs at a bound starting free (``remembered``: freed by the previous QP).
    With the global model the QP is solved by box_qp (``box``, as many changes of its held set
    allowed as these far-from-optimal inputs need: no dense factorisation at all) or, when that
    is not used (a row binds, too many changes), by that dense path (a small QP of the global
    model given to DAQP as it is, _DirectQP).  The same with a tilt (``tilt``: fixed, 3 inputs, or
    omega_t, 4), whose global model gives gram_blocks too."""
    import vpc_ros.core.solver as solver_module
    sc = load_scenario(resolve_config('omega03'), horizons(12, n_c) + [f'vpc.prediction_model:={model}']
                       + ([] if tilt is None else [tilt]))
    solver = make_solver(sc)
    rng = np.random.default_rng(seed)
    state = np.array(sc.initial_state, dtype=float)
    feats, depth = measure_features(sc, state)
    lb, ub = solver._lb, solver._ub
    u = rng.uniform(lb, ub)
    at = rng.random(u.size) < 0.5                      # half the inputs at one of their bounds
    u[at] = np.where(rng.random(u.size) < 0.5, lb, ub)[at]
    joints = state[3] if tilt is None else (state[3], state[4])
    ev = solver.problem.evaluate(u, feats, depth, joints, np.zeros((0, 3)))
    assert (ev.prediction.gram_blocks is not None) == (model == 'global')
    assert u.size == n_c * (3 if tilt is None or 'angle' in tilt else 4)
    start_free = at & (rng.random(u.size) < 0.5) if remembered else np.zeros(u.size, dtype=bool)
    solver._freed = start_free.copy()
    builds, direct = [], []                            # the size of each QP set up; its form
    original, original_direct = solver_module._cholesky, solver_module._DirectQP.__init__

    def counted(hess):
        builds.append(hess.shape[0])
        direct.append(False)
        return original(hess)

    def counted_direct(self, hess, *args):
        builds.append(hess.shape[0])
        direct.append(True)
        original_direct(self, hess, *args)
    monkeypatch.setattr(solver_module, '_cholesky', counted)
    monkeypatch.setattr(solver_module._DirectQP, '__init__', counted_direct)
    if box:
        monkeypatch.setattr(solver, 'options', dataclasses.replace(solver.options, box_changes=10 * u.size))
    else:
        monkeypatch.setattr(solver_module, '_box_qp', lambda: lambda *args: (None, False, 0.0))
    damping = 1e-3
    d, _, _ = solver._qp(u, ev, 10.0, damping, radius, elastic=False)
    n = u.size
    x = bounds_only_step(ev, u, lb, ub, damping, radius, sc.settings.prediction_horizon)
    np.testing.assert_allclose(d, x, rtol=0, atol=1e-8 * (1.0 + np.abs(x).max()))
    moved = at & ~start_free & (np.abs(x) > 1e-9)      # at a bound, yet not at the solution:
    if box:
        assert builds == []
    elif n > solver.options.hold_min_variables:
        assert builds[0] == n - int((at & ~start_free).sum())   # over the inputs not at a bound first
        assert moved.any() == (len(builds) > 1), builds        # freed, and the QP solved again
    else:
        assert builds == [n]                                   # a small QP: over every input at once
        assert direct == [model == 'global']                   # given to DAQP as it is (global model)
    assert remembered or moved.any()
    # the inputs at a bound that moved inward start free in the next QP
    np.testing.assert_array_equal(solver._freed, at & (np.abs(d) > 1e-12 * (ub - lb)))
    if radius < 1.0:                                   # the trust region limits the step
        assert np.isclose(np.max(np.abs(x) / (ub - lb)), radius)


@pytest.mark.parametrize('seed', range(4))
def test_interior_step_is_the_unconstrained_minimiser_only_when_nothing_binds(seed):
    """_interior_step returns the minimiser of g'd + 1/2 d'Hd over the free inputs (the others
    at 0) exactly when it lies in the box and meets every row and the cut, else None."""
    from vpc_ros.core.solver import _cholesky, _interior_step
    rng = np.random.default_rng(seed)
    n, m = 10, 6
    jac = rng.standard_normal((20, n))
    hess, grad = jac.T @ jac + 0.1 * np.eye(n), rng.standard_normal(n)
    columns = np.sort(rng.choice(n, 7, replace=False))
    x = np.zeros(n)
    x[columns] = -np.linalg.solve(hess[np.ix_(columns, columns)], grad[columns])
    big = 2.0 * np.abs(x).max()
    rows = rng.standard_normal((m, n))
    lin = rows @ x
    cut_row = rng.standard_normal(n)
    factor = _cholesky(hess[np.ix_(columns, columns)])
    box = (np.full(n, -big), np.full(n, big))
    met = [('two-sided', rows[:3], lin[:3] - 1.0, lin[:3] + 1.0),
           ('lower only', rows[3:], lin[3:] - 1.0, None)]
    d, lins = _interior_step(factor, grad, columns, *box, met, 1e-9, (cut_row, cut_row @ x + 1.0))
    np.testing.assert_allclose(d, x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.concatenate(lins), lin, rtol=1e-10, atol=1e-12)
    tight = abs(x[columns[0]]) / 2.0                    # a bound of a free input cuts the minimiser off
    lo, hi = box[0].copy(), box[1].copy()
    lo[columns[0]], hi[columns[0]] = -tight, tight
    broken = [(met, (cut_row, cut_row @ x - 1e-3), box),                                   # the cut
              ([met[0], ('lower only', rows[3:], lin[3:] + 1e-3 * (np.arange(3) == 1), None)], None, box),
              ([('two-sided', rows[:3], lin[:3] - 1.0, lin[:3] - 1e-3)], None, box),   # an upper bound
              (met, None, (lo, hi))]
    for groups, cut, (low, high) in broken:
        assert _interior_step(factor, grad, columns, low, high, groups, 1e-9, cut) == (None, None)


@pytest.mark.parametrize('seed', range(3))
@pytest.mark.parametrize('across', (False, True))
def test_qp_without_binding_rows_skips_daqp_and_equals_the_whole_qp(seed, across, monkeypatch):
    """The sub-problem with an obstacle far away (no row binds: solved without DAQP) or across
    the unconstrained step (its row binds: DAQP), equal to the QP with every row of every
    group (occultation, obstacle, depth) and the input box solved by DAQP directly."""
    import daqp
    import vpc_ros.core.solver as solver_module
    sc = load_scenario(resolve_config('omega06'),
                       horizons(12, 12) + ['vpc.terminal_constraint.enabled:=false'])
    st_ = sc.settings
    solver = make_solver(sc)
    rng = np.random.default_rng(seed)
    state = np.array(sc.initial_state, dtype=float)
    feats, depth = measure_features(sc, state)
    lb, ub = solver._lb, solver._ub
    u = lb + (ub - lb) * rng.uniform(0.3, 0.7, lb.size)   # no input at a bound
    damping, obstacles = 2.0, np.array([[50.0, 50.0, 0.1]])
    ev = solver.problem.evaluate(u, feats, depth, state[3], obstacles)
    if across:   # an obstacle the last predicted base position reaches when it takes that step
        ev = solver.problem.evaluate(u, feats, depth, state[3], obstacle_across_step(sc, u, ev, damping))
    assert max(solver._violations(ev)) == 0.0
    builds = []
    original = solver_module._OuterApproximation.__init__

    def counted(self, *args):
        builds.append(1)
        original(self, *args)
    monkeypatch.setattr(solver_module._OuterApproximation, '__init__', counted)
    d, _, _ = solver._qp(u, ev, 10.0, damping, 1.0, elastic=False)
    assert len(builds) == int(across)
    n, n_p = u.size, st_.prediction_horizon
    jac = ev.d_residual
    hess = 2.0 / n_p * (jac.T @ jac)
    hess[np.diag_indices(n)] += damping * (1.0 + np.trace(hess) / n)
    grad = 2.0 / n_p * (jac.T @ ev.residual)
    groups = solver._groups(ev)
    a = np.vstack([rows for _, rows, _, _ in groups])
    low = np.concatenate([lo for _, _, lo, _ in groups])
    up = np.concatenate([np.full(len(rows), 1e30) if hi is None else hi for _, rows, _, hi in groups])
    x, _, flag, _ = daqp.solve(hess, grad, a, np.concatenate((ub - u, up)), np.concatenate((lb - u, low)),
                               np.zeros(n + len(a), dtype=np.int32))
    assert flag == 1
    np.testing.assert_allclose(d, x, rtol=0, atol=1e-9 * np.abs(x).max())
    unconstrained = -np.linalg.solve(hess, grad)
    assert np.any(a @ unconstrained < low - 1e-9) == across      # the obstacle's row binds


@pytest.mark.parametrize('terminal', (False, True))
@pytest.mark.parametrize('n_c', (12, 8))          # 36 variables: least-distance form; 24: direct
def test_second_order_correction_equals_its_qp_set_up_afresh(n_c, terminal, monkeypatch):
    """A second-order correction solves its step's QP again with the corrected bounds (rebound,
    from that QP's active set; the terminal cut, inactive, made again): the same step as the
    corrected QP set up from scratch."""
    import copy
    import vpc_ros.core.solver as solver_module
    sc = load_scenario(resolve_config('omega06'), horizons(12, n_c) + [
        f'vpc.terminal_constraint.enabled:={str(terminal).lower()}',
        'vpc.terminal_constraint.threshold:=10000.0'])
    solver = make_solver(sc)
    state = np.array(sc.initial_state, dtype=float)
    feats, depth = measure_features(sc, state)
    lb, ub = solver._lb, solver._ub
    u = lb + (ub - lb) * np.random.default_rng(1).uniform(0.3, 0.7, lb.size)
    args = (feats, depth, state[3])
    damping = 2.0
    ev = solver.problem.evaluate(u, *args, np.array([[50.0, 50.0, 0.1]]))
    obstacles = obstacle_across_step(sc, u, ev, damping)      # its (curved) row binds
    ev = solver.problem.evaluate(u, *args, obstacles)
    d0, _, _ = solver._qp(u, ev, 10.0, damping, 1.0, elastic=False)
    assert solver._last_qp is not None and solver._terminal_multiplier == 0.0
    trial = solver.problem.evaluate(solver._clip(u + d0), *args, obstacles)
    fresh = copy.deepcopy(solver)
    fresh._last_qp = None
    rebounds = []
    original = solver_module._OuterApproximation.rebound

    def counted(self, *rest):
        rebounds.append(1)
        original(self, *rest)
    monkeypatch.setattr(solver_module._OuterApproximation, 'rebound', counted)
    d, _, _ = solver._qp(u, ev, 10.0, damping, 1.0, elastic=False, correction=(trial, d0))
    assert rebounds == [1]
    d_fresh, _, _ = fresh._qp(u, ev, 10.0, damping, 1.0, elastic=False, correction=(trial, d0))
    assert rebounds == [1]
    np.testing.assert_allclose(d, d_fresh, rtol=0, atol=1e-9 * np.abs(d_fresh).max())
    assert np.abs(d - d0).max() > 1e-6 * np.abs(d0).max()       # the correction changed the step


@pytest.mark.parametrize('model', ('global', 'closed_form'))
def test_load_compiled_code_imports_box_qp_for_the_global_model_only(model):
    """In a fresh process, box_qp (Numba) is not loaded by building a solver; load_compiled_code()
    loads it when the model is the global one (whose QPs use it), not otherwise."""
    import subprocess
    import sys
    from pathlib import Path
    code = ('import sys\n'
            'from vpc_ros.core.closed_loop import make_solver\n'
            'from vpc_ros.core.scenario import load_scenario\n'
            'from vpc_ros.tools.run import resolve_config\n'
            f'scenario = load_scenario(resolve_config("omega06"), ["vpc.prediction_model:={model}"])\n'
            'solver = make_solver(scenario)\n'
            'before = "vpc_ros.core.box_qp" in sys.modules\n'
            'solver.load_compiled_code()\n'
            'print(before, "vpc_ros.core.box_qp" in sys.modules)\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ['False', str(model == 'global')], out.stdout


def test_cold_start_levels_expand_exactly():
    """The move-blocked levels of the cold start: each coarse plan, expanded, is the same
    per-step input sequence, so the finer level starts from exactly the coarse prediction."""
    scenario = load_scenario(None, horizons(40, 40) + ['vpc.terminal_constraint.enabled:=true'])
    solver, _ = solver_for(scenario)
    state = scenario.initial_state
    feats, depth = measure(scenario, state)
    level, sizes = solver, []
    while level._coarse is not None:
        coarse = level._coarse
        sizes.append(coarse.problem.n_free)
        u_c = np.random.default_rng(len(sizes)).uniform(-0.1, 0.1, (coarse.problem.n_free, 3))
        fine = coarse.problem.evaluate(u_c, feats, depth, state[3], (), derivatives=False)
        expanded = level.problem.evaluate(u_c[level._expand], feats, depth, state[3], (), derivatives=False)
        np.testing.assert_array_equal(u_c[coarse.problem.free], u_c[level._expand][level.problem.free])
        assert fine.cost == pytest.approx(expanded.cost, rel=1e-12)
        level = coarse
    # 40 -> 10 -> 3 blocks, the coarse levels without the terminal constraint
    assert sizes == [10, 3] and not solver._coarse.settings.terminal_enabled
    result = solver.solve(feats, depth, state[3])
    assert result.status == 'solved' and result.terminal_feasible


def recorded_qps(solver, monkeypatch):
    """Every sub-problem a solver solves: (u, rho, correction given, d) in order."""
    calls, original = [], solver._qp

    def record(u, ev, rho, damping, radius, elastic, correction=None):
        out = original(u, ev, rho, damping, radius, elastic, correction)
        calls.append((u.copy(), rho, correction is not None, out[0]))
        return out
    monkeypatch.setattr(solver, '_qp', record)
    return calls


@pytest.mark.parametrize('config', ('omega03', 'omega08'))
def test_a_final_step_without_active_constraints_enters_the_next_warm_start(config, monkeypatch):
    """A solve converged with no row and no cut active in its last QP returns the iterate it
    evaluated and keeps that QP's step for the next warm start (Omega_3: no constraint but the
    bounds); with one active (Omega_8: the terminal cut of an infeasible terminal constraint),
    the next warm start is the plan itself."""
    scenario = load_scenario(resolve_config(config))
    solver = make_solver(scenario)
    state = np.array(scenario.initial_state, dtype=float)
    feats, depth = measure_features(scenario, state)
    calls = recorded_qps(solver, monkeypatch)
    result = solver.solve(feats, depth, state[3], sense_obstacles(scenario.obstacles, 0.0, state))
    u_last, _, correction, d_last = calls[-1]
    assert not correction and result.status in ('solved', 'terminal_infeasible')
    np.testing.assert_array_equal(result.sequence.reshape(-1), u_last)
    active = solver._terminal_multiplier > 0.0 or any(w.any() for w in solver._working.values())
    assert active == (config == 'omega08')
    expected = u_last if active else np.clip(u_last + d_last, solver._lb, solver._ub)
    np.testing.assert_array_equal(solver._previous.reshape(-1), expected)
    assert np.abs(d_last).max() > 1e-9                 # a step that was not taken in this solve


def test_a_rejected_step_is_followed_by_a_much_shorter_one(monkeypatch):
    """The trust region: after a poor step (the iterate stays), the next step is at most a
    quarter of it, in units of each input's range, at every level of a cold start; the
    damping alone had left such steps unchanged over several rejections."""
    scenario, args = step0()
    solver = make_solver(scenario)
    levels, level = [], solver
    while level is not None:
        levels.append((level, recorded_qps(level, monkeypatch)))
        level = level._coarse
    assert solver.solve(*args).status == 'solved'
    rejections = 0
    for level, calls in levels:
        tried = []                     # the sizes of the steps tried from the current iterate
        for (u0, rho0, _, d0), (u1, rho1, corr1, d1) in zip(calls, calls[1:]):
            if d0 is not None:
                tried.append(level._step_size(d0))
            if not np.array_equal(u0, u1):
                tried = []             # a step was taken
            elif not corr1 and rho1 == rho0 and d1 is not None:
                rejections += 1        # the same sub-problem again: the last step was poor
                assert level._step_size(d1) <= 0.25 * max(tried) * (1 + 1e-9), tried
                tried = []
    assert rejections >= 2


def test_steering_stops_once_a_higher_penalty_does_not_help(monkeypatch):
    """Omega_8's terminal constraint cannot be met from the start: raising rho is tried, fails
    to bring the step closer to the terminal plane, and is not tried again in that solve."""
    scenario, args = step0('omega08')
    solver = make_solver(scenario)
    calls = recorded_qps(solver, monkeypatch)
    result = solver.solve(*args)
    assert result.status == 'terminal_infeasible'
    used = calls[-1][1]                                 # the penalty the solve ended with
    assert sum(rho > used for _, rho, _, _ in calls) == 1, sorted({c[1] for c in calls})


@pytest.mark.parametrize('config', [f'omega{i:02d}' for i in range(1, 11)])
def test_no_plan_of_table_1_is_reported_violating_a_constraint(config):
    """Every closed loop of Table 1, guarded as the nodes run it: no step of the solver
    reports 'constraints_violated' (the solve stops only with the hard constraints met)."""
    run = run_closed_loop(load_scenario(resolve_config(config)))
    statuses = {step.result.status for step in run.steps}
    assert 'constraints_violated' not in statuses, statuses


def test_result_keeps_the_prediction_without_its_derivatives():
    """A run keeps every step's result: the derivatives (about 1 MiB each at Np = 60) are not kept."""
    scenario = load_scenario(None, horizons(20, 20))
    solver, _ = solver_for(scenario)
    feats, depth = measure(scenario, scenario.initial_state)
    result = solver.solve(feats, depth, scenario.initial_state[3])
    pred = result.prediction
    assert pred.d_features is None and pred.d_depth is None and pred.d_base_xy is None
    assert pred.gram_blocks is None
    assert pred.features.shape == (20, 4, 2) and pred.base_xy.shape == (20, 2)


# -- time budget ----------------------------------------------------------------------------

def step0(config='omega06'):
    """(scenario, solve() arguments at its initial state) of a configuration of Table 1."""
    scenario = load_scenario(resolve_config(config))
    state = np.array(scenario.initial_state, dtype=float)
    feats, depth = measure_features(scenario, state)
    seen = sense_obstacles(scenario.obstacles, scenario.sensor_range, state)
    return scenario, (feats, depth, state[3], seen)


def test_a_cold_start_cut_by_the_time_budget_goes_on_to_the_uninterrupted_plan():
    """A deadline already past: one SQP iteration per solve, at the level where the cold
    start stands (coarse levels first).  Solved again and again for the same measurement,
    it ends where one uninterrupted solve ends, having answered 'cold_start' until its
    plan was one for the full problem."""
    scenario, args = step0()
    reference = make_solver(scenario).solve(*args)
    assert reference.status == 'solved'
    solver = make_solver(scenario)
    statuses = []
    for _ in range(300):
        result = solver.solve(*args, deadline=0.0)
        assert result.iterations == 1       # counted at whichever level it ran
        statuses.append(result.status)
        if result.status == 'solved':
            break
    assert statuses[-1] == 'solved', statuses
    first_plan = statuses.index('time_budget')
    assert first_plan > 3 and set(statuses[:first_plan]) == {'cold_start'}
    # one iteration may stop short of the terminal constraint (its step met the tangent plane
    # with a slack); the next solve steers on from there
    assert 'time_budget' in statuses[first_plan:-1]
    assert set(statuses[first_plan:-1]) <= {'time_budget', 'terminal_infeasible'}
    assert result.terminal_feasible and result.obstacle_violation <= 1e-6   # as status solved says
    assert result.cost == pytest.approx(reference.cost, rel=1e-4)


def test_time_budget_setting_sets_the_deadline():
    scenario, args = step0()
    plain = make_solver(scenario).solve(*args)
    for budget, status in (('1000.0', plain.status), ('1.0e-9', 'cold_start')):
        sc = load_scenario(resolve_config('omega06'), [f'vpc.time_budget:={budget}'])
        result = make_solver(sc).solve(*args)
        assert result.status == status
        if budget == '1000.0':               # never reached: the same solve
            np.testing.assert_array_equal(result.sequence, plain.sequence)
            assert result.iterations == plain.iterations


@pytest.mark.parametrize('config', ('omega06', 'omega07', 'omega10'))
def test_one_iteration_per_step_still_converges_safely(config):
    """The real-time iteration extreme (time budget ~0): the robot stands while the cold
    start runs, then drives on plans refined by one SQP iteration per step.  Where a
    constraint binds (the occultation in Omega_6, the obstacles in Omega_10) an iterate may
    violate it: the guard refuses it (fallback or stop), so the measured features never
    leave the boundary and the clearance is kept."""
    scenario = load_scenario(resolve_config(config), ['vpc.time_budget:=1.0e-9'])
    run = run_closed_loop(scenario)
    assert run.converged
    modes = [r.result.mode for r in run.steps]
    first = modes.index('vpc')
    assert first > 0 and set(modes[:first]) == {'stop'}
    assert all('cold_start' in r.result.status for r in run.steps[:first])
    assert all(r.result.solver_status in ('time_budget', 'solved', 'terminal_infeasible')
               for r in run.steps[first:]), {r.result.status for r in run.steps[first:]}
    refused = [r.result for r in run.steps[first:] if r.result.mode != 'vpc']
    assert all(r.mode in ('fallback', 'stop') and r.reason.startswith('solver time_budget: predicts ')
               for r in refused), {r.status for r in refused}
    if scenario.settings.occultation_enabled:
        feats = np.array([measure_features(scenario, r.state)[0] for r in run.steps])
        assert np.all(feats >= np.asarray(scenario.settings.s_min) - 1e-6)
        assert np.all(feats <= np.asarray(scenario.settings.s_max) + 1e-6)
    xy = np.array([r.state[:2] for r in run.steps] + [run.final_state[:2]])
    circles = scenario.obstacles
    clearance = np.linalg.norm(xy[:, None] - circles[None, :, :2], axis=-1) - circles[None, :, 2] \
        - scenario.settings.robot_radius
    assert clearance.min() >= scenario.settings.safety_distance - 1e-6


def test_warm_start_follows_what_the_measurement_says():
    """After its own plan: shifted when the robot moved as planned (exact plant), unshifted
    when the message repeats; both when the plan was set from outside (the guard's fallback)."""
    scenario, args = step0()
    solver = make_solver(scenario)
    result = solver.solve(*args)
    plan = result.sequence
    shifted = np.vstack((plan[1:], plan[-1:])).reshape(-1)
    state = integrate(np.array(scenario.initial_state, float), [result.command], scenario.delta_t)[0]
    moved, _ = measure_features(scenario, state)
    (guess,) = solver.warm_start(moved)
    np.testing.assert_array_equal(guess, shifted)
    (guess,) = solver.warm_start(args[0])
    np.testing.assert_array_equal(guess, plan.reshape(-1))
    solver._previous = plan.copy()                      # the same values, set from outside
    assert len(solver.warm_start(moved)) == 2


# -- the tilt joint: four inputs ---------------------------------------------------------------

WALL = [5.0, -0.3, 2.0, 5.0, 0.3, 2.0, 5.0, 0.3, 2.4, 5.0, -0.3, 2.4]     # a landmark high on a wall


def wall_scenario(*overrides, goal_tilt=-0.5, n_p=20, n_c=10):
    """The default scene with the landmark 1.5-1.9 m above the camera and S* seen from a camera
    2 m from the wall, tilted up by 0.5 rad (conftest's rotation about y_c)."""
    landmark = np.array(WALL).reshape(-1, 3)
    goal = np.array([3.0, 0.0, 0.0])
    origin = np.array([goal[0], goal[1], 0.5])
    s_star = pinhole((landmark - origin) @ camera_axes(goal[2], goal_tilt), 400.0)[0]
    return load_scenario(None, [*horizons(n_p, n_c), f'landmark.points:={WALL}',
                                f'goal.camera_pose:={goal.tolist()}',
                                f'goal.desired_features:={s_star.reshape(-1).tolist()}',
                                'robot.initial_pose:=[0.0, -1.0, 0.0, 0.2]', *overrides])


@pytest.mark.parametrize('name', ('global', 'local'))
@pytest.mark.parametrize('tilt', (['robot.tilt_angle:=0.1'],
                                  ['robot.tilt_velocity_bounds:=[-0.1, 0.1]']))
def test_problem_with_a_tilt_equals_exact_simulation_and_finite_differences(name, tilt):
    scenario = wall_scenario(*tilt, f'vpc.prediction_model:={name}', 'vpc.local_model_substeps:=400',
                             n_p=8, n_c=4)
    n_u = scenario.n_inputs
    state = np.array(scenario.initial_state)
    feats, depth = measure(scenario, state)
    rng = np.random.default_rng(5)
    lo, hi = np.array(scenario.settings.bounds.lower), np.array(scenario.settings.bounds.upper)
    u = rng.uniform(lo, hi, (4, n_u))
    solver = make_solver(scenario)
    ev = solver.problem.evaluate(u, feats, depth, (state[3], state[4]), ())
    q = np.vstack((u, np.repeat(u[-1:], 4, axis=0)))
    states = integrate(state, q, scenario.delta_t)
    exact = np.array([pinhole(points_in_camera(s, scenario.mounting, scenario.landmark), 400.0)[0]
                      for s in states])
    err = exact - scenario.desired_features()
    tol = 1e-7 if name == 'global' else 2e-2 * np.sqrt(err.size)      # local: Euler, 400 sub-steps
    assert abs(np.sqrt(ev.cost) - np.linalg.norm(err)) < tol
    joints = (state[3], state[4])
    fd = central_difference(lambda uu: solver.problem.evaluate(uu, feats, depth, joints, (), False).residual,
                            u, 1e-6)
    assert_jacobian_close(ev.d_residual, fd.reshape(ev.d_residual.shape), 4 * n_u, 1e-5, name)


def test_solver_respects_the_tilt_velocity_bounds():
    """Reaching S* needs the camera turned up: omega_t runs at its (asymmetric) lower bound."""
    scenario = wall_scenario('robot.tilt_velocity_bounds:=[-0.04, 0.1]',
                             'vpc.terminal_constraint.enabled:=true')
    state = np.array(scenario.initial_state)
    solver = make_solver(scenario)
    lo, hi = np.array(scenario.settings.bounds.lower), np.array(scenario.settings.bounds.upper)
    assert lo.size == 4
    for _ in range(3):
        feats, depth = measure(scenario, state)
        result = solver.solve(feats, depth, (state[3], state[4]), ())
        assert result.sequence.shape == (scenario.settings.control_horizon, 4)
        assert np.all(result.sequence >= lo) and np.all(result.sequence <= hi), result.sequence
        np.testing.assert_array_equal(result.command, result.sequence[0])
        assert result.sequence[:, 3].min() == lo[3]          # the bound is active, and held exactly
        assert result.command[3] == lo[3]                    # turning up as fast as allowed
        state = integrate(state, [result.command], scenario.delta_t)[0]
    assert state[4] == pytest.approx(3 * scenario.delta_t * lo[3], abs=1e-12)


def test_warm_start_shift_by_whole_steps():
    scenario, args = step0()
    solver = make_solver(scenario)
    solver.solve(*args)
    plan = solver._previous.copy()
    assert [g.tolist() for g in solver.warm_start(args[0], shift=0)] == [plan.reshape(-1).tolist()]
    two = solver.warm_start(None, shift=2)
    np.testing.assert_array_equal(two[0], np.vstack((plan[2:], plan[-1:], plan[-1:])).reshape(-1))
    np.testing.assert_array_equal(two[1], plan.reshape(-1))


def test_a_landmark_high_on_a_wall_needs_the_tilt():
    """Omega_7 with the landmark 1.5-1.9 m above the camera and S* seen 2 m from the wall with the
    camera turned up by 0.5 rad: a fixed horizontal camera never meets the terminal constraint
    nor converges; with omega_t in [-0.1, 0.1] the loop converges, turning the camera up."""
    landmark = np.array(WALL).reshape(-1, 3)
    s_star = pinhole((landmark - [3.0, 0.0, 0.5]) @ camera_axes(0.0, -0.5), 400.0)[0]
    common = [f'landmark.points:={WALL}', 'goal.camera_pose:=[3.0, 0.0, 0.0]',
              f'goal.desired_features:={s_star.reshape(-1).tolist()}']
    fixed = run_closed_loop(load_scenario(resolve_config('omega07'), common), max_steps=120)
    assert not fixed.converged
    assert not any(rec.result.terminal_feasible for rec in fixed.steps)
    assert min(rec.feature_error for rec in fixed.steps) > 30.0
    scenario = load_scenario(resolve_config('omega07'), [*common, 'robot.tilt_velocity_bounds:=[-0.1, 0.1]'])
    run = run_closed_loop(scenario, max_steps=120)
    assert run.converged and len(run.steps) < 120
    assert all(rec.result.mode == 'vpc' and rec.result.command.shape == (4,) for rec in run.steps)
    assert run.final_state[4] == pytest.approx(-0.5, abs=0.02)
    s_min, s_max = scenario.intrinsics.image_bounds()
    assert all(np.all((rec.features >= s_min) & (rec.features <= s_max)) for rec in run.steps)
    # the plant is exact: the recorded tilt follows the applied omega_t
    tilts = np.array([rec.state[4] for rec in run.steps] + [run.final_state[4]])
    applied = [rec.result.command[3] * scenario.delta_t for rec in run.steps]
    np.testing.assert_allclose(np.diff(tilts), applied, atol=1e-12)
