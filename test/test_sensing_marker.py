"""Marker front-end: geometry from the landmark points, rendering, detection and PnP depths against
the exact projection (camera.world_to_camera, camera.project)."""

import os
import sys

import cv2
import numpy as np
import pytest

from vpc_ros.core.camera import Intrinsics, pose_matrix, project, world_to_camera
from vpc_ros.core.scenario import ConfigError, load_scenario
from vpc_ros.sensing.marker import MarkerGeometry, check_marker, get_dictionary, marker_image
from vpc_ros.sensing.marker_detect import (MarkerDetector, marker_pose, refine_corners_by_edges,
                                          world_from_camera)
from vpc_ros.sensing.marker_render import render_marker

sys.path.insert(0, os.path.join(os.path.dirname(__file__), '..', 'benchmarks'))
import extractor_bench  # noqa: E402
import marker_accuracy  # noqa: E402

POINTS = [5.0, -0.2, 0.3, 5.0, 0.2, 0.3, 5.0, 0.2, 0.7, 5.0, -0.2, 0.7]
NAME = 'DICT_APRILTAG_36h11'
K = Intrinsics(400.0, 640, 480)
GEOMETRY = MarkerGeometry.from_points(POINTS)
DICTIONARY = get_dictionary(NAME)
START = pose_matrix([0.15, -1.45, 0.3], 0.5)       # roughly the camera of omega07's start pose


def exact(camera, geometry=GEOMETRY):
    return project(world_to_camera(camera, geometry.corners), K.focal_length)


def test_geometry_of_the_shipped_landmark():
    points = load_scenario(None).params['landmark.points']
    g = MarkerGeometry.from_points(points)
    assert g.side == pytest.approx(0.4)
    np.testing.assert_allclose(g.normal, [-1.0, 0.0, 0.0], atol=1e-12)      # faces the robot
    np.testing.assert_allclose(g.centre, [5.0, 0.0, 0.5])
    corners = (g.world_from_marker() @ np.c_[g.object_points(), np.ones(4)].T).T[:, :3]
    np.testing.assert_allclose(corners, np.reshape(points, (4, 3)), atol=1e-12)
    assert g.faces(START) and not g.faces(pose_matrix([6.0, 0.0, np.pi], 0.5))


@pytest.mark.parametrize('points, words', [
    ([5, -0.2, 0.3, 5, 0.2, 0.3, 5, 0.2, 0.7, 5, -0.2, 0.72], 'sides'),
    ([5, -0.2, 0.3, 5, 0.2, 0.3, 5, 0.3, 0.3 + 0.15 ** 0.5, 5, -0.1, 0.3 + 0.15 ** 0.5], 'angle'),   # rhombus
    ([5, -0.2, 0.3, 5, 0.2, 0.3, 5.02, 0.2, 0.7, 5, -0.2, 0.7], 'coplanar'),
    ([5, -0.2, 0.3, 5, 0.2, 0.3, 5, 0.2, 0.7], 'four'),
    ([5, 0, 0.5] * 4, 'coincide'),
])
def test_geometry_rejects_what_is_not_a_square(points, words):
    with pytest.raises(ConfigError, match=f'^landmark.points: .*{words}') as info:
        MarkerGeometry.from_points(points)
    assert '\n' not in str(info.value)


def test_check_marker_names_the_parameter():
    assert check_marker(GEOMETRY, NAME, 586, 0.4) is not None
    for args, name in [(('DICT_NOPE', 0, 0.4), 'marker.dictionary'), ((NAME, 587, 0.4), 'marker.id'),
                       ((NAME, -1, 0.4), 'marker.id'), ((NAME, True, 0.4), 'marker.id'),
                       ((NAME, 0, 0.35), 'marker.size'), ((NAME, 0, -1.0), 'marker.size')]:
        with pytest.raises(ConfigError, match=f'^{name}: '):
            check_marker(GEOMETRY, *args)


def test_rendered_bits_sit_where_the_exact_projection_puts_them():
    """Every bit cell's centre, projected exactly, shows that bit of the marker image (corner order kept)."""
    camera = pose_matrix([4.0, 0.1, 0.05], 0.5)
    image = render_marker(GEOMETRY, DICTIONARY, 7, camera, K, background=100)
    bits = marker_image(DICTIONARY, 7, 1)                    # (8, 8): 0 black, 255 white
    n = bits.shape[0]
    g = GEOMETRY
    for row in range(n):
        for col in range(n):
            # cell centre in the marker frame: x right from corner 0, y down from corner 0
            a, b = (col + 0.5) / n * g.side, (row + 0.5) / n * g.side
            world = g.corners[0] + a * g.x_axis - b * g.y_axis
            (s,), _ = project(world_to_camera(camera, world[None]), K.focal_length)
            u, v = np.rint(K.to_pixels(s)).astype(int)
            assert image[v, u] == bits[row, col]
    # the quiet zone (one bit) is white just outside the black square, the background beyond it
    for row, col, grey in [(-0.5, 3.5, 255), (3.5, -0.5, 255), (n + 0.5, 3.5, 255), (3.5, n + 0.5, 255),
                           (-1.5, 3.5, 100), (3.5, n + 1.5, 100)]:
        world = g.corners[0] + (col / n * g.side) * g.x_axis - (row / n * g.side) * g.y_axis
        (s,), _ = project(world_to_camera(camera, world[None]), K.focal_length)
        u, v = np.rint(K.to_pixels(s)).astype(int)
        assert image[v, u] == grey, (row, col)
    assert image[5, 5] == 100


def test_detected_corners_are_the_landmark_points_in_order():
    image = render_marker(GEOMETRY, DICTIONARY, 0, START, K)
    found = MarkerDetector(NAME, 0, K).detect(image)
    s, _ = exact(START)
    assert found.ok, found.status
    assert found.ids == (0,)
    # upside down in this view, 32 px wide: a wrong order would be off by 32 px or more
    assert np.max(np.linalg.norm(found.features - s, axis=1)) < 0.219   # table, 4-6 m, 0-20 deg: max


def test_pose_gives_depths_and_the_camera_pose():
    camera = pose_matrix([3.2, 0.4, -0.1], 0.5)
    found = MarkerDetector(NAME, 0, K).detect(render_marker(GEOMETRY, DICTIONARY, 0, camera, K))
    pose = marker_pose(found.features, GEOMETRY.side, K)
    _, z = exact(camera)
    assert pose.ok
    np.testing.assert_allclose(pose.depths, z, rtol=0.0119)       # table, 1-2 m, 0-20 deg: max 1.19 %
    # with the exact features the pose is exact
    s, z = exact(camera)
    pose = marker_pose(s, GEOMETRY.side, K)
    np.testing.assert_allclose(pose.depths, z, rtol=1e-9)
    np.testing.assert_allclose(world_from_camera(pose, GEOMETRY), camera, atol=1e-9)
    assert not marker_pose(np.full((4, 2), np.nan), 0.4, K).ok
    # corners detected in a view symmetric about the image's middle row: IPPE_SQUARE and IPPE give
    # NaN for them; the pose (SQPNP) must reproject onto them
    s = np.array([[80.85637445610797, -25.499911980070237], [85.97490129931498, 142.99805163491004],
                  [-85.97490263724666, 142.99804790286169], [-80.85637242983267, -25.499911980070237]])
    pose = marker_pose(s, GEOMETRY.side, K)
    assert pose.ok and np.all(pose.depths > 0)
    back, _ = project(pose.corners_camera(GEOMETRY.side), K.focal_length)
    np.testing.assert_allclose(back, s, atol=0.05)


def _edge_fit_with_arrays(image, pixels, bits, samples=24, iterations=2, min_bit=2.5):
    """The edge fit of refine_corners_by_edges written with numpy arrays and cv2.remap (the reference)."""
    img = image.astype(np.float32)
    p = pixels.copy()
    for _ in range(iterations):
        lines = []
        for j in range(4):
            a, b = p[j], p[(j + 1) % 4]
            length = np.linalg.norm(b - a)
            t = (b - a) / length
            n = np.array([t[1], -t[0]])
            n = n if np.dot(n, (a + b) / 2.0 - p.mean(axis=0)) >= 0 else -n
            line = (a, t)
            if length >= min_bit * bits:
                half = 0.45 * length / bits
                offsets = np.linspace(-half, half, max(int(np.ceil(2 * half / 0.25)), 5))
                base = a + np.linspace(0.15, 0.85, samples)[:, None] * (b - a)
                coords = (base[:, None, :] + offsets[None, :, None] * n).astype(np.float32)
                profile = cv2.remap(img, coords[..., 0], coords[..., 1], cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE)
                rise = np.clip(np.diff(profile, axis=1), 0.0, None)
                weight = rise.sum(axis=1)
                good = weight > 1e-3
                if good.sum() >= 3:
                    points = base[good] + ((rise[good] @ ((offsets[1:] + offsets[:-1]) / 2.0))
                                           / weight[good])[:, None] * n
                    c = points.mean(axis=0)
                    line = (c, np.linalg.svd(points - c)[2][0])
            lines.append(line)
        new = np.empty((4, 2))
        for j in range(4):
            (c1, d1), (c2, d2) = lines[j - 1], lines[j]
            s1, _ = np.linalg.solve(np.array([d1, -d2]).T, c2 - c1)
            new[j] = c1 + s1 * d1
        p = new
    return p


def test_compiled_edge_fit_equals_the_array_formulation():
    """The same fit sampled by cv2.remap (its coordinates in 1/32 px) and in numpy: within 1e-3 px,
    on clean and noisy views from 0.5 to 6 m; and the fit moves the detector's corners (by more)."""
    rng = np.random.default_rng(5)
    plain = MarkerDetector(NAME, 0, K, edge_refine=False)
    moved, checked = [], 0
    for distances in marker_accuracy.DISTANCES:
        for camera in marker_accuracy.sample_views(rng, distances, (0.0, 40.0), 3, K, GEOMETRY):
            for noise, blur in ((0.0, 0), (5.0, 3)):
                image = render_marker(GEOMETRY, DICTIONARY, 0, camera, K, noise_std=noise, blur=blur, rng=rng)
                corners, ids, _ = plain.detector.detectMarkers(image)
                if ids is None or len(corners) == 0:
                    continue
                pixels = corners[0].reshape(4, 2).astype(float)
                fitted = refine_corners_by_edges(image, pixels, DICTIONARY.markerSize + 2)
                reference = _edge_fit_with_arrays(image, pixels, DICTIONARY.markerSize + 2)
                np.testing.assert_allclose(fitted, reference, atol=1e-3, rtol=0.0)
                moved.append(np.abs(fitted - pixels).max())
                checked += 1
    assert checked >= 20
    assert np.median(moved) > 1e-2


# Bounds from docs/marker_accuracy.md (100 views per bin), per condition, over the bins of 0.5-2 m and
# of 0.5-6 m: (largest corner p95 px, corner max px, depth max %, views missed); the tracked columns
# are within the same corner bounds and misses.
BOUNDS = {('clean', 2.0): (0.128, 0.234, 1.40, 0), ('clean', 6.0): (0.425, 0.768, 3.62, 0),
          ('noisy', 2.0): (0.348, 0.614, 2.08, 0), ('noisy', 6.0): (0.671, 0.976, 4.88, 2)}


def test_accuracy_short_form_within_the_measured_table():
    results = marker_accuracy.measure(count=3, seed=11)
    for (condition, far), (p95, corner_max, depth_max, missed) in BOUNDS.items():
        rows = [r for (c, d, _), r in results.items() if c == condition and d[1] <= far]
        assert all(r['views'] == 3 for r in rows)
        assert sum(r['missed'] for r in rows) <= missed
        corner = np.concatenate([r['corner'] for r in rows])
        depth = np.concatenate([r['depth'] for r in rows])
        assert np.median(corner) <= p95, (condition, far)
        assert np.max(corner) <= corner_max, (condition, far)
        assert np.max(depth) <= depth_max, (condition, far)
        tracked = np.concatenate([r['tracked'] for r in rows])
        assert sum(r['tracked_missed'] for r in rows) <= missed
        assert np.median(tracked) <= p95 and np.max(tracked) <= corner_max, (condition, far)


def test_benchmark_short_form_prints_the_table(capsys):
    assert marker_accuracy.main(['--quick']) == 0
    out = capsys.readouterr().out
    assert out.startswith('machine: ')
    rows = [line for line in out.splitlines() if line.startswith('| clean') or line.startswith('| noisy')]
    assert len(rows) == 2 * len(marker_accuracy.DISTANCES) * len(marker_accuracy.ANGLES)


def test_id_not_found_and_other_marker_in_view():
    camera = pose_matrix([3.0, 0.0, 0.0], 0.5)
    other = render_marker(GEOMETRY, DICTIONARY, 5, camera, K)
    found = MarkerDetector(NAME, 0, K).detect(other)
    assert not found.ok and 'marker id 0 not found' in found.status and '[5]' in found.status
    assert np.all(np.isnan(found.features))
    # marker 0 on the left and marker 5 on the right of the same view
    left = MarkerGeometry.from_points(np.reshape(POINTS, (4, 3)) + [0.0, 0.35, 0.0])
    right = MarkerGeometry.from_points(np.reshape(POINTS, (4, 3)) - [0.0, 0.35, 0.0])
    a = render_marker(left, DICTIONARY, 0, camera, K)
    b = render_marker(right, DICTIONARY, 5, camera, K)
    both = np.where(b != 128, b, a)
    found = MarkerDetector(NAME, 0, K).detect(both)
    assert not found.ok and found.status == 'other marker ids in view: [5]' and found.ids == (0, 5)
    assert MarkerDetector(NAME, 0, K).detect(a).ok


def approach(distances, noise=5.0, blur=3):
    """(camera, image, exact features) towards the marker (extractor_bench.approach_views, seed 4)."""
    _, views = extractor_bench.approach_views(distances, noise, blur, seed=4)
    return [(camera, image, exact(camera)[0]) for camera, image in views]


def test_tracking_keeps_the_full_search_accuracy():
    """Approaching from 2 to 0.6 m with noise and blur, the tracked pass answers every image after the
    first, its corners within the measured bounds of the full search (docs/marker_accuracy.md)."""
    tracker, full = MarkerDetector(NAME, 0, K), MarkerDetector(NAME, 0, K, track=False)
    passes = []
    for _, image, s in approach(np.linspace(2.0, 0.6, 15)):
        tracked, searched = tracker.detect(image), full.detect(image)
        passes.append(tracker.last_pass)
        assert tracked.ok and searched.ok and full.last_pass == 'full'
        assert np.max(np.linalg.norm(tracked.features - s, axis=1)) <= BOUNDS['noisy', 2.0][1]
        assert np.max(np.linalg.norm(searched.features - s, axis=1)) <= BOUNDS['noisy', 2.0][1]
    assert passes == ['full'] + ['tracked'] * 14


def test_tracking_falls_back_to_the_full_search():
    """A marker shrunk to under half its side, or another marker of its size: the full search
    answers.  A marker under half the tracked one's side is not seen while tracking (the documented
    limit), and is with tracking off."""
    (_, near, _), (_, far, s_far) = approach([0.8, 3.0], noise=0.0, blur=0)
    detector = MarkerDetector(NAME, 0, K)
    assert detector.detect(near).ok and detector.last_pass == 'full'
    found = detector.detect(far)
    assert found.ok and detector.last_pass == 'full'
    assert np.max(np.linalg.norm(found.features - s_far, axis=1)) <= BOUNDS['clean', 6.0][1]
    # another marker of the same size beside it
    camera = pose_matrix([3.0, 0.0, 0.0], 0.5)
    left = MarkerGeometry.from_points(np.reshape(POINTS, (4, 3)) + [0.0, 0.35, 0.0])
    right = MarkerGeometry.from_points(np.reshape(POINTS, (4, 3)) - [0.0, 0.35, 0.0])
    alone = render_marker(left, DICTIONARY, 0, camera, K)
    both = np.where((b := render_marker(right, DICTIONARY, 5, camera, K)) != 128, b, alone)
    detector = MarkerDetector(NAME, 0, K)
    assert detector.detect(alone).ok
    found = detector.detect(both)
    assert not found.ok and found.status == 'other marker ids in view: [5]' and detector.last_pass == 'full'
    # a small marker (a quarter of the side) beside the tracked one
    small = MarkerGeometry.from_points(np.reshape(POINTS, (4, 3)) * [1.0, 0.25, 0.25] + [0.0, -0.4, 0.4])
    with_small = np.where((c := render_marker(small, DICTIONARY, 5, camera, K)) != 128, c, alone)
    detector = MarkerDetector(NAME, 0, K)
    detector.detect(alone)
    assert detector.detect(with_small).ok and detector.last_pass == 'tracked'
    found = MarkerDetector(NAME, 0, K, track=False).detect(with_small)
    assert not found.ok and found.status == 'other marker ids in view: [5]'


class InnerContour:
    """A tracked pass that returns the black border's inner contour: the quad half a bit inside."""

    def __init__(self, tracker):
        self.tracker = tracker

    def __getattr__(self, name):
        return getattr(self.tracker, name)

    def detectMarkers(self, image):  # noqa: N802  (OpenCV's name)
        corners, ids, rejected = self.tracker.detectMarkers(image)
        quad = corners[0].reshape(4, 2)
        bit = np.mean(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1)) / (DICTIONARY.markerSize + 2)
        inward = (quad.mean(axis=0) - quad) / np.linalg.norm(quad.mean(axis=0) - quad, axis=1)[:, None]
        return (np.float32(quad + 0.5 * np.sqrt(2.0) * bit * inward).reshape(1, 4, 2),), ids, rejected


def test_a_wrong_contour_from_the_tracked_pass_does_not_move_the_corners():
    """The tracked pass's corners are used only once the edge fit has settled on the marker's edge:
    from the inner contour they end at the full search's accuracy, or the full search answers."""
    for _, image, s in approach([1.0, 0.7], noise=5.0, blur=3):
        detector = MarkerDetector(NAME, 0, K)
        assert detector.detect(image).ok
        detector.tracker = InnerContour(detector.tracker)
        found = detector.detect(image)
        assert found.ok
        assert np.max(np.linalg.norm(found.features - s, axis=1)) <= BOUNDS['noisy', 2.0][1]


def test_marker_timing_short_form_tracks_the_approach():
    """extractor_bench's marker timing: every approach view but the first by the tracked pass."""
    times = extractor_bench.marker_times(runs=1, count=8)
    assert set(times) == set(extractor_bench.MARKER_CONDITIONS)
    for m in times.values():
        assert m['tracked_share'] == 7 / 8 and m['full_ms'] > 0 and m['tracked_ms'] > 0


def test_marker_cut_by_the_border():
    # the camera turns left: the marker slides out over the right border
    detector = MarkerDetector(NAME, 0, K)
    seen = []
    for yaw in np.linspace(0.0, 0.7, 36):
        camera = pose_matrix([3.5, 0.0, yaw], 0.5)
        u = K.to_pixels(exact(camera)[0])[:, 0]
        found = detector.detect(render_marker(GEOMETRY, DICTIONARY, 0, camera, K))
        seen.append((u.max(), found))
        if u.max() < 640 - 3.5:
            assert found.ok, (yaw, found.status)
        else:                                              # a corner within 3 px of the border or out
            assert not found.ok and 'border' in found.status and np.all(np.isnan(found.features)), yaw
    assert any(u > 640 and u - 0.4 * 400 / 1.5 < 640 for u, _ in seen)     # partly out in some views
    # inside, within a wider border margin: reported, not returned
    camera = pose_matrix([3.5, 0.0, 0.3], 0.5)
    gap = 640 - K.to_pixels(exact(camera)[0])[:, 0].max()
    image = render_marker(GEOMETRY, DICTIONARY, 0, camera, K)
    assert MarkerDetector(NAME, 0, K, border_margin=gap - 5).detect(image).ok
    found = MarkerDetector(NAME, 0, K, border_margin=gap + 5).detect(image)
    assert not found.ok and 'touches the image border' in found.status


def test_nothing_drawn_behind_the_camera_or_from_the_back():
    for camera in (pose_matrix([6.0, 0.0, 0.0], 0.5),          # past the marker, looking away
                   pose_matrix([6.0, 0.0, np.pi], 0.5),        # behind the marker, looking at its back
                   pose_matrix([4.9, 0.0, np.pi / 2], 0.5)):   # beside it: corners on both sides of z = 0
        image = render_marker(GEOMETRY, DICTIONARY, 0, camera, K, background=90)
        assert np.all(image == 90)
        assert 'not found' in MarkerDetector(NAME, 0, K).detect(image).status


def test_noise_and_blur_change_the_image_as_asked():
    clean = render_marker(GEOMETRY, DICTIONARY, 0, START, K).astype(float)
    blurred = render_marker(GEOMETRY, DICTIONARY, 0, START, K, blur=5).astype(float)
    expected = np.rint(cv2.GaussianBlur(clean.astype(np.float32), (5, 5), 0))
    np.testing.assert_allclose(blurred, expected, atol=1)
    noisy = render_marker(GEOMETRY, DICTIONARY, 0, START, K, noise_std=4.0, rng=np.random.default_rng(0))
    background = noisy[:100, :100].astype(float)
    assert abs(background.std() - 4.0) < 0.2 and abs(background.mean() - 128) < 0.2
    for kwargs, words in [({'blur': 4}, 'blur'), ({'background': 300}, 'background'),
                          ({'quiet_zone': -1}, 'quiet_zone'), ({'supersample': 0}, 'supersample')]:
        with pytest.raises(ValueError, match=words):
            render_marker(GEOMETRY, DICTIONARY, 0, START, K, **kwargs)


def test_wrong_image_is_reported_not_raised():
    found = MarkerDetector(NAME, 0, K).detect(np.zeros((10, 10), np.uint8))
    assert not found.ok and 'mono8 image of 480 x 640' in found.status
