"""Compiled kernels of the direct refinement (numba), each equal to the NumPy model in :mod:`photoreg.refine`.

* :func:`search_scores`: the exhaustive rotation search scores a grid of a few thousand rotations with
  one fixed point set, one parallel pass per rotation (projection with OpenCV distortion, border fade,
  bilinear sample, MI histogram with the cubic B-spline window, edge term with outline offsets). In
  NumPy each score built a dozen temporary arrays of the point count.
* :func:`points_eval`: one evaluation's per-point pass (projection, Jacobian, samples of all channels,
  border fade and its derivative): ``_Pose.project``, ``_sample`` and ``_border_weights``.
* :func:`mi_term`: the MI histogram, then the analytic gradient added into ∇S (``_mi`` and the chain rule
  of ``_Objective.evaluate``).

The values agree with the NumPy model to float rounding (tests in ``tests/test_refine.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from ._zkernel import _LOCK


@njit(cache=True, nogil=True)
def _mi_of_hist(hist, bins, nbp, wsum, pmi):
    """MI (nats) and joint entropy of the weighted joint histogram; fills ``pmi`` (if not empty) with the
    pointwise MI of each cell (0 where empty), as refine._mi."""
    if wsum <= 0:
        return 0.0, 0.0
    pa = np.zeros(bins)
    pb = np.zeros(nbp)
    for i in range(bins):
        for j in range(nbp):
            pij = hist[i * nbp + j] / wsum
            pa[i] += pij
            pb[j] += pij
    h_ab = 0.0
    for i in range(bins):
        for j in range(nbp):
            pij = hist[i * nbp + j] / wsum
            if pij > 0:
                lp = math.log(pij)
                h_ab -= pij * lp
                if pmi.shape[0]:
                    pmi[i * nbp + j] = lp - math.log(pb[j]) - math.log(pa[i])
    h_a = 0.0
    for i in range(bins):
        if pa[i] > 0:
            h_a -= pa[i] * math.log(pa[i])
    h_b = 0.0
    for j in range(nbp):
        if pb[j] > 0:
            h_b -= pb[j] * math.log(pb[j])
    return h_a + h_b - h_ab, h_ab


@njit(cache=True, nogil=True, inline="always")
def _window(b, bins):
    """Cubic B-spline Parzen window of a photo value ``b`` (as refine._mi): the first of its 4 histogram
    columns (padded axis), the 4 weights and their derivatives with respect to the bin position."""
    t = min(max(b, 0.0), 1.0) * (bins - 1)
    i0 = math.floor(t)
    fr = t - i0
    f2 = fr * fr
    f3 = f2 * fr
    gg = 1.0 - fr
    return (int(i0) + 1, gg * gg * gg / 6.0, (3 * f3 - 6 * f2 + 4) / 6.0, (-3 * f3 + 3 * f2 + 3 * fr + 1) / 6.0,
            f3 / 6.0, -0.5 * gg * gg, 1.5 * f2 - 2 * fr, -1.5 * f2 + fr + 0.5, 0.5 * f2)


@njit(cache=True, nogil=True, inline="always")
def _vote(hist, row, b, bins, nbp, wt):
    """Adds the Parzen window of photo value ``b``, weight ``wt``, to row ``row`` (intensity bin) of ``hist``."""
    c0, w0, w1, w2, w3, _, _, _, _ = _window(b, bins)
    base = row * nbp + c0
    hist[base] += wt * w0
    hist[base + 1] += wt * w1
    hist[base + 2] += wt * w2
    hist[base + 3] += wt * w3


@njit(cache=True, nogil=True, inline="always")
def _distort(xn, yn, k1, k2, p1, p2, k3):
    """OpenCV's radial-tangential model (as Camera.project): (r², radial factor, distorted x, y)."""
    r2 = xn * xn + yn * yn
    s = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * s + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * s + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return r2, s, xd, yd


@njit(cache=True, nogil=True, inline="always")
def _project_rotated(R, x0, y0, z0, fx, fy, cx, cy, k1, k2, p1, p2, k3):
    X = R[0, 0] * x0 + R[0, 1] * y0 + R[0, 2] * z0
    Y = R[1, 0] * x0 + R[1, 1] * y0 + R[1, 2] * z0
    Z = max(R[2, 0] * x0 + R[2, 1] * y0 + R[2, 2] * z0, 1e-9)
    _, _, xd, yd = _distort(X / Z, Y / Z, k1, k2, p1, p2, k3)
    return fx * xd + cx, fy * yd + cy


@njit(cache=True, nogil=True, inline="always")
def _fade(u, v, w, h, ramp):
    ru = min(max(u / ramp, 0.0), 1.0) * min(max((w - 1.0 - u) / ramp, 0.0), 1.0)
    rv = min(max(v / ramp, 0.0), 1.0) * min(max((h - 1.0 - v) / ramp, 0.0), 1.0)
    return ru * rv


@njit(cache=True, nogil=True, inline="always")
def _cell(u, v, umax, vmax):
    """The interpolation cell of (u, v) clamped to the image (as refine._sample): corner and float32 fractions."""
    uc = min(max(u, 0.0), umax)
    vc = min(max(v, 0.0), vmax)
    iu = int(uc)
    iv = int(vc)
    return iu, iv, np.float32(uc - iu), np.float32(vc - iv)


@njit(cache=True, nogil=True, inline="always")
def _bilinear(img, u, v, umax, vmax):
    iu, iv, fu, fv = _cell(u, v, umax, vmax)
    a00 = img[iv, iu]
    top = a00 + (img[iv, iu + 1] - a00) * fu
    a10 = img[iv + 1, iu]
    bot = a10 + (img[iv + 1, iu + 1] - a10) * fu
    return np.float64(top + (bot - top) * fv)


@njit(cache=True, parallel=True, nogil=True)
def _search_scores(Xc0, Rs, fx, fy, cx, cy, dist, a_bin, M, bins, ramp, Xe0, ew, eoff, E, w_mi, w_edge, out):
    n = Xc0.shape[0]
    ne = Xe0.shape[0]
    h, w = M.shape
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    nbp = bins + 4
    umax = w - 1.000001
    vmax = h - 1.000001
    no_pmi = np.zeros(0)
    for g in prange(Rs.shape[0]):
        R = Rs[g]
        hist = np.zeros(bins * nbp)
        wsum = 0.0
        for p in range(n):
            u, v = _project_rotated(R, Xc0[p, 0], Xc0[p, 1], Xc0[p, 2], fx, fy, cx, cy, k1, k2, p1, p2, k3)
            bw = _fade(u, v, w, h, ramp)  # as refine._border_weights
            if not bw > 0:
                continue
            b = _bilinear(M, u, v, umax, vmax)  # as refine._sample (float32 interpolation)
            _vote(hist, a_bin[p], b, bins, nbp, bw)
            wsum += bw
        score = w_mi * _mi_of_hist(hist, bins, nbp, wsum, no_pmi)[0] if w_mi != 0 else 0.0
        # edge term: the weighted mean of the edge map at the edge points (their outline offsets added)
        vs = 0.0
        ve = 0.0
        for p in range(ne):
            u, v = _project_rotated(R, Xe0[p, 0], Xe0[p, 1], Xe0[p, 2], fx, fy, cx, cy, k1, k2, p1, p2, k3)
            u += eoff[p, 0]
            v += eoff[p, 1]
            wt = ew[p] * _fade(u, v, w, h, ramp)
            vs += wt
            ve += wt * _bilinear(E, u, v, umax, vmax)
        if w_edge != 0 and vs > 0:
            score += w_edge * ve / vs
        out[g] = score


def search_scores(Rs: np.ndarray, camera, stack: np.ndarray, *, ramp: float, bins: int = 2, Xc_mi=None,
                  a_bin=None, w_mi: float = 0.0, Xc_edge=None, edge_w=None, edge_off=None,
                  w_edge: float = 0.0) -> np.ndarray:
    """The objective's value ``w_mi · MI + w_edge · edge`` for each rotation ``Rs[g]`` (G, 3, 3) of the camera.

    ``Xc_mi`` (N, 3): the MI points in the camera frame, ``a_bin`` (N,) their intensity bins; ``Xc_edge``
    (M, 3) the edge points, ``edge_w`` (M,) their weights (summing to 1), ``edge_off`` (M, 2) their outline
    offsets (px); ``camera``: the level's intrinsics and distortion; ``stack``: the level's channels
    (MI image 0, edge map 3); ``ramp``: the border fade (px). Equal to ``_Objective.value`` of
    :mod:`photoreg.refine` (its MI and edge terms) to float rounding.
    """
    e3 = np.zeros((0, 3))
    Xc_mi = e3 if Xc_mi is None else Xc_mi
    Xc_edge = e3 if Xc_edge is None else Xc_edge
    a_bin = np.zeros(len(Xc_mi), np.int64) if a_bin is None else a_bin
    edge_w = np.zeros(len(Xc_edge)) if edge_w is None else edge_w
    edge_off = np.zeros((len(Xc_edge), 2)) if edge_off is None else edge_off
    out = np.empty(len(Rs))
    with _LOCK:
        _search_scores(np.ascontiguousarray(Xc_mi, np.float64), np.ascontiguousarray(Rs, np.float64),
                       float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
                       np.ascontiguousarray(camera.dist, np.float64), np.ascontiguousarray(a_bin, np.int64),
                       np.ascontiguousarray(stack[:, :, 0]), int(bins), float(ramp),
                       np.ascontiguousarray(Xc_edge, np.float64), np.ascontiguousarray(edge_w, np.float64),
                       np.ascontiguousarray(edge_off, np.float64), np.ascontiguousarray(stack[:, :, 3]),
                       float(w_mi), float(w_edge), out)
    return out


@njit(cache=True, parallel=True, nogil=True)
def _points_eval(X, R, C, fx, fy, cx, cy, dist, Jl, s_t, s_f, k, jac, stack, ramp, uv, J, vals, bw, dbw):
    n = X.shape[0]
    h, w, nc = stack.shape
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    umax = w - 1.000001
    vmax = h - 1.000001
    inv_ramp = 1.0 / ramp
    for i in prange(n):
        d0 = X[i, 0] - C[0]
        d1 = X[i, 1] - C[1]
        d2 = X[i, 2] - C[2]
        X0 = R[0, 0] * d0 + R[0, 1] * d1 + R[0, 2] * d2
        X1 = R[1, 0] * d0 + R[1, 1] * d1 + R[1, 2] * d2
        X2 = R[2, 0] * d0 + R[2, 1] * d1 + R[2, 2] * d2
        z = max(X2, 1e-9)
        xn = X0 / z
        yn = X1 / z
        r2, s, xd, yd = _distort(xn, yn, k1, k2, p1, p2, k3)
        u = fx * xd + cx
        v = fy * yd + cy
        uv[i, 0] = u
        uv[i, 1] = v
        if jac:
            ds = k1 + r2 * (2 * k2 + 3 * k3 * r2)
            dxx = s + 2 * xn * xn * ds + 2 * p1 * yn + 6 * p2 * xn
            dxy = 2 * xn * yn * ds + 2 * p1 * xn + 2 * p2 * yn
            dyy = s + 2 * yn * yn * ds + 6 * p1 * yn + 2 * p2 * xn
            iz = 1.0 / z
            for r in range(2):
                if r == 0:
                    a0 = fx * dxx * iz
                    a1 = fx * dxy * iz
                    a2 = -fx * (dxx * xn + dxy * yn) * iz
                else:
                    a0 = fy * dxy * iz
                    a1 = fy * dyy * iz
                    a2 = -fy * (dxy * xn + dyy * yn) * iz
                m0 = X1 * a2 - X2 * a1
                m1 = X2 * a0 - X0 * a2
                m2 = X0 * a1 - X1 * a0
                for c in range(3):
                    J[i, r, c] = m0 * Jl[0, c] + m1 * Jl[1, c] + m2 * Jl[2, c]
                    J[i, r, 3 + c] = -(a0 * R[0, c] + a1 * R[1, c] + a2 * R[2, c]) * s_t
            if k == 7:
                J[i, 0, 6] = fx * xd * s_f
                J[i, 1, 6] = fy * yd * s_f
        # bilinear samples of all channels (float32 interpolation, as refine._sample)
        iu, iv, fu, fv = _cell(u, v, umax, vmax)
        for c in range(nc):
            a = stack[iv, iu, c]
            top = a + (stack[iv, iu + 1, c] - a) * fu
            a = stack[iv + 1, iu, c]
            bot = a + (stack[iv + 1, iu + 1, c] - a) * fu
            vals[i, c] = top + (bot - top) * fv
        # border fade and its derivative (as refine._border_weights)
        hu = w - 1.0
        hv = h - 1.0
        au = min(max(u * inv_ramp, 0.0), 1.0)
        bu = min(max((hu - u) * inv_ramp, 0.0), 1.0)
        dau = inv_ramp if (u > 0.0 and u < ramp) else 0.0
        dbu = -inv_ramp if (u < hu and u > hu - ramp) else 0.0
        av = min(max(v * inv_ramp, 0.0), 1.0)
        bv = min(max((hv - v) * inv_ramp, 0.0), 1.0)
        dav = inv_ramp if (v > 0.0 and v < ramp) else 0.0
        dbv = -inv_ramp if (v < hv and v > hv - ramp) else 0.0
        ru = au * bu
        rv = av * bv
        bw[i] = ru * rv
        dbw[i, 0] = (dau * bu + au * dbu) * rv
        dbw[i, 1] = ru * (dav * bv + av * dbv)


def points_eval(X, R, C, camera, ef: float, Jl, s_t: float, s_f: float, k: int, jac: bool, stack, ramp: float):
    """Projections (N, 2), ∂uv/∂x (N, 2, k) (if ``jac``), bilinear samples of ``stack`` (N, C) and the
    border fade (N,) with its ∂/∂(u, v) (N, 2) of the local points ``X`` seen by the pose (``R``, centre
    ``C``) with ``camera``'s intrinsics × ``ef``: one compiled pass, equal to ``_Pose.project``,
    ``_sample`` and ``_border_weights`` of :mod:`photoreg.refine`."""
    n = len(X)
    uv = np.empty((n, 2))
    J = np.empty((n, 2, k) if jac else (1, 2, k))
    vals = np.empty((n, stack.shape[2]), np.float32)
    bw = np.empty(n)
    dbw = np.empty((n, 2))
    with _LOCK:
        _points_eval(np.ascontiguousarray(X, np.float64), np.ascontiguousarray(R, np.float64),
                     np.ascontiguousarray(C, np.float64), float(camera.fx * ef), float(camera.fy * ef),
                     float(camera.cx), float(camera.cy), np.ascontiguousarray(camera.dist, np.float64),
                     np.ascontiguousarray(Jl, np.float64), float(s_t), float(s_f), int(k), bool(jac),
                     stack, float(ramp), uv, J, vals, bw, dbw)
    return uv, (J if jac else None), vals, bw, dbw


@njit(cache=True, nogil=True)
def _mi_term(a_bin, idx, vals, bw, dbw, J, bins, grad, w_mi, g):
    n = idx.shape[0]
    nbp = bins + 4
    k = g.shape[0]
    hist = np.zeros(bins * nbp)
    wsum = 0.0
    for q in range(n):
        p = idx[q]
        _vote(hist, a_bin[q], np.float64(vals[p, 0]), bins, nbp, bw[p])
        wsum += bw[p]
    if wsum <= 0:
        return 0.0, 1.0
    pmi = np.zeros(bins * nbp)
    mi, h_ab = _mi_of_hist(hist, bins, nbp, wsum, pmi)
    nid = 1.0 - mi / h_ab if h_ab > 0 else 1.0
    if not grad:
        return mi, nid
    scale = (bins - 1) / wsum
    for q in range(n):
        p = idx[q]
        b = np.float64(vals[p, 0])
        c0, w0, w1, w2, w3, d0, d1, d2, d3 = _window(b, bins)
        base = a_bin[q] * nbp + c0
        L0 = pmi[base]
        L1 = pmi[base + 1]
        L2 = pmi[base + 2]
        L3 = pmi[base + 3]
        db = 0.0
        if b >= 0.0 and b <= 1.0:
            db = (d0 * L0 + d1 * L1 + d2 * L2 + d3 * L3) * scale * bw[p]
        dwp = (w0 * L0 + w1 * L1 + w2 * L2 + w3 * L3 - mi) / wsum
        gu = db * vals[p, 1] + dwp * dbw[p, 0]
        gv = db * vals[p, 2] + dwp * dbw[p, 1]
        for c in range(k):
            g[c] += w_mi * (gu * J[p, 0, c] + gv * J[p, 1, c])
    return mi, nid


def mi_term(a_bin, idx, vals, bw, dbw, J, bins: int, grad: bool, w_mi: float, g: np.ndarray):
    """MI (nats) and NID of the points ``idx`` (intensity bins ``a_bin``, photo samples ``vals[idx, 0]``,
    border fade ``bw``), as ``refine._mi`` with weights; with ``grad`` adds ``w_mi · ∂MI/∂x`` to ``g`` (the
    chain rule through the samples' image gradient ``vals[:, 1:3]``, the fade's ``dbw`` and ``J``)."""
    Jc = J if grad else np.zeros((1, 2, len(g)))
    return _mi_term(np.ascontiguousarray(a_bin, np.int64), np.ascontiguousarray(idx, np.int64), vals, bw, dbw, Jc,
                    int(bins), bool(grad), float(w_mi), g)
