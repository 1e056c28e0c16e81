"""The global model's prediction (eq. 13) with its exact derivatives, compiled with Numba.

One pass over the horizon p = k+1..k+Np computes the base rollout (the formulas
of kinematics.Rollout), the camera path (Mounting.camera_pose) and eq. (13) with
its planar chain rule, in the robot frame at k and F_c (x down, y left, z along
the optical axis), without numpy temporaries: the Jacobians are filled only
where a free input drives the step (i <= free[p]), about half of them for
Nc = Np.  prediction.GlobalModel calls it; test_prediction checks it against an
exact simulation, finite differences and kinematics.Rollout.

The same pass gives the Gram matrix J'WJ of the feature Jacobian, W the cost's
weight of each step (the solver's Gauss-Newton Hessian up to 2/Np; W = I in the
paper's cost (6)) in O(Np Nv + m), in semi-separable form (dense
in O(m^2) by dense_gram), instead of the O(Np Nv m^2) of the product: once a
free input i no longer drives the steps, its derivative at any later step r
factorises as J_r,i = C_r B_i, C_r (2 Nv, 6)
depending on the step only and B_i (6, 3) on the input only (its final
running sums), so that sum_r J_r,i' J_r,j = B_i' G_j B_j with G_j the sum of
C_r' C_r over the steps after j; the steps input j drives itself are added
directly (see _gram_step).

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


@numba.njit(**_JIT)
def _gram_step(r, c, d_feats, feats, z, y, focal, cos_c, sin_c, w_x, w_y, dthp_x, dthp_y, delta_t,
               c_r, t_sum, p_sum, q_sum, weight):
    """Add step r, driven by free input c, with cost weight ``weight``, to the Gram matrix's running sums.

    For an input i that no longer drives step r, G(r)[:, i, k] of the kernel (rows
    -e . dc, -e_perp . dc, dtheta_c) is M (3, 6) times B_i[:, k], B_i (6, 3) holding
    [s_dv (2), s_dw + dt perp(s_xy) (2), count, count] (see _gram_assemble); per point,
    the 2x3 map of (dz, dy) to the features turns M into two rows of C_r (2 Nv, 6).
    Adds T[c] += w C_r'C_r, P[c] += w C_r'J_r,c and Q[c] += w J_r,c'J_r,c, J_r,c (2 Nv, 3) the
    derivative with respect to input c itself (its running sums are not final yet).
    """
    m_v0 = (-cos_c, sin_c, 0.0)
    m_v1 = (-sin_c, -cos_c, 0.0)
    m_count = (-(cos_c * w_x + sin_c * w_y), sin_c * w_x - cos_c * w_y, delta_t)
    m_pan = (-(cos_c * dthp_x + sin_c * dthp_y) * delta_t, (sin_c * dthp_x - cos_c * dthp_y) * delta_t,
             delta_t)
    columns = (m_v0, m_v1, m_v0, m_v1, m_count, m_pan)
    nv = feats.shape[1]
    for j in range(nv):
        inv_z = 1.0 / z[r, j]
        big_x, big_y = feats[r, j, 0], feats[r, j, 1]
        for a in range(6):       # dz = g0 + y g2, dy = g1 - z g2; dX = -(X/z) dz, dY = (f/z) dy - (Y/z) dz
            g0, g1, g2 = columns[a]
            dz = g0 + y[j] * g2
            dy = g1 - z[r, j] * g2
            c_r[2 * j, a] = -big_x * inv_z * dz
            c_r[2 * j + 1, a] = focal * inv_z * dy - big_y * inv_z * dz
    own = d_feats[r, :, :, c, :]                      # (Nv, 2, 3)
    for a in range(6):
        for b in range(a + 1):                        # C_r'C_r is symmetric
            acc = 0.0
            for row in range(2 * nv):
                acc += c_r[row, a] * c_r[row, b]
            t_sum[c, a, b] += weight * acc
            if b != a:
                t_sum[c, b, a] += weight * acc
        for k in range(3):
            acc = 0.0
            for j in range(nv):
                acc += c_r[2 * j, a] * own[j, 0, k] + c_r[2 * j + 1, a] * own[j, 1, k]
            p_sum[c, a, k] += weight * acc
    for k in range(3):
        for k2 in range(k + 1):                       # J_r,c'J_r,c is symmetric
            acc = 0.0
            for j in range(nv):
                acc += own[j, 0, k] * own[j, 0, k2] + own[j, 1, k] * own[j, 1, k2]
            q_sum[c, k, k2] += weight * acc
            if k2 != k:
                q_sum[c, k2, k] += weight * acc


@numba.njit(**_JIT)
def _b_transpose_times(beta, i, w, k):
    """B_i' w[:, k] (3,) for the B_i (6, 3) of beta[i] (5,).

    B_i's columns: [s_dv] (v), [s_dw + dt perp(s_xy), count] (omega_r), [count] (omega_p).
    """
    return (beta[i, 0] * w[0, k] + beta[i, 1] * w[1, k],
            beta[i, 2] * w[2, k] + beta[i, 3] * w[3, k] + beta[i, 4] * w[4, k],
            beta[i, 4] * w[5, k])


@numba.njit(**_JIT)
def b_matrices(beta):
    """B_i (m, 6, 3) from beta (m, 5), the layout _b_transpose_times multiplies by.

    The global model's gram_blocks hold these (b_gen), as the tilted pass returns its own.
    """
    b = np.zeros((beta.shape[0], 6, 3))
    for i in range(beta.shape[0]):
        b[i, 0, 0], b[i, 1, 0] = beta[i, 0], beta[i, 1]
        b[i, 2, 1], b[i, 3, 1], b[i, 4, 1] = beta[i, 2], beta[i, 3], beta[i, 4]
        b[i, 5, 2] = beta[i, 4]
    return b


@numba.njit(**_JIT)
def _gram_blocks(beta, t_sum, p_sum, q_sum, w_gen, diag):
    """The Gram matrix's semi-separable form, from _gram_step's sums and the final B_i (beta (m, 5)).

    Block (i, c), i < c, is B_i' W_c, W_c = G_c B_c + P[c] (into w_gen[c], (6, 3)), the
    diagonal block B_c' G_c B_c + Q[c] (into diag[c], (3, 3)), G_c the sum of T over the
    inputs after c (the steps after input c's last).  O(m); dense_gram assembles the matrix,
    box_qp factorises it in this form.
    """
    m = beta.shape[0]
    g = np.zeros((6, 6))
    w = np.empty((6, 3))
    for c in range(m - 1, -1, -1):
        for a in range(6):                            # w = G_c B_c
            w[a, 0] = g[a, 0] * beta[c, 0] + g[a, 1] * beta[c, 1]
            w[a, 1] = g[a, 2] * beta[c, 2] + g[a, 3] * beta[c, 3] + g[a, 4] * beta[c, 4]
            w[a, 2] = g[a, 5] * beta[c, 4]
        for k in range(3):
            d0, d1, d2 = _b_transpose_times(beta, c, w, k)
            diag[c, 0, k] = d0 + q_sum[c, 0, k]
            diag[c, 1, k] = d1 + q_sum[c, 1, k]
            diag[c, 2, k] = d2 + q_sum[c, 2, k]
        w += p_sum[c]
        w_gen[c] = w
        g += t_sum[c]


@numba.njit('f8[:, ::1](f8[:, :, ::1], f8[:, :, ::1], f8[:, :, ::1])', **_JIT)
def dense_gram(b_gen, w_gen, diag):
    """The Gram matrix (n_u m, n_u m) from its semi-separable form (the global model's gram_blocks).

    b_gen and w_gen (m, n_g, n_u), diag (m, n_u, n_u): block (i, c), i < c, is B_i' W_c.
    """
    m, n_g, n_u = b_gen.shape
    gram = np.empty((n_u * m, n_u * m))
    for c in range(m):
        gram[n_u * c:n_u * c + n_u, n_u * c:n_u * c + n_u] = diag[c]
        for i in range(c):
            for k in range(n_u):
                for j in range(n_u):
                    acc = 0.0
                    for a in range(n_g):
                        acc += b_gen[i, a, j] * w_gen[c, a, k]
                    gram[n_u * i + j, n_u * c + k] = gram[n_u * c + k, n_u * i + j] = acc
    return gram


# compiled (or loaded from the cache) at import for exactly these argument types
@numba.njit('(f8[:, ::1], f8[::1], f8, f8[:, ::1], i8[::1], f8, f8, f8, f8, f8, b1, f8[::1])', **_JIT)
def global_prediction(features, depth, theta_p, q, free, delta_t, focal, delta_rp, c_x, c_y, derivatives,
                      weights):
    """Global-model prediction over len(q) steps from the robot frame at k (base at 0, heading 0).

    features (Nv, 2) px, depth (Nv,) m, theta_p rad, q (Np, 3) inputs, free (Np,) int64 the
    non-decreasing free-input index (from 0), delta_t s, focal px, mounting (m).
    Returns feats (Np, Nv, 2), z (Np, Nv), xy (Np, 2), cam (Np, 3), with ``derivatives``
    d_feats (Np, Nv, 2, m, 3), d_z (Np, Nv, m, 3), d_xy (Np, 2, m, 3) and the Gram matrix
    of d_feats as a (Np Nv 2, 3m) matrix in semi-separable form, beta (m, 5), w_gen (m, 6, 3)
    and diag (m, 3, 3) (see _gram_blocks; else empty arrays), step r's products weighted by
    weights[r] (the cost's weights, (Np,)), and whether the features,
    depths and their derivatives are all finite.
    ValueError when ``free`` is not such an index (as kinematics.Rollout).

    One compiled function of the whole pass on purpose: the step's rollout, chain rule and
    running Gram sums share the loop's scalars; split into functions they would pass (or
    allocate) per-step arrays, the temporaries this kernel exists to avoid.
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
    # the entries of the inputs after free[r] (which do not drive step r) are set to 0 in the loop
    d_feats = np.empty((n, nv, 2, m, 3))
    d_z = np.empty((n, nv, m, 3))
    d_xy = np.empty((n, 2, m, 3))
    beta = np.empty((m, 5))     # B_i's entries (see _gram_step), final after the last step
    w_gen = np.empty((m, 6, 3))
    diag = np.empty((m, 3, 3))
    c_r = np.empty((2 * nv, 6))
    t_sum = np.zeros((m, 6, 6))
    p_sum = np.zeros((m, 6, 3))
    q_sum = np.zeros((m, 3, 3))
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
            d_xy[r, 0, i, 2], d_xy[r, 1, i, 2] = 0.0, 0.0           # the pan does not move the base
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
        d_xy[r, :, i_r + 1:, :] = 0.0
        for j in range(nv):
            zj, yj = z_out[r, j], y_now[j]
            x_dz, y_dz, y_dy = -feats[r, j, 0] / zj, -feats[r, j, 1] / zj, focal / zj
            total = 0.0       # a sum of the derivatives: not finite when one of them is not
            for i in range(i_r + 1):
                for k in range(3):
                    dz = g[0, i, k] + yj * g[2, i, k]           # dz = -e . dc + y dtheta_c
                    dy = g[1, i, k] - zj * g[2, i, k]           # dy = -e_perp . dc - z dtheta_c
                    d_z[r, j, i, k] = dz
                    d_x = x_dz * dz
                    d_y = y_dy * dy + y_dz * dz
                    d_feats[r, j, 0, i, k] = d_x
                    d_feats[r, j, 1, i, k] = d_y
                    total += dz + d_x + d_y
            finite &= math.isfinite(total)
            d_z[r, j, i_r + 1:, :] = 0.0
            d_feats[r, j, :, i_r + 1:, :] = 0.0
        _gram_step(r, i_r, d_feats, feats, z_out, y_now, focal, cos_c, sin_c,
                   delta_t * (dthr_x - y), delta_t * (dthr_y + x), dthp_x, dthp_y, delta_t,
                   c_r, t_sum, p_sum, q_sum, weights[r])
    if derivatives:
        for i in range(m):
            beta[i, 0], beta[i, 1] = s_dv[i, 0], s_dv[i, 1]
            beta[i, 2] = s_dw[i, 0] + delta_t * s_xy[i, 1]
            beta[i, 3] = s_dw[i, 1] - delta_t * s_xy[i, 0]
            beta[i, 4] = count[i]
        _gram_blocks(beta, t_sum, p_sum, q_sum, w_gen, diag)
    return feats, z_out, xy, cam, d_feats, d_z, d_xy, beta, w_gen, diag, finite
