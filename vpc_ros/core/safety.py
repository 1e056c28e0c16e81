"""The guarded controller: a VPC solver wrapped in checks, a fallback, a recovery and a stop.

:class:`SafeController` has the solver's interface, ``solve(features, depth, joints,
obstacles, elapsed) -> GuardedResult``, and is what the headless loop and the vpc_controller
node run.  Each step ends in one mode: ``vpc`` (the solver's plan, checked against the true
constraints), ``fallback`` (the previous plan shifted and re-checked), ``recovery`` (straight
out of a safety zone), ``stop`` (the zero command and why) or ``goal`` (latched).  The rules of
each mode, the tolerances and margins below, and why: docs/design.md, "The guarded controller".
"""

import inspect
import time
from dataclasses import dataclass, fields, replace

import numpy as np

from vpc_ros.core.obstacle_rows import clearances
from vpc_ros.core.prediction import Prediction
from vpc_ros.core.solver import VPCResult

CONSTRAINT_TOLERANCE = 1e-6   # m (obstacle, depth) or px (occultation), as the solver's status
ZONE_TOLERANCE = CONSTRAINT_TOLERANCE   # m: O_r deeper inside a safety zone triggers recovery
EXIT_MARGIN = 0.01            # m: recovery ends this far outside the violated zones
RECOVERY_SPEED = 0.25         # fraction of the v bound used while driving out of a zone
HEADINGS = 720                # candidate motion directions of the recovery (0.5 deg)
PLANNING_MARGIN = 1e-5        # m added to d_s and vpc.min_depth for the solver (planning_settings)
PLANNING_MARGIN_PX = 1e-3     # px by which the solver's S_min/S_max are tightened


class Stall:
    """Progress watchdog on the feature error ||S - S*|| (px), one call per control step.

    Time counts in seconds: each call adds the time since the previous one (``delta_t`` of
    check), whatever the rate of the features.

    timeout (s) <= 0 disables it; progress (px): least improvement of the best error
    that counts, or half the distance from the best error to ``goal`` (px, the goal
    latch's threshold; 0, the default: not used) when that is less: a run still closing in
    on the goal latch is not stopped; desired: S* (Nv, 2) px.  After a stall stop the error first settles
    (SETTLE consecutive values within progress / 2: the robot at rest is what the
    features show, however late they are); the stop lasts until the error then
    moves away from that value by ``progress`` (the robot or the landmark was moved).
    """

    SETTLE = 4

    def __init__(self, timeout, progress, desired, goal=0.0):
        self.timeout, self.progress = float(timeout), float(progress)
        self.desired = np.asarray(desired, dtype=float)
        self.goal = float(goal)
        self.reset()

    def reset(self):
        self.best, self.since = np.inf, 0.0
        self.stopped, self.recent, self.settled = False, [], None

    def check(self, features, delta_t):
        """The reason to stop (one line), or None.

        ``features`` (Nv, 2) px measured now; delta_t (s) since the previous call's measurement.
        """
        if self.timeout <= 0:
            return None
        error = float(np.linalg.norm(np.asarray(features, dtype=float) - self.desired))
        if self.stopped:
            self.recent = (self.recent + [error])[-self.SETTLE:]
            if (self.settled is None and len(self.recent) == self.SETTLE
                    and max(self.recent) - min(self.recent) < self.progress / 2):
                self.settled = error
            if self.settled is None or abs(error - self.settled) < self.progress:
                return (f'stalled: ||S - S*|| = {error:.2f} px, no progress of {self.progress} px '
                        f'in {self.timeout} s (controller.stall_timeout)')
            self.reset()                       # moved since the stop: try again
        needed = self.progress
        if self.goal > 0:
            needed = min(needed, max(self.best - self.goal, 0.0) / 2.0)
        if error < self.best - needed:
            self.best, self.since = error, 0.0
            return None
        self.since += delta_t
        if self.since < self.timeout:
            return None
        self.stopped, self.recent = True, [error]
        return (f'stalled: ||S - S*|| = {error:.2f} px, not below {self.best - self.progress:.2f} px '
                f'for {self.timeout} s (controller.stall_timeout)')


@dataclass
class GuardedResult(VPCResult):
    """A VPCResult plus the guard's decision.

    mode: 'vpc', 'fallback', 'recovery', 'stop' or 'goal'; reason: one line; solver_status:
    the solver's own status (None when it did not run).  The numbers (cost,
    terminal_error, violations, prediction) describe the applied plan: the
    solver's, the shifted previous plan, or the recovery / stop command held over Np.
    """

    mode: str = 'vpc'
    reason: str = ''
    solver_status: object = None
    escape: object = None      # one line when an escape was tried at this step (None: not tried)


def planning_settings(settings, obstacle_margin=0.0):
    """The settings the solver plans with: obstacle, depth and occultation constraints tightened.

    d_s and vpc.min_depth grow by PLANNING_MARGIN (m), S_min/S_max shrink by PLANNING_MARGIN_PX.
    The SQP meets its constraints to about 1e-6 and sometimes stops a few 1e-6
    short; planning against tightened constraints lets the guard check the
    true ones to CONSTRAINT_TOLERANCE without rejecting such plans.
    ``obstacle_margin`` (m, vpc.obstacle_planning_margin) is added to d_s too: room for
    the base's arcs between the sampling instants, where (10) is not checked, and for
    a robot executing the plan late or in shorter pieces than T_s.
    """
    return replace(settings, safety_distance=settings.safety_distance + PLANNING_MARGIN + obstacle_margin,
                   min_depth=settings.min_depth + PLANNING_MARGIN,
                   s_min=tuple(np.asarray(settings.s_min, dtype=float) + PLANNING_MARGIN_PX),
                   s_max=tuple(np.asarray(settings.s_max, dtype=float) - PLANNING_MARGIN_PX))


def _takes(function, keyword):
    """Whether ``function`` takes the keyword argument ``keyword`` (False when it cannot be told)."""
    try:
        params = inspect.signature(function).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == keyword or p.kind is p.VAR_KEYWORD for p in params)


def _first_line(text):
    lines = str(text).strip().splitlines()
    return lines[0] if lines else ''


def _worst(values):
    """(index tuple, value) of the smallest entry, NaN counting as the smallest."""
    flat = np.where(np.isnan(values), -np.inf, values)
    index = np.unravel_index(int(np.argmin(flat)), flat.shape)
    return index, float(values[index])


def safety_clearance(obstacles, settings, xy=(0.0, 0.0)):
    """Clearance (No,) m of point xy to each circle's safety zone: distance - (d_s + r_o + r_r)."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    dist = np.linalg.norm(obstacles[:, :2] - np.asarray(xy, dtype=float), axis=1)
    return dist - (settings.safety_distance + obstacles[:, 2] + settings.robot_radius)


class SafeController:
    """A VPC solver behind checks, fallback, recovery and stop (module docstring).

    solver: a VPCSolver (``solve``, ``settings``, ``problem.evaluate``, ``reset``,
    ``_previous``, ``is_cold``); delta_t: sampling period T_s (s); settings: defaults to
    ``solver.settings``; max_fallbacks: consecutive fallbacks allowed (default Np);
    stall: a :class:`Stall` watchdog (default none); goal_threshold (px): the goal latch
    (module docstring; default none); escape: a :class:`vpc_ros.core.escape.Escape` (default
    none): at a cold start and when progress stalls, the solver also solves from its
    candidate plans and the best acceptable result is kept (with vpc.time_budget B, over
    the next steps, B per step after the solve: Escape.improve); the stall watchdog starts
    again when a candidate is adopted.
    """

    def __init__(self, solver, delta_t, settings=None, max_fallbacks=None, stall=None,
                 goal_threshold=None, escape=None):
        self.solver = solver
        self.stall = stall
        self.escape = escape
        self.settings = settings if settings is not None else solver.settings
        self.delta_t = float(delta_t)
        st = self.settings
        self.lower = np.asarray(st.bounds.lower, dtype=float)
        self.upper = np.asarray(st.bounds.upper, dtype=float)
        self.n_u = len(self.lower)
        self.goal_threshold = None if goal_threshold is None else float(goal_threshold)
        self.max_fallbacks = st.prediction_horizon if max_fallbacks is None else max_fallbacks
        self._goal = False         # the goal latch
        # a solver without VPCSolver.solve's shift keyword: one step per call; without its
        # deadline keyword: no deadline (IBVS: a closed-form law)
        self._solver_shifts = _takes(solver.solve, 'shift')
        self._solver_deadline = _takes(solver.solve, 'deadline')
        self._plan = None          # (Nc, n_u) plan whose first input was applied at the last step
        self._fallbacks = 0
        self._margins = None       # (prediction, obstacles, their margins) of the last check

    def reset(self):
        """Forget the previous plan, the solver's warm start, the goal latch and the stall history."""
        self._plan = None
        self._goal = False
        self._fallbacks = 0
        self.solver.reset()
        if self.stall is not None:
            self.stall.reset()
        if self.escape is not None:
            self.escape.reset()

    @property
    def at_goal(self):
        """True while the goal latch holds (mode 'goal', the zero command)."""
        return self._goal

    def release_goal(self):
        """Leave the goal latch: the next step plans again (a better estimate shows S* not reached)."""
        self._goal = False

    # -- checks ----------------------------------------------------------------------------

    def in_bounds(self, q):
        """True when every input of q (..., n_u) is finite and within the bounds."""
        q = np.asarray(q, dtype=float)
        return bool(q.size and q.shape[-1] == self.n_u and np.all(np.isfinite(q))
                    and np.all(q >= self.lower) and np.all(q <= self.upper))

    def margins(self, prediction, obstacles):
        """Constraint margins of a predicted horizon against the true settings (>= 0 when met).

        Returns {'depth': (Np, Nv) m, 'obstacle': (No, Np) m, 'occultation': (Np, Nv, 2) px},
        the last two empty when their constraint is disabled; obstacles (No, 3) in the
        robot frame at k.
        """
        memo = self._margins
        if memo is not None and memo[0] is prediction and memo[1] is obstacles:
            return memo[2]                       # the same objects as the last call: checked, then reported
        st = self.settings
        xy = np.asarray(prediction.base_xy, dtype=float)
        feats = np.asarray(prediction.features, dtype=float)
        out = {'depth': np.asarray(prediction.depth, dtype=float) - st.min_depth,
               'obstacle': np.zeros((0, len(xy))), 'occultation': np.zeros((0, 1, 2))}
        if st.obstacle_enabled and len(obstacles):
            delta_s = st.safety_distance + obstacles[:, 2] + st.robot_radius
            out['obstacle'] = clearances(xy, obstacles, delta_s)[0]                      # (No, Np)
        if st.occultation_enabled:
            out['occultation'] = np.minimum(feats - np.asarray(st.s_min), np.asarray(st.s_max) - feats)
        self._margins = (prediction, obstacles, out)
        return out

    def prediction_problem(self, prediction, obstacles):
        """Why a predicted horizon breaks the obstacle, depth or occultation constraint; None if not.

        Tolerance CONSTRAINT_TOLERANCE; non-finite values count as violations.
        """
        n_p = self.settings.prediction_horizon
        xy = np.asarray(prediction.base_xy, dtype=float)
        feats = np.asarray(prediction.features, dtype=float)
        if (xy.shape != (n_p, 2) or feats.shape[:1] != (n_p,)
                or np.shape(prediction.depth)[:1] != (n_p,)):
            return f'a prediction of the wrong shape (base path {xy.shape}, expected ({n_p}, 2))'
        if not (np.all(np.isfinite(feats)) and np.all(np.isfinite(xy))):
            return 'non-finite predicted features or base path'
        m = self.margins(prediction, obstacles)
        tol = CONSTRAINT_TOLERANCE
        if not np.all(m['depth'] >= -tol):
            (p, j), value = _worst(m['depth'])
            return f'landmark point {j} {-value:.3g} m closer than vpc.min_depth at step {p + 1}'
        if not np.all(m['obstacle'] >= -tol):
            (i, p), value = _worst(m['obstacle'])
            return f'obstacle {i} safety zone entered by {-value:.3g} m at step {p + 1}'
        if not np.all(m['occultation'] >= -tol):
            (p, j, _), value = _worst(m['occultation'])
            return f'feature {j} {-value:.3g} px outside S_min/S_max at step {p + 1}'
        return None

    def violations(self, prediction, obstacles):
        """(occultation px, obstacle m, depth m): largest violation of each, 0 when met, NaN if unknown."""
        margins, out = self.margins(prediction, obstacles), []
        for name in ('occultation', 'obstacle', 'depth'):
            worst = float(margins[name].min()) if margins[name].size else 0.0   # NaN if any is
            out.append(float('nan') if np.isnan(worst) else max(0.0, -worst))
        return tuple(out)

    def _solver_problem(self, result, obstacles):
        """Why the solver's result cannot be applied; None when it can."""
        st = self.settings
        command = np.asarray(result.command, dtype=float)
        plan = np.asarray(result.sequence, dtype=float)
        if result.status == 'qp_failed':
            return 'qp_failed'
        if command.shape != (self.n_u,) or not np.all(np.isfinite(command)):
            return f'returned a non-finite command ({result.status})'
        if plan.shape != (st.control_horizon, self.n_u) or not np.all(np.isfinite(plan)):
            return f'returned a malformed plan of shape {plan.shape} ({result.status})'
        if not np.array_equal(command, plan[0]):
            return 'returned a command that is not the first input of its plan'
        if not self.in_bounds(plan):
            return f'returned inputs outside the input bounds ({result.status})'
        if result.status == 'cold_start':
            return 'cold_start: the time budget ran out before its first plan for this problem'
        detail = self.prediction_problem(result.prediction, obstacles)
        return f'{result.status}: predicts {detail}' if detail else None

    # -- results ---------------------------------------------------------------------------

    def _evaluate(self, plan, args):
        """Evaluation of a plan (Nc, n_u) for the measurements, or None if that fails."""
        if args is None:
            return None
        try:
            return self.solver.problem.evaluate(plan, *args, derivatives=False)
        except Exception:                      # a broken model or inputs: nothing to report
            return None

    def _result(self, mode, reason, plan, ev, obstacles, start, solver_status=None, iterations=0):
        """A GuardedResult for a plan (Nc, n_u) and its evaluation (None: unknown)."""
        st = self.settings
        plan = np.asarray(plan, dtype=float).reshape(st.control_horizon, self.n_u)
        nan = float('nan')
        if ev is None:
            nv = len(self.solver.problem.s_star) if hasattr(self.solver, 'problem') else 0
            prediction = Prediction(np.zeros((0, nv, 2)), np.zeros((0, nv)), np.zeros((0, 2)),
                                    np.zeros((0, 3)))
            cost = term_error = nan
            feasible, viol = None, (nan, nan, nan)
        else:
            prediction, cost, term_error = ev.prediction, float(ev.cost), float(ev.terminal_error)
            viol = self.violations(prediction, obstacles)
            feasible = bool(term_error <= st.terminal_threshold + 1e-6) if st.terminal_enabled else None
        word = 'stopped' if mode == 'stop' else mode
        status = reason if mode == 'goal' else f'{word}: {reason}'
        return GuardedResult(
            command=plan[0].copy(), sequence=plan.copy(), prediction=prediction, cost=cost,
            terminal_error=term_error, terminal_feasible=feasible, occultation_violation=viol[0],
            obstacle_violation=viol[1], depth_violation=viol[2], iterations=iterations,
            solve_time_ms=1e3 * (time.perf_counter() - start), status=status,
            mode=mode, reason=reason, solver_status=solver_status)

    def _stop(self, reason, args, start, solver_status=None, iterations=0):
        self._plan = None
        self._fallbacks = 0
        previous = getattr(self.solver, '_previous', None)
        if previous is not None and not self.in_bounds(previous):
            self.solver.reset()                # a broken warm start; a sound one is kept:
        zero = np.zeros((self.settings.control_horizon, self.n_u))   # (the robot stands: the unshifted
        obstacles = args[3] if args else np.zeros((0, 3))      # warm start is the right guess)
        return self._result('stop', reason, zero, self._evaluate(zero, args), obstacles, start,
                            solver_status, iterations)

    # -- the control step ------------------------------------------------------------------

    def solve(self, features, depth, joints, obstacles=(), elapsed=None, deadline=None):
        """One guarded control step; the arguments of VPCSolver.solve, ``elapsed`` and ``deadline``.

        features (Nv, 2) px, depth (Nv,) m; joints: theta_p, or (theta_p, theta_t) (rad);
        obstacles (No, 3) [x, y, r] in the robot frame at k (m).  elapsed (s): time since
        the previous call's measurement (e.g. image-stamp differences); None means one T_s.
        The warm start and the fallback plan are shifted by round(elapsed / T_s) whole steps
        (0: the same plan again), and the stall watchdog counts elapsed seconds.  deadline: the
        time.perf_counter() instant the solve must end by (VPCSolver.solve; default: the
        solver's vpc.time_budget from its own start), e.g. a message's arrival plus the budget.
        """
        start = time.perf_counter()
        try:
            joints = np.asarray(joints, dtype=float)
            if joints.size not in (1, 2):
                raise ValueError(f'joints must be theta_p or (theta_p, theta_t); got {joints.size} values')
            joints = float(joints.reshape(-1)[0]) if joints.size == 1 else tuple(float(j) for j in joints)
            args = (np.asarray(features, dtype=float), np.asarray(depth, dtype=float), joints,
                    np.asarray(obstacles, dtype=float).reshape(-1, 3))
            elapsed = self.delta_t if elapsed is None else float(elapsed)
        except (TypeError, ValueError) as exc:
            args = None
            result = self._stop(f'malformed measurements: {_first_line(exc)}', args, start)
        else:
            if not (np.isfinite(elapsed) and elapsed >= 0.0):
                result = self._stop(f'elapsed time {elapsed} s since the previous measurement is not a '
                                    f'finite number >= 0', args, start)
            else:
                result = self._step(args, start, elapsed, deadline)
        if result.mode != 'stop' and not self.in_bounds(result.command):
            result = self._stop(f'final guard: {result.mode} command {list(result.command)} is '
                                f'non-finite or outside the input bounds', args, start)
        return result

    def _step(self, args, start, elapsed, deadline=None):
        st = self.settings
        features, depth, joints, obstacles = args
        if self._goal:
            return self._at_goal(args, start)
        if not (np.all(np.isfinite(obstacles)) and np.all(obstacles[:, 2] >= 0)):
            return self._stop('non-finite obstacle or negative radius', args, start)
        if st.obstacle_enabled and len(obstacles):
            clearance = safety_clearance(obstacles, st)
            if np.any(clearance < -ZONE_TOLERANCE):
                return self._recover(obstacles, clearance, args, start)
        if not (np.all(np.isfinite(features)) and np.all(np.isfinite(depth)) and np.all(np.isfinite(joints))):
            return self._stop('non-finite feature, depth or joint angle', args, start)
        if np.any(depth <= 0):
            return self._stop('a landmark point at non-positive depth', args, start)
        if self.goal_threshold is not None and hasattr(self.solver, 'problem') and \
                features.shape == np.shape(self.solver.problem.s_star) and \
                float(np.linalg.norm(features - self.solver.problem.s_star)) < self.goal_threshold:
            self._goal = True
            return self._at_goal(args, start)
        stalled = self.stall.check(features, elapsed) if self.stall is not None else None
        if stalled:
            return self._stop(stalled, args, start)
        shift = int(round(elapsed / self.delta_t))
        result, status, iterations, escaped = None, None, 0, None
        try:
            more = {'shift': shift} if self._solver_shifts else {}
            if deadline is not None and self._solver_deadline:
                more['deadline'] = deadline
            cold = getattr(self.solver, 'is_cold', True)
            result = self.solver.solve(features, depth, joints, obstacles, **more)
            if self.escape is not None and (self.escape.due(features, elapsed, cold) or self.escape.pending):
                tried = result
                budget = self.solver.settings.time_budget    # the escape's work fits in what is left
                result, escaped = self.escape.improve(
                    self.solver, args, result, lambda r: self._solver_problem(r, obstacles) is None,
                    deadline=time.perf_counter() + budget if budget > 0 else None, shift=shift)
                if result is not tried and self.stall is not None:
                    self.stall.reset()             # a new plan: progress is measured from here
            status, iterations = result.status, int(result.iterations)
            why = self._solver_problem(result, obstacles)
        except Exception as exc:               # the guard's purpose: no solver fault escapes
            why = f'raised {type(exc).__name__}: {_first_line(exc)}'
        if why is None:
            self._plan = np.array(result.sequence, dtype=float)
            self._fallbacks = 0
            values = {f.name: getattr(result, f.name) for f in fields(VPCResult)}
            occ, obs, dep = self.violations(result.prediction, obstacles)   # against the true d_s ...
            values.update(occultation_violation=occ, obstacle_violation=obs, depth_violation=dep,
                          solve_time_ms=1e3 * (time.perf_counter() - start))
            reason = str(status)
            if status == 'constraints_violated':
                reason += ' (planning margin only: the constraints hold)'
            return GuardedResult(**values, mode='vpc', reason=reason, solver_status=status, escape=escaped)
        plan, ev, refused = self._shifted_plan(args, shift)
        if plan is None:
            return self._stop(f'solver {why}; no fallback: {refused}', args, start, status, iterations)
        self._plan = plan
        self._fallbacks += 1
        if hasattr(self.solver, '_previous') and status not in ('cold_start', 'time_budget'):
            self.solver._previous = plan.copy()        # warm start: the plan being executed
        steps = 'one step' if shift == 1 else f'{shift} steps'
        return self._result('fallback', f'solver {why}; previous plan shifted by {steps} '
                            f'({self._fallbacks} in a row)', plan, ev, obstacles, start, status,
                            iterations)

    def _at_goal(self, args, start):
        """The goal latch's result: mode 'goal', status 'goal reached', the zero command."""
        self._plan = None
        self._fallbacks = 0
        zero = np.zeros((self.settings.control_horizon, self.n_u))
        obstacles = args[3] if args else np.zeros((0, 3))
        return self._result('goal', 'goal reached', zero, self._evaluate(zero, args), obstacles, start)

    def _shifted_plan(self, args, shift=1):
        """(plan, evaluation, None) of the previous plan shifted, or (None, None, why not).

        Shifted by ``shift`` steps, its last input repeated (0: the same plan).
        """
        if self._plan is None:
            return None, None, 'no previous plan'
        if self._fallbacks >= self.max_fallbacks:
            return None, None, f'{self._fallbacks} fallbacks in a row, the previous plan is used up'
        shift = min(shift, len(self._plan))
        plan = np.vstack((self._plan[shift:], np.repeat(self._plan[-1:], shift, axis=0)))
        if not self.in_bounds(plan):
            return None, None, 'the previous plan is outside the input bounds'
        ev = self._evaluate(plan, args)
        if ev is None:
            return None, None, 'the previous plan cannot be evaluated'
        problem = self.prediction_problem(ev.prediction, args[3])
        if problem:
            return None, None, f'the shifted previous plan predicts {problem}'
        return plan, ev, None

    # -- recovery from inside a safety zone --------------------------------------------------

    def _recover(self, obstacles, clearance, args, start):
        """Recovery (or stop) for O_r inside safety zones (clearance (No,) m)."""
        self._plan = None
        self._fallbacks = 0
        self.solver.reset()
        inside = np.flatnonzero(clearance < -ZONE_TOLERANCE)
        where = 'inside the safety zone of obstacle ' + ', '.join(
            f'{i} (clearance {clearance[i]:.3f} m)' for i in inside)
        if not self.in_bounds(np.zeros(self.n_u)):
            return self._stop(f'{where}; recovery needs 0 within the v, omega_r and pan velocity '
                              f'bounds', args, start)
        command, how = recovery_command(obstacles, inside, self.settings, self.delta_t)
        if command is None:
            return self._stop(f'{where}; {how}', args, start)
        command = np.append(command, np.zeros(self.n_u - 3))          # omega_t = 0
        plan = np.tile(command, (self.settings.control_horizon, 1))
        return self._result('recovery', f'{where}: {how}', plan, self._evaluate(plan, args), obstacles,
                            start)


def _exit_length(m, centres, radii):
    """Distance along unit m from O_r until the point is outside every circle (centres, radii)."""
    b = centres @ m
    disc = b**2 - np.einsum('ij,ij->i', centres, centres) + radii**2
    return float(np.max(b + np.sqrt(np.maximum(disc, 0.0)), initial=0.0))


def _segment_clearance(m, length, centres, radii):
    """Least clearance (No,) to circles (centres, radii) along the segment from O_r to length * m."""
    s = np.clip(centres @ m, 0.0, length)
    return np.linalg.norm(s[:, None] * m - centres, axis=1) - radii


def recovery_command(obstacles, inside, settings, delta_t):
    """(command [v, omega_r, 0], what it does) out of the safety zones ``inside``; (None, why) if none.

    obstacles (No, 3) in the robot frame at k (O_r at the origin, heading +x);
    inside: indices of the zones that hold O_r; the bounds hold 0.  A motion
    direction m is usable when it moves away from every violated centre
    (m . c_i / |c_i| <= -kappa) and the straight segment until EXIT_MARGIN
    outside them nowhere gets closer to another zone's centre than O_r is now
    when that zone is entered (a zone not entered stays not entered).
    """
    lo, hi = settings.bounds.lower, settings.bounds.upper
    radii = settings.safety_distance + obstacles[:, 2] + settings.robot_radius
    centres = obstacles[:, :2]
    others = np.setdiff1d(np.arange(len(obstacles)), inside)
    now = np.minimum(np.linalg.norm(centres[others], axis=1) - radii[others], 0.0)
    dist = np.linalg.norm(centres[inside], axis=1)
    units = centres[inside][dist > 1e-9] / dist[dist > 1e-9, None]   # a centre at O_r: any way is out
    angles = 2.0 * np.pi * np.arange(HEADINGS) / HEADINGS
    grid = np.column_stack((np.cos(angles), np.sin(angles)))
    away = np.min(-(grid @ units.T), axis=1, initial=1.0)              # (HEADINGS,)
    best = float(away.max())
    if best <= 0.0:
        return None, 'surrounded: no direction moves away from every violated zone'
    kappa = 0.5 * best

    def exit_segment(m):
        """(length to EXIT_MARGIN outside the violated zones, whether the way avoids the others)."""
        length = _exit_length(m, centres[inside], radii[inside] + EXIT_MARGIN)
        seg = _segment_clearance(m, length, centres[others], radii[others])
        return length, bool(np.all(seg >= now - 1e-12))

    # motions the v bound allows: (sign of v, bound, heading offset of the motion)
    motions = [(s, b, off) for s, b, off in ((1.0, hi[0], 0.0), (-1.0, lo[0], np.pi)) if s * b > 0]
    for sign, bound, _ in motions:          # drive straight if the current direction leads out
        m = np.array([sign, 0.0])
        if float(np.min(-(units @ m), initial=1.0)) >= kappa:
            length, clear = exit_segment(m)
            if clear:       # even steps that end exactly EXIT_MARGIN outside
                steps = np.ceil(length / (RECOVERY_SPEED * abs(bound) * delta_t) - 1e-9)
                speed = length / (max(steps, 1.0) * delta_t)
                word = 'forward' if sign > 0 else 'backward'
                return np.array([sign * speed, 0.0, 0.0]), f'driving {word} out at {speed:.3f} m/s'
    best_time, best_turn = np.inf, None     # else turn in place toward the quickest way out
    for m, angle, value in zip(grid, angles, away):
        if value < 1.5 * kappa or not exit_segment(m)[1]:
            continue
        for _, _, offset in motions:
            phi = (angle - offset + np.pi) % (2.0 * np.pi) - np.pi     # heading change in (-pi, pi]
            for turn in (phi, phi - np.copysign(2.0 * np.pi, phi)):
                rate = hi[1] if turn > 0 else -lo[1]
                if rate > 0 and abs(turn) / rate < best_time:
                    best_time, best_turn = abs(turn) / rate, turn
    if best_turn is None:
        return None, 'no way out: every exit crosses another safety zone or needs a forbidden turn'
    rate = hi[1] if best_turn > 0 else -lo[1]
    omega = np.copysign(min(abs(best_turn) / delta_t, rate), best_turn)
    return (np.array([0.0, omega, 0.0]),
            f'turning in place by {np.degrees(best_turn):+.1f} deg toward the way out')
