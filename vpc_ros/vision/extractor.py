"""Landmark features from a mono8 image and a depth image: blobs, sub-pixel centroids, stable order.

Blobs are the connected components (8-connected) of the pixels brighter than
``threshold``; components smaller than ``min_area`` px are ignored.  The
centroid of a blob is intensity-weighted over its pixels and the dimmer ones
around it (anti-aliased edge, blur), its depth the median of the valid depth
values on its pixels (a depth image in m, NaN where none, or uint16 in mm, 0 where
none, the two encodings of REP 118; only the blobs' pixels are converted).  The
blobs are put in the order of the landmark points: by matching the previous
features when there are some, else the pattern of S*
(``Scenario.desired_features``), each time under a translation and a per-axis
scale (the pan camera does not roll) with a Hungarian assignment.
An assignment is accepted only if it is unambiguous (``GATE``).  The S* pattern
is reliable for a landmark whose first view resembles the goal view up to
translation and per-axis scale (e.g. a planar one facing the goal); strong
parallax between the points of a 3-D landmark gives 'ambiguous order', never
a silent wrong order in our tests.
"""

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from vpc_ros.core.scenario import ConfigError

MARGIN = 3          # px around a blob's thresholded pixels that still weigh in its centroid
# An assignment is accepted when every point is within GATE times the least spacing of the matched
# pattern from its own point (under 1/2 its nearest pattern point is its own; 0.35 measured to reject every
# wrong order of random 3-D landmarks seen from random poses, and no view of the square one).
GATE = 0.35
_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * MARGIN + 1, 2 * MARGIN + 1))


def use_opencv_threads(count):
    """Run OpenCV on ``count`` threads in this process (0: OpenCV's default, one per core).

    The extractor's default is one (feature_extractor.threads): a 640 x 480 image gains
    little from OpenCV's parallel loops, which wait for a second core that the other nodes
    keep busy while each control step's messages arrive.
    """
    cv2.setNumThreads(count or -1)                  # -1: OpenCV's default


@dataclass
class ExtractionResult:
    """One extraction: features (Nv, 2) [X, Y] px and depths (Nv,) m in landmark order.

    Features and depths are NaN unless ``ok``; ``status`` is 'ok' or why not;
    ``blobs`` (K, 2) [X, Y] px are the blob centroids found, unordered.
    """

    ok: bool
    status: str
    features: np.ndarray
    depths: np.ndarray
    blob_count: int
    blobs: np.ndarray


class Located:
    """A camera image's blobs in landmark order (``FeatureExtractor.locate``), awaiting the depth image.

    ``status``: None when the blobs are ordered, else why there are no features; ``blobs``
    (K, 2) [X, Y] px, unordered; ``previous``: the track the order was matched to.
    """

    def __init__(self, mono8, previous):
        self.mono8, self.previous = mono8, previous
        self.status, self.blobs, self.perm, self.labelled = 'not located', None, None, None


def _scale_fit(template, points, scale=None):
    """Per-axis scale and offset mapping template (N, 2) onto points (N, 2).

    Without ``scale``: matched moments (assignment-free); with ``scale`` (2,):
    least squares of the paired points, kept within [1/2, 2] of it.
    """
    n = len(points)                          # sums / n: numpy's mean() costs more at this size
    t_mean, p_mean = template.sum(axis=0) / n, points.sum(axis=0) / n
    t_dev, p_dev = template - t_mean, points - p_mean
    t_var, p_var = (t_dev ** 2).sum(axis=0) / n, (p_dev ** 2).sum(axis=0) / n   # per axis
    t_std, p_std = np.sqrt(t_var), np.sqrt(p_var)
    t_rms, p_rms = np.sqrt(t_var.sum()), np.sqrt(p_var.sum())                # rms distance to the mean
    flat = (t_std < 0.05 * t_rms) | (p_std < 0.05 * p_rms)     # an axis without extent
    if scale is None:
        fit = p_std / np.where(flat, 1.0, t_std)
    else:
        fit = (t_dev * p_dev).sum(axis=0) / np.where(flat, 1.0, (t_dev ** 2).sum(axis=0))
        fit = np.clip(fit, scale / 2.0, scale * 2.0)
    fit = np.where(flat, p_rms / max(t_rms, 1e-12), fit)
    return fit, p_mean - fit * t_mean


def assign(template, points, iterations=4):
    """Order of ``points`` (N, 2) matching ``template`` (N, 2) point by point.

    Returns (perm, unambiguous): points[perm[j]] corresponds to template[j].
    """
    n = len(points)
    if n == 1:
        return np.zeros(1, dtype=int), True
    scale, offset = _scale_fit(template, points)
    perm = None
    for _ in range(iterations):
        mapped = template * scale + offset
        _, new = linear_sum_assignment(_squared_distances(mapped, points))
        if perm is not None and np.array_equal(new, perm):
            break
        perm = new
        scale, offset = _scale_fit(template, points[perm], scale)
    mapped = template * scale + offset
    residual = np.linalg.norm(points[perm] - mapped, axis=1).max()
    between = _squared_distances(mapped, mapped)
    np.fill_diagonal(between, np.inf)
    spacing = np.sqrt(between.min())
    return perm, bool(residual < GATE * spacing)


def _squared_distances(a, b):
    """(len(a), len(b)) squared distances between the rows of a and b.

    For a few points numpy is faster than scipy's cdist and pdist, whose call overhead dominates.
    """
    delta = a[:, None, :] - b[None, :, :]
    return np.einsum('ijk,ijk->ij', delta, delta)


class FeatureExtractor:
    """Blob features of the N_v landmark points, in the order of ``desired`` (S*).

    intrinsics: vpc_ros.core.camera.Intrinsics (image size, centred coordinates);
    desired: S* (Nv, 2) [X, Y] px; threshold: grey level a blob pixel exceeds;
    min_area: px.  Keeps the last good features to track the order.
    """

    def __init__(self, intrinsics, desired, threshold=128, min_area=3):
        if not 0 <= threshold <= 254:
            raise ConfigError(f'parameter feature_extractor.threshold must be in [0, 254]; got {threshold}')
        if min_area < 1:
            raise ConfigError(f'parameter feature_extractor.min_area must be >= 1; got {min_area}')
        self.intrinsics = intrinsics
        self.desired = np.asarray(desired, dtype=float).reshape(-1, 2)
        self.threshold = int(threshold)
        self.min_area = int(min_area)
        self.previous = None

    def reset(self):
        """Forget the tracked order; the next frame is matched to S*."""
        self.previous = None

    def _result(self, status, blobs=None, features=None, depths=None):
        n = len(self.desired)
        blobs = np.zeros((0, 2)) if blobs is None else blobs
        if features is None:
            return ExtractionResult(False, status, np.full((n, 2), np.nan), np.full(n, np.nan),
                                    len(blobs), blobs)
        return ExtractionResult(True, status, features, depths, len(blobs), blobs)

    def _check(self, mono8, depth):
        """Why the images cannot be used, or None."""
        width, height = self.intrinsics.width, self.intrinsics.height
        for name, image in (('image', mono8), ('depth image', depth)):
            shape = np.shape(image)
            if shape != (height, width):
                got = f'{shape[1]}x{shape[0]}' if len(shape) == 2 else f'shape {shape}'
                return f'wrong {name} size: got {got}, expected {width}x{height}'
        if mono8.dtype != np.uint8:
            return f'image must be mono8 (uint8); got {mono8.dtype}'
        if not (np.issubdtype(depth.dtype, np.floating) or depth.dtype == np.uint16):
            return f'depth image must be floating point (m) or uint16 (mm); got {depth.dtype}'
        return None

    def extract(self, mono8, depth):
        """Features of a mono8 image (H, W) uint8 and its depth image (H, W).

        depth: float (m, NaN: none) or uint16 (mm, 0: none).
        """
        return self.finish(self.locate(mono8), depth)

    def locate(self, mono8):
        """The camera image's part of ``extract``: blobs, centroids and their order (a Located).

        ``finish(located, depth)`` with the depth image of the same frame completes the
        extraction; the result is that of ``extract(mono8, depth)``, also when other
        frames were finished in between (the order is then matched again).
        """
        located = Located(mono8, self.previous)
        width, height = self.intrinsics.width, self.intrinsics.height
        if np.shape(mono8) != (height, width) or mono8.dtype != np.uint8:
            return located                                  # finish() says why
        _, binary = cv2.threshold(mono8, self.threshold, 255, cv2.THRESH_BINARY)
        # label only the bounding box of the bright pixels (and MARGIN around it): much less work
        x, y, w, h = cv2.boundingRect(binary)
        x0, y0 = max(x - MARGIN, 0), max(y - MARGIN, 0)
        crop = (slice(y0, min(y + h + MARGIN, height)), slice(x0, min(x + w + MARGIN, width)))
        rows, cols = binary[crop].shape
        # 16-bit labels (faster on a crop of most of the image: benchmarks/extractor_bench.py) when
        # the crop cannot hold more 8-connected components than they count: at most one per 2 x 2
        # cell, and the background
        wide = ((rows + 1) // 2) * ((cols + 1) // 2) + 1 > np.iinfo(np.uint16).max
        count, labels, stats, _ = cv2.connectedComponentsWithStats(
            binary[crop], connectivity=8, ltype=cv2.CV_32S if wide else cv2.CV_16U)
        stats[:, 0] += x0                                   # boxes in image pixels
        stats[:, 1] += y0
        keep = [i for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] >= self.min_area]
        pixels = np.array([self._centroid(mono8[crop], labels, i, stats[i], x0, y0)
                           for i in keep]).reshape(-1, 2)
        located.blobs = blobs = self.intrinsics.from_pixels(pixels)
        if len(keep) != len(self.desired):
            located.status = f'found {len(keep)} blobs, expected {len(self.desired)}'
            return located
        for i, (u, v) in zip(keep, pixels):
            x, y, w, h = stats[i, :4]
            if x == 0 or y == 0 or x + w == width or y + h == height:
                located.status = f'a blob touches the image border (u {u:.1f}, v {v:.1f} px)'
                return located
        perm, unambiguous = (None, False) if self.previous is None else assign(self.previous, blobs)
        if not unambiguous:                                 # no track, or lost: the pattern of S*
            perm, unambiguous = assign(self.desired, blobs)
            if not unambiguous:
                located.status = 'ambiguous order: the blobs do not match the landmark pattern'
                return located
        located.status, located.perm = None, perm
        located.labelled = (crop, labels, [keep[k] for k in perm], stats, x0, y0)
        return located

    def finish(self, located, depth):
        """The extraction of ``located`` (from ``locate``) with the depth image of its frame."""
        problem = self._check(located.mono8, depth)
        if problem:
            return self._result(problem)
        if located.previous is not self.previous:           # the track moved on since locate()
            located = self.locate(located.mono8)
        if located.status is not None:
            return self._result(located.status, located.blobs)
        crop, labels, order, stats, x0, y0 = located.labelled
        depths = np.array([self._depth(depth[crop], labels, i, stats[i], x0, y0) for i in order])
        missing = np.flatnonzero(~np.isfinite(depths))
        blobs = located.blobs
        if missing.size:
            return self._result(f'no depth at blob {missing[0]}', blobs)
        self.previous = blobs[located.perm]
        return self._result('ok', blobs, blobs[located.perm].copy(), depths)

    @staticmethod
    def _centroid(mono8, labels, label, stat, x_off, y_off):
        """Intensity-weighted centroid [u, v] (px) of a blob and the dim pixels within MARGIN of it.

        mono8 and labels cover the image from column x_off, row y_off; stat is in image pixels.
        """
        x, y, w, h = stat[0] - x_off, stat[1] - y_off, stat[2], stat[3]
        x0, y0 = max(x - MARGIN, 0), max(y - MARGIN, 0)
        x1, y1 = min(x + w + MARGIN, labels.shape[1]), min(y + h + MARGIN, labels.shape[0])
        lab = labels[y0:y1, x0:x1]
        own = lab == label
        near = cv2.dilate(own.view(np.uint8), _KERNEL).view(bool) & (own | (lab == 0))
        weight = np.where(near, mono8[y0:y1, x0:x1], 0).astype(np.float64)
        total = weight.sum()
        return (weight.sum(axis=0) @ np.arange(x0 + x_off, x1 + x_off) / total,
                weight.sum(axis=1) @ np.arange(y0 + y_off, y1 + y_off) / total)

    @staticmethod
    def _depth(depth, labels, label, stat, x_off, y_off):
        """Median (m) of the finite, positive depth values on a blob's pixels; NaN if none.

        depth: m, or uint16 mm (0: none).
        """
        x, y, w, h = stat[0] - x_off, stat[1] - y_off, stat[2], stat[3]
        values = np.asarray(depth[y:y + h, x:x + w])[labels[y:y + h, x:x + w] == label]
        if values.dtype == np.uint16:
            values = values[values > 0] * 1e-3                          # mm, 0: no reading
        else:
            values = values[np.isfinite(values) & (values > 0)]
        values = np.sort(values)                                        # np.median's work, less overhead
        if not values.size:
            return np.nan
        half = values.size // 2
        return float(values[half]) if values.size % 2 else 0.5 * float(values[half - 1] + values[half])
