"""Posts from a laser scan: clusters of readings, a circle fitted to each, with a radius prior.

Segmentation (REP-117 readings): valid readings (finite, within [range_min, range_max]) are
grouped along the scan; a NaN (erroneous reading) is skipped without splitting, its neighbours
compared across it; +inf (no return), -inf (too close) and finite readings out of
[range_min, range_max] end a cluster; so does a jump between the ranges of neighbouring valid
readings of more than ``jump`` (m) or 5 sqrt(2) ``range_noise`` (a 5-sigma difference of noise).
The scan is not wrapped around (a post across angle_min / angle_max is two clusters).

Fit of a cluster (points in the scan frame, m): scipy.optimize.least_squares from two starts, the
algebraic least-squares circle (Kasa; when it lies behind the arc within the bounds) and the
prior's circle behind the arc's mean point, the lower cost kept (on a short noisy arc the Kasa
start often ends at the radius bound: with 3 cm noise on 30-45 deg arcs the median centre error
was 263 mm from it alone, 65 mm from both, 40 scans); the refinement is on the
centre in polar form (rho, phi) from the sensor and the radius r, minimising
sum(((|p_i - c| - r) / (sigma max(cos_i, MIN_COS)))^2) + ((r - r0) / sigma_r)^2: the distance
of a reading to the circle over the cosine of the ray's incidence on it is its range error (the
noise is along the rays; unweighted, the fit shrinks the circle: 3 cm noise at 0.5-1 m gave a
median centre error of 27.5 mm, 8.1 mm weighted); sigma = ``range_noise``,
r0 = ``radius_prior``, sigma_r = ``radius_prior_std``; within the bounds
r in ``radius_bounds`` and rho >= the cluster's nearest range: the scanner sees only the near side
of a post, so its centre lies behind the visible arc.  Dropped, with a reason: fewer than
``min_points`` readings; a straight (wall-like) segment (a line within ``max_rms`` whose free
circle is huge, or that the circle does not beat by CURVATURE_F while the cluster is longer than
a post's diameter or the circle's radius is at its bound); a fit whose RMS residual exceeds
``max_rms`` after trying to split the cluster in two (two touching posts give no jump).
"""

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

MIN_COS = 0.3             # incidence cosine floor of the range-error weighting (about 73 deg)
STRAIGHT_RADIUS = 5.0     # x the radius bound: a free circle this large fits a straight segment
# the circle's curvature must explain the points better than a line by an F statistic
# n (line_rms^2 - circle_rms^2) / circle_rms^2 above this (F(1, n - 3) at 0.1 % is under 11 for n >= 50)
CURVATURE_F = 16.0


@dataclass(frozen=True)
class FitParams:
    """Circle-fitting parameters (m unless stated)."""

    radius_prior: float = 0.3
    radius_prior_std: float = 0.1
    radius_bounds: tuple = (0.05, 1.0)
    range_noise: float = 0.01
    max_rms: float = 0.03
    jump: float = 0.15
    min_points: int = 5

    def __post_init__(self):
        lo, hi = self.radius_bounds
        checks = [('radius_bounds', 0 < lo < hi, '[min, max] with 0 < min < max'),
                  ('radius_prior', lo <= self.radius_prior <= hi, 'within radius_bounds'),
                  ('radius_prior_std', self.radius_prior_std > 0, '> 0'),
                  ('range_noise', self.range_noise > 0, '> 0'),
                  ('max_rms', self.max_rms > 0, '> 0'),
                  ('jump', self.jump > 0, '> 0'),
                  ('min_points', isinstance(self.min_points, int) and self.min_points >= 3,
                   'an integer >= 3')]
        for name, ok, allowed in checks:
            if not ok:
                raise ValueError(f'scan_fit.{name}: must be {allowed}; got {getattr(self, name)!r}')


@dataclass
class Circle:
    """A fitted post: ``centre`` (2,) [x, y] and ``radius`` (m) in the scan frame.

    ``rms``: RMS residual (m); ``first``..``last``: scan indices of its readings; ``count``: how many.
    """

    centre: np.ndarray
    radius: float
    rms: float
    first: int
    last: int
    count: int


@dataclass
class Dropped:
    """A cluster of readings ``first``..``last`` that gave no circle, and why."""

    first: int
    last: int
    reason: str


def segment(ranges, scan, jump):
    """Clusters of valid readings: a list of index arrays (scan order), split as the module says."""
    r = np.asarray(ranges, dtype=float)
    valid = scan.valid(r)
    clusters, current = [], []
    for i in range(len(r)):
        if valid[i]:
            if current and abs(r[i] - r[current[-1]]) > jump:
                clusters.append(current)
                current = []
            current.append(i)
        elif not np.isnan(r[i]):                       # +inf, -inf or out of range: a break
            if current:
                clusters.append(current)
            current = []
    if current:
        clusters.append(current)
    return [np.array(c) for c in clusters]


def algebraic_circle(points):
    """Kasa least-squares circle through points (n, 2): (centre (2,), radius), NaN when degenerate."""
    p = np.asarray(points, dtype=float)
    a = np.c_[2.0 * p, np.ones(len(p))]
    sol, _, rank, _ = np.linalg.lstsq(a, np.sum(p**2, axis=1), rcond=None)
    if rank < 3:
        return np.full(2, np.nan), float('nan')
    centre = sol[:2]
    return centre, float(np.sqrt(max(sol[2] + centre @ centre, 0.0)))


def _line_rms(points):
    centred = points - points.mean(axis=0)
    return float(np.linalg.svd(centred, compute_uv=False)[-1] / np.sqrt(len(points)))


def fit_circle(points, params):
    """Circle (centre (2,), radius, rms) fitted to ``points`` (n, 2) in the scan frame (sensor at 0)."""
    p = np.asarray(points, dtype=float)
    lo, hi = params.radius_bounds
    near = float(np.min(np.linalg.norm(p, axis=1)))
    mid = p.mean(axis=0)
    starts = [(mid + params.radius_prior * mid / np.linalg.norm(mid), params.radius_prior)]
    centre, radius = algebraic_circle(p)
    if np.all(np.isfinite(centre)) and np.linalg.norm(centre) > near and lo <= radius <= hi:
        starts.insert(0, (centre, radius))
    sigma = params.range_noise
    rays = p / np.linalg.norm(p, axis=1)[:, None]

    def residuals(x):
        c = x[0] * np.array([np.cos(x[1]), np.sin(x[1])])
        offset = p - c
        dist = np.linalg.norm(offset, axis=1)
        # the normal distance to the circle as a range error: divided by the cosine of incidence
        cos = np.abs(np.sum(rays * offset, axis=1)) / np.maximum(dist, 1e-12)
        return np.append((dist - x[2]) / (sigma * np.maximum(cos, MIN_COS)),
                         (x[2] - params.radius_prior) / params.radius_prior_std)

    best = None
    for centre, radius in starts:
        x0 = np.array([max(np.linalg.norm(centre), near * (1 + 1e-9)), np.arctan2(centre[1], centre[0]),
                       float(np.clip(radius, lo, hi))])
        fit = least_squares(residuals, x0, bounds=([near, -np.inf, lo], [np.inf, np.inf, hi]), method='trf',
                            x_scale=[0.1, 0.1, 0.1])
        if best is None or fit.cost < best.cost:
            best = fit
    rho, phi, r = best.x
    centre = rho * np.array([np.cos(phi), np.sin(phi)])
    rms = float(np.sqrt(np.mean((np.linalg.norm(p - centre, axis=1) - r) ** 2)))
    return centre, float(r), rms


def _fit_cluster(points, index, params, depth):
    """([Circle], [Dropped]) for the readings ``index`` (scan indices) at ``points`` (n, 2)."""
    first, last = int(index[0]), int(index[-1])
    n = len(index)
    if n < params.min_points:
        return [], [Dropped(first, last, f'too few points ({n} < {params.min_points})')]
    lo, hi = params.radius_bounds
    _, free_radius = algebraic_circle(points)
    line_rms = _line_rms(points)
    if line_rms <= params.max_rms and not free_radius <= STRAIGHT_RADIUS * hi:
        return [], [Dropped(first, last, f'straight segment, wall-like (line RMS {line_rms:.3f} m, '
                                         f'free circle radius {free_radius:.2f} m > '
                                         f'{STRAIGHT_RADIUS * hi:g} m)')]
    centre, radius, rms = fit_circle(points, params)
    chord = float(np.linalg.norm(points[-1] - points[0]))
    flat = n * (line_rms**2 - rms**2) <= CURVATURE_F * rms**2
    if line_rms <= params.max_rms and flat and (chord > 2.0 * hi or radius >= 0.98 * hi):
        return [], [Dropped(first, last, f'straight segment, wall-like (line RMS {line_rms:.3f} m, '
                                         f'circle RMS {rms:.3f} m)')]
    if rms <= params.max_rms:
        return [Circle(centre, radius, rms, first, last, n)], []
    if depth > 0 and n >= 2 * params.min_points:
        split = _best_split(points, params.min_points)
        a = _fit_cluster(points[:split], index[:split], params, depth - 1)
        b = _fit_cluster(points[split:], index[split:], params, depth - 1)
        if a[0] or b[0]:
            return a[0] + b[0], a[1] + b[1]
    return [], [Dropped(first, last, f'poor circle fit (RMS {rms:.3f} m > {params.max_rms:g} m, radius '
                                     f'{radius:.2f} m in [{lo:g}, {hi:g}])')]


def _best_split(points, min_points):
    """Index k splitting points (n, 2) into two arcs with the least total algebraic-circle residual."""
    best, best_cost = None, np.inf
    for k in range(min_points, len(points) - min_points + 1):
        cost = 0.0
        for part in (points[:k], points[k:]):
            c, r = algebraic_circle(part)
            cost += np.sum((np.linalg.norm(part - c, axis=1) - r) ** 2) if np.isfinite(r) else np.inf
        if cost < best_cost:
            best, best_cost = k, cost
    return best


def fit_scan(ranges, scan, params=FitParams(), splits=2):
    """Posts in one scan: (circles [Circle] in the scan frame, dropped [Dropped]), in scan order.

    ranges: (count,) LaserScan ranges (m, REP-117); scan: ScanGeometry; ``splits``: how many times
    a cluster may be split in two when one circle does not fit it.
    """
    ranges = np.asarray(ranges, dtype=float)
    if ranges.shape != (scan.count,):
        raise ValueError(f'ranges: expected {scan.count} readings (the scan geometry); '
                         f'got shape {ranges.shape}')
    points = scan.points(ranges)
    circles, dropped = [], []
    for index in segment(ranges, scan, max(params.jump, 5.0 * np.sqrt(2.0) * params.range_noise)):
        c, d = _fit_cluster(points[index], index, params, splits)
        circles += c
        dropped += d
    return circles, dropped
