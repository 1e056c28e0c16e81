"""The tuning constants of the VPC solver's SQP (core/solver.py), one frozen dataclass.

They are the solver's own numerics, not scenario parameters: the scenario schema does
not list them, and VPCSolver takes an SQPOptions (default: these values).
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class SQPOptions:
    """Trust region, damping, penalty, tolerances and QP choices of VPCSolver.

    Attributes:
        coarse_factor: a cold start's coarser level has this many times fewer free inputs (-).
        min_damping: the least Levenberg-Marquardt damping lambda, relative to the mean
            Gauss-Newton diagonal (-); each solve starts with it.
        max_damping: beyond this damping (-) no step decreases the merit: status 'solved'.
        damping_increase: factor on the damping after a poor step (-).
        damping_decrease: divisor of the damping after a good step (-).
        poor_ratio: a step whose actual / predicted merit decrease is below this is poor (-).
        good_ratio: ... above this, good (-).
        accept_ratio: a step is taken when the ratio exceeds this (-).
        radius_shrink: after a poor step the trust region is this fraction of the step, in
            units of each input's range (-).
        radius_grow: after a good step that reached the trust region, its factor (-).
        radius_reached: a step at least this fraction of the trust region reached it (-).
        penalty_factor: initial penalty rho = penalty_factor (1 + sqrt(J / Np)) (-).
        penalty_ceiling: rho may rise to this times its initial value in a solve (-).
        steer_factor: steering raises rho by this factor at a time (-).
        steer_gain: ... while the terminal slack falls below this fraction of the last (-).
        steer_slack: the terminal slack (px) beyond which steering is tried.
        met_tol: an obstacle or depth constraint counts as met within this violation (m).
        met_tol_px: ... a terminal or occultation constraint (px).  Below the guard's
            PLANNING_MARGIN_PX (core/safety.py), so a plan met to it meets the true S_min/S_max.
            Measured corners (about 0.1 px off) move an active occultation row a little at
            every step; met to 1e-6 px, it took a third QP per warm solve to polish
            (test_sqp_pieces: Omega_6 on the marker front-end) (px).
        no_step: a step this small, relative to the input ranges, changes nothing (-).
        cut_backoff: the terminal tangent plane aims at (1 - cut_backoff) delta_tc: room for
            the constraint's curvature (-).
        row_tol: a linearised row counts as violated, and enters the QP, beyond this
            (px or m, its units).
        active_tol: ... and as active, kept for the next QP, within this (px or m).
        rows_per_round: constraint generation adds at most this many of the rows a step
            violates, per group and round, the most violated first (a cold start among
            thousands of circles violated 14019 obstacle rows at once) (-).
        multiplier_tol: a held input's multiplier counts beyond multiplier_tol (1 + max|g|)
            (units of the scaled cost per input unit).
        hold_min_variables: QPs over at most this many variables (n_u per free input) are
            solved over all of them, with the global model on the Hessian (_DirectQP), larger
            ones in least-distance form: there, setting a QP up again (when an input held at
            a bound must be freed) costs more than the factorisation the held inputs save
            (the coarse levels of Omega_6's cold start: 9 and 30 variables) (-).
        box_changes: changes of the held bounds box_qp may make (one factorisation each)
            before the QP is left to DAQP (-).
        terminal_weight: weight of the terminal violation in the l1 merit (1/px).
        occultation_weight: ... of the occultation violation (1/px).
        obstacle_weight: ... of the obstacle violation (1/m).
        depth_weight: ... of the depth violation (1/m).
    """

    coarse_factor: int = 4
    min_damping: float = 1e-6
    max_damping: float = 1e12
    damping_increase: float = 10.0
    damping_decrease: float = 3.0
    poor_ratio: float = 0.25
    good_ratio: float = 0.75
    accept_ratio: float = 1e-4
    radius_shrink: float = 0.25
    radius_grow: float = 2.0
    radius_reached: float = 0.99
    penalty_factor: float = 10.0
    penalty_ceiling: float = 1e3
    steer_factor: float = 10.0
    steer_gain: float = 0.9
    steer_slack: float = 1e-9
    met_tol: float = 1e-6
    met_tol_px: float = 1e-4
    no_step: float = 1e-12
    cut_backoff: float = 1e-2
    row_tol: float = 1e-9
    active_tol: float = 1e-7
    rows_per_round: int = 256
    multiplier_tol: float = 1e-9
    hold_min_variables: int = 30
    box_changes: int = 8
    terminal_weight: float = 1.0
    occultation_weight: float = 1.0
    obstacle_weight: float = 1e3
    depth_weight: float = 1e3

    def weight(self, group):
        """The merit weight of constraint group ``group`` ('terminal', 'occultation', 'obstacle', 'depth')."""
        return getattr(self, f'{group}_weight')

    @property
    def weights(self):
        """The merit weights in the order of solver.violations(): terminal, occultation, obstacle, depth."""
        return (self.terminal_weight, self.occultation_weight, self.obstacle_weight, self.depth_weight)

    @property
    def met_tols(self):
        """The met tolerances in the same order: terminal and occultation (px), obstacle and depth (m)."""
        return (self.met_tol_px, self.met_tol_px, self.met_tol, self.met_tol)
