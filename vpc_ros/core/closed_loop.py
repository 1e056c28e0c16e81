"""Headless closed loop: exact plant, range-limited obstacle sensing and the VPC controller.

At each step k the plant state gives the measured features S(k) and depths
(the paper assumes a depth sensor), the sensor gives the obstacles within
range in the robot frame, the solver returns Q(k), and the plant advances
exactly over one sampling period.  The controller (``controller.law``: the VPC or IBVS) is
the guarded one of :mod:`vpc_ros.core.safety` (fallback, recovery, stop) unless another is
given.
The loop stops when ||S - S*|| falls below ``run.convergence_threshold`` or
after ``run.max_steps`` steps.
"""

from dataclasses import dataclass, field

import numpy as np

from vpc_ros.core.camera import project, world_to_camera
from vpc_ros.core.escape import Escape
from vpc_ros.core.ibvs import IBVSController
from vpc_ros.core.kinematics import step
from vpc_ros.core.landmark_filter import FilteredController, landmark_filter
from vpc_ros.core.prediction import make_model
from vpc_ros.core.safety import SafeController, Stall, planning_settings
from vpc_ros.core.solver import VPCSolver


def measure_features(scenario, state):
    """Exact image features (Nv, 2) px and depths (Nv,) m of the landmark for a robot state.

    state: [x_r, y_r, theta_r, theta_p] or with theta_t (5 values), world frame (m, rad).
    """
    pts = world_to_camera(scenario.mounting.camera_matrix(state), scenario.landmark)
    return project(pts, scenario.intrinsics.focal_length)


def sense_obstacles(obstacles, sensor_range, state, with_indices=False):
    """World circles (No, 3) within range of O_r, as circles [x, y, r] in the robot frame.

    A circle is sensed when the distance from O_r to its edge is at most
    ``sensor_range`` (m); a non-positive range senses every circle.  With
    ``with_indices`` also returns the indices of the sensed circles.
    """
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    delta = obstacles[:, :2] - np.asarray(state[:2], dtype=float)
    index = np.arange(len(obstacles))
    if sensor_range > 0:
        keep = np.linalg.norm(delta, axis=1) - obstacles[:, 2] <= sensor_range
        obstacles, delta, index = obstacles[keep], delta[keep], index[keep]
    c, s = np.cos(state[2]), np.sin(state[2])
    local = np.column_stack((delta @ np.array([[c, -s], [s, c]]), obstacles[:, 2]))
    return (local, index) if with_indices else local


def make_solver(scenario, settings=None):
    """The VPC solver configured by the scenario (or ``settings``), aiming at its S*."""
    model = make_model(scenario.model_name, scenario.mounting, scenario.intrinsics,
                       scenario.delta_t, scenario.local_substeps)
    return VPCSolver(model, settings or scenario.settings, scenario.desired_features())


def make_ibvs(scenario):
    """The IBVS law of the scenario (controller.ibvs_gain), aiming at its S* (vpc_ros.core.ibvs)."""
    model = make_model(scenario.model_name, scenario.mounting, scenario.intrinsics,
                       scenario.delta_t, scenario.local_substeps)
    return IBVSController(model, scenario.settings, scenario.desired_features(),
                          scenario.params['controller.ibvs_gain'])


def make_controller(scenario):
    """The guarded controller of ``controller.law``: SafeController around a VPCSolver or IBVS.

    The VPC solver plans with the constraints tightened
    (:func:`~vpc_ros.core.safety.planning_settings`); with ``vpc.escape.enabled`` the guard
    tries the escape's plans (:mod:`vpc_ros.core.escape`).  IBVS has no constraint to check
    (:func:`~vpc_ros.core.ibvs.ibvs_settings`): the guard gives it the goal latch and the stops.
    With ``landmark_filter.enabled`` it is fed the landmark filter's estimate
    (:class:`~vpc_ros.core.landmark_filter.FilteredController`).
    """
    p = scenario.params
    if p['controller.law'] == 'ibvs':
        law = make_ibvs(scenario)
        return SafeController(law, scenario.delta_t, law.settings,
                              stall=Stall(p['controller.stall_timeout'], p['controller.stall_progress'],
                                          scenario.desired_features()),
                              goal_threshold=p['run.convergence_threshold'])
    solver = make_solver(scenario, planning_settings(scenario.settings, p['vpc.obstacle_planning_margin']))
    escape = None
    if p['vpc.escape.enabled']:
        escape = Escape(scenario.mounting, scenario.intrinsics.focal_length, scenario.desired_features(),
                        scenario.delta_t, solver.settings, p['vpc.escape.stall_time'],
                        p['controller.stall_progress'])
    guarded = SafeController(solver, scenario.delta_t, scenario.settings,
                             stall=Stall(p['controller.stall_timeout'], p['controller.stall_progress'],
                                         scenario.desired_features(), p['run.convergence_threshold']),
                             goal_threshold=p['run.convergence_threshold'], escape=escape)
    estimator = landmark_filter(scenario)
    return guarded if estimator is None else FilteredController(guarded, estimator, scenario.delta_t)


def joints_of(scenario, theta_p, theta_t=0.0):
    """The joints argument of the controllers for pan and tilt angles (rad).

    theta_p alone when the tilt is 0 and not an input (the pan-only call), else (theta_p, theta_t).
    """
    if scenario.n_inputs == 3 and theta_t == 0.0:
        return float(theta_p)
    return float(theta_p), float(theta_t)


@dataclass
class StepRecord:
    """One closed-loop step: state before the step, what was measured, what was applied."""

    k: int
    state: np.ndarray
    features: np.ndarray
    feature_error: float
    obstacles_seen: int
    result: object


@dataclass
class Run:
    """A closed-loop run: every step, the final state and whether it converged."""

    scenario: object
    desired: np.ndarray
    steps: list = field(default_factory=list)
    final_state: np.ndarray = None
    final_features: np.ndarray = None
    converged: bool = False


def run_closed_loop(scenario, max_steps=None, progress=None, solver=None):
    """Run the loop; ``progress(record)`` is called after each step (e.g. to print).

    ``solver``: anything with VPCSolver's ``solve`` (default: the scenario's guarded
    controller, :func:`make_controller`; a bare VPCSolver runs unguarded).
    """
    max_steps = max_steps or scenario.params['run.max_steps']
    threshold = scenario.params['run.convergence_threshold']
    solver = solver or make_controller(scenario)
    run = Run(scenario, scenario.desired_features())
    state = np.array(scenario.initial_state, dtype=float)
    for k in range(max_steps + 1):
        features, depth = measure_features(scenario, state)
        error = float(np.linalg.norm(features - run.desired))
        if error < threshold:
            run.converged = True
            break
        if k == max_steps:
            break
        seen = sense_obstacles(scenario.obstacles, scenario.sensor_range, state)
        result = solver.solve(features, depth, joints_of(scenario, *state[3:5]), seen)
        record = StepRecord(k, state.copy(), features, error, len(seen), result)
        run.steps.append(record)
        if progress:
            progress(record)
        state = step(state, result.command, scenario.delta_t)
    run.final_state = state
    run.final_features = features
    return run
