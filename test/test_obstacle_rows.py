"""Many obstacles: the reach pruning is safe, the lazily formed rows are the dense Jacobian, and the
solver plans the same with and without the pruning."""

import numpy as np
import pytest

import vpc_ros.core.solver as solver_module
from vpc_ros.core.closed_loop import make_controller, make_solver, measure_features, sense_obstacles
from vpc_ros.core.kinematics import step
from vpc_ros.core.obstacle_rows import REACH_MARGIN, ClearanceRows, clearances, within_reach
from vpc_ros.core.problem import InputBounds, VPCSettings
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.run import resolve_config

SUBSTEPS = 200          # Euler substeps per sampling period of the independent base simulation


def base_paths(q, delta_t):
    """O_r (plans, Np, 2) after each period for inputs q (plans, Np, 2) [v, omega_r], from the origin
    heading 0, by fine Euler integration of x' = v cos(theta), y' = v sin(theta), theta' = omega_r."""
    h = delta_t / SUBSTEPS
    x = np.zeros(q.shape[0])
    y, theta = np.zeros_like(x), np.zeros_like(x)
    out = np.zeros(q.shape[:2] + (2,))
    for k in range(q.shape[1]):
        v, w = q[:, k, 0], q[:, k, 1]
        for _ in range(SUBSTEPS):        # midpoint heading: second order, error ~1e-6 m here
            mid = theta + 0.5 * h * w
            x, y, theta = x + h * v * np.cos(mid), y + h * v * np.sin(mid), theta + h * w
        out[:, k] = np.column_stack((x, y))
    return out


def pursuit_plans(targets, bounds, n_p, delta_t):
    """Plans (No, Np, 2) at full speed turning as fast as allowed towards each target (driving
    backwards, facing away, when v < 0 is allowed and faster): the plans that come nearest a point,
    the adversary of the pruning."""
    (v_lo, w_lo), (v_hi, w_hi) = bounds.lower[:2], bounds.upper[:2]
    plans = []
    for v, facing in ((v_hi, 0.0), (v_lo, np.pi)):
        if v == 0.0:
            continue
        pos, theta = np.zeros((len(targets), 2)), np.zeros(len(targets))
        q = np.zeros((len(targets), n_p, 2))
        for k in range(n_p):
            bearing = np.arctan2(targets[:, 1] - pos[:, 1], targets[:, 0] - pos[:, 0]) + facing
            w = np.clip(((bearing - theta + np.pi) % (2 * np.pi) - np.pi) / delta_t, w_lo, w_hi)
            q[:, k] = np.column_stack((np.full(len(w), v), w))
            mid = theta + 0.5 * w * delta_t
            pos = pos + v * delta_t * np.column_stack((np.cos(mid), np.sin(mid)))
            theta = theta + w * delta_t
        plans.append(q)
    return plans


@pytest.mark.parametrize('bounds', [InputBounds(), InputBounds((0.0, -0.3, -0.1), (0.4, 0.05, 0.1)),
                                    InputBounds((-0.2, -0.1, -0.1), (0.3, 0.1, 0.1))])
def test_a_pruned_circle_keeps_its_margin_for_every_plan(bounds):
    """Every circle within_reach drops keeps at least REACH_MARGIN of clearance at every step of
    random, bang-bang and pursuit plans inside the bounds (independent fine integration); the
    bound is not loose: circles dropped lie beyond the farthest point those plans reach."""
    rng = np.random.default_rng(4)
    n_p, delta_t = 30, 0.5
    settings = VPCSettings(prediction_horizon=n_p, control_horizon=n_p, bounds=bounds)
    circles = np.column_stack((rng.uniform(-8, 8, 400), rng.uniform(-8, 8, 400), rng.uniform(0.05, 0.3, 400)))
    keep = within_reach(circles, settings, delta_t)
    assert 0 < keep.sum() < len(circles)
    lo, hi = np.asarray(bounds.lower[:2]), np.asarray(bounds.upper[:2])
    plans = [lo + (hi - lo) * rng.uniform(size=(300, n_p, 2)),
             np.where(rng.uniform(size=(300, n_p, 2)) < 0.5, lo, hi),
             np.repeat(np.where(rng.uniform(size=(300, 1, 2)) < 0.5, lo, hi), n_p, axis=1),
             *pursuit_plans(circles[~keep, :2], bounds, n_p, delta_t)]
    delta_s = settings.safety_distance + settings.robot_radius + circles[~keep, 2]
    for i, q in enumerate(plans):
        xy = base_paths(q, delta_t)
        if i < 3:                                       # every plan against every pruned circle
            dist = np.linalg.norm(xy[:, :, None, :] - circles[None, None, ~keep, :2], axis=-1)
            least = (dist - delta_s).min()
        else:                                           # each circle's own pursuit
            least = (np.linalg.norm(xy - circles[~keep, None, :2], axis=-1).min(axis=1) - delta_s).min()
        assert least >= REACH_MARGIN - 1e-6, i


def test_the_reach_bound_by_hand():
    """Omega_7's bounds (v <= 0.4 m/s, |omega_r| <= 0.1 rad/s), T_s = 0.5 s, Np = 60: straight ahead
    O_r reaches 12 m; straight behind, only the steps whose heading can exceed 90 deg count
    ((k + 1/2) 0.05 rad > pi/2 from k = 31): 0.2 m x sum -cos((k + 1/2) 0.05) = 3.44 m (the table
    of Reach bounds each 0.25 deg cell: at most 0.02 m more)."""
    settings = VPCSettings(prediction_horizon=60, control_horizon=60)
    delta_s = settings.safety_distance + settings.robot_radius + 0.1
    behind = 0.2 * -np.cos((np.arange(31, 60) + 0.5) * 0.05).sum()
    assert behind == pytest.approx(3.44, abs=0.01)
    for reach, where, cell in ((12.0, np.array([1.0, 0.0]), 1e-6), (behind, np.array([-1.0, 0.0]), 0.02)):
        edge = reach + delta_s + REACH_MARGIN      # behind: the table's 0.25 deg cells widen it
        near, far = np.append((edge - 1e-6) * where, 0.1), np.append((edge + cell) * where, 0.1)
        assert within_reach(np.array([near, far]), settings, 0.5).tolist() == [True, False]
    assert not within_reach(np.zeros((0, 3)), settings, 0.5).size


def test_the_rows_are_the_dense_jacobian():
    """ClearanceRows: rows @ d and rows[mask] equal the dense (No Np, n) Jacobian's."""
    rng = np.random.default_rng(1)
    angle = rng.uniform(-np.pi, np.pi, (7, 5))
    d_xy = rng.normal(size=(5, 2, 12))
    rows = ClearanceRows(np.cos(angle), np.sin(angle), d_xy)
    dense = np.cos(angle)[..., None] * d_xy[None, :, 0] + np.sin(angle)[..., None] * d_xy[None, :, 1]
    np.testing.assert_array_equal(rows.dense(), dense)
    assert rows.shape == (35, 12) and len(rows) == 35
    np.testing.assert_array_equal(np.asarray(rows), dense.reshape(35, 12))
    d = rng.normal(size=12)
    np.testing.assert_allclose(rows @ d, dense.reshape(35, 12) @ d, rtol=1e-12, atol=1e-12)
    mask = rng.uniform(size=35) < 0.3
    np.testing.assert_array_equal(rows[mask], dense.reshape(35, 12)[mask])
    np.testing.assert_array_equal(rows[np.flatnonzero(mask)], dense.reshape(35, 12)[mask])


def cluttered(seed, count):
    """Omega_7 with ``count`` more random circles, near the path and far, none on the start."""
    rng = np.random.default_rng(seed)
    circles = [1.7, -0.8, 0.3, 2.4, -0.8, 0.3]
    while len(circles) < 6 + 3 * count:
        x, y, r = rng.uniform(-12, 16), rng.uniform(-12, 9), rng.uniform(0.05, 0.2)
        if np.hypot(x, y + 1.5) > r + 0.8 and np.hypot(x - 4.0, y) > r + 0.8:
            circles += [round(x, 3), round(y, 3), round(r, 3)]
    return load_scenario(resolve_config('omega07'), [f'obstacles.circles:={circles}'])


@pytest.mark.parametrize('seed', (0, 1, 2))
def test_the_pruned_and_unpruned_solvers_plan_the_same(seed, monkeypatch):
    """Closed loops of the solver on random scenes of 40 more circles (some pruned, some near the
    path): at every step the plan equals the one solved with every circle kept, and the same
    steps' constraint values of the circles kept are those of the full problem."""
    scenario = cluttered(seed, 40)
    pruned, full = make_solver(scenario), make_solver(scenario)
    state = np.array(scenario.initial_state, dtype=float)
    counts = []
    for _ in range(6):
        features, depth = measure_features(scenario, state)
        seen = sense_obstacles(scenario.obstacles, scenario.sensor_range, state)
        a = pruned.solve(features, depth, state[3], seen)
        with monkeypatch.context() as m:
            m.setattr(solver_module, 'within_reach', lambda obstacles, *_: np.ones(len(obstacles), bool))
            b = full.solve(features, depth, state[3], seen)
        np.testing.assert_allclose(a.sequence, b.sequence, rtol=0, atol=1e-9)
        assert a.status == b.status and a.iterations == b.iterations
        keep = within_reach(seen, scenario.settings, scenario.delta_t)
        counts.append(int(keep.sum()))
        args = (features, depth, state[3])
        ev_all = full.problem.evaluate(a.sequence, *args, seen, derivatives=False)
        ev_kept = pruned.problem.evaluate(a.sequence, *args, seen[keep], derivatives=False)
        np.testing.assert_array_equal(ev_kept.clearance, ev_all.clearance[keep])
        assert ev_all.clearance[~keep].min() >= REACH_MARGIN
        state = step(state, a.command, scenario.delta_t)
    assert 2 < min(counts) and max(counts) < 42


def test_the_guard_checks_every_circle():
    """The guarded controller's margins cover every sensed circle, pruned ones included."""
    scenario = cluttered(3, 40)
    controller = make_controller(scenario)
    state = np.array(scenario.initial_state, dtype=float)
    features, depth = measure_features(scenario, state)
    seen = sense_obstacles(scenario.obstacles, scenario.sensor_range, state)
    result = controller.solve(features, depth, state[3], seen)
    assert result.mode == 'vpc'
    assert controller.margins(result.prediction, seen)['obstacle'].shape == (len(seen), 60)
    assert not within_reach(seen, scenario.settings, scenario.delta_t).all()


def test_the_compiled_clearances_equal_numpys_to_the_bit(monkeypatch):
    """clearances() and ClearanceRows @ d give the same bits through the compiled pass (many
    pairs) as through numpy, and the clearance is the distance to the centre less delta_s."""
    import vpc_ros.core.obstacle_rows as obstacle_rows
    rng = np.random.default_rng(2)
    xy = rng.normal(size=(60, 2))
    circles = np.column_stack((rng.normal(size=(90, 2)), rng.uniform(0.1, 0.3, 90)))
    delta_s = 0.35 + circles[:, 2]
    d_xy, d = rng.normal(size=(60, 2, 30)), rng.normal(size=30)
    results = []
    for threshold in (1, 10**9):                       # compiled, then numpy
        monkeypatch.setattr(obstacle_rows, 'COMPILED_FROM', threshold)
        clearance, ux, uy = clearances(xy, circles, delta_s, units=True)
        rows = ClearanceRows(ux, uy, d_xy)
        results.append((clearance, ux, uy, rows @ d, clearances(xy, circles, delta_s)[0]))
    for compiled, numpy_ in zip(*results):
        np.testing.assert_array_equal(compiled, numpy_)
    exact = np.linalg.norm(xy[None] - circles[:, None, :2], axis=-1) - delta_s[:, None]
    np.testing.assert_allclose(results[0][0], exact, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.hypot(results[0][1], results[0][2]), 1.0, rtol=0, atol=1e-15)
