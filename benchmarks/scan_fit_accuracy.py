"""Accuracy of the laser-scan post fit: fitted circle centre and radius against the true circle.

    .venv/bin/python benchmarks/scan_fit_accuracy.py            # full table, writes docs/scan_fit_accuracy.md
    .venv/bin/python benchmarks/scan_fit_accuracy.py --quick    # a few scans per cell, prints only

Each scan: one post, radius uniform in [0.2, 0.4] m, its centre at ``distance`` (m) from the
scanner at a uniform bearing in [-90, 90] deg; the scanner: 720 rays over 360 deg (0.5 deg),
range 0.05-8 m, Gaussian range noise of std ``noise`` (m).  Fit: the defaults of FitParams
(radius prior 0.3 m, std 0.1 m, bounds 0.05-1 m, jump 0.15 m, 5 points at least) told the
noise: range_noise = max(noise, 0.01 m), max_rms = 3 range_noise.  Centre error: distance (m)
between the fitted and the true centre; radius error: |fitted - true| (m); missed: scans with no
fitted circle within 0.5 m of the true centre.
"""

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from machine import accuracy_main  # noqa: E402

from vpc_ros.sensing.circle_fit import FitParams, fit_scan  # noqa: E402
from vpc_ros.sensing.scan import ScanGeometry, cast_scan  # noqa: E402

DISTANCES = ((0.5, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 4.0))    # m
NOISES = (0.0, 0.01, 0.03)                                        # m
SCAN = ScanGeometry(-np.pi, np.pi / 360.0, 720, 0.05, 8.0)


def params_for(noise):
    """The FitParams the benchmark uses at range noise ``noise`` (m)."""
    sigma = max(noise, 0.01)
    return FitParams(range_noise=sigma, max_rms=3.0 * sigma)


def measure(count=200, seed=2, distances=DISTANCES, noises=NOISES):
    """{(noise, distance_bin): dict(centre, radius: errors (m) per scan, scans, missed, seconds per fit)}."""
    rng = np.random.default_rng(seed)
    out = {}
    for noise in noises:
        params = params_for(noise)
        for dbin in distances:
            centre_err, radius_err, missed, spent = [], [], 0, 0.0
            for _ in range(count):
                d, bearing, r = rng.uniform(*dbin), rng.uniform(-np.pi / 2, np.pi / 2), rng.uniform(0.2, 0.4)
                truth = np.array([d * np.cos(bearing), d * np.sin(bearing)])
                ranges = cast_scan(SCAN, [0.0, 0.0, 0.0], [[*truth, r]], noise_std=noise, rng=rng)
                start = time.perf_counter()
                circles, _ = fit_scan(ranges, SCAN, params)
                spent += time.perf_counter() - start
                near = [c for c in circles if np.linalg.norm(c.centre - truth) < 0.5]
                if not near:
                    missed += 1
                    continue
                best = min(near, key=lambda c: np.linalg.norm(c.centre - truth))
                centre_err.append(np.linalg.norm(best.centre - truth))
                radius_err.append(abs(best.radius - r))
            out[noise, dbin] = dict(centre=np.array(centre_err), radius=np.array(radius_err), scans=count,
                                    missed=missed, seconds=spent / count)
    return out


def stats(values):
    """(median, p95, max) of ``values``, NaN when empty."""
    if not len(values):
        return (float('nan'),) * 3
    return float(np.median(values)), float(np.percentile(values, 95)), float(np.max(values))


def table(results):
    """The Markdown table of ``results`` (measure's), errors in mm."""
    lines = ['| noise (m) | distance (m) | scans | missed | centre error mm median / p95 / max '
             '| radius error mm median / p95 / max | fit ms |', '|---|---|---|---|---|---|---|']
    for (noise, dbin), r in results.items():
        c, e = (np.array(stats(r[k])) * 1e3 for k in ('centre', 'radius'))
        lines.append(f'| {noise:g} | {dbin[0]:g}-{dbin[1]:g} | {r["scans"]} | {r["missed"]} | '
                     f'{c[0]:.1f} / {c[1]:.1f} / {c[2]:.1f} | {e[0]:.1f} / {e[1]:.1f} / {e[2]:.1f} | '
                     f'{r["seconds"] * 1e3:.1f} |')
    return '\n'.join(lines)


def main(argv=None):
    return accuracy_main(argv, __doc__, 'benchmarks/scan_fit_accuracy.py', 'Laser-scan post fit accuracy',
                         measure, table, 'scans', 200, 5)


if __name__ == '__main__':
    sys.exit(main())
