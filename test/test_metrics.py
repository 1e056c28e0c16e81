"""summary.json's visibility figures: inside the image, and inside the tightened boundary S_min/S_max."""

import numpy as np
import pytest

from vpc_ros.core.metrics import summarise
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.run import resolve_config
from vpc_ros.tools.trajectory_file import columns, trajectory_header


def table(features):
    """A trajectory table whose rows have the given features (rows, Nv, 2) px; the last is the final row."""
    features = np.asarray(features, dtype=float)
    header = trajectory_header(features.shape[1])
    rows = []
    for i, f in enumerate(features):
        final = i == len(features) - 1
        values = dict.fromkeys(header, 0.0)
        values.update(dict(zip([h for h in header if h[0] in 'XY' and h[1:].isdigit()], f.reshape(-1))))
        values.update(feature_error=10.0, status='final' if final else 'solved', terminal_feasible=1.0,
                      x_r=-5.0, y_r=-5.0)
        if final:
            values.update(v='', omega_r='', omega_p='', omega_t='')
        rows.append([values[h] for h in header])
    return columns(header, rows)


# the four points well inside any boundary (px, from the principal point: X down, Y left)
INSIDE = [[50.0, -50.0], [50.0, 50.0], [-50.0, 50.0], [-50.0, -50.0]]


@pytest.mark.parametrize('config, enabled', [('omega05', False), ('omega06', True)])
def test_boundary_excess_and_image_are_reported_apart(config, enabled):
    """Margin 79 px on a 640 x 480 image: S_min/S_max = -+161 px (X), -+241 px (Y).  Point 2's X
    at 170 px is 9 px beyond the boundary, point 4's Y at -255 px 14 px beyond it: both still
    inside the image; measured whether or not the constraint was imposed."""
    sc = load_scenario(resolve_config(config))
    crossing = np.array([INSIDE, INSIDE, INSIDE, INSIDE])
    crossing[1, 1, 0] = 170.0
    crossing[2, 3, 1] = -255.0
    s = summarise(sc, table(crossing))
    assert s['occultation_constraint_enabled'] is enabled
    assert s['features_in_image_always'] is True
    assert s['features_in_tightened_boundary_always'] is False
    assert s['max_tightened_boundary_excess_px'] == pytest.approx(14.0, abs=1e-9)
    assert s['features_in_bounds_always'] is s['features_in_tightened_boundary_always']
    inside = summarise(sc, table([INSIDE] * 3))
    assert inside['features_in_tightened_boundary_always'] is True
    assert inside['max_tightened_boundary_excess_px'] == 0.0


def test_leaving_the_image_is_also_beyond_the_boundary():
    sc = load_scenario(resolve_config('omega05'))
    out = np.array([INSIDE, INSIDE, INSIDE])
    out[1, 0, 0] = 250.0                                    # 10 px below the image's 240 px
    s = summarise(sc, table(out))
    assert s['features_in_image_always'] is False and s['first_step_out_of_image'] == 1
    assert s['max_tightened_boundary_excess_px'] == pytest.approx(250.0 - 161.0, abs=1e-9)
