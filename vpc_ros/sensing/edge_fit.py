"""A square's corners refined by straight lines fitted to its four edges, compiled with Numba.

marker_detect.refine_corners_by_edges is the interface (its docstring gives the method);
this module is its loop over passes, sides, samples and offsets, without numpy
temporaries: some 4000 bilinear samples of the image per call, in about 0.1 ms where the
same in numpy took several (about 50 small array operations per side and pass).  Pixels
[u, v] (px, u right, v down, pixel centres at integers).  Compiled once per machine and
then loaded from Numba's cache, like the prediction kernels.
"""

import math

import numba
import numpy as np

_JIT = dict(cache=True, nogil=True, error_model='numpy')


@numba.njit(**_JIT)
def _sample(img, u, v):
    """Bilinear interpolation of img (H, W) at (u, v), the border replicated."""
    h, w = img.shape
    u0, v0 = math.floor(u), math.floor(v)
    fu, fv = u - u0, v - v0
    a = min(max(int(u0), 0), w - 1)
    b = min(max(int(u0) + 1, 0), w - 1)
    c = min(max(int(v0), 0), h - 1)
    d = min(max(int(v0) + 1, 0), h - 1)
    top = img[c, a] * (1.0 - fu) + img[c, b] * fu
    bottom = img[d, a] * (1.0 - fu) + img[d, b] * fu
    return top * (1.0 - fv) + bottom * fv


@numba.njit(**_JIT)
def refine_edges(img, pixels, bits, samples, iterations, min_bit):
    """Corners (4, 2) [u, v] px of ``pixels`` after ``iterations`` passes of the edge fit.

    img: mono8 (H, W); returns ``pixels`` unchanged when two adjacent fitted sides are parallel
    (see marker_detect.refine_corners_by_edges for the method and the arguments).
    """
    p = pixels.copy()
    lines = np.empty((4, 4))                     # per side: a point on it and its unit direction
    points = np.empty((samples, 2))
    for _ in range(iterations):
        cu = (p[0, 0] + p[1, 0] + p[2, 0] + p[3, 0]) / 4.0
        cv = (p[0, 1] + p[1, 1] + p[2, 1] + p[3, 1]) / 4.0
        for j in range(4):
            au, av = p[j, 0], p[j, 1]
            du, dv = p[(j + 1) % 4, 0] - au, p[(j + 1) % 4, 1] - av
            length = math.hypot(du, dv)
            tu, tv = du / length, dv / length
            nu, nv = tv, -tu
            if nu * (au + du / 2.0 - cu) + nv * (av + dv / 2.0 - cv) < 0.0:
                nu, nv = -nu, -nv                # outward normal
            lines[j, 0], lines[j, 1], lines[j, 2], lines[j, 3] = au, av, tu, tv
            if length < min_bit * bits:
                continue
            half = 0.45 * length / bits          # px: under half a bit either side of the edge
            count = max(int(math.ceil(2.0 * half / 0.25)), 5)
            spacing = 2.0 * half / (count - 1)
            good = 0
            for s in range(samples):
                along = 0.15 + 0.7 * s / (samples - 1)
                bu, bv = au + along * du, av + along * dv
                weight, moment = 0.0, 0.0
                previous = _sample(img, bu - half * nu, bv - half * nv)
                for k in range(1, count):
                    offset = -half + k * spacing
                    value = _sample(img, bu + offset * nu, bv + offset * nv)
                    rise = value - previous       # dark inside to bright outside
                    if rise > 0.0:
                        weight += rise
                        moment += rise * (offset - 0.5 * spacing)
                    previous = value
                if weight > 1e-3:
                    points[good, 0] = bu + moment / weight * nu
                    points[good, 1] = bv + moment / weight * nv
                    good += 1
            if good < 3:
                continue
            mu, mv = 0.0, 0.0
            for g in range(good):
                mu += points[g, 0]
                mv += points[g, 1]
            mu, mv = mu / good, mv / good
            suu, suv, svv = 0.0, 0.0, 0.0
            for g in range(good):
                eu, ev = points[g, 0] - mu, points[g, 1] - mv
                suu += eu * eu
                suv += eu * ev
                svv += ev * ev
            angle = 0.5 * math.atan2(2.0 * suv, suu - svv)   # the total least-squares direction
            lines[j, 0], lines[j, 1], lines[j, 2], lines[j, 3] = mu, mv, math.cos(angle), math.sin(angle)
        new = np.empty((4, 2))
        for j in range(4):
            i = (j + 3) % 4                      # corner j joins side j - 1 and side j
            d1u, d1v, d2u, d2v = lines[i, 2], lines[i, 3], lines[j, 2], lines[j, 3]
            det = -d1u * d2v + d2u * d1v
            if abs(det) < 1e-9:
                return pixels.copy()
            ru, rv = lines[j, 0] - lines[i, 0], lines[j, 1] - lines[i, 1]
            s1 = (-ru * d2v + d2u * rv) / det
            new[j, 0] = lines[i, 0] + s1 * d1u
            new[j, 1] = lines[i, 1] + s1 * d1v
        p = new
    return p
