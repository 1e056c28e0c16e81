"""trajectory.csv and predictions.csv: the per-step record of a closed-loop run.

trajectory.csv, one row per control step k (state before the step, input applied):
  time (s), k, x_r, y_r (m), theta_r, theta_p, theta_t (rad), v (m/s), omega_r, omega_p,
  omega_t (rad/s; 0 when the tilt is a fixed mounting angle),
  X1, Y1, ..., XNv, YNv (px, measured S(k)), feature_error (px, ||S(k) - S*||),
  cost (px^2, J of eq. 6), terminal_error (px), terminal_feasible (1/0, empty when the
  constraint is disabled), occultation_violation (px), obstacle_violation (m),
  obstacles_seen, iterations, solve_time_ms, status.
  A last row holds the final state with empty inputs.

predictions.csv, the predicted path at every step, in the world frame:
  k, p (1..Np), x_r, y_r (m, base), x_c, y_c (m), theta_c (rad) (camera).

Both files are plain CSV with a header, readable by any spreadsheet or pandas.
"""

import csv

import numpy as np

STATE = ('x_r', 'y_r', 'theta_r', 'theta_p', 'theta_t')
INPUTS = ('v', 'omega_r', 'omega_p', 'omega_t')
TAIL = ('feature_error', 'cost', 'terminal_error', 'terminal_feasible', 'occultation_violation',
        'obstacle_violation', 'obstacles_seen', 'iterations', 'solve_time_ms', 'status')
PREDICTION_COLUMNS = ('k', 'p', 'x_r', 'y_r', 'x_c', 'y_c', 'theta_c')


def input_values(command):
    """The INPUTS columns of a command Q (3 or 4 values): omega_t 0.0 when it has none."""
    values = [float(v) for v in command]
    return values + [0.0] * (len(INPUTS) - len(values))


def feature_columns(n_points):
    """Column names X1, Y1, ..., for Nv points."""
    return [f'{axis}{j + 1}' for j in range(n_points) for axis in 'XY']


def trajectory_header(n_points):
    """The trajectory.csv header for Nv points."""
    return ['time', 'k', *STATE, *INPUTS, *feature_columns(n_points), *TAIL]


def write_csv(path, header, rows):
    """Write rows (sequences matching header) with a header line."""
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        writer = csv.writer(stream)
        writer.writerow(header)
        writer.writerows(rows)


def columns(header, rows):
    """Rows to {name: array}; numeric where every value is, empty cells as NaN."""
    out = {}
    for i, name in enumerate(header):
        values = [r[i] for r in rows]
        try:
            out[name] = np.array([float(v) if v != '' else np.nan for v in values])
        except ValueError:
            out[name] = np.array(values)
    return out


def read_csv(path):
    """Columns of a CSV as {name: array} (see :func:`columns`)."""
    with open(path, newline='', encoding='utf-8') as stream:
        reader = csv.reader(stream)
        header = next(reader, [])
        return columns(header, list(reader))
