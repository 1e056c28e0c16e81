"""Image-based visual servoing (IBVS), the classic baseline of the VPC, on the same interfaces.

    Q = -lambda (L_s J_r)^+ (S - S*)          lambda: controller.ibvs_gain (1/s)

L_s: the interaction matrix of the points at their measured depths (the reduced one,
corrected eq. 17, for a horizontal optical axis; the full point matrix with a tilt); J_r:
the robot Jacobian (16), or the camera screw of Mounting.screw_jacobian with a tilt.  An
input whose sign its bounds forbid is held at 0 and the law solved over the others; the
command is scaled into the bounds, its direction kept.  No constraint of the VPC.
:class:`IBVSController` has the VPCSolver interface SafeController wraps (``solve``,
``settings``, ``problem.evaluate``, ``reset``, ``_previous``, ``is_cold``), with Np = Nc = 1.
Why and how: docs/design.md, "IBVS, the baseline".
"""

import time
from dataclasses import replace

import numpy as np

from vpc_ros.core.camera import interaction_matrix, point_interaction_matrix
from vpc_ros.core.prediction import Prediction
from vpc_ros.core.problem import VPCProblem
from vpc_ros.core.solver import VPCResult, violations


def ibvs_settings(settings):
    """The VPCSettings IBVS runs with: Np = Nc = 1, no terminal, occultation or obstacle constraint."""
    return replace(settings, prediction_horizon=1, control_horizon=1, terminal_enabled=False,
                   occultation_enabled=False, obstacle_enabled=False, time_budget=0.0)


def feature_jacobian(features, depth, joints, mounting, focal_length, n_u=3):
    """J = L_s J_r (2 Nv, n_u): d S / dt per input Q (px/s per m/s or rad/s).

    features (Nv, 2) px, depth (Nv,) m; joints: theta_p or (theta_p, theta_t) (rad).
    Rows are X_1, Y_1, X_2, ... as S; n_u = 3 [v, omega_r, omega_p] or 4 with omega_t.
    """
    features = np.asarray(features, dtype=float)
    joints = np.atleast_1d(np.asarray(joints, dtype=float))
    theta_p = float(joints[0])
    theta_t = float(joints[1]) if joints.size > 1 else 0.0
    if n_u == 3 and theta_t == 0.0:              # horizontal optical axis: eqs. (16), (17)
        l_s = interaction_matrix(features, depth, focal_length).reshape(-1, 3)
        return l_s @ mounting.robot_jacobian(theta_p)
    l_s = point_interaction_matrix(features, depth, focal_length).reshape(-1, 6)
    return l_s @ mounting.screw_jacobian(theta_p, theta_t, n_u)


def bounded_command(jacobian, error, gain, lower, upper):
    """Q = -gain J^+ e within [lower, upper], direction kept (module docstring).

    jacobian (2 Nv, n_u), error (2 Nv,) px, gain (1/s); lower <= 0 <= upper (n_u,).
    Inputs with a [0, 0] interval, or whose sign the bounds forbid, are held at 0
    and the least-squares law is solved over the others; the result is scaled by
    the largest factor <= 1 that puts it within the bounds.
    """
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    n_u = len(lower)
    free = ~((lower == 0.0) & (upper == 0.0))
    q = np.zeros(n_u)
    while free.any():
        q = np.zeros(n_u)
        q[free] = -gain * (np.linalg.pinv(jacobian[:, free]) @ error)
        forbidden = free & (((q < 0.0) & (lower == 0.0)) | ((q > 0.0) & (upper == 0.0)))
        if not forbidden.any():
            break
        free &= ~forbidden
    with np.errstate(divide='ignore', invalid='ignore'):
        ratio = np.where(q > upper, upper / q, np.where(q < lower, lower / q, 1.0))
    q = q * float(min(1.0, ratio.min(initial=1.0)))
    return np.clip(q, lower, upper)             # the scaled bound input: round-off only


class IBVSController:
    """IBVS behind the VPCSolver interface (module docstring).

    model: a prediction model (prediction.make_model) for the one-step prediction;
    settings: the scenario's VPCSettings (bounds; ibvs_settings() is applied);
    desired_features S* (Nv, 2) px; gain lambda (1/s, > 0).
    """

    def __init__(self, model, settings, desired_features, gain):
        if not (np.isfinite(gain) and gain > 0):
            raise ValueError(f'controller.ibvs_gain must be a finite number > 0; got {gain}')
        self.settings = ibvs_settings(settings)
        self.problem = VPCProblem(model, self.settings, desired_features)
        self.gain = float(gain)
        self.lower = np.asarray(settings.bounds.lower, dtype=float)
        self.upper = np.asarray(settings.bounds.upper, dtype=float)
        if np.any(self.lower > 0.0) or np.any(self.upper < 0.0):
            raise ValueError('IBVS needs every input bound interval to contain 0 '
                             f'(lower {list(self.lower)}, upper {list(self.upper)})')
        self.reset()

    def reset(self):
        """Nothing carries over between steps but the last command (``_previous``)."""
        self._previous = None

    @property
    def is_cold(self):
        """True before the first step and after reset() (VPCSolver.is_cold)."""
        return self._previous is None

    def load_compiled_code(self):
        """Nothing to load ahead: the one-step prediction's compiled pass loads on import."""

    def command(self, features, depth, joints):
        """Q (n_u,) of the law for measured features (Nv, 2) px, depths (Nv,) m, joints (rad)."""
        features = np.asarray(features, dtype=float)
        s_star = self.problem.s_star
        if features.shape != s_star.shape:
            raise ValueError(f'expected {len(s_star)} feature points; got array of shape {features.shape}')
        model = self.problem.model
        jac = feature_jacobian(features, depth, joints, model.mounting, model.f, len(self.lower))
        error = (features - s_star).reshape(-1)
        if not (np.all(np.isfinite(jac)) and np.all(np.isfinite(error))):
            raise ValueError('non-finite interaction matrix (features or depths)')
        return bounded_command(jac, error, self.gain, self.lower, self.upper)

    def solve(self, features, depth, joints, obstacles=()):
        """One IBVS step: a VPCResult whose plan is the command (obstacles are ignored).

        cost is ||S_hat(k+1) - S*||^2 (px^2) of the one-step prediction, the terminal
        error its norm; iterations 0; status 'ibvs'.
        """
        start = time.perf_counter()
        q = self.command(features, depth, joints)
        plan = q[None, :]
        ev = self.problem.evaluate(plan, features, depth, joints, np.zeros((0, 3)), derivatives=False)
        self._previous = plan.copy()
        pred = ev.prediction
        _, occ, obs, dep = violations(self.settings, ev)
        return VPCResult(
            command=q.copy(), sequence=plan.copy(),
            prediction=Prediction(pred.features, pred.depth, pred.base_xy, pred.camera_pose),
            cost=ev.cost, terminal_error=ev.terminal_error, terminal_feasible=None,
            occultation_violation=occ, obstacle_violation=obs, depth_violation=dep, iterations=0,
            solve_time_ms=1e3 * (time.perf_counter() - start), status='ibvs')
