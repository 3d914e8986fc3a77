"""Bake: copy each chart's rectangle of its view's frame into its page; fill faces seen by no view.

A *frame* is a view's image resampled to the texel scale (area filter when shrinking, bilinear
otherwise) and, after leveling/blending, corrected. A chart's UVs are the projections of its
corners into that frame, so baking is a copy of the chart rectangle (an exact resampling of the
frame at the chart's texels: no second interpolation). Faces no view sees keep their place in the
mesh and get a cell of constant colour, diffused from their textured neighbours.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from ..mesh import Mesh
from .atlas import Charts, Packing

__all__ = ["make_frames", "sample_frames", "face_colors", "fill_colors", "vertex_colors", "bake"]

log = logging.getLogger(__name__)


def make_frames(images, scale: float) -> list:
    """Each image at the texel scale (RGB uint8)."""
    import cv2

    out = []
    for img in images:
        if scale == 1.0:
            out.append(img)
            continue
        h, w = img.shape[:2]
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        out.append(cv2.resize(img, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR))
    return out


def sample_frames(frame: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, C) float32 of ``frame`` at pixel coordinates ``xy`` (N, 2) (clamped)."""
    import cv2

    n = len(xy)
    if not n:
        return np.zeros((0, frame.shape[2] if frame.ndim == 3 else 1), np.float32)
    out = []
    step = 1 << 20  # remap wants dimensions < 32767: rows of at most 2^20 / 32 points
    for i in range(0, n, step):
        q = xy[i:i + step].astype(np.float32)
        m = len(q)
        cols = min(m, 16384)
        rows = int(np.ceil(m / cols))
        pad = np.zeros((rows * cols, 2), np.float32)
        pad[:m] = q
        r = cv2.remap(frame, pad[:, 0].reshape(rows, cols), pad[:, 1].reshape(rows, cols), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
        out.append(r.reshape(rows * cols, -1)[:m])
    return np.concatenate(out).astype(np.float32)


def face_colors(charts: Charts, frames: list, gains=None, corrections=None) -> np.ndarray:
    """Mean colour of each textured face (its corners and centroid in its frame); NaN without a view."""
    F = len(charts.face_chart)
    col = np.full((F, 3), np.nan, np.float32)
    lab = np.where(charts.face_chart >= 0, charts.chart_view[np.maximum(charts.face_chart, 0)], -1)
    for v, fr in enumerate(frames):
        sel = np.flatnonzero(lab == v)
        if not len(sel):
            continue
        c = charts.corner_uv[sel]
        pts = np.concatenate([c, c.mean(1, keepdims=True)], axis=1).reshape(-1, 2)
        s = sample_frames(fr, pts)[:, :3]
        if corrections is not None and corrections[0][v] is not None:
            from .blend import correction_at

            s = s + correction_at(corrections[0][v], corrections[1], pts)
        s = s.reshape(len(sel), 4, 3).mean(1)
        if gains is not None:
            g, o = gains
            ch = charts.face_chart[sel]
            s = (s - 128.0) * g[ch] + 128.0 + o[ch]
        col[sel] = s
    return col


def fill_colors(colors: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Fill NaN rows (faces no photo sees) smoothly from the textured faces around them.

    The fill is harmonic over the face adjacency: every unseen face takes the mean colour of its
    neighbours, with the textured faces held fixed (a sparse Laplace solve), so a hole blends from the
    colours at its rim instead of repeating the nearest rim face in streaks. Islands that no textured
    face reaches take the global mean.
    """
    from scipy.sparse.csgraph import connected_components

    col = np.asarray(colors, np.float64).copy()
    todo = np.isnan(col[:, 0])
    if not todo.any():
        return col.astype(colors.dtype, copy=False)
    known = ~todo
    if not known.any():
        col[:] = 128.0
        return col.astype(colors.dtype, copy=False)
    F = len(col)
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    A = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(F, F)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    _, comp = connected_components(A, directed=False)
    reach = todo & np.isin(comp, np.unique(comp[known]))
    rest = todo & ~reach
    if rest.any():
        col[rest] = np.nanmean(colors, axis=0)
    u = np.flatnonzero(reach)
    if len(u):
        Auu = A[u][:, u]
        rhs = A[u][:, np.flatnonzero(known)] @ col[known]
        deg = np.asarray(A[u].sum(axis=1)).ravel()
        L = (sp.diags(deg) - Auu).tocsc()
        col[u] = _solve_laplace(L, rhs, deg)
    return col.astype(colors.dtype, copy=False)


def _solve_laplace(L, rhs: np.ndarray, deg: np.ndarray) -> np.ndarray:
    """Solve ``L x = rhs`` (L: a non-singular graph Laplacian block, rhs (n, 3)): a sparse LU up to a million
    unknowns (6 s for 540 k on this kind of machine), beyond that a bounded number of Jacobi-preconditioned
    conjugate-gradient steps per channel (an approximate, still smooth fill)."""
    from scipy.sparse.linalg import LinearOperator, cg, splu

    n = L.shape[0]
    if n <= 1_000_000:
        return np.atleast_2d(splu(L).solve(rhs)).reshape(n, -1)
    M = LinearOperator((n, n), matvec=lambda x: x / deg)
    out = np.empty_like(rhs)
    for c in range(rhs.shape[1]):
        x, _info = cg(L, rhs[:, c], rtol=1e-4, maxiter=500, M=M)
        out[:, c] = x
    return out


def _copy_block(frame, x0, y0, x1, y1):
    """frame[y0:y1, x0:x1] with edge replication where the box leaves the frame."""
    import cv2

    h, w = frame.shape[:2]
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if cx0 >= cx1 or cy0 >= cy1:  # fully outside: nearest edge pixel
        yy = int(np.clip(y0, 0, h - 1))
        xx = int(np.clip(x0, 0, w - 1))
        return np.broadcast_to(frame[yy, xx], (y1 - y0, x1 - x0, frame.shape[2])).copy()
    blk = frame[cy0:cy1, cx0:cx1]
    if (cx0, cy0, cx1, cy1) != (x0, y0, x1, y1):
        blk = cv2.copyMakeBorder(blk, cy0 - y0, y1 - cy1, cx0 - x0, x1 - cx1, cv2.BORDER_REPLICATE)
    return blk


def vertex_colors(faces: np.ndarray, face_col: np.ndarray, n_vertices: int) -> np.ndarray:
    """Per vertex the mean colour of the faces around it ((V, 3) float32; 128 for a vertex in no face)."""
    acc = np.zeros((n_vertices, 3))
    cnt = np.zeros(n_vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], face_col)
        np.add.at(cnt, faces[:, k], 1.0)
    out = np.full((n_vertices, 3), 128.0)
    has = cnt > 0
    out[has] = acc[has] / cnt[has, None]
    return out.astype(np.float32)


def bake(mesh: Mesh, charts: Charts, packing: Packing, frames: list, *, fill: np.ndarray | None = None,
         fill_vertex: np.ndarray | None = None, fill_cell: int = 4, gains=None, corrections=None,
         background=(128, 128, 128), progress=None) -> Mesh:
    """The textured mesh: same vertices and faces, UVs into the pages, one texture per page.

    ``fill`` (F, 3): colours of the faces without a chart; with ``fill_vertex`` (V, 3) such a face's
    cell holds its corners' colours instead, interpolated over the face (its three UVs on three texel
    centres of the cell), so filled regions shade smoothly instead of face by face.
    ``gains`` = (gain (C, 3), offset (C, 3)) per chart, applied as ``(x - 128) gain + 128 + offset``
    while copying. ``corrections`` = (per-view reduced correction images, downscale) from
    :func:`~photoreg.texture.blend.blend`.
    """
    from .blend import correction_block

    F = mesh.n_faces
    pages = [np.empty((h, w, 3), np.uint8) for w, h in packing.page_sizes]
    for p in pages:
        p[:] = np.asarray(background, np.uint8)
    C = charts.n_charts
    for c in range(C):
        v = int(charts.chart_view[c])
        x0, y0, x1, y1 = (int(a) for a in charts.bbox[c])
        blk = _copy_block(frames[v], x0, y0, x1, y1)
        if corrections is not None and corrections[0][v] is not None:
            blk = np.clip(blk[..., :3].astype(np.float32) + correction_block(corrections[0][v], corrections[1],
                                                                              x0, y0, x1, y1) + 0.5, 0, 255)
        elif gains is not None:
            g, o = gains
            blk = np.clip((blk.astype(np.float32) - 128.0) * g[c] + 128.0 + o[c] + 0.5, 0, 255)
        elif blk.dtype != np.uint8:
            blk = np.clip(blk + 0.5, 0, 255)
        ox, oy = (int(a) for a in packing.chart_offset[c])
        pages[packing.chart_page[c]][oy:oy + (y1 - y0), ox:ox + (x1 - x0)] = blk[..., :3]
        if progress is not None and (c % 2000 == 0 or c == C - 1):
            progress(c + 1, C, "bake")
    # UVs of charted corners (texel coordinates in the page), shared per (chart, vertex)
    has = charts.face_chart >= 0
    fc = charts.face_chart
    tex = np.zeros((F, 3, 2))
    page_of_face = np.zeros(F, np.int64)
    if C:
        shift = packing.chart_offset[fc[has]] - charts.bbox[fc[has], :2]
        tex[has] = charts.corner_uv[has] + shift[:, None, :]
        page_of_face[has] = packing.chart_page[fc[has]]
    nofill = np.flatnonzero(~has)
    if len(nofill):
        cols, _rows = packing.fill_grid
        k = np.arange(len(nofill))
        fx0, fy0 = packing.fill_offset
        x0 = fx0 + (k % cols) * fill_cell
        y0 = fy0 + (k // cols) * fill_cell
        page_of_face[nofill] = packing.fill_page
        pg = pages[packing.fill_page]
        smooth = fill_vertex is not None and fill_cell >= 2
        if smooth:  # corners on texel centres (0, 0), (s−1, 0), (0, s−1) of the cell
            e = fill_cell - 1
            tex[nofill] = np.stack([np.stack([x0, y0], 1), np.stack([x0 + e, y0], 1), np.stack([x0, y0 + e], 1)], 1)
        else:
            tex[nofill] = np.stack([x0 + (fill_cell - 1) / 2.0, y0 + (fill_cell - 1) / 2.0], axis=1)[:, None, :]
        ar = np.arange(fill_cell)
        if smooth:  # barycentric weights of every texel of the cell (extrapolated beyond the hypotenuse)
            bj, bi = np.meshgrid(ar / e, ar / e, indexing="ij")  # (row = y, column = x)
            wts = np.stack([1.0 - bi - bj, bi, bj], -1).astype(np.float32)  # (s, s, 3)
        for a in range(0, len(nofill), 100_000):
            kk = slice(a, a + 100_000)
            if smooth:
                cc = fill_vertex[mesh.faces[nofill[kk]]].astype(np.float32)  # (k, 3 corners, 3)
                colr = np.clip(np.einsum("yxc,kcd->kyxd", wts, cc) + 0.5, 0, 255).astype(np.uint8)
            elif fill is not None:
                colr = np.broadcast_to(np.clip(fill[nofill[kk]] + 0.5, 0, 255).astype(np.uint8)[:, None, None, :],
                                       (len(nofill[kk]), fill_cell, fill_cell, 3))
            else:
                colr = np.broadcast_to(np.asarray(background, np.uint8), (len(nofill[kk]), fill_cell, fill_cell, 3))
            iy = y0[kk][:, None, None] + ar[None, :, None]
            ix = x0[kk][:, None, None] + ar[None, None, :]
            n_k = len(nofill[kk])
            shape = (n_k, fill_cell, fill_cell)
            pg[np.broadcast_to(iy, shape), np.broadcast_to(ix, shape)] = colr
    # one UV per (chart or fill face, vertex)
    owner = np.where(has, fc, charts.n_charts + np.cumsum(~has) - 1)
    key = owner[:, None] * np.int64(mesh.n_vertices) + mesh.faces
    uk, first, inv = np.unique(key.ravel(), return_index=True, return_inverse=True)
    flat = tex.reshape(-1, 2)[first]
    pw = np.array([packing.page_sizes[p][0] for p in page_of_face])
    ph = np.array([packing.page_sizes[p][1] for p in page_of_face])
    pwc = np.repeat(pw, 3)[first]
    phc = np.repeat(ph, 3)[first]
    uvs = np.stack([(flat[:, 0] + 0.5) / pwc, 1.0 - (flat[:, 1] + 0.5) / phc], axis=1)
    out = Mesh(mesh.vertices.copy(), mesh.faces.copy(), normals=mesh.normals, colors=None, uvs=uvs,
               face_uvs=inv.reshape(F, 3), face_material=page_of_face, textures=pages,
               attributes=dict(mesh.attributes), source=mesh.source)
    return out
