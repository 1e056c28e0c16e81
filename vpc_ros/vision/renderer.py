"""Render the landmark points as anti-aliased discs: a mono8 image and a depth image (m, or 16UC1 mm).

Each pixel of a disc is weighted by the exact area of the disc inside the
pixel square (closed form), so the intensity-weighted centroid of a disc is
its sub-pixel centre to a few thousandths of a pixel.
"""

import cv2
import numpy as np


def _quadrant_area(x, y, r):
    """Signed area of the disc of radius r (centred at 0) within [0, x] x [0, y] (px^2)."""
    ax, ay = np.minimum(np.abs(x), r), np.minimum(np.abs(y), r)
    xc = np.minimum(ax, np.sqrt(r * r - ay * ay))      # where the circle rises above height ay

    def arc(t):                                        # integral of sqrt(r^2 - s^2) ds over [0, t]
        return 0.5 * (t * np.sqrt(np.maximum(r * r - t * t, 0.0)) + r * r * np.arcsin(t / r))

    return np.sign(x) * np.sign(y) * (ay * xc + arc(ax) - arc(xc))


def disc_coverage(centre, radius, rows, cols):
    """Fraction (len(rows), len(cols)) of each pixel covered by a disc.

    centre: [u, v] (px, pixel centres at integers); rows, cols: pixel indices.
    """
    x = np.append(cols, cols[-1] + 1) - 0.5 - centre[0]
    y = np.append(rows, rows[-1] + 1) - 0.5 - centre[1]
    q = _quadrant_area(x[None, :], y[:, None], radius)
    area = q[1:, 1:] - q[1:, :-1] - q[:-1, 1:] + q[:-1, :-1]
    return np.clip(area, 0.0, 1.0)


def render(features, depth, intrinsics, marker_radius, noise_std=0.0, blur=0, rng=None):
    """Draw the landmark points; returns (mono8 uint8 (H, W), depth float32 (H, W) m).

    features: (Nv, 2) centred image coordinates [X, Y] (px); depth: (Nv,) z_c (m).
    A point is drawn when its depth is > 0 and its disc of ``marker_radius`` px
    meets the image (clipped at the border): white (255) on black, anti-aliased.
    The depth image holds the point's depth on every pixel its disc touches and
    NaN elsewhere; nearer discs hide farther ones.  ``blur``: Gaussian kernel
    size (odd px, 0 = none), then Gaussian noise of ``noise_std`` grey levels
    from ``rng`` (numpy Generator, a fresh draw per call), clipped to 0..255.

    Only the discs' patches are computed; the whole image is touched in floating
    point only when it is blurred or noisy.
    """
    if blur < 0 or (blur and blur % 2 == 0):
        raise ValueError(f'blur must be 0 or an odd kernel size; got {blur}')
    if not marker_radius > 0:
        raise ValueError(f'marker_radius must be > 0; got {marker_radius}')
    width, height = intrinsics.width, intrinsics.height
    depth_image = np.full((height, width), np.nan, dtype=np.float32)
    pixels = intrinsics.to_pixels(np.asarray(features, dtype=float).reshape(-1, 2))
    depth = np.asarray(depth, dtype=float).reshape(-1)
    whole = blur > 1 or noise_std > 0
    image = np.zeros((height, width), dtype=np.float32 if whole else np.uint8)
    reach = marker_radius + 1.0
    for j in np.argsort(-depth, kind='stable'):        # far to near
        (u, v), z = pixels[j], depth[j]
        if not (z > 0 and np.isfinite(u) and np.isfinite(v)):
            continue
        c0, c1 = max(int(np.floor(u - reach)), 0), min(int(np.ceil(u + reach)), width - 1)
        r0, r1 = max(int(np.floor(v - reach)), 0), min(int(np.ceil(v + reach)), height - 1)
        if c0 > c1 or r0 > r1:
            continue                                   # the disc misses the image
        cover = disc_coverage((u, v), marker_radius, np.arange(r0, r1 + 1), np.arange(c0, c1 + 1))
        level = cover.astype(np.float32) * np.float32(255.0)     # grey level before rounding
        patch = image[r0:r1 + 1, c0:c1 + 1]
        # rounding is monotonic: the max of rounded levels is the rounded max
        np.maximum(patch, level if whole else np.rint(level).astype(np.uint8), out=patch)
        depth_image[r0:r1 + 1, c0:c1 + 1][cover > 1e-9] = z
    if not whole:
        return image, depth_image
    if blur > 1:
        image = cv2.GaussianBlur(image, (blur, blur), 0)
    if noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng()
        noise = rng.standard_normal(image.shape, dtype=np.float32)
        noise *= np.float32(noise_std)
        image += noise
    np.rint(image, out=image)
    np.clip(image, 0, 255, out=image)
    return image.astype(np.uint8), depth_image


def grey_as(mono, encoding):
    """A grey image (H, W) uint8 as a camera in ``encoding`` (scenario.CAMERA_ENCODINGS) sends it.

    mono8 and 8UC1: itself; rgb8, bgr8: (H, W, 3) of equal channels; rgba8, bgra8: and alpha
    255; yuv422 (UYVY), yuv422_yuy2 (YUYV): (H, W, 2), Y the grey and U = V = 128 (W even).
    Each turns back to the same grey (OpenCV's cvtColor to grey).
    """
    mono = np.asarray(mono, dtype=np.uint8)
    if encoding in ('mono8', '8UC1'):
        return mono
    if encoding in ('rgb8', 'bgr8'):
        return cv2.cvtColor(mono, cv2.COLOR_GRAY2RGB)
    if encoding in ('rgba8', 'bgra8'):
        return cv2.cvtColor(mono, cv2.COLOR_GRAY2RGBA)
    if encoding not in ('yuv422', 'yuv422_yuy2'):
        raise ValueError(f'unsupported camera encoding {encoding!r}')
    if mono.shape[1] % 2:
        raise ValueError(f'{encoding} needs an even image width; got {mono.shape[1]}')
    out = np.full(mono.shape + (2,), 128, dtype=np.uint8)
    out[:, :, 1 if encoding == 'yuv422' else 0] = mono
    return out


def depth_to_millimetres(depth):
    """A depth image (H, W) in m, NaN where none, as 16UC1: uint16 mm, 0 where none or beyond 65.535 m.

    Rounded to the millimetre, the unit of the raw depth topic of RGB-D camera drivers; half the
    bytes of 32FC1 on the wire.
    """
    mm = np.zeros(depth.shape, dtype=np.uint16)
    valid = depth > 0                                  # False for NaN
    values = np.rint(depth[valid] * 1e3)
    mm[valid] = np.where(values <= np.iinfo(np.uint16).max, values, 0)
    return mm
