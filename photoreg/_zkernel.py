"""Compiled z-buffer kernels of the renderer (numba): footprint splatting and nearest reselection.

Each kernel is one pass over the data in machine code, parallel over horizontal bands (splatting:
every band walks all points and writes only its own rows, so no two threads write one pixel) or
over rows (reselection reads the splat buffer and writes its own output row). The results are
deterministic and independent of the thread count: a pixel keeps the lexicographic minimum of
``(z_eff, sample row)``.

The numba parallel runtime is not re-entrant from several Python threads at once, so the calls
are serialized with a lock; the work inside each call uses all cores.
"""

from __future__ import annotations

import logging
import math
import os
import threading

import numba
import numpy as np
from numba import njit, prange

_LOCK = threading.Lock()
if "NUMBA_THREADING_LAYER" not in os.environ:
    # the built-in pool: no TBB/OpenMP version checks (and warnings) at the first parallel call
    numba.config.THREADING_LAYER = "workqueue"


@njit(cache=True, nogil=True, inline="always")
def _splat_point(i, cx, cy, z, r, qa, qb, qc, has_r, has_q, tol32, width, y0, y1, wrap, kb, fbuf, ibuf):
    """Footprint samples of point i (centre pixel cx, cy) in rows [y0, y1); returns their count."""
    one = np.float32(1.0)
    half = np.float32(0.5)
    zi = z[i]
    reach = 0
    ri = np.float32(0.0)
    if has_r:
        ri = r[i]
        if ri >= one:
            reach = int(ri)  # the largest integer offset with δ² ≤ r²
    if reach == 0:
        if cy < y0 or cy >= y1:
            return 0
        p = cy * width + cx
        fbuf[0] = zi
        k = (np.int64(ibuf[0]) << 32) | i
        if k < kb[p]:
            kb[p] = k
        return 1
    cnt = 0
    r2 = ri * ri
    pen = tol32 / ((ri + half) * (ri + half))
    # row spans of the ellipse only where it differs from the disk (footprints of ≥ 1.5 px)
    ellipse = has_q and ri >= np.float32(1.5)
    qai = np.float64(qa[i]) if has_q else 1.0
    qbi = np.float64(qb[i]) if has_q else 0.0
    qci = np.float64(qc[i]) if has_q else 1.0
    inv2a = 0.5 / qai
    for dy in range(max(-reach, y0 - cy), min(reach, y1 - 1 - cy) + 1):
        yy = cy + dy
        # the row's span of the disk (and of the ellipse), widened by a pixel: exact tests follow
        x0 = -reach
        x1 = reach
        if reach >= 2:
            lim = r2 - np.float32(dy * dy)
            if lim < 0 and dy != 0:
                continue
            span = int(np.sqrt(max(lim, np.float32(0.0)))) + 1
            x0 = -min(reach, span)
            x1 = min(reach, span)
        if ellipse and dy != 0:
            bq = qbi * dy
            disc = bq * bq - 4.0 * qai * (qci * dy * dy - 1.0)
            if disc < 0:
                continue
            sq = math.sqrt(disc)
            x0 = max(x0, int(math.floor((-bq - sq) * inv2a)) - 1)
            x1 = min(x1, int(math.ceil((-bq + sq) * inv2a)) + 1)
        for dx in range(x0, x1 + 1):
            d2i = dx * dx + dy * dy
            xx = cx + dx
            if wrap:
                xx = xx % width
            elif xx < 0 or xx >= width:
                continue
            if d2i == 0:
                ze = zi
            else:
                d2 = np.float32(d2i)
                if d2 > r2:
                    continue
                if has_q:
                    qq = qa[i] * np.float32(dx * dx) + qb[i] * np.float32(dx * dy) + qc[i] * np.float32(dy * dy)
                    if qq > one:
                        continue
                ze = zi * (one + pen * d2)
            p = yy * width + xx
            fbuf[0] = ze
            k = (np.int64(ibuf[0]) << 32) | i
            if k < kb[p]:
                kb[p] = k
            cnt += 1
    return cnt


@njit(cache=True, parallel=True, nogil=True)
def _splat_bands(u, v, z, r, qa, qb, qc, has_r, has_q, tol, width, height, wrap, nbands, kb, rows):
    """One band of rows per thread: each walks all points in order (sequential reads) and writes the
    footprint rows inside its band only, so no two threads write one pixel."""
    n = z.shape[0]
    band_h = (height + nbands - 1) // nbands
    counts = np.zeros(nbands, np.int64)
    tol32 = np.float32(tol)
    one = np.float32(1.0)
    for b in prange(nbands):
        y0 = b * band_h
        y1 = min(height, y0 + band_h)
        cnt = 0
        fbuf = np.empty(1, np.float32)  # float32 bits of z_eff, the key's high word (z > 0: monotone)
        ibuf = fbuf.view(np.int32)
        for i in range(n):
            reach = 0
            if has_r:
                ri = r[i]
                if ri >= one:
                    reach = int(ri)
            cy = min(int(v[i] + np.float32(0.5)), height - 1)
            if cy + reach < y0 or cy - reach >= y1:
                continue
            cx = min(int(u[i] + np.float32(0.5)), width - 1)
            cnt += _splat_point(i, cx, cy, z, r, qa, qb, qc, has_r, has_q, tol32, width, y0, y1, wrap, kb,
                                fbuf, ibuf)
        counts[b] = cnt
    npts = np.int64(n)
    low = np.int64(0xFFFFFFFF)
    for p in prange(kb.shape[0]):
        rows[p] = min(kb[p] & low, npts)
    return counts.sum()


@njit(cache=True, parallel=True, nogil=True)
def _reselect_rows(rows, u, v, z, r, sel, n, width, height, tol, R, jout, dout, rout):
    # the shown sample's position, depth and cover radius per pixel, packed (one cache line per
    # neighbour) in a frame padded by R (sentinels never win): the stencil below has no bounds tests
    W = width + 2 * R
    H = height + 2 * R
    pk = np.empty((H * W, 4), np.float32)
    c75 = np.float32(0.75)
    far = np.float32(1e9)
    for yp in prange(H):
        y = yp - R
        for xp in range(W):
            x = xp - R
            q = yp * W + xp
            c = n
            if 0 <= y < height and 0 <= x < width:
                c = rows[y * width + x]
            if c < n:
                pk[q, 0] = u[c]
                pk[q, 1] = v[c]
                pk[q, 2] = z[c]
                pk[q, 3] = (r[c] + c75) ** 2
            else:
                pk[q, 0] = far
                pk[q, 1] = far
                pk[q, 2] = np.float32(np.inf)
                pk[q, 3] = np.float32(0.0)
    lo_f = np.float32(1.0 - tol)
    hi_f = np.float32(1.0 + tol)
    for y in prange(height):
        fy = np.float32(y)
        for x in range(width):
            p = y * width + x
            if rows[p] >= n:
                jout[p] = -1
                dout[p] = np.float32(np.inf)
                rout[p] = np.float32(0.0)
                continue
            fx = np.float32(x)
            q0 = (y + R) * W + x + R
            best = q0
            bd = (pk[q0, 0] - fx) ** 2 + (pk[q0, 1] - fy) ** 2
            lo = pk[q0, 2] * lo_f
            hi = pk[q0, 2] * hi_f
            for dy in range(-R, R + 1):
                base = q0 + dy * W
                for dx in range(-R, R + 1):
                    q = base + dx
                    d = (pk[q, 0] - fx) ** 2 + (pk[q, 1] - fy) ** 2
                    if d < bd and d <= pk[q, 3] and pk[q, 2] >= lo and pk[q, 2] <= hi:
                        best = q
                        bd = d
            by = best // W - R
            bx = best - (best // W) * W - R
            c = rows[by * width + bx]
            jout[p] = sel[c]
            dout[p] = z[c]
            rout[p] = r[c]


def splat(u, v, z, r, q, tol: float, width: int, height: int, wrap: bool):
    """Z-buffer of footprint samples: (sample row per pixel, ``len(z)`` where empty; n samples).

    ``u, v`` float32 pixel coordinates inside the image (centre pixel ``⌊u + ½⌋``), ``z`` float32
    depth, ``r`` float32 bounding radius (None: one pixel per point), ``q = (qa, qb, qc)`` ellipse coefficients or None.
    A sample at integer offset δ (|δ|² ≤ r², inside the ellipse) has ``z_eff = z (1 + tol δ² / (r + ½)²)``.
    """
    n = len(z)
    idt = np.int32 if n < 2**31 - 1 else np.int64
    kb = np.full(width * height, np.iinfo(np.int64).max, np.int64)
    rows = np.empty(width * height, idt)
    dummy = np.zeros(1, np.float32)
    has_r = r is not None
    has_q = q is not None
    rr = np.ascontiguousarray(r, np.float32) if has_r else dummy
    qa, qb, qc = (np.ascontiguousarray(a, np.float32) for a in q) if has_q else (dummy, dummy, dummy)
    with _LOCK:
        ns = _splat_bands(np.ascontiguousarray(u, np.float32), np.ascontiguousarray(v, np.float32),
                          np.ascontiguousarray(z, np.float32), rr, qa, qb, qc, has_r, has_q, float(tol),
                          int(width), int(height), bool(wrap), max(1, min(height, numba.get_num_threads())), kb, rows)
    return rows, int(ns)


def reselect(rows, u, v, z, r, sel, width: int, height: int, tol: float, R: int = 2):
    """Per pixel, the front-surface sample within ``R`` px whose footprint covers it and that projects
    nearest to its centre (see :func:`photoreg.render._reselect_nearest`), decoded: (local point
    index (−1 empty), depth (inf empty), radius) per pixel."""
    n = len(z)
    npx = rows.shape[0]
    jout = np.empty(npx, np.int32 if len(sel) == 0 or int(sel[-1]) < 2**31 - 1 else np.int64)
    dout = np.empty(npx, np.float32)
    rout = np.empty(npx, np.float32)
    rr = np.ascontiguousarray(r if r is not None else np.zeros(n), np.float32)
    with _LOCK:
        _reselect_rows(rows, np.ascontiguousarray(u, np.float32), np.ascontiguousarray(v, np.float32),
                       np.ascontiguousarray(z, np.float32), rr, sel, n, int(width), int(height), float(tol), int(R),
                       jout, dout, rout)
    return jout, dout, rout


# ---------------------------------------------------------------------------- projection + footprints
@njit(cache=True, nogil=True, inline="always")
def _project_one(X, j, P, cam, dist, has_dist, rmax2, width, height, near):
    """(ok, u, v, z) of local point j: P (3×4, float64) gives camera coordinates."""
    x0 = np.float64(X[j, 0])
    x1 = np.float64(X[j, 1])
    x2 = np.float64(X[j, 2])
    zc = P[2, 0] * x0 + P[2, 1] * x1 + P[2, 2] * x2 + P[2, 3]
    if not zc >= near:
        return False, 0.0, 0.0, 0.0
    xn = (P[0, 0] * x0 + P[0, 1] * x1 + P[0, 2] * x2 + P[0, 3]) / zc
    yn = (P[1, 0] * x0 + P[1, 1] * x1 + P[1, 2] * x2 + P[1, 3]) / zc
    if has_dist:
        r2 = xn * xn + yn * yn
        if not r2 < rmax2:
            return False, 0.0, 0.0, 0.0
        s = 1.0 + r2 * (dist[0] + r2 * (dist[1] + r2 * dist[4]))
        xd = xn * s + 2.0 * dist[2] * xn * yn + dist[3] * (r2 + 2.0 * xn * xn)
        yd = yn * s + dist[2] * (r2 + 2.0 * yn * yn) + 2.0 * dist[3] * xn * yn
        xn = xd
        yn = yd
    u = np.float32(cam[0] * xn + cam[2])
    v = np.float32(cam[1] * yn + cam[3])
    if not (u >= np.float32(-0.5) and u < np.float32(width - 0.5) and v >= np.float32(-0.5)
            and v < np.float32(height - 0.5)):
        return False, 0.0, 0.0, 0.0
    return True, u, v, zc


@njit(cache=True, parallel=True, nogil=True)
def _project_runs(X, b0, b1, P, cam, dist, has_dist, rmax2, width, height, near,
                  spacing, eh, ev, bok, want_r, has_basis, kfoot, rmax_splat):
    nb = b0.shape[0]
    counts = np.zeros(nb + 1, np.int64)
    flag = np.zeros(X.shape[0], np.bool_)
    for b in prange(nb):
        c = 0
        for j in range(b0[b], b1[b]):
            ok, u, v, z = _project_one(X, j, P, cam, dist, has_dist, rmax2, width, height, near)
            if ok:
                flag[j] = True
                c += 1
        counts[b + 1] = c
    for b in range(nb):
        counts[b + 1] += counts[b]
    m = counts[nb]
    sel = np.empty(m, np.int64)
    uo = np.empty(m, np.float32)
    vo = np.empty(m, np.float32)
    zo = np.empty(m, np.float32)
    ro = np.empty(m if want_r else 0, np.float32)
    mq = m if (want_r and has_basis) else 0
    qa = np.empty(mq, np.float32)
    qb = np.empty(mq, np.float32)
    qc = np.empty(mq, np.float32)
    f = np.float32(0.5 * (cam[0] + cam[1]) * kfoot)
    sx0 = np.float32(cam[0] * kfoot)
    sy0 = np.float32(cam[1] * kfoot)
    rcap = np.float32(rmax_splat)
    R32 = P[:, :3].astype(np.float32)
    ifx = np.float32(1.0 / cam[0])
    ify = np.float32(1.0 / cam[1])
    for b in prange(nb):
        o = counts[b]
        for j in range(b0[b], b1[b]):
            if not flag[j]:
                continue
            ok, u, v, zd = _project_one(X, j, P, cam, dist, has_dist, rmax2, width, height, near)
            z = np.float32(zd)
            sel[o] = j
            uo[o] = u
            vo[o] = v
            zo[o] = z
            if want_r:
                r = spacing[j] * f / z
                if has_basis:
                    rr = max(r * r, np.float32(1e-12))
                    qa[o] = np.float32(1.0) / rr
                    qb[o] = np.float32(0.0)
                    qc[o] = np.float32(1.0) / rr
                    if r >= np.float32(1.5) and bok[j]:
                        # footprint ellipse: image of the lattice disk under the projection's Jacobian
                        xt = (u - np.float32(cam[2])) * ifx
                        yt = (v - np.float32(cam[3])) * ify
                        sx = sx0 / z
                        sy = sy0 / z
                        e0 = R32[0, 0] * eh[j, 0] + R32[0, 1] * eh[j, 1] + R32[0, 2] * eh[j, 2]
                        e1 = R32[1, 0] * eh[j, 0] + R32[1, 1] * eh[j, 1] + R32[1, 2] * eh[j, 2]
                        e2 = R32[2, 0] * eh[j, 0] + R32[2, 1] * eh[j, 1] + R32[2, 2] * eh[j, 2]
                        g0 = R32[0, 0] * ev[j, 0] + R32[0, 1] * ev[j, 1] + R32[0, 2] * ev[j, 2]
                        g1 = R32[1, 0] * ev[j, 0] + R32[1, 1] * ev[j, 1] + R32[1, 2] * ev[j, 2]
                        g2 = R32[2, 0] * ev[j, 0] + R32[2, 1] * ev[j, 1] + R32[2, 2] * ev[j, 2]
                        ahx = (e0 - xt * e2) * sx
                        ahy = (e1 - yt * e2) * sy
                        avx = (g0 - xt * g2) * sx
                        avy = (g1 - yt * g2) * sy
                        S00 = ahx * ahx + avx * avx + np.float32(0.25)
                        S01 = ahx * ahy + avx * avy
                        S11 = ahy * ahy + avy * avy + np.float32(0.25)
                        ht = np.float32(0.5) * (S00 + S11)
                        det = S00 * S11 - S01 * S01
                        lmax = ht + np.sqrt(max(ht * ht - det, np.float32(0.0)))
                        rb = np.sqrt(lmax)
                        shrink = min(np.float32(1.0), rcap / rb) ** 2
                        S00 *= shrink
                        S01 *= shrink
                        S11 *= shrink
                        det = max(S00 * S11 - S01 * S01, np.float32(1e-12))
                        qa[o] = S11 / det
                        qb[o] = np.float32(-2.0) * S01 / det
                        qc[o] = S00 / det
                        r = min(rb, rcap)
                ro[o] = min(r, rcap)
            o += 1
    return sel, uo, vo, zo, ro, qa, qb, qc


def project(local, runs, P, cam, dist, rmax2: float, width: int, height: int, near: float,
            spacing=None, basis=None, kfoot: float = 0.75, rmax_splat: float = 8.0):
    """Points of ``local`` in the blocks ``runs`` [(s0, s1), …] that land inside the image.

    ``P`` 3×4 float64 local → camera; ``cam = (fx, fy, cx, cy)``; ``dist`` OpenCV k1 k2 p1 p2 k3
    (None: none; points beyond the monotone radius √rmax2 are dropped). With ``spacing``: footprint
    radii ``r = kfoot · f · spacing / z`` and, with ``basis = (eh, ev, ok)``, the lattice ellipses
    (qa, qb, qc) of :func:`photoreg.render._footprints`. Returns (sel, u, v, z, r | None, q | None).
    """
    chunk = 1 << 14
    b0 = [a for s0, s1 in runs for a in range(s0, s1, chunk)]
    b1 = [min(s1, a + chunk) for s0, s1 in runs for a in range(s0, s1, chunk)]
    b0 = np.asarray(b0, np.int64)
    b1 = np.asarray(b1, np.int64)
    want_r = spacing is not None
    has_basis = want_r and basis is not None
    e3 = np.zeros((1, 3), np.float32)
    eh, ev, bok = basis if has_basis else (e3, e3, np.zeros(1, bool))
    sp = spacing if want_r else np.zeros(1, np.float32)
    has_dist = dist is not None
    d = np.asarray(dist if has_dist else np.zeros(5), np.float64)
    with _LOCK:
        sel, u, v, z, r, qa, qb, qc = _project_runs(
            local, b0, b1, np.ascontiguousarray(P, np.float64), np.asarray(cam, np.float64), d, has_dist,
            float(rmax2), int(width), int(height), float(near), sp, eh, ev, bok, want_r, has_basis,
            float(kfoot), float(rmax_splat))
    return sel, u, v, z, (r if want_r else None), ((qa, qb, qc) if has_basis else None)


# ---------------------------------------------------------------------------- per-pixel passes
@njit(cache=True, parallel=True, nogil=True)
def _gather(a, idx, fill, out):
    n = a.shape[0]
    for p in prange(idx.shape[0]):
        j = idx[p]
        out[p] = a[j] if 0 <= j < n else fill


def take(a, idx, fill):
    """``a[idx]`` with ``fill`` where ``idx`` is outside ``[0, len(a))`` (parallel; 1-D ``a``)."""
    out = np.empty(idx.shape, a.dtype)
    with _LOCK:
        _gather(a, idx.reshape(-1), a.dtype.type(fill), out.reshape(-1))
    return out


@njit(cache=True, parallel=True, nogil=True)
def _fill_steps(cand, jbuf, depth, rad, width, height, steps):
    """Hole pixels ``cand`` take the nearest-depth 8-neighbour (as of the previous step), ``steps`` times."""
    m = cand.shape[0]
    src = np.empty(m, np.int64)
    live = np.ones(m, np.bool_)
    filled = 0
    for _ in range(steps):
        for k in prange(m):
            src[k] = -1
            if not live[k]:
                continue
            p = cand[k]
            y = p // width
            x = p - y * width
            best = np.float32(np.inf)
            for dy in range(-1, 2):
                yy = y + dy
                if yy < 0 or yy >= height:
                    continue
                for dx in range(-1, 2):
                    xx = x + dx
                    if (dx == 0 and dy == 0) or xx < 0 or xx >= width:
                        continue
                    q = yy * width + xx
                    if depth[q] < best:
                        best = depth[q]
                        src[k] = q
        nnew = 0
        for k in range(m):
            if src[k] >= 0:
                nnew += 1
        if nnew == 0:
            break
        # apply after the search: a step reads only the state of the previous one
        for k in prange(m):
            q = src[k]
            if q >= 0:
                p = cand[k]
                jbuf[p] = jbuf[q]
                depth[p] = depth[q]
                rad[p] = rad[q] + np.float32(1.0)
                live[k] = False
        filled += nnew
    return filled


def fill(cand, jbuf, depth, rad, width: int, height: int, steps: int) -> int:
    with _LOCK:
        return int(_fill_steps(np.ascontiguousarray(cand, np.int64), jbuf, depth, rad, int(width), int(height),
                               int(steps)))


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels for the argument types renders (and the direct
    refinement's rotation search) use.

    The first compile takes a while (tens of seconds on 2 cores); later processes load the cache.
    Test runs call this once before starting workers, so they do not all compile at once.
    """
    from .camera import Camera
    from .render import render_panorama, render_pinhole
    from .scan import Scan

    rows, cols = 40, 50
    el, az = np.meshgrid(np.radians(np.linspace(20, -20, rows)), np.radians(np.linspace(25, -25, cols)),
                         indexing="ij")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    xyz = d * 3.0
    xyz[::7] = np.nan  # non-finite points: the scan-index mapping path
    rr, cc = np.divmod(np.arange(rows * cols), cols)
    grid = np.stack([rr, cc], 1)
    inten = np.linspace(0, 1, rows * cols).astype(np.float32)
    log = logging.getLogger("photoreg.render")
    level = log.level
    log.setLevel(logging.ERROR)  # the warm-up scan's NaN points are deliberate
    try:
        for scan in (Scan(xyz, inten, grid=grid, grid_shape=(rows, cols), name="warm-up"),
                     Scan(xyz, inten, name="warm-up")):
            cam = Camera.look_at(np.zeros(3), np.array([1.0, 0, 0]), width=64, height=48, fov_deg=60.0)
            for splat in (True, False):
                render_pinhole(scan, cam, splat=splat)
            render_panorama(scan, station=np.zeros(3), width=64, height=32)
    finally:
        log.setLevel(level)
    from ._mikernel import points_eval, search_scores

    pts = xyz[1:6] + np.array([0.0, 0.0, 5.0])
    stack = np.zeros((48, 64, 6), np.float32)
    search_scores(np.eye(3)[None], cam, stack, ramp=4.0, bins=4, Xc_mi=pts, a_bin=np.zeros(5, np.int64), w_mi=1.0,
                  Xc_edge=pts, edge_w=np.full(5, 0.2), w_edge=1.0)
    for jac in (True, False):
        points_eval(pts, np.eye(3), np.zeros(3), cam, 1.0, np.eye(3), 1.0, 1.0, 6, jac, stack, 4.0)
