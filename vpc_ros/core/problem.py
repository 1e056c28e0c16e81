"""The VPC optimisation problem of section 3: cost (6), constraints (8), (9), (10).

Decision variables: the Nc free inputs U = [Q(k), ..., Q(k+Nc-1)] (Nc, n_u),
n_u = len(bounds.lower) = 3 [v, omega_r, omega_p] or 4 with omega_t;
inputs Q(k+Nc..k+Np-1) repeat Q(k+Nc-1).  All quantities below are for the
predicted instants p = k+1..k+Np (the measured S(k) cannot be changed, so
eq. (9) is applied from k+1).  Obstacles are circles [x, y, r] (m) in the robot
frame at k, as produced by a range-limited sensor.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from vpc_ros.core.kinematics import hold_last
from vpc_ros.core.obstacle_rows import ClearanceRows, clearances


@dataclass(frozen=True)
class InputBounds:
    """Bounds on Q = [v, omega_r, omega_p(, omega_t)] (m/s, rad/s, rad/s, rad/s); n_u = len(lower).

    Defaults from section 5 (3 inputs: no tilt joint).
    """

    lower: tuple = (0.0, -0.1, -0.1)
    upper: tuple = (0.4, 0.1, 0.1)


@dataclass(frozen=True)
class VPCSettings:
    """Everything that defines one VPC problem except the measurements.

    Attributes:
        prediction_horizon: Np (steps).
        control_horizon: Nc (steps, <= Np); inputs Q(k+Nc..k+Np-1) repeat Q(k+Nc-1).
        bounds: InputBounds on Q.
        terminal_enabled, terminal_threshold: constraint (8) and delta_tc (px, on
            ||S_hat(k+Np) - S*||).
        occultation_enabled, s_min, s_max: constraint (9), the image bounds per point [X, Y] (px).
        obstacle_enabled, safety_distance, robot_radius: constraint (10), d_s and r_r (m).
        min_depth: every predicted landmark point stays this far in front of the camera (m), the
            domain where the pinhole prediction (11) is valid.  Not in the paper: without it the
            optimiser can exploit the sign flip of points predicted behind the camera.
        max_iterations: SQP iterations per solve (per level of a cold start).
        tolerance: relative predicted decrease below which the SQP stops.
        time_budget: no SQP iteration starts when it would end past this much compute time in the
            control step (s; 0: none; see VPCSolver.solve).
        cost_time_constant: tau (s): the prediction t_p = p T_s ahead enters the cost weighted
            exp((t_p - Np T_s) / tau); 0: every prediction alike, the paper's cost (6) (VPCProblem).
    """

    prediction_horizon: int = 40
    control_horizon: int = 40
    bounds: InputBounds = field(default_factory=InputBounds)
    terminal_enabled: bool = False
    terminal_threshold: float = 10.0
    occultation_enabled: bool = False
    s_min: tuple = (-240.0, -320.0)
    s_max: tuple = (240.0, 320.0)
    obstacle_enabled: bool = False
    safety_distance: float = 0.1
    robot_radius: float = 0.25
    min_depth: float = 0.1
    max_iterations: int = 30
    tolerance: float = 1e-5
    time_budget: float = 0.0
    cost_time_constant: float = 0.0


def expand_controls(u, n_p, n_u=None):
    """Per-step inputs Q (Np, n_u) from the Nc free inputs u (Nc, n_u), or flat with n_u given (default 3)."""
    u = np.asarray(u, dtype=float)
    u = u.reshape(-1, n_u or (u.shape[-1] if u.ndim == 2 else 3))
    return u[np.minimum(np.arange(n_p), u.shape[0] - 1)]


@dataclass
class Evaluation:
    """Cost, constraints and (optionally) their Jacobians at one U.

    cost: J of eq. (6), weighted as VPCProblem says (px^2); residual: its terms
    sqrt(w_p) (S_hat(p) - S*) flattened (px).  terminal_error: ||S_hat(k+Np) - S*|| (px).
    occultation: (Np, Nv, 2) lower and upper margins S - S_min and S_max - S
    (px, >= 0 when satisfied).  clearance: (No, Np) distance to each centre
    minus delta_s (m, >= 0 when satisfied).  depth_margin: (Np, Nv) predicted
    depth minus min_depth (m).  clearance_rows: d clearance / dU as lazily formed
    rows (obstacle_rows.ClearanceRows); d_clearance forms them all (No, Np, n_u Nc).
    """

    prediction: object
    residual: np.ndarray
    cost: float
    terminal_error: float
    lower_margin: np.ndarray
    upper_margin: np.ndarray
    clearance: np.ndarray
    depth_margin: np.ndarray
    d_residual: np.ndarray = None
    d_features: np.ndarray = None
    clearance_rows: ClearanceRows = None
    d_depth: np.ndarray = None
    # kept with the evaluation by the solver: its (H, g), the violations and their weighted sum in
    # its merit function, the linearised constraint groups
    gauss_newton: tuple = None
    violations: tuple = None
    penalty: float = None
    groups: list = None

    @property
    def d_clearance(self):
        """d clearance / dU (No, Np, n_u Nc) m per input unit, every row formed (None without derivatives)."""
        return None if self.clearance_rows is None else self.clearance_rows.dense()


class VPCProblem:
    """Evaluates the VPC problem for one set of measurements.

    ``free`` (Np,): the free input driving each predicted step (default
    kinematics.hold_last(Np, Nc): the Nc inputs of eq. (6), the last repeated);
    a coarser index gives a move-blocked problem on fewer variables.

    The cost is J = sum_p w_p ||S_hat(p) - S*||^2, w_p = exp((p - Np) T_s / tau)
    (tau: settings.cost_time_constant, T_s: the model's delta_t); tau = 0 means w_p = 1,
    eq. (6).  With tau > 0 the early predictions, where most of (6) lies, weigh less and
    the plan finishes the task sooner; exponential weights keep the shifted plan a good
    warm start, as a receding horizon only scales them (docs/design.md, "The cost's
    weights over the horizon").  w_Np = 1: the residual's last block is the terminal
    error of constraint (8).
    """

    def __init__(self, model, settings, desired_features, free=None):
        self.model = model
        self.settings = settings
        self.s_star = np.asarray(desired_features, dtype=float)
        n_p = settings.prediction_horizon
        self.free = hold_last(n_p, settings.control_horizon) if free is None else np.asarray(free)
        self.n_free = int(self.free[-1]) + 1
        self.n_u = len(settings.bounds.lower)
        self._s_min, self._s_max = np.asarray(settings.s_min, float), np.asarray(settings.s_max, float)
        tau = float(settings.cost_time_constant)
        self.weights = None if tau == 0.0 else \
            np.exp((np.arange(1, n_p + 1) - n_p) * (float(model.delta_t) / tau))    # w_p (Np,)

    def evaluate(self, u, features, depth, joints, obstacles, derivatives=True):
        """Evaluate at free inputs u (m, n_u).

        joints: theta_p or (theta_p, theta_t) (rad); obstacles (No, 3) in the robot frame.
        """
        st = self.settings
        n_p = st.prediction_horizon
        q = np.asarray(u, dtype=float).reshape(-1, self.n_u)[self.free]
        pred = self.model.predict(features, depth, joints, q, derivatives, self.free, self.weights)
        err = pred.features - self.s_star                                # (Np, Nv, 2)
        term = err[-1].reshape(-1)
        root = None if self.weights is None else np.sqrt(self.weights)
        residual = err.reshape(-1) if root is None else (err * root[:, None, None]).reshape(-1)
        lower, upper = pred.features - self._s_min, self._s_max - pred.features
        obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        clearance, ux, uy = np.zeros((0, n_p)), np.zeros((0, n_p)), np.zeros((0, n_p))
        if len(obstacles):                                                 # (No, Np) each
            delta_s = st.safety_distance + st.robot_radius + obstacles[:, 2]
            clearance, ux, uy = clearances(pred.base_xy, obstacles, delta_s, derivatives)
        ev = Evaluation(pred, residual, float(residual @ residual), math.sqrt(float(term @ term)),
                        lower, upper, clearance, pred.depth - st.min_depth)
        if derivatives:
            n = self.n_u * self.n_free
            ev.d_features = pred.d_features.reshape(pred.features.shape + (n,))   # (Np, Nv, 2, n_u Nc)
            ev.d_residual = ev.d_features.reshape(residual.size, n) if root is None else \
                (ev.d_features * root[:, None, None, None]).reshape(residual.size, n)
            d_xy = pred.d_base_xy.reshape(n_p, 2, n)
            ev.clearance_rows = ClearanceRows(ux, uy, d_xy)                # rows (No Np, n_u Nc)
            ev.d_depth = pred.d_depth.reshape(pred.depth.shape + (n,))     # (Np, Nv, n_u Nc)
        return ev
