"""Escape from local minima at obstacles: initial plans along coarse free paths, in other homotopy classes.

The VPC solver is a local optimiser over a non-convex free space: its warm start
decides on which side of each obstacle the plan passes.  At a cold start and when
||S - S*|| stops improving (not at every step), :class:`Escape` proposes other initial
plans and the solver solves from each of them (the same cost, the image error of eq.
(6), and the same constraints); the best result is kept (:meth:`Escape.better`: acceptable
to the guard, then the terminal constraint met or nearer, then a lower J).  Everything is
computed in the robot frame at k from what the sensors report, without a map or
localisation:

1. the landmark points in the robot frame, from the features, their depths and the
   joint angles (back-projection, eq. 11 inverted);
2. a goal estimate: the camera pose in the robot frame whose projection of those
   points is S* (a three-parameter least-squares fit), and the base position behind it
   (pan at 0);
3. coarse free paths to that position through the sensed circles inflated by
   r_r + d_s + PATH_MARGIN (:func:`vpc_ros.core.passage.shortest_passage`): the
   shortest one and, for each of the first FLIPS obstacles it runs along, the shortest
   one that passes that obstacle on its other side (a wall of blocked discs from the
   obstacle outward through the side the shortest path takes);
4. each path as Nc inputs (:func:`track`): pure pursuit within the v and omega_r
   bounds, turning in place at sharp corners, the pan keeping the landmark's centre
   ahead (within the pan bounds), omega_t = 0.

Units: m, rad, s, px.  Frames: the robot frame at k (O_r at the origin, x forward, y
left), the camera frame F_c of vpc_ros.core.camera.
"""

import collections
import math
import time

import numpy as np
import scipy.optimize

from vpc_ros.core.camera import back_project, pose_matrix, world_to_camera
from vpc_ros.core.passage import segment_clearance, shortest_passage

PATH_MARGIN = (0.08, 0.02)   # m beyond r_r + d_s: the paths' inflation, the second when the first has none
RESOLUTION = 0.05            # m, grid of the coarse paths
FLIPS = 2                    # obstacles along the shortest path passed on their other side too
WALL_DISC = 0.08             # m, radius of the discs of a flipping wall (spaced by this)
WALL_LENGTH = 4.0            # m, length of a flipping wall
LOOKAHEAD = 0.35             # m, pure pursuit
TURN_IN_PLACE = 0.7          # rad: a heading error beyond this turns in place
ARRIVED = 0.03               # m from the path's end: the tracker stops
GAIN = 0.05                  # relative: a candidate must lower the terminal error or J this much (better)
PIECE_PRIOR = 0.010          # s, a piece of plan making (goal estimate, path, tracking) until one is timed
PIECES = 5                   # the latest pieces of a kind whose longest is the next one's expected time
AFTER = {None: 'goal', 'goal': 'path', 'path': 'tracking', 'tracking': 'path'}   # the piece after each
STARVED = 10                 # calls in a row without time for any of its work end an attempt
BACKOFF = 8.0                # after attempts that keep the warm start, the wait doubles up to this x


def landmark_points(features, depth, joints, mounting, focal_length):
    """The landmark points (Nv, 3) m in the robot frame at k (z up) from S, z and the joints.

    features (Nv, 2) px, depth (Nv,) m, joints theta_p or (theta_p, theta_t) rad.
    """
    theta_p, theta_t = (tuple(np.ravel(joints)) + (0.0,))[:2]
    camera = mounting.camera_matrix(np.array([0.0, 0.0, 0.0, theta_p, theta_t]))   # robot <- camera
    points = back_project(features, depth, focal_length)
    return points @ camera[:3, :3].T + camera[:3, 3]


def goal_camera_pose(points, desired, mounting, focal_length, tilt=0.0, guess=(0.0, 0.0, 0.0)):
    """([x_c, y_c, theta_c] robot frame, rms image residual px): the camera pose that sees ``points`` as S*.

    points (Nv, 3) m in the robot frame; desired S* (Nv, 2) px; the optical axis tilted
    by ``tilt`` (rad).  Least squares from ``guess`` and from a pose facing the points;
    (None, inf) when a point would be behind that camera.
    """
    desired = np.asarray(desired, dtype=float).reshape(-1, 2)

    def residual(pose):
        cam = world_to_camera(pose_matrix(pose, mounting.height, tilt), points)
        z = np.maximum(cam[:, 2], 1e-3)
        return (focal_length * cam[:, :2] / z[:, None] - desired).ravel()

    centre = points[:, :2].mean(axis=0)
    facing = np.array([0.0, 0.0, np.arctan2(centre[1], centre[0])])
    best = None
    for start in (np.asarray(guess, dtype=float), facing):
        fit = scipy.optimize.least_squares(residual, start, method='lm', max_nfev=200)
        if best is None or fit.cost < best.cost:
            best = fit
    cam = world_to_camera(pose_matrix(best.x, mounting.height, tilt), points)
    if np.any(cam[:, 2] <= 0):
        return None, np.inf
    return best.x, float(np.sqrt(2.0 * best.cost / desired.size))


def base_behind(camera_pose, mounting):
    """The base position (2,) m whose camera is at ``camera_pose`` [x_c, y_c, theta_c] with the pan at 0."""
    x, y, th = camera_pose
    back = mounting.delta_rp + mounting.c_x
    return np.array([x - back * np.cos(th) + mounting.c_y * np.sin(th),
                     y - back * np.sin(th) - mounting.c_y * np.cos(th)])


def touched(path, circles, inflation, tolerance):
    """Indices of the circles whose inflated edge the path passes within ``tolerance`` (m), in path order."""
    order = []
    grown = np.column_stack((circles[:, :2], circles[:, 2] + inflation))
    for a, b in zip(path[:-1], path[1:]):
        near = np.flatnonzero(segment_clearance(a, b, grown) < tolerance)
        ahead = (grown[near, :2] - a) @ (b - a)
        for i in near[np.argsort(ahead)]:
            if i not in order:
                order.append(int(i))
    return order


def flipping_wall(path, circle, inflation, start, goal):
    """Blocked discs (M, 3) from ``circle`` outward through the side of it that ``path`` takes.

    Discs over the start or the goal are left out (the path must still reach them).
    """
    centre = circle[:2]
    gaps = [(float(np.min(segment_clearance(a, b, circle[None]))), a, b) for a, b in zip(path[:-1], path[1:])]
    _, a, b = min(gaps, key=lambda g: g[0])
    ab = b - a
    t = np.clip((centre - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    side = a + t * ab - centre
    if np.linalg.norm(side) < 1e-9:
        side = np.array([-ab[1], ab[0]])
    side = side / np.linalg.norm(side)
    along = np.arange(0.0, WALL_LENGTH, WALL_DISC) + circle[2]
    discs = np.column_stack((centre + along[:, None] * side, np.full(along.size, WALL_DISC)))
    clear = ((np.linalg.norm(discs[:, :2] - start, axis=1) > WALL_DISC + inflation)
             & (np.linalg.norm(discs[:, :2] - goal, axis=1) > WALL_DISC + inflation))
    return discs[clear]


def candidate_paths(goal, obstacles, inflation, flips=FLIPS):
    """[(name, path (n, 2))]: the shortest free path from O_r to ``goal`` and its flipped variants.

    goal (2,) m and obstacles (No, 3) [x, y, r] in the robot frame; inflation (m):
    r_r + d_s.  Paths keep inflation + PATH_MARGIN[0] from the circles, or + PATH_MARGIN[1]
    when no such path exists; a circle that would hold O_r or the goal is shrunk to leave
    them 1 mm outside (the robot parked at d_s: the path starts by leaving the zone).
    Empty when no path exists.
    """
    return list(iter_candidate_paths(goal, obstacles, inflation, flips))


def iter_candidate_paths(goal, obstacles, inflation, flips=FLIPS):
    """candidate_paths one path at a time (each a grid search, computed when asked for)."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    origin, goal = np.zeros(2), np.asarray(goal, dtype=float)
    room = np.minimum(np.linalg.norm(obstacles[:, :2], axis=1),
                      np.linalg.norm(obstacles[:, :2] - goal, axis=1)) - 1e-3
    for margin in PATH_MARGIN:
        grown = np.column_stack((obstacles[:, :2], np.minimum(obstacles[:, 2] + inflation + margin, room)))
        index = np.flatnonzero(grown[:, 2] > 0)           # the sensed obstacles' numbers
        grown = grown[index]
        first = shortest_passage(origin, goal, grown, 0.0, resolution=RESOLUTION)
        if first is not None:
            break
    if first is None:
        return
    yield 'shortest path', first
    for i in touched(first, grown, 0.0, 0.5 * RESOLUTION + 1e-3)[:flips]:
        wall = flipping_wall(first, grown[i], inflation, origin, goal)
        other = shortest_passage(origin, goal, grown, 0.0, resolution=RESOLUTION, blocked=wall)
        if other is not None:
            yield f'obstacle {index[i]} on its other side', other


def track(path, target, joints, bounds, delta_t, n_c, lookahead=LOOKAHEAD):
    """Nc inputs (n_c, n_u) that drive O_r along ``path`` (n, 2) from the robot frame's origin.

    Pure pursuit at ``lookahead`` m within the v and omega_r bounds (v = 0 and a turn
    in place when the heading error exceeds TURN_IN_PLACE), stopping ARRIVED m from the
    end; the pan turns the optical axis towards ``target`` (2,) m (the landmark's centre)
    within its bounds; omega_t (a 4th input when the bounds have 4 values) is 0.
    The motion is the exact arc of eq. (2) over each period.
    """
    lo, hi = np.asarray(bounds.lower, dtype=float), np.asarray(bounds.upper, dtype=float)
    path = np.asarray(path, dtype=float)
    seg = np.diff(path, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate(([0.0], np.cumsum(lengths)))
    total = cum[-1]

    def point_at(s):
        s = min(max(s, 0.0), total)
        i = min(int(np.searchsorted(cum, s, side='right')) - 1, len(seg) - 1)
        return path[i] + (s - cum[i]) / max(lengths[i], 1e-12) * seg[i]

    def progress_of(p, s_from):
        """Arc length of the point of the path nearest p, not behind s_from."""
        t = np.clip(np.einsum('ij,ij->i', p - path[:-1], seg) / np.maximum(lengths ** 2, 1e-24), 0.0, 1.0)
        at = cum[:-1] + t * lengths
        gap = np.linalg.norm(path[:-1] + t[:, None] * seg - p, axis=1)
        gap[at < s_from - 1e-9] = np.inf
        return float(at[int(np.argmin(gap))]) if np.isfinite(gap).any() else s_from

    def drive(x, y, th, v, w):
        """The exact arc of the base over one period (kinematics.step, in scalars)."""
        a = w * delta_t
        chord = v * delta_t * (math.sin(a / 2.0) / (a / 2.0) if abs(a) > 1e-9 else 1.0)
        return x + chord * math.cos(th + a / 2.0), y + chord * math.sin(th + a / 2.0), th + a

    x, y, th, pan = 0.0, 0.0, 0.0, float(np.ravel(joints)[0])
    plan = np.zeros((n_c, lo.size))
    s = 0.0
    for k in range(n_c):
        p = np.array([x, y])
        s = progress_of(p, s)
        q = np.zeros(lo.size)
        if np.linalg.norm(path[-1] - p) > ARRIVED:
            aim = point_at(s + lookahead) if total - s > lookahead else path[-1]
            to = aim - p
            alpha = (math.atan2(to[1], to[0]) - th + math.pi) % (2.0 * math.pi) - math.pi
            if abs(alpha) > TURN_IN_PLACE:
                q[1] = alpha / delta_t
            else:
                dist = max(float(np.linalg.norm(to)), 1e-6)
                kappa = 2.0 * math.sin(alpha) / dist
                v = min(hi[0], np.linalg.norm(path[-1] - p) / delta_t)
                if abs(kappa) > 1e-9:
                    v = min(v, max(hi[1], -lo[1]) / abs(kappa))
                q[0], q[1] = v, v * kappa
        q[:2] = np.clip(q[:2], lo[:2], hi[:2])
        nx, ny, nth = drive(x, y, th, q[0], q[1])
        bearing = math.atan2(target[1] - ny, target[0] - nx) - nth
        want = (bearing - pan + math.pi) % (2.0 * math.pi) - math.pi
        q[2] = np.clip(want / delta_t, lo[2], hi[2])
        plan[k] = np.clip(q, lo, hi)
        x, y, th = drive(x, y, th, plan[k, 0], plan[k, 1])
        pan += plan[k, 2] * delta_t
    return plan


class Escape:
    """When to try other initial plans, which ones, and which result to keep (module docstring).

    mounting, focal_length (px): the camera; desired: S* (Nv, 2) px; delta_t: T_s (s);
    settings: the solver's VPCSettings (bounds, Nc, d_s, r_r); stall_time (s): an
    escape is due when ||S - S*|| has not improved by ``progress`` (px) for this long,
    and at a cold start.  Each attempt that keeps the warm start doubles that wait (up to
    BACKOFF times), an adopted plan or progress sets it back.
    """

    def __init__(self, mounting, focal_length, desired, delta_t, settings, stall_time, progress):
        self.mounting, self.focal_length = mounting, float(focal_length)
        self.desired = np.asarray(desired, dtype=float).reshape(-1, 2)
        self.delta_t, self.settings = float(delta_t), settings
        self.stall_time, self.progress = float(stall_time), float(progress)
        self.reset()

    def reset(self):
        """Forget the progress history and any attempt under way (the next call at a cold start tries)."""
        self.best, self.since, self.wait = np.inf, 0.0, self.stall_time
        self._attempt = None
        self._pieces = collections.defaultdict(lambda: collections.deque(maxlen=PIECES))   # kind -> s
        self._iteration = 0.0     # s, the longest SQP iteration of the last solve from a plan

    def _piece_time(self, kind):
        """The time (s) the next piece of plan making of ``kind`` is expected to take."""
        return max(self._pieces[kind]) if self._pieces[kind] else PIECE_PRIOR

    def due(self, features, elapsed, cold):
        """Whether to try now: a cold start, or no progress of ``progress`` px for the wait (s).

        features (Nv, 2) px; elapsed (s) since the previous call.  The wait is stall_time,
        doubled by each attempt that kept the warm start (class docstring).
        """
        error = float(np.linalg.norm(np.asarray(features, dtype=float) - self.desired))
        if error < self.best - self.progress:
            self.best, self.since, self.wait = error, 0.0, self.stall_time
            return cold
        self.since += float(elapsed)
        if cold or self.since >= self.wait:
            self.since = 0.0
            return True
        return False

    def plans(self, features, depth, joints, obstacles):
        """Candidate initial plans for these measurements, made one piece of work at a time.

        A generator: 'goal' after the goal estimate and 'path' after each free path (work
        done, no plan yet), then (name, plan (Nc, n_u)) once the path is tracked.
        """
        st = self.settings
        joints_t = tuple(np.ravel(joints)) + (0.0,)
        points = landmark_points(features, depth, joints, self.mounting, self.focal_length)
        pose, _ = goal_camera_pose(points, self.desired, self.mounting, self.focal_length, joints_t[1])
        if pose is None:
            return
        goal = base_behind(pose, self.mounting)
        target = points[:, :2].mean(axis=0)
        yield 'goal'
        for name, path in iter_candidate_paths(goal, obstacles, st.robot_radius + st.safety_distance):
            yield 'path'
            yield name, track(path, target, joints, st.bounds, self.delta_t, st.control_horizon)

    @staticmethod
    def better(trial, best, acceptable):
        """Whether solver result ``trial`` beats ``best`` (a tie stays with ``best``).

        Acceptable to the guard first, then the terminal constraint (8) met; when neither
        meets it, a terminal error ||S_hat(k+Np) - S*|| lower by GAIN (the solver's own
        priority: the elastic constraint's penalty outweighs the cost); then a cost J lower
        by GAIN.
        """
        rank = [(not acceptable(r), r.terminal_feasible is False) for r in (trial, best)]
        if rank[0] != rank[1]:
            return rank[0] < rank[1]
        if rank[0][0]:
            return False
        if rank[0][1]:
            if trial.terminal_error < (1.0 - GAIN) * best.terminal_error:
                return True
            if trial.terminal_error > (1.0 + GAIN) * best.terminal_error:
                return False
        return float(trial.cost) < (1.0 - GAIN) * float(best.cost)

    @property
    def pending(self):
        """Whether an attempt is under way (it goes on at the next call of improve)."""
        return self._attempt is not None

    def improve(self, solver, args, result, acceptable, deadline=None, shift=1):
        """(result, note): the best of ``result`` and the solves from each candidate plan.

        solver: the VPCSolver that just returned ``result`` for ``args`` (features, depth,
        joints, obstacles); acceptable(result) -> bool (the guard's check).  deadline: a
        time.perf_counter() instant, or None: the whole attempt now.  With a deadline the
        attempt is made in turn over the following calls, each with ``args`` and ``shift``
        (sampling periods since the previous call) of its own step: a piece of work (the
        goal estimate, a path and its tracking, a solve from a plan, to the deadline)
        starts only when it can end in time, judging by the longest of the latest pieces of
        its kind and the longest iteration of this step's solve and of the last solve from a
        plan; a plan made k steps ago starts shifted by k; an attempt
        that finds no time for STARVED calls in a row is given up.  A solve is kept when it
        beats this step's best (cut short or not: the solver goes on from it).  The solver
        is left in the state of the kept solve.  note: one line on what was done.
        """
        limit = np.inf if deadline is None else deadline
        attempt = self._attempt
        if attempt is None:
            attempt = self._attempt = _Attempt(iter(self.plans(*args)))
        else:
            attempt.steps += int(shift)
        best, best_state, adopted, idle = result, solver.state(), None, True
        try:
            while attempt.work_left():
                now = time.perf_counter()
                if attempt.ready:
                    if now + max(solver.longest_iteration, self._iteration) >= limit:
                        break
                    idle = False
                    name, plan, made = attempt.ready.pop(0)
                    lag = min(attempt.steps - made, len(plan) - 1)     # made lag steps ago: shifted
                    plan = np.concatenate((plan[lag:], np.repeat(plan[-1:], lag, axis=0)))
                    attempt.solved += 1
                    try:
                        trial = solver.solve_from(plan, *args, deadline=deadline)
                        self._iteration = solver.longest_iteration
                    except (ValueError, np.linalg.LinAlgError):
                        trial = None
                    if trial is not None and self.better(trial, best, acceptable):
                        best, best_state, adopted = trial, solver.state(), name
                        attempt.adopted = True
                    solver.restore(best_state)
                else:
                    kind = AFTER[attempt.last]
                    if now + self._piece_time(kind) >= limit:
                        break
                    idle = False
                    made = next(attempt.plans, False)
                    self._pieces[kind].append(time.perf_counter() - now)
                    if made is False:
                        attempt.plans = None
                    elif isinstance(made, str):
                        attempt.last = made
                    else:
                        attempt.ready.append((*made, attempt.steps))
                        attempt.made, attempt.last = attempt.made + 1, 'tracking'
        except (ValueError, np.linalg.LinAlgError) as exc:
            solver.restore(best_state)
            self._attempt = None
            return best, f'no candidate plans ({type(exc).__name__})'
        attempt.idle = attempt.idle + 1 if idle else 0
        if attempt.idle >= STARVED:
            self._attempt = None
            note = (f'given up: {STARVED} steps without time for its work '
                    f'({attempt.made} plans made, {attempt.solved} solved)')
        elif attempt.work_left():
            note = f'under way: {attempt.made} plans made, {attempt.solved} solved'
        else:
            self._attempt = None
            backoff = min(2.0 * self.wait, BACKOFF * self.stall_time)
            self.wait = self.stall_time if attempt.adopted else backoff
            if not attempt.made:
                note = 'tried: no free path to the goal estimate'
            elif attempt.adopted:
                note = f'tried {attempt.made} plans, one adopted at an earlier step'
            else:
                note = f'tried {attempt.made} plans, kept the warm start (cost {result.cost:.0f} px^2)'
        if adopted is not None:
            return best, (f'adopted the plan along the {adopted} (cost {best.cost:.0f} px^2, '
                          f'the warm start {result.cost:.0f}), {attempt.made} tried')
        return result, note


class _Attempt:
    """An escape attempt under way: plans still to make and to solve (Escape.improve)."""

    def __init__(self, plans):
        self.plans = plans        # Escape.plans' generator (None once exhausted)
        self.ready = []           # (name, plan (Nc, n_u), self.steps when it was made) not solved yet
        self.steps = 0            # sampling periods since the attempt began
        self.made = self.solved = 0
        self.last = None          # the kind of the last piece made (AFTER: the next one's)
        self.idle = 0             # calls in a row without time for any work
        self.adopted = False

    def work_left(self):
        return self.plans is not None or bool(self.ready)
