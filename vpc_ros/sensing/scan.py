"""A planar laser scanner: sensor_msgs/LaserScan-like ranges by exact ray casting against circles.

Frames (REP-103, 2-D): the robot frame has x forward, y left; the sensor pose in it is
[x_s, y_s, theta_s] (m, m, rad); ray i leaves the sensor at angle_min + i angle_increment
(rad, counter-clockwise from the sensor's x axis).  Ranges follow REP-117: the exact distance
(m) to the nearest circle along the ray when it lies in [range_min, range_max]; +inf when there
is no return within range_max; -inf when the nearest return is nearer than range_min (or the
sensor is inside a circle).
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ScanGeometry:
    """The fields of a LaserScan that fix its rays: angles (rad), ray count, valid range (m)."""

    angle_min: float = -np.pi
    angle_increment: float = np.pi / 360.0
    count: int = 720
    range_min: float = 0.05
    range_max: float = 8.0

    def __post_init__(self):
        checks = [('angle_increment', self.angle_increment > 0, '> 0 (rad)'),
                  ('count', isinstance(self.count, (int, np.integer)) and self.count >= 1, 'an integer >= 1'),
                  ('range_min', self.range_min >= 0, '>= 0 (m)'),
                  ('range_max', self.range_max > self.range_min, '> range_min (m)')]
        for name, ok, allowed in checks:
            if not ok:
                raise ValueError(f'scan.{name}: must be {allowed}; got {getattr(self, name)!r}')

    def angles(self):
        """Ray angles (count,) in the sensor frame (rad)."""
        return self.angle_min + self.angle_increment * np.arange(self.count)

    def valid(self, ranges):
        """Mask (count,) of the REP-117 valid readings: finite and within [range_min, range_max]."""
        r = np.asarray(ranges, dtype=float)
        with np.errstate(invalid='ignore'):
            return np.isfinite(r) & (r >= self.range_min) & (r <= self.range_max)

    def points(self, ranges):
        """The readings (count, 2) as [x, y] points in the sensor frame (m); NaN where not valid."""
        r = np.where(self.valid(ranges), np.asarray(ranges, dtype=float), np.nan)
        a = self.angles()
        return np.stack((r * np.cos(a), r * np.sin(a)), axis=-1)


def compose(pose, points):
    """Points (..., 2) given in the frame at ``pose`` [x, y, theta] to its parent frame (..., 2)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    p = np.asarray(points, dtype=float)
    return np.stack((pose[0] + c * p[..., 0] - s * p[..., 1], pose[1] + s * p[..., 0] + c * p[..., 1]),
                    axis=-1)


def relative(pose, points):
    """Points (..., 2) in a parent frame to the frame at ``pose`` [x, y, theta] in it (..., 2)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    p = np.asarray(points, dtype=float) - np.asarray(pose[:2], dtype=float)
    return np.stack((c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]), axis=-1)


def cast_scan(scan, sensor_pose, circles, robot_pose=None, noise_std=0.0, rng=None):
    """Ranges (count,) (m) of ``scan`` (ScanGeometry) from a sensor against circles.

    sensor_pose: [x, y, theta] of the sensor in the robot frame; circles: (K, 3) [x, y, r] (m) in
    the world when ``robot_pose`` [x, y, theta] (robot in the world) is given, else in the robot
    frame.  Exact ray-circle intersection; the nearest circle along a ray hides the others.
    ``noise_std`` (m): Gaussian noise added to every return from ``rng`` (numpy Generator), before
    the REP-117 classification (a noisy return beyond range_max is +inf, under range_min -inf).
    """
    sensor_pose = np.asarray(sensor_pose, dtype=float)
    pose = sensor_pose if robot_pose is None else np.array(
        [*compose(np.asarray(robot_pose, dtype=float), sensor_pose[:2]), robot_pose[2] + sensor_pose[2]])
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    if np.any(circles[:, 2] <= 0):
        raise ValueError(f'circles: radii must be > 0; got {circles[:, 2].tolist()}')
    heading = pose[2] + scan.angles()
    d = np.stack((np.cos(heading), np.sin(heading)), axis=-1)           # (n, 2) ray directions
    oc = pose[:2] - circles[:, :2]                                      # (K, 2) centre to origin
    b = d @ oc.T                                                        # (n, K): d . (o - c)
    c = np.sum(oc**2, axis=1) - circles[:, 2]**2                        # (K,): > 0 outside
    disc = b**2 - c
    with np.errstate(invalid='ignore'):
        t = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    t = np.where(t > 0, t, np.inf)                                      # circles behind the sensor
    ranges = t.min(axis=1) if len(circles) else np.full(scan.count, np.inf)
    inside = bool(np.any(c < 0))
    if noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng()
        hit = np.isfinite(ranges)
        ranges[hit] += noise_std * rng.standard_normal(int(hit.sum()))
    ranges = np.where(ranges > scan.range_max, np.inf, ranges)
    ranges = np.where(ranges < scan.range_min, -np.inf, ranges)
    if inside:
        ranges[:] = -np.inf                                             # the sensor is inside a circle
    return ranges
