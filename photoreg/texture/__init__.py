"""Texturing backend: visibility → view selection → charts → atlas → bake → level/blend → export.

Used by the scan path, the wall path and the PMVS path::

    from photoreg.texture import texture_mesh, TextureConfig
    res = texture_mesh(mesh, cameras, images, TextureConfig(selection="mrf"))
    res.mesh          # Mesh with uvs / face_uvs / face_material / textures (RGB pages)
    res.report        # figures of every stage (faces, charts, pages, occupancy, seams, times, memory)

Stages: :func:`prepare_views` (RGB, undistortion) → :func:`visibility` (ray-cast depth maps,
occlusion test, photometric outlier removal) → :func:`select_views` (``"mrf"`` default with the
seed-000 cost as data term, ``"cost"``, ``"region"``) → :func:`build_charts` (connected faces of
one view, UVs = projections) → :func:`pack_charts` (power-of-two pages ≤ ``max_page``) → colour
(:func:`view_gains`, :func:`level_seams`, :func:`blend`) → :func:`bake` → export.

``images`` are as OpenCV loads them (BGR uint8/uint16, or grey). Every stage is also a function
of its own (:func:`visibility`, :func:`select_views`, :func:`build_charts`, :func:`pack_charts`,
:func:`bake`, :func:`level_seams`, :func:`blend`, :func:`adjust_seams`, :func:`apply_uv_edits`,
:func:`export_obj`, :func:`export_glb`, :func:`heldout_metrics`, :func:`seam_score`).
Faces no view sees keep a filled colour; nothing is ever deleted.
"""

from __future__ import annotations

import logging
import resource
import time
from dataclasses import dataclass, field

import numpy as np

from ..config import bounded, check_bounds
from ..errors import InputError
from ..mesh import Mesh
from .adjust import _check_edit, adjust_seams, apply_uv_edits, read_uv_edits
from .atlas import Charts, Packing, build_charts, pack_charts
from .bake import bake, face_colors, fill_colors, make_frames, vertex_colors
from .blend import apply_view_gains, blend, level_seams, view_gains
from .export import export_glb, export_obj
from .metrics import heldout_metrics, render_textured, seam_score
from .selection import select_views
from .visibility import Views, Visibility, face_adjacency, prepare_views, visibility

__all__ = ["TextureConfig", "TexturedResult", "texture_mesh", "visibility", "prepare_views", "select_views",
           "view_gains", "apply_view_gains",
           "build_charts", "pack_charts", "bake", "level_seams", "blend", "adjust_seams", "apply_uv_edits",
           "read_uv_edits", "export_obj", "export_glb", "heldout_metrics", "render_textured", "seam_score",
           "face_adjacency", "Views", "Visibility", "Charts", "Packing"]

log = logging.getLogger(__name__)


@dataclass
class TextureConfig:
    """Options of :func:`texture_mesh` (the ``[texture]`` table of a project configuration)."""

    selection: str = "mrf"  # "mrf" | "cost" | "region"
    smoothness: float = bounded(0.1, ge=0)  # MRF Potts weight per shared edge (data term is in [0, 1] per face)
    mrf_data: str = "cost"  # MRF data term: "cost" (the seed-000 cost), "gmi" (area × sharpness) or "area"
    cost_weights: tuple = (1.0, 1.0, 1.0)  # seed-000 weights (angle, brightness, centre distance)
    region_angle_deg: float = bounded(30.0, gt=0, le=180)  # seed-001 smoothness constraint of the region growing
    texel_scale: float = 1.0  # texels per photo pixel
    max_texels: float = bounded(4.0e8, gt=0)  # the texel scale is lowered until the charts fit this many texels
    max_page: int = 8192  # page side limit (power of two)
    padding: int = bounded(4, ge=0)  # gutter of real image content around every chart, texels
    depth_max_side: int = bounded(1024, ge=16)  # resolution of the visibility depth maps
    depth_tolerance: float = bounded(0.01, gt=0)  # relative depth tolerance of the occlusion test
    level: bool = True  # global seam leveling (per-chart gain/offset along seams)
    view_gains: bool = True  # with level: first bring every photo to a common exposure / white balance
    blend: bool = True  # multi-band blending across seams
    #: pyramid levels of the reduced frames: the lowest band mixes over ~2^(levels+2) texels
    blend_levels: int = bounded(5, ge=1)
    #: the blend is computed on frames reduced this many times (cost ∝ 1/downscale²)
    blend_downscale: int = bounded(6, ge=1)
    adjust: bool = False  # automatic local misalignment correction along seams
    adjust_radius_px: float = bounded(40.0, gt=0)  # influence radius of the automatic correction (photo pixels)
    adjust_max_shift_px: float = bounded(6.0, gt=0)  # larger estimated shifts are rejected as outliers
    uv_edits: list = field(default_factory=list)  # manual edits: [{point, displacement|pixels, radius, view?}]
    fill_cell: int = bounded(4, ge=1)  # texels of the cell of a face no view sees (≥ 2: colours interpolated over it)
    seed: int = bounded(0, ge=0)

    def __post_init__(self):
        check_bounds(self)
        for i, e in enumerate(self.uv_edits):
            _check_edit(e, i)
        for name, valid in (("selection", ("mrf", "cost", "region")), ("mrf_data", ("cost", "gmi", "area"))):
            if getattr(self, name) not in valid:
                raise InputError(f"{getattr(self, name)!r} is not one of {list(valid)}", field=name)
        mp = self.max_page
        if not isinstance(mp, int) or mp < 256 or mp & (mp - 1):
            raise InputError(f"max_page must be a power of two ≥ 256, got {mp}", field="max_page")
        if not 0 < self.texel_scale <= 4:
            raise InputError(f"texel_scale must be in (0, 4], got {self.texel_scale}", field="texel_scale")


@dataclass
class TexturedResult:
    mesh: Mesh
    report: dict
    labels: np.ndarray | None = None
    charts: Charts | None = None
    packing: Packing | None = None


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def texture_mesh(mesh: Mesh, cameras, images, config: TextureConfig | None = None, progress=None, *,
                 bgr: bool = True, labels: np.ndarray | None = None, vis: Visibility | None = None) -> TexturedResult:
    """Texture ``mesh`` from posed photos. See the module docstring.

    ``labels`` (F,) int, a view index per face (-1: none), replaces the view selection (callers
    with their own candidates or study baselines, e.g. the PMVS path). ``vis``, a
    :func:`visibility` of this mesh in these views computed before, skips the ray casting.
    """
    cfg = config or TextureConfig()
    if mesh.n_faces == 0:
        raise InputError("mesh has no faces to texture", path=mesh.source or None)
    times: dict = {}
    t0 = time.perf_counter()

    def lap(name, t):
        times[name] = round(time.perf_counter() - t, 3)
        return time.perf_counter()

    t = time.perf_counter()
    views = prepare_views(cameras, images, bgr=bgr)
    t = lap("prepare", t)
    if vis is None:
        vis = visibility(mesh, views, depth_max_side=cfg.depth_max_side, depth_tolerance=cfg.depth_tolerance,
                         progress=progress)
    elif vis.visible.shape != (mesh.n_faces, len(views)):
        raise InputError(f"the given visibility is {vis.visible.shape}; expected ({mesh.n_faces}, {len(views)})",
                         field="vis")
    t = lap("visibility", t)
    pairs, edges = face_adjacency(mesh.faces)
    if labels is None:
        labels, sel_rep = select_views(vis, mesh, pairs, method=cfg.selection, smoothness=cfg.smoothness,
                                       cost_weights=cfg.cost_weights, region_angle_deg=cfg.region_angle_deg,
                                       mrf_data=cfg.mrf_data, seed=cfg.seed)
    else:
        labels = np.asarray(labels, np.int64)
        if labels.shape != (mesh.n_faces,) or labels.min(initial=0) < -1 or labels.max(initial=-1) >= len(views):
            raise InputError(f"labels must be {mesh.n_faces} view indices in [-1, {len(views)}); got shape "
                             f"{labels.shape}", field="labels")
        sel_rep = {"method": "given", "unseen_faces": int((labels < 0).sum())}
    if not (labels >= 0).any():
        raise InputError(f"no photo sees any face of the mesh ({mesh.n_faces} faces, {len(views)} photo(s)); check "
                         "the face orientation (normals facing the cameras) and the cameras (poses, image sizes)",
                         path=mesh.source or None)
    t = lap("selection", t)

    # texel scale: lower it until the chart rectangles fit the texel budget
    scale = cfg.texel_scale
    uv_off = None
    if cfg.uv_edits:
        uv_off = apply_uv_edits(mesh, labels, views.cameras, cfg.uv_edits)
    adj_rep = {}
    if cfg.adjust:
        pre = build_charts(mesh, labels, views.cameras, pairs, scale=1.0, padding=0)
        auto, adj_rep = adjust_seams(mesh, pre, views.images, views.cameras, pairs, edges,
                                     radius_px=cfg.adjust_radius_px, max_shift_px=cfg.adjust_max_shift_px)
        uv_off = auto if uv_off is None else uv_off + auto
        t = lap("adjust", t)
    for _ in range(16):
        charts = build_charts(mesh, labels, views.cameras, pairs, scale=scale, padding=cfg.padding,
                              uv_offsets=uv_off)
        need = charts.report["chart_texels"]
        side = int((charts.bbox[:, 2:] - charts.bbox[:, :2]).max()) if charts.n_charts else 0
        if need <= cfg.max_texels and side <= cfg.max_page:
            break
        f = 0.95
        if need > cfg.max_texels:
            f = min(f, np.sqrt(cfg.max_texels / max(need, 1)))
        if side > cfg.max_page:  # the padding (and the rounding) does not scale with the texels
            fixed = 2 * cfg.padding + 2
            f = min(f, max(cfg.max_page - fixed, 1) / max(side - fixed, 1))
        scale *= f
        log.info("texel scale lowered to %.3f to fit %.0f texels / pages of %d", scale, cfg.max_texels, cfg.max_page)
    t = lap("charts", t)
    n_fill = int((charts.face_chart < 0).sum())
    # charts of one view may share atlas rectangles unless the bake applies per-chart gains
    packing = pack_charts(charts, max_page=cfg.max_page, n_fill=n_fill, fill_cell=cfg.fill_cell,
                          merge=cfg.blend or not cfg.level)
    t = lap("pack", t)
    vg_rep = {}
    if cfg.level and cfg.view_gains:
        vg, vg_rep = view_gains(vis)
        views.images = apply_view_gains(views.images, vg)
        t = lap("view_gains", t)
    frames = make_frames(views.images, scale)
    cams_s = [c.scaled(scale) if scale != 1.0 else c for c in views.cameras]
    t = lap("frames", t)
    gains, lvl_rep = None, {}
    if cfg.level:
        gains, lvl_rep = level_seams(mesh, charts, frames, pairs, edges)
        t = lap("level", t)
    blend_rep = {}
    corrections = None
    if cfg.blend:
        corr, blend_rep = blend(mesh, charts, frames, cams_s, labels, gains=gains, levels=cfg.blend_levels,
                                  downscale=cfg.blend_downscale, depth_tolerance=cfg.depth_tolerance,
                                  progress=progress)
        corrections = (corr, cfg.blend_downscale)
        bake_gains = None
        t = lap("blend", t)
    else:
        bake_gains = gains
    col = face_colors(charts, frames, bake_gains, corrections)
    fill = fill_colors(col, pairs)
    t = lap("fill", t)
    out = bake(mesh, charts, packing, frames, fill=fill, fill_vertex=vertex_colors(mesh.faces, fill, mesh.n_vertices),
               fill_cell=cfg.fill_cell, gains=bake_gains, corrections=corrections, progress=progress)
    t = lap("bake", t)
    seams = seam_score(out, charts.face_chart, pairs, edges)
    t = lap("seam_score", t)
    times["total"] = round(time.perf_counter() - t0, 3)
    report = {"faces": mesh.n_faces, "vertices": mesh.n_vertices, "views": len(views),
              "views_undistorted": [views.names[i] for i in views.undistorted],
              "visibility": vis.report, "selection": sel_rep, "charts": charts.report, "packing": packing.report,
              "view_gains": vg_rep, "leveling": lvl_rep, "blending": blend_rep, "adjust": adj_rep, "seams": seams,
              "faces_filled": n_fill, "faces_dropped": 0, "texel_scale": scale,
              "uv_edits": len(cfg.uv_edits), "times_s": times, "peak_rss_mb": round(_peak_rss_mb(), 1)}
    return TexturedResult(out, report, labels, charts, packing)
