"""Laser scan: ray casting against the exact geometry, circle fitting against the true circles,
REP-117 readings, walls, touching posts, association across scans."""

import os
import sys

import numpy as np
import pytest

from vpc_ros.sensing.circle_fit import FitParams, algebraic_circle, fit_circle, fit_scan, segment
from vpc_ros.sensing.circle_tracker import CircleTracker
from vpc_ros.sensing.scan import ScanGeometry, cast_scan, compose, relative

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'benchmarks'))
import scan_fit_accuracy  # noqa: E402

SCAN = ScanGeometry(-np.pi, np.pi / 360.0, 720, 0.05, 8.0)


def test_ray_casting_is_exact():
    circles = np.array([[2.0, 0.0, 0.3], [1.0, -1.2, 0.25], [-3.0, 2.0, 0.5], [4.0, 0.1, 0.4]])
    ranges = cast_scan(SCAN, [0.0, 0.0, 0.0], circles)
    a = SCAN.angles()
    ahead = np.argmin(np.abs(a))
    assert ranges[ahead] == pytest.approx(1.7, abs=1e-12)            # straight at the first post
    hit = np.isfinite(ranges)
    points = ranges[hit, None] * np.stack((np.cos(a[hit]), np.sin(a[hit])), axis=-1)
    on = np.abs(np.linalg.norm(points[:, None, :] - circles[None, :, :2], axis=-1) - circles[:, 2])
    assert np.all(on.min(axis=1) < 1e-9)                              # every return on a circle
    # no circle crosses a ray before its return (sampled along the ray), and +inf rays miss all
    for i in range(0, SCAN.count, 7):
        stop = ranges[i] if np.isfinite(ranges[i]) else SCAN.range_max
        t = np.linspace(0.0, stop, 400)[:-1]
        p = t[:, None] * np.array([np.cos(a[i]), np.sin(a[i])])
        assert np.all(np.linalg.norm(p[:, None, :] - circles[None, :, :2], axis=-1) > circles[:, 2] - 1e-9)
    assert not np.isfinite(ranges[np.argmin(np.abs(a - np.pi / 2))])  # nothing to the left
    # the fourth post is hidden behind the first
    assert not np.any(np.abs(np.linalg.norm(points - circles[3, :2], axis=1) - 0.4) < 1e-9)


def test_sensor_and_robot_poses_compose():
    circles_world = np.array([[3.0, 1.0, 0.3], [1.5, -0.5, 0.2]])
    robot = np.array([0.5, 0.2, 0.4])
    sensor = np.array([0.2, 0.05, -0.3])
    world = cast_scan(SCAN, sensor, circles_world, robot_pose=robot)
    in_robot = np.c_[relative(robot, circles_world[:, :2]), circles_world[:, 2]]
    np.testing.assert_allclose(cast_scan(SCAN, sensor, in_robot), world, atol=1e-12)
    # from the sensor's own frame
    sensor_world = np.array([*compose(robot, sensor[:2]), robot[2] + sensor[2]])
    in_sensor = np.c_[relative(sensor_world, circles_world[:, :2]), circles_world[:, 2]]
    np.testing.assert_allclose(cast_scan(SCAN, [0.0, 0.0, 0.0], in_sensor), world, atol=1e-12)


def test_rep117_limits_and_noise():
    near = ScanGeometry(-0.1, 0.01, 21, 0.5, 3.0)
    np.testing.assert_array_equal(cast_scan(near, [0, 0, 0], [[0.6, 0.0, 0.3]]), -np.inf)   # 0.3 m < 0.5
    assert np.all(np.isposinf(cast_scan(near, [0, 0, 0], [[3.5, 0.0, 0.3]])))              # 3.2 m > 3
    assert np.all(np.isneginf(cast_scan(near, [0, 0, 0], [[0.1, 0.0, 0.3]])))              # inside
    exact = cast_scan(SCAN, [0, 0, 0], [[2.0, 0.0, 0.3]])
    noisy = cast_scan(SCAN, [0, 0, 0], [[2.0, 0.0, 0.3]], noise_std=0.01, rng=np.random.default_rng(3))
    hit = np.isfinite(exact)
    assert np.array_equal(hit, np.isfinite(noisy))
    d = noisy[hit] - exact[hit]
    assert 0.006 < d.std() < 0.014 and abs(d.mean()) < 0.006           # 35 draws of std 0.01
    with pytest.raises(ValueError, match='scan.range_max'):
        ScanGeometry(range_min=1.0, range_max=0.5)


@pytest.mark.parametrize('centre, radius', [([2.0, 0.5], 0.3), ([0.8, -0.4], 0.2), ([3.5, 1.0], 0.4)])
def test_fit_of_a_noiseless_post(centre, radius):
    ranges = cast_scan(SCAN, [0, 0, 0], [[*centre, radius]])
    circles, dropped = fit_scan(ranges, SCAN, FitParams())
    assert len(circles) == 1 and not dropped
    # table, noise 0: centre max 0.9 mm, radius max 0.7 mm (the radius prior pulls a little)
    assert np.linalg.norm(circles[0].centre - centre) < 0.9e-3
    assert abs(circles[0].radius - radius) < 0.7e-3


def test_full_circle_and_short_arc():
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    centre = np.array([2.0, -1.0])
    full = centre + 0.35 * np.c_[np.cos(t), np.sin(t)]
    c, r = algebraic_circle(full)
    np.testing.assert_allclose(c, centre, atol=1e-12)
    assert r == pytest.approx(0.35, abs=1e-12)
    # a 30 deg arc of the near side, noiseless: the geometric fit recovers the circle
    t = np.pi - np.arctan2(1.0, 2.0) + np.radians(np.linspace(-15, 15, 12))
    arc = centre + 0.35 * np.c_[np.cos(t), np.sin(t)]
    c, r, rms = fit_circle(arc, FitParams(radius_prior=0.35))
    np.testing.assert_allclose(c, centre, atol=1e-6)
    assert r == pytest.approx(0.35, abs=1e-6) and rms < 1e-6
    # with a wrong prior a short arc gives a radius between the prior and the truth, the centre behind
    # the arc on the bearing of the true centre
    c, r, _ = fit_circle(arc, FitParams(radius_prior=0.2, radius_prior_std=0.05))
    assert np.linalg.norm(c) > np.max(np.linalg.norm(arc, axis=1))
    assert 0.2 < r < 0.35
    assert abs(np.arctan2(c[1], c[0]) - np.arctan2(centre[1], centre[0])) < 1e-3


def test_two_touching_posts_give_two_circles():
    posts = np.array([[2.0, -0.3, 0.3], [2.0, 0.3, 0.3]])               # touching at (2, 0)
    ranges = cast_scan(SCAN, [0, 0, 0], posts)
    assert len(segment(ranges, SCAN, FitParams().jump)) == 1             # no jump between them
    circles, dropped = fit_scan(ranges, SCAN, FitParams())
    assert len(circles) == 2 and not dropped
    found = sorted(circles, key=lambda c: c.centre[1])
    for c, truth in zip(found, posts):
        assert np.linalg.norm(c.centre - truth[:2]) < 0.9e-3 and abs(c.radius - 0.3) < 0.7e-3


def test_noisy_posts_within_the_measured_table():
    rng = np.random.default_rng(8)
    # table, 1-2 m: centre max 11.6 mm at 1 cm noise, 50.1 mm at 3 cm
    for noise, bound in ((0.01, 0.0116), (0.03, 0.0501)):
        for _ in range(10):
            d, b, r = rng.uniform(1.0, 2.0), rng.uniform(-1.5, 1.5), rng.uniform(0.2, 0.4)
            truth = d * np.array([np.cos(b), np.sin(b)])
            ranges = cast_scan(SCAN, [0, 0, 0], [[*truth, r]], noise_std=noise, rng=rng)
            circles, _ = fit_scan(ranges, SCAN, scan_fit_accuracy.params_for(noise))
            assert len(circles) == 1
            assert np.linalg.norm(circles[0].centre - truth) < bound


def test_nan_inf_and_out_of_range_readings():
    ranges = cast_scan(SCAN, [0, 0, 0], [[2.0, 0.0, 0.3]])
    hit = np.flatnonzero(np.isfinite(ranges))
    mid = hit[len(hit) // 2]
    with_nan = ranges.copy()
    with_nan[[mid - 3, mid, mid + 4]] = np.nan                         # erroneous readings: skipped
    circles, dropped = fit_scan(with_nan, SCAN, FitParams())
    assert len(circles) == 1 and not dropped and circles[0].count == len(hit) - 3
    assert np.linalg.norm(circles[0].centre - [2.0, 0.0]) < 0.9e-3
    for bad in (np.inf, -np.inf, 9.0, 0.01):                            # a break: two arcs
        split = ranges.copy()
        split[mid] = bad
        assert [len(c) for c in segment(split, SCAN, 0.15)] == [mid - hit[0], hit[-1] - mid]
    only_bad = np.full(SCAN.count, np.nan)
    only_bad[::3], only_bad[1::3] = np.inf, -np.inf
    assert fit_scan(only_bad, SCAN) == ([], [])
    with pytest.raises(ValueError, match='ranges: expected 720'):
        fit_scan(ranges[:10], SCAN)


def test_wall_and_few_points_are_dropped_with_a_reason():
    a = SCAN.angles()
    ranges = np.full(SCAN.count, np.inf)
    wall = np.abs(a) < 0.5
    ranges[wall] = 2.0 / np.cos(a[wall])                                # the wall x = 2
    ranges[np.abs(a - 2.0) < 0.004] = 1.5                               # two lone readings
    circles, dropped = fit_scan(ranges, SCAN, FitParams())
    assert circles == []
    reasons = sorted(d.reason for d in dropped)
    assert len(reasons) == 2
    assert reasons[0].startswith('straight segment, wall-like') and reasons[1].startswith('too few points')
    # a noisy wall too
    noisy = ranges + np.where(wall, np.random.default_rng(1).normal(0, 0.01, SCAN.count), 0.0)
    circles, dropped = fit_scan(noisy, SCAN, FitParams())
    assert circles == [] and any(d.reason.startswith('straight segment') for d in dropped)


def test_post_in_front_of_a_wall():
    a = SCAN.angles()
    ranges = np.full(SCAN.count, np.inf)
    wall = np.abs(a) < 0.6
    ranges[wall] = 3.0 / np.cos(a[wall])
    post = cast_scan(SCAN, [0, 0, 0], [[2.0, 0.2, 0.25]])
    ranges = np.fmin(ranges, post)                                      # the post hides the wall
    circles, dropped = fit_scan(ranges, SCAN, FitParams())
    assert len(circles) == 1 and np.linalg.norm(circles[0].centre - [2.0, 0.2]) < 0.9e-3
    assert dropped and all(d.reason.startswith(('straight', 'too few')) for d in dropped)


def test_tracker_keeps_ids():
    tracker = CircleTracker(gate=0.3, max_missed=1)
    posts = np.array([[2.0, 0.0], [2.0, 1.0], [3.0, -1.0]])
    assert tracker.update(posts) == [0, 1, 2]
    rng = np.random.default_rng(0)
    for _ in range(5):                                                  # jitter, shuffled order
        order = rng.permutation(3)
        moved = posts[order] + rng.normal(0, 0.05, (3, 2))
        assert tracker.update(moved) == list(order)
    assert tracker.update(np.array([[2.0, 0.0], [5.0, 5.0]])) == [0, 3]   # a new post, two unseen
    assert tracker.update(np.array([[2.0, 0.0]])) == [0]                 # 1 and 2 missed twice: gone
    assert tracker.update(np.array([[2.0, 1.0], [2.0, 0.02]])) == [4, 0]
    assert tracker.update(np.array([[2.5, 0.0]])) == [5]                 # beyond the gate: new id
    assert tracker.update(np.zeros((0, 2))) == []
    with pytest.raises(ValueError, match='gate'):
        CircleTracker(gate=0)


def test_benchmark_short_form_prints_the_table(capsys):
    assert scan_fit_accuracy.main(['--quick']) == 0
    out = capsys.readouterr().out
    assert out.startswith('machine: ')
    rows = [line for line in out.splitlines() if line.startswith('| 0')]
    assert len(rows) == len(scan_fit_accuracy.DISTANCES) * len(scan_fit_accuracy.NOISES)
    assert all(line.split('|')[4].strip() == '0' for line in rows)      # no post missed


# -- short arcs: the arc a post is seen on, and the fit on it ------------------------------------

def test_arc_span_of_points_on_a_known_arc():
    centre = np.array([2.0, -1.0])
    for start, span in ((170.0, 60.0), (-20.0, 35.0), (150.0, 100.0)):      # the second crosses 0, the
        t = np.radians(start + np.linspace(0.0, span, 13))                 # third the +-180 deg seam
        points = centre + 0.3 * np.c_[np.cos(t), np.sin(t)]
        assert scan_fit_accuracy.arc_span(points, centre) == pytest.approx(span, abs=1e-9)


def near_side(d, r, angles):
    """Closed form: the returns on a post at (d, 0) of radius r of the rays at ``angles`` (rad)."""
    t = d * np.cos(angles) - np.sqrt(r**2 - (d * np.sin(angles))**2)
    return t[:, None] * np.c_[np.cos(angles), np.sin(angles)]


def test_cluster_view_of_a_whole_post_and_of_a_range_cut_cap():
    d, r = 2.0, 0.3
    post = np.array([[d, 0.0, r]])
    ranges = cast_scan(SCAN, [0, 0, 0], post)
    (circle,), _ = fit_scan(ranges, SCAN, FitParams())
    view = scan_fit_accuracy.cluster_view(SCAN, circle.first, circle.last, post)
    # the rays within asin(r / d) of the x axis hit it: at 0.5 deg, -8.5 .. 8.5 deg
    seen = SCAN.angles()[np.abs(SCAN.angles()) < np.arcsin(r / d)]
    assert view['post'] == 0 and view['count'] == len(seen) == 35
    assert view['ends'] == ('limb', 'limb') and view['distance'] == pytest.approx(d)
    edge = near_side(d, r, seen[[0, -1]])
    expected = np.degrees(np.abs(np.diff(np.arctan2(edge[:, 1], edge[:, 0] - d) % (2 * np.pi))))[0]
    assert view['span_deg'] == pytest.approx(expected, abs=1e-6)
    assert view['span_deg'] < np.degrees(2 * np.arccos(r / d))                # inside the limbs
    # a range limit of 1.75 m keeps the cap |a| < a1 with d cos a - sqrt(r^2 - d^2 sin^2 a) = 1.75
    short = ScanGeometry(SCAN.angle_min, SCAN.angle_increment, SCAN.count, SCAN.range_min, 1.75)
    cut = cast_scan(short, [0, 0, 0], post)
    (circle,), _ = fit_scan(cut, short, FitParams())
    view = scan_fit_accuracy.cluster_view(short, circle.first, circle.last, post, readings=cut)
    a = SCAN.angles()
    inside = np.abs(a) < np.arcsin(r / d)
    kept = a[inside][np.linalg.norm(near_side(d, r, a[inside]), axis=1) <= 1.75]
    assert view['count'] == len(kept) and view['ends'] == ('range', 'range')


def test_cluster_view_of_a_post_half_hidden_and_the_study_records():
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'benchmarks'))
    import real_sensors_study

    posts = np.array([[2.0, 0.0, 0.3], [1.2, 0.25, 0.15]])        # the second hides the first's left
    ranges = cast_scan(SCAN, [0, 0, 0], posts)
    circles, _ = fit_scan(ranges, SCAN, FitParams())
    records = real_sensors_study.view_of_fits(SCAN, circles, posts, 7, ranges)
    far = [rec for rec in records if rec['post'] == 0]
    assert len(far) == 1 and far[0]['step'] == 7
    # its rays from the right limb (-asin(0.15)) up to the near post's right tangent
    a = SCAN.angles()
    near_tangent = np.arctan2(0.25, 1.2) - np.arcsin(0.15 / np.hypot(1.2, 0.25))
    expected = np.count_nonzero((a > -np.arcsin(0.15)) & (a < near_tangent))
    assert far[0]['count'] == expected and far[0]['ends'] == ('limb', 'occluded')
    assert far[0]['span_deg'] < 0.75 * np.degrees(2 * np.arccos(0.15))
    c = circles[[i for i, rec in enumerate(records) if rec['post'] == 0][0]]
    assert far[0]['centre_mm'] == pytest.approx(1e3 * np.linalg.norm(c.centre - posts[0, :2]))
    assert far[0]['edge_mm'] == pytest.approx(1e3 * abs(np.linalg.norm(c.centre) - c.radius - 1.7))


@pytest.mark.parametrize('cut', ['centre', 'side'])
def test_cut_to_arc_keeps_the_arc_asked_for(cut):
    post = np.array([1.5, 0.4, 0.3])
    keep = scan_fit_accuracy.cut_to_arc(SCAN, post, 40.0, cut, side=-1)
    hit = cast_scan(SCAN, [0, 0, 0], [post])
    a = SCAN.angles()
    on = np.isfinite(hit)
    points = hit[on, None] * np.c_[np.cos(a[on]), np.sin(a[on])]
    bearing = np.degrees(np.arctan2(points[:, 1] - 0.4, points[:, 0] - 1.5) - np.arctan2(-0.4, -1.5))
    bearing = (bearing + 180.0) % 360.0 - 180.0                  # about the direction to the sensor
    if cut == 'centre':
        inside = np.abs(bearing) <= 20.0
    else:                                                         # from the clockwise limb inwards
        inside = bearing <= -np.degrees(np.arccos(0.3 / np.hypot(1.5, 0.4))) + 40.0
    assert not np.any(keep & ~on)
    np.testing.assert_array_equal(keep[on], inside)
    assert 20.0 < scan_fit_accuracy.arc_span(points[inside], post[:2]) <= 40.0


def test_short_noisy_arc_is_not_fitted_by_a_small_circle():
    # a 40 deg cap, 3 cm noise: from the algebraic start alone most fits ended at r ~ 0.07 m,
    # 0.2-0.3 m off; the prior's start gives the circle (docs/scan_fit_accuracy.md, centre 30-45 deg)
    post = np.array([1.5, 0.4, 0.3])
    keep = scan_fit_accuracy.cut_to_arc(SCAN, post, 40.0, 'centre')
    params = scan_fit_accuracy.params_for(0.03)
    errors = []
    for seed in range(20):
        ranges = cast_scan(SCAN, [0, 0, 0], [post], noise_std=0.03, rng=np.random.default_rng(seed))
        centre, radius, _ = fit_circle(SCAN.points(ranges)[keep], params)
        assert radius > 0.2
        errors.append(np.linalg.norm(centre - post[:2]))
    assert max(errors) < 0.1 and np.median(errors) < 0.05


def test_study_reading_names_the_rows_below_d_s():
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'benchmarks'))
    import real_sensors_study

    fit = dict(step=3, centre_mm=40.0, radius_mm=38.0, edge_mm=6.5, count=9, span_deg=31.0, distance=1.3,
               ends=('occluded', 'range'))
    rows = [dict(config='omega09', noise='scan 0.01 m', obstacles='scan', worst_fits=[fit], fit_error_mm=40.0,
                 clearance_m=0.1003, d_s=0.1),
            dict(config='omega10', noise='scan 0.01 m', obstacles='scan',
                 worst_fits=[dict(fit, span_deg=12.0)], fit_error_mm=55.0, clearance_m=0.0988, d_s=0.1)]
    text = real_sensors_study.shortarc(rows)
    assert '12-31 deg' in text and '9-9 readings' in text and 'occluded, range' in text
    assert 'but omega10 (scan 0.01 m): below it by 1.20 mm' in text
    rows[1]['clearance_m'] = 0.1
    assert real_sensors_study.shortarc(rows).endswith('stays at or above d_s in every row.')
    table = real_sensors_study.worst_table(rows).splitlines()
    assert len(table) == 4 and table[2].split('|')[4].strip() == '40.0'
