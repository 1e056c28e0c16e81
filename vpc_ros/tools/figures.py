"""Figures of a closed-loop run in the style of section 5 of the paper.

The robot is drawn in dark blue, the base path as a plain orange line, the
predicted camera paths dashed orange, the goal camera pose as a red triangle,
the landmark as red points, obstacles as plain green circles and their safety
boundaries (r_o + r_r + d_s) as dotted green circles.  In the image plane the
initial features are green, the final ones red and the desired ones blue.

Input data are the column dicts of trajectory.csv and predictions.csv (see
:mod:`vpc_ros.tools.trajectory_file`); figures are rendered off-screen.
"""

import os

import numpy as np
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerPatch
from matplotlib.patches import Circle, Polygon, Rectangle

DPI = 120
ROBOT = '#0b2a6f'
PATH = '#ff7f0e'
OBSTACLE = '#2ca02c'
N_PREDICTIONS = 5


def write_figures(scenario, trajectory, predictions, out_dir, title=''):
    """Write top_view.png, image_plane.png and inputs.png into out_dir; returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for name, fig in make_figures(scenario, trajectory, predictions, title).items():
        path = os.path.join(out_dir, f'{name}.png')
        fig.savefig(path, dpi=DPI)
        paths.append(path)
    return paths


def make_figures(scenario, trajectory, predictions, title=''):
    """The three figures as {name: matplotlib Figure}, not yet saved."""
    return {'top_view': top_view(scenario, trajectory, predictions, title),
            'image_plane': image_plane(scenario, trajectory, title),
            'inputs': inputs(scenario, trajectory, title)}


def _states(trajectory):
    return np.column_stack([trajectory[n] for n in ('x_r', 'y_r', 'theta_r', 'theta_p', 'theta_t')])


def _features(trajectory, n_points):
    """Measured features (rows, Nv, 2) [X, Y] px."""
    return np.stack([np.column_stack((trajectory[f'X{j}'], trajectory[f'Y{j}']))
                     for j in range(1, n_points + 1)], axis=1)


def _legend_circle(legend, orig_handle, xdescent, ydescent, width, height, fontsize):
    """Circles shown as circles (not boxes) in a legend."""
    return Circle((width / 2 - xdescent, height / 2 - ydescent), min(width, height) / 2)


def _draw_robot(ax, scenario, state, label=None):
    """Base circle of radius r_r with its heading, and the camera heading (world frame, m)."""
    r_r = scenario.settings.robot_radius
    x, y, th_r = state[:3]
    ax.add_patch(Circle((x, y), r_r, fill=False, color=ROBOT, lw=1.5, label=label))
    ax.plot([x, x + 1.3 * r_r * np.cos(th_r)], [y, y + 1.3 * r_r * np.sin(th_r)], color=ROBOT, lw=1.5)
    cx, cy, th_c = scenario.mounting.camera_pose(state)
    length = max(r_r, 0.1)
    ax.plot([cx, cx + length * np.cos(th_c)], [cy, cy + length * np.sin(th_c)], color=ROBOT, lw=1.0,
            ls='-.')
    ax.plot(cx, cy, 's', color=ROBOT, ms=3)


def top_view(scenario, trajectory, predictions, title=''):
    """World x/y (m): base path, predicted camera paths, robot at start and end, landmark, goal, obstacles."""
    fig = Figure(figsize=(8, 5.5), layout='constrained')
    ax = fig.add_subplot()
    states = _states(trajectory)
    ax.plot(states[:, 0], states[:, 1], '-', color=PATH, lw=2, label='base path')

    if predictions and len(predictions.get('k', ())):
        ks = np.unique(predictions['k'])
        shown = ks[np.unique(np.linspace(0, len(ks) - 1, N_PREDICTIONS).round().astype(int))]
        for i, k in enumerate(shown):
            rows = predictions['k'] == k
            now = np.flatnonzero(trajectory['k'] == k)
            start = scenario.mounting.camera_pose(states[now[0]])[None, :2] if now.size else np.empty((0, 2))
            path = np.vstack((start, np.column_stack((predictions['x_c'][rows], predictions['y_c'][rows]))))
            ax.plot(path[:, 0], path[:, 1], '--', color=PATH, lw=1.5 if i == 0 else 1.0,
                    alpha=1.0 if i == 0 else 0.45,
                    label=f'predicted camera path (k={k:g})' if i == 0 else
                    ('predicted, later steps' if i == 1 else None))

    _draw_robot(ax, scenario, states[0], label='robot (start, end)')
    _draw_robot(ax, scenario, states[-1])
    if scenario.sensor_range > 0:
        ax.add_patch(Circle(states[0, :2], scenario.sensor_range, fill=False, color=ROBOT, lw=0.8, ls='-.',
                            alpha=0.5, label=f'sensor range {scenario.sensor_range:g} m'))

    landmark = np.asarray(scenario.landmark, dtype=float).reshape(-1, 3)
    ax.plot(landmark[:, 0], landmark[:, 1], 'o', color='red', ms=4, label='landmark')
    gx, gy, gth = scenario.goal_pose
    # an isosceles triangle pointing along theta_c (an equilateral marker would be ambiguous)
    ahead, side = np.array([np.cos(gth), np.sin(gth)]), np.array([-np.sin(gth), np.cos(gth)])
    tip = np.array([gx, gy]) + 0.12 * ahead
    back = np.array([gx, gy]) - 0.06 * ahead
    ax.add_patch(Polygon([tip, back + 0.06 * side, back - 0.06 * side], closed=True, color='red',
                         label='goal camera pose'))

    st = scenario.settings
    obstacles = np.asarray(scenario.obstacles if scenario.obstacles is not None else [], float).reshape(-1, 3)
    for i, (ox, oy, r_o) in enumerate(obstacles):
        ax.add_patch(Circle((ox, oy), r_o, fill=False, color=OBSTACLE, lw=1.5,
                            label='obstacle' if i == 0 else None))
        ax.add_patch(Circle((ox, oy), r_o + st.robot_radius + st.safety_distance, fill=False, color=OBSTACLE,
                            lw=1.2, ls=':', label='safety boundary' if i == 0 else None))

    ax.set_aspect('equal', adjustable='datalim')
    ax.autoscale_view()
    ax.margins(0.05)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.set_title(f'{title} - top view' if title else 'Top view')
    ax.legend(loc='best', fontsize='small', handler_map={Circle: HandlerPatch(patch_func=_legend_circle)})
    return fig


def image_plane(scenario, trajectory, title=''):
    """Image plane as the camera shows it: u (px, right) = width/2 - Y, v (px, down) = height/2 + X."""
    cam = scenario.intrinsics
    desired = cam.to_pixels(scenario.desired_features())
    pixels = cam.to_pixels(_features(trajectory, len(desired)))
    finite = np.flatnonzero(np.all(np.isfinite(pixels), axis=(1, 2)))
    fig = Figure(figsize=(7, 5.8), layout='constrained')
    ax = fig.add_subplot()
    ax.add_patch(Rectangle((0, 0), cam.width, cam.height, fill=False, color='black', lw=1.0))

    st = scenario.settings
    u_lo, v_lo = cam.to_pixels([st.s_min[0], st.s_max[1]])
    u_hi, v_hi = cam.to_pixels([st.s_max[0], st.s_min[1]])
    if st.occultation_enabled or not np.allclose([u_lo, v_lo, u_hi, v_hi], [0, 0, cam.width, cam.height]):
        ax.add_patch(Rectangle((u_lo, v_lo), u_hi - u_lo, v_hi - v_lo, fill=False, color='red', lw=1.2,
                               ls=':', label='occultation bounds'))

    for j in range(pixels.shape[1]):
        ax.plot(pixels[:, j, 0], pixels[:, j, 1], '-', color='0.4', lw=0.8,
                label='feature tracks' if j == 0 else None)
    if finite.size:
        ax.plot(*pixels[finite[0]].T, 'o', color='green', ls='', label='initial')
        ax.plot(*pixels[finite[-1]].T, 'o', color='red', ls='', label='final')
    ax.plot(*desired.T, 'o', color='blue', ls='', mfc='none', mew=1.5, ms=9, label='desired')

    seen = pixels[finite].reshape(-1, 2)
    lo = np.minimum(seen.min(axis=0), 0) if seen.size else np.zeros(2)
    hi = np.maximum(seen.max(axis=0), [cam.width, cam.height]) if seen.size else [cam.width, cam.height]
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(hi[1], lo[1])
    ax.set_aspect('equal')
    ax.grid(True, alpha=0.3)
    ax.set_xlabel('u (px)')
    ax.set_ylabel('v (px)')
    ax.set_title(f'{title} - image plane' if title else 'Image plane')
    ax.legend(loc='best', fontsize='small')
    return fig


def inputs(scenario, trajectory, title=''):
    """Inputs Q against step k with their bounds, and the feature errors (px).

    v (m/s), omega_r, omega_p and, when the tilt is an input, omega_t (rad/s).
    """
    k = trajectory['k']
    bounds = scenario.settings.bounds
    names = (('v', 'm/s'), ('omega_r', 'rad/s'), ('omega_p', 'rad/s'), ('omega_t', 'rad/s'))
    names = names[:len(bounds.lower)]
    fig = Figure(figsize=(7, 2.1 * (len(names) + 1)), layout='constrained')
    axes = fig.subplots(len(names) + 1, 1, sharex=True)
    for i, (name, unit) in enumerate(names):
        ax = axes[i]
        ax.plot(k, trajectory[name], color=ROBOT, drawstyle='steps-post', lw=1.5)
        ax.axhline(bounds.lower[i], color='0.3', ls='--', lw=0.8, label='bounds')
        ax.axhline(bounds.upper[i], color='0.3', ls='--', lw=0.8)
        ax.set_ylabel(f'{name} ({unit})')
        ax.grid(True, alpha=0.3)

    ax = axes[-1]
    error, terminal = trajectory['feature_error'], trajectory['terminal_error']
    ax.plot(k, error, '.-', color=ROBOT, lw=1.5, ms=4, label='||S - S*||')
    ax.plot(k, terminal, '-', color=PATH, lw=1.2, label='terminal ||S(k+Np) - S*||')
    if scenario.settings.terminal_enabled:
        ax.axhline(scenario.settings.terminal_threshold, color='0.3', ls='--', lw=0.8, label='delta_tc')
    infeasible = trajectory['terminal_feasible'] == 0
    if infeasible.any():
        ax.plot(k[infeasible], terminal[infeasible], 'x', color='red', ms=6, label='terminal infeasible')
    values = np.concatenate((error, terminal))
    if np.any(np.isfinite(values) & (values > 0)):
        ax.set_yscale('log')
    ax.set_ylabel('error (px)')
    ax.set_xlabel('step k')
    ax.grid(True, alpha=0.3, which='both')
    ax.legend(loc='best', fontsize='small')
    axes[0].legend(loc='best', fontsize='small')
    fig.suptitle(f'{title} - inputs and errors' if title else 'Inputs and errors')
    return fig
