"""A square fiducial marker as the landmark: its geometry from the landmark points, OpenCV dictionaries.

The marker frame is the object frame of ``cv2.solvePnP(..., flags=cv2.SOLVEPNP_IPPE_SQUARE)``:
origin at the centre of the black square, x_m to the right of the marker image, y_m up, z_m out of
the printed face (towards a viewer who can read it).  The detector (``cv2.aruco.ArucoDetector``)
returns the corners of the black square clockwise from the marker image's top-left: corner 0
top-left, 1 top-right, 2 bottom-right, 3 bottom-left, at (-s/2, s/2, 0), (s/2, s/2, 0),
(s/2, -s/2, 0), (-s/2, -s/2, 0) in the marker frame (s: side, m).

Landmark points and corners: ``landmark.points[j]`` IS detector corner j.  With only the points
given, the marker spans them and its image is turned so that points[0] is the marker image's
top-left corner, points[1] its top-right one, and so on: x_m points from points[0] to points[1],
y_m from points[3] to points[0], and the printed face looks along z_m = x_m x y_m.  The shipped
landmark ([5, -0.2, 0.3], [5, 0.2, 0.3], [5, 0.2, 0.7], [5, -0.2, 0.7], a 0.4 m square at x = 5)
is thus a marker facing -x (towards the robot), shown upside down: the marker image's top-left
corner is the lower right one seen from the robot (camera y_c is to the left).
"""

from dataclasses import dataclass

import cv2
import numpy as np

from vpc_ros.core.scenario import ConfigError

SQUARE_TOLERANCE = 1e-3     # relative to the side: sides, right angles (cosine), planarity
BORDER_BITS = 1             # black border of the marker image, in bits (OpenCV's default)


def dictionary_names():
    """The names of OpenCV's predefined marker dictionaries ('DICT_4X4_50', 'DICT_APRILTAG_36h11', ...)."""
    upper_aliases = ('H5', 'H9', 'H10', 'H11', 'H12')          # DICT_APRILTAG_36H11 = DICT_APRILTAG_36h11
    return sorted(n for n in dir(cv2.aruco) if n.startswith('DICT_') and not n.endswith(upper_aliases))


def get_dictionary(name, parameter='marker.dictionary'):
    """OpenCV predefined dictionary named ``name``; ConfigError naming ``parameter`` otherwise."""
    code = getattr(cv2.aruco, name, None) if isinstance(name, str) and name.startswith('DICT_') else None
    if not isinstance(code, int):
        raise ConfigError(f'{parameter}: unknown marker dictionary {name!r}; allowed: '
                          f'{", ".join(dictionary_names())}')
    return cv2.aruco.getPredefinedDictionary(code)


def marker_image(dictionary, marker_id, cell=1):
    """The marker image (uint8, 255 white): black border, bit pattern, ``cell`` px per bit, no quiet zone."""
    bits = dictionary.markerSize + 2 * BORDER_BITS
    return cv2.aruco.generateImageMarker(dictionary, int(marker_id), bits * cell, borderBits=BORDER_BITS)


@dataclass(frozen=True)
class MarkerGeometry:
    """A square marker in the world: corners (4, 3) in detector order (m) and its frame.

    ``side`` (m); ``centre`` (3,) (m); ``x_axis``, ``y_axis``, ``normal``: unit vectors (world)
    of x_m (corner 0 to 1), y_m (corner 3 to 0) and z_m (out of the printed face).
    """

    corners: np.ndarray
    side: float
    centre: np.ndarray
    x_axis: np.ndarray
    y_axis: np.ndarray
    normal: np.ndarray

    @classmethod
    def from_points(cls, points, parameter='landmark.points', tolerance=SQUARE_TOLERANCE):
        """The marker spanned by four world points [x, y, z] (m), flat (12,) or (4, 3), in corner order.

        ConfigError naming ``parameter`` unless they form a square: equal sides, right angles and
        planar, each within ``tolerance`` of the side (cosine for the angles).
        """
        p = np.asarray(points, dtype=float)
        if p.size != 12 or not np.all(np.isfinite(p)):
            raise ConfigError(f'{parameter}: a marker needs exactly four finite points [x, y, z] '
                              f'(12 numbers); got {p.size} numbers')
        p = p.reshape(4, 3)
        edges = np.roll(p, -1, axis=0) - p                  # edge j: corner j to corner j+1
        sides = np.linalg.norm(edges, axis=1)
        side = float(sides.mean())
        if not side > 0:
            raise ConfigError(f'{parameter}: the four marker corners coincide')
        normal = np.cross(edges[0], edges[3])               # x_m x y_m (unnormalised)
        flat = abs(np.dot(p[3] - p[0], np.cross(edges[0], edges[1]))) / side**3   # distance / side
        cosines = [abs(np.dot(edges[j], edges[j - 1])) / (sides[j] * sides[j - 1]) for j in range(4)]
        worst_side = float(np.max(np.abs(sides - side)) / side)
        if worst_side > tolerance:
            raise ConfigError(f'{parameter}: not a square marker: sides {np.round(sides, 4).tolist()} m '
                              f'differ by {worst_side:.2%} of the side (at most {tolerance:.2%})')
        if flat > tolerance:
            raise ConfigError(f'{parameter}: not a square marker: the corners are not coplanar '
                              f'({flat * side:.4f} m off the plane, at most {tolerance * side:.4f} m)')
        if max(cosines) > tolerance:
            raise ConfigError(f'{parameter}: not a square marker: corner angle off 90 deg by '
                              f'{np.degrees(np.arcsin(min(max(cosines), 1.0))):.2f} deg '
                              f'(cosine at most {tolerance})')
        x_axis = edges[0] / np.linalg.norm(edges[0])
        y_axis = edges[3] / np.linalg.norm(edges[3])
        return cls(p.copy(), side, p.mean(axis=0), x_axis, y_axis, normal / np.linalg.norm(normal))

    def object_points(self):
        """Corners (4, 3) in the marker frame (m), detector order: the object points of IPPE_SQUARE."""
        return square_object_points(self.side)

    def world_from_marker(self):
        """Homogeneous transform world <- marker (4, 4), axes orthonormalised."""
        x = self.x_axis
        z = self.normal
        y = np.cross(z, x)
        h = np.eye(4)
        h[:3, 0], h[:3, 1], h[:3, 2], h[:3, 3] = x, y, z, self.centre
        return h

    def faces(self, camera_matrix):
        """True when the camera (world <- camera (4, 4)) is on the printed side of the marker plane."""
        return float(np.dot(self.normal, np.asarray(camera_matrix)[:3, 3] - self.centre)) > 0.0


def square_object_points(side):
    """Corners (4, 3) of a square marker of ``side`` m in its frame, detector order (IPPE_SQUARE's)."""
    h = side / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def check_marker(geometry, dictionary_name, marker_id, size, tolerance=SQUARE_TOLERANCE, prefix='marker'):
    """Check that a marker (``dictionary_name``, ``marker_id``, ``size`` m) agrees with ``geometry``.

    Returns the OpenCV dictionary; ConfigError naming ``prefix``.dictionary / .id / .size otherwise.
    """
    dictionary = get_dictionary(dictionary_name, f'{prefix}.dictionary')
    count = dictionary.bytesList.shape[0]
    integer = isinstance(marker_id, (int, np.integer)) and not isinstance(marker_id, bool)
    if not (integer and 0 <= marker_id < count):
        raise ConfigError(f'{prefix}.id: must be an integer in [0, {count - 1}] for {dictionary_name}; '
                          f'got {marker_id!r}')
    if not (isinstance(size, (int, float, np.floating)) and size > 0):
        raise ConfigError(f'{prefix}.size: must be > 0 (m, side of the black square); got {size!r}')
    if abs(size - geometry.side) > tolerance * geometry.side:
        raise ConfigError(f'{prefix}.size: {size} m disagrees with the landmark points, whose square has '
                          f'a side of {geometry.side:.4f} m')
    return dictionary
