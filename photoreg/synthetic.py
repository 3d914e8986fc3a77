"""Deterministic synthetic scenes with exact ground truth: a painted grotto and a painted wall.

A scene is a textured triangle mesh (the *truth*), a simulated terrestrial laser scan of it and a
set of photographs rendered from it by ray casting, all generated from one integer ``seed``
(the same seed gives bit-identical arrays). It is the ground-truth backbone of the tests of the
renderer, matching, resection, SfM registration and texturing, and of ``photoreg demo``.

Conventions (those of :mod:`photoreg.camera` and :mod:`photoreg.scan`, plus):

* **World frame = scan frame**: metres, z up. Scan points, cameras, the mesh and the feature
  points are all expressed in it. The scanner station is a levelled instrument at a known
  position with a yaw; ``station`` is its 4×4 scanner→world transform.
* **Cameras**: world→camera ``x_cam = R X + t``, OpenCV pixel centres ((0, 0) is the centre of
  the top-left pixel), OpenCV distortion ``(k1, k2, p1, p2, k3)``. A photo is rendered for the
  *distorted* image: each pixel (or supersample) is unprojected through the distortion
  (:meth:`Camera.pixels_to_normalized`) and the ray is cast against the mesh (Open3D
  ``RaycastingScene``), so geometry, occlusion and distortion are exact (float32 ray casting:
  hit points reproject to their pixel centres within 1e-4 px, 99th percentile).
* **Scan grid**: row ``r`` has elevation ``el_top - r * step`` and column ``c`` azimuth
  ``az_start - c * step`` in the scanner frame (azimuth counter-clockwise from the scanner x
  axis seen from above, elevation up from the horizontal plane, so columns run *clockwise*
  and a (row, column) image looks like a picture seen from the instrument). Rays with no
  return are not stored. A point is ``station_centre + (r_true + noise) * direction``; its local
  (scanner-frame) coordinates are rounded to float32 as an E57 file stores them.
* **Texture**: one atlas page (RGB in ``mesh.textures[0]``), UVs per face corner in the OBJ
  convention of :mod:`photoreg.mesh` (v up). Texture values are sRGB-encoded albedo; the
  renderer works in linear light. The atlas's fourth channel (``scene.atlas[..., 3]``, not in
  the mesh) is the surface's near-infrared reflectance ``ρ`` (linear, 0..1): red-weighted
  ``0.70 R + 0.20 G + 0.10 B`` for plaster and stone, darkened by moisture (× ``1 - 0.6 m``; water
  absorbs NIR while the visible albedo darkens by only 10 %) and by a binder variation invisible
  in RGB; pigments use ``0.75 R + 0.05 G + 0.20 B`` and let 35 % of the plaster beneath show
  through (paint layers are partly transparent in NIR, as in IR reflectography).
* **Scan intensity** (``intensity_mode``): ``I = q(ρ) · cos(incidence) + noise``, clipped to
  [0, 1] (E57 reflectance-like float32), with ``q(ρ) = ρ^0.55`` for ``"nir"`` and
  ``q = 0.1 + 0.85 sin(π min(ρ^0.55 / 0.9, 1))`` (dark *and* bright surfaces return little) for
  ``"nonmonotone"``. ``ρ`` is prefiltered over the beam footprint (range × angular step).
* **Photo formation** (linear light): ``albedo × E`` with the irradiance ``E = ambient · AO + diffuse ·
  max(0, n·l) · (d_ref / d)^falloff · visibility`` of one static spherical lamp (soft shadows, ambient
  occlusion), baked into a light map (≈ 2 cm texels, same UVs as the albedo); box-filtered over
  ``supersample²`` samples per pixel with footprint-prefiltered texture, lens blur (Gaussian,
  σ = 0.5 px), then × exposure × white balance × vignetting ``1 - v r²`` (``r`` = distance to the
  principal point over the half-diagonal), + Gaussian shot/read noise, sRGB encoding, 8 bit, JPEG
  (quality 92). ``scene.photos[i]`` is the *decoded JPEG*, identical to what
  :meth:`SyntheticScene.save` writes. Lighting is static, so every photo sees the same shading.

Paintings (scikit-image's bundled pictures) are placed on the walls inside a dark painted frame
with a small black-and-white survey target (a 2×2 checker) centred on each outer frame corner.
Those corners are the ``feature_points``: exact points of the mesh (the corner's UV located in
the mesh's UV triangles, 3-D point interpolated there), and X-junctions in the images, so
:func:`cv2.cornerSubPix` finds them without the bias it has on L-corners. Edges are painted
with a linear ramp two texels wide, so that bilinear texture filtering puts the 50 % level
exactly on the edge.

Main API: :func:`make_grotto`, :func:`make_wall`, :class:`SyntheticScene` (``render_photo``,
``render_radiance``, ``true_depth``, ``cast_camera``, ``visible``, ``surface_attributes``,
``simulate_scan``, ``save``), :func:`load_ground_truth`, :func:`write_scan_file`,
:func:`grid_image`. Generation runs textures and photos on a small thread pool (results do not
depend on it). Timings of the last build are in ``scene.timings`` (not in the saved metadata,
which is deterministic).
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import threading
import time
import types
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera, look_at_rotation
from .errors import InputError
from .mesh import Mesh, write_mesh
from .scan import Scan

__all__ = ["SyntheticScene", "GroundTruth", "DisplacementField", "make_grotto", "make_wall", "load_ground_truth",
           "write_scan_file", "grid_image", "PAINTING_IMAGES"]

log = logging.getLogger(__name__)

#: scikit-image pictures used as paintings (all bundled with the wheel, no download).
PAINTING_IMAGES = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "hubble_deep_field")

_STREAMS = {"geometry": 1, "texture": 2, "scan": 3, "cameras": 4, "photos": 5, "intrinsics": 6}
_PAD = 6  # minimum texels of padding around every chart of the atlas (content continues into it)
_CHUNK = 1 << 20  # rays per ray-casting batch
_GT_FORMAT = "photoreg-synthetic-ground-truth"


def _rng(seed: int, stream: str, *extra: int) -> np.random.Generator:
    """Independent deterministic stream per component, so changing one part leaves the others."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), _STREAMS[stream], *map(int, extra)]))


# ----------------------------------------------------------------------------- colour helpers
def _srgb_to_linear(x):
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _linear_to_srgb(x):
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


_LUT_LINEAR = _srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)
_LUT_SRGB16 = np.clip(_linear_to_srgb((np.arange(65536, dtype=np.float32) + 0.5) / 65535) * 255 + 0.5, 0,
                      255).astype(np.uint8)


@functools.lru_cache(maxsize=16)
def _painting_image(name: str) -> np.ndarray:
    """A scikit-image picture as sRGB float32 RGB (H, W, 3) in [0, 1]."""
    import skimage.data

    if name not in PAINTING_IMAGES:
        raise InputError(f"unknown painting {name!r}; expected one of {', '.join(PAINTING_IMAGES)}", field="painting")
    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return (img[:, :, :3].astype(np.float32) / 255.0).copy()


# ----------------------------------------------------------------------------- geometry helpers
@dataclass
class DisplacementField:
    """Smooth deterministic vector field ``d(X) = Σ_k a_k sin(k_k · X + φ_k)`` in metres.

    Applied to every vertex of every part (``X' = X + d(X)``): vertices shared by two parts
    (identical pre-displacement coordinates) stay identical, so seams stay closed.
    """

    wavevectors: np.ndarray  # (M, 3) rad/m
    phases: np.ndarray  # (M,)
    amplitudes: np.ndarray  # (M, 3) m

    @classmethod
    def random(cls, rng: np.random.Generator, n_modes: int, lam_min: float, lam_max: float, rms: float,
               direction=None, slope: float = 1.0) -> DisplacementField:
        """Modes with log-uniform wavelengths; amplitude ∝ λ^slope; total RMS ``rms``.

        ``direction`` (3,) restricts the displacement to one axis (e.g. a wall's normal).
        """
        lam = np.exp(rng.uniform(math.log(lam_min), math.log(lam_max), n_modes))
        kd = rng.standard_normal((n_modes, 3))
        kd /= np.linalg.norm(kd, axis=1, keepdims=True)
        k = kd * (2 * math.pi / lam)[:, None]
        if direction is None:
            ad = rng.standard_normal((n_modes, 3))
            ad /= np.linalg.norm(ad, axis=1, keepdims=True)
        else:
            d = np.asarray(direction, dtype=np.float64)
            ad = np.tile(d / np.linalg.norm(d), (n_modes, 1)) * rng.choice([-1.0, 1.0], (n_modes, 1))
        amp = ad * (lam ** slope)[:, None]
        cur = math.sqrt(float((amp ** 2).sum()) / 2)
        amp *= rms / cur if cur > 0 else 0.0
        return cls(k, rng.uniform(0, 2 * math.pi, n_modes), amp)

    def __call__(self, X) -> np.ndarray:
        """Displacements (N, 3); float32 input is evaluated in float32 (light map), else float64."""
        X = np.asarray(X)
        dt = np.float32 if X.dtype == np.float32 else np.float64
        X = X.astype(dt, copy=False).reshape(-1, 3)
        k, ph, a = (v.astype(dt, copy=False) for v in (self.wavevectors, self.phases, self.amplitudes))
        return np.einsum("nm,mk->nk", np.sin(np.einsum("nk,mk->nm", X, k) + ph), a)  # einsum: faster than @ here


@dataclass
class _Chart:
    """A rectangle of texture space in metres: ``a`` to the right, ``b`` up (as seen by a viewer)."""

    name: str
    a0: float
    a1: float
    b0: float
    b1: float
    kind: str = "plaster"  # plaster | floor | stone
    height: Callable | None = None  # (a, b) -> approximate world z, for moisture
    surface: Callable | None = None  # (a, b) -> pre-displacement point (..., 3)
    air: Callable | None = None  # pre-displacement points (N, 3) -> a direction towards the air side
    na: int = 0
    nb: int = 0
    ox: int = 0
    oy: int = 0
    pad: int = _PAD

    def size(self, texel: float, pad: int = _PAD):
        self.na = max(1, math.ceil((self.a1 - self.a0) / texel - 1e-9))
        self.nb = max(1, math.ceil((self.b1 - self.b0) / texel - 1e-9))
        self.pad = int(pad)
        return self.nb + 2 * self.pad, self.na + 2 * self.pad


@dataclass
class _Part:
    name: str
    P: np.ndarray  # (N, 3) pre-displacement vertices
    faces: np.ndarray  # (F, 3)
    corner_ab: np.ndarray  # (F, 3, 2) chart coordinates (m) per face corner
    face_chart: np.ndarray  # (F,) chart index


def _grid_cells(nr: int, nc: int, wrap: bool = False):
    """Two triangles per cell of a (nr, nc) vertex grid (index r*nc + c).

    Returns faces (F, 3) and per-corner (row, unwrapped column) (F, 3, 2), so chart coordinates
    of periodic grids can use the unwrapped column.
    """
    ncell = nc if wrap else nc - 1
    r, c = np.meshgrid(np.arange(nr - 1), np.arange(ncell), indexing="ij")
    r, c = r.ravel(), c.ravel()
    rr = np.stack([r, r, r + 1, r, r + 1, r + 1], axis=1)
    cu = np.stack([c, c + 1, c + 1, c, c + 1, c], axis=1)
    rc = np.stack([rr, cu], axis=2).reshape(-1, 3, 2)
    faces = rc[:, :, 0] * nc + rc[:, :, 1] % nc
    return faces.astype(np.int64), rc


def _orient(P, faces, corner, toward: Callable):
    """Flip faces so their normals point along ``toward(centroid)`` (the air side)."""
    a, b, c = P[faces[:, 0]], P[faces[:, 1]], P[faces[:, 2]]
    n = np.cross(b - a, c - a)
    flip = np.einsum("ij,ij->i", n, toward((a + b + c) / 3)) < 0
    faces = faces.copy()
    corner = corner.copy()
    faces[flip] = faces[flip][:, [0, 2, 1]]
    corner[flip] = corner[flip][:, [0, 2, 1]]
    return faces, corner


def _samples(lo: float, hi: float, spacing: float, minimum: int = 2) -> np.ndarray:
    n = max(minimum, math.ceil((hi - lo) / spacing - 1e-9) + 1)
    return np.linspace(lo, hi, n)


# ----------------------------------------------------------------------------- procedural texture
def _fbm(rng, shape, texel: float, lam_max: float, lam_min: float, beta: float = 1.0, stretch=(1.0, 1.0)):
    """Multi-scale value noise (zero mean, unit std), float32, features from lam_max to lam_min (m).

    Smooth fields are summed on a coarser work grid (≥ 3 samples per smallest feature) and
    resized once.
    """
    import cv2

    h, w = shape
    work = max(texel, lam_min * min(stretch) / 3)
    hw, ww = (h, w) if work <= texel * 1.25 else (math.ceil(h * texel / work) + 1, math.ceil(w * texel / work) + 1)
    wt = texel * h / hw if hw != h else texel
    out = np.zeros((hw, ww), np.float32)
    lam = lam_max
    while lam >= lam_min * 0.999:
        ky = max(lam * stretch[0] / wt, 1.0)
        kx = max(lam * stretch[1] / wt, 1.0)
        gh, gw = math.ceil(hw / ky) + 3, math.ceil(ww / kx) + 3
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(g, (max(ww + 1, round(gw * kx)), max(hw + 1, round(gh * ky))), interpolation=cv2.INTER_CUBIC)
        oy, ox = int(rng.integers(0, max(1, up.shape[0] - hw))), int(rng.integers(0, max(1, up.shape[1] - ww)))
        out += up[oy:oy + hw, ox:ox + ww] * np.float32(lam ** beta)
        lam /= 2
    if (hw, ww) != (h, w):
        out = cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR)
    out -= out.mean()
    s = out.std()
    return out / s if s > 0 else out


def _speckles(rng, shape, texel: float, density: float, radii=(0.003, 0.006, 0.012)):
    """Sparse soft dots of both signs (peak ±1), ``density`` per m² per radius class."""
    import cv2

    h, w = shape
    area = h * w * texel * texel
    out = np.zeros((h, w), np.float32)
    for rad in radii:
        n = rng.poisson(density * area)
        imp = np.zeros((h, w), np.float32)
        ys, xs = rng.integers(0, h, n), rng.integers(0, w, n)
        amp = rng.choice([-1.0, 1.0], n, p=[0.65, 0.35]) * rng.uniform(0.5, 1.0, n)
        np.add.at(imp, (ys, xs), amp.astype(np.float32))
        sig = max(rad / texel, 0.6)
        out += cv2.GaussianBlur(imp, (0, 0), sig) * np.float32(2 * math.pi * sig * sig)
    return out


def _cracks(rng, shape, texel: float, density: float):
    """Thin anti-aliased random polylines (0..1), ``density`` cracks per m²."""
    import cv2

    h, w = shape
    n = rng.poisson(density * h * w * texel * texel)
    img = np.zeros((h, w), np.uint8)
    for _ in range(n):
        p = np.array([rng.uniform(0, w), rng.uniform(0, h)])
        ang = rng.uniform(0, 2 * math.pi)
        pts = [p.copy()]
        for _ in range(int(rng.integers(4, 12))):
            ang += rng.normal(0, 0.5)
            p = p + rng.uniform(0.02, 0.06) / texel * np.array([math.cos(ang), math.sin(ang)])
            pts.append(p.copy())
        cv2.polylines(img, [np.round(np.array(pts) * 16).astype(np.int32)], False, 255, 1, cv2.LINE_AA, shift=4)
    return img.astype(np.float32) / 255.0


_SURFACE_NIR = (0.70, 0.20, 0.10)  # NIR reflectance as a weighting of linear R, G, B: plaster, stone
_PAINT_NIR = (0.75, 0.05, 0.20)  # pigments: reds and blues bright, greens dark in NIR


def _nir(srgb, weights=_SURFACE_NIR) -> np.ndarray:
    """NIR reflectance (linear, 0..1) of sRGB colours (..., 3) as a channel weighting."""
    lin = _srgb_to_linear(np.clip(srgb, 0, 1))
    return lin @ np.asarray(weights, np.float32)


def _ramp(d, width):
    """Coverage of a soft edge: 0.5 at d = 0, linear over ``width``."""
    return np.clip(d / width + 0.5, 0.0, 1.0)


def _chart_texture(chart: _Chart, texel: float, rng, paintings: list[dict]):
    """Padded RGBA uint8 texture of one chart: sRGB albedo + NIR reflectance (alpha)."""
    import cv2

    P_ = chart.pad
    h, w = chart.nb + 2 * P_, chart.na + 2 * P_
    shape = (h, w)
    a = (chart.a0 + (np.arange(w, dtype=np.float32) - P_ + 0.5) * texel)[None, :]
    btop = chart.b0 + chart.nb * texel
    b = (btop - (np.arange(h, dtype=np.float32) - P_ + 0.5) * texel)[:, None]
    z = chart.height(a, b) if chart.height is not None else np.broadcast_to(b, shape)
    z = np.broadcast_to(np.asarray(z, np.float32), shape)

    coarse = _fbm(rng, shape, texel, 0.8, 0.05)
    fine = _fbm(rng, shape, texel, 0.04, max(2 * texel, 0.005))
    spk = _speckles(rng, shape, texel, 25.0)
    crk = _cracks(rng, shape, texel, 0.6)
    st1 = _fbm(rng, shape, texel, 1.2, 0.15)
    st2 = _fbm(rng, shape, texel, 1.0, 0.12)
    wet = _fbm(rng, shape, texel, 1.0, 0.1)
    seep = _fbm(rng, shape, texel, 0.8, 0.05)
    moist = 1.0 / (1.0 + np.exp(-(2.0 * wet + 1.0 - 3.5 * z)))  # rising damp, plus seepage patches
    moist = np.clip(moist + 1.0 / (1.0 + np.exp(-4.0 * (seep - 0.6))), 0, 1).astype(np.float32)

    if chart.kind == "floor":
        base = np.array([0.60, 0.56, 0.50], np.float32)
        tile = 0.45
        ti, tj = np.floor(a / tile), np.floor(b / tile)
        hsh = np.sin(ti * 12.9898 + tj * 78.233) * 43758.5453
        tv = (hsh - np.floor(hsh)) - 0.5  # per-tile variation in [-0.5, 0.5)
        da = np.abs(a / tile - np.round(a / tile)) * tile
        db = np.abs(b / tile - np.round(b / tile)) * tile
        grout = np.maximum(1 - _ramp(da - 0.006, 2 * texel), 1 - _ramp(db - 0.006, 2 * texel))
        lum = 1 + 0.22 * tv + 0.07 * coarse + 0.06 * fine + 0.35 * spk
        lum = lum * (1 - 0.55 * grout)
        col = base[None, None, :] * (1 + 0.08 * np.stack([tv, 0 * tv, -tv], axis=2))
    elif chart.kind == "stone":
        base = np.array([0.62, 0.58, 0.52], np.float32)
        streak = _fbm(rng, shape, texel, 0.5, 0.02, stretch=(4.0, 0.5))
        lum = 1 + 0.08 * coarse + 0.08 * streak + 0.05 * fine + 0.35 * spk - 0.4 * crk
        col = np.broadcast_to(base, (h, w, 3))
    else:  # plaster
        base = np.array([0.83, 0.77, 0.65], np.float32)
        lum = 1 + 0.08 * coarse + 0.05 * fine + 0.30 * spk - 0.45 * crk
        w1 = (0.55 / (1 + np.exp(-(2.5 * st1 - 1.0))))[:, :, None]
        col = base + w1 * (np.array([0.80, 0.52, 0.33], np.float32) - base)  # red-ochre stains
        w2 = (0.45 / (1 + np.exp(-(2.5 * st2 - 1.5))))[:, :, None]
        col += w2 * (np.array([0.58, 0.64, 0.70], np.float32) - col)  # grey-blue stains
    col = col * (lum * (1 - 0.10 * moist))[:, :, None]
    # near-infrared reflectance of the bare surface: red-weighted, darkened by moisture (water absorbs NIR),
    # with a binder/salt variation that the visible albedo does not show
    nirv = _fbm(rng, shape, texel, 0.6, 0.03)
    q8 = np.clip(col * 255 + 0.5, 0, 255).astype(np.uint8)
    nir = np.einsum("ijk,k->ij", _LUT_LINEAR[q8], np.asarray(_SURFACE_NIR, np.float32))
    nir *= (1 - 0.6 * moist) * (1 + 0.15 * nirv)

    rw = 2 * texel  # edge ramp width: bilinear filtering keeps the 50 % level exactly on the edge
    for p in paintings:
        if p["chart"] != chart.name:
            continue
        a0, b0 = p["a0"], p["b0"]
        a1, b1 = a0 + p["width"], b0 + p["height"]
        f, q = p["frame"], p.get("target", 0.0)
        e = f + q
        j0 = max(0, int((a0 - e - chart.a0) / texel) + P_ - 3)
        j1 = min(w, int((a1 + e - chart.a0) / texel) + P_ + 4)
        i0 = max(0, int((btop - b1 - e) / texel) + P_ - 3)
        i1 = min(h, int((btop - b0 + e) / texel) + P_ + 4)
        aa, bb = a[:, j0:j1], b[i0:i1, :]

        def box(alo, ahi, blo, bhi, aa=aa, bb=bb):
            cov = (_ramp(aa - alo, rw) * _ramp(ahi - aa, rw)) * (_ramp(bb - blo, rw) * _ramp(bhi - bb, rw))
            return cov[:, :, None]

        img = _painting_image(p["image"])
        nw, nh = max(2, round(p["width"] / texel)), max(2, round(p["height"] / texel))
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if nw < img.shape[1] else cv2.INTER_CUBIC)
        shape = (i1 - i0, j1 - j0)
        mx = np.broadcast_to((aa - a0) / p["width"] * nw - 0.5, shape).astype(np.float32)
        my = np.broadcast_to((b1 - bb) / p["height"] * nh - 0.5, shape).astype(np.float32)
        pic = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        grey = pic.mean(axis=2, keepdims=True)
        pic = 0.82 * pic + 0.18 * grey  # fresco: slightly desaturated ...
        pic = pic * (0.88 + 0.12 * lum[i0:i1, j0:j1, None])  # ... with the plaster showing through
        frame = np.array(p.get("frame_colour", (0.21, 0.10, 0.07)), np.float32)
        sub = col[i0:i1, j0:j1]
        nsub = nir[i0:i1, j0:j1]
        under = nsub.copy()  # plaster beneath the paint layer
        corners = [(a0 - f, b0 - f, -1, -1), (a1 + f, b0 - f, 1, -1), (a1 + f, b1 + f, 1, 1), (a0 - f, b1 + f, -1, 1)]
        if q > 0:  # survey targets: a light 2q × 2q square centred on each outer frame corner ...
            light = np.array(p.get("target_light", (0.86, 0.82, 0.74)), np.float32)
            for ac, bc, _, _ in corners:
                cv = box(ac - q, ac + q, bc - q, bc + q)
                sub = sub * (1 - cv) + light * cv
                nsub = nsub * (1 - cv[:, :, 0]) + _nir(light) * cv[:, :, 0]
        cv = box(a0 - f, a1 + f, b0 - f, b1 + f)
        fcol = frame * (1 + 0.03 * fine[i0:i1, j0:j1, None])
        sub = sub * (1 - cv) + fcol * cv
        nsub = nsub * (1 - cv[:, :, 0]) + _nir(fcol) * cv[:, :, 0]
        if q > 0:  # ... whose outer quadrant is painted like the frame: an X-junction at the corner
            for ac, bc, sa, sb in corners:
                cv = box(min(ac, ac + sa * q), max(ac, ac + sa * q), min(bc, bc + sb * q), max(bc, bc + sb * q))
                sub = sub * (1 - cv) + frame * cv
                nsub = nsub * (1 - cv[:, :, 0]) + _nir(frame) * cv[:, :, 0]
        cv = box(a0, a1, b0, b1)
        col[i0:i1, j0:j1] = sub * (1 - cv) + pic * cv
        # pigments: own NIR response, and the paint layer is partly transparent in NIR (IR reflectography)
        tr = p.get("nir_transparency", 0.35)
        npic = (1 - tr) * _nir(pic, _PAINT_NIR) + tr * under
        nir[i0:i1, j0:j1] = nsub * (1 - cv[:, :, 0]) + npic * cv[:, :, 0]

    out = np.empty((h, w, 4), np.uint8)
    out[:, :, :3] = np.clip(col * 255 + 0.5, 0, 255).astype(np.uint8)
    out[:, :, 3] = np.clip(nir * 255 + 0.5, 0, 255).astype(np.uint8)
    return out


def _pack(charts: list[_Chart], texel: float, multiple: int = 1) -> tuple[int, int]:
    """Shelf-pack the padded charts; sets ``ox, oy``; returns the atlas (height, width), multiples of ``multiple``.

    The padding is at least one light-map texel (``multiple``) plus two, so that bilinear light-map
    lookups inside a chart never reach a neighbouring chart.
    """
    sizes = [c.size(texel, max(_PAD, multiple + 2)) for c in charts]
    total = sum(hh * ww for hh, ww in sizes)
    width = max(max(ww for _, ww in sizes), math.ceil(math.sqrt(total) * 1.2))
    order = sorted(range(len(charts)), key=lambda k: -sizes[k][0])
    x = y = shelf = 0
    for k in order:
        hh, ww = sizes[k]
        if x + ww > width:
            x, y, shelf = 0, y + shelf, 0
        charts[k].ox, charts[k].oy = x, y
        x += ww
        shelf = max(shelf, hh)
    return -(-(y + shelf) // multiple) * multiple, -(-width // multiple) * multiple


def _chart_uv(chart: _Chart, ab: np.ndarray, texel: float, atlas_hw) -> np.ndarray:
    """Chart metres (…, 2) → normalized atlas UV (OBJ convention: v up)."""
    H, W = atlas_hw
    x = chart.ox + chart.pad + (ab[..., 0] - chart.a0) / texel  # texel units from the atlas's left edge
    y = chart.oy + chart.pad + (chart.b0 + chart.nb * texel - ab[..., 1]) / texel
    return np.stack([x / W, 1.0 - y / H], axis=-1)


def _remap_points(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, C) of ``img`` at OBJ-convention UVs (N, 2) (cv2.remap, edge replicated)."""
    import cv2

    H, W = img.shape[:2]
    n = len(uv)
    cols = 2048
    rows = max(1, -(-n // cols))
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n] = uv[:, 0] * W - 0.5
    my[:n] = (1.0 - uv[:, 1]) * H - 0.5
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


def _sample_atlas(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """RGBA uint8 atlas → (N, 4) float32: linear RGB (sRGB decoded after filtering), NIR reflectance 0..1."""
    s = _remap_points(img, uv)
    out = np.empty((len(uv), 4), np.float32)
    out[:, :3] = _LUT_LINEAR[s[:, :3]]
    out[:, 3] = s[:, 3] * np.float32(1 / 255)
    return out


# ----------------------------------------------------------------------------- the scene
@dataclass
class GroundTruth:
    """What :func:`load_ground_truth` returns (world = scan frame)."""

    cameras: list[Camera]
    images: list[Path]
    station: np.ndarray
    feature_names: list[str]
    feature_xyz: np.ndarray
    data: dict
    folder: Path


@dataclass
class SyntheticScene:
    """A generated scene: truth mesh, scan, cameras, photos and metadata (see module docstring).

    ``photos`` are BGR uint8 (decoded JPEGs, identical to the saved files); ``photo_params[i]``
    re-creates ``photos[i]`` exactly with ``render_photo(cameras[i], **photo_params[i])``.
    ``feature_points`` is a list of ``{"name", "painting", "corner", "xyz"}`` (world, on the mesh).
    ``face_part`` (F,) indexes ``part_names``.
    """

    name: str
    seed: int
    mesh: Mesh
    atlas: np.ndarray  # (H, W, 4) uint8: sRGB albedo + NIR reflectance
    lightmap: np.ndarray  # (H/k, W/k, 3) float32 irradiance over the same UVs (static lamp, soft shadows, AO)
    texel_size: float
    face_part: np.ndarray
    part_names: list[str]
    light: dict
    sensor: dict
    scan: Scan
    station: np.ndarray
    cameras: list[Camera]
    photos: list[np.ndarray]
    photo_jpeg: list[bytes]
    photo_params: list[dict]
    paintings: list[dict]
    feature_points: list[dict]
    meta: dict
    _rc: object = field(default=None, repr=False, compare=False)
    _ray_cache: dict = field(default_factory=dict, repr=False, compare=False)
    _vn: np.ndarray | None = field(default=None, repr=False, compare=False)
    _ft: tuple | None = field(default=None, repr=False, compare=False)
    _mips: list | None = field(default=None, repr=False, compare=False)
    _depth_cache: dict = field(default_factory=dict, repr=False, compare=False)
    timings: dict = field(default_factory=dict, repr=False, compare=False)
    _lock: object = field(default_factory=threading.Lock, repr=False, compare=False)

    # ------------------------------------------------------------------ ray casting core
    @property
    def raycaster(self):
        if self._rc is None:
            self._rc = self.mesh.raycasting_scene()
        return self._rc

    @property
    def vertex_normals(self) -> np.ndarray:
        if self._vn is None:
            self._vn = self.mesh.vertex_normals().astype(np.float64)
        return self._vn

    def _cast(self, origins, dirs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays (float64 in, float32 in Open3D). Returns face (−1 = miss), bary (N, 2), t."""
        import open3d as o3d

        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        n = len(dirs)
        o = np.broadcast_to(np.asarray(origins, dtype=np.float64).reshape(-1, 3), (n, 3))
        face = np.full(n, -1, np.int64)
        bary = np.zeros((n, 2), np.float64)
        t = np.full(n, np.inf)
        for s in range(0, n, _CHUNK):
            e = min(n, s + _CHUNK)
            rays = np.empty((e - s, 6), np.float32)
            rays[:, :3] = o[s:e]
            rays[:, 3:] = dirs[s:e]
            ans = self.raycaster.cast_rays(o3d.core.Tensor(rays))
            th = ans["t_hit"].numpy()
            hit = np.isfinite(th)
            pid = ans["primitive_ids"].numpy().astype(np.int64)
            face[s:e] = np.where(hit, pid, -1)
            bary[s:e] = ans["primitive_uvs"].numpy()
            t[s:e] = th
        return face, bary, t

    def _surface(self, face, bary, want=("xyz",)):
        """Interpolated attributes at hits (face ≥ 0): xyz (float64), normal, uv."""
        f = self.mesh.faces[face]
        w0 = 1.0 - bary[:, 0] - bary[:, 1]
        w = (w0[:, None], bary[:, :1], bary[:, 1:2])
        out = {}
        if "xyz" in want:
            V = self.mesh.vertices
            out["xyz"] = w[0] * V[f[:, 0]] + w[1] * V[f[:, 1]] + w[2] * V[f[:, 2]]
        if "normal" in want:
            N = self.vertex_normals
            nn = w[0] * N[f[:, 0]] + w[1] * N[f[:, 1]] + w[2] * N[f[:, 2]]
            out["normal"] = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
        if "uv" in want:
            fu = self.mesh.face_uvs[face]
            U = self.mesh.uvs
            out["uv"] = w[0] * U[fu[:, 0]] + w[1] * U[fu[:, 1]] + w[2] * U[fu[:, 2]]
        return out

    @property
    def mips(self) -> list[np.ndarray]:
        """The atlas and two Gaussian-prefiltered copies (σ = 1 and 2 texels) for minification."""
        if self._mips is None:
            import cv2

            self._mips = [self.atlas] + [cv2.GaussianBlur(self.atlas, (0, 0), sg) for sg in (1.0, 2.0)]
        return self._mips

    def _lookup(self, uv, level=None) -> np.ndarray:
        """Atlas lookup at UVs (N, 2) → (N, 4) float32: linear RGB albedo, NIR reflectance.

        Bilinear; with ``level`` (N,) = log2(footprint / texel) it blends in the prefiltered copies
        (0: sharp … 2: σ = 2 texels), a trilinear-like filter for minified texture.
        """
        out = _sample_atlas(self.atlas, uv)
        if level is None:
            return out
        lv = np.clip(np.asarray(level, np.float32), 0, 2)
        sel = np.flatnonzero(lv > 0)
        if len(sel):
            mips = self.mips
            a1, a2 = _sample_atlas(mips[1], uv[sel]), _sample_atlas(mips[2], uv[sel])
            w = lv[sel, None]
            out[sel] = np.where(w <= 1, out[sel] + (a1 - out[sel]) * w, a1 + (a2 - a1) * (w - 1))
        return out

    def _level(self, t, cos, angle):
        """Texture level: log2 of the footprint (range × angular sample size / √cos) in texels."""
        fp = t * np.float32(angle / self.texel_size) / np.sqrt(np.maximum(cos, 0.1))
        return np.log2(np.maximum(fp, 1.0))

    def albedo_at(self, uv) -> np.ndarray:
        """Linear RGB albedo (N, 3) at mesh UVs."""
        return self._lookup(np.asarray(uv, dtype=np.float64).reshape(-1, 2))[:, :3]

    def _camera_dirs(self, camera: Camera, ss: int) -> np.ndarray:
        """Unit ray directions in the camera frame (float32, (H·ss)·(W·ss) × 3), cached per intrinsics."""
        key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, tuple(camera.dist), ss)
        d = self._ray_cache.get(key)
        if d is None:
            W, H = camera.width, camera.height
            off = (np.arange(ss) + 0.5) / ss - 0.5
            u = (np.arange(W)[:, None] + off[None, :]).ravel()
            v = (np.arange(H)[:, None] + off[None, :]).ravel()
            uu, vv = np.meshgrid(u, v)
            uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
            d = np.empty((len(uv), 3), np.float32)
            step = 1 << 19
            for s in range(0, len(uv), step):
                xy = camera.pixels_to_normalized(uv[s:s + step])
                dc = np.hstack([xy, np.ones((len(xy), 1))])
                d[s:s + step] = dc / np.linalg.norm(dc, axis=1, keepdims=True)
            self._cache_put(self._ray_cache, key, d, 6)
        return d

    def cast_camera(self, camera: Camera, supersample: int = 1) -> dict:
        """Exact per-pixel ray casting of ``camera`` (through its distortion).

        Returns ``depth`` (H, W) float64 camera z (NaN where no surface), ``xyz`` (H, W, 3) world
        points (NaN), ``face`` (H, W) int64 (−1), ``part`` (H, W) int (−1), ``normal`` (H, W, 3)
        (towards the camera). With ``supersample > 1`` the arrays are (H·s, W·s) sub-pixel grids.
        """
        ss = int(supersample)
        d = np.einsum("ij,jk->ik", self._camera_dirs(camera, ss).astype(np.float64), camera.R)
        face, bary, _ = self._cast(camera.center, d)
        H, W = camera.height * ss, camera.width * ss
        hit = face >= 0
        xyz = np.full((len(face), 3), np.nan)
        nrm = np.full((len(face), 3), np.nan)
        s = self._surface(face[hit], bary[hit], ("xyz", "normal"))
        xyz[hit] = s["xyz"]
        nn = s["normal"]
        nn[np.einsum("ij,ij->i", nn, d[hit]) > 0] *= -1
        nrm[hit] = nn
        depth = np.full(len(face), np.nan)
        depth[hit] = (s["xyz"] @ camera.R[2]) + camera.t[2]
        part = np.full(len(face), -1, np.int64)
        part[hit] = self.face_part[face[hit]]
        out = {"depth": depth.reshape(H, W), "xyz": xyz.reshape(H, W, 3), "face": face.reshape(H, W),
               "part": part.reshape(H, W), "normal": nrm.reshape(H, W, 3)}
        if ss == 1:
            self._remember_depth(camera, out["depth"])
        return out

    @staticmethod
    def _camera_key(camera: Camera) -> tuple:
        return (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy, tuple(camera.dist),
                tuple(camera.R.ravel()), tuple(camera.t))

    def _remember_depth(self, camera: Camera, depth: np.ndarray) -> None:
        d = depth.copy()
        d.flags.writeable = False
        self._cache_put(self._depth_cache, self._camera_key(camera), d, 24)

    def _cache_put(self, cache: dict, key, value, limit: int) -> None:
        with self._lock:  # photos render on a thread pool
            cache[key] = value
            while len(cache) > limit:
                cache.pop(next(iter(cache)))

    def surface_attributes(self, X) -> dict:
        """Ground truth at the mesh points closest to world points ``X`` (N, 3).

        Returns ``xyz`` (closest mesh points, float64), ``distance``, ``face``, ``part``, ``uv``,
        ``albedo`` (linear RGB) and ``nir`` (the scanner's NIR reflectance before the intensity curve).
        """
        import open3d as o3d

        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        ans = self.raycaster.compute_closest_points(o3d.core.Tensor(X.astype(np.float32)))
        face = ans["primitive_ids"].numpy().astype(np.int64)
        bary = ans["primitive_uvs"].numpy().astype(np.float64)
        srf = self._surface(face, bary, ("xyz", "uv"))
        tex = self._lookup(srf["uv"])
        return {"xyz": srf["xyz"], "distance": np.linalg.norm(srf["xyz"] - X, axis=1), "face": face,
                "part": self.face_part[face], "uv": srf["uv"], "albedo": tex[:, :3], "nir": tex[:, 3]}

    def true_depth(self, camera: Camera) -> np.ndarray:
        """Exact z-depth (H, W) float64 at the pixel centres of ``camera``; NaN where nothing is hit.

        The last few depth maps are cached; the result is a read-only array.
        """
        key = self._camera_key(camera)
        d = self._depth_cache.get(key)
        if d is None:
            d = self.cast_camera(camera)["depth"]
            d = self._depth_cache.get(key, d)
        return d

    def visible(self, camera: Camera, X, depth: np.ndarray | None = None, rel_tol: float = 0.01,
                abs_tol: float = 0.005) -> np.ndarray:
        """Boolean mask of world points (N, 3) visible in ``camera`` (true depth at nearest pixel)."""
        if depth is None:
            depth = self.true_depth(camera)
        uv, z = camera.project(X, return_depth=True)
        ok = camera.in_image(np.nan_to_num(uv, nan=-10.0)) & (z > 0)
        out = np.zeros(len(z), bool)
        ij = np.round(uv[ok]).astype(np.int64)
        dz = depth[np.clip(ij[:, 1], 0, camera.height - 1), np.clip(ij[:, 0], 0, camera.width - 1)]
        out[np.flatnonzero(ok)] = np.abs(dz - z[ok]) <= abs_tol + rel_tol * z[ok]
        return out

    # ------------------------------------------------------------------ photos
    def _face_tables(self):
        """Per-face float32 tables: vertex normals (F, 3, 3), UVs (F, 3, 2), face normals (F, 3)."""
        if self._ft is None:
            self._ft = (self.vertex_normals[self.mesh.faces].astype(np.float32),
                        self.mesh.uvs[self.mesh.face_uvs].astype(np.float32),
                        self.mesh.face_normals().astype(np.float32))
        return self._ft

    def _fast_hits(self, origin, d32, normals: bool = True):
        """Cast float32 rays from one origin: hit indices, t, faces, interpolated UVs and normals."""
        import open3d as o3d

        rays = np.empty((len(d32), 6), np.float32)
        rays[:, :3] = np.asarray(origin, np.float32)
        rays[:, 3:] = d32
        ans = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        th = ans["t_hit"].numpy()
        ok = np.isfinite(th)
        if ok.all():  # photos: usually every ray hits, skip the gathers
            hit = np.arange(len(th))
            f = ans["primitive_ids"].numpy().astype(np.int64)
            b = ans["primitive_uvs"].numpy()
        else:
            hit = np.flatnonzero(ok)
            th = th[hit]
            f = ans["primitive_ids"].numpy()[hit].astype(np.int64)
            b = ans["primitive_uvs"].numpy()[hit]
        w = np.empty((len(hit), 3), np.float32)
        w[:, 1:] = b
        w[:, 0] = 1 - b[:, 0] - b[:, 1]
        fn, fuv, _ = self._face_tables()
        uv = np.einsum("ij,ijk->ik", w, fuv[f])
        nrm = None
        if normals:
            nrm = np.einsum("ij,ijk->ik", w, fn[f])
            nrm /= np.maximum(np.sqrt(np.einsum("ij,ij->i", nrm, nrm)), 1e-12)[:, None]
        return hit, th, f, uv, nrm

    def irradiance_at(self, uv) -> np.ndarray:
        """Irradiance factor (N, 3) float32 at mesh UVs (bilinear in the light map)."""
        return _remap_points(self.lightmap, np.asarray(uv).reshape(-1, 2))

    def render_radiance(self, camera: Camera, supersample: int | None = None) -> np.ndarray:
        """Linear-light RGB radiance (H, W, 3) float32 of ``camera``: albedo × irradiance.

        Box-filtered over s×s samples per pixel; the albedo lookup is prefiltered by the sample
        footprint; a Gaussian lens blur of ``sensor['psf_sigma_px']`` is applied at the end.
        Pixels that see no surface are 0 (black background).
        """
        import cv2

        ss = int(self.sensor["supersample"] if supersample is None else supersample)
        W, H = camera.width, camera.height
        dcam = self._camera_dirs(camera, ss)
        R32 = camera.R.astype(np.float32)
        C32 = camera.center.astype(np.float32)
        fnorm = self._face_tables()[2]
        out = np.zeros((H * ss * W * ss, 3), np.float32)
        rows_per = max(ss, (_CHUNK // (W * ss)) // ss * ss)
        for r0 in range(0, H * ss, rows_per):
            s0, s1 = r0 * W * ss, min(H * ss, r0 + rows_per) * W * ss
            d = np.einsum("ij,jk->ik", dcam[s0:s1], R32)  # d_world = R^T d_cam (einsum: float32 matmul is slow)
            hit, th, f, uv, _ = self._fast_hits(C32, d, normals=False)
            if not len(hit):
                continue
            full = len(hit) == s1 - s0
            ang = 1.0 / (camera.fx * ss)
            lvl = np.zeros(len(hit), np.float32)
            far = np.flatnonzero(th * np.float32(ang / self.texel_size) > math.sqrt(0.1))  # footprint may pass a texel
            if len(far):
                cos = np.abs(np.einsum("ij,ij->i", fnorm[f[far]], d[hit[far]]))
                lvl[far] = self._level(th[far], cos, ang)
            rad = self._lookup(uv, lvl)[:, :3] * self.irradiance_at(uv)
            if full:
                out[s0:s1] = rad
            else:
                out[s0 + hit] = rad
        img = out.reshape(H, ss, W, ss, 3).mean(axis=(1, 3)) if ss > 1 else out.reshape(H, W, 3)
        sig = float(self.sensor.get("psf_sigma_px", 0.0))
        if sig > 0:
            img = cv2.GaussianBlur(img, (0, 0), sig, borderType=cv2.BORDER_REFLECT)
        return img

    def expose(self, radiance: np.ndarray, camera: Camera, *, exposure: float = 1.0, white_balance=(1.0, 1.0, 1.0),
               vignetting: float | None = None, noise: float | None = None, noise_seed: int = 0) -> np.ndarray:
        """Sensor model: radiance (H, W, 3 linear RGB) → 8-bit sRGB BGR image (before JPEG).

        ``radiance × exposure × gain × white balance × (1 − v r²)`` + N(0, σ²) with
        ``σ² = (0.003 n)² + 0.0002 n² · signal`` (read + shot noise, ``n`` = ``noise``), then sRGB.
        """
        vig = self.sensor["vignetting"] if vignetting is None else vignetting
        nz = self.sensor["noise"] if noise is None else noise
        H, W = radiance.shape[:2]
        gain = np.float32(exposure * self.sensor["gain"]) * np.asarray(white_balance, np.float32)
        img = radiance * gain[None, None, :]
        if vig:
            key = ("vignetting", W, H, camera.cx, camera.cy, float(vig))
            vmap = self._ray_cache.get(key)
            if vmap is None:
                xx = (np.arange(W, dtype=np.float32) - np.float32(camera.cx)) ** 2
                yy = (np.arange(H, dtype=np.float32) - np.float32(camera.cy)) ** 2
                r2 = (yy[:, None] + xx[None, :]) / np.float32(0.25 * (W * W + H * H))
                vmap = (1 - np.float32(vig) * r2)[:, :, None]
                self._cache_put(self._ray_cache, key, vmap, 6)
            img *= vmap
        if nz:
            rng = _rng(self.seed, "photos", noise_seed)
            sig = np.maximum(img, 0)
            sig *= np.float32(0.0002 * nz * nz)
            sig += np.float32((0.003 * nz) ** 2)
            np.sqrt(sig, out=sig)
            sig *= rng.standard_normal(img.shape, dtype=np.float32)
            img += sig
        np.clip(img, 0.0, 1.0, out=img)
        img *= np.float32(65535)
        out = _LUT_SRGB16[img.astype(np.uint16)]  # 16-bit linear → 8-bit sRGB (rounded)
        return np.ascontiguousarray(out[:, :, ::-1])

    def render_photo(self, camera: Camera, *, exposure: float = 1.0, white_balance=(1.0, 1.0, 1.0),
                     vignetting: float | None = None, noise: float | None = None, noise_seed: int = 0,
                     jpeg_quality: int | None = 92, supersample: int | None = None, return_jpeg: bool = False):
        """A photo (BGR uint8, H×W×3) of ``camera``: ray-cast render + sensor model + JPEG.

        ``vignetting``/``noise`` default to the scene's sensor; pass 0 for a clean image and
        ``jpeg_quality=None`` to skip the JPEG round trip. ``return_jpeg`` also returns the bytes.
        """
        import cv2

        rad = self.render_radiance(camera, supersample)
        img = self.expose(rad, camera, exposure=exposure, white_balance=white_balance, vignetting=vignetting,
                          noise=noise, noise_seed=noise_seed)
        data = b""
        if jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
            if not ok:  # pragma: no cover - OpenCV always encodes uint8 BGR
                raise InputError("JPEG encoding failed", field="jpeg_quality")
            data = buf.tobytes()
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        return (img, data) if return_jpeg else img

    # ------------------------------------------------------------------ scan
    def reflectance(self, nir, mode: str = "nir") -> np.ndarray:
        """Scanner reflectance (N,) in [0, 1] from the NIR reflectance ρ (atlas alpha, linear 0..1)."""
        q = np.clip(np.asarray(nir, np.float64), 0, 1) ** 0.55
        if mode == "nir":
            return q
        if mode == "nonmonotone":
            return 0.1 + 0.85 * np.sin(math.pi * np.minimum(q / 0.9, 1.0))
        raise InputError(f"unknown intensity_mode {mode!r}; expected 'nir' or 'nonmonotone'", field="intensity_mode")

    def simulate_scan(self, station: np.ndarray, *, step_deg: float, azimuth_deg=(0.0, 360.0),
                      elevation_deg=(-60.0, 90.0), range_noise: float = 0.002, intensity_noise: float = 0.01,
                      intensity_mode: str = "nir", noise_seed: int = 0, min_range: float = 0.3,
                      max_range: float = 80.0, colour: bool = False, name: str = "station_0") -> Scan:
        """Terrestrial scan from ``station`` (4×4 scanner→world) on a regular spherical grid.

        ``azimuth_deg = (lo, hi)`` in the scanner frame (a full circle when ``hi - lo = 360``),
        columns from ``hi`` clockwise; ``elevation_deg = (lo, hi)``, rows from ``hi`` down.
        Range noise is Gaussian (σ = ``range_noise`` m) along the beam; intensity as in the module
        docstring. The scan's ``meta`` lands in ``self.meta['scans'][name]``.
        """
        step = float(step_deg)
        if not step > 0:
            raise InputError(f"scan step must be positive, got {step_deg}", field="scan_step_deg")
        station = np.asarray(station, dtype=np.float64).reshape(4, 4)
        Rs, S = station[:3, :3], station[:3, 3]
        az_lo, az_hi = map(float, azimuth_deg)
        el_lo, el_hi = map(float, elevation_deg)
        full = abs((az_hi - az_lo) - 360.0) < 1e-9
        ncol = max(1, round((az_hi - az_lo) / step) + (0 if full else 1))
        nrow = max(1, round((el_hi - el_lo) / step) + 1)
        az = np.radians(az_hi - step * np.arange(ncol))
        el = np.radians(el_hi - step * np.arange(nrow))
        rr, cc = np.meshgrid(np.arange(nrow), np.arange(ncol), indexing="ij")
        ce = np.cos(el)[:, None]
        dl = np.stack([ce * np.cos(az)[None, :], ce * np.sin(az)[None, :],
                       np.broadcast_to(np.sin(el)[:, None], (nrow, ncol))], axis=2).reshape(-1, 3)
        dw = np.einsum("ij,kj->ik", dl, Rs)
        idx_l, r_l, nrm_l, uv_l = [], [], [], []
        for s0 in range(0, len(dw), _CHUNK):
            hit, th, _, uv, nrm = self._fast_hits(S, dw[s0:s0 + _CHUNK].astype(np.float32))
            keep = (th >= min_range) & (th <= max_range)
            idx_l.append(hit[keep] + s0)
            r_l.append(th[keep])
            nrm_l.append(nrm[keep])
            uv_l.append(uv[keep])
        idx = np.concatenate(idx_l)
        r_true = np.concatenate(r_l).astype(np.float64)
        nrm = np.concatenate(nrm_l)
        uv = np.concatenate(uv_l)
        rng = _rng(self.seed, "scan", noise_seed)
        r = r_true + range_noise * rng.standard_normal(len(idx))
        local = (dl[idx] * r[:, None]).astype(np.float32).astype(np.float64)  # as an E57 file stores them
        xyz = np.einsum("ij,kj->ik", local, Rs) + S
        cosi = np.abs(np.einsum("ij,ij->i", nrm, dw[idx].astype(np.float32)))
        tex = self._lookup(uv, self._level(r_true.astype(np.float32), cosi, math.radians(step)))
        refl = self.reflectance(tex[:, 3], intensity_mode)
        inten = np.clip(refl * cosi + intensity_noise * rng.standard_normal(len(idx)), 0.0, 1.0)
        rgb = None
        if colour:
            rgb = np.clip(_linear_to_srgb(tex[:, :3]) * 255 + 0.5, 0, 255).astype(np.uint8)
        grid = np.stack([rr.ravel()[idx], cc.ravel()[idx]], axis=1)
        scan = Scan(xyz, inten.astype(np.float32), rgb=rgb, grid=grid, grid_shape=(nrow, ncol), station=station,
                    name=name, intensity_range=(0.0, 1.0))
        self.meta.setdefault("scans", {})[name] = {
            "points": int(len(idx)), "rays": int(nrow * ncol), "grid_shape": [nrow, ncol], "step_deg": step,
            "azimuth_start_deg": az_hi, "elevation_top_deg": el_hi, "azimuth_deg": [az_lo, az_hi],
            "elevation_deg": [el_lo, el_hi], "column_direction": "clockwise (azimuth decreasing)",
            "range_noise_m": range_noise, "intensity_noise": intensity_noise, "intensity_mode": intensity_mode,
            "range_m": [float(r_true.min()), float(np.median(r_true)), float(r_true.max())] if len(idx) else None,
            "point_spacing_m_median": float(np.median(r_true) * math.radians(step)) if len(idx) else None,
            "noise_seed": noise_seed,
        }
        return scan

    # ------------------------------------------------------------------ IO
    def ground_truth_dict(self, image_names: list[str] | None = None, scan_file: str = "scan/scan.e57") -> dict:
        names = image_names or [f"photos/IMG_{i + 1:04d}.jpg" for i in range(len(self.cameras))]
        cams = []
        for cam, nm, pp in zip(self.cameras, names, self.photo_params):
            d = cam.to_dict()
            d.update({"image": nm, "exposure": pp["exposure"], "white_balance": list(pp["white_balance"]),
                      "noise_seed": pp["noise_seed"], "center": cam.center.tolist()})
            cams.append(d)
        return {
            "format": _GT_FORMAT, "version": 1, "scene": self.name, "seed": self.seed,
            "frame": "scan frame (world): metres, z up; cameras world->camera x_cam = R X + t, OpenCV pixels",
            "cameras": cams,
            "station": {"scanner_to_world": self.station.tolist(), "position": self.station[:3, 3].tolist()},
            "scan": {"file": scan_file, **self.meta.get("scans", {}).get(self.scan.name, {})},
            "mesh": {"file": "mesh/mesh.ply", "vertices": self.mesh.n_vertices, "faces": self.mesh.n_faces,
                     "parts": self.part_names, "texel_size_m": self.texel_size},
            "paintings": self.paintings,
            "feature_points": [{"name": f["name"], "painting": f["painting"], "corner": f["corner"],
                                "xyz": list(map(float, f["xyz"]))} for f in self.feature_points],
            "light": self.light, "sensor": self.sensor, "meta": self.meta,
        }

    def save(self, folder, *, scan_format: str = "e57", textured_mesh: bool = False) -> dict:
        """Write the project folder; returns {'scan', 'mesh', 'photos', 'ground_truth'[, 'textured_mesh']}.

        Layout: ``scan/scan.e57`` (or ``.ply``), ``mesh/mesh.ply`` (normals, vertex colours,
        per-face texcoords), ``photos/IMG_0001.jpg``…, ``ground_truth.json``; with
        ``textured_mesh`` also ``mesh/mesh_textured.obj`` + ``.mtl`` + ``.png``. The JPEGs are the
        exact bytes behind ``photos``. (E57 files differ between runs only in their GUIDs.)
        """
        folder = Path(folder)
        if scan_format not in ("e57", "ply"):
            raise InputError(f"scan_format must be 'e57' or 'ply', got {scan_format!r}", field="scan_format")
        for sub in ("scan", "mesh", "photos"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        out: dict = {}
        scan_rel = f"scan/scan.{scan_format}"
        write_scan_file(folder / scan_rel, self.scan)
        out["scan"] = folder / scan_rel
        write_mesh(folder / "mesh" / "mesh.ply", self.mesh)
        out["mesh"] = folder / "mesh" / "mesh.ply"
        if textured_mesh:
            write_mesh(folder / "mesh" / "mesh_textured.obj", self.mesh, texture_name="mesh_textured")
            out["textured_mesh"] = folder / "mesh" / "mesh_textured.obj"
        names = [f"photos/IMG_{i + 1:04d}.jpg" for i in range(len(self.cameras))]
        out["photos"] = []
        for nm, data in zip(names, self.photo_jpeg):
            _atomic_write(folder / nm, data)
            out["photos"].append(folder / nm)
        gt = self.ground_truth_dict(names, scan_rel)
        _atomic_write(folder / "ground_truth.json", json.dumps(gt, indent=1).encode())
        out["ground_truth"] = folder / "ground_truth.json"
        log.info("synthetic %s scene written to %s", self.name, folder)
        return out


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_ground_truth(folder) -> GroundTruth:
    """Read ``ground_truth.json`` of a saved synthetic project folder."""
    folder = Path(folder)
    path = folder / "ground_truth.json" if folder.is_dir() else folder
    if not path.is_file():
        raise InputError("ground truth file not found; expected a folder written by SyntheticScene.save",
                         path=path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot parse ground truth JSON: {e}", path=path) from None
    if data.get("format") != _GT_FORMAT:
        raise InputError(f"not a photoreg synthetic ground truth (format {data.get('format')!r})", path=path,
                         field="format")
    cams = [Camera.from_dict(c, source=path) for c in data["cameras"]]
    fp = data.get("feature_points", [])
    return GroundTruth(cams, [path.parent / c["image"] for c in data["cameras"]],
                       np.asarray(data["station"]["scanner_to_world"], dtype=np.float64),
                       [f["name"] for f in fp], np.asarray([f["xyz"] for f in fp], dtype=np.float64).reshape(-1, 3),
                       data, path.parent)


def write_scan_file(path, scan: Scan) -> None:
    """Write a scan as E57 (pye57) or PLY (plyfile), chosen by the suffix, atomically.

    E57: one ``data3D`` with cartesian coordinates in the *scanner* frame (float32, as pye57
    writes them) and the station as its pose (quaternion w, x, y, z + translation), so readers
    applying the pose get world coordinates back; ``intensity`` (limits 0..1 when given by
    ``scan.intensity_range``), colour, ``rowIndex``/``columnIndex`` when present.
    PLY (binary): ``x y z`` double (world), ``intensity`` float, ``red green blue`` uchar,
    ``nx ny nz`` float, ``row column`` int; the station as a ``photoreg_station`` comment
    (16 numbers, row-major scanner→world).
    """
    path = Path(path)
    suf = path.suffix.lower()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        if suf == ".e57":
            _write_e57(tmp, scan)
        elif suf == ".ply":
            _write_ply_scan(tmp, scan)
        else:
            raise InputError(f"unsupported scan output {suf!r}; expected .e57 or .ply", path=path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _write_e57(path: Path, scan: Scan) -> None:
    import pye57
    from scipy.spatial.transform import Rotation

    T = np.eye(4) if scan.station is None else scan.station
    local = (scan.xyz - T[:3, 3]) @ T[:3, :3]
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    q = np.array([q[3], q[0], q[1], q[2]])
    if q[0] < 0:
        q = -q
    data = {"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2]}
    if scan.intensity is not None:
        data["intensity"] = scan.intensity.astype(np.float64)
    if scan.rgb is not None:
        data["colorRed"], data["colorGreen"], data["colorBlue"] = (scan.rgb[:, k] for k in range(3))
    if scan.grid is not None:
        if scan.grid.max(initial=0) > 65535:
            raise InputError("grid index above 65535 cannot be written to E57 by pye57", path=path, field="grid")
        data["rowIndex"] = scan.grid[:, 0].astype(np.uint16)
        data["columnIndex"] = scan.grid[:, 1].astype(np.uint16)
    lo, hi = local.min(axis=0), local.max(axis=0)
    header = types.SimpleNamespace(xMinimum=lo[0], yMinimum=lo[1], zMinimum=lo[2], xMaximum=hi[0], yMaximum=hi[1],
                                   zMaximum=hi[2], name=scan.name or "scan")
    if scan.intensity is not None:
        lim = scan.intensity_range or (float(scan.intensity.min()), float(scan.intensity.max()))
        header.intensityMinimum, header.intensityMaximum = float(lim[0]), float(lim[1])
    e = pye57.E57(str(path), mode="w")
    try:
        e.write_scan_raw(data, name=scan.name or "scan", rotation=q, translation=T[:3, 3].copy(), scan_header=header)
    finally:
        e.close()


def _write_ply_scan(path: Path, scan: Scan) -> None:
    from plyfile import PlyData, PlyElement

    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    if scan.intensity is not None:
        fields.append(("intensity", "f4"))
    if scan.rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if scan.normals is not None:
        fields += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    if scan.grid is not None:
        fields += [("row", "i4"), ("column", "i4")]
    v = np.empty(len(scan), dtype=fields)
    v["x"], v["y"], v["z"] = scan.xyz.T
    if scan.intensity is not None:
        v["intensity"] = scan.intensity
    if scan.rgb is not None:
        v["red"], v["green"], v["blue"] = scan.rgb.T
    if scan.normals is not None:
        v["nx"], v["ny"], v["nz"] = scan.normals.T
    if scan.grid is not None:
        v["row"], v["column"] = scan.grid.T
    comments = []
    if scan.station is not None:
        comments.append("photoreg_station " + " ".join(repr(float(x)) for x in scan.station.ravel()))
    if scan.grid_shape is not None:
        comments.append(f"photoreg_grid_shape {scan.grid_shape[0]} {scan.grid_shape[1]}")
    PlyData([PlyElement.describe(v, "vertex")], comments=comments).write(str(path))


def grid_image(scan: Scan, values=None, fill=np.nan) -> np.ndarray:
    """Values (default intensity) on the scan's (row, column) grid as a 2-D float32 image."""
    if scan.grid is None or scan.grid_shape is None:
        raise InputError("scan has no row/column grid", field="grid")
    vals = scan.intensity if values is None else np.asarray(values)
    img = np.full(tuple(scan.grid_shape), fill, np.float32)
    img[scan.grid[:, 0], scan.grid[:, 1]] = vals
    return img


# ----------------------------------------------------------------------------- assembly
def _fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _bake_lightmap(charts: list[_Chart], field_, texel: float, atlas_hw, factor: int, light: dict, raycaster,
                   rng) -> np.ndarray:
    """Irradiance atlas (H/factor, W/factor, 3) float32 over the same UV space as the albedo atlas.

    Each light texel is evaluated on the smooth displaced surface of its chart: ambient × ambient
    occlusion (``light['ao_samples']`` cosine-weighted rays up to ``light['ao_distance']`` m) +
    diffuse × max(0, n·l) (d_ref / d)^falloff × visibility, averaged over ``light['samples']`` points of
    a spherical lamp of radius ``light['radius']`` (soft shadows). Texels outside every chart are 0.
    """
    import open3d as o3d

    H, W = atlas_hw
    Hl, Wl = H // factor, W // factor
    E = np.zeros((Hl, Wl, 3), np.float32)
    xs = (np.arange(Wl) + 0.5) * factor - 0.5  # light-texel centres in atlas pixel coordinates
    ys = (np.arange(Hl) + 0.5) * factor - 0.5
    pts, nrms, where = [], [], []
    eps = 0.5 * factor * texel
    for ch in charts:
        hp, wp = ch.nb + 2 * ch.pad, ch.na + 2 * ch.pad
        jj = np.flatnonzero((xs >= ch.ox - 0.5) & (xs < ch.ox + wp - 0.5))
        ii = np.flatnonzero((ys >= ch.oy - 0.5) & (ys < ch.oy + hp - 0.5))
        if not len(ii) or not len(jj):
            continue
        I, J = np.meshgrid(ii, jj, indexing="ij")
        I, J = I.ravel(), J.ravel()
        # clamped to the chart: padding texels repeat the border (no samples inside the rock)
        a = np.clip(ch.a0 + (xs[J] - ch.ox - ch.pad + 0.5) * texel, ch.a0, ch.a1)
        b = np.clip(ch.b0 + ch.nb * texel - (ys[I] - ch.oy - ch.pad + 0.5) * texel, ch.b0, ch.b1)

        def X(a_, b_, ch=ch):
            P = ch.surface(a_, b_).reshape(-1, 3).astype(np.float32)
            return P + field_(P)

        P0 = ch.surface(a, b).reshape(-1, 3)
        X0 = X(a, b)
        n = np.cross(X(a + eps, b) - X0, X(a, b + eps) - X0)  # forward differences: 3 field evaluations
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n[np.einsum("ij,ij->i", n, ch.air(P0)) < 0] *= -1
        pts.append(X0.astype(np.float64))
        nrms.append(n)
        where.append((I, J))
    if not pts:
        return E
    Xs, N = np.concatenate(pts), np.concatenate(nrms)
    org = (Xs + 0.005 * N).astype(np.float32)

    def occluded(dirs, sel):
        rays = np.empty((len(sel), 6), np.float32)
        rays[:, :3] = org[sel]
        rays[:, 3:] = dirs[sel]
        return raycaster.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=1.0).numpy()

    lamp = np.asarray(light["position"], dtype=np.float64) + light["radius"] * _fibonacci_sphere(light["samples"])
    direct = np.zeros(len(Xs))
    for lp in lamp:
        v = lp - Xs
        d = np.linalg.norm(v, axis=1)
        lit = np.clip(np.einsum("ij,ij->i", N, v) / d, 0, None) * (light["reference_distance"] / d) ** light["falloff"]
        on = np.flatnonzero(lit > 0)
        vis = np.zeros(len(Xs), bool)
        vis[on] = ~occluded(v, on)
        direct += lit * vis
    direct /= len(lamp)
    # ambient occlusion: cosine-weighted directions in each texel's tangent frame (random rotation)
    t1 = np.cross(N, np.where(np.abs(N[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(N, t1)
    rot = rng.uniform(0, 2 * math.pi, len(Xs))
    nao = int(light["ao_samples"])
    free = np.zeros(len(Xs))
    for k in range(nao):
        u = (k + 0.5) / nao
        r, ph = math.sqrt(u), rot + k * math.pi * (3 - math.sqrt(5))
        dirs = (r * np.cos(ph))[:, None] * t1 + (r * np.sin(ph))[:, None] * t2 + math.sqrt(1 - u) * N
        free += ~occluded(dirs * light["ao_distance"], np.arange(len(org)))
    ao = free / max(nao, 1)
    val = (np.asarray(light["ambient"])[None, :] * ao[:, None]
           + np.asarray(light["diffuse"])[None, :] * direct[:, None]).astype(np.float32)
    off = 0
    for I, J in where:
        E[I, J] = val[off:off + len(I)]
        off += len(I)
    return E


def _assemble_mesh(parts: list[_Part], charts: list[_Chart], field_: DisplacementField, texel: float,
                   atlas: np.ndarray) -> tuple[Mesh, np.ndarray]:
    verts, faces, uvs, fpart = [], [], [], []
    off = 0
    hw = atlas.shape[:2]
    for k, p in enumerate(parts):
        verts.append(p.P + field_(p.P))
        faces.append(p.faces + off)
        uv = np.empty(p.corner_ab.shape, np.float64)
        for ci in np.unique(p.face_chart):
            m = p.face_chart == ci
            uv[m] = _chart_uv(charts[ci], p.corner_ab[m], texel, hw)
        uvs.append(uv.reshape(-1, 2))
        fpart.append(np.full(len(p.faces), k, np.int64))
        off += len(p.P)
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    UV = np.concatenate(uvs)
    mesh = Mesh(V, F, uvs=UV, face_uvs=np.arange(len(UV)).reshape(-1, 3), face_material=np.zeros(len(F), np.int64),
                textures=[np.ascontiguousarray(atlas[:, :, :3])])
    mesh.normals = mesh.vertex_normals()
    # vertex colours: albedo at one corner UV of each vertex (for viewers; the texture is the truth)
    first = np.zeros(len(V), np.int64)
    first[F.ravel()] = np.arange(F.size)  # any corner will do
    H, W = hw
    uvv = UV[first]
    xi = np.clip(np.round(uvv[:, 0] * W - 0.5).astype(np.int64), 0, W - 1)
    yi = np.clip(np.round((1 - uvv[:, 1]) * H - 0.5).astype(np.int64), 0, H - 1)
    mesh.colors = atlas[yi, xi, :3]
    return mesh, np.concatenate(fpart)


def _locate_uv(mesh: Mesh, uv_query: np.ndarray) -> np.ndarray:
    """World points of the mesh at atlas UVs (exact: affine inside the containing triangle)."""
    T = mesh.uvs[mesh.face_uvs]  # (F, 3, 2)
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    v0, v1 = b - a, c - a
    den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    out = np.full((len(uv_query), 3), np.nan)
    for i, q in enumerate(np.asarray(uv_query, dtype=np.float64).reshape(-1, 2)):
        w = q - a
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = (w[:, 0] * v1[:, 1] - w[:, 1] * v1[:, 0]) / den
            l2 = (v0[:, 0] * w[:, 1] - v0[:, 1] * w[:, 0]) / den
        l0 = 1 - l1 - l2
        inside = np.flatnonzero((l0 >= -1e-12) & (l1 >= -1e-12) & (l2 >= -1e-12) & (np.abs(den) > 0))
        if not len(inside):
            raise InputError(f"UV {q.tolist()} is not on the mesh", field="feature_points")
        f = inside[0]
        Vf = mesh.vertices[mesh.faces[f]]
        out[i] = l0[f] * Vf[0] + l1[f] * Vf[1] + l2[f] * Vf[2]
    return out


def _workers() -> int:
    """Threads for independent work items (textures, photos): the cores, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


class _Clock:
    """Wall and process-CPU time per stage."""

    def __init__(self):
        self.t0 = self.t = time.perf_counter()
        self.c0 = self.c = time.process_time()
        self.laps: dict = {}

    def lap(self, name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.laps[name] = {"wall_s": round(t - self.t, 3), "cpu_s": round(c - self.c, 3)}
        self.t, self.c = t, c

    def result(self) -> dict:
        return {**self.laps, "total": {"wall_s": round(self.t - self.t0, 3), "cpu_s": round(self.c - self.c0, 3)}}


def _build_scene(*, name: str, seed: int, parts: list[_Part], charts: list[_Chart], paintings: list[dict],
                 field_: DisplacementField, texel: float, light: dict, sensor: dict, station: np.ndarray,
                 scan_kw: dict, cameras: list[Camera], photo_params: list[dict], params: dict) -> SyntheticScene:
    clock = _Clock()
    lm_factor = max(1, round(light["map_texel"] / texel))
    H, W = _pack(charts, texel, lm_factor)
    atlas = np.zeros((H, W, 4), np.uint8)
    trng = _rng(seed, "texture")
    seeds = [int(trng.integers(2 ** 63)) for _ in charts]

    def paint(k):
        ch = charts[k]
        tex = _chart_texture(ch, texel, np.random.default_rng(seeds[k]), paintings)
        atlas[ch.oy:ch.oy + tex.shape[0], ch.ox:ch.ox + tex.shape[1]] = tex

    with ThreadPoolExecutor(_workers()) as pool:  # numpy / OpenCV release the GIL; charts do not overlap
        list(pool.map(paint, sorted(range(len(charts)), key=lambda k: -charts[k].na * charts[k].nb)))
    clock.lap("texture")
    mesh, face_part = _assemble_mesh(parts, charts, field_, texel, atlas)
    clock.lap("mesh")
    light = dict(light, map_factor=lm_factor)
    lightmap = _bake_lightmap(charts, field_, texel, (H, W), lm_factor, light, mesh.raycasting_scene(),
                              _rng(seed, "texture", 1))
    clock.lap("lightmap")

    chart_ix = {c.name: k for k, c in enumerate(charts)}
    features, pinfo = [], []
    corners = (("bottom_left", 0, 0), ("bottom_right", 1, 0), ("top_right", 1, 1), ("top_left", 0, 1))
    for p in paintings:
        ch = charts[chart_ix[p["chart"]]]
        f = p["frame"]
        ab_out = np.array([[p["a0"] - f + i * (p["width"] + 2 * f), p["b0"] - f + j * (p["height"] + 2 * f)]
                           for _, i, j in corners])
        ab_in = np.array([[p["a0"] + i * p["width"], p["b0"] + j * p["height"]] for _, i, j in corners])
        xyz_out = _locate_uv(mesh, _chart_uv(ch, ab_out, texel, (H, W)))
        xyz_in = _locate_uv(mesh, _chart_uv(ch, ab_in, texel, (H, W)))
        for (cn, _, _), X in zip(corners, xyz_out):
            features.append({"name": f"{p['image']}/{cn}", "painting": p["image"], "corner": cn, "xyz": X})
        pinfo.append({"image": p["image"], "part": p["chart"], "size_m": [p["width"], p["height"]],
                      "frame_m": f, "target_m": p.get("target", 0.0), "chart_origin_m": [p["a0"], p["b0"]],
                      "frame_corners_world": xyz_out.tolist(), "picture_corners_world": xyz_in.tolist(),
                      "corner_order": [c[0] for c in corners]})

    scene = SyntheticScene(name=name, seed=seed, mesh=mesh, atlas=atlas, lightmap=lightmap, texel_size=texel,
                           face_part=face_part,
                           part_names=[p.name for p in parts], light=light, sensor=sensor, scan=None,
                           station=station, cameras=cameras, photos=[], photo_jpeg=[], photo_params=photo_params,
                           paintings=pinfo, feature_points=features, meta={})
    clock.lap("features")
    scene.scan = scene.simulate_scan(station, **scan_kw)
    clock.lap("scan")
    if cameras:  # warm the shared caches (BVH, rays of the shared intrinsics, texture copies) once
        scene._camera_dirs(cameras[0], int(sensor["supersample"]))
        _ = scene.mips
        scene._fast_hits(cameras[0].center, np.array([[0.0, 0.0, 1.0]], np.float32))
    with ThreadPoolExecutor(_workers()) as pool:  # each photo is independent and deterministic
        shots = list(pool.map(lambda cp: scene.render_photo(cp[0], return_jpeg=True, **cp[1]),
                              zip(cameras, photo_params)))
    scene.photos = [img for img, _ in shots]
    scene.photo_jpeg = [data for _, data in shots]
    clock.lap("photos")
    scene.meta.update(params)
    scene.meta.update(_view_stats(scene))
    clock.lap("stats")
    scene.meta["atlas_size"] = [int(W), int(H)]
    scene.meta["vertices"], scene.meta["faces"] = mesh.n_vertices, mesh.n_faces
    scene.meta["scan_points"] = len(scene.scan)
    scene.meta["camera_centres"] = [c.center.tolist() for c in cameras]
    scene.timings = clock.result()
    log.info("synthetic %s: %d faces, %d scan points, %d photos %dx%d in %.1f s (CPU %.1f s)", name, mesh.n_faces,
             len(scene.scan), len(cameras), cameras[0].width if cameras else 0, cameras[0].height if cameras else 0,
             scene.timings["total"]["wall_s"], scene.timings["total"]["cpu_s"])
    return scene


def _view_stats(scene: SyntheticScene, width: int = 160) -> dict:
    """Depth statistics per photo and the pairwise overlap (fraction of i's surface seen by j)."""
    cams = [c.scaled(width / c.width) for c in scene.cameras]
    casts = [scene.cast_camera(c) for c in cams]
    n = len(cams)
    ov = np.zeros((n, n))
    depth_stats = []
    for i, ci in enumerate(casts):
        d = ci["depth"]
        ok = np.isfinite(d)
        depth_stats.append([float(np.nanmin(d)), float(np.nanmedian(d)), float(np.nanmax(d))] if ok.any()
                           else None)
        X = ci["xyz"][ok]
        for j in range(n):
            if i == j or not len(X):
                ov[i, j] = 1.0 if i == j else 0.0
                continue
            ov[i, j] = float(scene.visible(cams[j], X, depth=casts[j]["depth"], rel_tol=0.02).mean())
    fin = [s for s in depth_stats if s is not None]
    return {"depth_per_photo_m": depth_stats,
            "scene_depth_m": [min(s[0] for s in fin), float(np.median([s[1] for s in fin])), max(s[2] for s in fin)]
            if fin else None,
            "overlap": np.round(ov, 3).tolist(),
            "overlap_next": [float(ov[i, i + 1]) for i in range(n - 1)]}


def _intrinsics(rng, size, fov_deg: float) -> dict:
    W, H = int(size[0]), int(size[1])
    f = 0.5 * W / math.tan(math.radians(fov_deg) / 2) * (1 + rng.uniform(-0.02, 0.02))
    k1 = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.04, 0.1))
    k2 = float(rng.uniform(-0.02, 0.02))
    return {"fx": f, "fy": f * (1 + rng.uniform(-0.001, 0.001)), "cx": (W - 1) / 2 + rng.uniform(-0.01, 0.01) * W,
            "cy": (H - 1) / 2 + rng.uniform(-0.01, 0.01) * H, "dist": [k1, k2, 0.0, 0.0, 0.0], "W": W, "H": H}


def _camera(intr: dict, eye, target, roll_deg: float, name: str) -> Camera:
    R = look_at_rotation(eye, target)
    c, s = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R
    return Camera(intr["W"], intr["H"], intr["fx"], intr["fy"], intr["cx"], intr["cy"], intr["dist"], R,
                  -R @ np.asarray(eye, dtype=np.float64), name)


def _photo_params(seed: int, n: int) -> list[dict]:
    rng = _rng(seed, "photos", 10 ** 6)
    out = []
    for i in range(n):
        out.append({"exposure": float(math.exp(rng.uniform(math.log(0.75), math.log(1.35)))),
                    "white_balance": (float(rng.uniform(0.88, 1.12)), 1.0, float(rng.uniform(0.88, 1.12))),
                    "noise_seed": i + 1})
    return out


def _xyz(x, y, z) -> np.ndarray:
    return np.stack(np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64),
                                        np.asarray(z, np.float64)), axis=-1)


def _const(v) -> Callable:
    return lambda P: np.tile(np.asarray(v, np.float64), (len(P), 1))


def _station(position, yaw_deg: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = position
    return T


# ----------------------------------------------------------------------------- the grotto
def make_grotto(seed: int = 0, *, n_photos: int = 12, photo_size=(1600, 1200), scan_step_deg: float = 0.2,
                texel_size: float = 0.003, mesh_spacing: float = 0.05, roughness: float = 0.01,
                range_noise: float = 0.002, intensity_noise: float = 0.01, intensity_mode: str = "nir",
                supersample: int = 1, fov_deg: float = 64.0, light_map_texel: float = 0.02,
                scale: float = 1.0, scan_colour: bool = False) -> SyntheticScene:
    """A barrel-vaulted painted niche with a pillar, one scan station and ``n_photos`` photos.

    Geometry (world = scan frame, z up): niche ``x ∈ [-2, 2]`` (4 m wide), ``y ∈ [0, 3.2]`` (deep,
    open towards −y), walls 2 m high under a semicircular barrel vault (apex 4 m), flat back wall
    at ``y = 3.2``, floor tiles, a stone pillar (r = 0.16 m) at (1.0, 1.9) that hides parts of the
    walls from the scanner and from some photos; everything displaced by a smooth field of RMS
    ``roughness`` (carved rock). About 62k triangles at the default ``mesh_spacing``; the parts (floor,
    walls and vault as one grid; back wall; pillar) overlap by 10 cm inside the rock instead of
    sharing edges, so the mesh has hidden faces and is not one manifold (ray casting sees the
    union exactly). Six paintings
    (back wall ×3, side walls, vault) in dark frames with corner targets; a lamp at (−0.9, 0.1, 2.7).
    Scanner at (−0.45, 1.35, 1.55) with a seeded yaw, full 360° × (−60°…90°) at ``scan_step_deg``
    (0.2°: 751 × 1800 grid, ≈ 1.1 M points, ≈ 8 mm spacing at the median range of 2.3 m). Photos on
    an arc of radius ≈ 1.65 m around (0, 1.75) in the niche's mouth, 1.35–1.75 m high, each aimed
    across the niche at the opposite walls (1.2–4.2 m away) with a repeating tilt of 0°/12°/26°/12°;
    neighbours overlap by 50–80 %. One camera (shared intrinsics): horizontal field of view
    ``fov_deg`` ±2 %, principal point within 1 % of the centre, ``|k1| ∈ [0.04, 0.1]``,
    ``|k2| ≤ 0.02``; per-photo exposure (0.75–1.35) and white balance (R, B gains 0.88–1.12).

    ``scale`` multiplies ``photo_size`` and divides ``scan_step_deg`` (0.5: 800×600 photos and a
    0.4° scan, as in the tests); ``scan_colour``: the scan also has RGB (the albedo in sRGB, as a
    scanner's camera sees it under flat light); ``texel_size`` (m) and ``mesh_spacing`` (m) set texture and mesh
    resolution, ``light_map_texel`` (m) the resolution of the baked lighting.
    """
    W_, D, Hs = 4.0, 3.2, 2.0
    R = W_ / 2
    m = 0.1  # overlap margin of parts (hidden in the rock)
    sp = float(mesh_spacing)
    photo_size = (max(16, round(photo_size[0] * scale)), max(12, round(photo_size[1] * scale)))
    scan_step = scan_step_deg / scale
    grng = _rng(seed, "geometry")
    lam_min = max(4 * sp, 0.15)
    field_ = DisplacementField.random(grng, 32, lam_min, 2.5, roughness, slope=1.2)

    # --- tube: floor, right wall, vault, left wall as one periodic grid over (profile, y)
    segs = [("floor", W_), ("right_wall", Hs), ("vault", math.pi * R), ("left_wall", Hs)]
    prof_t, prof_seg, seg_start, seg_n = [], [], [], []
    for k, (_, length) in enumerate(segs):
        n = max(2, math.ceil(length / (sp if k != 2 else sp * 0.8)))
        seg_start.append(len(prof_t))
        seg_n.append(n)
        prof_t += list(np.arange(n) / n)
        prof_seg += [k] * n
    prof_t, prof_seg = np.array(prof_t), np.array(prof_seg)

    def prof_xz(seg, t):
        x = np.select([seg == 0, seg == 1, seg == 2, seg == 3],
                      [-R + t * W_, np.full_like(t, R), R * np.cos(t * math.pi), np.full_like(t, -R)])
        z = np.select([seg == 0, seg == 1, seg == 2, seg == 3],
                      [np.zeros_like(t), t * Hs, Hs + R * np.sin(t * math.pi), Hs * (1 - t)])
        return x, z

    ys = _samples(0.0, D + m, sp)
    npf = len(prof_t)
    px, pz = prof_xz(prof_seg, prof_t)
    P = np.stack([np.tile(px, len(ys)), np.repeat(ys, npf), np.tile(pz, len(ys))], axis=1)
    faces, rc = _grid_cells(len(ys), npf, wrap=True)
    faces, rc = _orient(P, faces, rc, lambda c: np.stack([-c[:, 0], 0 * c[:, 1], 0.6 * Hs - c[:, 2]], axis=1))
    fseg = prof_seg[rc[:, :, 1].min(axis=1) % npf]  # a cell belongs to the segment of its first column ...
    j = rc[:, :, 1] - np.array(seg_start)[fseg][:, None]  # ... and uses that segment's local index
    t = j / np.array(seg_n)[fseg][:, None]
    y = ys[rc[:, :, 0]]
    a = np.select([fseg[:, None] == 0, fseg[:, None] == 1, fseg[:, None] == 2, fseg[:, None] == 3],
                  [t * W_, D - y, R * math.pi * (1 - t), y])
    b = np.select([fseg[:, None] == 0, fseg[:, None] == 1, fseg[:, None] == 2, fseg[:, None] == 3],
                  [D - y, t * Hs, y, Hs * (1 - t)])
    pr, pc = 0.16, np.array([1.0, 1.9])
    charts = [
        _Chart("floor", 0.0, W_, -m, D, "floor", lambda a, b: 0 * a + 0 * b,
               lambda a, b: _xyz(a - R, D - b, 0.0), _const([0, 0, 1])),
        _Chart("right_wall", -m, D, 0.0, Hs, "plaster", None, lambda a, b: _xyz(R, D - a, b), _const([-1, 0, 0])),
        _Chart("vault", 0.0, R * math.pi, 0.0, D + m, "plaster", lambda a, b: Hs + R * np.sin(np.pi - a / R) + 0 * b,
               lambda a, b: _xyz(R * np.cos(np.pi - a / R), b, Hs + R * np.sin(np.pi - a / R)),
               lambda P: np.stack([-P[:, 0], 0 * P[:, 1], Hs - P[:, 2]], axis=1)),
        _Chart("left_wall", 0.0, D + m, 0.0, Hs, "plaster", None, lambda a, b: _xyz(-R, a, b), _const([1, 0, 0])),
        _Chart("back_wall", -m, W_ + m, -m, Hs + R + m, "plaster", None, lambda a, b: _xyz(a - R, D, b),
               _const([0, -1, 0])),
        _Chart("pillar", 0.0, 2 * math.pi * pr, -0.15, Hs + R + 0.3, "stone", None,
               lambda a, b: _xyz(pc[0] + pr * np.cos(2 * np.pi - a / pr), pc[1] + pr * np.sin(2 * np.pi - a / pr), b),
               lambda P: np.stack([P[:, 0] - pc[0], P[:, 1] - pc[1], 0 * P[:, 2]], axis=1)),
    ]
    tube = _Part("niche", P, faces, np.stack([a, b], axis=2), fseg.astype(np.int64))

    # --- back wall: a plane grid at y = D, trimmed to the profile dilated by m
    bx = _samples(-R - m, R + m, sp)
    bz = _samples(-m, Hs + R + m, sp)
    BP = np.stack([np.tile(bx, len(bz)), np.full(len(bx) * len(bz), D), np.repeat(bz, len(bx))], axis=1)
    bf, brc = _grid_cells(len(bz), len(bx))
    inside = (((np.abs(BP[:, 0]) <= R + m) & (BP[:, 2] <= Hs))
              | ((BP[:, 2] > Hs) & (BP[:, 0] ** 2 + (BP[:, 2] - Hs) ** 2 <= (R + m) ** 2)))
    keep = inside[bf].any(axis=1)
    bf, brc = bf[keep], brc[keep]
    bf, brc = _orient(BP, bf, brc, lambda c: np.tile([0.0, -1.0, 0.0], (len(c), 1)))
    bab = np.stack([bx[brc[:, :, 1]] + R, bz[brc[:, :, 0]]], axis=2)
    back = _Part("back_wall", BP, bf, bab, np.full(len(bf), 4, np.int64))

    # --- pillar
    nphi = max(24, math.ceil(2 * math.pi * pr / (sp * 0.5)))
    phis = np.arange(nphi) / nphi * 2 * math.pi
    pzs = _samples(-0.15, Hs + R + 0.3, sp)
    PP = np.stack([np.tile(pc[0] + pr * np.cos(phis), len(pzs)), np.tile(pc[1] + pr * np.sin(phis), len(pzs)),
                   np.repeat(pzs, nphi)], axis=1)
    pf, prc = _grid_cells(len(pzs), nphi, wrap=True)
    pf, prc = _orient(PP, pf, prc, lambda c: np.stack([c[:, 0] - pc[0], c[:, 1] - pc[1], 0 * c[:, 2]], axis=1))
    pab = np.stack([(2 * math.pi * pr) * (1 - prc[:, :, 1] / nphi), pzs[prc[:, :, 0]]], axis=2)
    pillar = _Part("pillar", PP, pf, pab, np.full(len(pf), 5, np.int64))

    fr, tq = 0.08, 0.06
    paintings = [
        {"image": "astronaut", "chart": "back_wall", "a0": 0.25, "b0": 0.55, "width": 1.35, "height": 1.35},
        {"image": "coffee", "chart": "back_wall", "a0": 2.25, "b0": 0.75, "width": 1.5, "height": 1.0},
        {"image": "hubble_deep_field", "chart": "back_wall", "a0": 1.42, "b0": 2.35, "width": 1.16, "height": 1.01},
        {"image": "chelsea", "chart": "left_wall", "a0": 0.85, "b0": 0.55, "width": 1.5, "height": 1.0},
        {"image": "rocket", "chart": "right_wall", "a0": 0.7, "b0": 0.5, "width": 1.5, "height": 1.0},
        {"image": "immunohistochemistry", "chart": "vault", "a0": math.pi * R / 2 - 0.7, "b0": 1.0, "width": 1.4,
         "height": 1.4},
    ]
    for p in paintings:
        p["frame"], p["target"] = fr, tq

    station = _station([-0.45, 1.35, 1.55], float(grng.uniform(-180, 180)))
    crng = _rng(seed, "cameras")
    intr = _intrinsics(_rng(seed, "intrinsics"), photo_size, fov_deg)
    cams = []
    centre = np.array([0.0, 1.75])
    phis_c = np.linspace(-55, 55, n_photos) if n_photos > 1 else np.array([0.0])
    tilts = [0.0, 12.0, 26.0, 12.0]
    for i, ph in enumerate(phis_c):
        p = math.radians(ph + crng.uniform(-2, 2))
        rho = 1.65 + crng.uniform(-0.1, 0.1)
        eye = np.array([rho * math.sin(p), centre[1] - rho * math.cos(p),
                        1.4 + 0.3 * (i % 2) + crng.uniform(-0.05, 0.05)])
        aim = centre - eye[:2]
        aim /= np.linalg.norm(aim)
        sw = math.radians(crng.uniform(-8, 8))
        aim = np.array([aim[0] * math.cos(sw) - aim[1] * math.sin(sw), aim[0] * math.sin(sw) + aim[1] * math.cos(sw)])
        tilt = math.radians(tilts[i % 4] + crng.uniform(-3, 3))
        d = np.array([aim[0] * math.cos(tilt), aim[1] * math.cos(tilt), math.sin(tilt)])
        cams.append(_camera(intr, eye, eye + d, crng.uniform(-3, 3), f"IMG_{i + 1:04d}"))

    light = {"position": [-0.9, 0.1, 2.7], "radius": 0.12, "samples": 6, "reference_distance": 1.5, "falloff": 1.0,
             "ambient": [0.34, 0.35, 0.37], "diffuse": [0.80, 0.75, 0.66], "ao_samples": 8, "ao_distance": 0.8,
             "map_texel": float(light_map_texel)}
    sensor = {"gain": 1.25, "vignetting": 0.3, "noise": 1.0, "supersample": int(supersample), "jpeg_quality": 92,
              "psf_sigma_px": 0.5, "intrinsics_shared": True}
    params = {"scene": "grotto", "seed": seed, "n_photos": n_photos, "photo_size": list(photo_size),
              "scan_step_deg": scan_step, "texel_size_m": texel_size, "mesh_spacing_m": sp, "roughness_m": roughness,
              "niche": {"width": W_, "depth": D, "wall_height": Hs, "vault_radius": R, "pillar_centre": pc.tolist(),
                        "pillar_radius": pr}}
    scan_kw = {"step_deg": scan_step, "range_noise": range_noise, "intensity_noise": intensity_noise,
               "intensity_mode": intensity_mode, "colour": bool(scan_colour)}
    return _build_scene(name="grotto", seed=seed, parts=[tube, back, pillar], charts=charts, paintings=paintings,
                        field_=field_, texel=texel_size, light=light, sensor=sensor, station=station, scan_kw=scan_kw,
                        cameras=cams, photo_params=_photo_params(seed, len(cams)), params=params)


# ----------------------------------------------------------------------------- the wall
def make_wall(seed: int = 0, *, n_photos: int = 6, photo_size=(1600, 1200), scan_step_deg: float = 0.1,
              texel_size: float = 0.003, mesh_spacing: float = 0.05, bulge: float = 0.04,
              range_noise: float = 0.002, intensity_noise: float = 0.01, intensity_mode: str = "nir",
              supersample: int = 1, fov_deg: float = 64.0, distance: float = 2.2, light_map_texel: float = 0.02,
              scale: float = 1.0) -> SyntheticScene:
    """A near-planar painted wall (8 × 3.6 m, plane y ≈ 0 facing −y) with a scan and a photo strip.

    The wall bulges towards the viewer by ``bulge`` m (a smooth bump, σ ≈ 1.8 × 1.2 m) plus 2 mm
    irregularities. Five paintings (0.9 m high, with corner targets) in a row at 1.0–2.1 m height.
    Scanner at (0.4, −4.5, 1.6) facing the wall, a 120° × (−35°…45°) window at ``scan_step_deg``.
    ``n_photos`` roughly fronto-parallel photos (yaw ±4°, pitch ±3°, roll ±2°) at ``distance`` m from
    the wall, 1.0 m apart along x: a mosaic strip with ≈ 55–60 % overlap between neighbours.
    Parameters as in :func:`make_grotto`.
    """
    Ww, Hw = 8.0, 3.6
    sp = float(mesh_spacing)
    photo_size = (max(16, round(photo_size[0] * scale)), max(12, round(photo_size[1] * scale)))
    scan_step = scan_step_deg / scale
    grng = _rng(seed, "geometry")
    rough = DisplacementField.random(grng, 24, max(4 * sp, 0.15), 1.5, 0.002, direction=(0, 1, 0), slope=1.0)
    bx0, bz0 = float(grng.uniform(-1.0, 1.0)), float(grng.uniform(1.2, 2.2))

    def field_(X):
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        d = rough(X)
        g = np.exp(-(((X[:, 0] - bx0) / 1.8) ** 2 + ((X[:, 2] - bz0) / 1.2) ** 2) / 2)
        d[:, 1] -= bulge * g  # bulges towards the viewer (−y)
        return d

    xs = _samples(-Ww / 2, Ww / 2, sp)
    zs = _samples(0.0, Hw, sp)
    P = np.stack([np.tile(xs, len(zs)), np.zeros(len(xs) * len(zs)), np.repeat(zs, len(xs))], axis=1)
    f, rc = _grid_cells(len(zs), len(xs))
    f, rc = _orient(P, f, rc, lambda c: np.tile([0.0, -1.0, 0.0], (len(c), 1)))
    ab = np.stack([xs[rc[:, :, 1]] + Ww / 2, zs[rc[:, :, 0]]], axis=2)
    wall = _Part("wall", P, f, ab, np.zeros(len(f), np.int64))
    charts = [_Chart("wall", 0.0, Ww, 0.0, Hw, "plaster", None, lambda a, b: _xyz(a - Ww / 2, 0.0, b),
                     _const([0, -1, 0]))]
    names = ["astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry"]
    aspects = {"astronaut": 1.0, "coffee": 1.5, "chelsea": 451 / 300, "rocket": 640 / 427,
               "immunohistochemistry": 1.0}
    hgt = 0.9
    widths = [hgt * aspects[n] for n in names]
    gap = (Ww - 0.6 - sum(widths)) / (len(names) - 1)
    paintings, a0 = [], 0.3
    for n, w in zip(names, widths):
        paintings.append({"image": n, "chart": "wall", "a0": a0, "b0": 1.1 + float(grng.uniform(-0.1, 0.1)),
                          "width": w, "height": hgt, "frame": 0.07, "target": 0.05})
        a0 += w + gap
    station = _station([0.4, -4.5, 1.6], 90.0 + float(grng.uniform(-20, 20)))
    yaw_local = 90.0 - math.degrees(math.atan2(station[1, 0], station[0, 0]))  # wall direction in the scanner frame
    crng = _rng(seed, "cameras")
    intr = _intrinsics(_rng(seed, "intrinsics"), photo_size, fov_deg)
    cams = []
    xs_c = (np.arange(n_photos) - (n_photos - 1) / 2) * 1.0
    for i, x in enumerate(xs_c):
        eye = np.array([x + crng.uniform(-0.08, 0.08), -distance + crng.uniform(-0.1, 0.1),
                        1.6 + crng.uniform(-0.1, 0.1)])
        yaw, pitch = math.radians(crng.uniform(-4, 4)), math.radians(crng.uniform(-3, 3))
        d = np.array([math.sin(yaw) * math.cos(pitch), math.cos(yaw) * math.cos(pitch), math.sin(pitch)])
        cams.append(_camera(intr, eye, eye + d, crng.uniform(-2, 2), f"IMG_{i + 1:04d}"))
    light = {"position": [-3.0, -3.5, 3.6], "radius": 0.2, "samples": 6, "reference_distance": 4.0, "falloff": 2.0,
             "ambient": [0.32, 0.32, 0.33], "diffuse": [0.82, 0.78, 0.70], "ao_samples": 6, "ao_distance": 0.8,
             "map_texel": float(light_map_texel)}
    sensor = {"gain": 1.2, "vignetting": 0.3, "noise": 1.0, "supersample": int(supersample), "jpeg_quality": 92,
              "psf_sigma_px": 0.5, "intrinsics_shared": True}
    params = {"scene": "wall", "seed": seed, "n_photos": n_photos, "photo_size": list(photo_size),
              "scan_step_deg": scan_step, "texel_size_m": texel_size, "mesh_spacing_m": sp,
              "wall": {"width": Ww, "height": Hw, "bulge_m": bulge, "bulge_centre_xz": [bx0, bz0],
                       "plane": "y = 0, normal -y"}, "photo_distance_m": distance}
    scan_kw = {"step_deg": scan_step, "range_noise": range_noise, "intensity_noise": intensity_noise,
               "intensity_mode": intensity_mode, "azimuth_deg": (yaw_local - 60.0, yaw_local + 60.0),
               "elevation_deg": (-35.0, 45.0)}
    return _build_scene(name="wall", seed=seed, parts=[wall], charts=charts, paintings=paintings,
                        field_=field_, texel=texel_size, light=light, sensor=sensor, station=station, scan_kw=scan_kw,
                        cameras=cams, photo_params=_photo_params(seed, len(cams)), params=params)
