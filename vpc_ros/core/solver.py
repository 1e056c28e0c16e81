"""Gauss-Newton SQP for the VPC problem, with exact derivatives and a dense QP solver.

Each iteration linearises the predicted features, base positions and constraints
around the current free inputs U and solves the quadratic sub-problem

    min_d  g'd + 1/2 d'(H + mu_t C + lambda D)d + rho s_t   H = 2/Np J'J (Gauss-Newton), g = 2/Np J'r
    s.t.   lb - U <= d <= ub - U, |d| <= r (ub - lb)            input bounds (hard), trust region
           e_hat'(e_N + J_N d) <= delta_tc + s_t, s_t >= 0    terminal (8), tangent plane, elastic
           S_min <= S_hat + dS d <= S_max                      occultation (9)
           clearance + grad(clearance) d >= 0                   obstacles (10)
           z_hat + dz d >= min_depth                            points in front of the camera

C: the Gauss-Newton curvature of ||e_N|| weighted by the terminal multiplier mu_t of the
previous QP; lambda D: Levenberg-Marquardt damping; r: the l-inf trust region (a fraction of
each input's range).  The cost is scaled by 1/Np internally; reported costs are J of eq. (6).
The algorithm, its pieces and why each choice: docs/design.md, "The solver".
"""

import dataclasses
import functools
import time
from dataclasses import dataclass

import daqp
import numpy as np
import scipy.linalg

from vpc_ros.core.obstacle_rows import Reach, within_reach
from vpc_ros.core.obstacle_rows import _kernel as obstacle_rows_kernel
from vpc_ros.core.prediction import Prediction
from vpc_ros.core.problem import VPCProblem
from vpc_ros.core.sqp_options import SQPOptions

_INF = 1e30
_DAQP_OPTIMAL = (1, 2)
_CUT = 'terminal cut'      # the tag of the terminal cut's row in _OuterApproximation
_DEFAULT_OPTIONS = SQPOptions()


@dataclass
class VPCResult:
    """Outcome of one VPC solve.

    Attributes:
        command: Q(k) to apply, [v, omega_r, omega_p(, omega_t)] (m/s, rad/s), n_u values.
        sequence: the Nc free inputs (Nc, n_u), same units.
        prediction: the predicted features (px), depths (m), base path (m, robot frame at k)
            and camera poses for the sequence, without the derivatives (about 1 MiB at
            Np = Nc = 60, which a run's records would keep).
        cost: J of eq. (6) (px^2).
        terminal_error: ||S_hat(k+Np) - S*|| (px).
        terminal_feasible: terminal_error <= delta_tc; None when (8) is disabled.
        occultation_violation: the largest violation of (9) at the predicted samples (px, 0 when
            met or disabled).
        obstacle_violation: the same for (10) (m).
        depth_violation: the same for the points' min_depth (m).
        iterations: the SQP iterations of this solve, a cold start's coarser levels included
            (each level runs at most settings.max_iterations).
        solve_time_ms: the wall-clock time of the solve (ms).
        status: 'solved'; 'max_iterations'; 'time_budget' (settings.time_budget ran out: the
            current iterate, constraints not guaranteed); 'feasible_iterate' (the SQP ended on
            a failed QP or a plan violating (9), (10) or the depth constraint: its best iterate
            that met them); 'cold_start' (it ran out in the coarse levels of a cold start: the
            coarse plan, which ignores (8) and may violate the others); 'terminal_infeasible';
            'constraints_violated'; 'qp_failed'.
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
    """Receding-horizon VPC: keeps the warm start between calls.

    ``free``: see VPCProblem (default: the Nc inputs of the settings).  Without a
    previous plan (the first step, or after reset()) the initial guess comes
    from a coarser problem: the cost alone (no terminal constraint), move-blocked
    on options.coarse_factor times fewer free inputs, itself started the same way
    down to at most that many inputs.  From zero inputs the full problem needs
    many more, and more expensive, iterations; the cost-only plan already brings
    the features near S*, where the terminal constraint is easy to meet.  A cold
    start cut short by the time budget goes on at the next solve, at the level
    where it stopped, unless its plan already meets every constraint of this
    level (then this level goes on from it).
    """

    def __init__(self, model, settings, desired_features, free=None, options=_DEFAULT_OPTIONS):
        self.problem = VPCProblem(model, settings, desired_features, free)
        self.settings = settings
        self.options = options            # the SQP's tuning constants (sqp_options.SQPOptions)
        m = self.problem.n_free
        self._lb = np.tile(np.asarray(settings.bounds.lower, float), m)
        self._ub = np.tile(np.asarray(settings.bounds.upper, float), m)
        self._range = self._ub - self._lb   # each input's range: the trust region's and step sizes' unit
        self.reset()
        self._restarting = False          # in a solve again from the hold plan (_restart_from_hold)
        self.longest_iteration = 0.0  # s, of the last solve (0: none ran)
        self._pruned = False                      # given circles already pruned (a coarse level)
        delta_t = getattr(model, 'delta_t', None)  # obstacle_rows.Reach, made here, not in a solve
        self._reach = Reach(settings, delta_t) if settings.obstacle_enabled and delta_t else None
        self._coarse = None
        factor = options.coarse_factor
        if m > factor or settings.terminal_enabled:
            # the cold start's initial guess: the plan that minimises the cost alone (no
            # terminal constraint) on coarse_factor times fewer, nested, blocks of our inputs
            blocks = -(-m // factor) if m > factor else m
            self._expand = np.arange(m) * blocks // m          # our input i -> its coarse input
            self._coarse = VPCSolver(model, dataclasses.replace(settings, terminal_enabled=False),
                                     desired_features, self._expand[self.problem.free], options)
            self._coarse._pruned = True      # it is given the circles pruned here

    def reset(self):
        """Forget the warm start (next solve starts from zero inputs)."""
        self._previous = None
        self._last = (None, None, None)   # (own plan, the measured features, its predicted features)
        self._seed = None                 # the expanded coarse plan of a cold start
        self._cold_pending = False        # the coarse level ran out of time: go on with it next solve
        self._resume_damping = None       # the damping an unfinished (time_budget) solve ended with
        self._working = {}                # constraint group -> rows active in the last QP
        self._freed = np.zeros(self._lb.size, dtype=bool)   # inputs at a bound that moved inward there
        self._terminal_multiplier = 0.0   # of the terminal constraint in the last QP
        self._settled = None              # (plan, evaluation, _measurement_key) when _previous is polished
        self._box_steps = True            # box_qp is tried (until it needs too many changes in a solve)
        self._last_qp = None              # (evaluation, model, held inputs, QP, its rows) for a correction

    @property
    def is_cold(self):
        """True without a previous plan (the first solve, after reset()): the next solve is a cold start."""
        return self._previous is None

    # the attributes that carry a solve's state to the next one (reset() sets them)
    _STATE = ('_previous', '_last', '_seed', '_cold_pending', '_resume_damping', '_working', '_freed',
              '_terminal_multiplier', '_settled', '_box_steps', '_last_qp', 'longest_iteration')

    def state(self):
        """A copy of what carries over to the next solve (the warm start ...), for restore()."""
        return {name: dict(value) if isinstance(value, dict) else value
                for name, value in ((n, getattr(self, n, None)) for n in self._STATE)}

    def restore(self, state):
        """Go back to a state() (e.g. after trying other initial plans: vpc_ros.core.escape)."""
        for name, value in state.items():
            setattr(self, name, dict(value) if isinstance(value, dict) else value)

    def solve_from(self, plan, features, depth, joints, obstacles=(), deadline=None):
        """One solve started from ``plan`` (Nc, n_u) instead of the warm start (which is forgotten).

        The plan is clipped into the input bounds; the arguments are those of solve().
        """
        self.reset()
        self._previous = self._clip(np.asarray(plan, dtype=float).reshape(-1)).reshape(-1, self.problem.n_u)
        return self.solve(features, depth, joints, obstacles, deadline=deadline, shift=0)

    def load_compiled_code(self):
        """Load box_qp's compiled code now (global model), not in the first solve that uses it.

        box_qp is imported on first use, so that only the processes solving with the
        global model load it; loading its code from Numba's cache takes tens of ms, which
        would otherwise fall on the first control step.  (The global model's own pass is
        compiled, or loaded, when its module is imported.)
        """
        if self.problem.model.name == 'global':
            _box_qp()
            if self.settings.obstacle_enabled:
                obstacle_rows_kernel()           # the clearances of many circles (clearance_kernel)

    def warm_start(self, features=None, shift=1):
        """Candidate initial guesses: the previous plan shifted by ``shift`` steps and unshifted.

        The previous plan: the last solve's, with its final QP step when no constraint
        was active in it (module docstring); the expanded coarse plan at a cold start;
        zero inputs without any plan (the coarsest level).  The unshifted plan is the
        better guess when the measurement did not advance (the robot stood, or a
        repeated or delayed message).  Given
        the measured ``features`` and this solver's own previous plan (not one set
        from outside), only the guess they agree with: shifted when they are nearer
        the plan's prediction ``shift`` steps ahead than the previous measurement.  ``shift``
        (whole sampling periods since the previous measurement, >= 0): 0 keeps only the
        unshifted plan; the shifted plan repeats its last input ``shift`` times.
        """
        if self._previous is None:
            return [self._clip(np.zeros(self._lb.size))]
        if self._previous is self._seed:             # a coarse plan for this very measurement
            return [self._clip(self._seed.reshape(-1))]
        shift = min(max(int(shift), 0), len(self._previous))
        if shift == 0:
            return [self._clip(self._previous.reshape(-1))]
        shifted = np.concatenate((self._previous[shift:], np.repeat(self._previous[-1:], shift, axis=0)))
        guesses = (shifted, self._previous)
        plan, measured, predicted = self._last
        if features is not None and self._previous is plan:
            ahead = predicted[min(shift, len(predicted)) - 1]
            features = np.asarray(features, dtype=float)
            to_ahead, to_measured = features - ahead, features - measured
            moved = np.vdot(to_ahead, to_ahead) <= np.vdot(to_measured, to_measured)
            guesses = guesses[:1] if moved else guesses[1:]
        return [self._clip(u.reshape(-1)) for u in guesses]

    def _clip(self, u):
        """u (n_u Nc,) moved into the input bounds."""
        return np.minimum(np.maximum(u, self._lb), self._ub)

    # -- merit and violations -------------------------------------------------------------
    # Each constraint group enters the l1 merit as rho * weight * (largest violation).

    def _violations(self, ev):
        if ev.violations is None:                # computed once per evaluation, with their merit term
            ev.violations = violations(self.settings, ev)
            ev.penalty = sum(w * value for w, value in zip(self.options.weights, ev.violations))
        return ev.violations

    def _merit(self, ev, rho):
        self._violations(ev)                     # sets ev.penalty
        return ev.cost / self.settings.prediction_horizon + rho * ev.penalty

    def _groups(self, ev):
        """Linearised constraint groups except the terminal one, once per evaluation.

        (name, rows (m, n), lower, upper) for lower <= rows d <= upper; upper None: no upper bound.
        """
        if ev.groups is None:
            st = self.settings
            n = self.problem.n_u * self.problem.n_free
            groups = []
            if st.occultation_enabled:
                groups.append(('occultation', ev.d_features.reshape(-1, n),
                               -ev.lower_margin.reshape(-1), ev.upper_margin.reshape(-1)))
            if st.obstacle_enabled and ev.clearance.size:       # clearance + d_clearance d >= 0
                groups.append(('obstacle', ev.clearance_rows, -ev.clearance.reshape(-1), None))
            groups.append(('depth', ev.d_depth.reshape(-1, n), -ev.depth_margin.reshape(-1), None))
            ev.groups = groups
        return ev.groups

    # -- the QP sub-problem ---------------------------------------------------------------

    def _qp(self, u, ev, rho, damping, radius, elastic, correction=None):
        """Solve the sub-problem at u; returns (d, predicted merit decrease, terminal slack).

        ``damping`` is lambda, relative to the mean Gauss-Newton diagonal.  The
        terminal constraint enters as its tangent plane at e_N,
        e_hat' (e_N + J_N d) <= delta_tc + s_t, its curvature being in the Hessian
        (module docstring).  The other rows enter by constraint generation:
        the QP starts with the rows violated or active at d = 0 and those in the
        working set of the previous QP, and every row the step violates is added
        before re-solving, so the result solves the full linearised sub-problem.
        With ``elastic`` every other group gets a slack too (one per group,
        bounding its largest violation).  ``correction`` = (trial evaluation at
        u + d0, d0) makes it the second-order correction of step d0: the
        constraint values are those at the trial, shifted back by their
        linearisation, c(u + d0) + A (d - d0), so that the corrected step
        follows the curvature of the constraints (against the Maratos effect:
        a good step rejected because it slightly violates a curved constraint).
        d is None when the QP fails.  The sub-problem is assembled and solved by
        SubProblem; what its solution hands the next QP is kept here.
        """
        found = SubProblem(self, u, ev, rho, damping, radius, elastic, correction).solve(self._last_qp)
        if not found.keep_reusable:
            self._last_qp = found.reusable
        if found.box_steps is not None:
            self._box_steps = found.box_steps
        if found.freed is not None:
            self._freed = found.freed
        if found.working is not None:
            self._working.update(found.working)
        if found.terminal_multiplier is not None:
            self._terminal_multiplier = found.terminal_multiplier
        return found.step, found.decrease, found.slack

    @staticmethod
    def _ratio(actual, predicted):
        """Actual over predicted merit decrease; a step predicted to gain nothing counts as poor."""
        return actual / predicted if predicted > 0.0 else -np.inf

    def _step_size(self, d):
        """max_i |d_i| / (ub_i - lb_i): a step's size in the trust region's units."""
        return float(np.max(np.abs(d) / self._range))

    def _gauss_newton(self, ev):
        """(J, g, max |g|, trace(H), gram_blocks or None) of an evaluation, H = 2/Np J'J, g = 2/Np J'r.

        Once per evaluation.  J'J is the prediction's (gram_blocks) when the model computes
        it; otherwise the QP forms H only over the inputs it solves for (see _qp).
        """
        if ev.gauss_newton is None:
            jac, scale = ev.d_residual, 2.0 / self.settings.prediction_horizon
            blocks = ev.prediction.gram_blocks
            squares = float(np.vdot(jac, jac)) if blocks is None else float(np.einsum('cii->', blocks[2]))
            grad = scale * (jac.T @ ev.residual)
            ev.gauss_newton = (jac, grad, float(np.abs(grad).max()), scale * squares, blocks)
        return ev.gauss_newton

    # -- main entry point -----------------------------------------------------------------

    def _evaluate(self, u, args, derivatives=True):
        """The evaluation at u, or None when its prediction is not finite (ValueError)."""
        try:
            return self.problem.evaluate(u, *args, derivatives=derivatives)
        except ValueError:
            return None

    def _initial_guess(self, args, key, shift=1):
        """The best of the warm-start candidates and, when one crosses an obstacle, its braking twin.

        Braking (the same plan with v = 0) is always obstacle-feasible outside
        the safety zones, so a newly sensed obstacle across the previous plan
        does not trap the solver in an infeasible start.  ``key``: the measurements'
        _measurement_key.  Returns (u, evaluation, rho).
        """
        # the first candidate (the shifted plan) is nearly always the start: its derivatives now;
        # a candidate whose prediction is not finite is dropped, zero inputs are the last resort
        candidates = [(u, self._evaluate(u, args, derivatives=i == 0))
                      for i, u in enumerate(self.warm_start(args[0], shift))]
        candidates = [c for c in candidates if c[1] is not None]
        if self._settled is not None and self._previous is self._last[0] and \
                self._settled[2] == key:
            # the same measurements as the last solve, whose own plan is still evaluated: it
            # competes with the warm start that took its final step (unverified, see solve)
            candidates.append(self._settled[:2])
        if not candidates:
            zero = self._clip(np.zeros(self._lb.size))
            # ValueError (a clear error) when even that prediction is not finite
            candidates = [(zero, self.problem.evaluate(zero, *args))]
        rho = 10.0 * (1.0 + np.sqrt(candidates[0][1].cost / self.settings.prediction_horizon))
        for u, ev in list(candidates):
            if self._violations(ev)[2] > 0:
                brake = u.reshape(-1, self.problem.n_u).copy()
                brake[:, 0] = np.clip(0.0, self.settings.bounds.lower[0], self.settings.bounds.upper[0])
                brake = brake.reshape(-1)
                ev_brake = self._evaluate(brake, args, derivatives=False)
                if ev_brake is not None:
                    candidates.append((brake, ev_brake))
        u, ev = min(candidates, key=lambda c: self._merit(c[1], rho))
        return u, (ev if ev.d_residual is not None else self.problem.evaluate(u, *args)), rho

    def _met(self, ev, first=0):
        """True when an evaluation meets the constraint groups from ``first`` on (0: terminal) to met_tols."""
        return all(v <= tol for v, tol in zip(self._violations(ev)[first:], self.options.met_tols[first:]))

    def _hard_met(self, ev):
        """True when an evaluation meets the occultation, obstacle and depth constraints (to met_tols)."""
        return self._met(ev, first=1)

    def hold_plan(self):
        """The plan that holds the robot still: zero inputs (moved into the bounds), (Nc, n_u).

        With zero inputs the predicted features, depths and base position stay those
        measured, so the plan meets the occultation, depth and obstacle constraints over
        the whole horizon whenever the measurement does.
        """
        return self._clip(np.zeros(self._lb.size)).reshape(-1, self.problem.n_u)

    def _restart_from_hold(self, args, deadline):
        """The solve again from the hold plan, when it meets the hard constraints; else None.

        For a solve that ended with a failed QP or a plan violating a hard constraint
        without meeting any feasible iterate (an infeasible warm start, or a cold start
        whose linearisations lead nowhere): from the hold plan every QP is feasible
        (d = 0 meets its rows) and the solve returns its best feasible iterate.  The
        warm start, the working set and the damping are forgotten (solve_from).
        """
        hold = self.hold_plan()
        ev = self._evaluate(hold.reshape(-1), args, derivatives=False)
        if ev is None or not self._hard_met(ev):
            return None
        longest = self.longest_iteration
        self._restarting = True
        try:
            result = self.solve_from(hold, *args, deadline=deadline)
        finally:
            self._restarting = False
        self.longest_iteration = max(longest, self.longest_iteration)
        return result

    def _relevant(self, obstacles):
        """The circles (No, 3) the plan can come near (obstacle_rows.within_reach); none when (10) is off.

        The others cannot change the cost nor the feasible set: the solver plans without them
        (the guard checks every circle).
        """
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        delta_t = getattr(self.problem.model, 'delta_t', None)
        if not self.settings.obstacle_enabled:
            return obstacles[:0]
        if self._reach is None or not len(obstacles) or self._pruned:
            return obstacles
        return obstacles[within_reach(obstacles, self.settings, delta_t, self._reach)]

    def solve(self, features, depth, joints, obstacles=(), deadline=None, shift=1):
        """One VPC step from measured features (Nv, 2) px, depths (Nv,) m, joint angles (rad).

        joints: theta_p, or the pair (theta_p, theta_t) with the tilt.
        obstacles: circles (No, 3) [x, y, r] (m) in the robot frame at k.
        shift: whole sampling periods since the previous solve's measurement (the warm
        start is the previous plan shifted by that many steps, see warm_start).
        deadline: time.perf_counter() instant after which no iteration starts when
        it would end later, judging by the longest iteration of this solve so far
        (default: settings.time_budget from now; none when that is 0).  The
        result is then the current iterate, status 'time_budget', and the next
        solve starts from it.  The first iteration always runs, unless a coarse
        level has run in this solve (progress is made): then it is expected to
        take the coarse level's longest iteration times the ratio of free inputs.
        """
        start = time.perf_counter()
        st = self.settings
        if deadline is None:
            deadline = start + st.time_budget if st.time_budget > 0 else np.inf
        obstacles = self._relevant(obstacles)
        args = (features, depth, joints, obstacles)
        coarse_iterations, expected = self._cold_start(args, deadline)
        key = _measurement_key(args)
        u, ev, rho = self._initial_guess(args, key, shift)
        if self._cold_pending and self._met(ev):
            self._cold_pending = False           # the coarse plan meets every constraint here
        u, ev, best, status, iterations, polished, damping = self._iterate(u, ev, rho, args, deadline,
                                                                           expected)
        self._resume_damping = damping if status in ('cold_start', 'time_budget') else None
        if (status == 'qp_failed' or not self._hard_met(ev)) and (
                self._restarting or status not in ('cold_start', 'time_budget')):
            if best is not None:                 # no infeasible plan when this solve met a feasible one
                u, ev, polished, status = best[0], best[1], None, 'feasible_iterate'
            elif not self._restarting:
                restart = self._restart_from_hold(args, deadline)
                if restart is not None:
                    return dataclasses.replace(
                        restart, iterations=coarse_iterations + iterations + restart.iterations,
                        solve_time_ms=1e3 * (time.perf_counter() - start))
        return self._result(u, ev, status, polished, (key, features),
                            coarse_iterations + iterations, start)

    def _cold_start(self, args, deadline):
        """The coarse level's plan as the warm start, at a cold start (class docstring).

        Without a previous plan, or when a cold start is unfinished.  Returns (the coarse
        levels' SQP iterations, the expected time (s) of this level's first iteration, None
        when no coarse level ran).
        """
        self._seed = None
        self._box_steps = True
        expected = None                          # the first iteration's expected time (s)
        coarse_iterations = 0                    # of the cold start's coarser levels, in this solve
        if self._coarse is not None and (self._previous is None or self._cold_pending):
            if not self._cold_pending:
                self._coarse.reset()
            coarse = self._coarse.solve(*args, deadline=deadline)
            coarse_iterations = coarse.iterations
            self._cold_pending = coarse.status in ('cold_start', 'time_budget')
            self._seed = self._previous = coarse.sequence[self._expand]
            expected = self._coarse.longest_iteration * self.problem.n_free / self._coarse.problem.n_free
        return coarse_iterations, expected

    def _iterate(self, u, ev, rho, args, deadline, expected):
        """The SQP iterations from the initial guess (u, ev) with penalty rho.

        Returns (u, ev, best, status, iterations, polished, damping): the last iterate and
        its evaluation, the best iterate meeting the hard constraints ((u, ev) or None), the
        status, the iterations run, the final QP's step taken into the plan when no
        constraint was active in it (or None), and the damping it ended with.
        """
        st, opt = self.settings, self.options
        status = 'cold_start' if self._cold_pending else 'max_iterations'
        iterations, polished = 0, None
        best = (u, ev) if self._hard_met(ev) else None   # the best iterate meeting the hard constraints
        # Levenberg-Marquardt damping (an unfinished solve goes on with its own) and the l-inf
        # trust region, a fraction of the input box: whole at every solve, since a region
        # carried over from an interrupted solve kept the next plans from moving (stalls)
        damping, radius = self._resume_damping or opt.min_damping, 1.0
        rho_max = opt.penalty_ceiling * rho
        steer = True                             # until raising rho fails to help (see _steer)
        self.longest_iteration, began = 0.0, None
        for iterations in range(1, 0 if self._cold_pending else st.max_iterations + 1):
            now = time.perf_counter()
            if began is not None:
                self.longest_iteration = expected = max(self.longest_iteration, now - began)
            if expected is not None and now + expected > deadline:
                status, iterations = 'time_budget', iterations - 1
                break
            began = now
            elastic = False
            step = self._qp(u, ev, rho, damping, radius, elastic)
            if step[0] is None:
                elastic = True
                step = self._qp(u, ev, rho, damping, radius, elastic)
            if step[0] is None:
                status = 'qp_failed'
                break
            if steer:
                steer, rho, step = self._steer(u, ev, rho, rho_max, damping, radius, elastic, step)
            d, decrease, _ = step
            merit0 = self._merit(ev, rho)
            # converged: nothing left to gain, and the hard constraints met (a step that only
            # repairs a small violation can gain less than the tolerance of a large merit), or
            # no step at all: a violation the sub-problem cannot repair stays (reported)
            if decrease <= st.tolerance * (1.0 + abs(merit0)) and (
                    self._hard_met(ev) or self._step_size(d) <= opt.no_step):
                status = 'solved'
                if self._terminal_multiplier == 0.0 and not any(w.any() for w in self._working.values()):
                    # no row and no cut active in that QP: its step, too small to be worth an
                    # evaluation, is taken into the next solve's warm start (see warm_start)
                    polished = self._clip(u + d)
                break
            trial_u = self._clip(u + d)
            trial = self._evaluate(trial_u, args)
            if trial is None:                    # the step leaves the model's domain: shorter
                damping *= opt.damping_increase
                radius = opt.radius_shrink * self._step_size(trial_u - u)
                continue
            ratio = self._ratio(merit0 - self._merit(trial, rho), decrease)
            if ratio < opt.poor_ratio and self._merit(trial, rho) - trial.cost / st.prediction_horizon > \
                    merit0 - ev.cost / st.prediction_horizon:
                # the constraint violation grew: try the second-order correction of the step
                trial_u, trial, ratio = self._second_order_correction(
                    u, ev, rho, damping, radius, (d, decrease, merit0), (trial_u, trial, ratio), args)
            damping, radius = self._trust_region(ratio, self._step_size(trial_u - u), damping, radius)
            if ratio > opt.accept_ratio:
                u, ev = trial_u, trial
                if self._hard_met(ev) and (best is None or self._merit(ev, rho) < self._merit(best[1], rho)):
                    best = (u, ev)
            if damping > opt.max_damping:
                status = 'solved'                # no step of any length decreases the merit
                break
        if began is not None and status != 'time_budget':
            self.longest_iteration = max(self.longest_iteration, time.perf_counter() - began)
        return u, ev, best, status, iterations, polished, damping

    def _steer(self, u, ev, rho, rho_max, damping, radius, elastic, step):
        """Steering: raise the penalty rho while that makes the step meet the terminal row better.

        The step (d, decrease, slack) leaves the linearised terminal constraint violated.

        Returns (steer, rho, step).  steer is False once raising rho did not help: the
        constraint is locally infeasible (Omega_8), not tried again in this solve.
        """
        opt = self.options
        slack = step[2]
        while slack > opt.steer_slack and rho < rho_max:
            higher = min(rho_max, opt.steer_factor * rho)
            stronger = self._qp(u, ev, higher, damping, radius, elastic)
            if stronger[0] is None or stronger[2] > opt.steer_gain * slack:
                return False, rho, step
            rho, step, slack = higher, stronger, stronger[2]
        return True, rho, step

    def _second_order_correction(self, u, ev, rho, damping, radius, step, trial, args):
        """The trial of a step or, when its ratio is higher, that of its second-order correction.

        step: (d, predicted decrease, merit at u); the correction: _qp.  trial: (u + d
        clipped, its evaluation, its ratio).  Returns the kept (u, evaluation, ratio).
        """
        d, decrease, merit0 = step
        d2, _, _ = self._qp(u, ev, rho, damping, radius, elastic=False, correction=(trial[1], d))
        if d2 is not None:
            trial2_u = self._clip(u + d2)
            trial2 = self._evaluate(trial2_u, args)
            ratio2 = -np.inf if trial2 is None else self._ratio(merit0 - self._merit(trial2, rho), decrease)
            if ratio2 > trial[2]:
                return trial2_u, trial2, ratio2
        return trial

    def _trust_region(self, ratio, size, damping, radius):
        """(damping, trust-region radius) after a step of ``size`` (_step_size) and ``ratio``.

        ratio: actual over predicted merit decrease (_ratio).
        """
        opt = self.options
        if ratio < opt.poor_ratio:
            damping *= opt.damping_increase
            radius = opt.radius_shrink * size
        elif ratio > opt.good_ratio:
            damping = max(opt.min_damping, damping / opt.damping_decrease)
            if size >= opt.radius_reached * radius:
                radius = min(1.0, opt.radius_grow * radius)
        return damping, radius

    def _result(self, u, ev, status, polished, measured, iterations, start):
        """The VPCResult of plan u (its evaluation ev), kept as the next warm start.

        polished: u with its final QP step, the next warm start, or None; measured: (the
        _measurement_key, the measured features); start: the solve's perf_counter() start.
        """
        st = self.settings
        key, features = measured
        _, occ, obs, depth = self._violations(ev)
        if status == 'solved':
            if not self._hard_met(ev):
                status = 'constraints_violated'
            elif not self._met(ev):
                status = 'terminal_infeasible'
        n_u = self.problem.n_u
        self._previous = (u if polished is None else polished).reshape(-1, n_u).copy()
        self._settled = None if polished is None else (u, ev, key)
        self._last = (self._previous, np.array(features, dtype=float), ev.prediction.features.copy())
        feasible, pred = None, ev.prediction
        if st.terminal_enabled:
            feasible = bool(ev.terminal_error <= st.terminal_threshold + self.options.met_tol_px)
        return VPCResult(
            command=u[:n_u].copy(), sequence=u.reshape(-1, n_u).copy(),
            prediction=Prediction(pred.features, pred.depth, pred.base_xy, pred.camera_pose),
            cost=ev.cost, terminal_error=ev.terminal_error,
            terminal_feasible=feasible, occultation_violation=occ, obstacle_violation=obs,
            depth_violation=depth,
            iterations=iterations, solve_time_ms=1e3 * (time.perf_counter() - start),
            status=status)

@dataclass
class SubProblemSolution:
    """What one solve of a SubProblem found; VPCSolver._qp keeps what it hands the next QP.

    Attributes:
        step: d (n,), in the inputs' units (m/s, rad/s), or None when the QP failed.
        decrease: the merit decrease the QP predicts for d (cost units / Np; 0 on failure).
        slack: the terminal slack s_t (px; 0 without the terminal constraint or on failure).
        freed: the inputs at a bound that moved inward (bool (n,)): they start free in the
            next QP; None: unchanged (a failed QP).
        working: constraint group -> rows active at the solution: they start the next QP;
            None: unchanged.
        terminal_multiplier: of the terminal cut (cost units / Np per px), weighting the
            terminal curvature of the next QP; None: unchanged (a correction, a failed QP).
        reusable: (evaluation, (rho, damping, radius, curvature), free inputs, QP, its rows)
            for a second-order correction of this step, or None.
        keep_reusable: the previous QP's reusable record stays (the QP was not assembled).
        box_steps: whether box_qp solved its QP (None: not tried).
    """

    step: object
    decrease: float
    slack: float
    freed: object = None
    working: object = None
    terminal_multiplier: object = None
    reusable: object = None
    keep_reusable: bool = False
    box_steps: object = None


class SubProblem:
    """The QP sub-problem at u, assembled (module docstring; the arguments: VPCSolver._qp).

    It holds the linearisation, the input bounds and trust region, the groups of rows and
    the terminal cut.

    ``solver``: the VPCSolver, read only: its settings and options, input bounds,
    linearisation of ``ev`` and what its last QP left (terminal multiplier, freed inputs,
    working set, whether box_qp is tried).  solve() (once) returns a SubProblemSolution.
    """

    def __init__(self, solver, u, ev, rho, damping, radius, elastic, correction=None):
        self.settings, self.options = solver.settings, solver.options
        self.u, self.ev, self.rho, self.elastic, self.correction = u, ev, rho, elastic, correction
        self.n = u.size
        self.gn = 2.0 / self.settings.prediction_horizon
        # H = gn J'J (+ curvature)
        self.jac, self.grad, self.grad_max, trace, self.blocks = solver._gauss_newton(ev)
        self._terminal(solver._terminal_multiplier, trace)
        if not self.finite:
            return                               # finite but overflowing predictions
        self.diagonal = damping * (1.0 + self.trace / self.n)    # J'J has one on the diagonal too
        self._rows(solver._groups(ev), None if correction is None else solver._groups(correction[0]))
        self.range = solver._range
        reach = radius * solver._range
        self.box_lo, self.box_hi = np.maximum(solver._lb - u, -reach), np.minimum(solver._ub - u, reach)
        self._hold(solver._freed)
        self.chosen = []
        for name, rows, low, up in self.groups:
            pick = _near(0.0, low, up, self.options.row_tol)     # active or violated at d = 0
            remembered = solver._working.get(name)
            if remembered is not None and remembered.size == pick.size:
                pick |= remembered
            self.chosen.append(pick)
        self.tol = self.options.multiplier_tol * (1.0 + self.grad_max)   # a multiplier's sign counts beyond
        self.model = (rho, damping, radius, self.curvature)
        self.box_steps = solver._box_steps
        self.merit_now = solver._merit(ev, rho) - ev.cost / self.settings.prediction_horizon

    def _terminal(self, multiplier, trace):
        """e_N, J_N and the curvature of ||e_N|| weighted by the last QP's terminal multiplier."""
        st, ev = self.settings, self.ev
        self.e_n, self.j_n, self.curvature, self.proj = None, None, 0.0, None
        if st.terminal_enabled:
            self.j_n = ev.d_features[-1].reshape(-1, self.n)
            self.e_n = ev.residual[-self.j_n.shape[0]:]
            if multiplier > 0.0 and ev.terminal_error > 1e-9:
                # curvature of the terminal constraint ||e_N|| in the Lagrangian (Gauss-Newton
                # part, weighted by its multiplier in the last QP): steps then follow the cone
                unit = self.e_n / ev.terminal_error
                self.proj = self.j_n - np.outer(unit, unit @ self.j_n)
                self.curvature = multiplier / ev.terminal_error
                trace = trace + self.curvature * float(np.sum(self.proj * self.proj))
        self.trace = trace
        self.finite = bool(np.isfinite(trace) and np.isfinite(self.grad_max))

    def _rows(self, groups, trial_groups):
        """The groups of rows (shifted for a correction), their slacks and the terminal cut."""
        st = self.settings
        if self.correction is not None:
            trial, d0 = self.correction
            groups = [(name, rows, low + rows @ d0, None if up is None else up + rows @ d0)
                      for (name, rows, _, _), (_, _, low, up) in zip(groups, trial_groups)]
            if self.e_n is not None:
                self.e_n = trial.residual[-self.j_n.shape[0]:] - self.j_n @ d0
        self.groups = groups
        self.soft = (['terminal'] if st.terminal_enabled else []) + (
            [g[0] for g in groups] if self.elastic else [])
        self.slack_of = [self.soft.index(name) if name in self.soft else None for name, _, _, _ in groups]
        self.tangent, self.target = None, st.terminal_threshold * (1.0 - self.options.cut_backoff)
        self.cut = None
        if self.e_n is not None:
            self.tangent = self.e_n / max(float(np.linalg.norm(self.e_n)), 1e-12)
            self.cut = (self.tangent @ self.j_n, self.target - self.tangent @ self.e_n)

    def _hold(self, freed):
        """The inputs the QP starts over (``free``); the others are held at their bound.

        Inputs at a bound start fixed there (d_i = 0): the QP is solved over the others, and a
        fixed input whose multiplier has the wrong sign (the Lagrangian pushes it into the box)
        is freed and the QP solved again, so the step solves the whole sub-problem.  Those the
        last QP freed and moved inward (``freed``) start free (cold starts: fewer QPs solved
        again); in small QPs every input is free.
        """
        self.at_upper, self.at_lower = self.box_hi <= 0.0, self.box_lo >= 0.0
        at_upper, at_lower = self.at_upper, self.at_lower
        self.free = ~(at_upper | at_lower) | (freed & ~(at_upper & at_lower))
        if self.n <= self.options.hold_min_variables or not self.free.any():
            self.free[:] = True

    def solve(self, previous=None):
        """The solution (a SubProblemSolution); ``previous``: the last QP's reusable record.

        A second-order correction differs from its step's QP in the rows' bounds only: that QP
        (factorised, its rows transformed, its active set) is solved again with the new bounds
        when it had the same Hessian, box and held inputs and no slacks but the terminal one.
        """
        if not self.finite:
            return SubProblemSolution(None, 0.0, 0.0, keep_reusable=True)
        again = previous
        if self.correction is None or again is None or again[0] is not self.ev or again[1] != self.model \
                or not np.array_equal(again[2], self.free):
            again = None
        found, box_steps = None, None
        if self.blocks is not None and self.proj is None and self.box_steps and \
                not any(p.any() for p in self.chosen):
            # the bounds alone, exactly in O(Nc) (box_qp): the solution when no row and no cut binds
            d, box_steps, quadratic = _box_qp()(*self.blocks, self.gn, self.diagonal, self.grad,
                                                self.box_lo, self.box_hi, self.free, self.tol,
                                                self.options.box_changes)
            d, lins = (_meets_rows(d, self.groups, self.cut, self.options.row_tol) if box_steps
                       else (None, None))
            if d is not None:
                found = (d, None, np.zeros(len(self.soft)), lins, quadratic)
        if found is None:
            found = self._held_step(again)
            if found is None:
                return SubProblemSolution(None, 0.0, 0.0, box_steps=box_steps)
        return self._solution(*found, box_steps)

    def _held_step(self, again):
        """The step over the free inputs; a held input whose multiplier has the wrong sign is freed.

        Returns (d, QP or None, slacks, [rows @ d per group], d'Hd), or None when a QP
        fails.  ``again``: the reusable record of the QP to solve again, or None.
        """
        d = None
        while d is None:
            columns = np.flatnonzero(self.free)
            whole = columns.size == self.n
            cols = slice(None) if whole else columns      # every input: views, not gathered copies
            p_f = None if self.proj is None else self.proj[:, cols]
            slacks = np.zeros(len(self.soft))
            if again is not None:
                qp = again[3]
                qp.rebound(lambda tag: _bounds_of(self.groups, tag), self.tangent, self.j_n, self.e_n,
                           self.target)
                for g, (pick, old) in enumerate(zip(self.chosen, again[4])):
                    _add_group_rows(qp, self.groups, g, pick & ~old, None)
                    pick |= old
                again = None
            else:
                d, lins, qp = self._set_up(columns, whole, cols, p_f)
            if qp is not None:
                found = self._generate_rows(qp)
                if found is None:
                    return None
                d, slacks, lins = found
            # gradient of the Lagrangian at d for the fixed inputs: H d + g + A' lambda
            j_d = self.jac @ d                             # d is 0 at the fixed inputs
            lagrangian = self.gn * (self.jac.T @ j_d) + self.grad
            if qp is not None:
                qp.add_row_forces(lagrangian)
            if p_f is not None:
                lagrangian += self.curvature * (self.proj.T @ (p_f @ d[columns]))
            at_upper, at_lower, tol = self.at_upper, self.at_lower, self.tol
            wrong = ~self.free & ((at_upper & (lagrangian > tol)) | (at_lower & (lagrangian < -tol))) \
                & ~(at_upper & at_lower)
            if wrong.any():
                self.free |= wrong
                d = None
        d_hess_d = self.gn * float(j_d @ j_d)
        if p_f is not None:
            d_hess_d += self.curvature * float(np.sum((p_f @ d[columns]) ** 2))
        return d, qp, slacks, lins, d_hess_d

    def _set_up(self, columns, whole, cols, p_f):
        """The Hessian over the free inputs ``columns``, factorised, and the step or the QP.

        Returns (d, lins, None) when the unconstrained step meets everything
        (_interior_step), else (None, None, the QP with its first rows).
        """
        opt = self.options
        if self.blocks is None:
            j_f = self.jac[:, cols]
            hess_f = self.gn * (j_f.T @ j_f)
        else:
            gram = self.ev.prediction.feature_gram()
            hess_f = self.gn * (gram if whole else gram.take(columns, 0).take(columns, 1))
        if p_f is not None:
            hess_f += self.curvature * (p_f.T @ p_f)
        hess_f.flat[::columns.size + 1] += self.diagonal
        direct = self.blocks is not None and self.n <= opt.hold_min_variables
        factor = hess_f if direct else _cholesky(hess_f)
        if self.blocks is None:
            # the step when no row, no cut and no bound of the free inputs is active: one
            # solve (with the global model box_qp has found those, and they are rare here)
            d, lins = _interior_step(factor, self.grad, columns, self.box_lo, self.box_hi, self.groups,
                                     opt.row_tol, self.cut)
            if d is not None:
                return d, lins, None
        weights = [self.rho * opt.weight(name) for name in self.soft]
        qp = (_DirectQP if direct else _LeastDistanceQP)(
            factor, self.grad[cols], self.box_lo[cols], self.box_hi[cols], weights,
            None if whole else columns, self.n)
        for g, (pick, slack) in enumerate(zip(self.chosen, self.slack_of)):
            _add_group_rows(qp, self.groups, g, pick, slack)
        if self.tangent is not None:
            qp.add_cut(self.tangent, self.j_n, self.e_n, self.target)
        return None, None, qp

    def _generate_rows(self, qp):
        """Solve ``qp``, adding every row its step violates, until none: (d, slacks, lins) or None."""
        while True:
            d, slacks = qp.solve()
            if d is None:
                return None
            lins = [rows @ d for _, rows, _, _ in self.groups]
            added = False
            for g, (_, _, low, up) in enumerate(self.groups):
                pick, lin, slack = self.chosen[g], lins[g], self.slack_of[g]
                give = 0.0 if slack is None else slacks[slack]
                new = _beyond(lin, low, up, give + self.options.row_tol)
                new &= ~pick
                _most_violated(new, lin, low, up, self.options.rows_per_round)
                if new.any():
                    pick |= new
                    _add_group_rows(qp, self.groups, g, new, slack)
                    added = True
            if not added:
                return d, slacks, lins

    def _solution(self, d, qp, slacks, lins, d_hess_d, box_steps):
        """The SubProblemSolution of step d (QP ``qp``, None: box_qp or the interior step)."""
        opt = self.options
        freed = (self.at_upper | self.at_lower) & (np.abs(d) > opt.no_step * self.range)
        reusable = None
        if self.correction is None and not self.elastic and qp is not None:
            reusable = (self.ev, self.model, self.free, qp, [pick.copy() for pick in self.chosen])
        # rows active at the solution start the next QP
        working = {name: pick & _near(lin, low, up, opt.active_tol)
                   for (name, _, low, up), pick, lin in zip(self.groups, self.chosen, lins)}
        slack = float(slacks[0]) if self.e_n is not None else 0.0
        multiplier = None
        if self.correction is None:
            multiplier = 0.0 if qp is None else qp.cut_multiplier()
        return SubProblemSolution(d, self._decrease(d, lins, slack, d_hess_d), slack, freed, working,
                                  multiplier, reusable, False, box_steps)

    def _decrease(self, d, lins, slack, d_hess_d):
        """The predicted decrease of the merit for step d (cost units / Np).

        Gauss-Newton cost, GN terminal cone (or, when the step leaves the cone, the tangent
        plane the QP saw: a lower bound that keeps the decrease consistent with the QP),
        linearised rows.
        """
        st, rho = self.settings, self.rho
        after = 0.0
        if self.e_n is not None:
            w = self.e_n + self.j_n @ d
            seen = float(np.linalg.norm(w))
            if seen > st.terminal_threshold + slack + self.options.row_tol:
                seen = float(self.tangent @ w)
            after += rho * max(0.0, seen - st.terminal_threshold)
        for (name, _, low, up), lin in zip(self.groups, lins):
            after += rho * self.options.weight(name) * float(_excess(lin, low, up).max(initial=0.0))
        return -(self.grad @ d + 0.5 * d_hess_d) + self.merit_now - after


def _measurement_key(args):
    """The measurements of a solve (features, depth, joints, obstacles) as comparable bytes."""
    return tuple((value.shape, value.tobytes()) for value in (np.asarray(a, dtype=float) for a in args))


@functools.cache
def _box_qp():
    """box_qp, imported on first use: only the processes that solve with the global model load Numba."""
    from vpc_ros.core.box_qp import box_qp
    return box_qp


def _cholesky(hess):
    """Upper triangular R with R'R = hess (symmetric, overwritten); LinAlgError unless positive definite."""
    factor, info = scipy.linalg.lapack.dpotrf(hess.T, lower=0, clean=1, overwrite_a=1)   # .T: Fortran order
    if info != 0:
        raise np.linalg.LinAlgError(f'the QP Hessian is not positive definite (dpotrf info {info})')
    return factor


def _interior_step(factor, grad, columns, box_lo, box_hi, groups, row_tol, cut=None):
    """(d, [rows @ d per group]) minimising g'd + 1/2 d'Hd over d[columns], or (None, None).

    H[columns, columns] = R'R (``factor``), the other inputs held at 0.  The minimiser
    is returned only when it lies in the box and meets every row and the cut (_meets_rows):
    then no constraint binds on the free inputs and it is the QP's solution over them
    (slacks 0, row multipliers 0), found with one triangular solve pair instead of DAQP.
    """
    whole = columns.size == grad.size
    x = -scipy.linalg.lapack.dpotrs(factor, grad if whole else grad[columns], lower=0)[0]
    lo, hi = (box_lo, box_hi) if whole else (box_lo[columns], box_hi[columns])
    if not (np.all(x >= lo) and np.all(x <= hi)):
        return None, None
    return _meets_rows(_on_all_inputs(x, None if whole else columns, grad.size), groups, cut, row_tol)


def _meets_rows(d, groups, cut, row_tol):
    """(d, [rows @ d per group]) when d meets every row and the cut, else (None, None).

    Rows of ``groups`` within ``row_tol``; the terminal cut ``cut`` = (a, b): a'd <= b (None: none).
    """
    if cut is not None and cut[0] @ d > cut[1]:
        return None, None
    lins = []
    for _, rows, low, up in groups:
        lin = rows @ d
        if _beyond(lin, low, up, row_tol).any():
            return None, None
        lins.append(lin)
    return d, lins


def _on_all_inputs(x, columns, n):
    """x given on ``columns`` (None: all of them) as a vector of n entries, 0 elsewhere."""
    if columns is None:
        return x
    d = np.zeros(n)
    d[columns] = x
    return d


def _add_group_rows(qp, groups, g, mask, slack):
    """Add the rows ``mask`` of group ``g`` to ``qp`` (relaxed by slack ``slack``), tagged (g, indices)."""
    if mask.any():
        _, rows, low, up = groups[g]
        qp.add_rows(rows[mask], low[mask], None if up is None else up[mask], slack, (g, np.flatnonzero(mask)))


def _bounds_of(groups, tag):
    """(low, up) of the rows ``tag`` = (group index, row indices) of ``groups`` (up: _INF when none)."""
    _, _, low, up = groups[tag[0]]
    rows = tag[1]
    return low[rows], np.full(rows.size, _INF) if up is None else up[rows]


def _near(lin, low, up, margin):
    """Rows near or beyond a bound: lin <= low + margin or lin >= up - margin (up None: none)."""
    edge = lin <= low + margin
    if up is not None:
        edge |= lin >= up - margin
    return edge


def _most_violated(new, lin, low, up, count):
    """Keep in the mask ``new`` (changed in place) only its ``count`` most violated rows."""
    index = np.flatnonzero(new)
    if index.size > count:
        excess = _excess(lin[index], low[index], None if up is None else up[index])
        new[:] = False
        new[index[np.argpartition(-excess, count - 1)[:count]]] = True


def _excess(lin, low, up):
    """How far each row is beyond its bounds: low - lin, or max(lin - up, low - lin) (negative: within)."""
    return low - lin if up is None else np.maximum(lin - up, low - lin)


def _beyond(lin, low, up, margin):
    """Rows violated by more than margin: lin < low - margin or lin > up + margin (up None: none)."""
    out = lin < low - margin
    if up is not None:
        out |= lin > up + margin
    return out


class _OuterApproximation:
    """A convex QP grown row by row, solved by DAQP.

        min 1/2 d'Hd + g'd + sum_i w_i s_i   s.t.  box_lo <= d <= box_hi, s >= 0,
                                                  rows: low <= a'd (- s_i) <= up

    The slacks s get a tiny quadratic term (strict convexity).  The objective is
    divided by the mean diagonal of H so that DAQP's zero and pivot tolerances
    see numbers of order one; multipliers are reported in the original scale.
    Each solve after the first starts from the previous active set (added rows
    inactive); the first from the active set at d = 0.  ``columns``: the QP's
    variables are d[columns] of a d with ``n_full`` entries, the others held at 0
    (default: all); rows are given full width.  The form of the QP given to DAQP
    is the subclass's (_LeastDistanceQP, _DirectQP): it sets ``_slack_unit`` (a
    slack's coefficient in DAQP's variables) and the DAQP rows of the simple
    bounds, and defines _on_variables (rows on d -> on DAQP's variables) and solve().
    """

    def __init__(self, n, scale, slack_weights, box_lo, box_hi, columns, n_full):
        k = len(slack_weights)
        self.n, self.nx = n, n + k
        self.columns = columns        # None: every input
        self.n_full = n if n_full is None else n_full
        self.scale = scale
        self.weights = np.asarray(slack_weights, dtype=float) / scale
        self.general = []             # the full-width rows, as appended
        self.tags = []                # ... and the tag each was added with
        self.rows = []                # the rows given to DAQP
        self.low = [np.concatenate((box_lo, np.zeros(k)))]
        self.up = [np.concatenate((box_hi, np.full(k, _INF)))]
        self.duals = None
        self.count = self.nx          # rows so far (the simple bounds)
        self.cuts = []                # indices of the terminal cut rows

    def add_rows(self, rows, low, up, slack=None, tag=None):
        """Rows low <= rows @ d <= up (up None: no upper bound); with ``slack`` (its index) relaxed by it.

        ``tag``: what rebound() is given to find the rows' new bounds (without a slack only).
        """
        if not len(rows):
            return
        if slack is None:
            self._append(rows, None, low, np.full(len(rows), _INF) if up is None else up, tag)
            return
        for sign, bound in ((1.0, up), (-1.0, -low)):        # rows - s <= up, -rows - s <= -low
            if bound is None:
                continue
            keep = bound < _INF / 2
            if keep.any():
                self._append(sign * rows[keep], slack, np.full(int(keep.sum()), -_INF), bound[keep])

    def add_cut(self, direction, j_n, e_n, target):
        """Terminal tangent plane direction' (e_n + j_n d) <= target + s_0 (slack 0)."""
        self.cuts.append(self.count)
        self._append((direction @ j_n)[None], 0, np.array([-_INF]), np.array([target - direction @ e_n]),
                     _CUT)

    def rebound(self, bounds_of, direction, j_n, e_n, target):
        """The same QP with other bounds of its rows (a second-order correction).

        solve() then goes on from the last active set.  ``bounds_of(tag)`` -> (low, up)
        of the rows added with ``tag``; the cut is made again from the arguments of
        add_cut.  Rows with slacks other than the cut's have no tag.
        """
        first = len(self.rows) - len(self.tags)        # the DAQP rows before the first added
        for i, tag in enumerate(self.tags):
            if tag is _CUT:
                self.general[i] = (direction @ j_n)[None]
                self.rows[first + i] = self._block(self.general[i], 0)
                self.up[1 + i] = np.array([target - direction @ e_n])
            else:
                self.low[1 + i], self.up[1 + i] = bounds_of(tag)

    def cut_multiplier(self):
        """Sum of the terminal cuts' multipliers at the last solution (0 before any)."""
        if self.duals is None or not self.cuts:
            return 0.0
        return self.scale * float(np.abs(self.duals[self.cuts]).sum())

    def add_row_forces(self, out):
        """out += A' lambda (n_full,): the rows' multipliers at the last solution, original scale."""
        if self.general:
            duals = self.duals[self.nx:]
            if duals.any():
                out += self.scale * (np.vstack(self.general).T @ duals)

    def _append(self, rows, slack, low, up, tag=None):
        """Rows (m, n_full) on d, less slack ``slack`` (its index; None: no slack)."""
        self.count += len(rows)
        self.general.append(rows)
        self.tags.append(tag)
        self.rows.append(self._block(rows, slack))
        self.low.append(np.asarray(low, dtype=float))
        self.up.append(np.asarray(up, dtype=float))

    def _block(self, rows, slack):
        """The rows given to DAQP for ``rows`` (m, n_full) on d, less slack ``slack`` (None: none)."""
        on_d = rows if self.columns is None else rows[:, self.columns]
        if self.nx == self.n:
            return self._on_variables(on_d)
        full = np.zeros((len(rows), self.nx))
        full[:, :self.n] = self._on_variables(on_d)
        if slack is not None:
            full[:, self.n + slack] = -self._slack_unit[slack]
        return full

    def _daqp(self, hess, f, rows, offset, primal_start):
        """DAQP on min 1/2 x'(hess)x + f'x over the simple bounds and ``rows`` (their bounds + offset).

        Returns x, or None when DAQP reports no optimum.
        """
        low, up = np.concatenate(self.low), np.concatenate(self.up)
        if offset is not None:
            low += offset
            up += offset
        if self.duals is None:     # first solve: the active set at primal_start (d = 0)
            start = {'primal_start': primal_start}
        else:                      # later ones: the previous active set, added rows inactive
            start = {'dual_start': np.concatenate((self.duals, np.zeros(len(up) - len(self.duals))))}
        x, _, flag, info = daqp.solve(hess, f, rows, up, low, np.zeros(len(up), dtype=np.int32), **start)
        if flag not in _DAQP_OPTIMAL:
            return None
        self.duals = np.asarray(info['lam'])
        return np.asarray(x)


class _LeastDistanceQP(_OuterApproximation):
    """The QP in least-distance form, for QPs over many variables.

    Given H = R'R (``factor``, upper triangular); with d = R^-1 (y - v), v = R^-T g,
    the QP becomes min 1/2 ||y||^2 over rows A R^-1 (the simple bounds too, rows
    of R^-1), which DAQP solves without factorising again: rows added later only
    cost their product with R^-1.  Slacks enter as y_s = s / slack_scale.
    """

    def __init__(self, factor, grad, box_lo, box_hi, slack_weights, columns=None, n_full=None):
        n = factor.shape[0]
        super().__init__(n, float(np.vdot(factor, factor)) / n,          # trace(H) / n, H = R'R
                         slack_weights, box_lo, box_hi, columns, n_full)
        # R of H / scale, inverted in place
        self.r_inv = scipy.linalg.lapack.dtrtri(factor * (1.0 / np.sqrt(self.scale)), overwrite_c=1)[0]
        self._slack_unit = 1.0 / np.sqrt(1e-6 * self.weights)          # slack_scale
        self.v = np.concatenate((self.r_inv.T @ (grad / self.scale), self._slack_unit * self.weights))
        bounds = self.r_inv
        if self.nx > n:
            bounds = np.zeros((self.nx, self.nx))
            bounds[:n, :n] = self.r_inv
            bounds.flat[n * (self.nx + 1)::self.nx + 1] = self._slack_unit
        self.rows.append(bounds)                                              # simple bounds

    def _on_variables(self, on_d):
        return on_d @ self.r_inv

    def solve(self):
        """(d (n_full,), slacks), or (None, None) when DAQP reports no optimum."""
        m = np.vstack(self.rows) if len(self.rows) > 1 else self.rows[0]
        y = self._daqp(np.eye(self.nx), np.zeros(self.nx), m, m @ self.v, self.v)
        if y is None:
            return None, None
        y -= self.v
        d = _on_all_inputs(self.r_inv @ y[:self.n], self.columns, self.n_full)
        return d, self._slack_unit * y[self.n:]


class _DirectQP(_OuterApproximation):
    """The QP given to DAQP as it is (H, g, the box as DAQP's simple bounds), for small QPs.

    DAQP factorises H itself at each solve; below some tens of variables that
    costs less than the least-distance set-up done in Python (_LeastDistanceQP).
    """

    def __init__(self, hess, grad, box_lo, box_hi, slack_weights, columns=None, n_full=None):
        n = hess.shape[0]
        super().__init__(n, float(np.trace(hess)) / n, slack_weights, box_lo, box_hi, columns, n_full)
        self.hess = np.zeros((self.nx, self.nx))
        np.multiply(hess, 1.0 / self.scale, out=self.hess[:n, :n])
        self.hess.flat[n * (self.nx + 1)::self.nx + 1] = 1e-6 * self.weights
        self.f = np.concatenate((grad / self.scale, self.weights))
        self._slack_unit = np.ones(self.nx - n)

    @staticmethod
    def _on_variables(on_d):
        return on_d

    def solve(self):
        """(d (n_full,), slacks), or (None, None) when DAQP reports no optimum."""
        m = np.vstack(self.rows) if self.rows else np.zeros((0, self.nx))
        x = self._daqp(self.hess, self.f, m, None, np.zeros(self.nx))
        if x is None:
            return None, None
        return _on_all_inputs(x[:self.n], self.columns, self.n_full), x[self.n:]
