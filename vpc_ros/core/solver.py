"""Gauss-Newton SQP for the VPC problem, with exact derivatives and a dense QP solver.

Each iteration linearises the predicted features, base positions and
constraints around the current free inputs U and solves the quadratic
sub-problem

    min_d  g'd + 1/2 d'Hd + rho s_t        H = 2/Np J'J (Gauss-Newton), g = 2/Np J'r
    s.t.   lb - U <= d <= ub - U, |d| <= trust region      input bounds (hard)
           h_t + grad(h_t) d <= s_t, s_t >= 0              terminal (8), elastic
           S_min <= S_hat + dS d <= S_max                  occultation (9)
           clearance + grad(clearance) d >= 0               obstacles (10)
           z_hat + dz d >= min_depth                        points in front of the camera

with DAQP (dual active-set).  The terminal constraint is always elastic: when
it cannot be met the solver returns the best inputs that respect the bounds,
the occultation and the obstacles, and reports the violation.  If the hard
sub-problem is infeasible (e.g. the robot already inside a safety zone) the
occultation and obstacle rows become elastic too and the violation is
reported.  Steps are globalised by a box trust region |d| <= radius * (ub -
lb), accepted on the ratio of actual to predicted decrease of the l1 merit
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
    is disabled); occultation_violation (px), obstacle_violation and
    depth_violation (m): the largest violation of each enabled constraint at
    the predicted samples (0 when met); status: 'solved', 'max_iterations', 'terminal_infeasible',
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
    depth_violation: float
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
    _WEIGHTS = {'terminal': 1.0, 'occultation': 1.0, 'obstacle': 1e3, 'depth': 1e3}

    def _violations(self, ev):
        """Largest violation of each constraint: terminal, occultation (px), obstacle, depth (m)."""
        st = self.settings
        term = max(0.0, ev.terminal_error - st.terminal_threshold) if st.terminal_enabled else 0.0
        occ = 0.0
        if st.occultation_enabled:
            occ = max(0.0, -float(min(ev.lower_margin.min(), ev.upper_margin.min())))
        obs = 0.0
        if st.obstacle_enabled and ev.clearance.size:
            obs = max(0.0, -float(ev.clearance.min()))
        depth = max(0.0, -float(ev.depth_margin.min()))
        return term, occ, obs, depth

    def _merit(self, ev, rho):
        w = self._WEIGHTS
        viol = self._violations(ev)
        return ev.cost / self.settings.prediction_horizon + rho * sum(
            w[name] * value for name, value in zip(('terminal', 'occultation', 'obstacle', 'depth'), viol))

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
        margin = ev.depth_margin.reshape(-1)
        groups.append(('depth', -ev.d_depth.reshape(-1, n), np.full(margin.size, -_INF), margin))
        return groups

    # -- the QP sub-problem ---------------------------------------------------------------

    def _terminal_curvature(self, ev):
        """Gauss-Newton Hessian of ||e_N||: J_N' (I - e e') J_N / ||e_N|| (None if not needed)."""
        if not self.settings.terminal_enabled or ev.terminal_error <= 1e-9:
            return None
        n = ev.d_residual.shape[1]
        j_n = ev.d_features[-1].reshape(-1, n)
        unit = (ev.residual[-j_n.shape[0]:] / ev.terminal_error) @ j_n
        return (j_n.T @ j_n - np.outer(unit, unit)) / ev.terminal_error

    def _qp(self, u, ev, rho, radius, elastic, lam_t):
        """Solve the QP at u; returns (d, predicted merit decrease, terminal multiplier).

        ``radius`` is the trust region: |d_i| <= radius * (ub_i - lb_i).  The
        terminal group always has a slack; with ``elastic`` every group has
        one (a single slack per group, bounding its largest violation).
        ``lam_t`` is the terminal multiplier estimate: the QP Hessian gets
        lam_t times the curvature of ||e_N||, without which steps that turn e_N
        sideways look free; the predicted decrease uses the same second-order
        model of ||e_N||, so the trust-region ratio is not spoiled near the
        constraint boundary (Maratos effect).  d is None when the QP fails.
        """
        n = u.size
        n_p = self.settings.prediction_horizon
        jac = ev.d_residual
        hess = (2.0 / n_p) * (jac.T @ jac)
        hess[np.diag_indices(n)] += self._MU * (1.0 + np.trace(hess) / n)
        curvature = self._terminal_curvature(ev)
        qp_hess = hess if curvature is None else hess + lam_t * curvature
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
        h_full[:n, :n] = qp_hess
        f_full = np.zeros(nx)
        f_full[:n] = grad
        for i, name in enumerate(soft):
            pen = rho * self._WEIGHTS[name]
            h_full[n + i, n + i] = 1e-6 * pen
            f_full[n + i] = pen
        a_full = np.vstack(a_rows) if a_rows else np.zeros((0, nx))
        reach = radius * (self._ub - self._lb)
        blower = np.concatenate([np.maximum(self._lb - u, -reach), np.zeros(len(soft))] + lo)
        bupper = np.concatenate([np.minimum(self._ub - u, reach), np.full(len(soft), _INF)] + hi)
        x, _, flag, info = daqp.solve(h_full, f_full, np.ascontiguousarray(a_full), bupper, blower,
                                      np.zeros(bupper.size, dtype=np.int32))
        if flag not in _DAQP_OPTIMAL:
            return None, 0.0, lam_t
        d = np.asarray(x[:n])
        if self.settings.terminal_enabled:       # the terminal row is the first general row
            lam_t = min(rho, abs(float(info['lam'][nx])))
        # predicted decrease of the merit, from the quadratic model and linearised constraints
        now = self._merit(ev, rho) - ev.cost / n_p
        after = 0.0
        for name, rows, low, up in groups:
            lin = rows @ d
            if name == 'terminal' and curvature is not None:
                lin = lin + 0.5 * d @ curvature @ d
            excess = np.maximum(np.maximum(lin - up, low - lin), 0.0)
            after += rho * self._WEIGHTS[name] * excess.max(initial=0.0)
        return d, -(grad @ d + 0.5 * d @ hess @ d) + now - after, lam_t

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
        radius = 1.0
        lam_t = rho if self._violations(ev)[0] > 0 else 0.0
        for iterations in range(1, st.max_iterations + 1):
            d, decrease, lam_new = self._qp(u, ev, rho, radius, False, lam_t)
            if d is None:
                d, decrease, lam_new = self._qp(u, ev, rho, radius, True, lam_t)
            if d is None:
                status = 'qp_failed'
                break
            merit0 = self._merit(ev, rho)
            if decrease <= st.tolerance * (1.0 + abs(merit0)):
                status = 'solved'
                break
            trial_u = np.clip(u + d, self._lb, self._ub)
            trial = self.problem.evaluate(trial_u, *args)
            ratio = (merit0 - self._merit(trial, rho)) / decrease
            step = float(np.max(np.abs(d) / (self._ub - self._lb)))
            if ratio < 0.1:
                radius = 0.25 * step
            elif ratio > 0.75 and step > 0.99 * radius:
                radius = min(1.0, 2.0 * radius)
            if ratio > 1e-4:
                u, ev, lam_t = trial_u, trial, lam_new
            if radius < 1e-9:
                status = 'solved'
                break
        term, occ, obs, depth = self._violations(ev)
        if status == 'solved':
            if occ > 1e-6 or obs > 1e-6 or depth > 1e-6:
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
            depth_violation=depth,
            iterations=iterations, solve_time_ms=1e3 * (time.perf_counter() - start),
            status=status)
