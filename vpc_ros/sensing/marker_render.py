"""Render a square fiducial marker in perspective: a mono8 camera image for the simulator.

The marker image (black border and bit pattern, ``marker.marker_image``) inside a white quiet
zone is warped by the exact plane-to-image homography onto the camera image: the black
square's corners land on the projections of the landmark points (``MarkerGeometry.corners``),
the quiet zone extends beyond them.  Anti-aliasing: the marker's bounding box is rendered
``supersample`` times finer with nearest sampling of the marker image (its bit edges stay sharp)
and averaged down (area), so an edge pixel's grey level is its covered fraction to 1/supersample^2.
"""

import cv2
import numpy as np

from vpc_ros.core.camera import world_to_camera
from vpc_ros.sensing.marker import marker_image

CELL = 8            # px per bit of the marker image before warping (quiet zone resolution: 1/8 bit)
MIN_DEPTH = 1e-6    # m: a corner nearer the camera plane than this counts as behind the camera


def marker_homography(geometry, camera_matrix, intrinsics, canvas_corners):
    """Homography (3, 3) from canvas pixels to ROS image pixels [u, v] (pixel centres at integers).

    canvas_corners: (4, 2) canvas [column, row] of the black square's corners, detector order;
    None when a corner is not in front of the camera (depth <= MIN_DEPTH).
    """
    points = world_to_camera(camera_matrix, geometry.corners)
    if np.any(points[:, 2] <= MIN_DEPTH):
        return None
    f = intrinsics.focal_length
    features = f * points[:, :2] / points[:, 2:3]
    pixels = intrinsics.to_pixels(features)
    return cv2.getPerspectiveTransform(np.float32(canvas_corners), np.float32(pixels))


def render_marker(geometry, dictionary, marker_id, camera_matrix, intrinsics, background=128, quiet_zone=1.0,
                  noise_std=0.0, blur=0, rng=None, supersample=4):
    """The marker seen by the camera: mono8 uint8 (height, width).

    geometry: MarkerGeometry (world, m); dictionary: OpenCV dictionary; marker_id: its id;
    camera_matrix: world <- camera (4, 4) (camera.pose_matrix / Mounting.camera_matrix);
    intrinsics: camera.Intrinsics.  ``background``: grey level (0..255) around the marker;
    ``quiet_zone``: white margin around the black square, in bits (>= 0).  Nothing is drawn when
    a corner of the marker or of its quiet zone is behind the camera, or the camera sees the back
    of the marker (plane seen from behind).  ``blur``: Gaussian kernel size (odd px, 0 = none),
    then Gaussian noise of ``noise_std`` grey levels from ``rng`` (numpy Generator), clipped to 0..255.
    """
    if blur < 0 or (blur and blur % 2 == 0):
        raise ValueError(f'blur must be 0 or an odd kernel size; got {blur}')
    if not 0 <= background <= 255:
        raise ValueError(f'background must be a grey level in 0..255; got {background}')
    if not quiet_zone >= 0:
        raise ValueError(f'quiet_zone must be >= 0 bits; got {quiet_zone}')
    if not (isinstance(supersample, int) and supersample >= 1):
        raise ValueError(f'supersample must be an integer >= 1; got {supersample}')
    width, height = intrinsics.width, intrinsics.height
    image = np.full((height, width), float(background), dtype=np.float32)
    _draw(image, geometry, marker_image(dictionary, marker_id, CELL), camera_matrix, intrinsics, background,
          quiet_zone, supersample)
    if blur > 1:
        image = cv2.GaussianBlur(image, (blur, blur), 0)
    if noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng()
        image += rng.standard_normal(image.shape, dtype=np.float32) * np.float32(noise_std)
    np.rint(image, out=image)
    np.clip(image, 0, 255, out=image)
    return image.astype(np.uint8)


def _draw(image, geometry, pattern, camera_matrix, intrinsics, background, quiet_zone, supersample):
    """Warp ``pattern`` (marker image, CELL px a bit) and its quiet zone into ``image`` (float32)."""
    if not geometry.faces(camera_matrix):
        return
    q = int(round(quiet_zone * CELL))
    n = pattern.shape[0]
    canvas = np.full((n + 2 * q, n + 2 * q), 255.0, dtype=np.float32)
    canvas[q:q + n, q:q + n] = pattern
    # pixel k of the canvas covers [k - 0.5, k + 0.5]: the black square spans [q - 0.5, q + n - 0.5]
    a, b = q - 0.5, q + n - 0.5
    homography = marker_homography(geometry, camera_matrix, intrinsics, [[a, a], [b, a], [b, b], [a, b]])
    if homography is None:
        return
    outer = _outer_corners(geometry, q / CELL * geometry.side / (n / CELL))
    outer_camera = world_to_camera(camera_matrix, outer)
    if np.any(outer_camera[:, 2] <= MIN_DEPTH):
        return
    outer_pixels = intrinsics.to_pixels(intrinsics.focal_length * outer_camera[:, :2] / outer_camera[:, 2:3])
    width, height = intrinsics.width, intrinsics.height
    u0 = max(int(np.floor(outer_pixels[:, 0].min())) - 1, 0)
    u1 = min(int(np.ceil(outer_pixels[:, 0].max())) + 1, width - 1)
    v0 = max(int(np.floor(outer_pixels[:, 1].min())) - 1, 0)
    v1 = min(int(np.ceil(outer_pixels[:, 1].max())) + 1, height - 1)
    if u0 > u1 or v0 > v1:
        return                                          # the marker misses the image
    s = supersample
    # fine pixel (i, j) of the box has its centre at u = u0 - 0.5 + (i + 0.5) / s (same for v)
    fine_to_image = np.array([[1.0 / s, 0.0, u0 - 0.5 + 0.5 / s], [0.0, 1.0 / s, v0 - 0.5 + 0.5 / s],
                              [0.0, 0.0, 1.0]])
    fine = np.linalg.inv(fine_to_image) @ homography
    size = ((u1 - u0 + 1) * s, (v1 - v0 + 1) * s)
    warped = cv2.warpPerspective(canvas, fine, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=float(background))
    if s > 1:
        warped = cv2.resize(warped, (u1 - u0 + 1, v1 - v0 + 1), interpolation=cv2.INTER_AREA)
    image[v0:v1 + 1, u0:u1 + 1] = warped


def _outer_corners(geometry, margin):
    """Corners (4, 3) of the quiet zone: the black square grown by ``margin`` m on every side (world)."""
    grow = margin * (np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], dtype=float))
    return geometry.corners + grow[:, :1] * geometry.x_axis + grow[:, 1:] * geometry.y_axis
