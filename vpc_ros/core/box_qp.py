"""The SQP sub-problem with the input bounds alone, solved exactly in O(Nc), compiled with Numba.

    min_d  g'd + 1/2 d'(s G + lambda I)d   s.t.  lo <= d <= hi   (lo <= 0 <= hi)

G is the global model's Gram matrix J'J of the feature Jacobian (s = 2/Np: the
Gauss-Newton Hessian), semi-separable in n_u x n_u blocks, one per free input
(n_u = 3 without, 4 with omega_t): block (i, c), i < c, is B_i' W_c with B_i, W_c
(n_g, n_u), and D_c on the diagonal (prediction_kernel._gram_blocks, n_g = 6;
pan_tilt_kernel, n_g = 4 or 5).  Its block Cholesky factor is then semi-separable
too, L_ci = W_c' Z_i (c > i), with

    L_ii L_ii' = D_i - W_i' S_i W_i,   Z_i = (B_i - S_i W_i) L_ii^-T,   S_i+1 = S_i + Z_i Z_i'

(S_0 = 0, n_g x n_g), so factorising and solving cost O(m) for m free inputs instead
of O(m^3) for a dense Cholesky factorisation (solve with L by running sums of
Z_i y_i forward and W_c x_c backward).  An input component held at a bound
drops out by zeroing its column in B_i and W_i and its row and column in D_i
(then 1 on the diagonal, 0 on the right-hand side).  Each Newton step is refined
once against the exact product (REFINEMENTS).

The bounds are met by a primal active-set method (Nocedal and Wright, Numerical
Optimization, 2nd ed., algorithm 16.3): from d = 0, a Newton step to the
minimiser over the components not held, cut at the first bound it crosses,
which then holds that component; at the minimiser of the held face, the held
component whose multiplier has the wrong sign (the Lagrangian pushes it into
the box) is freed; until none has.  s G + lambda I is positive definite, so the
result is the sub-problem's unique solution.  solver._qp checks the other
constraint rows afterwards and calls DAQP only when one of them binds.

Compiled once per machine and then loaded from Numba's cache, like
prediction_kernel, at import (the solver imports this module on its first use).
"""

import math

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model='numpy')
FREE, AT_LOWER, AT_UPPER, FIXED = 0, -1, 1, 2      # a component's place in the active set
# iterative refinement of each Newton step against the exact product: the semi-separable
# factorisation is not backward stable, and on the ill-conditioned Gauss-Newton Hessians of
# long horizons a solve alone misses DAQP's solution (test_box_qp, to 1e-8 relative)
REFINEMENTS = 1


@numba.njit(**_JIT)
def _cholesky(a, out):
    """Lower triangular out (n_u, n_u) with out out' = a (LinAlgError unless positive definite)."""
    n = a.shape[0]
    out[:] = 0.0
    for j in range(n):
        acc = a[j, j]
        for k in range(j):
            acc -= out[j, k] * out[j, k]
        if not acc > 0.0:
            raise np.linalg.LinAlgError('the QP Hessian is not positive definite')
        out[j, j] = math.sqrt(acc)
        for i in range(j + 1, n):
            acc = a[i, j]
            for k in range(j):
                acc -= out[i, k] * out[j, k]
            out[i, j] = acc / out[j, j]


@numba.njit(**_JIT)
def _forward(low, b, out):
    """out = low^-1 b for lower triangular low (n_u, n_u)."""
    for i in range(low.shape[0]):
        acc = b[i]
        for k in range(i):
            acc -= low[i, k] * out[k]
        out[i] = acc / low[i, i]


@numba.njit(**_JIT)
def _backward(low, b, out):
    """out = low^-T b for lower triangular low (n_u, n_u)."""
    n = low.shape[0]
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, n):
            acc -= low[k, i] * out[k]
        out[i] = acc / low[i, i]


@numba.njit(**_JIT)
def _factorise(b, w, diag, damping, held, low, z, w_held):
    """The semi-separable Cholesky factor (low (m, n_u, n_u), z (m, n_g, n_u)) of s G + lambda I.

    Without the ``held`` (m, n_u) components; w_held: W with their columns zeroed (for _solve).
    """
    m, n_g, n_u = b.shape
    s = np.zeros((n_g, n_g))
    a = np.empty((n_u, n_u))
    sw = np.empty((n_g, n_u))
    e = np.empty(n_u)
    for i in range(m):
        for r in range(n_g):
            for k in range(n_u):
                w_held[i, r, k] = 0.0 if held[i, k] else w[i, r, k]
        for r in range(n_g):                # S_i W_i
            for k in range(n_u):
                acc = 0.0
                for q in range(n_g):
                    acc += s[r, q] * w_held[i, q, k]
                sw[r, k] = acc
        for j in range(n_u):                # D_i + lambda I - W_i' S_i W_i
            for k in range(n_u):
                if held[i, j] or held[i, k]:
                    a[j, k] = 1.0 if j == k else 0.0
                    continue
                acc = diag[i, j, k] + (damping if j == k else 0.0)
                for r in range(n_g):
                    acc -= w_held[i, r, j] * sw[r, k]
                a[j, k] = acc
        _cholesky(a, low[i])
        for r in range(n_g):                # row r of Z_i: L_ii Z_i[r]' = (B_i - S_i W_i)[r]'
            for k in range(n_u):
                e[k] = (0.0 if held[i, k] else b[i, r, k]) - sw[r, k]
            _forward(low[i], e, z[i, r])
        for r in range(n_g):
            for q in range(r + 1):
                add = 0.0
                for k in range(n_u):
                    add += z[i, r, k] * z[i, q, k]
                s[r, q] += add
                if q != r:
                    s[q, r] += add


@numba.njit(**_JIT)
def _add_product(t, gen, v):
    """t (n_g,) += gen v for one input's generator gen (n_g, n_u) and v (n_u,)."""
    for r in range(gen.shape[0]):
        acc = 0.0
        for k in range(gen.shape[1]):
            acc += gen[r, k] * v[k]
        t[r] += acc


@numba.njit(**_JIT)
def _transpose_product(gen, t, k):
    """(gen' t)[k] for one input's generator gen (n_g, n_u) and t (n_g,)."""
    acc = 0.0
    for r in range(gen.shape[0]):
        acc += gen[r, k] * t[r]
    return acc


@numba.njit(**_JIT)
def _solve(low, z, w_held, rhs):
    """x (m, n_u) with L L' x = rhs (m, n_u) for the factor of _factorise."""
    m, n_g, n_u = z.shape
    y = np.empty((m, n_u))
    x = np.empty((m, n_u))
    t = np.zeros(n_g)
    v = np.empty(n_u)
    for c in range(m):                      # L y = rhs: y_c = L_cc^-1 (rhs_c - W_c' sum_i<c Z_i y_i)
        for k in range(n_u):
            v[k] = rhs[c, k] - _transpose_product(w_held[c], t, k)
        _forward(low[c], v, y[c])
        _add_product(t, z[c], y[c])
    t[:] = 0.0
    for i in range(m - 1, -1, -1):          # L' x = y: x_i = L_ii^-T (y_i - Z_i' sum_c>i W_c x_c)
        for k in range(n_u):
            v[k] = y[i, k] - _transpose_product(z[i], t, k)
        _backward(low[i], v, x[i])
        _add_product(t, w_held[i], x[i])
    return x


@numba.njit(**_JIT)
def _hessian_times(b, w, diag, damping, x):
    """(s G + lambda I) x for x (m, n_u)."""
    m, n_g, n_u = b.shape
    out = np.empty((m, n_u))
    t = np.zeros(n_g)
    for c in range(m):                      # D_c x_c + W_c' sum_i<c B_i x_i
        for k in range(n_u):
            acc = damping * x[c, k] + _transpose_product(w[c], t, k)
            for j in range(n_u):
                acc += diag[c, k, j] * x[c, j]
            out[c, k] = acc
        _add_product(t, b[c], x[c])
    t[:] = 0.0
    for c in range(m - 1, -1, -1):          # + B_c' sum_i>c W_i x_i
        for k in range(n_u):
            out[c, k] += _transpose_product(b[c], t, k)
        _add_product(t, w[c], x[c])
    return out


@numba.njit('Tuple((f8[::1], b1, f8))(f8[:, :, ::1], f8[:, :, ::1], f8[:, :, ::1], f8, f8, f8[::1], '
            'f8[::1], f8[::1], b1[::1], f8, i8)', **_JIT)
def box_qp(b_gen, w_gen, diag, scale, damping, grad, lo, hi, free, tol, max_changes):
    """(d, solved, d'(scale G)d): the minimiser of g'd + 1/2 d'(scale G + damping I)d over lo <= d <= hi.

    G in semi-separable form: b_gen and w_gen (m, n_g, n_u), diag (m, n_u, n_u) (the global
    model's gram_blocks, n_u inputs per free input); damping > 0; lo <= 0 <= hi (m n_u,).
    ``free`` False: the component starts held at its bound (lo or hi is 0 there).  A
    multiplier counts as of the wrong sign beyond ``tol``.  solved False when
    ``max_changes`` changes of the held set did not reach the solution.
    """
    m, n_g, n_u = b_gen.shape
    b = b_gen
    w = scale * w_gen
    diag = scale * diag
    d = np.zeros((m, n_u))
    lo2, hi2 = lo.reshape(m, n_u), hi.reshape(m, n_u)
    state = np.zeros((m, n_u), np.int8)
    for c in range(m):
        for k in range(n_u):
            if lo2[c, k] >= 0.0 and hi2[c, k] <= 0.0:
                state[c, k] = FIXED
            elif not free[n_u * c + k]:
                state[c, k] = AT_UPPER if hi2[c, k] <= 0.0 else AT_LOWER
    g = grad.reshape(m, n_u)
    low = np.empty((m, n_u, n_u))
    z = np.empty((m, n_g, n_u))
    w_held = np.empty((m, n_g, n_u))
    slope = g.copy()                        # of the objective at d (0 so far)
    for _ in range(max_changes + 1):
        held = state != FREE
        if not held.all():
            # Newton step to the minimiser over the components not held, the rest where they are
            _factorise(b, w, diag, damping, held, low, z, w_held)
            rhs = np.where(held, 0.0, -slope)
            step = _solve(low, z, w_held, rhs)
            for _ in range(REFINEMENTS):
                residual = rhs - _hessian_times(b, w, diag, damping, step)
                step += _solve(low, z, w_held, np.where(held, 0.0, residual))
            # the longest fraction of it inside the box, and the bound that stops it
            alpha, block_c, block_k, side = 1.0, -1, -1, FREE
            for c in range(m):
                for k in range(n_u):
                    s = step[c, k]
                    if held[c, k] or s == 0.0:
                        continue
                    if s > 0.0 and d[c, k] + s > hi2[c, k]:
                        a = (hi2[c, k] - d[c, k]) / s
                        if a < alpha:
                            alpha, block_c, block_k, side = a, c, k, AT_UPPER
                    elif s < 0.0 and d[c, k] + s < lo2[c, k]:
                        a = (lo2[c, k] - d[c, k]) / s
                        if a < alpha:
                            alpha, block_c, block_k, side = a, c, k, AT_LOWER
            d += alpha * np.where(held, 0.0, step)
            if block_c >= 0:
                state[block_c, block_k] = side
                d[block_c, block_k] = hi2[block_c, block_k] if side == AT_UPPER else lo2[block_c, block_k]
            slope = _hessian_times(b, w, diag, damping, d) + g
            if block_c >= 0:
                continue
        # the minimiser of this face: the held component whose multiplier pushes it into the box
        # most is freed
        worst, release_c, release_k = tol, -1, -1
        for c in range(m):
            for k in range(n_u):
                if state[c, k] == AT_UPPER and slope[c, k] > worst:
                    worst, release_c, release_k = slope[c, k], c, k
                elif state[c, k] == AT_LOWER and -slope[c, k] > worst:
                    worst, release_c, release_k = -slope[c, k], c, k
        if release_c < 0:
            return d.reshape(-1), True, float(np.sum(d * (slope - g)) - damping * np.sum(d * d))
        state[release_c, release_k] = FREE
    return d.reshape(-1), False, 0.0
