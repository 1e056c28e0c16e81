"""A filter over the landmark points: each point's 3-D position in the robot frame (an EKF).

The landmark is static in the world, so in the robot frame F_r (x forward, y left, z up) a
point moves only with the base, over each period dt of constant [v, omega_r] along the exact
arc of :mod:`vpc_ros.core.kinematics` (a = omega_r dt, chord c = v dt sinc(a / 2)):

    p' = R_z(a)^T (p - [c cos(a / 2), c sin(a / 2), 0])          (predict, linear)
    h(p) = [f x_c / z_c, f y_c / z_c, z_c],  p_c = R_rc^T (p - t_rc)   (measure)

with the camera (R_rc, t_rc) in F_r at the measured joint angles.  Noise: ``landmark_filter.*``;
one 3 x 3 covariance per point, O(Nv) a step; a measurement the estimate cannot explain
(RESET_PROBABILITY) initialises the points again.  :class:`FilteredController` feeds a
guarded controller the estimate.  The equations and their noise terms: docs/design.md,
"The landmark filter".
"""

import numpy as np
from scipy.stats import chi2

from vpc_ros.core.camera import back_project
from vpc_ros.core.kinematics import sinc

RESET_PROBABILITY = 1e-6    # false-alarm probability of the innovation test that re-initialises


def base_motion(v, omega_r, dt):
    """(rotation R_z(a) (3, 3), translation (3,)) of the robot frame over dt (s) of [v, omega_r].

    The new F_r is the old one turned by a = omega_r dt and moved by the exact arc's chord
    (m, in the old F_r).
    """
    a = float(omega_r) * float(dt)
    chord = float(v) * float(dt) * float(sinc(a / 2.0))
    c, s = np.cos(a), np.sin(a)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot, np.array([chord * np.cos(a / 2.0), chord * np.sin(a / 2.0), 0.0])


def camera_in_robot(mounting, joints):
    """(R_rc (3, 3), t_rc (3,)): the camera frame F_c in F_r at joints theta_p or (theta_p, theta_t)."""
    joints = np.atleast_1d(np.asarray(joints, dtype=float)).ravel()
    tilt = joints[1] if len(joints) > 1 else 0.0
    matrix = mounting.camera_matrix(np.array([0.0, 0.0, 0.0, joints[0], tilt]))
    return matrix[:3, :3], matrix[:3, 3]


class LandmarkFilter:
    """EKF over the Nv landmark points in the robot frame (module docstring).

    mounting: the camera :class:`~vpc_ros.core.camera.Mounting`; focal_length f (px);
    feature_noise (px), depth_noise (relative), process_noise (m / sqrt(s)) and
    motion_noise (relative) standard deviations.  ``points`` (Nv, 3) m and ``covariance``
    (Nv, 3, 3) m^2 are None until the first :meth:`correct`; ``nis`` is the last normalised
    innovation squared (3 Nv degrees of freedom), ``resets`` counts re-initialisations
    after the first.
    """

    def __init__(self, mounting, focal_length, feature_noise=1.0, depth_noise=0.05, process_noise=0.0,
                 motion_noise=0.0):
        self.mounting = mounting
        self.f = float(focal_length)
        self.feature_noise = float(feature_noise)
        self.depth_noise = float(depth_noise)
        self.process_noise = float(process_noise)
        self.motion_noise = float(motion_noise)
        self.reset()

    def reset(self):
        """Forget the points: the next :meth:`correct` initialises them."""
        self.points = None
        self.covariance = None
        self.nis = None
        self.resets = 0

    def predict(self, v, omega_r, dt):
        """Move the points by dt (s) of constant base inputs v (m/s), omega_r (rad/s)."""
        if self.points is None or dt <= 0:
            return
        rot, trans = base_motion(v, omega_r, dt)
        self.points = (self.points - trans) @ rot
        turned = float(omega_r) * float(dt)
        variance = (self.motion_noise**2 * (trans @ trans + turned**2 * np.sum(self.points[:, :2]**2, axis=1))
                    + self.process_noise**2 * dt)
        self.covariance = rot.T @ self.covariance @ rot + variance[:, None, None] * np.eye(3)

    def measurement_noise(self, depth):
        """(Nv, 3, 3) covariance of [X, Y, z] (px^2, px^2, m^2) for depths (Nv,) m."""
        r = np.zeros((len(depth), 3, 3))
        r[:, 0, 0] = r[:, 1, 1] = self.feature_noise**2
        r[:, 2, 2] = (self.depth_noise * np.asarray(depth, dtype=float))**2
        return r

    def measure(self, joints, points=None):
        """(h (Nv, 3) [X, Y, z] in px, px, m; H (Nv, 3, 3) = d h / d p) of points in F_r at the joints."""
        rot, trans = camera_in_robot(self.mounting, joints)
        p = self.points if points is None else points
        pc = (p - trans) @ rot
        x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
        h = np.column_stack((self.f * x / z, self.f * y / z, z))
        dh = np.zeros((len(p), 3, 3))
        dh[:, 0, 0] = dh[:, 1, 1] = self.f / z
        dh[:, 0, 2] = -self.f * x / z**2
        dh[:, 1, 2] = -self.f * y / z**2
        dh[:, 2, 2] = 1.0
        return h, dh @ rot.T

    def initialise(self, features, depth, joints):
        """Points from one measurement (back-projection) with the covariance of its noise."""
        rot, trans = camera_in_robot(self.mounting, joints)
        features = np.asarray(features, dtype=float)
        depth = np.asarray(depth, dtype=float)
        pc = back_project(features, depth, self.f)
        g = np.zeros((len(depth), 3, 3))          # d p_c / d [X, Y, z]
        g[:, 0, 0] = g[:, 1, 1] = depth / self.f
        g[:, 0, 2] = features[:, 0] / self.f
        g[:, 1, 2] = features[:, 1] / self.f
        g[:, 2, 2] = 1.0
        g = rot @ g
        self.points = pc @ rot.T + trans
        self.covariance = g @ self.measurement_noise(depth) @ g.transpose(0, 2, 1)

    def correct(self, features, depth, joints):
        """Fuse one measurement: features (Nv, 2) px, depths (Nv,) m at joints (rad).

        Initialises on the first call, after a change of Nv, and when the normalised
        innovation squared exceeds the chi-square quantile of RESET_PROBABILITY.
        """
        features = np.asarray(features, dtype=float).reshape(-1, 2)
        depth = np.asarray(depth, dtype=float).reshape(-1)
        if self.points is None or len(self.points) != len(depth):
            self.initialise(features, depth, joints)
            self.nis = None
            return
        h, jac = self.measure(joints)
        if np.any(h[:, 2] <= 0):                  # a point behind the camera: the estimate is lost
            self._reinitialise(features, depth, joints)
            return
        y = np.column_stack((features, depth)) - h
        pht = self.covariance @ jac.transpose(0, 2, 1)
        s = jac @ pht + self.measurement_noise(h[:, 2])
        s_inv = np.linalg.inv(s)
        self.nis = float(np.einsum('ni,nij,nj->', y, s_inv, y))
        if self.nis > chi2.isf(RESET_PROBABILITY, 3 * len(depth)):
            self._reinitialise(features, depth, joints)
            return
        gain = pht @ s_inv
        self.points = self.points + np.einsum('nij,nj->ni', gain, y)
        i_kh = np.eye(3) - gain @ jac                                  # Joseph form: stays symmetric PSD
        self.covariance = (i_kh @ self.covariance @ i_kh.transpose(0, 2, 1)
                           + gain @ self.measurement_noise(h[:, 2]) @ gain.transpose(0, 2, 1))

    def _reinitialise(self, features, depth, joints):
        self.initialise(features, depth, joints)
        self.resets += 1

    def estimate(self, joints):
        """(features (Nv, 2) px, depths (Nv,) m) of the estimated points seen at the joints."""
        h, _ = self.measure(joints)
        return h[:, :2], h[:, 2]


def landmark_filter(scenario):
    """The scenario's :class:`LandmarkFilter` (``landmark_filter.*``), or None when disabled."""
    p = scenario.params
    if not p['landmark_filter.enabled']:
        return None
    return LandmarkFilter(scenario.mounting, scenario.intrinsics.focal_length,
                          p['landmark_filter.feature_noise'], p['landmark_filter.depth_noise'],
                          p['landmark_filter.process_noise'], p['landmark_filter.motion_noise'])


class FilteredController:
    """A controller fed the landmark filter's estimate instead of the raw measurements.

    controller: anything with the guarded controller's ``solve(features, depth, joints,
    obstacles, elapsed)``; landmark_filter: a :class:`LandmarkFilter`; delta_t: T_s (s).
    Before each correction the filter predicts with the base motion since the previous
    measurement: ``motion`` [(v, omega_r, dt), ...] if given (the commands applied between
    the image stamps), else the last command returned held for ``elapsed`` (s; None: one
    T_s), as in the headless loop.  A measurement it cannot use (non-finite, non-positive
    depth, malformed) goes to the controller unchanged, which stops and says why.
    When the controller holds its goal latch (SafeController.at_goal) and the estimate is
    no longer within its goal threshold of S*, the latch is released: the VPC plans again.
    ``estimate`` holds the last (features, depths) fed to the controller; any other
    attribute is the controller's.
    """

    def __init__(self, controller, landmark_filter, delta_t):
        self.controller = controller
        self.filter = landmark_filter
        self.delta_t = float(delta_t)
        self.last_command = None
        self.estimate = None

    def reset(self):
        """Forget the filter's points and the last command, and reset the controller."""
        self.filter.reset()
        self.last_command = None
        self.estimate = None
        self.controller.reset()

    def solve(self, features, depth, joints, obstacles=(), elapsed=None, motion=None, deadline=None):
        """One control step on the filtered measurement (arguments of SafeController.solve, and motion)."""
        if motion is None:
            dt = self.delta_t if elapsed is None else elapsed
            motion = [] if self.last_command is None else [(self.last_command[0], self.last_command[1], dt)]
        fed = (features, depth)
        try:
            for v, omega_r, dt in motion:
                if np.isfinite(v) and np.isfinite(omega_r) and np.isfinite(dt):
                    self.filter.predict(v, omega_r, dt)
            f = np.asarray(features, dtype=float)
            z = np.asarray(depth, dtype=float)
            usable = (f.ndim == 2 and f.shape[1] == 2 and z.shape == (len(f),) and len(f) > 0
                      and np.all(np.isfinite(f)) and np.all(np.isfinite(z)) and np.all(z > 0)
                      and np.all(np.isfinite(np.asarray(joints, dtype=float))))
            if usable:
                self.filter.correct(f, z, joints)
                fed = self.filter.estimate(joints)
        except (TypeError, ValueError, np.linalg.LinAlgError):
            self.filter.reset()                   # the guard below reports the measurement
            fed = (features, depth)
        self.estimate = fed
        self._release_goal(fed[0])
        more = {} if deadline is None else {'deadline': deadline}
        result = self.controller.solve(fed[0], fed[1], joints, obstacles, elapsed, **more)
        self.last_command = np.asarray(result.command, dtype=float)
        return result

    def _release_goal(self, features):
        """Leave the controller's goal latch when the estimate, refined at rest, shows S* not reached.

        The latch fires on the first estimate within the goal threshold; the robot then stands,
        the filter keeps averaging, and a later estimate may well be farther.
        """
        threshold = getattr(self.controller, 'goal_threshold', None)
        if threshold is None or not getattr(self.controller, 'at_goal', False):
            return
        s_star = self.controller.solver.problem.s_star
        f = np.asarray(features, dtype=float)
        if f.shape == np.shape(s_star) and np.all(np.isfinite(f)) and np.linalg.norm(f - s_star) >= threshold:
            self.controller.release_goal()
            if getattr(self.controller, 'stall', None) is not None:
                self.controller.stall.reset()         # its best error was the estimate now disowned

    def __getattr__(self, name):
        if name == 'controller':                  # not yet set (copy, unpickling)
            raise AttributeError(name)
        return getattr(self.controller, name)
