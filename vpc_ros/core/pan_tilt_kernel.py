"""The global model's prediction (eq. 13) with a tilt joint and its exact derivatives, compiled.

One pass over the horizon p = k+1..k+Np, as prediction_kernel for the pan-only
camera, with the full camera pose: the base rollout (kinematics.Rollout), the
camera centre O_c (Mounting.camera_pose; the tilt does not move it) and the
camera frame of (theta_c, theta_t) (camera.pose_matrix):

    x_c = (-sin t cos th, -sin t sin th, -cos t), y_c = (-sin th, cos th, 0),
    z_c = (cos t cos th, cos t sin th, -sin t).

Each landmark point is back-projected at k to P in the robot frame at k and
re-projected at p, p = R(p)' (P - c(p)).  Its derivative with respect to a free
input combines the motion of O_c (dc, horizontal), of theta_c and of theta_t:

    dp = -R' [dc, 0] + dtheta_c [-sin t y, sin t x - cos t z, cos t y] + dtheta_t [-z, 0, x],

filled only where the input drives the step (i <= free[p]).  Q has n_u = 3 (a
fixed tilt) or 4 (omega_t) columns.  prediction.GlobalModel calls it when
theta_t != 0 or omega_t is an input; test_prediction checks it against an exact
simulation and finite differences.

The same pass gives the Gram matrix J'J of the feature Jacobian in the
semi-separable form of prediction_kernel (box_qp solves the solver's QP over the
bounds on it): once a free input i no longer drives the steps, it acts on step r
only through a rigid displacement of everything after its steps -- the base
moved by (dx, dy), turned by dtheta_r about its end point, the pan and the tilt
turned by dtheta_p and dtheta_t -- so J_r,i = C_r B_i with C_r (2 Nv, n_g) the
features' derivatives along n_g = n_u + 1 generators of that displacement at
step r (base x, base y, turn of the base about the origin of the robot frame
at k, pan, tilt: per unit of the input's step count, with dt) and B_i (n_g, n_u)
the input's final running sums:

    B_i = [[s_dv,  s_dw + dt (s_y, -s_x),  0,      0    ],     (base x, y)
           [0,     count,                  0,      0    ],     (turn)
           [0,     0,                      count,  0    ],     (pan)
           [0,     0,                      0,      count]]     (tilt, n_u = 4)

(columns v, omega_r, omega_p, omega_t; s_dv, s_dw and s_xy = (s_x, s_y) the sums over
the input's steps of d xy / d v, d xy / d omega_r and xy, count their number), and
the sums of C_r'C_r over the later steps give the blocks as in
prediction_kernel._gram_step.

Compiled once per machine and then loaded from Numba's cache (as prediction_kernel),
at import, which GlobalModel does when it is built.
"""

import math

import numba
import numpy as np

from vpc_ros.core.prediction_kernel import _JIT, FREE_ERROR, _sinc, _sinc_derivative


@numba.njit(**_JIT)
def _feature_derivative(d_feats, d_z, r, j, i, k, dx, dy, dz, f_z, x_z, y_z):
    """Store the derivatives of point j's depth and features at step r for d p = (dx, dy, dz).

    f_z = focal / z, x_z = X / z, y_z = Y / z; returns their sum (for the finiteness check).
    """
    d_x = f_z * dx - x_z * dz
    d_y = f_z * dy - y_z * dz
    d_z[r, j, i, k] = dz
    d_feats[r, j, 0, i, k] = d_x
    d_feats[r, j, 1, i, k] = d_y
    return dz + d_x + d_y


@numba.njit(**_JIT)
def _gram_step(c, c_r, own, t_sum, p_sum, q_sum, weight):
    """Add a step driven by free input c, with cost weight ``weight``, to the Gram matrix's running sums.

    c_r (2 Nv, n_g) the features' derivatives along the generators (J_r,i = C_r B_i for the
    inputs i < c), own (Nv, 2, n_u) those with respect to input c itself: T[c] += w C_r'C_r,
    P[c] += w C_r'J_r,c, Q[c] += w J_r,c'J_r,c.
    """
    rows, n_g = c_r.shape
    nv, n_u = own.shape[0], own.shape[2]
    for a in range(n_g):
        for b in range(a + 1):                        # C_r'C_r is symmetric
            acc = 0.0
            for row in range(rows):
                acc += c_r[row, a] * c_r[row, b]
            t_sum[c, a, b] += weight * acc
            if b != a:
                t_sum[c, b, a] += weight * acc
        for k in range(n_u):
            acc = 0.0
            for j in range(nv):
                acc += c_r[2 * j, a] * own[j, 0, k] + c_r[2 * j + 1, a] * own[j, 1, k]
            p_sum[c, a, k] += weight * acc
    for k in range(n_u):
        for k2 in range(k + 1):                       # J_r,c'J_r,c is symmetric
            acc = 0.0
            for j in range(nv):
                acc += own[j, 0, k] * own[j, 0, k2] + own[j, 1, k] * own[j, 1, k2]
            q_sum[c, k, k2] += weight * acc
            if k2 != k:
                q_sum[c, k2, k] += weight * acc


@numba.njit(**_JIT)
def _gram_blocks(b_gen, t_sum, p_sum, q_sum, w_gen, diag):
    """The semi-separable form from _gram_step's sums and the final B_i (b_gen (m, n_g, n_u)).

    W_c = G_c B_c + P[c] (into w_gen[c]) and D_c = B_c' G_c B_c + Q[c] (into diag[c]), G_c the
    sum of T over the inputs after c, as prediction_kernel._gram_blocks.
    """
    m, n_g, n_u = b_gen.shape
    g = np.zeros((n_g, n_g))
    w = np.empty((n_g, n_u))
    for c in range(m - 1, -1, -1):
        for a in range(n_g):                          # w = G_c B_c
            for k in range(n_u):
                acc = 0.0
                for q in range(n_g):
                    acc += g[a, q] * b_gen[c, q, k]
                w[a, k] = acc
        for j in range(n_u):
            for k in range(n_u):
                acc = q_sum[c, j, k]
                for a in range(n_g):
                    acc += b_gen[c, a, j] * w[a, k]
                diag[c, j, k] = acc
        w_gen[c] = w + p_sum[c]
        g += t_sum[c]


@numba.njit('(f8[:, ::1], f8[::1], f8, f8, f8[:, ::1], i8[::1], f8, f8, f8, f8, f8, f8, b1, f8[::1])',
            **_JIT)
def pan_tilt_prediction(features, depth, theta_p, theta_t, q, free, delta_t, focal, delta_rp, c_x, c_y,
                        height, derivatives, weights):
    """Global-model prediction with a tilt over len(q) steps from the robot frame at k.

    features (Nv, 2) px, depth (Nv,) m, theta_p and theta_t rad, q (Np, n_u) inputs (n_u = 3
    or 4), free (Np,) int64 the non-decreasing free-input index (from 0), delta_t s, focal px,
    mounting (m).  Returns feats (Np, Nv, 2), z (Np, Nv), xy (Np, 2), cam (Np, 3) [x_c, y_c,
    theta_c], tilt (Np,) rad, with ``derivatives`` d_feats (Np, Nv, 2, m, n_u), d_z
    (Np, Nv, m, n_u), d_xy (Np, 2, m, n_u) and the Gram matrix of d_feats as a
    (Np Nv 2, n_u m) matrix in semi-separable form, b_gen (m, n_g, n_u), w_gen (m, n_g, n_u)
    and diag (m, n_u, n_u), n_g = n_u + 1 (module docstring; else empty arrays), step r's
    products weighted by weights[r] (the cost's weights, (Np,)), and whether
    the features, depths and their derivatives are all finite.  ValueError when ``free`` is
    not such an index.

    One compiled function of the whole pass on purpose: the step's rollout, chain rule and
    running Gram sums share the loop's scalars; split into functions they would pass (or
    allocate) per-step arrays, the temporaries this kernel exists to avoid.
    """
    n, nv, n_u = q.shape[0], features.shape[0], q.shape[1]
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
    tilt = np.empty(n)
    d_feats = np.zeros((n, nv, 2, m, n_u))
    d_z = np.zeros((n, nv, m, n_u))
    d_xy = np.zeros((n, 2, m, n_u))
    n_g = n_u + 1
    b_gen = np.zeros((m, n_g, n_u))
    w_gen = np.empty((m, n_g, n_u))
    diag = np.empty((m, n_u, n_u))
    c_r = np.empty((2 * nv, n_g))
    t_sum = np.zeros((m, n_g, n_g))
    p_sum = np.zeros((m, n_g, n_u))
    q_sum = np.zeros((m, n_u, n_u))
    # P of each point in the robot frame at k, from camera k: P = c0 + x x_c + y y_c + z z_c
    c_p, s_p = math.cos(theta_p), math.sin(theta_p)
    c_t, s_t = math.cos(theta_t), math.sin(theta_t)
    c0x = delta_rp + c_x * c_p - c_y * s_p
    c0y = c_x * s_p + c_y * c_p
    px = np.empty(nv)
    py = np.empty(nv)
    pz = np.empty(nv)
    for j in range(nv):
        zj = depth[j]
        xj = features[j, 0] * zj / focal
        yj = features[j, 1] * zj / focal
        px[j] = c0x - s_t * c_p * xj - s_p * yj + c_t * c_p * zj
        py[j] = c0y - s_t * s_p * xj + c_p * yj + c_t * s_p * zj
        pz[j] = height - c_t * xj - s_t * zj
    # per free input i, running sums over the steps j <= r it drives (kinematics.Rollout)
    count = np.zeros(m)
    s_xy = np.zeros((m, 2))
    s_dw = np.zeros((m, 2))
    s_dv = np.zeros((m, 2))
    dc = np.zeros((m, n_u, 2))          # d O_c / d U(i) at this step
    dth = np.zeros(m)
    rot = np.empty((m, 3, 3))           # its motion in the camera frame at this step (k < 3)
    x, y, th_r, th_p, th_t = 0.0, 0.0, 0.0, theta_p, theta_t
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
        if n_u == 4:
            th_t += q[r, 3] * delta_t
        xy[r, 0], xy[r, 1] = x, y
        tilt[r] = th_t
        th_c = th_r + th_p
        cos_c, sin_c = math.cos(th_c), math.sin(th_c)
        ct, st = math.cos(th_t), math.sin(th_t)
        cx = x + delta_rp * math.cos(th_r) + c_x * cos_c - c_y * sin_c
        cy = y + delta_rp * math.sin(th_r) + c_x * sin_c + c_y * cos_c
        cam[r, 0], cam[r, 1], cam[r, 2] = cx, cy, th_c
        # the camera axes' horizontal parts (x_c, y_c, z_c) and vertical parts
        ax0, ax1, ax2 = -st * cos_c, -st * sin_c, -ct
        ay0, ay1 = -sin_c, cos_c
        az0, az1, az2 = ct * cos_c, ct * sin_c, -st
        for j in range(nv):
            rel_x, rel_y, rel_z = px[j] - cx, py[j] - cy, pz[j] - height
            xj = ax0 * rel_x + ax1 * rel_y + ax2 * rel_z
            yj = ay0 * rel_x + ay1 * rel_y
            zj = az0 * rel_x + az1 * rel_y + az2 * rel_z
            z_out[r, j] = zj
            feats[r, j, 0] = focal * xj / zj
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
        # O_c moves with the base, with theta_r (delta_rp and the pan arm) and with theta_p
        dthp_x, dthp_y = -c_x * sin_c - c_y * cos_c, c_x * cos_c - c_y * sin_c
        dthr_x, dthr_y = -delta_rp * math.sin(th_r) + dthp_x, delta_rp * math.cos(th_r) + dthp_y
        for i in range(i_r + 1):
            dth[i] = delta_t * count[i]
            dxv, dyv = s_dv[i, 0], s_dv[i, 1]
            dxw = s_dw[i, 0] - delta_t * (count[i] * y - s_xy[i, 1])
            dyw = s_dw[i, 1] + delta_t * (count[i] * x - s_xy[i, 0])
            d_xy[r, 0, i, 0], d_xy[r, 1, i, 0] = dxv, dyv
            d_xy[r, 0, i, 1], d_xy[r, 1, i, 1] = dxw, dyw
            dc[i, 0, 0], dc[i, 0, 1] = dxv, dyv
            dc[i, 1, 0], dc[i, 1, 1] = dxw + dthr_x * dth[i], dyw + dthr_y * dth[i]
            dc[i, 2, 0], dc[i, 2, 1] = dthp_x * dth[i], dthp_y * dth[i]
            for k in range(3):                  # -R' [dc, 0]: the same for every point
                ex, ey = dc[i, k, 0], dc[i, k, 1]
                rot[i, k, 0] = -(ax0 * ex + ax1 * ey)
                rot[i, k, 1] = -(ay0 * ex + ay1 * ey)
                rot[i, k, 2] = -(az0 * ex + az1 * ey)
        for j in range(nv):
            zj = z_out[r, j]
            big_x, big_y = feats[r, j, 0], feats[r, j, 1]
            xj, yj = big_x * zj / focal, big_y * zj / focal
            pan_x, pan_y, pan_z = -st * yj, st * xj - ct * zj, ct * yj      # d p / d theta_c
            # the generators (module docstring): d p along base x, base y, turn, pan, tilt
            turn_x, turn_y = delta_t * (dthr_x - y), delta_t * (dthr_y + x)
            pan_cx, pan_cy = delta_t * dthp_x, delta_t * dthp_y
            for a in range(n_g):
                if a == 0:
                    dx, dy, dz = -ax0, -ay0, -az0
                elif a == 1:
                    dx, dy, dz = -ax1, -ay1, -az1
                elif a == 2 or a == 3:
                    ex, ey = (turn_x, turn_y) if a == 2 else (pan_cx, pan_cy)
                    dx = pan_x * delta_t - (ax0 * ex + ax1 * ey)
                    dy = pan_y * delta_t - (ay0 * ex + ay1 * ey)
                    dz = pan_z * delta_t - (az0 * ex + az1 * ey)
                else:
                    dx, dy, dz = -zj * delta_t, 0.0, xj * delta_t
                c_r[2 * j, a] = (focal * dx - big_x * dz) / zj
                c_r[2 * j + 1, a] = (focal * dy - big_y * dz) / zj
            total = 0.0       # a sum of the derivatives: not finite when one of them is not
            f_z, x_z, y_z = focal / zj, big_x / zj, big_y / zj
            for i in range(i_r + 1):
                t = dth[i]
                total += _feature_derivative(d_feats, d_z, r, j, i, 0, rot[i, 0, 0], rot[i, 0, 1],
                                             rot[i, 0, 2], f_z, x_z, y_z)
                for k in (1, 2):                                            # + d p / d theta_c
                    total += _feature_derivative(d_feats, d_z, r, j, i, k, rot[i, k, 0] + pan_x * t,
                                                 rot[i, k, 1] + pan_y * t, rot[i, k, 2] + pan_z * t,
                                                 f_z, x_z, y_z)
                if n_u == 4:                                                # d p / d theta_t
                    total += _feature_derivative(d_feats, d_z, r, j, i, 3, -zj * t, 0.0, xj * t,
                                                 f_z, x_z, y_z)
            finite &= math.isfinite(total)
        _gram_step(i_r, c_r, d_feats[r, :, :, i_r, :], t_sum, p_sum, q_sum, weights[r])
    if derivatives:
        for i in range(m):
            b_gen[i, 0, 0], b_gen[i, 1, 0] = s_dv[i, 0], s_dv[i, 1]
            b_gen[i, 0, 1] = s_dw[i, 0] + delta_t * s_xy[i, 1]
            b_gen[i, 1, 1] = s_dw[i, 1] - delta_t * s_xy[i, 0]
            for k in range(1, n_u):
                b_gen[i, k + 1, k] = count[i]
        _gram_blocks(b_gen, t_sum, p_sum, q_sum, w_gen, diag)
    return feats, z_out, xy, cam, tilt, d_feats, d_z, d_xy, b_gen, w_gen, diag, finite
