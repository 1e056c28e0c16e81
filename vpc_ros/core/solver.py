"""Gauss-Newton SQP for the VPC problem, with exact derivatives and a dense QP solver.

Each iteration linearises the predicted features, base positions and
constraints around the current free inputs U and solves the quadratic
sub-problem

    min_d  g'd + 1/2 d'Hd + rho s_t        H = 2/Np J'J (Gauss-Newton), g = 2/Np J'r
    s.t.   lb - U <= d <= ub - U                           input bounds (hard)
           h_t + grad(h_t) d <= s_t, s_t >= 0              terminal (8), elastic
           S_min <= S_hat + dS d <= S_max                  occultation (9)
           clearance + grad(clearance) d >= 0               obstacles (10)

with DAQP (dual active-set).  The terminal constraint is always elastic: when
it cannot be met the solver returns the best inputs that respect the bounds,
the occultation and the obstacles, and reports the violation.  If the hard
sub-problem is infeasible (e.g. the robot already inside a safety zone) the
occultation and obstacle rows become elastic too and the violation is
reported.  Steps are accepted by a backtracking line search on the l1 merit
function.  The cost is scaled by 1/Np internally; reported costs are J of
eq. (6).
"""

import time
from dataclasses import dataclass

import daqp
import numpy as np

from vpc_ros.core.problem import VPCProblem, expand_controls

_INF = 1e30
_DAQP_OPTIMAL = (1, 2)


@dataclass
class VPCResult:
    """Outcome of one VPC solve.

    command: Q(k) to apply [v, omega_r, omega_p]; sequence: the Nc free inputs;
    prediction: the predicted features and base path for the sequence;
    cost: J of eq. (6) (px^2); terminal_error: ||S_hat(k+Np) - S*|| (px);
    terminal_feasible: terminal_error <= delta_tc (None when the constraint
    is disabled); occultation_violation (px) and obstacle_violation (m): the
    largest violation of each enabled constraint at the predicted samples
    (0 when met); status: 'solved', 'max_iterations', 'terminal_infeasible',
    'constraints_violated' or 'qp_failed'.
    """

    command: np.ndarray
    sequence: np.ndarray
    prediction: object
    cost: float
    terminal_error: float
    terminal_feasible: object
    occultation_violation: float
    obstacle_violation: float
    iterations: int
    solve_time_ms: float
    status: str


class VPCSolver:
    """Receding-horizon VPC: keeps the warm start between calls."""

    def __init__(self, model, settings, desired_features):
        self.problem = VPCProblem(model, settings, desired_features)
        self.settings = settings
        self._lb = np.tile(np.asarray(settings.bounds.lower, float), settings.control_horizon)
        self._ub = np.tile(np.asarray(settings.bounds.upper, float), settings.control_horizon)
        self._previous = None

    def reset(self):
        """Forget the warm start (next solve starts from zero inputs)."""
        self._previous = None

    def warm_start(self):
        """Previous solution shifted by one step (zero at the first step), inside the bounds."""
        n_c = self.settings.control_horizon
        if self._previous is None:
            u = np.zeros((n_c, 3))
        else:
            u = np.vstack((self._previous[1:], self._previous[-1:]))
        return np.clip(u.reshape(-1), self._lb, self._ub)

    # -- merit and violations -------------------------------------------------------------
    # Each constraint group enters the l1 merit as rho * weight * (largest violation).

    _MU = 1e-3  # Levenberg-Marquardt damping relative to the mean GN diagonal
    _WEIGHTS = {'terminal': 1.0, 'occultation': 1.0, 'obstacle': 1e3}

    def _violations(self, ev):
        """Largest violation of each enabled constraint: terminal (px), occultation (px), obstacle (m)."""
        st = self.settings
        term = max(0.0, ev.terminal_error - st.terminal_threshold) if st.terminal_enabled else 0.0
        occ = 0.0
        if st.occultation_enabled:
            occ = max(0.0, -float(min(ev.lower_margin.min(), ev.upper_margin.min())))
        obs = 0.0
        if st.obstacle_enabled and ev.clearance.size:
            obs = max(0.0, -float(ev.clearance.min()))
        return term, occ, obs

    def _merit(self, ev, rho):
        term, occ, obs = self._violations(ev)
        w = self._WEIGHTS
        return ev.cost / self.settings.prediction_horizon + rho * (
            w['terminal'] * term + w['occultation'] * occ + w['obstacle'] * obs)

    def _groups(self, ev):
        """Linearised constraint groups: (name, rows (m, n), lower (m,), upper (m,))."""
        st = self.settings
        n = 3 * st.control_horizon
        groups = []
        if st.terminal_enabled:
            groups.append(('terminal', ev.d_terminal[None], np.array([-_INF]),
                           np.array([st.terminal_threshold - ev.terminal_error])))
        if st.occultation_enabled:
            groups.append(('occultation', ev.d_features.reshape(-1, n),
                           -ev.lower_margin.reshape(-1), ev.upper_margin.reshape(-1)))
        if st.obstacle_enabled and ev.clearance.size:
            cl = ev.clearance.reshape(-1)
            groups.append(('obstacle', -ev.d_clearance.reshape(-1, n), np.full(cl.size, -_INF), cl))
        return groups

    # -- the QP sub-problem ---------------------------------------------------------------

    def _qp(self, u, ev, rho, elastic):
        """Solve the QP at u; returns (d, predicted merit decrease) or (None, 0).

        The terminal group always has a slack; with ``elastic`` every group has
        one (a single slack per group, bounding its largest violation).
        """
        n = u.size
        n_p = self.settings.prediction_horizon
        jac = ev.d_residual
        hess = (2.0 / n_p) * (jac.T @ jac)
        hess[np.diag_indices(n)] += self._MU * (1.0 + np.trace(hess) / n)
        grad = (2.0 / n_p) * (jac.T @ ev.residual)
        groups = self._groups(ev)
        soft = [g[0] for g in groups if elastic or g[0] == 'terminal']
        nx = n + len(soft)
        a_rows, lo, hi = [], [], []
        for name, rows, low, up in groups:
            if name not in soft:
                block = np.zeros((rows.shape[0], nx))
                block[:, :n] = rows
                a_rows.append(block)
                lo.append(low)
                hi.append(up)
                continue
            k = n + soft.index(name)
            for sign, bound in ((1.0, up), (-1.0, -low)):     # rows <= up and -rows <= -low
                keep = bound < _INF / 2
                block = np.zeros((int(keep.sum()), nx))
                block[:, :n] = sign * rows[keep]
                block[:, k] = -1.0
                a_rows.append(block)
                lo.append(np.full(block.shape[0], -_INF))
                hi.append(bound[keep])
        h_full = np.zeros((nx, nx))
        h_full[:n, :n] = hess
        f_full = np.zeros(nx)
        f_full[:n] = grad
        for i, name in enumerate(soft):
            pen = rho * self._WEIGHTS[name]
            h_full[n + i, n + i] = 1e-6 * pen
            f_full[n + i] = pen
        a_full = np.vstack(a_rows) if a_rows else np.zeros((0, nx))
        blower = np.concatenate([self._lb - u, np.zeros(len(soft))] + lo)
        bupper = np.concatenate([self._ub - u, np.full(len(soft), _INF)] + hi)
        x, _, flag, _ = daqp.solve(h_full, f_full, np.ascontiguousarray(a_full), bupper, blower,
                                   np.zeros(bupper.size, dtype=np.int32))
        if flag not in _DAQP_OPTIMAL:
            return None, 0.0
        d = np.asarray(x[:n])
        # predicted decrease of the merit, from the quadratic model and linearised constraints
        now = self._merit(ev, rho) - ev.cost / n_p
        after = 0.0
        for name, rows, low, up in groups:
            lin = rows @ d
            excess = np.maximum(np.maximum(lin - up, low - lin), 0.0)
            after += rho * self._WEIGHTS[name] * excess.max(initial=0.0)
        return d, -(grad @ d + 0.5 * d @ hess @ d) + now - after

    # -- main entry point -----------------------------------------------------------------

    def solve(self, features, depth, theta_p, obstacles=()):
        """One VPC step from measured features (Nv, 2) px, depths (Nv,) m, pan angle (rad).

        obstacles: circles (No, 3) [x, y, r] (m) in the robot frame at k.
        """
        start = time.perf_counter()
        st = self.settings
        n_c = st.control_horizon
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        args = (features, depth, theta_p, obstacles)
        u = self.warm_start()
        ev = self.problem.evaluate(u, *args)
        rho = 1e4 * (1.0 + np.sqrt(ev.cost / st.prediction_horizon))
        status = 'max_iterations'
        iterations = 0
        for iterations in range(1, st.max_iterations + 1):
            d, decrease = self._qp(u, ev, rho, elastic=False)
            if d is None:
                d, decrease = self._qp(u, ev, rho, elastic=True)
            if d is None:
                status = 'qp_failed'
                break
            merit0 = self._merit(ev, rho)
            if decrease <= st.tolerance * (1.0 + abs(merit0)):
                status = 'solved'
                break
            alpha, accepted = 1.0, None
            for _ in range(12):
                trial_u = np.clip(u + alpha * d, self._lb, self._ub)
                trial = self.problem.evaluate(trial_u, *args, derivatives=False)
                if self._merit(trial, rho) <= merit0 - 1e-4 * alpha * decrease:
                    accepted = trial_u
                    break
                alpha *= 0.5
            if accepted is None:
                status = 'solved'
                break
            u = accepted
            ev = self.problem.evaluate(u, *args)
            if np.max(np.abs(alpha * d)) < 1e-9:
                status = 'solved'
                break
        term, occ, obs = self._violations(ev)
        if status == 'solved':
            if occ > 1e-6 or obs > 1e-6:
                status = 'constraints_violated'
            elif term > 1e-6:
                status = 'terminal_infeasible'
        self._previous = u.reshape(n_c, 3).copy()
        feasible = None
        if st.terminal_enabled:
            feasible = bool(ev.terminal_error <= st.terminal_threshold + 1e-6)
        return VPCResult(
            command=expand_controls(u, 1)[0].copy(), sequence=u.reshape(n_c, 3).copy(),
            prediction=ev.prediction, cost=ev.cost, terminal_error=ev.terminal_error,
            terminal_feasible=feasible, occultation_violation=occ, obstacle_violation=obs,
            iterations=iterations, solve_time_ms=1e3 * (time.perf_counter() - start),
            status=status)
