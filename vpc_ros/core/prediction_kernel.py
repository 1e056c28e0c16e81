"""The global model's prediction (eq. 13) with its exact derivatives, compiled with Numba.

One pass over the horizon p = k+1..k+Np computes the base rollout (the formulas
of kinematics.Rollout), the camera path (Mounting.camera_pose) and eq. (13) with
its planar chain rule, in the robot frame at k and F_c (x down, y left, z along
the optical axis), without numpy temporaries: the Jacobians are filled only
where a free input drives the step (i <= free[p]), about half of them for
Nc = Np.  prediction.GlobalModel calls it; test_prediction checks it against an
exact simulation, finite differences and kinematics.Rollout.

Compiled once per machine and then loaded from Numba's cache (NUMBA_CACHE_DIR
if set, else __pycache__ beside this file, else the user's cache folder), at
import, which GlobalModel does when it is built: no control step pays for it.
"""

import math

import numba
import numpy as np

# error_model 'numpy': a division by zero gives inf / nan (reported by the caller), as in numpy
_JIT = dict(cache=True, nogil=True, error_model='numpy')
FREE_ERROR = 'free must be a non-decreasing index from 0 in steps of 0 or 1, one per step'


@numba.njit(**_JIT)
def _sinc(u):
    return 1.0 if u == 0.0 else math.sin(u) / u


@numba.njit(**_JIT)
def _sinc_derivative(u):
    if abs(u) < 1e-4:
        return -u / 3.0 + u ** 3 / 30.0
    return (math.cos(u) * u - math.sin(u)) / (u * u)


# compiled (or loaded from the cache) at import for exactly these argument types
@numba.njit('(f8[:, ::1], f8[::1], f8, f8[:, ::1], i8[::1], f8, f8, f8, f8, f8, b1)', **_JIT)
def global_prediction(features, depth, theta_p, q, free, delta_t, focal, delta_rp, c_x, c_y, derivatives):
    """Global-model prediction over len(q) steps from the robot frame at k (base at 0, heading 0).

    features (Nv, 2) px, depth (Nv,) m, theta_p rad, q (Np, 3) inputs, free (Np,) int64 the
    non-decreasing free-input index (from 0), delta_t s, focal px, mounting (m).
    Returns feats (Np, Nv, 2), z (Np, Nv), xy (Np, 2), cam (Np, 3), with ``derivatives``
    d_feats (Np, Nv, 2, m, 3), d_z (Np, Nv, m, 3), d_xy (Np, 2, m, 3) (else empty arrays), and
    whether the features, depths and their derivatives are all finite.
    ValueError when ``free`` is not such an index (as kinematics.Rollout).
    """
    n, nv = q.shape[0], features.shape[0]
    if free.shape[0] != n or n == 0 or free[0] != 0:
        raise ValueError(FREE_ERROR)
    for r in range(1, n):
        if free[r] - free[r - 1] < 0 or free[r] - free[r - 1] > 1:
            raise ValueError(FREE_ERROR)
    m = free[n - 1] + 1 if derivatives else 0
    finite = True
    feats = np.empty((n, nv, 2))
    z_out = np.empty((n, nv))
    xy = np.empty((n, 2))
    cam = np.empty((n, 3))
    d_feats = np.zeros((n, nv, 2, m, 3))
    d_z = np.zeros((n, nv, m, 3))
    d_xy = np.zeros((n, 2, m, 3))
    # Camera k -> camera p (eq. 13) for the planar motion: x_c (down) is unchanged; on the
    # ground plane, a point at P (robot frame at k) has z = (P - c) . e(theta_c) and
    # y = (P - c) . e_perp(theta_c) for the camera centre c and heading theta_c, so
    #     dz = -e . dc + y dtheta_c,   dy = -e_perp . dc - z dtheta_c
    # and all points at p combine the same rows G(p) = [-e . dc, -e_perp . dc, dtheta_c].
    # P of each point, from camera k (eq. 13's H^-1):
    th_c0 = theta_p
    c0x = delta_rp + c_x * math.cos(th_c0) - c_y * math.sin(th_c0)
    c0y = c_x * math.sin(th_c0) + c_y * math.cos(th_c0)
    px = np.empty(nv)
    gx = np.empty(nv)
    gy = np.empty(nv)
    y_now = np.empty(nv)
    for j in range(nv):
        zj = depth[j]
        px[j] = features[j, 0] * zj / focal
        yj = features[j, 1] * zj / focal
        gx[j] = c0x + zj * math.cos(th_c0) - yj * math.sin(th_c0)
        gy[j] = c0y + zj * math.sin(th_c0) + yj * math.cos(th_c0)
    # per free input i, running sums over the steps j <= r it drives: count, xy(j), d inc / d omega_r,
    # d inc / d v (kinematics.Rollout)
    count = np.zeros(m)
    s_xy = np.zeros((m, 2))
    s_dw = np.zeros((m, 2))
    s_dv = np.zeros((m, 2))
    g = np.zeros((3, m, 3))
    x, y, th_r, th_p = 0.0, 0.0, 0.0, theta_p
    for r in range(n):
        v, w, wp = q[r, 0], q[r, 1], q[r, 2]
        a = w * delta_t
        half_sinc = _sinc(a / 2.0)
        chord = v * delta_t * half_sinc
        heading = th_r + a / 2.0
        cos_h, sin_h = math.cos(heading), math.sin(heading)
        x += chord * cos_h
        y += chord * sin_h
        th_r += a
        th_p += wp * delta_t
        xy[r, 0], xy[r, 1] = x, y
        th_c = th_r + th_p
        cos_c, sin_c = math.cos(th_c), math.sin(th_c)
        cx = x + delta_rp * math.cos(th_r) + c_x * cos_c - c_y * sin_c
        cy = y + delta_rp * math.sin(th_r) + c_x * sin_c + c_y * cos_c
        cam[r, 0], cam[r, 1], cam[r, 2] = cx, cy, th_c
        for j in range(nv):
            rel_x, rel_y = gx[j] - cx, gy[j] - cy
            yj = cos_c * rel_y - sin_c * rel_x
            zj = cos_c * rel_x + sin_c * rel_y
            z_out[r, j] = zj
            y_now[j] = yj
            feats[r, j, 0] = focal * px[j] / zj
            feats[r, j, 1] = focal * yj / zj
            finite &= math.isfinite(zj) and math.isfinite(feats[r, j, 0]) and math.isfinite(feats[r, j, 1])
        if not derivatives:
            continue
        i_r = free[r]
        count[i_r] += 1.0
        s_xy[i_r, 0] += x
        s_xy[i_r, 1] += y
        dw_scale = v * delta_t * delta_t / 2.0 * _sinc_derivative(a / 2.0)
        s_dw[i_r, 0] += dw_scale * cos_h - chord * delta_t / 2.0 * sin_h
        s_dw[i_r, 1] += dw_scale * sin_h + chord * delta_t / 2.0 * cos_h
        s_dv[i_r, 0] += delta_t * half_sinc * cos_h
        s_dv[i_r, 1] += delta_t * half_sinc * sin_h
        # G(p) = [-e . dc, -e_perp . dc, dtheta_c] with dc = d xy + dc/dtheta_r dtheta + dc/dtheta_p dtheta
        perp_x, perp_y = -sin_c, cos_c
        dthp_x, dthp_y = c_x * perp_x - c_y * cos_c, c_x * perp_y - c_y * sin_c
        dthr_x, dthr_y = -delta_rp * math.sin(th_r) + dthp_x, delta_rp * math.cos(th_r) + dthp_y
        for i in range(i_r + 1):
            lever_x = count[i] * x - s_xy[i, 0]
            lever_y = count[i] * y - s_xy[i, 1]
            dth = delta_t * count[i]
            dxv, dyv = s_dv[i, 0], s_dv[i, 1]
            dxw = s_dw[i, 0] - delta_t * lever_y
            dyw = s_dw[i, 1] + delta_t * lever_x
            d_xy[r, 0, i, 0], d_xy[r, 1, i, 0] = dxv, dyv
            d_xy[r, 0, i, 1], d_xy[r, 1, i, 1] = dxw, dyw
            dcx_w, dcy_w = dxw + dthr_x * dth, dyw + dthr_y * dth
            dcx_p, dcy_p = dthp_x * dth, dthp_y * dth
            g[0, i, 0] = -(cos_c * dxv + sin_c * dyv)
            g[1, i, 0] = -(perp_x * dxv + perp_y * dyv)
            g[0, i, 1] = -(cos_c * dcx_w + sin_c * dcy_w)
            g[1, i, 1] = -(perp_x * dcx_w + perp_y * dcy_w)
            g[0, i, 2] = -(cos_c * dcx_p + sin_c * dcy_p)
            g[1, i, 2] = -(perp_x * dcx_p + perp_y * dcy_p)
            g[2, i, 0] = 0.0
            g[2, i, 1] = dth
            g[2, i, 2] = dth
        for j in range(nv):
            zj, yj = z_out[r, j], y_now[j]
            big_x, big_y = feats[r, j, 0], feats[r, j, 1]
            for i in range(i_r + 1):
                for k in range(3):
                    dz = g[0, i, k] + yj * g[2, i, k]           # dz = -e . dc + y dtheta_c
                    dy = g[1, i, k] - zj * g[2, i, k]           # dy = -e_perp . dc - z dtheta_c
                    d_z[r, j, i, k] = dz
                    d_feats[r, j, 0, i, k] = -(big_x / zj) * dz
                    d_feats[r, j, 1, i, k] = (focal / zj) * dy - (big_y / zj) * dz
                    finite &= math.isfinite(dz) and math.isfinite(d_feats[r, j, 0, i, k]) \
                        and math.isfinite(d_feats[r, j, 1, i, k])
    return feats, z_out, xy, cam, d_feats, d_z, d_xy, finite
