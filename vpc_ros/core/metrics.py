"""Outcome of a closed-loop run, computed from its per-step trajectory table.

The table is a dict of equal-length columns as in trajectory.csv (one row per
control step, plus a final row with the last state and no input).  The same
function serves the headless runner and recorded bags, so both report alike.
"""

import numpy as np


def forward_stops(v, stop_speed):
    """Times v (m/s) drops below ``stop_speed`` after moving and then moves again.

    Moving means v > 5 * stop_speed; the final slow-down onto the goal is not a stop.
    """
    count, moving, stopped = 0, False, False
    for value in v:
        if value > 5.0 * stop_speed:
            if stopped:
                count += 1
            moving, stopped = True, False
        elif value < stop_speed and moving:
            stopped = True
    return count


def _stats(values):
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {'median': None, 'p95': None, 'max': None}
    return {'median': float(np.median(values)), 'p95': float(np.percentile(values, 95)),
            'max': float(values.max())}


def summarise(scenario, table):
    """Summary dict (see docs/tools.md, "summary.json") for a trajectory table of a scenario.

    Two visibility figures: inside the image itself (``features_in_image_always``) and
    inside the tightened boundary S_min/S_max, the image shrunk by
    vpc.occultation_constraint.margin (``features_in_tightened_boundary_always``, with the
    largest excursion beyond it in px), measured whether or not the occultation constraint
    is enabled (``occultation_constraint_enabled`` says whether it was imposed);
    ``features_in_bounds_always`` is the older name of the latter, kept for readers of it.
    """
    p = scenario.params
    n_points = len(scenario.landmark)
    stepped = ~np.isnan(np.asarray(table['v'], dtype=float))          # rows with an input
    errors = np.asarray(table['feature_error'], dtype=float)
    feats = np.column_stack([table[f'{a}{j + 1}'] for j in range(n_points) for a in 'XY'])
    feats = feats.reshape(len(errors), n_points, 2)
    s_min, s_max = np.asarray(scenario.settings.s_min), np.asarray(scenario.settings.s_max)
    # beyond the tightened boundary S_min/S_max (px, 0 inside), constraint enabled or not
    excess = float(np.max(np.maximum(s_min - feats, feats - s_max), initial=0.0))
    in_bounds = excess <= 1e-6                                                     # 1e-6 px: round-off
    i_min, i_max = scenario.intrinsics.image_bounds()
    in_image = np.all((feats >= i_min) & (feats <= i_max), axis=(1, 2))            # per row
    clearance = None
    if len(scenario.obstacles):
        xy = np.column_stack((table['x_r'], table['y_r']))
        dist = np.linalg.norm(xy[:, None, :] - scenario.obstacles[None, :, :2], axis=-1)
        margin = dist - scenario.obstacles[None, :, 2] - scenario.settings.robot_radius
        clearance = float(margin.min())
    feasible = np.asarray(table['terminal_feasible'], dtype=float)[stepped]
    reachable = np.asarray(table['terminal_error'], dtype=float)[stepped] \
        <= scenario.settings.terminal_threshold
    first_reachable = int(np.argmax(reachable)) if reachable.any() else None
    seen = np.nan_to_num(np.asarray(table['obstacles_seen'], dtype=float)[stepped])   # NaN: no status
    bounds = scenario.settings.bounds
    inputs = np.column_stack([np.asarray(table[c], dtype=float)[stepped]
                              for c in ('v', 'omega_r', 'omega_p', 'omega_t')[:len(bounds.lower)]])
    within = bool(np.all(inputs >= np.asarray(bounds.lower) - 1e-9)
                  and np.all(inputs <= np.asarray(bounds.upper) + 1e-9))
    final_error = float(errors[-1])
    return {
        'converged': bool(final_error < p['run.convergence_threshold']),
        'convergence_threshold_px': p['run.convergence_threshold'],
        'steps': int(stepped.sum()),
        'final_feature_error_px': final_error,
        'terminal_feasible_at_start': (None if not scenario.settings.terminal_enabled
                                       else bool(feasible[0] == 1) if feasible.size else None),
        'terminal_reachable_at_start': bool(reachable[0]) if reachable.size else None,
        'first_step_terminal_reachable': first_reachable,
        'occultation_constraint_enabled': bool(scenario.settings.occultation_enabled),
        'features_in_tightened_boundary_always': in_bounds,
        'max_tightened_boundary_excess_px': excess,
        'features_in_bounds_always': in_bounds,          # the older name of the field above
        'features_in_image_always': bool(in_image.all()),
        'first_step_out_of_image': int(np.argmin(in_image)) if not in_image.all() else None,
        'inputs_within_bounds': within,
        'min_obstacle_clearance_m': clearance,
        'collision': bool(clearance is not None and clearance < 0.0),
        'obstacles_seen_at_start': int(seen[0]) if seen.size else 0,
        'obstacles_seen_max': int(seen.max()) if seen.size else 0,
        'forward_stops': forward_stops(np.asarray(table['v'], dtype=float)[stepped],
                                       p['run.forward_stop_speed']),
        'solve_time_ms': _stats(np.asarray(table['solve_time_ms'], dtype=float)[stepped]),
        'last_status': str(np.asarray(table['status'])[stepped][-1]) if stepped.any() else None,
    }
