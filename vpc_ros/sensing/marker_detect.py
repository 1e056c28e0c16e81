"""Detect a square fiducial marker in a mono8 image and estimate its pose: corners as features, depths.

Detection: ``cv2.aruco.ArucoDetector`` with sub-pixel corner refinement (CORNER_REFINE_SUBPIX),
then a line fitted to each edge of the black square; the configured id's four corners, in detector
order (= landmark order, see ``marker``), become features [X, Y] (px, from the principal point,
X down, Y left; ``Intrinsics.from_pixels``).  Once found, the marker is tracked: the next image is
searched scaled down (OpenCV's ArUco3 detection, MarkerDetector's docstring), the full search
running again whenever that pass is not conclusive.  Pose: ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)``
on those corners with K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]] and no distortion (SOLVEPNP_IPPE,
then SQPNP, where it gives NaN); of its solutions the one with the smaller reprojection error is
kept.  The depths z_j (m) are the corners' z in the camera frame F_c (x_c down, y_c left, z_c
optical axis).
"""

from dataclasses import dataclass, field

import cv2
import numpy as np

from vpc_ros.sensing.edge_fit import refine_edges
from vpc_ros.sensing.marker import get_dictionary, square_object_points

# F_c (x_c down, y_c left, z_c forward) <- OpenCV camera frame (x right, y down, z forward)
CAMERA_FROM_OPENCV = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
BORDER_MARGIN = 3.0     # px: a corner nearer the image border than this is a marker cut by the border
BORDER_WATCH = 30.0     # px: a marker last seen this near the border, then lost, has likely left the image
# the tracked pass (MarkerDetector): markers down to TRACK_FRACTION of the last detection's shortest
# side, seen TRACK_SIDE px long in the image scaled down by at most 1 / TRACK_MIN_SCALE; its
# corners fitted to the edges in TRACK_PASSES passes, settled when one more moves none TRACK_SETTLED px
TRACK_FRACTION = 0.5
TRACK_SIDE = 16          # px (OpenCV's minSideLengthCanonicalImg)
TRACK_MIN_SCALE = 0.25
TRACK_PASSES = 4
TRACK_SETTLED = 0.05     # px


@dataclass
class MarkerDetection:
    """One detection: ``features`` (4, 2) [X, Y] px in landmark order, NaN unless ``ok``.

    ``status``: 'ok' or why not; ``ids``: every marker id decoded in the image (sorted).
    """

    ok: bool
    status: str
    features: np.ndarray
    ids: tuple = ()


@dataclass
class MarkerPose:
    """A marker pose: ``depths`` (4,) z_c of the corners (m); ``camera_from_marker`` (4, 4) F_c <- marker.

    ``reprojection_error``: RMS (px) of the kept solution; ``alternative_error``: the other IPPE
    solution's (px, a small ratio between them means an ambiguous pose); NaN depths unless ``ok``.
    """

    ok: bool
    status: str
    depths: np.ndarray
    camera_from_marker: np.ndarray = field(default_factory=lambda: np.full((4, 4), np.nan))
    reprojection_error: float = float('nan')
    alternative_error: float = float('nan')

    def corners_camera(self, side):
        """The corners (4, 3) in F_c (m) for a marker of ``side`` m."""
        obj = np.c_[square_object_points(side), np.ones(4)]
        return (self.camera_from_marker @ obj.T).T[:, :3]


def refine_corners_by_edges(image, pixels, bits, samples=24, iterations=2, min_bit=2.5):
    """Corners (4, 2) [u, v] (px) refined by fitting a line to each outer edge of the black square.

    image: mono8 (H, W); pixels: (4, 2) detector corners [u, v] in detector order; bits: the marker
    image's side in bits (border included).  On each side, ``samples`` points between 15 % and 85 %
    of its length each give the edge's offset along the outward normal as the centroid of the
    rising (dark inside to bright outside) intensity gradient within under half a bit of the
    current edge; a total least-squares line through them is the side, and adjacent sides
    intersect in the corners; ``iterations`` passes.  A side shorter than ``min_bit`` px per bit
    keeps the line through its two corners; pixels are sampled bilinearly, the border
    replicated (compiled: sensing.edge_fit).  Edges stay straight in a pinhole image, so the line
    fit is unbiased where the L-corner window of cornerSubPix is not (its inner bits pull it).
    """
    image = np.ascontiguousarray(image, dtype=np.uint8)
    pixels = np.asarray(pixels, dtype=float).reshape(4, 2)
    return refine_edges(image, pixels, int(bits), int(samples), int(iterations), float(min_bit))


def camera_matrix_k(intrinsics):
    """OpenCV's K (3, 3) for ROS pixels [u, v]: focal length f (px), principal point at the image centre."""
    f = intrinsics.focal_length
    return np.array([[f, 0.0, intrinsics.width / 2.0], [0.0, f, intrinsics.height / 2.0], [0.0, 0.0, 1.0]])


class MarkerDetector:
    """Find one marker (``dictionary_name``, ``marker_id``) in mono8 images of a camera (``intrinsics``).

    ``border_margin`` (px): a detection with a corner this near the image border is reported as
    touching the border (not returned).  A marker partly out of the image is mostly not decoded at
    all; its 'not found' then says 'partly out of the image?' when a rejected candidate quad touches
    the border or the last detection (this detector keeps it; ``reset`` forgets it) had a corner
    within ``border_watch`` px of the border.
    ``refine_window`` (px): half size of the sub-pixel corner search window, at most one bit of the
    marker image (3 px: median corner error 0.23 px over 40 random views against 0.31 px for 5 px).
    ``edge_refine``: then fit lines to the four edges (refine_corners_by_edges): median corner error
    0.06-0.17 px instead of 0.19-0.64 px over 0.5-6 m (docs/marker_accuracy.md).
    ``track`` (with ``edge_refine``): after a detection, a first pass searches the image scaled
    down so that a marker of TRACK_FRACTION of the last one's shortest side is TRACK_SIDE px long
    (OpenCV's ArUco3 detection; no scaling when that side is under TRACK_SIDE px, and at most to
    TRACK_MIN_SCALE): it skips the small contours of the full search (noise, the marker's own bits),
    which make most of its time.  Its corners are fitted to the edges at full resolution and used
    when the fit has settled (TRACK_PASSES passes, then one more moves no corner TRACK_SETTLED px)
    and the pass saw no other marker; else (at times the scaled pass takes the black border's inner
    contour, or the marker was lost) the full search runs on the same image.  A second marker under
    TRACK_FRACTION of the tracked one's side is not seen while tracking.  ``last_pass``: 'tracked'
    or 'full', the pass that gave the last result.
    """

    def __init__(self, dictionary_name, marker_id, intrinsics, border_margin=BORDER_MARGIN, refine_window=3,
                 border_watch=BORDER_WATCH, edge_refine=True, track=True):
        self.dictionary = get_dictionary(dictionary_name)
        self.marker_id = int(marker_id)
        self.intrinsics = intrinsics
        self.border_margin = float(border_margin)
        self.border_watch = float(border_watch)
        self.edge_refine = bool(edge_refine)
        self.last_pixels = None                         # (4, 2) [u, v] of the last detection
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = int(refine_window)
        params.relativeCornerRefinmentWinSize = 1.0     # and at most one bit of the marker image (px)
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 50
        # OpenCV's default (0.125) takes the black square and the outer edge of a one-bit quiet zone on a
        # darker background for one marker and at times keeps the wrong one: 3 of 150 views at 0.5-1 m
        # missed; with 0.02 none of 400 views (0.5-6 m, with and without noise) is missed.
        params.minMarkerDistanceRate = 0.02
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        self.bits = self.dictionary.markerSize + 2      # the marker image's side in bits, border included
        self.tracker = None
        if track and edge_refine:
            params.useAruco3Detection = True
            params.minSideLengthCanonicalImg = TRACK_SIDE
            self.tracker = cv2.aruco.ArucoDetector(self.dictionary, params)
        self.last_pass = None

    def detect(self, image):
        """MarkerDetection of the configured id in ``image`` (uint8 (H, W) mono8)."""
        image = np.asarray(image)
        none = np.full((4, 2), np.nan)
        if image.dtype != np.uint8 or image.shape != (self.intrinsics.height, self.intrinsics.width):
            return MarkerDetection(False, f'expected a mono8 image of {self.intrinsics.height} x '
                                          f'{self.intrinsics.width}; got {image.dtype} {image.shape}', none)
        tracked = self._tracked(image)
        if tracked is not None:
            self.last_pass = 'tracked'
            return tracked
        self.last_pass = 'full'
        corners, ids, rejected = self.detector.detectMarkers(image)
        ids = [] if ids is None else [int(i) for i in np.ravel(ids)]
        seen = tuple(sorted(ids))
        mine = [c.reshape(4, 2).astype(float) for c, i in zip(corners, ids) if i == self.marker_id]
        others = sorted({i for i in ids if i != self.marker_id})
        if not mine:
            if any(self._touches_border(c.reshape(-1, 2)) for c in rejected):
                why = ' (a candidate quad touches the image border: partly out of the image?)'
            elif self.last_pixels is not None and self._touches_border(self.last_pixels, self.border_watch):
                why = (f' (last seen within {self.border_watch:g} px of the image border: '
                       f'partly out of the image?)')
            else:
                why = ''
            status = f'marker id {self.marker_id} not found{why}'
            if others:
                status += f'; other marker ids in view: {others}'
            return MarkerDetection(False, status, none, seen)
        if len(mine) > 1:
            return MarkerDetection(False, f'marker id {self.marker_id} seen {len(mine)} times', none, seen)
        if others:
            return MarkerDetection(False, f'other marker ids in view: {others}', none, seen)
        if self.edge_refine:
            mine[0] = refine_corners_by_edges(image, mine[0], self.bits)
        self.last_pixels = mine[0]
        if self._touches_border(mine[0]):
            return MarkerDetection(False, f'marker id {self.marker_id} touches the image border '
                                          f'(within {self.border_margin:g} px)', none, seen)
        return MarkerDetection(True, 'ok', self.intrinsics.from_pixels(mine[0]), seen)

    def reset(self):
        """Forget the last detection."""
        self.last_pixels = None

    def _tracked(self, image):
        """The tracked pass's MarkerDetection (class docstring), or None: the full search decides."""
        if self.tracker is None or self.last_pixels is None:
            return None
        sides = np.linalg.norm(self.last_pixels - np.roll(self.last_pixels, 1, axis=0), axis=1)
        floor = min(TRACK_FRACTION * float(sides.min()), TRACK_SIDE / TRACK_MIN_SCALE)
        if floor <= TRACK_SIDE:
            return None                                  # a far marker: no scaling to gain
        params = self.tracker.getDetectorParameters()
        params.minMarkerLengthRatioOriginalImg = (floor - TRACK_SIDE) / max(image.shape)
        self.tracker.setDetectorParameters(params)
        corners, ids, _ = self.tracker.detectMarkers(image)
        if ids is None or [int(i) for i in np.ravel(ids)] != [self.marker_id]:
            return None                                  # lost, or another marker in view
        fitted = refine_corners_by_edges(image, corners[0], self.bits, iterations=TRACK_PASSES)
        again = refine_corners_by_edges(image, fitted, self.bits, iterations=1)
        if np.max(np.linalg.norm(again - fitted, axis=1)) > TRACK_SETTLED or self._touches_border(fitted):
            return None
        self.last_pixels = fitted
        return MarkerDetection(True, 'ok', self.intrinsics.from_pixels(fitted), (self.marker_id,))

    def _touches_border(self, pixels, margin=None):
        m = self.border_margin if margin is None else margin
        u, v = pixels[:, 0], pixels[:, 1]
        return bool(np.any(u < m - 0.5) or np.any(v < m - 0.5) or np.any(u > self.intrinsics.width - 0.5 - m)
                    or np.any(v > self.intrinsics.height - 0.5 - m))


def marker_pose(features, side, intrinsics):
    """MarkerPose from the four corners' features (4, 2) [X, Y] px (landmark order) of a ``side`` m marker.

    solvePnP with SOLVEPNP_IPPE_SQUARE, K from ``intrinsics`` (camera_matrix_k), no distortion.  For
    corners symmetric about the image's middle row (the camera at the marker centre's height, as
    here), OpenCV 5.1's IPPE_SQUARE and often IPPE return NaN; then IPPE, then SQPNP give the pose.
    """
    f = np.asarray(features, dtype=float).reshape(-1, 2)
    if f.shape != (4, 2) or not np.all(np.isfinite(f)):
        return MarkerPose(False, 'marker pose needs four finite corner features', np.full(4, np.nan))
    pixels = intrinsics.to_pixels(f).reshape(4, 1, 2)
    obj = square_object_points(side).reshape(4, 1, 3)
    k = camera_matrix_k(intrinsics)
    for flags in (cv2.SOLVEPNP_IPPE_SQUARE, cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):
        count, rvecs, tvecs, errors = cv2.solvePnPGeneric(obj, pixels, k, None, flags=flags)
        errors = np.ravel(errors) if errors is not None else np.zeros(count)
        finite = [j for j in range(count) if np.isfinite(errors[j]) and np.all(np.isfinite(rvecs[j]))
                  and np.all(np.isfinite(tvecs[j]))]
        if finite:
            break
    else:
        return MarkerPose(False, 'solvePnP (IPPE_SQUARE, IPPE, SQPNP) found no pose', np.full(4, np.nan))
    best = min(finite, key=lambda j: errors[j])
    rot, _ = cv2.Rodrigues(rvecs[best])
    h = np.eye(4)
    h[:3, :3] = CAMERA_FROM_OPENCV @ rot
    h[:3, 3] = CAMERA_FROM_OPENCV @ np.ravel(tvecs[best])
    other = float(errors[1 - best]) if count > 1 and (1 - best) in finite else float('nan')
    pose = MarkerPose(True, 'ok', np.zeros(4), h, float(errors[best]), other)
    pose.depths = pose.corners_camera(side)[:, 2]
    if np.any(pose.depths <= 0):
        return MarkerPose(False, 'marker pose puts a corner behind the camera', np.full(4, np.nan), h,
                          float(errors[best]), other)
    return pose


def world_from_camera(pose, geometry):
    """The camera pose world <- camera (4, 4) from a MarkerPose and the marker's MarkerGeometry."""
    return geometry.world_from_marker() @ np.linalg.inv(pose.camera_from_marker)
