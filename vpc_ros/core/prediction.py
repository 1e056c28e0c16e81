"""The three prediction models of section 4 behind one interface.

Every model maps the measured features S(k) (Nv, 2) [X, Y] (px), their depths
z(k) (Nv,) (m), the joint angles (``joints``: theta_p(k), or the pair (theta_p(k),
theta_t(k)) with the tilt, rad) and a per-step input sequence Q(k..k+Np-1)
(Np, n_u), n_u = 3 [v, omega_r, omega_p] or 4 with omega_t, to a
:class:`Prediction` over p = k+1..k+Np.  Predicted
base positions are expressed in the robot frame at instant k (base_link at k:
x forward, y left, origin O_r), so the controller needs no localisation.

- ``global``: eq. (13), back-project with z, move the camera, re-project (compiled:
  prediction_kernel).
- ``local``: eq. (15), explicit Euler integration of S_dot = J_i J_r Q with the
  depth dynamics, ``substeps`` sub-steps per sampling period (approximate).
- ``closed_form``: eq. (19), the exact 3-DOF solution, rewritten with
  ``v T sinc(omega_r T / 2)`` so that it is continuous through omega_r = 0.
  It needs a horizontal optical axis: refused with a tilt or omega_t.

With no tilt and 3 inputs every model runs the pan-only code (the compiled
kernel for the global model).  With a tilt (theta_t != 0) or omega_t, the
camera has all six degrees of freedom: the global model moves the full camera
pose (compiled: pan_tilt_kernel, with gram_blocks) and the local model integrates the full point
interaction matrix (camera.point_interaction_matrix) with the camera screw of
Mounting.screw_jacobian.

All three return exact derivatives of the predicted features, depths and
base positions with respect to the free inputs U(0..m-1) that drive the
steps, Q(j) = U(free[j]) (see kinematics.Rollout; for a control horizon Nc,
free = hold_last(Np, Nc)).  The global model's derivatives cost O(Np m Nv).
"""

from dataclasses import dataclass, field

import numpy as np

from vpc_ros.core.camera import interaction_matrix, point_interaction_matrix
from vpc_ros.core.kinematics import Rollout, sinc, sinc_derivative

MODEL_NAMES = ('global', 'local', 'closed_form')


@dataclass
class Prediction:
    """Predicted trajectory over the horizon (rows are p = k+1 .. k+Np).

    features (Np, Nv, 2) px; depth (Np, Nv) m; base_xy (Np, 2) m and
    camera_pose (Np, 3) [x_c, y_c, theta_c] in the robot frame at k;
    d_features (Np, Nv, 2, m, n_u), d_depth (Np, Nv, m, n_u) and d_base_xy
    (Np, 2, m, n_u): derivatives with respect to the m free inputs U(i) (None
    when not requested); gram_blocks: (b_gen (m, n_g, n_u), w_gen (m, n_g, n_u),
    diag (m, n_u, n_u)), the Gram matrix d_features' W d_features, with d_features
    as a (Np Nv 2, n_u m) matrix and W the cost's weight of each step (predict's
    ``weights``) (px^2 per input unit squared), in semi-separable
    form, block (i, c), i < c, b_gen[i]' w_gen[c] (prediction_kernel._gram_blocks,
    n_g = 6, and pan_tilt_kernel, n_g = n_u + 1), when the model computes it with
    the derivatives (the global model), else None.
    """

    features: np.ndarray
    depth: np.ndarray
    base_xy: np.ndarray
    camera_pose: np.ndarray
    d_features: np.ndarray = None
    d_depth: np.ndarray = None
    d_base_xy: np.ndarray = None
    gram_blocks: tuple = None
    _feature_gram: np.ndarray = field(default=None, repr=False, compare=False)

    def feature_gram(self):
        """The Gram matrix (n_u m, n_u m) of gram_blocks, assembled once (None without them)."""
        if self.gram_blocks is None:
            return None
        if self._feature_gram is None:
            from vpc_ros.core.prediction_kernel import dense_gram      # the global model's: loaded
            self._feature_gram = dense_gram(*self.gram_blocks)
        return self._feature_gram


def split_joints(joints):
    """(theta_p, theta_t) (rad) from ``joints``: a float theta_p (no tilt) or a pair (theta_p, theta_t)."""
    values = np.asarray(joints, dtype=float).reshape(-1)
    if values.size == 1:
        return float(values[0]), 0.0
    if values.size == 2:
        return float(values[0]), float(values[1])
    raise ValueError(f'joints must be theta_p or (theta_p, theta_t); got {values.size} values')


class PredictionModel:
    """Common part: the base rollout (eq. 2) and the camera path."""

    name = None

    def __init__(self, mounting, intrinsics, delta_t):
        self.mounting = mounting
        self.f = float(intrinsics.focal_length)
        self.delta_t = float(delta_t)

    def _rollout(self, theta_p, q, derivatives, free):
        rollout = Rollout((0.0, 0.0, 0.0, theta_p), q, self.delta_t, derivatives, free)
        states = np.column_stack((rollout.xy, rollout.theta_r, rollout.theta_p))
        return rollout, self.mounting.camera_pose(states)

    def predict(self, features, depth, joints, q, derivatives=True, free=None, weights=None):
        """Predict over len(q) steps (see the module docstring for units and frames).

        joints: theta_p, or (theta_p, theta_t) (rad); q (Np, 3) or (Np, 4) with omega_t.
        Derivatives are with respect to the free inputs indexed by ``free`` (default: one per step).
        weights (Np,): the cost's weight of each step in gram_blocks (default: 1 each).
        Raises ValueError when the prediction is not finite: a landmark point predicted on the
        camera plane (z = 0), or the local model's Euler integration diverging.
        """
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] not in (3, 4):
            raise ValueError(f'inputs Q must be (Np, 3) or (Np, 4); got shape {q.shape}')
        theta_p, theta_t = split_joints(joints)
        free = np.arange(q.shape[0]) if free is None else np.asarray(free)
        weights = np.ones(q.shape[0]) if weights is None else np.ascontiguousarray(weights, dtype=float)
        if weights.shape != (q.shape[0],):
            raise ValueError(f'weights must be one per step ({q.shape[0]}); got shape {weights.shape}')
        args = (np.asarray(features, float), np.asarray(depth, float))
        if theta_t == 0.0 and q.shape[1] == 3:          # pan only: today's code
            out = self._predict(*args, theta_p, q, derivatives, free, weights)
        else:
            out = self._predict_tilt(*args, theta_p, theta_t, q, derivatives, free, weights)
        feats, z, xy, cam, d_feats, d_z, d_xy, blocks, finite = out
        if not finite:
            depths = z[np.isfinite(z)]
            nearest = f'{np.abs(depths).min():.3g} m' if depths.size else 'none finite'
            raise ValueError(f'{self.name} prediction is not finite over the {len(q)} steps (a landmark '
                             f'point on the camera plane or the integration diverging; least |depth| '
                             f'{nearest})')
        return Prediction(feats, z, xy, cam, d_feats, d_z, d_xy, blocks)

    def _predict(self, features, depth, theta_p, q, derivatives, free, weights):
        """The prediction's fields in Prediction's order, then whether they are all finite.

        The base rollout (kinematics.Rollout) and the model's own _features (no gram_blocks:
        ``weights`` unused).
        """
        rollout, cam = self._rollout(theta_p, q, derivatives, free)
        with np.errstate(all='ignore'):          # non-finite results are reported by predict
            feats, z, d_feats, d_z = self._features(features, depth, theta_p, q, rollout, cam,
                                                    derivatives, free)
        finite = bool(np.isfinite(feats).all() and np.isfinite(z).all()
                      and (d_feats is None or (np.isfinite(d_feats).all() and np.isfinite(d_z).all())))
        return (feats, z, rollout.xy, cam, d_feats, d_z, rollout.dxy_dq if derivatives else None, None,
                finite)

    def _predict_tilt(self, features, depth, theta_p, theta_t, q, derivatives, free, weights):
        """As _predict, with the tilt theta_t (rad) and q (Np, n_u): the model's _features_tilt."""
        rollout = Rollout((0.0, 0.0, 0.0, theta_p, theta_t), q, self.delta_t, derivatives, free)
        states = np.column_stack((rollout.xy, rollout.theta_r, rollout.theta_p))
        cam = self.mounting.camera_pose(states)
        with np.errstate(all='ignore'):          # non-finite results are reported by predict
            feats, z, d_feats, d_z = self._features_tilt(features, depth, theta_p, theta_t, q, rollout,
                                                         cam, derivatives, free)
        finite = bool(np.isfinite(feats).all() and np.isfinite(z).all()
                      and (d_feats is None or (np.isfinite(d_feats).all() and np.isfinite(d_z).all())))
        return (feats, z, rollout.xy, cam, d_feats, d_z, rollout.dxy_dq if derivatives else None, None,
                finite)

    def _features_tilt(self, features, depth, theta_p, theta_t, q, rollout, cam, derivatives, free):
        raise ValueError(f'the {self.name} prediction model (eq. 19) needs a horizontal optical axis: '
                         f'no tilt (theta_t = 0) and no omega_t input')

    def _project_metric(self, x, y, z, dy, dz):
        """Features and their derivatives from metric F_c coordinates.

        x (Nv,) is constant over the planar motion; y, z (Np, Nv); dy, dz
        (Np, Nv, m, 3) or None.
        """
        feats = np.stack((self.f * x / z, self.f * y / z), axis=-1)
        if dy is None:
            return feats, None
        shape = dz.shape
        dy, dz = dy.reshape(z.shape + (-1,)), dz.reshape(z.shape + (-1,))     # long inner axis
        inv_z = (1.0 / z)[..., None]
        d_x = -(feats[..., 0, None] * inv_z) * dz
        d_y = (self.f * inv_z) * dy - (feats[..., 1, None] * inv_z) * dz
        return feats, np.stack((d_x, d_y), axis=2).reshape(z.shape + (2,) + shape[2:])


class GlobalModel(PredictionModel):
    """Eq. (13): P_j(t2) = H_i/c(t2) H_c(t1)/c(t2)^-1 H_i/c(t1)^-1 P_j(t1)."""

    name = 'global'

    def __init__(self, mounting, intrinsics, delta_t):
        super().__init__(mounting, intrinsics, delta_t)
        # Numba, a heavy import (memory, start-up time), is loaded only by the processes that predict
        from vpc_ros.core.pan_tilt_kernel import pan_tilt_prediction
        from vpc_ros.core.prediction_kernel import b_matrices, global_prediction
        self._kernel = global_prediction
        self._b_matrices = b_matrices
        self._tilt_kernel = pan_tilt_prediction

    def _predict(self, features, depth, theta_p, q, derivatives, free, weights):
        # one compiled pass (prediction_kernel): the Rollout, the camera path and eq. (13) with the
        # planar chain rule, filling the Jacobians only where a free input drives the step
        m = self.mounting
        feats, z, xy, cam, d_feats, d_z, d_xy, beta, w_gen, diag, finite = self._kernel(
            np.ascontiguousarray(features), np.ascontiguousarray(depth), theta_p, np.ascontiguousarray(q),
            np.ascontiguousarray(free, dtype=np.int64), self.delta_t, self.f, float(m.delta_rp),
            float(m.c_x), float(m.c_y), bool(derivatives), weights)
        if not derivatives:
            return feats, z, xy, cam, None, None, None, None, finite
        return feats, z, xy, cam, d_feats, d_z, d_xy, (self._b_matrices(beta), w_gen, diag), finite

    def _predict_tilt(self, features, depth, theta_p, theta_t, q, derivatives, free, weights):
        # eq. (13) with the full camera pose (back-project at k, move O_c, turn F_c by theta_c and
        # theta_t, re-project): one compiled pass (pan_tilt_kernel), with the gram_blocks
        m = self.mounting
        feats, z, xy, cam, _, d_feats, d_z, d_xy, b_gen, w_gen, diag, finite = self._tilt_kernel(
            np.ascontiguousarray(features), np.ascontiguousarray(depth), theta_p, theta_t,
            np.ascontiguousarray(q), np.ascontiguousarray(free, dtype=np.int64), self.delta_t, self.f,
            float(m.delta_rp), float(m.c_x), float(m.c_y), float(m.height), bool(derivatives), weights)
        if not derivatives:
            return feats, z, xy, cam, None, None, None, None, finite
        return feats, z, xy, cam, d_feats, d_z, d_xy, (b_gen, w_gen, diag), finite


class ClosedFormModel(PredictionModel):
    """Eq. (19), exact for constant inputs over each sampling period.

    Per point, in metric F_c coordinates (y left, z forward; x is constant),
    with A = (omega_r + omega_p) T, b = omega_r T / 2, theta_p2 = theta_p +
    omega_p T and l = v T sinc(b):

        C2 = z + c_x + delta_rp cos(theta_p)
        C1 = y + c_y - delta_rp sin(theta_p)
        z2 = C2 cos A + C1 sin A - delta_rp cos(theta_p2) - c_x - l cos(theta_p2 + b)
        y2 = C1 cos A - C2 sin A + delta_rp sin(theta_p2) - c_y + l sin(theta_p2 + b)

    The paper's v/omega_r terms combine into the l terms exactly.
    """

    name = 'closed_form'

    def _features(self, features, depth, theta_p, q, rollout, cam, derivatives, free):
        m, t = self.mounting, self.delta_t
        n, nv = q.shape[0], features.shape[0]
        x = features[:, 0] * depth / self.f
        y = features[:, 1] * depth / self.f
        z = depth.copy()
        th_p = theta_p
        ys, zs = np.empty((n, nv)), np.empty((n, nv))
        if derivatives:
            n_free = int(free[-1]) + 1
            dy_cur = np.zeros((nv, n_free, 3))
            dz_cur = np.zeros((nv, n_free, 3))
            dthp_cur = np.zeros((n_free, 3))
            dys, dzs = np.empty((n, nv, n_free, 3)), np.empty((n, nv, n_free, 3))
        for k in range(n):
            v, w, wp = q[k]
            i = free[k]                             # the free input driving step k
            big_a = (w + wp) * t
            b = w * t / 2.0
            th_p2 = th_p + wp * t
            ell = v * t * sinc(b)
            ca, sa = np.cos(big_a), np.sin(big_a)
            c2 = z + m.c_x + m.delta_rp * np.cos(th_p)
            c1 = y + m.c_y - m.delta_rp * np.sin(th_p)
            sb, cb = np.sin(th_p2 + b), np.cos(th_p2 + b)
            z2 = c2 * ca + c1 * sa - m.delta_rp * np.cos(th_p2) - m.c_x - ell * cb
            y2 = c1 * ca - c2 * sa + m.delta_rp * np.sin(th_p2) - m.c_y + ell * sb
            if derivatives:
                # partials with respect to the state (y, z, theta_p)
                dz2_dthp2 = m.delta_rp * np.sin(th_p2) + ell * sb
                dy2_dthp2 = m.delta_rp * np.cos(th_p2) + ell * cb
                dz2_dthp = -m.delta_rp * np.sin(th_p + big_a) + dz2_dthp2
                dy2_dthp = -m.delta_rp * np.cos(th_p + big_a) + dy2_dthp2
                new_dz = ca * dz_cur + sa * dy_cur + dz2_dthp * dthp_cur[None]
                new_dy = -sa * dz_cur + ca * dy_cur + dy2_dthp * dthp_cur[None]
                # partials with respect to Q(k)
                dz2_da, dy2_da = -c2 * sa + c1 * ca, -c2 * ca - c1 * sa
                dell_db = v * t * sinc_derivative(b)
                dz2_db = -dell_db * cb + ell * sb
                dy2_db = dell_db * sb + ell * cb
                sk = t * sinc(b)
                new_dz[:, i, 0] += -sk * cb
                new_dy[:, i, 0] += sk * sb
                new_dz[:, i, 1] += dz2_da * t + dz2_db * t / 2.0
                new_dy[:, i, 1] += dy2_da * t + dy2_db * t / 2.0
                new_dz[:, i, 2] += dz2_da * t + dz2_dthp2 * t
                new_dy[:, i, 2] += dy2_da * t + dy2_dthp2 * t
                dz_cur, dy_cur = new_dz, new_dy
                dthp_cur = dthp_cur.copy()
                dthp_cur[i, 2] += t
                dys[k], dzs[k] = dy_cur, dz_cur
            y, z, th_p = y2, z2, th_p2
            ys[k], zs[k] = y, z
        if not derivatives:
            feats, _ = self._project_metric(x, ys, zs, None, None)
            return feats, zs, None, None
        feats, d = self._project_metric(x, ys, zs, dys, dzs)
        return feats, zs, d, dzs


class LocalModel(PredictionModel):
    """Eq. (15) with the corrected reduced interaction matrix, Euler-integrated.

    State per point: (X, Y, z) with S_dot = J_i(X, Y, z) J_r(theta_p) Q and
    z_dot = -V_zc - Omega_xc Y z / f.  ``substeps`` Euler steps per period.
    """

    name = 'local'

    def __init__(self, mounting, intrinsics, delta_t, substeps=10):
        super().__init__(mounting, intrinsics, delta_t)
        if int(substeps) < 1:
            raise ValueError('vpc.local_model_substeps must be >= 1')
        self.substeps = int(substeps)

    def _features(self, features, depth, theta_p, q, rollout, cam, derivatives, free):
        m, f = self.mounting, self.f
        n, nv = q.shape[0], features.shape[0]
        h = self.delta_t / self.substeps
        s = np.column_stack((features, depth))          # (Nv, 3): X, Y, z
        th_p = theta_p
        out = np.empty((n, nv, 3))
        if derivatives:
            n_free = int(free[-1]) + 1
            ds = np.zeros((nv, 3, n_free, 3))
            dthp = np.zeros((n_free, 3))
            d_out = np.empty((n, nv, 3, n_free, 3))
        for k in range(n):
            qk = q[k]
            i = free[k]                             # the free input driving step k
            for _ in range(self.substeps):
                jr = m.robot_jacobian(th_p)
                vy, vz, ox = jr @ qk
                big_x, big_y, z = s[:, 0], s[:, 1], s[:, 2]
                lm = interaction_matrix(s[:, :2], z, f)               # (Nv, 2, 3)
                rate = np.empty_like(s)
                rate[:, :2] = lm @ np.array([vy, vz, ox])
                rate[:, 2] = -vz - ox * big_y * z / f
                if derivatives:
                    a = np.zeros((nv, 3, 3))
                    a[:, 0, 0] = vz / z + big_y * ox / f
                    a[:, 0, 1] = big_x * ox / f
                    a[:, 0, 2] = -big_x * vz / z**2
                    a[:, 1, 1] = vz / z + 2.0 * big_y * ox / f
                    a[:, 1, 2] = (f * vy - big_y * vz) / z**2
                    a[:, 2, 1] = -ox * z / f
                    a[:, 2, 2] = -ox * big_y / f
                    g = np.concatenate((lm, np.zeros((nv, 1, 3))), axis=1)   # d rate / d Gamma
                    g[:, 2, 1] = -1.0
                    g[:, 2, 2] = -big_y * z / f
                    v, w = qk[0], qk[1]
                    dgam_dthp = np.array([-np.cos(th_p) * v - m.delta_rp * np.sin(th_p) * w,
                                          -np.sin(th_p) * v + m.delta_rp * np.cos(th_p) * w, 0.0])
                    b_q = g @ jr                                               # (Nv, 3, 3)
                    a_thp = g @ dgam_dthp                                      # (Nv, 3)
                    ds = ds + h * (np.einsum('nab,nbjc->najc', a, ds)
                                   + a_thp[:, :, None, None] * dthp[None, None])
                    ds[:, :, i, :] += h * b_q
                    dthp = dthp.copy()
                    dthp[i, 2] += h
                s = s + h * rate
                th_p = th_p + h * qk[2]
            out[k] = s
            if derivatives:
                d_out[k] = ds
        if not derivatives:
            return out[..., :2], out[..., 2], None, None
        return out[..., :2], out[..., 2], d_out[:, :, :2], d_out[:, :, 2]


    def _features_tilt(self, features, depth, theta_p, theta_t, q, rollout, cam, derivatives, free):
        """Eq. (15) with the full point interaction matrix, Euler-integrated as _features.

        Per point (X, Y, z): S_dot = L(X, Y, z) Gamma, z_dot = -Vz - Wx Y z / f + Wy X z / f,
        Gamma = Mounting.screw_jacobian(theta_p, theta_t) Q the 6-DOF screw in F_c; theta_p and
        theta_t advance with omega_p and omega_t.  Derivatives of the Euler scheme itself.
        """
        mo, f = self.mounting, self.f
        n, n_u = q.shape
        nv = features.shape[0]
        h = self.delta_t / self.substeps
        s = np.column_stack((features, depth))          # (Nv, 3): X, Y, z
        th_p, th_t = theta_p, theta_t
        out = np.empty((n, nv, 3))
        if derivatives:
            n_free = int(free[-1]) + 1
            ds = np.zeros((nv, 3, n_free, n_u))
            dthp = np.zeros((n_free, n_u))
            dtht = np.zeros((n_free, n_u))
            d_out = np.empty((n, nv, 3, n_free, n_u))
        for k in range(n):
            qk = q[k]
            i = free[k]                             # the free input driving step k
            for _ in range(self.substeps):
                screw = mo.screw_jacobian(th_p, th_t, n_u)
                gam = screw @ qk
                vx, vy, vz, wx, wy, wz = gam
                big_x, big_y, z = s[:, 0], s[:, 1], s[:, 2]
                g = np.zeros((nv, 3, 6))                                       # d rate / d Gamma
                g[:, :2] = point_interaction_matrix(s[:, :2], z, f)
                g[:, 2, 2] = -1.0
                g[:, 2, 3] = -big_y * z / f
                g[:, 2, 4] = big_x * z / f
                rate = g @ gam
                if derivatives:
                    a = np.empty((nv, 3, 3))                                   # d rate / d (X, Y, z)
                    a[:, 0, 0] = vz / z + big_y * wx / f - 2.0 * big_x * wy / f
                    a[:, 0, 1] = big_x * wx / f + wz
                    a[:, 0, 2] = (f * vx - big_x * vz) / z**2
                    a[:, 1, 0] = -big_y * wy / f - wz
                    a[:, 1, 1] = vz / z + 2.0 * big_y * wx / f - big_x * wy / f
                    a[:, 1, 2] = (f * vy - big_y * vz) / z**2
                    a[:, 2, 0] = wy * z / f
                    a[:, 2, 1] = -wx * z / f
                    a[:, 2, 2] = (big_x * wy - big_y * wx) / f
                    d_p, d_t = mo.screw_jacobian_derivatives(th_p, th_t, n_u)
                    a_thp, a_tht = g @ (d_p @ qk), g @ (d_t @ qk)             # (Nv, 3)
                    ds = ds + h * (np.einsum('nab,nbjc->najc', a, ds)
                                   + a_thp[:, :, None, None] * dthp[None, None]
                                   + a_tht[:, :, None, None] * dtht[None, None])
                    ds[:, :, i, :] += h * (g @ screw)
                    dthp = dthp.copy()
                    dthp[i, 2] += h
                    if n_u == 4:
                        dtht = dtht.copy()
                        dtht[i, 3] += h
                s = s + h * rate
                th_p = th_p + h * qk[2]
                if n_u == 4:
                    th_t = th_t + h * qk[3]
            out[k] = s
            if derivatives:
                d_out[k] = ds
        if not derivatives:
            return out[..., :2], out[..., 2], None, None
        return out[..., :2], out[..., 2], d_out[:, :, :2], d_out[:, :, 2]


def make_model(name, mounting, intrinsics, delta_t, substeps=10):
    """Build the prediction model named by ``vpc.prediction_model``."""
    if name == 'global':
        return GlobalModel(mounting, intrinsics, delta_t)
    if name == 'closed_form':
        return ClosedFormModel(mounting, intrinsics, delta_t)
    if name == 'local':
        return LocalModel(mounting, intrinsics, delta_t, substeps)
    raise ValueError(f"vpc.prediction_model must be one of {', '.join(MODEL_NAMES)}; got {name!r}")
