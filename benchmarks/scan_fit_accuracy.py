"""Accuracy of the laser-scan post fit: fitted circle centre and radius against the true circle.

    .venv/bin/python benchmarks/scan_fit_accuracy.py            # full table, writes docs/scan_fit_accuracy.md
    .venv/bin/python benchmarks/scan_fit_accuracy.py --quick    # a few scans per cell, prints only

Each scan: one post, radius uniform in [0.2, 0.4] m, its centre at ``distance`` (m) from the
scanner at a uniform bearing in [-90, 90] deg; the scanner: 720 rays over 360 deg (0.5 deg),
range 0.05-8 m, Gaussian range noise of std ``noise`` (m).  Fit: the defaults of FitParams
(radius prior 0.3 m, std 0.1 m, bounds 0.05-1 m, jump 0.15 m, 5 points at least) told the
noise: range_noise = max(noise, 0.01 m), max_rms = 3 range_noise.  Centre error: distance (m)
between the fitted and the true centre; radius error: |fitted - true| (m); missed: scans with no
fitted circle within 0.5 m of the true centre.  The posts of these rows show the whole near
side: an arc (about the centre) of 2 arccos(r / d), 74-174 deg (133-174 deg from 1 m on).
"""

import dataclasses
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
ARCS = ((10, 20), (20, 30), (30, 45), (45, 60), (60, 90), (90, 120))    # deg, the visible arc's bins
# (label, post radii (m), radius_prior_std (m), noises (m)): the defaults on posts of any radius,
# the defaults on posts of the prior's radius (those of the closed loop), that radius told
ARC_SETTINGS = (('0.2-0.4 m, std 0.1', (0.2, 0.4), 0.1, (0.0, 0.01, 0.03)),
                ('0.3 m, std 0.1', (0.3, 0.3), 0.1, (0.01, 0.03)),
                ('0.3 m, std 0.02', (0.3, 0.3), 0.02, (0.01, 0.03)))
CUTS = ('side', 'centre')
ARC_DISTANCE = (1.0, 2.5)                                                 # m
ARC_HEADING = """## Posts seen on a short arc

In the closed loop a post is often seen on part of its near side only: a nearer post hides the
rest (one end of the arc at the post's limb, the other where the nearer post begins: cut
`side`), or a range limit does (obstacles.sensor_range = 1 m: the cap nearest the sensor, cut
`centre`).  Each scan: one post, radius 0.2-0.4 m, its centre 1-2.5 m away at a bearing in
-90..90 deg, of whose readings only those of an arc of the bin are kept (the others +inf); arc:
the angle about the true centre that the kept noise-free returns span (what
benchmarks/real_sensors_study.py reports for its fits); readings: how many are kept.  Near-edge
error: |(|c| - r) fitted - (|c| - r) true|, the error of the distance from the sensor to the
post's edge.  The same fit parameters as above; missed: no circle within 0.5 m (fewer than 5
readings, or the cluster was dropped).  A fit of docs/real_sensors.md (its worst fits are listed
with their arc, readings and arc ends) is looked up here by its cut, arc, posts and noise.

Reading: the error grows as the arc shortens and its readings thin out.  The centre and the
radius err together along the line of sight, so on a cap (cut centre), whose near point is seen,
the near-edge error stays far below the centre error; less so on a side arc.  Side arcs under
about 30 deg keep fewer than 5 readings and are dropped.  Telling the fit the radius (std 0.02
m) removes most of the radius error, and with it most of the centre error on side arcs; on caps
of few readings the bearing of the centre stays loose."""


def arc_span(points, centre):
    """The arc (deg) of a circle about ``centre`` (2,) that ``points`` (n, 2) cover, seen from the centre.

    The spread of the points' bearings about the centre, measured from their mean bearing: an arc of
    less than 360 deg (a post seen from outside shows less than 180 deg).
    """
    offset = np.asarray(points, dtype=float) - np.asarray(centre, dtype=float)
    bearing = np.arctan2(offset[:, 1], offset[:, 0])
    mean = np.arctan2(np.mean(np.sin(bearing)), np.mean(np.cos(bearing)))
    rel = np.angle(np.exp(1j * (bearing - mean)))
    return float(np.degrees(rel.max() - rel.min()))


def unlimited(scan):
    """``scan`` without its range limits (0 to 1e6 m): noise-free returns beyond range_max count."""
    return ScanGeometry(scan.angle_min, scan.angle_increment, scan.count, 0.0, 1e6)


def ray_hits(scan, circles):
    """Noise-free ranges (K, count) (m) of the rays of ``scan`` from the origin to each circle alone.

    circles: (K, 3) [x, y, r] in the scan frame; ranges unlimited by range_max, inf on a miss (the
    first return of ray i is the minimum of column i, from the circle of its argmin).
    """
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    far = unlimited(scan)
    return np.stack([cast_scan(far, [0.0, 0.0, 0.0], c[None]) for c in circles]).reshape(-1, scan.count)


def cluster_view(scan, first, last, circles, hits=None, readings=None):
    """How a post is seen in the readings ``first``..``last`` of ``scan``: a dict.

    circles: (K, 3) true posts [x, y, r] in the scan frame; hits: ray_hits(scan, circles) if known;
    readings: the scan's (noisy) ranges (count,) m, if known.  post: the circle most of these rays
    hit first (-1: none); count: readings; span_deg: arc_span of their noise-free returns about its
    centre; distance: of its centre (m); ends: why the arc stops before ray first and after ray
    last, each 'limb' (the ray misses the post), 'occluded' (the ray meets another post before it),
    'range' (the post is beyond range_max there, or its noisy reading is not valid), 'scan end' (no
    further ray: the field of view, or the unwrapped +-180 deg seam), 'split' (the post goes on
    within range: the arc was cut by the segmentation or the fit).
    """
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    each = ray_hits(scan, circles) if hits is None else hits
    ranges = each.min(axis=0) if len(each) else np.full(scan.count, np.inf)
    post = np.where(np.isfinite(ranges), np.argmin(each, axis=0) if len(each) else -1, -1)
    rays = np.arange(first, last + 1)
    mine = post[rays][post[rays] >= 0]
    k = int(np.bincount(mine).argmax()) if len(mine) else -1
    if k < 0:
        return dict(post=-1, count=len(rays), span_deg=float('nan'), distance=float('nan'), ends=('', ''))
    on = rays[post[rays] == k]
    points = unlimited(scan).points(ranges)[on]

    def cause(i):
        if i < 0 or i >= scan.count:
            return 'scan end'
        if not np.isfinite(each[k, i]):
            return 'limb'
        if post[i] != k:
            return 'occluded'
        cut = readings is not None and not scan.valid(readings[i:i + 1])[0]
        return 'range' if each[k, i] > scan.range_max or cut else 'split'

    return dict(post=k, count=len(rays), span_deg=arc_span(points, circles[k, :2]),
                distance=float(np.linalg.norm(circles[k, :2])), ends=(cause(first - 1), cause(last + 1)))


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


def cut_to_arc(scan, post, arc, cut, side=1):
    """Mask (count,) of the rays of ``scan`` (sensor at the origin) that keep an ``arc`` (deg) of ``post``.

    post: [x, y, r] (m) in the scan frame; cut 'centre': the arc about the point nearest the sensor
    (a range limit cuts the rest); 'side': the arc from the limb on ``side`` (+1: counter-clockwise
    about the centre, -1: clockwise) inwards (a nearer post hides the rest).  Rays missing the post
    are not kept.
    """
    x, y, r = post
    hit = ray_hits(scan, [post])[0]
    ok = np.isfinite(hit)
    points = unlimited(scan).points(hit)                  # NaN where the ray misses
    with np.errstate(invalid='ignore'):
        rel = np.angle(np.exp(1j * (np.arctan2(points[:, 1] - y, points[:, 0] - x) - np.arctan2(-y, -x))))
    half = np.radians(arc) / 2.0
    if cut == 'centre':
        keep = np.abs(rel) <= half
    elif cut == 'side':
        keep = side * rel >= np.arccos(r / np.hypot(x, y)) - 2.0 * half
    else:
        raise ValueError(f"cut: must be 'centre' or 'side'; got {cut!r}")
    return ok & keep


def draw_arc_post(rng, cut, arc_bin, radii, distance=ARC_DISTANCE, tries=100):
    """(post [x, y, r] (m), keep: cut_to_arc's mask) of one scan of measure_arcs, drawn from ``rng``.

    The post: radius uniform in ``radii``, centre at a distance uniform in ``distance`` (m) and a
    bearing uniform in -90..90 deg; the arc drawn uniform in ``arc_bin`` (deg) until the arc_span of
    the kept noise-free returns lies in it (at most ``tries`` draws).
    """
    for _ in range(tries):
        d, b, r = rng.uniform(*distance), rng.uniform(-np.pi / 2, np.pi / 2), rng.uniform(*radii)
        post = np.array([d * np.cos(b), d * np.sin(b), r])
        keep = cut_to_arc(SCAN, post, rng.uniform(*arc_bin), cut, rng.choice((-1, 1)))
        if keep.sum() < 2:
            continue
        points = unlimited(SCAN).points(ray_hits(SCAN, [post])[0])[keep]
        if arc_bin[0] <= arc_span(points, post[:2]) < arc_bin[1]:
            break
    return post, keep


def measure_arcs(count=200, seed=3, settings=ARC_SETTINGS, arcs=ARCS, cuts=CUTS):
    """{(setting, cut, arc_bin, noise): dict(centre, radius, edge: errors (m), readings, scans, missed)}.

    Each scan: a post of draw_arc_post, of whose readings only the kept ones are left (the others
    +inf), fitted with params_for(noise) told the setting's radius prior std.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for cut in cuts:
        for arc_bin in arcs:
            for label, radii, prior_std, noises in settings:
                for noise in noises:
                    params = dataclasses.replace(params_for(noise), radius_prior_std=prior_std)
                    errs = {'centre': [], 'radius': [], 'edge': []}
                    readings, missed = [], 0
                    for _ in range(count):
                        post, keep = draw_arc_post(rng, cut, arc_bin, radii)
                        ranges = cast_scan(SCAN, [0.0, 0.0, 0.0], [post], noise_std=noise, rng=rng)
                        ranges[~keep] = np.inf
                        readings.append(int(keep.sum()))
                        circles, _ = fit_scan(ranges, SCAN, params)
                        near = [c for c in circles if np.linalg.norm(c.centre - post[:2]) < 0.5]
                        if not near:
                            missed += 1
                            continue
                        best = min(near, key=lambda c: np.linalg.norm(c.centre - post[:2]))
                        for key, value in zip(('centre', 'radius', 'edge'), fit_errors(best, post)):
                            errs[key].append(value)
                    out[label, cut, arc_bin, noise] = dict(**{k: np.array(v) for k, v in errs.items()},
                                                           readings=np.array(readings), scans=count,
                                                           missed=missed)
    return out


def fit_errors(circle, post):
    """(centre, radius, near-edge) errors (m) of a fitted circle against the true ``post`` [x, y, r].

    Both in the scan frame; near edge: the distance from the sensor to the post's edge, |c| - r.
    """
    edge = np.linalg.norm(circle.centre) - circle.radius - (np.linalg.norm(post[:2]) - post[2])
    return (float(np.linalg.norm(circle.centre - post[:2])), float(abs(circle.radius - post[2])),
            float(abs(edge)))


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


def arc_table(results):
    """The Markdown table of ``results`` (measure_arcs'), errors in mm."""
    lines = ['| cut | arc (deg) | radius, prior std | noise (m) | scans | missed | readings median (min-max) '
             '| centre error mm median / p95 / max | radius error mm median / p95 / max '
             '| near-edge error mm median / p95 / max |', '|---|---|---|---|---|---|---|---|---|---|']
    for (label, cut, abin, noise), r in results.items():
        c, e, g = (np.array(stats(r[k])) * 1e3 for k in ('centre', 'radius', 'edge'))
        n = r['readings']
        lines.append(f'| {cut} | {abin[0]:g}-{abin[1]:g} | {label} | {noise:g} | {r["scans"]} | '
                     f'{r["missed"]} | '
                     f'{np.median(n):.0f} ({n.min()}-{n.max()}) | '
                     f'{c[0]:.1f} / {c[1]:.1f} / {c[2]:.1f} | {e[0]:.1f} / {e[1]:.1f} / {e[2]:.1f} | '
                     f'{g[0]:.1f} / {g[1]:.1f} / {g[2]:.1f} |')
    return '\n'.join(lines)


def measure_both(count):
    """(measure(count), measure_arcs(count)): the whole posts and the posts seen on an arc."""
    return measure(count), measure_arcs(count)


def report(results):
    """Both tables of measure_both's ``results``, the arcs' under its own heading."""
    posts, arcs = results
    return table(posts) + '\n\n' + ARC_HEADING + '\n\n' + arc_table(arcs)


def main(argv=None):
    return accuracy_main(argv, __doc__, 'benchmarks/scan_fit_accuracy.py', 'Laser-scan post fit accuracy',
                         measure_both, report, 'scans', 200, 5)


if __name__ == '__main__':
    sys.exit(main())
