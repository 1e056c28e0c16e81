"""Accuracy of the marker front-end: detected corners and PnP depths against the exact projection.

    .venv/bin/python benchmarks/marker_accuracy.py            # full table, writes docs/marker_accuracy.md
    .venv/bin/python benchmarks/marker_accuracy.py --quick    # a few views per bin, prints only

The shipped landmark (config/omega07.yaml: a 0.4 m square at x = 5 facing -x) as an
AprilTag 36h11 marker (id 0, white quiet zone of one bit, grey 128 background), camera
f = 400 px, 640 x 480.  Each view: camera at ``distance`` (m) from the marker centre, at the
marker centre's height, its bearing from the marker's normal ``angle`` (deg, either side), its
optical axis turned off the marker centre at random while every corner stays 5 px inside the
image.  Corner error: |detected - exact| (px, Euclidean, each corner); depth error:
|z_pnp - z| / z (%, each corner).  'clean': no noise, no blur; 'noisy': Gaussian blur 3 px then
noise of 5 grey levels.  These columns are the full search of each view (no tracking).
'tracked': the same image detected by a MarkerDetector that has just found the marker in the
frame before (the camera 0.1 m further back along its optical axis and turned 2 deg, its own
noise), as feature_extractor.marker_tracking does: its misses, corner errors, and how many views
the tracked pass answered (the others fell back to the full search).
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from machine import accuracy_main  # noqa: E402

from vpc_ros.core.camera import Intrinsics, pose_matrix, project, world_to_camera  # noqa: E402
from vpc_ros.sensing.marker import MarkerGeometry, get_dictionary  # noqa: E402
from vpc_ros.sensing.marker_detect import MarkerDetector, marker_pose  # noqa: E402
from vpc_ros.sensing.marker_render import render_marker  # noqa: E402

POINTS = [5.0, -0.2, 0.3, 5.0, 0.2, 0.3, 5.0, 0.2, 0.7, 5.0, -0.2, 0.7]
DICTIONARY, MARKER_ID = 'DICT_APRILTAG_36h11', 0
DISTANCES = ((0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 6.0))     # m
ANGLES = ((0.0, 20.0), (20.0, 40.0), (40.0, 60.0))                 # deg
CONDITIONS = {'clean': (0.0, 0), 'noisy': (5.0, 3)}                 # (noise std grey levels, blur px)
MARGIN = 5.0                                                        # px inside the image
BEFORE_BACK, BEFORE_TURN = 0.1, 2.0                                  # m, deg: the frame before a tracked view


def sample_views(rng, distance_bin, angle_bin, count, intrinsics, geometry, tries=400):
    """Up to ``count`` world <- camera matrices (4, 4) in a bin, every corner MARGIN px inside the image."""
    views = []
    lo, hi = intrinsics.image_bounds(MARGIN)
    for _ in range(tries * count):
        if len(views) == count:
            break
        d = rng.uniform(*distance_bin)
        a = np.radians(rng.uniform(*angle_bin)) * rng.choice((-1.0, 1.0))
        x, y = geometry.centre[0] - d * np.cos(a), geometry.centre[1] - d * np.sin(a)
        theta = np.arctan2(geometry.centre[1] - y, geometry.centre[0] - x) + rng.uniform(-0.5, 0.5)
        cam = pose_matrix([x, y, theta], geometry.centre[2])
        s, z = project(world_to_camera(cam, geometry.corners), intrinsics.focal_length)
        if np.all(z > 0) and np.all(s > lo) and np.all(s < hi):
            views.append(cam)
    return views


def measure(count=100, seed=1, conditions=CONDITIONS, distances=DISTANCES, angles=ANGLES):
    """{(condition, distance_bin, angle_bin): dict(corner (px, all corners), depth (%), views, missed)}."""
    intrinsics = Intrinsics(400.0, 640, 480)
    geometry = MarkerGeometry.from_points(POINTS)
    dictionary = get_dictionary(DICTIONARY)
    detector = MarkerDetector(DICTIONARY, MARKER_ID, intrinsics, track=False)
    tracker = MarkerDetector(DICTIONARY, MARKER_ID, intrinsics)
    rng = np.random.default_rng(seed)
    rng_before = np.random.default_rng(seed + 1)     # the frames before: the views stay those of `seed`
    out = {}
    for cname, (noise, blur) in conditions.items():
        for dbin in distances:
            for abin in angles:
                corner, depth, missed = [], [], 0
                tracked, tracked_missed, by_tracking = [], 0, 0
                views = sample_views(rng, dbin, abin, count, intrinsics, geometry)
                for cam in views:
                    image = render_marker(geometry, dictionary, MARKER_ID, cam, intrinsics, noise_std=noise,
                                          blur=blur, rng=rng)
                    s, z = project(world_to_camera(cam, geometry.corners), intrinsics.focal_length)
                    tracker.reset()
                    before = render_marker(geometry, dictionary, MARKER_ID, frame_before(cam), intrinsics,
                                           noise_std=noise, blur=blur, rng=rng_before)
                    tracker.detect(before)
                    again = tracker.detect(image)
                    by_tracking += tracker.last_pass == 'tracked'
                    if again.ok:
                        tracked.extend(np.linalg.norm(again.features - s, axis=1))
                    else:
                        tracked_missed += 1
                    found = detector.detect(image)
                    pose = marker_pose(found.features, geometry.side, intrinsics) if found.ok else None
                    if pose is None or not pose.ok:
                        missed += 1
                        continue
                    corner.extend(np.linalg.norm(found.features - s, axis=1))
                    depth.extend(100.0 * np.abs(pose.depths - z) / z)
                out[cname, dbin, abin] = dict(corner=np.array(corner), depth=np.array(depth),
                                              views=len(views), missed=missed, tracked=np.array(tracked),
                                              tracked_missed=tracked_missed, by_tracking=by_tracking)
    return out


def frame_before(camera):
    """``camera`` (4, 4) BEFORE_BACK m back along its optical axis z_c, turned BEFORE_TURN deg about x_c."""
    a = np.radians(BEFORE_TURN)
    before = np.array(camera, dtype=float)
    before[:3, :3] = before[:3, :3] @ np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)],
                                                [0.0, np.sin(a), np.cos(a)]])
    before[:3, 3] -= BEFORE_BACK * before[:3, 2]
    return before


def stats(values):
    """(median, p95, max) of ``values``, NaN when empty."""
    if not len(values):
        return (float('nan'),) * 3
    return float(np.median(values)), float(np.percentile(values, 95)), float(np.max(values))


def table(results):
    """The Markdown table of ``results`` (measure's)."""
    lines = ['| condition | distance (m) | angle (deg) | views | missed | corner px median / p95 / max '
             '| depth % median / p95 / max | tracked: missed | corner px median / p95 / max '
             '| by the tracked pass |', '|---|---|---|---|---|---|---|---|---|---|']
    for (cname, dbin, abin), r in results.items():
        c, d, t = stats(r['corner']), stats(r['depth']), stats(r['tracked'])
        lines.append(f'| {cname} | {dbin[0]:g}-{dbin[1]:g} | {abin[0]:g}-{abin[1]:g} | {r["views"]} | '
                     f'{r["missed"]} | {c[0]:.3f} / {c[1]:.3f} / {c[2]:.3f} '
                     f'| {d[0]:.2f} / {d[1]:.2f} / {d[2]:.2f} | {r["tracked_missed"]} '
                     f'| {t[0]:.3f} / {t[1]:.3f} / {t[2]:.3f} | {r["by_tracking"]} |')
    return '\n'.join(lines)


def main(argv=None):
    return accuracy_main(argv, __doc__, 'benchmarks/marker_accuracy.py', 'Marker front-end accuracy',
                         measure, table, 'views', 100, 3)


if __name__ == '__main__':
    sys.exit(main())
