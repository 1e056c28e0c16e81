"""Figures of a real closed-loop run: files written, and the plotted data match the CSVs."""

import numpy as np
import pytest

from vpc_ros.core.closed_loop import run_closed_loop
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.figures import make_figures, write_figures
from vpc_ros.tools.trajectory_file import PREDICTION_COLUMNS, read_csv, trajectory_header, write_csv

PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
OVERRIDES = ['obstacles.circles:=[2.0, -0.5, 0.3]', 'obstacles.sensor_range:=1.5',
             'vpc.obstacle_constraint.enabled:=true', 'vpc.terminal_constraint.enabled:=true',
             'vpc.occultation_constraint.enabled:=true', 'vpc.occultation_constraint.margin:=20.0',
             'vpc.prediction_horizon:=20', 'vpc.control_horizon:=10']


def _cell(value):
    return '' if value is None else int(value) if isinstance(value, bool) else value


def write_run(run, out_dir):
    """trajectory.csv and predictions.csv of a run (a test stand-in for the production writer)."""
    sc = run.scenario
    rows, preds = [], []
    for s in run.steps:
        r = s.result
        rows.append([s.k * sc.delta_t, s.k, *s.state[:4], *r.command, *s.features.ravel(), s.feature_error,
                     r.cost, r.terminal_error, _cell(r.terminal_feasible), r.occultation_violation,
                     r.obstacle_violation, s.obstacles_seen, r.iterations, r.solve_time_ms, r.status])
        x, y, th = s.state[:3]
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        base = r.prediction.base_xy @ rot.T + [x, y]
        cam = r.prediction.camera_pose
        cam_xy = cam[:, :2] @ rot.T + [x, y]
        for p in range(len(base)):
            preds.append([s.k, p + 1, *base[p], *cam_xy[p], cam[p, 2] + th])
    k = len(run.steps)
    error = float(np.linalg.norm(run.final_features - run.desired))
    rows.append([k * sc.delta_t, k, *run.final_state[:4], '', '', '', *run.final_features.ravel(), error,
                 *[''] * 9])
    header = trajectory_header(len(run.desired))
    write_csv(out_dir / 'trajectory.csv', header, rows)
    write_csv(out_dir / 'predictions.csv', PREDICTION_COLUMNS, preds)
    return read_csv(out_dir / 'trajectory.csv'), read_csv(out_dir / 'predictions.csv')


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    """(scenario, trajectory, predictions, dir) of a short run with one obstacle."""
    sc = load_scenario(None, OVERRIDES)
    out = tmp_path_factory.mktemp('run')
    trajectory, predictions = write_run(run_closed_loop(sc, max_steps=25), out)
    return sc, trajectory, predictions, out


def _line(ax, label):
    (line,) = [ln for ln in ax.get_lines() if ln.get_label() == label]
    return line


def test_pngs_written(recorded):
    sc, trajectory, predictions, out = recorded
    paths = write_figures(sc, trajectory, predictions, out / 'fig', title='one obstacle')
    assert sorted(p.rsplit('/', 1)[-1] for p in paths) == ['image_plane.png', 'inputs.png', 'top_view.png']
    for path in paths:
        with open(path, 'rb') as stream:
            data = stream.read()
        assert data.startswith(PNG_MAGIC)
        assert len(data) > 20_000


def test_plotted_data_match_csv(recorded):
    sc, trajectory, predictions, _ = recorded
    figs = make_figures(sc, trajectory, predictions)
    assert len(trajectory['k']) > 5 and np.isnan(trajectory['v'][-1])

    top = figs['top_view'].axes[0]
    base = _line(top, 'base path')
    np.testing.assert_allclose(base.get_xdata(), trajectory['x_r'])
    np.testing.assert_allclose(base.get_ydata(), trajectory['y_r'])
    first = predictions['k'] == 0
    predicted = _line(top, 'predicted camera path (k=0)')
    np.testing.assert_allclose(predicted.get_xydata()[1:], np.column_stack(
        (predictions['x_c'][first], predictions['y_c'][first])))

    image = figs['image_plane'].axes[0]
    n_points = len(sc.landmark)
    first_xy = np.array([[trajectory[f'X{j}'][0], trajectory[f'Y{j}'][0]] for j in range(1, n_points + 1)])
    last_xy = np.array([[trajectory[f'X{j}'][-1], trajectory[f'Y{j}'][-1]] for j in range(1, n_points + 1)])
    np.testing.assert_allclose(_line(image, 'initial').get_xydata(), sc.intrinsics.to_pixels(first_xy))
    np.testing.assert_allclose(_line(image, 'final').get_xydata(), sc.intrinsics.to_pixels(last_xy))
    np.testing.assert_allclose(_line(image, 'desired').get_xydata(),
                               sc.intrinsics.to_pixels(sc.desired_features()))
    assert image.get_ylim()[0] > image.get_ylim()[1]  # v grows downwards
    # a feature to the left of the principal point (Y > 0) is in the left half of the image
    left = first_xy[:, 1] > 0
    assert np.all(_line(image, 'initial').get_xdata()[left] < sc.intrinsics.width / 2)


def test_final_row_only_and_no_obstacles(tmp_path):
    sc = load_scenario(None, [])
    run = run_closed_loop(sc, max_steps=1)
    run.steps.clear()
    trajectory, _ = write_run(run, tmp_path)
    paths = write_figures(sc, trajectory, {}, tmp_path / 'fig')
    assert len(paths) == 3
