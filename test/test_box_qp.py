"""box_qp, the bound-constrained sub-problem in O(Nc), against DAQP on the dense Hessian (3 or 4 inputs)."""

import daqp
import numpy as np
import pytest

from vpc_ros.core.box_qp import box_qp
from vpc_ros.core.closed_loop import make_solver, measure_features
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.run import resolve_config


TILTS = {'pan': [], 'tilt_fixed': ['robot.tilt_angle:=0.15'],                  # n_u = 3
         'tilt_input': ['robot.tilt_velocity_bounds:=[-0.1, 0.1]']}              # n_u = 4


def gauss_newton(n_p, n_c, seed, tilt='pan', tau=0.0):
    """(J'J, its gram_blocks, g, 2/Np) of the global model at random inputs of the Omega_3 scene.

    ``tilt``: the pan-only camera, a fixed tilt (n_u = 3) or omega_t as a 4th input (TILTS);
    ``tau``: vpc.cost_time_constant (0: the paper's cost (6); else J'WJ, the weighted cost's).
    """
    sc = load_scenario(resolve_config('omega03'), [f'vpc.prediction_horizon:={n_p}',
                                                   f'vpc.control_horizon:={n_c}', *TILTS[tilt],
                                                   f'vpc.cost_time_constant:={float(tau)!r}'])
    solver = make_solver(sc)
    rng = np.random.default_rng(seed)
    state = np.array(sc.initial_state, dtype=float)
    feats, depth = measure_features(sc, state)
    joints = state[3] if tilt == 'pan' else (state[3], state[4])
    ev = solver.problem.evaluate(rng.uniform(solver._lb, solver._ub), feats, depth, joints,
                                 np.zeros((0, 3)))
    scale = 2.0 / n_p
    assert ev.prediction.gram_blocks[2].shape[1] == solver.problem.n_u
    return (ev.prediction.feature_gram(), ev.prediction.gram_blocks,
            scale * (ev.d_residual.T @ ev.residual), scale)


def daqp_solution(hess, grad, lo, hi):
    """The minimiser of g'd + 1/2 d'Hd over lo <= d <= hi: DAQP's active set, the free components
    then solved exactly (LAPACK) -- DAQP's own iterate can be 1e-8 off on the Hessians of long
    horizons (condition numbers of 1e8), where box_qp's KKT residual is far smaller."""
    n = grad.size
    x, _, flag, info = daqp.solve(hess, grad, np.zeros((0, n)), hi, lo, np.zeros(n, dtype=np.int32))
    assert flag == 1
    active = np.asarray(info['lam']) != 0.0
    y = np.where(active, np.where(x - lo < hi - x, lo, hi), 0.0)
    free = ~active
    rhs = -(grad[free] + hess[np.ix_(free, active)] @ y[active])
    y[free] = np.linalg.solve(hess[np.ix_(free, free)], rhs)
    np.testing.assert_allclose(y, x, rtol=0, atol=1e-6 * (1.0 + np.abs(x).max()))   # the same point
    return y


def random_box(rng, n, held_fraction):
    """lo <= 0 <= hi, some components on a bound (held at the start), some fixed (lo = hi = 0)."""
    lo, hi = -rng.uniform(0.0, 0.3, n), rng.uniform(0.0, 0.3, n)
    held = rng.random(n) < held_fraction
    upper = rng.random(n) < 0.5
    lo[held & ~upper], hi[held & upper] = 0.0, 0.0
    fixed = rng.random(n) < 0.05
    lo[fixed], hi[fixed] = 0.0, 0.0
    return lo, hi, ~held


@pytest.mark.parametrize('n_p, n_c', ((12, 12), (20, 7), (40, 40), (6, 1)))
@pytest.mark.parametrize('held_fraction', (0.0, 0.3))
@pytest.mark.parametrize('seed', range(3))
@pytest.mark.parametrize('tilt', TILTS)
@pytest.mark.parametrize('tau', (0.0, 1.0))
def test_box_qp_is_the_bound_constrained_minimiser(n_p, n_c, held_fraction, seed, tilt, tau):
    """Over real Gauss-Newton Hessians (Nc = Np, move-blocked, one input; pan-only, fixed
    tilt and omega_t: 3 or 4 inputs per free input; the paper's cost and the cost weighted
    over the horizon) with a damping from tiny to large, box_qp returns DAQP's solution of
    the dense QP (and its curvature term d'(s G)d), meets the bounds exactly and the KKT
    conditions (free components: zero gradient; held: multiplier of the right sign); fixed
    components stay 0.  The weighted Hessians have near-flat directions (curvature 0.06 where
    the gradient reaches 1e5): there the solver's multiplier tolerance, 1e-9 of the largest
    gradient, lets a held bound's multiplier be 6e-5 off its sign and the minimiser move 1e-3
    for a cost 1e-12 lower, so box_qp is checked there with a tolerance of 1e-11."""
    gram, blocks, grad, scale = gauss_newton(n_p, n_c, seed, tilt, tau)
    n = grad.size
    rng = np.random.default_rng(seed)
    for relative_damping in (1e-6, 1e-2, 1.0):
        damping = relative_damping * (1.0 + scale * np.trace(gram) / n)
        lo, hi, free = random_box(rng, n, held_fraction)
        tol = (1e-11 if tau else 1e-9) * (1.0 + np.abs(grad).max())
        d, solved, quadratic = box_qp(*blocks, scale, damping, grad, lo, hi, free, tol, 10 * n)
        assert solved
        hess = scale * gram + damping * np.eye(n)
        x = daqp_solution(hess, grad, lo, hi)
        np.testing.assert_allclose(d, x, rtol=0, atol=1e-8 * (1.0 + np.abs(x).max()))
        assert np.isclose(quadratic, scale * d @ gram @ d, rtol=1e-9, atol=1e-12)
        assert np.all(d >= lo) and np.all(d <= hi)
        fixed = (lo == 0.0) & (hi == 0.0)
        assert np.all(d[fixed] == 0.0)
        slope = hess @ d + grad
        inside = (d > lo) & (d < hi)
        assert np.abs(slope[inside]).max(initial=0.0) <= 1e-6 * (1.0 + np.abs(grad).max())
        assert np.all(slope[(d == hi) & ~fixed] <= 10 * tol)
        assert np.all(slope[(d == lo) & ~fixed] >= -10 * tol)


@pytest.mark.parametrize('tilt', TILTS)
def test_box_qp_reports_when_it_needs_more_changes_than_allowed(tilt):
    """A problem whose solution holds several bounds the start does not: solved only once
    enough changes of the held set are allowed, and then exactly DAQP's."""
    gram, blocks, grad, scale = gauss_newton(12, 12, 0, tilt)
    n = grad.size
    damping = 1e-3 * (1.0 + scale * np.trace(gram) / n)
    lo, hi, free = -np.full(n, 1e-3), np.full(n, 1e-3), np.ones(n, dtype=bool)   # a tight box
    args = (*blocks, scale, damping, grad, lo, hi, free, 1e-9 * (1.0 + np.abs(grad).max()))
    d, solved, _ = box_qp(*args, 10 * n)
    assert solved
    active = int(np.sum((d == lo) | (d == hi)))
    assert active >= 3
    assert not box_qp(*args, 0)[1] and not box_qp(*args, active - 1)[1]
    hess = scale * gram + damping * np.eye(n)
    x, _, flag, _ = daqp.solve(hess, grad, np.zeros((0, n)), hi, lo, np.zeros(n, dtype=np.int32))
    np.testing.assert_allclose(d, x, rtol=0, atol=1e-9)


@pytest.mark.parametrize('tilt', TILTS)
def test_box_qp_rejects_a_hessian_that_is_not_positive_definite(tilt):
    """A Hessian that is not positive definite (zero diagonal blocks, no damping) is an error,
    not a wrong step."""
    gram, blocks, grad, scale = gauss_newton(12, 12, 1, tilt)
    n = grad.size
    b_gen, w_gen, diag = blocks
    with pytest.raises(np.linalg.LinAlgError):
        box_qp(b_gen, w_gen, np.zeros_like(diag), scale, 0.0, grad, -np.ones(n), np.ones(n),
               np.ones(n, dtype=bool), 1e-9, 10)
