"""Feature extraction throughput on 640x480 mono8 images (images/s, median of 5 runs).

    .venv/bin/python benchmarks/extractor_bench.py

OpenCV runs on feature_extractor.threads threads (default 1), as in the node.
Images: the start view of omega07 and three random visible views with noise 10 and
blur 3, the goal view, and a pattern spread over most of the image; the extractor
is reset before each image, so every one pays the full pattern match.

Then the marker detector (aruco), ms per image (median over the images and 5 runs): omega07's
landmark as a marker seen from APPROACH views, 3 m to 0.7 m from it straight ahead with a small
yaw, clean and with noise 5 and blur 3 (the noisy condition of docs/marker_accuracy.md); the full
search of every image (MarkerDetector(track=False)) beside the tracked detector taking the views
in order (feature_extractor.marker_tracking), with the share of images its tracked pass answered.
"""

import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from machine import machine  # noqa: E402

from vpc_ros.core.camera import pose_matrix  # noqa: E402
from vpc_ros.core.closed_loop import measure_features  # noqa: E402
from vpc_ros.core.scenario import load_scenario  # noqa: E402
from vpc_ros.sensing.marker import MarkerGeometry, get_dictionary  # noqa: E402
from vpc_ros.sensing.marker_detect import MarkerDetector  # noqa: E402
from vpc_ros.sensing.marker_render import render_marker  # noqa: E402
from vpc_ros.tools.run import resolve_config  # noqa: E402
from vpc_ros.vision import FeatureExtractor, render  # noqa: E402
from vpc_ros.vision.extractor import use_opencv_threads  # noqa: E402

APPROACH = 24                  # views of the marker timing
MARKER_CONDITIONS = {'clean': (0.0, 0), 'noisy': (5.0, 3)}    # (noise std grey levels, blur px)


def throughput(runs=5, rounds=40):
    """Extraction rate on the benchmark images: {images_per_s (median of ``runs``), min, max, runs}."""
    sc = load_scenario(resolve_config('omega07'))
    p = sc.params
    use_opencv_threads(p['feature_extractor.threads'])
    extractor = FeatureExtractor(sc.intrinsics, sc.desired_features(), p['feature_extractor.threshold'],
                                 p['feature_extractor.min_area'])
    rng = np.random.default_rng(6)
    states = [sc.initial_state] + [sc.initial_state + rng.normal(0.0, [0.3, 0.3, 0.05, 0.05, 0.0])
                                   for _ in range(3)]
    images = []
    for state in states:
        features, depth = measure_features(sc, state)
        images.append(render(features, depth, sc.intrinsics, 4.0, 10.0, 3, np.random.default_rng(7)))
    goal = sc.desired_features()
    images.append(render(goal, np.full(len(goal), 1.0), sc.intrinsics, 4.0))
    images.append(render(goal * [2.6, 3.6], np.full(len(goal), 1.0), sc.intrinsics, 4.0))
    rates = []
    for _ in range(runs):
        start = time.perf_counter()
        for _ in range(rounds):
            for mono, depth_image in images:
                extractor.reset()
                if not extractor.extract(mono, depth_image).ok:
                    raise RuntimeError('extraction failed on a benchmark image')
        rates.append(rounds * len(images) / (time.perf_counter() - start))
    return {'images_per_s': float(np.median(rates)), 'min': float(min(rates)), 'max': float(max(rates)),
            'runs': runs, 'opencv_threads': cv2.getNumThreads()}


def approach_views(distances, noise=0.0, blur=0, seed=8):
    """(omega07's scenario, [(camera (4, 4) world <- camera, mono8 image)]) of its marker.

    The landmark as its marker, seen from ``distances`` (m) straight ahead of it, the camera
    swaying a little sideways and in yaw.
    """
    sc = load_scenario(resolve_config('omega07'))
    p = sc.params
    geometry = MarkerGeometry.from_points(sc.landmark.ravel())
    dictionary = get_dictionary(p['landmark.marker.dictionary'])
    rng = np.random.default_rng(seed)
    centre = geometry.centre
    views = []
    for k, d in enumerate(distances):
        camera = pose_matrix([centre[0] - d, centre[1] + 0.05 * np.sin(k), 0.03 * np.cos(k)], centre[2])
        image = render_marker(geometry, dictionary, p['landmark.marker.id'], camera, sc.intrinsics,
                              noise_std=noise, blur=blur, rng=rng)
        views.append((camera, image))
    return sc, views


def marker_times(runs=5, count=APPROACH):
    """{condition: {full_ms, tracked_ms (median per image), tracked_share}} on the approach views."""
    out = {}
    for name, (noise, blur) in MARKER_CONDITIONS.items():
        sc, views = approach_views(np.linspace(3.0, 0.7, count), noise, blur)
        images = [image for _, image in views]
        p = sc.params
        full = MarkerDetector(p['landmark.marker.dictionary'], p['landmark.marker.id'], sc.intrinsics,
                              track=False)
        tracker = MarkerDetector(p['landmark.marker.dictionary'], p['landmark.marker.id'], sc.intrinsics)
        times = {'full': [], 'tracked': []}
        tracked = 0
        for _ in range(runs):
            tracker.reset()
            for image in images:
                for key, detector in (('full', full), ('tracked', tracker)):
                    start = time.perf_counter()
                    found = detector.detect(image)
                    times[key].append(time.perf_counter() - start)
                    if not found.ok:
                        raise RuntimeError(f'marker not found in an approach view ({key}): {found.status}')
                tracked += tracker.last_pass == 'tracked'
        out[name] = {'full_ms': 1e3 * float(np.median(times['full'])),
                     'tracked_ms': 1e3 * float(np.median(times['tracked'])),
                     'tracked_share': tracked / (runs * len(images))}
    return out


def main():
    """Print the throughput and the marker detection times."""
    try:
        rate = throughput()
        marker = marker_times()
    except RuntimeError as exc:
        raise SystemExit(str(exc)) from None
    print(f'machine: {machine()}')
    print(f'feature extraction: {rate["images_per_s"]:.0f} images/s (640x480 mono8, median of '
          f'{rate["runs"]} runs, min {rate["min"]:.0f}, max {rate["max"]:.0f}, '
          f'{rate["opencv_threads"]} OpenCV thread(s))')
    for name, m in marker.items():
        print(f'marker detection, {name}, {APPROACH} views 3 to 0.7 m: full search {m["full_ms"]:.2f} ms, '
              f'tracked {m["tracked_ms"]:.2f} ms per image (median; {100 * m["tracked_share"]:.0f} % of the '
              'images by the tracked pass)')


if __name__ == '__main__':
    main()
