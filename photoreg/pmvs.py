"""The PMVS path (seed 000, "Seamless texture mapping of 3D point clouds"): a PMVS2 folder in, a textured mesh out.

Data flow::

    PMVS folder ──► points (.ply), patches (.patch), cameras (txt/ P), images (visualize/)
                    │
                    ├─ associate_patches   each PLY point ↔ its patch (cKDTree; a point already taken by
                    │                      a patch is not reused, so exact duplicates pair up one to one)
                    ├─ mesh_points         Poisson (density + distance trimming) / alpha shape / ball pivoting,
                    │                      optionally cropped by a bounding box — or any mesh the user gives
                    ├─ vertex_images       mesh vertex → PLY point(s) → patch → images where it is visible
                    ├─ face_candidates     the face's images: those seen by most of its vertices (all 3; else
                    │                      2 of 3, as in the seed; else 1), intersected with ray-cast visibility
                    ├─ select_pmvs_views   least cost C = w0 (1−|cos θ|) + w1 |b_q − B̄| + w2 d_center (the
                    │                      backend's cost selection on the candidates) or mrf / region / random
                    └─ texture_mesh        the shared backend: charts, atlas, leveling, blending, bake → OBJ / GLB

Study presets (the seed's six runs, §5): weights (0,0,0), (1,0,0), (0,1,0), (0,0,1), (1,1,1) and the
random-image baseline. The weights are normalized to sum 1; **(0,0,0) cannot be normalized**: as in
the seed ("each image that the facet was visible in was given a cost value of 0", "chooses one
arbitrarily") every candidate costs 0 and the face takes its first candidate image (lowest PMVS
index). The **random baseline** (seed figure A.6: "ignores whether the facet is visible in an image
or not") picks, per face, a uniformly random image among those whose frame contains the face's
projection (in front of the camera; no occlusion, orientation or patch test — an image the face
does not project into has no pixels to give it).

Held-out metric: texture from all views but one, render the textured mesh into the held-out
camera and compare with its photo (PSNR, SSIM) within the object's mask — pixels of the photo
brighter than a threshold (the Middlebury sets have a black background), morphologically cleaned —
and the pixels the mesh covers.

A folder without a ``.patch`` (a third party's run) still works: the candidates are the ray-cast
visibility alone (``candidates`` is reported as ``"raycast"``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera
from .config import bounded, check_bounds
from .errors import InputError, ReconstructionError
from .formats.pmvs import OrientedPoints, PatchSet, PmvsFolder, read_pmvs_folder
from .jsonio import json_default, strict_json
from .mesh import Mesh

__all__ = ["PmvsConfig", "Association", "PmvsResult", "STUDY_PRESETS", "associate_patches", "crop_points",
           "crop_mesh", "point_spacing", "mesh_points", "vertex_images", "face_candidates", "in_frame",
           "select_pmvs_views", "combine_candidates", "object_mask", "heldout_score", "texture_pmvs_data",
           "texture_pmvs", "run_study", "write_pmvs_outputs", "load_images"]

log = logging.getLogger(__name__)

#: the seed's six runs: name -> (method, weights)
STUDY_PRESETS: dict[str, tuple[str, tuple[float, float, float] | None]] = {
    "w000": ("cost", (0.0, 0.0, 0.0)),
    "w100": ("cost", (1.0, 0.0, 0.0)),
    "w010": ("cost", (0.0, 1.0, 0.0)),
    "w001": ("cost", (0.0, 0.0, 1.0)),
    "w111": ("cost", (1.0, 1.0, 1.0)),
    "random": ("random", None),
}
METHODS = ("cost", "mrf", "region", "random")
MESHERS = ("poisson", "alpha", "ball")


@dataclass
class PmvsConfig:
    """Options of the PMVS path (``[pmvs]`` table; the texturing options are ``texture``)."""

    option: str | None = None  # which models/<option>.* to use (default: the first with models)
    mesher: str = "poisson"  # "poisson" | "alpha" | "ball"
    #: Poisson octree depth (Open3D aborts the process below 2; beyond ~14 it runs for hours)
    poisson_depth: int = bounded(8, ge=2, le=14)
    density_quantile: float = bounded(0.05, ge=0, lt=1)  # Poisson: drop vertices of density below this quantile
    #: Poisson: drop vertices farther than this many point spacings from any point
    trim_spacing: float = bounded(4.0, gt=0)
    alpha_spacing: float = bounded(4.0, gt=0)  # alpha shape: alpha = this many median point spacings (or ``alpha``)
    alpha: float | None = bounded(None, gt=0)
    ball_spacing: tuple = (1.5, 3.0, 6.0)  # ball pivoting radii in median point spacings (or ``ball_radii``)
    ball_radii: tuple | None = None
    bbox: tuple | None = None  # ((xmin, ymin, zmin), (xmax, ymax, zmax)): crop points and mesh
    method: str = "mrf"  # "cost" | "mrf" | "region" | "random"
    weights: tuple = (1.0, 1.0, 1.0)  # cost weights (angle, brightness, centre distance), normalized to sum 1
    candidates: str = "both"  # "patch" | "raycast" | "both" (patch ∩ ray-cast, falling back to patch, then ray-cast)
    face_rule: str = "vote"  # "vote" (most vertices: 3, else 2, else 1) | "union" | "intersection"
    possibly_visible: bool = False  # also count the patches' possibly-visible images
    #: vertices not on a PMVS point take the union of this many nearest points' patches
    neighbours: int = bounded(4, ge=0)
    neighbour_spacing: float = bounded(3.0, gt=0)  # ... within this many point spacings
    #: patch ↔ point association: tolerance relative to the bounding-box diagonal
    match_tolerance: float = bounded(1e-5, gt=0)
    study: bool = False  # run the six presets (+ the configured method) with a held-out view
    study_runs: tuple | None = None  # names of the presets to run (default: all of STUDY_PRESETS)
    holdout: int | None = None  # index of the held-out view (default for the study: the last)
    #: grey level above which a held-out photo pixel belongs to the object
    object_threshold: int = bounded(20, ge=0, le=255)
    views: tuple | None = None  # indices of the cameras to use (default: all)
    seed: int = bounded(0, ge=0)
    texture: object = None  # photoreg.texture.TextureConfig (default: the backend's defaults)

    def __post_init__(self):
        check_bounds(self, "pmvs")


@dataclass
class Association:
    point_patch: np.ndarray  # (N,) patch index of each PLY point, -1 = none
    patch_point: np.ndarray  # (P,) point index of each patch, -1 = unmatched
    report: dict = field(default_factory=dict)


@dataclass
class PmvsResult:
    mesh: Mesh  # the untextured mesh
    textured: object  # photoreg.texture.TexturedResult (None when only the study ran)
    labels: np.ndarray | None
    report: dict
    study: list = field(default_factory=list)  # one dict per study run
    renders: dict = field(default_factory=dict)  # study run -> (render RGB, photo RGB, mask) in the held-out view


# ============================================================================================ association
def associate_patches(xyz: np.ndarray, patches: PatchSet, *, tol: float | None = None,
                      rel_tol: float = 1e-5) -> Association:
    """Associate every patch with its PLY point through a k-d tree (the seed's §4.3).

    Points with exactly the same coordinates (single precision: about 10 % in the seed's data) are
    handed out one per patch: a taken point is not reused, the next nearest untaken one within
    ``tol`` (default ``rel_tol`` × bounding-box diagonal) is chosen. The report counts duplicate
    points, unmatched patches and unmatched points.
    """
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    N, P = len(xyz), len(patches)
    if N == 0:
        raise InputError("no points to associate the patches with", field="points")
    diag = float(np.linalg.norm(np.ptp(np.vstack([xyz, patches.positions]) if P else xyz, axis=0)))
    tol = rel_tol * max(diag, 1e-300) if tol is None else float(tol)
    _, inv, cnt = np.unique(xyz, axis=0, return_inverse=True, return_counts=True)
    mult = cnt[inv.ravel()]
    kmax = int(min(N, max(2, cnt.max(initial=1) + 1)))
    tree = cKDTree(xyz)
    point_patch = np.full(N, -1, np.int64)
    patch_point = np.full(P, -1, np.int64)
    dist_max = 0.0
    if P:
        d, idx = tree.query(patches.positions, k=kmax)
        d = d.reshape(P, -1)
        idx = idx.reshape(P, -1)
        # fast path: the nearest point is within tol and no other patch has it as its nearest
        first = idx[:, 0]
        ok = d[:, 0] <= tol
        claims = np.bincount(first[ok], minlength=N)
        fast = ok & (claims[first] == 1)
        patch_point[fast] = first[fast]
        point_patch[first[fast]] = np.flatnonzero(fast)
        taken = point_patch >= 0
        if fast.any():
            dist_max = float(d[fast, 0].max())
        # the rest (duplicates), in patch order: the nearest untaken point within tol
        for p in np.flatnonzero(ok & ~fast):
            for j in range(idx.shape[1]):
                if d[p, j] > tol:
                    break
                q = idx[p, j]
                if not taken[q]:
                    taken[q] = True
                    patch_point[p] = q
                    point_patch[q] = p
                    dist_max = max(dist_max, float(d[p, j]))
                    break
            else:  # all kmax candidates taken: widen the search (more duplicates than expected)
                free = [q for q in sorted(tree.query_ball_point(patches.positions[p], tol)) if not taken[q]]
                if free:
                    q = free[0]
                    taken[q] = True
                    patch_point[p] = q
                    point_patch[q] = p
    rep = {"points": N, "patches": P, "matched": int((patch_point >= 0).sum()),
           "unmatched_patches": int((patch_point < 0).sum()), "unmatched_points": int((point_patch < 0).sum()),
           "points_with_duplicates": int((mult > 1).sum()), "duplicate_groups": int((cnt > 1).sum()),
           "max_multiplicity": int(cnt.max(initial=0)), "duplicate_fraction": float((mult > 1).mean()),
           "tolerance": tol, "max_match_distance": dist_max}
    if rep["unmatched_patches"]:
        log.warning("%d of %d patches have no PLY point within %.3g", rep["unmatched_patches"], P, tol)
    return Association(point_patch, patch_point, rep)


# ============================================================================================ meshing
def _bbox(bbox):
    if bbox is None:
        return None
    b = np.asarray(bbox, np.float64)
    if b.shape != (2, 3) or not (b[1] > b[0]).all():
        raise InputError(f"bounding box must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) with min < max; got "
                         f"{np.asarray(bbox).tolist()}", field="bbox")
    return b


def crop_points(points: OrientedPoints, bbox) -> tuple[OrientedPoints, np.ndarray]:
    """The points inside ``bbox`` and the indices they came from."""
    b = _bbox(bbox)
    keep = np.flatnonzero(((points.xyz >= b[0]) & (points.xyz <= b[1])).all(1))
    if not len(keep):
        raise InputError(f"no point inside the bounding box {b.tolist()}", field="bbox")

    def take(a):
        return None if a is None else a[keep]

    return OrientedPoints(points.xyz[keep], take(points.normals), take(points.colors), take(points.quality),
                          points.source), keep


def crop_mesh(mesh: Mesh, bbox) -> Mesh:
    """Faces with all three vertices inside ``bbox`` (unused vertices removed)."""
    b = _bbox(bbox)
    inside = ((mesh.vertices >= b[0]) & (mesh.vertices <= b[1])).all(1)
    return _submesh(mesh, inside[mesh.faces].all(1))


def _submesh(mesh: Mesh, keep_faces: np.ndarray) -> Mesh:
    faces = mesh.faces[keep_faces]
    used = np.unique(faces)
    remap = np.full(mesh.n_vertices, -1, np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(mesh.vertices[used], remap[faces],
                normals=None if mesh.normals is None else mesh.normals[used],
                colors=None if mesh.colors is None else mesh.colors[used], source=mesh.source)


def point_spacing(xyz: np.ndarray) -> float:
    """Median distance of a point to its nearest distinct neighbour (exact duplicates skipped)."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    if len(xyz) < 2:
        raise InputError(f"{len(xyz)} point(s): no spacing", field="points")
    k = min(len(xyz), 5)
    d, _ = cKDTree(xyz).query(xyz, k=k)
    d = np.where(d > 0, d, np.inf).min(1)
    d = d[np.isfinite(d)]
    if not len(d):
        raise InputError("all points coincide: no surface to reconstruct", field="points")
    return float(np.median(d))


def mesh_points(points: OrientedPoints, config: PmvsConfig | None = None, progress=None) -> tuple[Mesh, dict]:
    """Reconstruct a triangle mesh from the oriented points (Open3D), cropped by ``config.bbox``.

    * ``poisson``: screened Poisson at ``poisson_depth``; vertices below the ``density_quantile``
      of the densities, or farther from every point than ``trim_spacing`` point spacings (at least
      two octree cells), are removed (Poisson closes the surface; these trims cut away what no
      point supports).
    * ``alpha``: alpha shape with alpha = ``alpha`` or ``alpha_spacing`` × point spacing.
    * ``ball``: ball pivoting with radii ``ball_radii`` or ``ball_spacing`` × point spacing
      (PMVS normals, which face the cameras, orient the faces).
    Alpha shapes and ball pivoting keep the points as vertices (as in the seed's MeshLab mesh).
    """
    import open3d as o3d
    from scipy.spatial import cKDTree

    cfg = config or PmvsConfig()
    if cfg.mesher not in MESHERS:
        raise InputError(f"unknown mesher {cfg.mesher!r}; expected one of {', '.join(MESHERS)}", field="mesher")
    t0 = time.perf_counter()
    pts = points
    if cfg.bbox is not None:
        pts, _ = crop_points(points, cfg.bbox)
    if len(pts) < 4:
        raise ReconstructionError(f"{len(pts)} points: too few to mesh")
    off = 0.5 * (pts.xyz.min(0) + pts.xyz.max(0))
    xyz = pts.xyz - off
    spacing = point_spacing(xyz)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    normals = pts.normals
    if normals is None or cfg.mesher == "ball" and not np.isfinite(normals).all():
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
        normals = np.asarray(pcd.normals)
    else:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    rep: dict = {"mesher": cfg.mesher, "points": len(pts), "point_spacing": spacing}
    if progress is not None:
        progress(0, 1, f"meshing ({cfg.mesher})")
    if cfg.mesher == "poisson":
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # its FEMTree warnings
            m, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=int(cfg.poisson_depth))
        dens = np.asarray(dens)
        v = np.asarray(m.vertices)
        dist, _ = cKDTree(xyz).query(v)
        cell = 1.1 * float(np.ptp(xyz, axis=0).max()) / 2 ** int(cfg.poisson_depth)  # Open3D's scale 1.1
        reach = max(cfg.trim_spacing * spacing, 2.0 * cell)
        drop = (dens < np.quantile(dens, cfg.density_quantile)) | (dist > reach)
        rep.update(depth=int(cfg.poisson_depth), faces_untrimmed=len(m.triangles), trim_distance=reach,
                   vertices_trimmed=int(drop.sum()))
        m.remove_vertices_by_mask(drop)
    elif cfg.mesher == "alpha":
        alpha = float(cfg.alpha) if cfg.alpha is not None else cfg.alpha_spacing * spacing
        m = o3d.geometry.TriangleMesh.create_from_point_cloud_alpha_shape(pcd, alpha)
        rep["alpha"] = alpha
    else:
        radii = [float(r) for r in cfg.ball_radii] if cfg.ball_radii is not None else \
            [s * spacing for s in cfg.ball_spacing]
        m = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, o3d.utility.DoubleVector(radii))
        rep["radii"] = radii
    m.remove_degenerate_triangles()
    m.remove_duplicated_triangles()
    m.remove_unreferenced_vertices()
    mesh = Mesh(np.asarray(m.vertices) + off, np.asarray(m.triangles), source=f"{cfg.mesher}({pts.source})")
    if cfg.bbox is not None:
        mesh = crop_mesh(mesh, cfg.bbox)
    if mesh.n_faces == 0:
        raise ReconstructionError(f"{cfg.mesher} reconstruction of {len(pts)} points gave no faces; try another "
                                  "mesher or its parameters (alpha, radii, depth)")
    if cfg.mesher in ("alpha", "ball"):  # orient faces like the PMVS normals (towards the cameras)
        mesh = _orient_like(mesh, pts.xyz, normals)
    rep.update(faces=mesh.n_faces, vertices=mesh.n_vertices, time_s=round(time.perf_counter() - t0, 3))
    if progress is not None:
        progress(1, 1, f"meshing ({cfg.mesher})")
    return mesh, rep


def _orient_like(mesh: Mesh, xyz: np.ndarray, normals: np.ndarray) -> Mesh:
    """Flip faces whose normal disagrees with the nearest point normal."""
    from scipy.spatial import cKDTree

    cen = mesh.vertices[mesh.faces].mean(1)
    _, j = cKDTree(xyz).query(cen)
    flip = np.einsum("ij,ij->i", mesh.face_normals(), normals[j]) < 0
    f = mesh.faces.copy()
    f[flip] = f[flip][:, ::-1]
    return dataclasses.replace(mesh, faces=f)


# ============================================================================================ visibility from patches
def vertex_images(vertices: np.ndarray, xyz: np.ndarray, assoc: Association, patch_vis, *,
                  neighbours: int = 4, radius: float | None = None, exact_tol: float | None = None):
    """Images each mesh vertex is visible in, from the patches: sparse bool (V, n_images) and a report.

    A vertex on a PMVS point (within ``exact_tol``; all coincident points count, so duplicates
    pool their patches) takes that point's patch images; any other vertex (Poisson, or a mesh the
    user gives) takes the union over its ``neighbours`` nearest points within ``radius``.
    ``patch_vis`` is the (P, n_images) sparse matrix of :meth:`PatchSet.visibility_matrix`.
    """
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    Vn = len(vertices)
    n_img = patch_vis.shape[1]
    diag = float(np.linalg.norm(np.ptp(xyz, axis=0)))
    exact_tol = 1e-5 * diag if exact_tol is None else exact_tol
    spacing = point_spacing(xyz)
    radius = 3.0 * spacing if radius is None else radius
    tree = cKDTree(xyz)
    k = int(min(len(xyz), max(neighbours, 4)))
    d, idx = tree.query(vertices, k=k)
    d = d.reshape(Vn, -1)
    idx = idx.reshape(Vn, -1)
    exact = d[:, 0] <= exact_tol
    # exact vertices: every point at (nearly) the same place; others: the k nearest within radius
    use = np.where(exact[:, None], d <= exact_tol, (d <= radius) & (np.arange(d.shape[1]) < neighbours))
    rows = np.repeat(np.arange(Vn), use.sum(1))
    pts = idx[use]
    pat = assoc.point_patch[pts]
    ok = pat >= 0
    sel = sp.csr_matrix((np.ones(int(ok.sum()), np.float32), (rows[ok], pat[ok])), shape=(Vn, patch_vis.shape[0]))
    vi = (sel @ patch_vis.astype(np.float32)).tocsr()
    vi.data[:] = 1.0
    vi = vi.astype(bool)
    has = np.asarray(vi.sum(1)).ravel() > 0
    rep = {"vertices": Vn, "on_points": int(exact.sum()), "near_points": int((~exact & use.any(1)).sum()),
           "without_images": int((~has).sum()), "radius": radius, "images": n_img,
           "mean_images_per_vertex": float(np.asarray(vi.sum(1)).mean()) if Vn else 0.0}
    return vi, rep


def face_candidates(faces: np.ndarray, vert_img, rule: str = "vote") -> tuple[np.ndarray, dict]:
    """Candidate images of each face from its vertices' images: (F, n_images) bool and a report.

    ``vote`` (the seed): the images seen by all three vertices; where there are none, those seen
    by two (the seed's 4 % of faces "where only two of the three vertices were visible"); else by
    one. ``union``: any vertex; ``intersection``: all three only.
    """
    if rule not in ("vote", "union", "intersection"):
        raise InputError(f"unknown face rule {rule!r}; expected 'vote', 'union' or 'intersection'", field="face_rule")
    faces = np.asarray(faces, np.int64)
    vi = vert_img.tocsr().astype(np.int16)
    votes = (vi[faces[:, 0]] + vi[faces[:, 1]] + vi[faces[:, 2]]).toarray()
    best = votes.max(1) if votes.size else np.zeros(len(faces), np.int16)
    if rule == "vote":
        cand = (votes == best[:, None]) & (best[:, None] > 0)
    elif rule == "union":
        cand = votes > 0
    else:
        cand = votes == 3
    rep = {"rule": rule, "faces": len(faces), "faces_3_of_3": int((best == 3).sum()),
           "faces_2_of_3": int((best == 2).sum()), "faces_1_of_3": int((best == 1).sum()),
           "faces_without_candidates": int((~cand.any(1)).sum()),
           "mean_candidates": float(cand.sum(1).mean()) if len(faces) else 0.0}
    return cand, rep


def in_frame(mesh: Mesh, cameras) -> np.ndarray:
    """(F, V) bool: the face's three corners are in front of camera v and inside its frame."""
    F = mesh.n_faces
    out = np.zeros((F, len(cameras)), bool)
    X = mesh.vertices[mesh.faces].reshape(-1, 3)
    for v, cam in enumerate(cameras):
        uv, z = cam.project(X, return_depth=True)
        ok = (z > 0) & np.isfinite(uv).all(1)
        ok &= cam.in_image(np.where(np.isfinite(uv), uv, -1e9))
        out[:, v] = ok.reshape(F, 3).all(1)
    return out


# ============================================================================================ selection
def select_pmvs_views(vis, mesh: Mesh, candidates: np.ndarray, method: str, *, weights=(1.0, 1.0, 1.0),
                      frame: np.ndarray | None = None, texture_config=None, seed: int = 0) -> tuple[np.ndarray, dict]:
    """One view per face (-1: none): the backend's selection restricted to ``candidates``, or random.

    ``vis`` is the backend's :class:`~photoreg.texture.Visibility` of ``mesh`` (it supplies cos θ,
    the centre distance and the image brightness of the cost). ``method="cost"`` with all-zero
    ``weights`` takes the first candidate (see the module docstring); ``"random"`` draws among the
    views in whose ``frame`` (see :func:`in_frame`) the face lies.
    """
    from .texture import TextureConfig, select_views

    tc = texture_config or TextureConfig()
    if method not in METHODS:
        raise InputError(f"unknown view selection method {method!r}; expected one of {', '.join(METHODS)}",
                         field="method")
    cand = np.asarray(candidates, bool)
    F, V = cand.shape
    if method == "random":
        if frame is None:
            raise InputError("random selection needs the in-frame matrix", field="frame")
        rng = np.random.default_rng(seed)
        n = frame.sum(1)
        r = np.floor(rng.random(F) * np.maximum(n, 1)).astype(np.int64)
        order = np.cumsum(frame, axis=1) - 1  # rank of each in-frame view
        hit = frame & (order == r[:, None])
        labels = np.where(n > 0, hit.argmax(1), -1)
        return labels, {"method": "random", "faces_per_view": np.bincount(labels[labels >= 0], minlength=V).tolist(),
                        "unseen_faces": int((labels < 0).sum()), "seed": seed}
    w = np.asarray(weights, np.float64)
    if w.shape != (3,) or (w < 0).any() or not np.isfinite(w).all():
        raise InputError(f"cost weights must be 3 non-negative numbers; got {list(np.ravel(weights))}",
                         field="weights")
    if method == "cost" and w.sum() == 0:
        labels = np.where(cand.any(1), cand.argmax(1), -1)
        return labels, {"method": "cost", "weights": [0.0, 0.0, 0.0], "rule": "first candidate (all costs 0)",
                        "faces_per_view": np.bincount(labels[labels >= 0], minlength=V).tolist(),
                        "unseen_faces": int((labels < 0).sum())}
    vis_c = dataclasses.replace(vis, visible=cand)
    return select_views(vis_c, mesh, method=method, smoothness=tc.smoothness, cost_weights=tuple(w.tolist()),
                        region_angle_deg=tc.region_angle_deg, seed=seed)


def combine_candidates(patch_cand: np.ndarray | None, ray_vis: np.ndarray, mode: str) -> tuple[np.ndarray, dict]:
    """Candidates from the patches, the ray casting or both (intersection with fall-backs)."""
    if mode not in ("patch", "raycast", "both"):
        raise InputError(f"unknown candidates mode {mode!r}; expected 'patch', 'raycast' or 'both'",
                         field="candidates")
    if patch_cand is None or mode == "raycast":
        return ray_vis.copy(), {"mode": "raycast", "faces": int(len(ray_vis))}
    if mode == "patch":
        return patch_cand.copy(), {"mode": "patch", "faces": int(len(ray_vis))}
    both = patch_cand & ray_vis
    has_b = both.any(1)
    has_p = patch_cand.any(1)
    out = np.where(has_b[:, None], both, np.where(has_p[:, None], patch_cand, ray_vis))
    return out, {"mode": "both", "faces": int(len(ray_vis)), "faces_both": int(has_b.sum()),
                 "faces_patch_only": int((~has_b & has_p).sum()),
                 "faces_raycast_only": int((~has_p & ray_vis.any(1)).sum()),
                 "faces_none": int((~out.any(1)).sum())}


# ============================================================================================ held-out metric
def object_mask(photo_bgr: np.ndarray, threshold: int = 20) -> np.ndarray:
    """Pixels of the object in a photo with a black background: grey > threshold, opened, speckles dropped.

    Holes are not filled: the background seen between the temple's columns is not the object.
    """
    import cv2

    g = photo_bgr if photo_bgr.ndim == 2 else cv2.cvtColor(np.asarray(photo_bgr)[..., :3], cv2.COLOR_BGR2GRAY)
    m = (g > threshold).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n > 1:  # keep components of at least 1 % of the largest (drops speckles)
        big = stats[1:, cv2.CC_STAT_AREA]
        keep = np.flatnonzero(big >= 0.01 * big.max()) + 1
        m = np.isin(lab, keep).astype(np.uint8)
    return m > 0


def heldout_score(textured: Mesh, camera: Camera, photo_bgr: np.ndarray, obj_mask: np.ndarray | None = None,
                  *, ssim: bool = True):
    """PSNR / SSIM of the textured mesh rendered into ``camera`` against its photo, within
    ``obj_mask`` ∩ the pixels the mesh covers. Returns (metrics dict, render, photo, mask)."""
    from .texture import heldout_metrics
    from .texture.metrics import _ssim, psnr

    m = heldout_metrics(textured, camera, photo_bgr, ssim=False, return_images=True)
    ims = m.pop("_images")
    cov = ims["mask"]
    mask = cov & obj_mask if obj_mask is not None else cov
    if not mask.any():
        raise InputError("the textured mesh covers no pixel of the object in the held-out view")
    out = {"eval_pixels": int(mask.sum()), "psnr": float(psnr(ims["render"], ims["photo"], mask)),
           "psnr_colour_fit": float(psnr(ims["fitted"], ims["photo"], mask))}
    if obj_mask is not None:
        out["object_pixels"] = int(obj_mask.sum())
        out["object_coverage"] = float((cov & obj_mask).sum() / max(1, obj_mask.sum()))
        out["covered_outside_object"] = int((cov & ~obj_mask).sum())
    if ssim:
        out["ssim"] = float(_ssim(ims["render"], ims["photo"], mask))
    return out, ims["render"], ims["photo"], mask


# ============================================================================================ orchestration
def load_images(data: PmvsFolder) -> list[np.ndarray]:
    """The visualize/ images of a PMVS folder as OpenCV loads them (BGR)."""
    import cv2

    from .formats import read_image

    out = []
    for cam, p in zip(data.cameras, data.image_paths):
        if p is None:
            raise InputError(f"no visualize/ image for camera {cam.name!r}", path=data.root / "visualize")
        out.append(read_image(p, "PMVS image", cv2.IMREAD_COLOR))
    return out


class _Prepared:
    """Everything a texturing run on a subset of the views needs (shared across study runs)."""

    def __init__(self, mesh, cameras, images, patch_cand, cfg, tc, progress):
        from .texture import prepare_views, visibility

        self.mesh, self.cameras, self.images = mesh, cameras, images
        views = prepare_views(cameras, images)
        self.vis = visibility(mesh, views, depth_max_side=tc.depth_max_side, depth_tolerance=tc.depth_tolerance,
                              progress=progress)
        self.cand, self.cand_rep = combine_candidates(patch_cand, self.vis.visible,
                                                      cfg.candidates if patch_cand is not None else "raycast")
        self.frame = in_frame(mesh, views.cameras)


def _run(prep: _Prepared, method: str, weights, cfg: PmvsConfig, tc, progress):
    from .texture import texture_mesh

    labels, srep = select_pmvs_views(prep.vis, prep.mesh, prep.cand, method, weights=weights, frame=prep.frame,
                                     texture_config=tc, seed=cfg.seed)
    res = texture_mesh(prep.mesh, prep.cameras, prep.images, tc, progress, labels=labels, vis=prep.vis)
    res.report["selection"] = srep
    return labels, res


def texture_pmvs_data(data: PmvsFolder, config: PmvsConfig | None = None, *, mesh: Mesh | None = None,
                      images: list | None = None, progress=None) -> PmvsResult:
    """Texture a PMVS model (data objects in, data objects out); see the module docstring."""
    from .texture import TextureConfig

    cfg = config or PmvsConfig()
    tc = cfg.texture if cfg.texture is not None else TextureConfig()
    if cfg.method not in METHODS:
        raise InputError(f"unknown view selection method {cfg.method!r}; expected one of {', '.join(METHODS)}",
                         field="method")
    t0 = time.perf_counter()
    report: dict = {"folder": data.report}
    if images is None:
        images = load_images(data)
    # 1. patches ↔ points
    patch_vis = assoc = None
    pts = data.points
    if data.patches is not None:
        assoc = associate_patches(pts.xyz, data.patches, rel_tol=cfg.match_tolerance)
        report["association"] = assoc.report
        patch_vis = data.patches.visibility_matrix(data.image_ids, possibly=cfg.possibly_visible)
    # 2. mesh
    if mesh is None:
        mesh, report["meshing"] = mesh_points(pts, cfg, progress)
    else:
        report["meshing"] = {"mesher": "given", "source": mesh.source, "faces": mesh.n_faces,
                             "vertices": mesh.n_vertices}
        if cfg.bbox is not None:
            mesh = crop_mesh(mesh, cfg.bbox)
            report["meshing"]["faces_after_crop"] = mesh.n_faces
    if mesh.n_faces == 0:
        raise InputError("the mesh has no faces (after cropping)", path=mesh.source or None)
    # 3. per-face candidates from the patches
    patch_cand = None
    if patch_vis is not None:
        vimg, report["vertex_images"] = vertex_images(
            mesh.vertices, pts.xyz, assoc, patch_vis, neighbours=cfg.neighbours,
            radius=cfg.neighbour_spacing * point_spacing(pts.xyz))
        patch_cand, report["face_candidates"] = face_candidates(mesh.faces, vimg, cfg.face_rule)
    cams, ims = list(data.cameras), list(images)
    if cfg.views is not None:
        sel = [int(i) for i in cfg.views]
        if not sel or min(sel) < 0 or max(sel) >= len(cams):
            raise InputError(f"views must be indices of the {len(cams)} cameras; got {list(cfg.views)}",
                             field="views")
        cams, ims = [cams[i] for i in sel], [ims[i] for i in sel]
        if patch_cand is not None:
            patch_cand = patch_cand[:, sel]
        report["views"] = sel
    result = PmvsResult(mesh, None, None, report)
    # 4. the requested texturing, on all views
    if not cfg.study:
        prep = _Prepared(mesh, cams, ims, patch_cand, cfg, tc, progress)
        report["candidates"] = prep.cand_rep
        labels, res = _run(prep, cfg.method, cfg.weights, cfg, tc, progress)
        result.textured, result.labels = res, labels
        report["texture"] = res.report
        if cfg.holdout is not None:
            log.warning("holdout is used by the study only; the texture uses every view")
    else:
        result.study, result.renders, last = run_study(mesh, cams, ims, patch_cand, cfg, tc, progress=progress,
                                                       report=report)
        result.textured, result.labels = last, last.labels  # the configured method's run (without the held-out view)
        report["texture"] = last.report
    report["time_s"] = round(time.perf_counter() - t0, 3)
    return result


def run_study(mesh: Mesh, cameras, images, patch_cand, cfg: PmvsConfig, tc, *, progress=None, report=None):
    """The seed's six runs plus the configured method, textured without the held-out view and
    scored in it. Returns (runs, renders, the configured method's TexturedResult)."""
    V = len(cameras)
    if V < 2:
        raise InputError("the study needs at least two views (one is held out)", field="holdout")
    h = V - 1 if cfg.holdout is None else int(cfg.holdout)
    if not 0 <= h < V:
        raise InputError(f"held-out view {h} is not one of the {V} views", field="holdout")
    keep = [i for i in range(V) if i != h]
    cand = patch_cand[:, keep] if patch_cand is not None else None
    prep = _Prepared(mesh, [cameras[i] for i in keep], [images[i] for i in keep], cand, cfg, tc, progress)
    omask = object_mask(images[h], cfg.object_threshold)
    if report is not None:
        report["candidates"] = prep.cand_rep
        report["study_holdout"] = {"index": h, "name": cameras[h].name, "object_pixels": int(omask.sum())}
    runs, renders = [], {}
    names = list(STUDY_PRESETS) if cfg.study_runs is None else list(cfg.study_runs)
    unknown = [n for n in names if n not in STUDY_PRESETS]
    if unknown:
        raise InputError(f"unknown study run(s) {unknown}; expected some of {', '.join(STUDY_PRESETS)}",
                         field="study_runs")
    plan = [(n, STUDY_PRESETS[n]) for n in names]
    plan.append((f"{cfg.method}_default" if cfg.method != "cost" else "cost_config",
                 (cfg.method, tuple(cfg.weights))))
    for name, (method, w) in plan:
        t = time.perf_counter()
        labels, res = _run(prep, method, w if w is not None else (1.0, 1.0, 1.0), cfg, tc, None)
        m, render, photo, mask = heldout_score(res.mesh, cameras[h], images[h], omask)
        runs.append({"name": name, "method": method, "weights": None if w is None else list(w),
                     "holdout": h, **m, "seam_edges": res.report["selection"].get("seam_edges"),
                     "charts": res.report["charts"]["charts"], "pages": res.report["packing"]["page_sizes"],
                     "time_s": round(time.perf_counter() - t, 2)})
        renders[name] = (render, photo, mask)
        log.info("study %s: PSNR %.2f dB", name, m["psnr"])
        if progress is not None:
            progress(len(runs), len(plan), f"study {name}")
    return runs, renders, res


def texture_pmvs(folder, config: PmvsConfig | None = None, *, mesh: Mesh | None = None, progress=None) -> PmvsResult:
    """Read a PMVS folder and texture it (:func:`texture_pmvs_data`)."""
    cfg = config or PmvsConfig()
    data = read_pmvs_folder(folder, cfg.option)
    return texture_pmvs_data(data, cfg, mesh=mesh, progress=progress)


def write_pmvs_outputs(result: PmvsResult, out_dir, *, name: str = "textured") -> dict:
    """Write ``<name>.obj`` (+ .mtl + PNG pages), ``<name>.glb``, ``mesh.ply``, ``report.json`` and, for a
    study, ``study.json`` and held-out comparison PNGs; every file atomically. Returns {what: path}."""
    import json

    import cv2

    from .formats.cameras import atomic_write
    from .mesh import write_mesh
    from .outputs import output_set
    from .texture import export_glb, export_obj

    out = Path(out_dir)
    paths = {}
    with output_set(out, "pmvs") as tmp:  # one set: a failure part-way leaves none of it
        write_mesh(tmp / "mesh.ply", result.mesh)
        paths["mesh"] = tmp / "mesh.ply"
        if result.textured is not None:
            paths["obj"] = export_obj(result.textured.mesh, tmp / f"{name}.obj")
            paths["glb"] = export_glb(result.textured.mesh, tmp / f"{name}.glb")
        if result.study:
            paths["study"] = atomic_write(tmp / "study.json", json.dumps(strict_json(result.study), indent=2,
                                                                            default=json_default))
            for k, (render, photo, mask) in result.renders.items():
                img = np.concatenate([photo, np.where(mask[..., None], render, 0.3 * photo)], axis=1)
                ok, buf = cv2.imencode(".png", np.clip(img[..., ::-1], 0, 255).astype(np.uint8))
                if ok:
                    paths[f"heldout_{k}"] = atomic_write(tmp / f"heldout_{k}.png", buf.tobytes())
        paths["report"] = atomic_write(tmp / "report.json", json.dumps(strict_json(result.report), indent=2,
                                                                         default=json_default))
    return {k: out / Path(v).name for k, v in paths.items()}
