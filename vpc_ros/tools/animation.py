"""An animated GIF of a closed-loop run: the top view and the camera image, one frame per row.

Frame i shows row i of trajectory.csv (step k = i; the last frame is the final row,
the state reached after the last step, which has no input and no prediction), so a
run of N steps gives N + 1 frames.  Left, the top view in the world frame (m): the
robot (base circle of radius r_r with its heading, camera heading dash-dotted), the
base path so far, the camera path predicted at step k (dashed) and the obstacles
sensed at step k (within ``obstacles.sensor_range`` of O_r, distance to the circle's
edge; all when unlimited) with their safety boundaries r_o + r_r + d_s; the others
are drawn in light grey.  Right, the image plane (px, u right, v down): the feature
tracks so far, the current features S(k) and the desired ones S*.  Colours follow
:mod:`vpc_ros.tools.figures`.

Input data are the column dicts of trajectory.csv and predictions.csv (see
:mod:`vpc_ros.tools.trajectory_file`).  The figure is built and laid out once; per
frame only the changing artists are updated and drawn, with Agg (no display), over
the background rendered once, and matplotlib's Pillow writer makes the GIF.
"""

from pathlib import Path

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerPatch
from matplotlib.patches import Circle, Polygon, Rectangle
from PIL import Image

from vpc_ros.core.closed_loop import sense_obstacles
from vpc_ros.tools.figures import OBSTACLE, PATH, ROBOT, _features, _legend_circle, _states

WIDTH = 9.6            # in, figure width; the height follows the scene's proportions
DPI = 90               # 864 px wide
FPS = 10               # frames per second of the GIF (a GIF counts time in 1/100 s)
UNSENSED = '0.8'       # obstacles not sensed at the step
TRACK = '0.45'


class AnimationPathError(ValueError):
    """An output path the animation cannot be written to; the message is one line."""


def check_path(path):
    """The animation's output path as a Path; AnimationPathError unless a writable FILE.gif.

    The file itself may exist (it is replaced); its folder must exist.
    """
    path = Path(path)
    if path.is_dir():
        raise AnimationPathError(f'--animate {path} is a folder, expected a FILE.gif')
    if path.suffix.lower() != '.gif':
        raise AnimationPathError(f'--animate {path} must end in .gif (the animation is a GIF)')
    folder = path.parent
    if not folder.is_dir():
        raise AnimationPathError(f'--animate {path}: folder {folder} does not exist')
    return path


def _camera_poses(scenario, states):
    """Camera position and heading [x_c, y_c, theta_c] (m, rad, world) of each state row."""
    return np.array([scenario.mounting.camera_pose(s) for s in states], dtype=float).reshape(-1, 3)


def _predicted_paths(scenario, trajectory, predictions, states):
    """{row index: (P + 1, 2) world camera path}, starting at the camera at that step (m)."""
    paths = {}
    if not predictions or not len(predictions.get('k', ())):
        return paths
    cams = _camera_poses(scenario, states)
    for i, k in enumerate(trajectory['k']):
        rows = predictions['k'] == k
        if rows.any() and not np.isnan(trajectory['v'][i]):
            paths[i] = np.vstack((cams[i, :2], np.column_stack((predictions['x_c'][rows],
                                                                  predictions['y_c'][rows]))))
    return paths


def _limits(points, margin=0.08):
    """Axis limits (lo, hi) per column of finite points, widened by ``margin`` of the span."""
    points = points[np.all(np.isfinite(points), axis=1)]
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = margin * np.maximum(hi - lo, 1e-3)
    return lo - pad, hi + pad


def _equal_aspect(ax):
    """Widen the shorter data range of a laid-out axes so that 1 m is as long on x as on y."""
    box = ax.get_window_extent()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    scale = max((x1 - x0) / box.width, (y1 - y0) / box.height)      # m per pixel
    cx, cy, half_w, half_h = (x0 + x1) / 2, (y0 + y1) / 2, scale * box.width / 2, scale * box.height / 2
    ax.set_xlim(cx - half_w, cx + half_w)
    ax.set_ylim(cy - half_h, cy + half_h)
    ax.set_aspect('equal', adjustable='box')


class _CanvasWriter(PillowWriter):
    """matplotlib's Pillow writer taking each frame from the Agg canvas as drawn, without a redraw.

    PillowWriter's own grab_frame redraws the whole figure (savefig); this one appends the
    canvas to the same frame list (``_frames``), which PillowWriter.finish saves.
    """

    def grab_frame(self, **savefig_kwargs):
        canvas = self.fig.canvas
        frame = Image.frombuffer('RGBA', canvas.get_width_height(), canvas.buffer_rgba(), 'raw', 'RGBA', 0, 1)
        self._frames.append(frame.convert('RGB'))     # opaque: RGB quantizes better to the GIF palette


class RunAnimation:
    """The figure of a run and its per-frame update; ``frames`` = rows of the trajectory.

    ``update(i)`` shows row i; the artists are attributes (``base_path``, ``robot``,
    ``heading``, ``camera_heading``, ``camera``, ``predicted``, ``obstacles`` (one
    (circle, safety circle) per world obstacle), ``sensor``, ``tracks``, ``current``,
    ``desired``, ``caption``) so that a frame can be checked against its data.
    """

    def __init__(self, scenario, trajectory, predictions, title=''):
        self.scenario = scenario
        self.trajectory = trajectory
        self.states = _states(trajectory)
        self.frames = len(self.states)
        if self.frames == 0:
            raise ValueError('the trajectory has no rows to animate')
        self.cameras = _camera_poses(scenario, self.states)
        self.paths = _predicted_paths(scenario, trajectory, predictions, self.states)
        cam = scenario.intrinsics
        self.desired_px = cam.to_pixels(scenario.desired_features())
        self.pixels = cam.to_pixels(_features(trajectory, len(self.desired_px)))

        self.obstacle_array = np.asarray(scenario.obstacles if scenario.obstacles is not None else [],
                                         float).reshape(-1, 3)
        self.top_limits, self.image_limits = self._top_limits(), self._image_limits()
        self.fig = Figure(figsize=self._figsize(), dpi=DPI)
        FigureCanvasAgg(self.fig)
        aspects = [np.clip(self._aspect(self.top_limits), 0.7, 3.0), self._aspect(self.image_limits)]
        self.top, self.image = self.fig.subplots(1, 2, width_ratios=aspects)
        self._init_top()
        self._init_image()
        self.caption = self.fig.suptitle('', fontsize='medium')
        self.title = title
        self.legends = self._freeze_layout()
        # the changing artists (and the legends, kept on top) are drawn per frame over a
        # background rendered once: axes, ticks, grid, landmark, goal, image border, S*
        self.changing = [*self.update(0), *self.legends]
        for artist in self.changing:
            artist.set_animated(True)
        self.fig.canvas.draw()
        self._background = self.fig.canvas.copy_from_bbox(self.fig.bbox)

    @staticmethod
    def _aspect(limits):
        (x0, x1), (y0, y1) = limits
        return abs(x1 - x0) / abs(y1 - y0)

    def _figsize(self):
        """(width, height) in: both views the same height, as wide as their proportions ask."""
        aspect = np.clip(self._aspect(self.top_limits), 0.7, 3.0) + self._aspect(self.image_limits)
        height = np.clip((WIDTH - 1.6) / aspect, 2.2, 4.5)
        return WIDTH, height + 1.1                          # room for the caption, titles and labels

    def _top_limits(self):
        """((x0, x1), (y0, y1)) m: everything the run ever shows in the top view."""
        sc, st = self.scenario, self.scenario.settings
        r_r = st.robot_radius
        landmark = np.asarray(sc.landmark, dtype=float).reshape(-1, 3)
        corners = [self.states[:, :2], self.cameras[:, :2], landmark[:, :2], [sc.goal_pose[:2]]]
        corners += list(self.paths.values())
        for ox, oy, r_o in self.obstacle_array:
            reach = r_o + r_r + st.safety_distance
            corners.append([[ox - reach, oy - reach], [ox + reach, oy + reach]])
        lo, hi = _limits(np.vstack(corners))
        lo, hi = lo - r_r, hi + r_r
        return (lo[0], hi[0]), (lo[1], hi[1])

    def _image_limits(self):
        """((u0, u1), (v1, v0)) px: the image and every feature seen, v downwards."""
        cam = self.scenario.intrinsics
        seen = np.vstack((self.pixels.reshape(-1, 2), self.desired_px))
        seen = seen[np.all(np.isfinite(seen), axis=1)]
        lo = np.minimum(seen.min(axis=0), 0)
        hi = np.maximum(seen.max(axis=0), [cam.width, cam.height])
        pad = 0.03 * (hi - lo)
        return (lo[0] - pad[0], hi[0] + pad[0]), (hi[1] + pad[1], lo[1] - pad[1])

    def _init_top(self):
        ax, sc, st = self.top, self.scenario, self.scenario.settings
        r_r = st.robot_radius
        self.obstacles = []
        for j, (ox, oy, r_o) in enumerate(self.obstacle_array):
            body = Circle((ox, oy), r_o, fill=False, color=OBSTACLE, lw=1.5,
                          label='sensed obstacle' if j == 0 else None)
            safety = Circle((ox, oy), r_o + r_r + st.safety_distance, fill=False, color=OBSTACLE,
                            lw=1.2, ls=':', label='safety boundary' if j == 0 else None)
            ax.add_patch(body)
            ax.add_patch(safety)
            self.obstacles.append((body, safety))
        landmark = np.asarray(sc.landmark, dtype=float).reshape(-1, 3)
        ax.plot(landmark[:, 0], landmark[:, 1], 'o', color='red', ms=4, label='landmark')
        gx, gy, gth = sc.goal_pose
        ahead, side = np.array([np.cos(gth), np.sin(gth)]), np.array([-np.sin(gth), np.cos(gth)])
        tip, back = np.array([gx, gy]) + 0.12 * ahead, np.array([gx, gy]) - 0.06 * ahead
        ax.add_patch(Polygon([tip, back + 0.06 * side, back - 0.06 * side], closed=True, color='red',
                             label='goal camera pose'))

        (self.base_path,) = ax.plot([], [], '-', color=PATH, lw=2, label='base path')
        (self.predicted,) = ax.plot([], [], '--', color=PATH, lw=1.3, label='predicted camera path')
        self.robot = Circle((0.0, 0.0), r_r, fill=False, color=ROBOT, lw=1.5, label='robot')
        ax.add_patch(self.robot)
        (self.heading,) = ax.plot([], [], color=ROBOT, lw=1.5)
        (self.camera_heading,) = ax.plot([], [], color=ROBOT, lw=1.0, ls='-.')
        (self.camera,) = ax.plot([], [], 's', color=ROBOT, ms=3)
        self.sensor = None
        if sc.sensor_range > 0:
            self.sensor = Circle((0.0, 0.0), sc.sensor_range, fill=False, color=ROBOT, lw=0.8,
                                 ls='-.', alpha=0.5, label=f'sensor range {sc.sensor_range:g} m')
            ax.add_patch(self.sensor)

        ax.set_xlim(*self.top_limits[0])
        ax.set_ylim(*self.top_limits[1])          # widened to an equal aspect once laid out
        ax.grid(True, alpha=0.3)
        ax.set_xlabel('x (m)')
        ax.set_ylabel('y (m)')
        ax.set_title('top view', fontsize='medium')

    def _init_image(self):
        ax, cam, st = self.image, self.scenario.intrinsics, self.scenario.settings
        ax.add_patch(Rectangle((0, 0), cam.width, cam.height, fill=False, color='black', lw=1.0))
        u_lo, v_lo = cam.to_pixels([st.s_min[0], st.s_max[1]])
        u_hi, v_hi = cam.to_pixels([st.s_max[0], st.s_min[1]])
        if st.occultation_enabled or not np.allclose([u_lo, v_lo, u_hi, v_hi], [0, 0, cam.width, cam.height]):
            ax.add_patch(Rectangle((u_lo, v_lo), u_hi - u_lo, v_hi - v_lo, fill=False, color='red', lw=1.2,
                                   ls=':', label='occultation bounds'))
        self.tracks = [ax.plot([], [], '-', color=TRACK, lw=0.8,
                               label='feature tracks' if j == 0 else None)[0]
                       for j in range(self.pixels.shape[1])]
        (self.current,) = ax.plot([], [], 'o', color=ROBOT, ls='', ms=5, label='S(k)')
        (self.desired,) = ax.plot(*self.desired_px.T, 'o', color='blue', ls='', mfc='none', mew=1.5, ms=9,
                                  label='S*')
        ax.set_xlim(*self.image_limits[0])
        ax.set_ylim(*self.image_limits[1])
        ax.set_aspect('equal')
        ax.grid(True, alpha=0.3)
        ax.set_xlabel('u (px)')
        ax.set_ylabel('v (px)')
        ax.set_title('image plane', fontsize='medium')

    def _freeze_layout(self):
        """Lay out and place the legends once, with the whole run drawn, then keep them fixed.

        A layout or a 'best' legend recomputed per frame would make the picture jump.
        """
        handler = {Circle: HandlerPatch(patch_func=_legend_circle)}
        handles, _ = self.top.get_legend_handles_labels()
        if self.scenario.sensor_range > 0 and len(self.obstacle_array):
            handles.append(Circle((0, 0), 1, fill=False, color=UNSENSED, lw=1.5,
                                  label='obstacle out of range'))
        legends = [self.top.legend(handles=handles, loc='best', fontsize='x-small', handler_map=handler),
                   self.image.legend(loc='best', fontsize='x-small')]
        self.base_path.set_data(self.states[:, 0], self.states[:, 1])
        for j, track in enumerate(self.tracks):
            track.set_data(self.pixels[:, j, 0], self.pixels[:, j, 1])
        ghosts = [self.top.plot(*path.T, alpha=0)[0]       # keep the legends off every predicted path
                  for path in self.paths.values()]
        self.caption.set_text('k')
        self.fig.set_layout_engine('constrained')
        self.fig.canvas.draw()
        self.fig.set_layout_engine('none')
        _equal_aspect(self.top)
        for ax, legend in zip((self.top, self.image), legends):
            box = legend.get_window_extent().transformed(ax.transAxes.inverted())
            legend.set_loc((box.x0, box.y0))
        for line in ghosts:
            line.remove()
        return legends

    def sensed(self, i):
        """Indices of the world obstacles sensed at row i."""
        if not len(self.obstacle_array):
            return np.array([], dtype=int)
        return sense_obstacles(self.obstacle_array, self.scenario.sensor_range, self.states[i],
                               with_indices=True)[1]

    def draw_frame(self, i):
        """Render row i on the Agg canvas: the background, then the changing artists."""
        self.update(i)
        canvas = self.fig.canvas
        canvas.restore_region(self._background)
        for artist in self.changing:
            self.fig.draw_artist(artist)

    def update(self, i):
        """Set the artists to row i (step k = trajectory['k'][i]); returns the changing artists."""
        x, y, th_r = self.states[i, :3]
        r_r = self.scenario.settings.robot_radius
        self.base_path.set_data(self.states[:i + 1, 0], self.states[:i + 1, 1])
        self.robot.set_center((x, y))
        self.heading.set_data([x, x + 1.3 * r_r * np.cos(th_r)], [y, y + 1.3 * r_r * np.sin(th_r)])
        cx, cy, th_c = self.cameras[i]
        length = max(r_r, 0.1)
        self.camera_heading.set_data([cx, cx + length * np.cos(th_c)], [cy, cy + length * np.sin(th_c)])
        self.camera.set_data([cx], [cy])
        path = self.paths.get(i, np.empty((0, 2)))
        self.predicted.set_data(path[:, 0], path[:, 1])
        if self.sensor is not None:
            self.sensor.set_center((x, y))
        sensed = set(self.sensed(i).tolist())
        for j, (body, safety) in enumerate(self.obstacles):
            body.set_edgecolor(OBSTACLE if j in sensed else UNSENSED)
            safety.set_visible(j in sensed)
        for j, track in enumerate(self.tracks):
            track.set_data(self.pixels[:i + 1, j, 0], self.pixels[:i + 1, j, 1])
        self.current.set_data(self.pixels[i, :, 0], self.pixels[i, :, 1])
        k, t = self.trajectory['k'][i], self.trajectory['time'][i]
        error = self.trajectory['feature_error'][i]
        final = ' (final)' if i == self.frames - 1 and np.isnan(self.trajectory['v'][i]) else ''
        head = f'{self.title}: ' if self.title else ''
        # the caption changes with k: no frame equals the one before (the GIF writer would merge them)
        self.caption.set_text(f'{head}k = {k:g}{final}, t = {t:.1f} s, ||S - S*|| = {error:.1f} px')
        return [self.base_path, self.robot, self.heading, self.camera_heading, self.camera, self.predicted,
                *(a for pair in self.obstacles for a in pair), *self.tracks, self.current, self.caption,
                *([self.sensor] if self.sensor is not None else [])]


def write_animation(scenario, trajectory, predictions, path, title='', fps=FPS):
    """Write the GIF of a run to ``path`` (one frame per trajectory row, ``fps`` per second).

    Returns the path; AnimationPathError for a path that is a folder, not a .gif, in a
    missing folder (see :func:`check_path`) or that cannot be written.
    """
    path = check_path(path)
    anim = RunAnimation(scenario, trajectory, predictions, title)
    writer = _CanvasWriter(fps=fps)
    try:
        with writer.saving(anim.fig, str(path), DPI):
            for i in range(anim.frames):
                anim.draw_frame(i)
                writer.grab_frame()
    except OSError as exc:
        raise AnimationPathError(f'--animate {path}: cannot write it ({exc.strerror or exc})') from None
    return path
