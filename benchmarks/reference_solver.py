"""Finite-difference SLSQP reference: the same VPC problem solved the textbook way.

SciPy's SLSQP (the algorithm the paper used through NLopt) with gradients of
the cost and of every constraint by forward finite differences of the same
prediction model, the same constraints (input bounds, terminal (8),
occultation (9), obstacles (10), points in front of the camera) and the same
warm start (previous plan shifted, zero at the first step).  It exists only to
be measured against; it is not used by the package.
"""

import time

import numpy as np
from scipy.optimize import minimize

from vpc_ros.core.problem import VPCProblem, expand_controls
from vpc_ros.core.solver import VPCResult, violations


class FiniteDifferenceSLSQP:
    """Drop-in for VPCSolver.solve, with scipy.optimize.minimize(method='SLSQP')."""

    def __init__(self, model, settings, desired_features, max_iterations=100):
        self.problem = VPCProblem(model, settings, desired_features)
        self.settings = settings
        self.max_iterations = max_iterations
        self._bounds = list(zip(np.tile(settings.bounds.lower, settings.control_horizon),
                                np.tile(settings.bounds.upper, settings.control_horizon)))
        self._previous = None

    def _constraints(self, ev):
        """Every constraint as g(u) >= 0 (SciPy's convention), one vector."""
        st = self.settings
        parts = [ev.depth_margin.reshape(-1)]
        if st.terminal_enabled:
            parts.append([st.terminal_threshold - ev.terminal_error])
        if st.occultation_enabled:
            parts += [ev.lower_margin.reshape(-1), ev.upper_margin.reshape(-1)]
        if st.obstacle_enabled and ev.clearance.size:
            parts.append(ev.clearance.reshape(-1))
        return np.concatenate([np.asarray(p, dtype=float) for p in parts])

    def solve(self, features, depth, theta_p, obstacles=()):
        """Same contract as VPCSolver.solve."""
        start = time.perf_counter()
        st = self.settings
        n_c, n_p = st.control_horizon, st.prediction_horizon
        lo, hi = np.array(self._bounds).T
        if self._previous is None:
            u0 = np.zeros(3 * n_c)
        else:
            u0 = np.vstack((self._previous[1:], self._previous[-1:])).reshape(-1)
        u0 = np.clip(u0, lo, hi)
        args = (features, depth, theta_p, np.asarray(obstacles, dtype=float).reshape(-1, 3))
        cache = {}

        def evaluate(u):
            key = u.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = self.problem.evaluate(u, *args, derivatives=False)
            return cache[key]

        res = minimize(lambda u: evaluate(u).cost / n_p, u0, method='SLSQP', bounds=self._bounds,
                       constraints=[{'type': 'ineq', 'fun': lambda u: self._constraints(evaluate(u))}],
                       options={'maxiter': self.max_iterations, 'ftol': 1e-8})
        u = np.clip(res.x, lo, hi)
        self._previous = u.reshape(n_c, 3)
        ev = self.problem.evaluate(u, *args, derivatives=False)
        g = self._constraints(ev)
        term, occ, obs, depth = violations(st, ev)
        feasible = bool(term <= 1e-6) if st.terminal_enabled else None
        return VPCResult(
            command=expand_controls(u, 1)[0].copy(), sequence=u.reshape(n_c, 3).copy(),
            prediction=ev.prediction, cost=ev.cost, terminal_error=ev.terminal_error,
            terminal_feasible=feasible, occultation_violation=occ, obstacle_violation=obs,
            depth_violation=depth, iterations=int(res.nit),
            solve_time_ms=1e3 * (time.perf_counter() - start),
            status='solved' if res.success and g.min() >= -1e-6 else f'slsqp: {res.message}')
