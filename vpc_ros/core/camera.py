"""Pan-tilt camera geometry and pinhole projection (paper eqs. 3, 11, 16, corrected 17).

Camera frame F_c (GUIDE errata): z_c is the optical axis (along the pan
direction theta_c = theta_r + theta_p, horizontal without tilt), y_c points to
the left of the optical axis, x_c points down.  The tilt theta_t turns the
optical axis down (positive towards the ground) about y_c, through O_c (which
the tilt does not move); in the world

    z_c = (cos t cos th, cos t sin th, -sin t), x_c = (-sin t cos th, -sin t sin th, -cos t),
    y_c = (-sin th, cos th, 0)      (t = theta_t, th = theta_c).
  A point at (x, y, z) in F_c has image
coordinates S_j = (X, Y) = (f x / z, f y / z) in pixels, measured from the
principal point: X is the vertical image coordinate (down), Y the horizontal
one (left).  In a ROS image (column u to the right, row v down) that is
u = c_u - Y, v = c_v + X.

Mounting: the pan axis O_p sits ``delta_rp`` ahead of O_r along the base
heading; O_c sits ``c_x`` along the pan's forward axis and ``c_y`` along its
left axis, ``height`` above the ground (m).
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mounting:
    """Where the camera sits on the robot (m)."""

    delta_rp: float = 0.1
    c_x: float = 0.05
    c_y: float = 0.0
    height: float = 0.5

    def camera_pose(self, state):
        """Reduced camera pose [x_c, y_c, theta_c] (m, m, rad) for states (..., 4)."""
        state = np.asarray(state, dtype=float)
        th_r = state[..., 2]
        th_c = th_r + state[..., 3]
        c, s = np.cos(th_c), np.sin(th_c)
        x = state[..., 0] + self.delta_rp * np.cos(th_r) + self.c_x * c - self.c_y * s
        y = state[..., 1] + self.delta_rp * np.sin(th_r) + self.c_x * s + self.c_y * c
        return np.stack((x, y, th_c), axis=-1)

    def camera_matrix(self, state):
        """Homogeneous transform world <- camera (..., 4, 4) for states (..., 4) or (..., 5).

        The tilt is the state's theta_t (index 4), 0 for 4-value states.
        """
        state = np.asarray(state, dtype=float)
        tilt = state[..., 4] if state.shape[-1] > 4 else 0.0
        return pose_matrix(self.camera_pose(state), self.height, tilt)

    def robot_jacobian(self, theta_p):
        """J_r of eq. (16): [V_yc, V_zc, Omega_xc] = J_r @ [v, omega_r, omega_p]."""
        s, c = np.sin(theta_p), np.cos(theta_p)
        return np.array([
            [-s, self.delta_rp * c + self.c_x, self.c_x],
            [c, self.delta_rp * s - self.c_y, -self.c_y],
            [0.0, -1.0, -1.0],
        ])

    def screw_jacobian(self, theta_p, theta_t, n_u=4):
        """(6, n_u) matrix of the camera screw [Vx, Vy, Vz, Wx, Wy, Wz] in F_c (m/s, rad/s) per Q.

        Q = [v, omega_r, omega_p(, omega_t)].  O_c moves horizontally with the forward and
        left velocities V_zc, V_yc of eq. (16) (J_r); the tilt turns them into F_c, and
        the angular velocity is (omega_r + omega_p) about the world's z plus omega_t
        about y_c.  Without tilt, rows Vy, Vz, Wx are J_r and the others are zero.
        """
        jr = self.robot_jacobian(theta_p)
        ct, st = np.cos(theta_t), np.sin(theta_t)
        out = np.zeros((6, n_u))
        out[0, :3] = -st * jr[1]
        out[1, :3] = jr[0]
        out[2, :3] = ct * jr[1]
        out[3, 1:3] = -ct
        out[5, 1:3] = -st
        if n_u == 4:
            out[4, 3] = 1.0
        return out

    def screw_jacobian_derivatives(self, theta_p, theta_t, n_u=4):
        """(d / d theta_p, d / d theta_t) of :meth:`screw_jacobian`, each (6, n_u) (per rad)."""
        s, c = np.sin(theta_p), np.cos(theta_p)
        d_jr = np.array([[-c, -self.delta_rp * s, 0.0], [-s, self.delta_rp * c, 0.0]])
        jr = self.robot_jacobian(theta_p)
        ct, st = np.cos(theta_t), np.sin(theta_t)
        d_p, d_t = np.zeros((6, n_u)), np.zeros((6, n_u))
        d_p[0, :3], d_p[1, :3], d_p[2, :3] = -st * d_jr[1], d_jr[0], ct * d_jr[1]
        d_t[0, :3], d_t[2, :3] = -ct * jr[1], -st * jr[1]
        d_t[3, 1:3] = st
        d_t[5, 1:3] = -ct
        return d_p, d_t


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: focal length (px) and image size (px), principal point at the centre."""

    focal_length: float = 400.0
    width: int = 640
    height: int = 480

    def image_bounds(self, margin=0.0):
        """(S_min, S_max) per point as [X, Y] pairs (px), shrunk by ``margin`` px."""
        half_x, half_y = self.height / 2.0 - margin, self.width / 2.0 - margin
        return np.array([-half_x, -half_y]), np.array([half_x, half_y])

    def to_pixels(self, features):
        """Centred features (..., 2) [X, Y] to ROS pixel coordinates (..., 2) [u, v]."""
        f = np.asarray(features, dtype=float)
        return np.stack((self.width / 2.0 - f[..., 1], self.height / 2.0 + f[..., 0]), axis=-1)

    def from_pixels(self, pixels):
        """ROS pixel coordinates (..., 2) [u, v] to centred features (..., 2) [X, Y]."""
        p = np.asarray(pixels, dtype=float)
        return np.stack((p[..., 1] - self.height / 2.0, self.width / 2.0 - p[..., 0]), axis=-1)


def pose_matrix(pose, height, tilt=0.0):
    """Homogeneous transform world <- camera (..., 4, 4) for reduced poses (..., 3) [x_c, y_c, theta_c].

    height (m) of O_c above the ground; tilt theta_t (rad, scalar or (...,)): the optical
    axis turned down by it about y_c (module docstring).
    """
    pose = np.asarray(pose, dtype=float)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    h = np.zeros(pose.shape[:-1] + (4, 4))
    # columns: x_c (down), y_c (left of the optical axis), z_c (optical axis)
    tilt = np.asarray(tilt, dtype=float)
    if np.any(tilt != 0.0):
        ct, st = np.cos(tilt), np.sin(tilt)
        h[..., 0, 0], h[..., 1, 0], h[..., 2, 0] = -st * c, -st * s, -ct
        h[..., 0, 2], h[..., 1, 2], h[..., 2, 2] = ct * c, ct * s, -st
    else:                      # no tilt: the exact zeros of the horizontal axis
        h[..., 2, 0] = -1.0
        h[..., 0, 2], h[..., 1, 2] = c, s
    h[..., 0, 1], h[..., 1, 1] = -s, c
    h[..., 0, 3], h[..., 1, 3], h[..., 2, 3] = pose[..., 0], pose[..., 1], height
    h[..., 3, 3] = 1.0
    return h


def world_to_camera(camera_matrix, points):
    """Landmark points (Nv, 3) in the world to F_c coordinates (Nv, 3) [x, y, z] (m).

    camera_matrix: world <- camera (4, 4), from Mounting.camera_matrix or pose_matrix.
    """
    rot, trans = camera_matrix[:3, :3], camera_matrix[:3, 3]
    return (np.asarray(points, dtype=float) - trans) @ rot


def project(points_camera, focal_length):
    """Eq. (11): F_c points (..., 3) to image features (..., 2) [X, Y] (px) and depths z (m)."""
    p = np.asarray(points_camera, dtype=float)
    z = p[..., 2]
    return focal_length * p[..., :2] / z[..., None], z


def back_project(features, depth, focal_length):
    """Inverse of eq. (11): features (..., 2) (px) with depths (...,) (m) to F_c points (..., 3)."""
    f = np.asarray(features, dtype=float)
    z = np.asarray(depth, dtype=float)
    return np.concatenate((f * (z / focal_length)[..., None], z[..., None]), axis=-1)


def point_interaction_matrix(features, depth, focal_length):
    """Full interaction matrix (Nv, 2, 6) of points for the screw [Vx, Vy, Vz, Wx, Wy, Wz] in F_c.

    With X = f x / z (down), Y = f y / z (left) and the point velocity -V - W x p in F_c:
    rows [-f/z, 0, X/z, X Y/f, -(f + X^2/f), Y] and [0, -f/z, Y/z, f + Y^2/f, -X Y/f, -X].
    """
    f = np.asarray(features, dtype=float)
    big_x, big_y = f[..., 0], f[..., 1]
    z = np.asarray(depth, dtype=float)
    out = np.zeros(f.shape[:-1] + (2, 6))
    out[..., 0, 0] = -focal_length / z
    out[..., 0, 2] = big_x / z
    out[..., 0, 3] = big_x * big_y / focal_length
    out[..., 0, 4] = -(focal_length + big_x**2 / focal_length)
    out[..., 0, 5] = big_y
    out[..., 1, 1] = -focal_length / z
    out[..., 1, 2] = big_y / z
    out[..., 1, 3] = focal_length + big_y**2 / focal_length
    out[..., 1, 4] = -big_x * big_y / focal_length
    out[..., 1, 5] = -big_x
    return out


def interaction_matrix(features, depth, focal_length):
    """Reduced interaction matrix (Nv, 2, 3) for Gamma_bar = [V_yc, V_zc, Omega_xc].

    Corrected eq. (17): rows [0, X/z, X Y / f] and [-f/z, Y/z, f + Y^2/f].
    """
    f = np.asarray(features, dtype=float)
    big_x, big_y = f[..., 0], f[..., 1]
    z = np.asarray(depth, dtype=float)
    out = np.zeros(f.shape[:-1] + (2, 3))
    out[..., 0, 1] = big_x / z
    out[..., 0, 2] = big_x * big_y / focal_length
    out[..., 1, 0] = -focal_length / z
    out[..., 1, 1] = big_y / z
    out[..., 1, 2] = focal_length + big_y**2 / focal_length
    return out
