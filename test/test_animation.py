"""The animation of a run: every frame shows its row of trajectory.csv, the GIF is written by both tools.

The run is omega07 with short horizons and a limited sensor range (1 m), so that the
obstacles come into range during the run.  Frame i shows row i of trajectory.csv, the
final row included: a run of N steps gives N + 1 frames.
"""

import numpy as np
import pytest
from PIL import Image

from vpc_ros.core.closed_loop import run_closed_loop
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.animation import DPI, FPS, WIDTH, RunAnimation, write_animation
from vpc_ros.tools.figures import OBSTACLE
from vpc_ros.tools.run import resolve_config, run_rows
from vpc_ros.tools.trajectory_file import PREDICTION_COLUMNS, columns, read_csv, trajectory_header

STEPS = 8
OVERRIDES = ['vpc.prediction_horizon:=8', 'vpc.control_horizon:=8', 'obstacles.sensor_range:=1.0']


@pytest.fixture(scope='module')
def recorded():
    """(scenario, run, trajectory, predictions) of a short omega07 run."""
    scenario = load_scenario(resolve_config('omega07'), OVERRIDES)
    run = run_closed_loop(scenario, max_steps=STEPS)
    rows, preds = run_rows(run)
    return (scenario, run, columns(trajectory_header(len(scenario.landmark)), rows),
            columns(PREDICTION_COLUMNS, preds))


def _rgb(color):
    return np.array([int(color[i:i + 2], 16) for i in (1, 3, 5)])


def test_each_frame_shows_its_row(recorded):
    scenario, run, trajectory, predictions = recorded
    anim = RunAnimation(scenario, trajectory, predictions)
    assert anim.frames == len(run.steps) + 1 == STEPS + 1
    p = scenario.params
    d_rp, (c_x, c_y) = p['robot.delta_rp'], p['robot.camera_offset']
    width, height = p['camera.image_size']
    sensed_counts = []
    for i in range(anim.frames):
        anim.update(i)
        x, y, th_r, th_p = (trajectory[c][i] for c in ('x_r', 'y_r', 'theta_r', 'theta_p'))
        np.testing.assert_allclose(anim.base_path.get_xydata(),
                                   np.column_stack((trajectory['x_r'], trajectory['y_r']))[:i + 1])
        np.testing.assert_allclose(anim.robot.center, (x, y))
        (x0, x1), (y0, y1) = anim.heading.get_data()
        assert (x0, y0) == pytest.approx((x, y)) and np.arctan2(y1 - y0, x1 - x0) == pytest.approx(th_r)
        # camera: pan axis d_rp ahead of O_r, offset (c_x, c_y) in the pan frame, heading theta_r + theta_p
        th_c = th_r + th_p
        camera = np.array([x + d_rp * np.cos(th_r) + c_x * np.cos(th_c) - c_y * np.sin(th_c),
                           y + d_rp * np.sin(th_r) + c_x * np.sin(th_c) + c_y * np.cos(th_c)])
        np.testing.assert_allclose(anim.camera.get_xydata(), [camera], atol=1e-12)
        (cx0, cx1), (cy0, cy1) = anim.camera_heading.get_data()
        assert np.arctan2(cy1 - cy0, cx1 - cx0) == pytest.approx(np.arctan2(np.sin(th_c), np.cos(th_c)))
        predicted = anim.predicted.get_xydata()
        if i < len(run.steps):        # the camera now, then the Np predicted camera positions of step k
            rows = predictions['k'] == i
            assert rows.sum() == 8
            np.testing.assert_allclose(predicted, np.vstack((camera, np.column_stack(
                (predictions['x_c'][rows], predictions['y_c'][rows])))), atol=1e-12)
        else:                         # the final row: no prediction
            assert len(predicted) == 0
        # sensed: the robot centre within 1 m of the circle's edge
        sensed = [np.hypot(ox - x, oy - y) - r_o <= 1.0 for ox, oy, r_o in scenario.obstacles]
        for (body, safety), seen in zip(anim.obstacles, sensed):
            assert safety.get_visible() == seen
            assert np.allclose(body.get_edgecolor()[:3], _rgb(OBSTACLE) / 255) == seen
        sensed_counts.append(sum(sensed))
        # the image as the camera shows it: u = width/2 - Y, v = height/2 + X
        for j, track in enumerate(anim.tracks):
            X, Y = trajectory[f'X{j + 1}'][:i + 1], trajectory[f'Y{j + 1}'][:i + 1]
            np.testing.assert_allclose(track.get_xydata(), np.column_stack((width / 2 - Y, height / 2 + X)))
        now = np.array([[width / 2 - trajectory[f'Y{j}'][i], height / 2 + trajectory[f'X{j}'][i]]
                        for j in range(1, 5)])
        np.testing.assert_allclose(anim.current.get_xydata(), now)
        assert f'k = {i}' in anim.caption.get_text()
    assert 'final' in anim.caption.get_text()
    # the scene does what the test needs: out of range at the start, in range later
    assert sensed_counts[0] == 0 and max(sensed_counts) > 0


def _frames(path):
    """(frame count, size, [RGB array per frame], [duration ms per frame]) of a GIF."""
    with Image.open(path) as gif:
        frames, durations = [], []
        for i in range(gif.n_frames):
            gif.seek(i)
            frames.append(np.asarray(gif.convert('RGB')).astype(int))
            durations.append(gif.info['duration'])
        return gif.n_frames, gif.size, frames, durations


def test_gif_has_a_frame_per_row_in_order(recorded, tmp_path):
    scenario, run, trajectory, predictions = recorded
    path = write_animation(scenario, trajectory, predictions, tmp_path / 'run.gif', title='omega07')
    n_frames, size, frames, durations = _frames(path)
    assert n_frames == len(trajectory['k']) == STEPS + 1          # final row included
    assert durations == [1000 / FPS] * n_frames
    anim = RunAnimation(scenario, trajectory, predictions)
    height = anim.fig.get_size_inches()[1]
    assert size == (round(WIDTH * DPI), round(height * DPI))
    # frame i holds the features S(k = i) as filled dots where the figure puts them
    robot = _rgb('#0b2a6f')
    for i, frame in enumerate(frames):
        anim.update(i)
        anim.fig.canvas.draw()
        for u, v in anim.image.transData.transform(anim.current.get_xydata()):
            col, row = int(round(u)), int(round(size[1] - v))
            patch = frame[row - 1:row + 2, col - 1:col + 2].reshape(-1, 3)
            assert np.abs(patch - robot).max(axis=1).min() < 40, (i, u, v)
    assert np.any(frames[0] != frames[-1])


def _one_error_line(capsys, needle):
    err = capsys.readouterr().err
    assert needle in err and err.count('\n') == 1 and 'Traceback' not in err, err
    return err


def test_vpc_run_animate(tmp_path, capsys):
    from vpc_ros.tools.run import main

    gif = tmp_path / 'o7.gif'
    args = ['omega07', '--quiet', '--max-steps', '4', *(a for o in OVERRIDES for a in ('-p', o))]
    assert main([*args, '--out', str(tmp_path / 'o7'), '--animate', str(gif)]) == 0
    rows = len(read_csv(tmp_path / 'o7' / 'trajectory.csv')['k'])
    assert rows == 5 and _frames(gif)[0] == rows
    capsys.readouterr()
    for bad, needle in ((tmp_path, 'is a folder'), (tmp_path / 'no_dir' / 'a.gif', 'does not exist'),
                        (tmp_path / 'a.mp4', 'must end in .gif')):
        assert main([*args, '--out', str(tmp_path / 'x'), '--animate', str(bad)]) == 2
        assert '--animate' in _one_error_line(capsys, needle)
        assert not (tmp_path / 'x').exists()          # refused before the run


def test_vpc_plot_animate(recorded, tmp_path, capsys):
    from test_bag_tools import write_run_bag
    from vpc_ros.tools.plot_bag import main

    scenario, run, trajectory, _ = recorded
    bag = tmp_path / 'bag'
    write_run_bag(bag, scenario, run)
    gif = tmp_path / 'bag.gif'
    args = [str(bag), 'omega07', *(a for o in OVERRIDES for a in ('-p', o)), '-p', f'run.max_steps:={STEPS}']
    assert main([*args, '--out', str(tmp_path / 'report'), '--animate', str(gif)]) == 0
    rows = len(read_csv(tmp_path / 'report' / 'trajectory.csv')['k'])
    assert rows == len(trajectory['k']) == STEPS + 1 and _frames(gif)[0] == rows
    capsys.readouterr()
    for bad, needle in ((tmp_path, 'is a folder'), (tmp_path / 'no_dir' / 'a.gif', 'does not exist')):
        assert main([*args, '--out', str(tmp_path / 'x'), '--animate', str(bad)]) == 2
        assert '--animate' in _one_error_line(capsys, needle)
        assert not (tmp_path / 'x').exists()
