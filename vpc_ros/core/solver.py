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


def violations(settings, ev):
    """Largest violation of each constraint of an Evaluation (0 when met or disabled).

    Returns (terminal px, occultation px, obstacle m, depth m).
    """
    st = settings
    term = max(0.0, ev.terminal_error - st.terminal_threshold) if st.terminal_enabled else 0.0
    occ = 0.0
    if st.occultation_enabled:
        occ = max(0.0, -float(min(ev.lower_margin.min(), ev.upper_margin.min())))
    obs = 0.0
    if st.obstacle_enabled and ev.clearance.size:
        obs = max(0.0, -float(ev.clearance.min()))
    return term, occ, obs, max(0.0, -float(ev.depth_margin.min()))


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
        """Candidate initial guesses: the previous plan shifted by one step and unshifted.

        Zero inputs at the first step.  The unshifted plan is the better guess
        when the measurement did not advance (a repeated or delayed message).
        """
        if self._previous is None:
            return [np.clip(np.zeros(self._lb.size), self._lb, self._ub)]
        shifted = np.vstack((self._previous[1:], self._previous[-1:]))
        return [np.clip(u.reshape(-1), self._lb, self._ub) for u in (shifted, self._previous)]

    # -- merit and violations -------------------------------------------------------------
    # Each constraint group enters the l1 merit as rho * weight * (largest violation).

    _MU = 1e-3  # Levenberg-Marquardt damping relative to the mean GN diagonal
    _CUT_BACKOFF = 1e-3  # terminal cuts aim at (1 - this) * delta_tc
    _MAX_CUTS = 12
    _WEIGHTS = {'terminal': 1.0, 'occultation': 1.0, 'obstacle': 1e3, 'depth': 1e3}

    def _violations(self, ev):
        return violations(self.settings, ev)

    def _merit(self, ev, rho):
        w = self._WEIGHTS
        viol = self._violations(ev)
        return ev.cost / self.settings.prediction_horizon + rho * sum(
            w[name] * value for name, value in zip(('terminal', 'occultation', 'obstacle', 'depth'), viol))

    def _groups(self, ev):
        """Linearised constraint groups except the terminal one: (name, rows (m, n), lower, upper)."""
        st = self.settings
        n = 3 * st.control_horizon
        groups = []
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

    @staticmethod
    def _screen(group, box_lo, box_hi):
        """Drop the rows that no step inside the box [box_lo, box_hi] can make active.

        Exact for the linearised sub-problem: the range of rows @ d over the box is
        [pos @ box_lo + neg @ box_hi, pos @ box_hi + neg @ box_lo].  The merit and
        the reported violations still use every row.
        """
        name, rows, low, up = group
        pos, neg = np.maximum(rows, 0.0), np.minimum(rows, 0.0)
        keep = (pos @ box_hi + neg @ box_lo > up) | (pos @ box_lo + neg @ box_hi < low)
        return name, rows[keep], low[keep], up[keep]

    def _qp(self, u, ev, rho, radius, elastic):
        """Solve the sub-problem at u; returns (d, predicted merit decrease, terminal slack).

        ``radius`` is the trust region: |d_i| <= radius * (ub_i - lb_i).  The
        terminal constraint enters with its Gauss-Newton model ||e_N + J_N d||
        <= delta_tc + s_t, a convex cone, by outer tangent planes
        e_hat' (e_N + J_N d) <= delta_tc + s_t added until the model holds
        (Kelley cutting planes, a few QPs).  With ``elastic`` every other group
        gets a slack too (one per group, bounding its largest violation).
        d is None when the QP fails.
        """
        st = self.settings
        n = u.size
        n_p = st.prediction_horizon
        jac = ev.d_residual
        hess = (2.0 / n_p) * (jac.T @ jac)
        hess[np.diag_indices(n)] += self._MU * (1.0 + np.trace(hess) / n)
        grad = (2.0 / n_p) * (jac.T @ ev.residual)
        reach = radius * (self._ub - self._lb)
        box_lo, box_hi = np.maximum(self._lb - u, -reach), np.minimum(self._ub - u, reach)
        groups = [self._screen(g, box_lo, box_hi) for g in self._groups(ev)]
        soft = (['terminal'] if st.terminal_enabled else []) + (
            [g[0] for g in groups] if elastic else [])
        nx = n + len(soft)
        a_rows, lo, hi = [], [], []
        for name, rows, low, up in groups:
            if name not in soft:
                a_rows.append(np.hstack((rows, np.zeros((rows.shape[0], len(soft))))))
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
        bounds_lo = np.concatenate((box_lo, np.zeros(len(soft))))
        bounds_hi = np.concatenate((box_hi, np.full(len(soft), _INF)))
        e_n, j_n = None, None
        if st.terminal_enabled:
            j_n = ev.d_features[-1].reshape(-1, n)
            e_n = ev.residual[-j_n.shape[0]:]
        cuts = [e_n / max(ev.terminal_error, 1e-12)] if e_n is not None else []
        # cuts aim slightly inside the cone so that the loop ends after a few QPs
        target = st.terminal_threshold * (1.0 - self._CUT_BACKOFF)
        lam = None
        for _ in range(self._MAX_CUTS):
            cut_rows = [np.concatenate((c @ j_n, -np.eye(1, len(soft), 0)[0])) for c in cuts]
            a_full = np.vstack(a_rows + [np.array(cut_rows).reshape(-1, nx)])
            blower = np.concatenate([bounds_lo] + lo + [np.full(len(cuts), -_INF)])
            bupper = np.concatenate([bounds_hi] + hi + [np.array([target - c @ e_n for c in cuts])])
            # warm start DAQP with the previous active set (new cut inactive)
            start = None if lam is None else np.append(lam, 0.0)
            x, _, flag, info = daqp.solve(h_full, f_full, np.ascontiguousarray(a_full), bupper,
                                          blower, np.zeros(bupper.size, dtype=np.int32),
                                          dual_start=start)
            if flag not in _DAQP_OPTIMAL:
                return None, 0.0, 0.0
            d, lam = np.asarray(x[:n]), info['lam']
            if e_n is None:
                break
            w = e_n + j_n @ d
            norm = float(np.linalg.norm(w))
            if norm <= st.terminal_threshold + x[n]:
                break
            cuts.append(w / norm)
        slack = float(x[n]) if e_n is not None else 0.0
        # predicted decrease of the merit: Gauss-Newton cost, GN terminal cone, linearised rows
        now = self._merit(ev, rho) - ev.cost / n_p
        after = 0.0
        if e_n is not None:
            after += rho * max(0.0, float(np.linalg.norm(e_n + j_n @ d)) - st.terminal_threshold)
        for name, rows, low, up in groups:
            lin = rows @ d
            excess = np.maximum(np.maximum(lin - up, low - lin), 0.0)
            after += rho * self._WEIGHTS[name] * excess.max(initial=0.0)
        return d, -(grad @ d + 0.5 * d @ hess @ d) + now - after, slack

    # -- main entry point -----------------------------------------------------------------

    def _initial_guess(self, args):
        """The best of the warm-start candidates and, when one crosses an obstacle, its braking twin.

        Braking (the same plan with v = 0) is always obstacle-feasible outside
        the safety zones, so a newly sensed obstacle across the previous plan
        does not trap the solver in an infeasible start.  Returns (u, evaluation, rho).
        """
        candidates = [(u, self.problem.evaluate(u, *args)) for u in self.warm_start()]
        rho = 10.0 * (1.0 + np.sqrt(candidates[0][1].cost / self.settings.prediction_horizon))
        for u, ev in list(candidates):
            if self._violations(ev)[2] > 0:
                brake = u.reshape(-1, 3).copy()
                brake[:, 0] = np.clip(0.0, self.settings.bounds.lower[0], self.settings.bounds.upper[0])
                brake = brake.reshape(-1)
                candidates.append((brake, self.problem.evaluate(brake, *args)))
        u, ev = min(candidates, key=lambda c: self._merit(c[1], rho))
        return u, ev, rho

    def solve(self, features, depth, theta_p, obstacles=()):
        """One VPC step from measured features (Nv, 2) px, depths (Nv,) m, pan angle (rad).

        obstacles: circles (No, 3) [x, y, r] (m) in the robot frame at k.
        """
        start = time.perf_counter()
        st = self.settings
        n_c = st.control_horizon
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        args = (features, depth, theta_p, obstacles)
        u, ev, rho = self._initial_guess(args)
        status = 'max_iterations'
        iterations = 0
        radius = 1.0
        rho_max = 1e3 * rho
        for iterations in range(1, st.max_iterations + 1):
            d, decrease, slack = self._qp(u, ev, rho, radius, elastic=False)
            if d is None:
                d, decrease, slack = self._qp(u, ev, rho, radius, elastic=True)
            if d is None:
                status = 'qp_failed'
                break
            if slack > 1e-9 and rho < rho_max:
                rho = min(rho_max, 10.0 * rho)   # steering: the linearised constraints cannot be met
                continue
            merit0 = self._merit(ev, rho)
            if decrease <= st.tolerance * (1.0 + abs(merit0)):
                status = 'solved'
                break
            trial_u = np.clip(u + d, self._lb, self._ub)
            trial = self.problem.evaluate(trial_u, *args)
            ratio = (merit0 - self._merit(trial, rho)) / decrease
            step = float(np.max(np.abs(d) / (self._ub - self._lb)))
            if ratio < 0.1:
                radius = 0.5 * step
            elif ratio > 0.75 and step > 0.99 * radius:
                radius = min(1.0, 2.0 * radius)
            if ratio > 1e-4:
                u, ev = trial_u, trial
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
