"""The solver's pieces: the assembled sub-problem, the options, the trust-region update, is_cold."""

import ast
import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import bounds_only_step
from vpc_ros.core.closed_loop import (joints_of, make_controller, make_solver, measure_features,
                                      sense_obstacles)
from vpc_ros.core.kinematics import step
from vpc_ros.core.safety import PLANNING_MARGIN, PLANNING_MARGIN_PX
from vpc_ros.core.scenario import load_scenario
from vpc_ros.core.solver import SubProblem, VPCSolver
from vpc_ros.core.sqp_options import SQPOptions
from vpc_ros.tools.run import resolve_config

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'benchmarks'))


def step0(config):
    """(scenario, solver, solve() arguments at the initial state) of a configuration of Table 1."""
    scenario = load_scenario(resolve_config(config))
    state = np.array(scenario.initial_state, dtype=float)
    feats, depth = measure_features(scenario, state)
    seen = sense_obstacles(scenario.obstacles, scenario.sensor_range, state)
    return scenario, make_solver(scenario), (feats, depth, state[3], seen)


def qp_memory(solver):
    """What one QP hands the next, as comparable copies."""
    return (solver._freed.copy(), {k: v.copy() for k, v in solver._working.items()},
            solver._terminal_multiplier, solver._last_qp, solver._box_steps)


@pytest.mark.parametrize('model', ('global', 'closed_form'))
def test_the_sub_problem_returns_the_bounds_only_step_and_leaves_the_solver_alone(model):
    """Omega_3 (no constraint but the input bounds): SubProblem.solve() returns the minimiser of
    the damped Gauss-Newton model over the bounds and the trust region (DAQP on the QP formed
    here by hand), reports the inputs it freed, and changes nothing in the solver."""
    scenario = load_scenario(resolve_config('omega03'), [f'vpc.prediction_model:={model}'])
    solver = make_solver(scenario)
    state = np.array(scenario.initial_state, dtype=float)
    feats, depth = measure_features(scenario, state)
    lb, ub = solver._lb, solver._ub
    u = lb + (ub - lb) * np.random.default_rng(3).uniform(0.0, 1.0, lb.size)
    u[::5] = ub[::5]                                   # some inputs at their upper bound
    ev = solver.problem.evaluate(u, feats, depth, state[3], np.zeros((0, 3)))
    damping, radius = 1e-2, 0.3
    before = qp_memory(solver)
    found = SubProblem(solver, u, ev, 10.0, damping, radius, elastic=False).solve()
    after = qp_memory(solver)
    np.testing.assert_array_equal(before[0], after[0])
    assert before[1].keys() == after[1].keys() and before[2:] == after[2:]
    n_p = scenario.settings.prediction_horizon
    x = bounds_only_step(ev, u, lb, ub, damping, radius, n_p)
    jac = ev.d_residual
    gauss_newton, grad = 2.0 / n_p * (jac.T @ jac), 2.0 / n_p * (jac.T @ ev.residual)
    np.testing.assert_allclose(found.step, x, rtol=0, atol=1e-8 * (1.0 + np.abs(x).max()))
    at_bound = (u >= ub) | (u <= lb)
    np.testing.assert_array_equal(found.freed, at_bound & (np.abs(found.step) > 1e-12 * (ub - lb)))
    assert found.slack == 0.0 and found.terminal_multiplier == 0.0      # no terminal constraint
    # predicted decrease of the Gauss-Newton model (undamped): -(g'd + 1/2 d'Hd), no violation
    assert found.decrease == pytest.approx(-(grad @ x + 0.5 * x @ gauss_newton @ x), rel=1e-6)


def test_qp_keeps_what_the_sub_problem_hands_the_next_qp():
    """VPCSolver._qp returns the sub-problem's step and keeps its freed inputs, working set,
    terminal multiplier and reusable QP (Omega_7: terminal cut and obstacle rows)."""
    _, solver, args = step0('omega07')
    solver.solve(*args)                                # a warm start with constraints active
    u = solver._previous.reshape(-1)
    ev = solver.problem.evaluate(u, *args[:3], solver._relevant(args[3]))
    found = SubProblem(solver, u, ev, 10.0, 1e-3, 1.0, elastic=False).solve(solver._last_qp)
    d, decrease, slack = solver._qp(u, ev, 10.0, 1e-3, 1.0, elastic=False)
    np.testing.assert_array_equal(d, found.step)
    assert (decrease, slack) == (found.decrease, found.slack)
    np.testing.assert_array_equal(solver._freed, found.freed)
    for name, rows in found.working.items():
        np.testing.assert_array_equal(solver._working[name], rows)
    assert solver._terminal_multiplier == found.terminal_multiplier
    assert (solver._last_qp is None) == (found.reusable is None)


def test_options_are_frozen_and_reach_every_cold_start_level():
    """SQPOptions is immutable; a solver passes its options to its coarse levels, whose sizes
    follow ceil(m / coarse_factor) (40 free inputs, factor 2: 20, 10, 5, 3, 2)."""
    options = SQPOptions(coarse_factor=2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.coarse_factor = 3
    scenario = load_scenario(None, ['vpc.prediction_horizon:=40', 'vpc.control_horizon:=40',
                                    'vpc.terminal_constraint.enabled:=true'])
    base = make_solver(scenario)
    solver = VPCSolver(base.problem.model, base.settings, scenario.desired_features(), options=options)
    level, sizes = solver, []
    while level._coarse is not None:
        assert level._coarse.options is options
        level = level._coarse
        sizes.append(level.problem.n_free)
    assert sizes == [20, 10, 5, 3, 2]
    assert make_solver(scenario).options == SQPOptions()          # the default instance


@pytest.mark.parametrize('ratio, size, expected', [
    (0.1, 0.2, (1e-1, 0.05)),       # poor: damping x10, radius a quarter of the step
    (-np.inf, 0.4, (1e-1, 0.1)),    # no decrease predicted: poor
    (0.5, 0.2, (1e-2, 0.5)),        # neither: unchanged
    (0.9, 0.2, (1e-2 / 3.0, 0.5)),  # good, inside the region: damping / 3, radius kept
    (0.9, 0.5, (1e-2 / 3.0, 1.0)),  # good, reaching the region (>= 0.99 of it): doubled
])
def test_trust_region_update_by_hand(ratio, size, expected):
    """_trust_region: the damping and radius after a step, against the rule written out."""
    _, solver, _ = step0('omega03')
    assert solver._trust_region(ratio, size, 1e-2, 0.5) == pytest.approx(expected, rel=1e-15)
    assert solver._trust_region(0.9, 0.1, 1e-6, 0.5)[0] == 1e-6    # never below min_damping


def test_is_cold_until_a_plan_and_after_reset():
    """is_cold: True before the first solve and after reset(), False with a plan (solve_from too)."""
    _, solver, args = step0('omega03')
    assert solver.is_cold
    solver.solve(*args)
    assert not solver.is_cold
    solver.reset()
    assert solver.is_cold
    solver.solve_from(solver.hold_plan(), *args)
    assert not solver.is_cold


def test_no_function_of_the_solver_is_longer_than_80_lines():
    """core/solver.py and core/sqp_options.py: every function at most 80 lines (an ast walk)."""
    for name in ('solver.py', 'sqp_options.py'):
        tree = ast.parse((ROOT / 'vpc_ros' / 'core' / name).read_text())
        long = [(f.name, f.end_lineno - f.lineno + 1) for f in ast.walk(tree)
                if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) and f.end_lineno - f.lineno >= 80]
        assert long == [], (name, long)


def test_most_violated_rows_by_hand():
    from vpc_ros.core.solver import _most_violated
    low = np.zeros(6)
    lin = np.array([-1.0, -3.0, 0.5, -2.0, -0.1, -5.0])     # violations 1, 3, -, 2, 0.1, 5
    new = lin < low
    _most_violated(new, lin, low, None, 2)
    assert np.flatnonzero(new).tolist() == [1, 5]
    up = np.full(6, 1.0)
    lin = np.array([4.0, -0.5, 0.0, 3.0, 0.2, -2.5])        # beyond up by 3, 2; below low by 0.5, 2.5
    new = (lin < low) | (lin > up)
    _most_violated(new, lin, low, up, 3)
    assert np.flatnonzero(new).tolist() == [0, 3, 5]
    few = np.array([True, False, True, False, False, False])
    _most_violated(few, lin, low, up, 3)                     # fewer than the count: all kept
    assert np.flatnonzero(few).tolist() == [0, 2]


def test_rows_added_a_few_per_round_give_the_same_solve(monkeypatch):
    """Constraint generation adds every violated row in the end, a few per round or all at
    once: the same sub-problems, so the same SQP iterates (20 circles round Omega_7's path)."""
    from vpc_ros.core import solver as solver_module

    circles = [2.0, 0.3, 0.25, 2.4, -0.6, 0.2] + [float(v) for i in range(18)
                                                   for v in (1.0 + 0.35 * i, (-1) ** i * 0.9, 0.15)]
    scenario = load_scenario(resolve_config('omega07'), [f'obstacles.circles:={circles}'])
    state = np.array(scenario.initial_state, dtype=float)
    feats, depth = measure_features(scenario, state)
    args = (feats, depth, state[3], sense_obstacles(scenario.obstacles, scenario.sensor_range, state))
    base = make_solver(scenario)
    every, few = (VPCSolver(base.problem.model, base.settings, scenario.desired_features(),
                            options=SQPOptions(rows_per_round=count)) for count in (10 ** 9, 2))
    violated = []
    cap = solver_module._most_violated

    def counting(new, lin, low, up, count):
        violated.append((int(new.sum()), count))
        cap(new, lin, low, up, count)
    monkeypatch.setattr(solver_module, '_most_violated', counting)
    a = every.solve(*args)
    violated.clear()
    b = few.solve(*args)
    assert max(n for n, _ in violated) > 2                       # the cap was reached: rounds
    assert a.iterations == b.iterations and a.status == b.status
    np.testing.assert_allclose(b.sequence, a.sequence, rtol=0, atol=1e-7)


def test_met_tolerances_are_inside_the_guards_planning_margins():
    """A plan met to met_tols against the tightened settings meets the true ones (safety.py)."""
    opt = SQPOptions()
    assert opt.met_tols == (opt.met_tol_px, opt.met_tol_px, opt.met_tol, opt.met_tol)
    assert opt.met_tol_px < PLANNING_MARGIN_PX and opt.met_tol < PLANNING_MARGIN


def test_measured_corners_end_a_warm_solve_after_two_qps():
    """Omega_6 on the marker front-end (corners and PnP depths measured to about 0.1 px and 1 %):
    the occultation constraint is active near the image border, and the plan meets it to
    met_tol_px in the second QP of a warm solve; with 1e-6 px a third QP polished it (median 3).
    Every plan passes the guard's check of the true constraints."""
    import real_sensors_study

    scenario = load_scenario(resolve_config('omega06'))
    sensors = real_sensors_study.Sensors(scenario, 'marker', 'marker_pose', 'ground_truth')
    controller = make_controller(scenario)
    state = np.array(scenario.initial_state, dtype=float)
    iterations, modes = [], []
    for _ in range(50):
        features, depths, seen = sensors.measure(state)
        assert features is not None
        result = controller.solve(features, depths, joints_of(scenario, *state[3:5]), seen)
        iterations.append(result.iterations)
        modes.append(result.mode)
        state = step(state, result.command, scenario.delta_t)
    assert set(modes) == {'vpc'}, modes
    assert np.median(iterations[20:]) <= 2, iterations
