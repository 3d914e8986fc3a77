"""Charts (connected faces that share a view, UVs = their projection into it) and page packing.

A chart's texture is the rectangle of its view's image (at the texel scale) that bounds its
projection, plus a gutter of real image content (``padding`` texels) on every side, so bilinear
and mip-mapped lookups near the chart border read the photo's own neighbourhood instead of
another chart. Rectangles are packed into pages of at most ``max_page`` × ``max_page`` (a power
of two) by a shelf packer (tallest first); every page is then cropped to the smallest power of
two sizes that hold its content.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import InputError

__all__ = ["Charts", "Packing", "build_charts", "pack_charts"]

log = logging.getLogger(__name__)


@dataclass
class Charts:
    face_chart: np.ndarray  # (F,) chart id, -1 for faces without a view
    chart_view: np.ndarray  # (C,) view index of each chart
    corner_uv: np.ndarray  # (F, 3, 2) float64 texel coordinates of each face corner in its view's frame
    bbox: np.ndarray  # (C, 4) int64 x0, y0, x1, y1 (exclusive) of the chart's rectangle in the frame, padding included
    scale: float  # texels per image pixel
    padding: int
    report: dict = field(default_factory=dict)

    @property
    def n_charts(self) -> int:
        return len(self.chart_view)


@dataclass
class Packing:
    chart_page: np.ndarray  # (C,) page index
    chart_offset: np.ndarray  # (C, 2) int64 top-left of the chart rectangle in its page
    page_sizes: list  # [(width, height)]
    fill_page: int = -1  # page and top-left of the block of fill texels (faces without a view)
    fill_offset: tuple = (0, 0)
    fill_grid: tuple = (0, 0)  # (columns, rows) of fill cells
    report: dict = field(default_factory=dict)


def _components(labels: np.ndarray, pairs: np.ndarray):
    from scipy.sparse.csgraph import connected_components

    F = len(labels)
    same = (labels[pairs[:, 0]] == labels[pairs[:, 1]]) & (labels[pairs[:, 0]] >= 0)
    p = pairs[same]
    g = sp.coo_matrix((np.ones(len(p), np.int8), (p[:, 0], p[:, 1])), shape=(F, F))
    _, comp = connected_components(g, directed=False)
    return comp


def build_charts(mesh, labels: np.ndarray, cameras, pairs: np.ndarray, *, scale: float = 1.0,
                 padding: int = 4, uv_offsets: np.ndarray | None = None) -> Charts:
    """Group faces into charts and project their corners into their view at ``scale``.

    ``uv_offsets`` (F, 3, 2), in full-resolution pixels, displaces corner UVs (local
    misalignment corrections); the chart rectangles include the displaced corners.
    """
    F = mesh.n_faces
    labels = np.asarray(labels, np.int64)
    if labels.shape != (F,):
        raise InputError(f"labels has shape {labels.shape}; expected ({F},)")
    comp = _components(labels, pairs)
    has = labels >= 0
    uniq, face_chart_l = np.unique(comp[has], return_inverse=True)
    face_chart = np.full(F, -1, np.int64)
    face_chart[has] = face_chart_l
    C = len(uniq)
    chart_view = np.zeros(C, np.int64)
    chart_view[face_chart[has]] = labels[has]
    corner = np.zeros((F, 3, 2))
    for v, cam in enumerate(cameras):
        sel = np.flatnonzero(labels == v)
        if not len(sel):
            continue
        cs = cam.scaled(scale) if scale != 1.0 else cam
        X = mesh.vertices[mesh.faces[sel]].reshape(-1, 3)
        Xc = X @ cs.R.T + cs.t
        uv = np.stack([cs.fx * Xc[:, 0] / Xc[:, 2] + cs.cx, cs.fy * Xc[:, 1] / Xc[:, 2] + cs.cy], axis=1)
        corner[sel] = uv.reshape(-1, 3, 2)
    if uv_offsets is not None:
        d = np.asarray(uv_offsets, np.float64).reshape(F, 3, 2) * scale
        corner[has] += d[has]
    bbox = np.zeros((C, 4), np.int64)
    if C:
        fx = corner[has][..., 0]
        fy = corner[has][..., 1]
        fc = face_chart[has]
        lo_x = np.full(C, np.inf)
        lo_y = np.full(C, np.inf)
        hi_x = np.full(C, -np.inf)
        hi_y = np.full(C, -np.inf)
        np.minimum.at(lo_x, fc, fx.min(1))
        np.minimum.at(lo_y, fc, fy.min(1))
        np.maximum.at(hi_x, fc, fx.max(1))
        np.maximum.at(hi_y, fc, fy.max(1))
        bbox[:, 0] = np.floor(lo_x).astype(np.int64) - padding
        bbox[:, 1] = np.floor(lo_y).astype(np.int64) - padding
        bbox[:, 2] = np.ceil(hi_x).astype(np.int64) + 1 + padding
        bbox[:, 3] = np.ceil(hi_y).astype(np.int64) + 1 + padding
    w = bbox[:, 2] - bbox[:, 0]
    h = bbox[:, 3] - bbox[:, 1]
    tri_area = 0.5 * np.abs((corner[:, 1, 0] - corner[:, 0, 0]) * (corner[:, 2, 1] - corner[:, 0, 1])
                            - (corner[:, 2, 0] - corner[:, 0, 0]) * (corner[:, 1, 1] - corner[:, 0, 1]))
    rep = {"charts": int(C), "texel_scale": float(scale), "padding": int(padding),
           "chart_texels": int((w * h).sum()), "triangle_texels": float(tri_area[has].sum()),
           "single_face_charts": int((np.bincount(face_chart[has], minlength=C) == 1).sum()) if C else 0}
    return Charts(face_chart, chart_view, corner, bbox, float(scale), int(padding), rep)


def _shelf_pack(sizes: np.ndarray, page: int):
    """Shelf packing of (w, h) rectangles, tallest first, into pages of page × page.

    Returns (page index (n,), offsets (n, 2), [used (w, h) per page])."""
    n = len(sizes)
    order = np.lexsort((-sizes[:, 0], -sizes[:, 1]))
    pg = np.zeros(n, np.int64)
    off = np.zeros((n, 2), np.int64)
    used = []
    p, x, y, shelf_h, maxw = 0, 0, 0, 0, 0
    for i in order:
        w, h = int(sizes[i, 0]), int(sizes[i, 1])
        if x + w > page:  # new shelf
            y += shelf_h
            x, shelf_h = 0, 0
        if y + h > page:  # new page
            used.append((maxw, y))
            p, x, y, shelf_h, maxw = p + 1, 0, 0, 0, 0
        pg[i] = p
        off[i] = (x, y)
        x += w
        shelf_h = max(shelf_h, h)
        maxw = max(maxw, x)
    used.append((maxw, y + shelf_h))
    return pg, off, used


def merge_rectangles(bbox: np.ndarray, view: np.ndarray, max_side: int, passes: int = 2) -> np.ndarray:
    """Group the rectangles of one view that overlap when one shared rectangle is smaller than
    the parts (charts of a view all copy from the same frame, so an overlap is stored once).
    Returns the group id of each rectangle."""
    from scipy.sparse.csgraph import connected_components

    n = len(bbox)
    group = np.arange(n)
    if n < 2:
        return group
    big = np.iinfo(np.int64)
    for _ in range(passes):
        _, group = np.unique(group, return_inverse=True)
        m = int(group.max()) + 1
        gb = np.empty((m, 4), np.int64)
        gb[:, :2], gb[:, 2:] = big.max, big.min
        for k in range(2):
            np.minimum.at(gb[:, k], group, bbox[:, k])
            np.maximum.at(gb[:, k + 2], group, bbox[:, k + 2])
        gv = np.zeros(m, np.int64)
        gv[group] = view
        area = (gb[:, 2] - gb[:, 0]) * (gb[:, 3] - gb[:, 1])
        ii, jj = [], []
        for v in np.unique(gv):
            k = np.flatnonzero(gv == v)
            if len(k) < 2:
                continue
            k = k[np.argsort(-area[k])][:1500]  # bound the pairwise test (largest rectangles)
            b = gb[k]
            ux0 = np.minimum(b[:, None, 0], b[None, :, 0])
            uy0 = np.minimum(b[:, None, 1], b[None, :, 1])
            ux1 = np.maximum(b[:, None, 2], b[None, :, 2])
            uy1 = np.maximum(b[:, None, 3], b[None, :, 3])
            save = (area[k][:, None] + area[k][None, :]) > (ux1 - ux0) * (uy1 - uy0)
            save &= ((ux1 - ux0) <= max_side) & ((uy1 - uy0) <= max_side)
            a, c = np.nonzero(np.triu(save, 1))
            ii.append(k[a])
            jj.append(k[c])
        ii = np.concatenate(ii) if ii else np.zeros(0, np.int64)
        jj = np.concatenate(jj) if jj else np.zeros(0, np.int64)
        if not len(ii):
            break
        _, comp = connected_components(sp.coo_matrix((np.ones(len(ii)), (ii, jj)), shape=(m, m)), directed=False)
        # keep a merged component only if its union rectangle is smaller than its parts and fits a page
        nc = int(comp.max()) + 1
        cb = np.empty((nc, 4), np.int64)
        cb[:, :2], cb[:, 2:] = big.max, big.min
        for k in range(2):
            np.minimum.at(cb[:, k], comp, gb[:, k])
            np.maximum.at(cb[:, k + 2], comp, gb[:, k + 2])
        parts = np.bincount(comp, weights=area.astype(float), minlength=nc)
        w, h = cb[:, 2] - cb[:, 0], cb[:, 3] - cb[:, 1]
        ok = (w * h < parts) & (w <= max_side) & (h <= max_side)
        newg = np.where(ok[comp], comp, nc + np.arange(m))
        ng = newg[group]
        if len(np.unique(ng)) == m:
            break
        group = ng
    _, group = np.unique(group, return_inverse=True)
    return group


def _pow2(n: int) -> int:
    return 1 << max(0, int(np.ceil(np.log2(max(1, n)))))


def pack_charts(charts: Charts, *, max_page: int = 8192, n_fill: int = 0, fill_cell: int = 4,
                min_page: int = 256, merge: bool = True) -> Packing:
    """Pack the chart rectangles (and a block of ``n_fill`` fill cells) into pages.

    ``merge``: overlapping rectangles of the same view share one rectangle where that saves
    texels (:func:`merge_rectangles`; only valid when the charts of a view are baked from the
    same frame without per-chart colour changes)."""
    if max_page <= 0 or max_page & (max_page - 1):
        raise InputError(f"max page size must be a power of two, got {max_page}", field="max_page")
    C = charts.n_charts
    if merge and C > 1:
        group = merge_rectangles(charts.bbox, charts.chart_view, max_page)
    else:
        group = np.arange(C)
    G = int(group.max()) + 1 if C else 0
    gbox = np.zeros((G, 4), np.int64)
    if C:
        gbox[:, :2] = np.iinfo(np.int64).max
        gbox[:, 2:] = np.iinfo(np.int64).min
        for k in range(2):
            np.minimum.at(gbox[:, k], group, charts.bbox[:, k])
            np.maximum.at(gbox[:, k + 2], group, charts.bbox[:, k + 2])
    sizes = np.stack([gbox[:, 2] - gbox[:, 0], gbox[:, 3] - gbox[:, 1]], axis=1) if G else np.zeros((0, 2), np.int64)
    fill_grid = (0, 0)
    if n_fill:
        cols = int(np.ceil(np.sqrt(n_fill)))
        cols = min(cols, max_page // fill_cell)
        rows = int(np.ceil(n_fill / cols))
        if rows * fill_cell > max_page:
            raise InputError(f"{n_fill} faces without a view do not fit one page of {max_page}²", field="max_page")
        fill_grid = (cols, rows)
        sizes = np.vstack([sizes, [[cols * fill_cell, rows * fill_cell]]])
    if len(sizes) and (sizes.max() > max_page):
        raise InputError(f"a chart of {sizes.max()} texels exceeds the page size {max_page}; lower the texel "
                         "scale or raise max_page", field="max_page")
    if not len(sizes):
        return Packing(np.zeros(0, np.int64), np.zeros((0, 2), np.int64), [(min_page, min_page)])
    # candidate page sides (powers of two up to max_page): keep the packing of least total page area
    total = int((sizes[:, 0] * sizes[:, 1]).sum())
    best = None
    # start near the square side of the total area, but never above max_page (beyond 4·max_page² texels that
    # start was larger than every candidate, and no packing was tried)
    side = min(max_page, max(min_page, _pow2(int(np.sqrt(total))) // 2, _pow2(int(sizes.max()))))
    while side <= max_page:
        pg, off, used = _shelf_pack(sizes, side)
        ps = [(min(side, max(min_page, _pow2(w))), min(side, max(min_page, _pow2(h)))) for w, h in used]
        area = sum(w * h for w, h in ps) * (1 + 0.02 * len(ps))  # fewer pages when nearly equal
        if best is None or area < best[0]:
            best = (area, pg, off, ps)
        side *= 2
    _, pg, off, page_sizes = best
    areas = np.bincount(pg, weights=(sizes[:, 0] * sizes[:, 1]).astype(float), minlength=len(page_sizes))
    tri = charts.report.get("triangle_texels", 0.0)
    c_page = pg[:G][group] if C else np.zeros(0, np.int64)
    c_off = (off[:G][group] + charts.bbox[:, :2] - gbox[group, :2]) if C else np.zeros((0, 2), np.int64)
    P = Packing(c_page, c_off, page_sizes, fill_grid=fill_grid)
    if n_fill:
        P.fill_page = int(pg[-1])
        P.fill_offset = (int(off[-1, 0]), int(off[-1, 1]))
    page_px = float(sum(w * h for w, h in page_sizes))
    P.report = {"pages": len(page_sizes), "page_sizes": [list(s) for s in page_sizes], "rectangles": int(G),
                "occupancy_rectangles": float(areas.sum() / page_px),
                "occupancy_triangles": float(tri / page_px), "megatexels": page_px / 1e6}
    return P
