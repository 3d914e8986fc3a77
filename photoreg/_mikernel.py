"""Compiled kernel of the direct refinement (numba): mutual information for many rotations at once.

The exhaustive rotation search of :func:`photoreg.refine.refine_direct` scores a grid of a few
thousand rotations of the camera with one fixed point set. In NumPy each score builds a dozen
temporary arrays of the point count; here one pass per rotation projects the points (OpenCV
distortion), fades them at the image border, samples the photo bilinearly and accumulates the joint
histogram with the cubic B-spline window. Rotations run in parallel; the values equal
``_mi(a_bin, _sample(M, uv), bins, w=_border_weights(uv))`` of :mod:`photoreg.refine` to float
rounding (tested).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ._zkernel import _LOCK


@njit(cache=True, nogil=True)
def _mi_of_hist(hist, bins, nbp, wsum):
    if wsum <= 0:
        return 0.0
    pa = np.zeros(bins)
    pb = np.zeros(nbp)
    h_ab = 0.0
    for i in range(bins):
        for j in range(nbp):
            p = hist[i * nbp + j] / wsum
            if p > 0:
                h_ab -= p * math.log(p)
                pa[i] += p
                pb[j] += p
    h_a = 0.0
    for i in range(bins):
        if pa[i] > 0:
            h_a -= pa[i] * math.log(pa[i])
    h_b = 0.0
    for j in range(nbp):
        if pb[j] > 0:
            h_b -= pb[j] * math.log(pb[j])
    return h_a + h_b - h_ab


@njit(cache=True, parallel=True, nogil=True)
def _mi_rotations(Xc0, Rs, fx, fy, cx, cy, dist, a_bin, M, bins, ramp, out):
    n = Xc0.shape[0]
    h, w = M.shape
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    nbp = bins + 4
    umax = w - 1.000001
    vmax = h - 1.000001
    for g in prange(Rs.shape[0]):
        R = Rs[g]
        hist = np.zeros(bins * nbp)
        wsum = 0.0
        for p in range(n):
            x0, y0, z0 = Xc0[p, 0], Xc0[p, 1], Xc0[p, 2]
            X = R[0, 0] * x0 + R[0, 1] * y0 + R[0, 2] * z0
            Y = R[1, 0] * x0 + R[1, 1] * y0 + R[1, 2] * z0
            Z = max(R[2, 0] * x0 + R[2, 1] * y0 + R[2, 2] * z0, 1e-9)
            xn = X / Z
            yn = Y / Z
            r2 = xn * xn + yn * yn
            s = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = xn * s + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
            yd = yn * s + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
            u = fx * xd + cx
            v = fy * yd + cy
            # border fade (as refine._border_weights)
            ru = min(max(u / ramp, 0.0), 1.0) * min(max((w - 1.0 - u) / ramp, 0.0), 1.0)
            rv = min(max(v / ramp, 0.0), 1.0) * min(max((h - 1.0 - v) / ramp, 0.0), 1.0)
            bw = ru * rv
            if not bw > 0:
                continue
            # bilinear sample (as refine._sample: float32 interpolation)
            uc = min(max(u, 0.0), umax)
            vc = min(max(v, 0.0), vmax)
            iu = int(uc)
            iv = int(vc)
            fu = np.float32(uc - iu)
            fv = np.float32(vc - iv)
            a00 = M[iv, iu]
            top = a00 + (M[iv, iu + 1] - a00) * fu
            a10 = M[iv + 1, iu]
            bot = a10 + (M[iv + 1, iu + 1] - a10) * fu
            b = np.float64(top + (bot - top) * fv)
            # cubic B-spline Parzen window on the photo axis (as refine._mi)
            t = min(max(b, 0.0), 1.0) * (bins - 1)
            i0 = math.floor(t)
            fr = t - i0
            f2 = fr * fr
            f3 = f2 * fr
            gg = 1.0 - fr
            base = a_bin[p] * nbp + int(i0) + 1
            hist[base] += bw * (gg * gg * gg / 6.0)
            hist[base + 1] += bw * ((3 * f3 - 6 * f2 + 4) / 6.0)
            hist[base + 2] += bw * ((-3 * f3 + 3 * f2 + 3 * fr + 1) / 6.0)
            hist[base + 3] += bw * (f3 / 6.0)
            wsum += bw
        out[g] = _mi_of_hist(hist, bins, nbp, wsum)


def mi_rotations(Xc0: np.ndarray, Rs: np.ndarray, camera, a_bin: np.ndarray, M: np.ndarray, bins: int,
                 ramp: float) -> np.ndarray:
    """MI (nats) of each rotation ``Rs[g]`` (G, 3, 3) applied to the camera-frame points ``Xc0`` (N, 3).

    ``camera``: intrinsics and distortion of the level; ``a_bin`` (N,) the points' intensity bins;
    ``M`` (H, W) float32 the photo's MI channel in [0, 1]; ``ramp``: the border fade (px).
    """
    out = np.empty(len(Rs))
    with _LOCK:
        _mi_rotations(np.ascontiguousarray(Xc0, np.float64), np.ascontiguousarray(Rs, np.float64),
                      float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
                      np.ascontiguousarray(camera.dist, np.float64), np.ascontiguousarray(a_bin, np.int64),
                      np.ascontiguousarray(M, np.float32), int(bins), float(ramp), out)
    return out
