"""Feature extraction throughput on 640x480 mono8 images (images/s, median of 5 runs).

    .venv/bin/python benchmarks/extractor_bench.py

OpenCV runs on feature_extractor.threads threads (default 1), as in the node.
Images: the start view of omega07 and three random visible views with noise 10 and
blur 3, the goal view, and a pattern spread over most of the image; the extractor
is reset before each image, so every one pays the full pattern match.
"""

import time

import cv2
import numpy as np

from vpc_ros.core.closed_loop import measure_features
from vpc_ros.core.scenario import load_scenario
from vpc_ros.tools.run import resolve_config
from vpc_ros.vision import FeatureExtractor, render
from vpc_ros.vision.extractor import use_opencv_threads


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


def main():
    """Print the throughput."""
    try:
        rate = throughput()
    except RuntimeError as exc:
        raise SystemExit(str(exc)) from None
    print(f'feature extraction: {rate["images_per_s"]:.0f} images/s (640x480 mono8, median of '
          f'{rate["runs"]} runs, min {rate["min"]:.0f}, max {rate["max"]:.0f}, '
          f'{rate["opencv_threads"]} OpenCV thread(s))')


if __name__ == '__main__':
    main()
