"""PMVS2 folders (Furukawa & Ponce): camera projection matrices (``txt/``), models, options.

A PMVS folder holds ``txt/NNNNNNNN.txt`` (camera ``NNNNNNNN``), ``visualize/NNNNNNNN.{jpg,ppm}``
(the undistorted image of that camera), ``models/`` and option files. Some tools add an
``image_list.txt`` mapping ``NNNNNNNN`` to the original image name; it is read when present.
Bundle2PMVS folders may keep Bundler's ``bundle.out`` (+ ``list.txt``), VisualSFM's export a
``cameras_v2.txt``: :func:`read_pmvs_folder` reads them and compares them with ``txt/``.

The second half of this module reads the models (``.patch``, ``.ply``, ``.pset``) and option
files; see the section header there for the patch file layout.

Camera files::

    CONTOUR
    p00 p01 p02 p03
    p10 p11 p12 p13
    p20 p21 p22 p23

``P ≃ K [R | t]`` maps a world point to pixels of the *undistorted* image, with integer pixel
coordinates at pixel centres (OpenCV's convention, so photoreg's K goes in unchanged). P may
carry any scale and sign (Bundle2PMVS writes ``P = −K' [R_b | t_b]`` with
``K' = [[−f, 0, (w−1)/2], [0, f, (h−1)/2], [0, 0, 1]]`` from Bundler's −Z camera, which is the
same camera as ``K [R | t]`` in photoreg's convention); the reader decomposes it by RQ. PMVS has
no distortion model: :func:`write_pmvs_cameras` refuses distorted cameras unless
``undistort=True``, in which case it writes :func:`undistorted_camera` and the caller must write
the images resampled into it (``camera.undistort_image(img, undistorted_camera(camera))``).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..camera import Camera, rq
from ..errors import InputError
from .cameras import atomic_write, fmt_floats, located, read_text_file
from .cameras import image_size as _probe_size

__all__ = ["undistorted_camera", "pmvs_projection", "read_pmvs_camera", "read_pmvs_cameras", "write_pmvs_cameras",
           "read_pmvs_image_list", "OrientedPoints", "PatchSet", "PmvsFolder", "read_pmvs_patches", "read_pmvs_ply",
           "read_pmvs_pset", "read_pmvs_options", "read_cameras_v2", "read_pmvs_folder"]

log = logging.getLogger(__name__)

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".ppm", ".png", ".JPG", ".PPM", ".PNG", ".tif", ".tiff")


# =========================================================================================== cameras (txt/)
def undistorted_camera(camera: Camera) -> Camera:
    """The distortion-free camera PMVS (and mvs-texturing, OpenMVS) gets for ``camera``: same pose, size and
    principal point, no distortion, the focal length scaled so the resampled photo has no black border
    (:meth:`Camera.border_free`; with the same K, about 7 % of a grotto photo was black corners, which texturing
    baked into the atlas). A camera without distortion is itself.

    Resample the photo into it with ``camera.undistort_image(image, undistorted_camera(camera))``.
    """
    out = camera.copy(dist=np.zeros(5))
    return camera.border_free(out) if camera.has_distortion else out


def pmvs_projection(camera: Camera) -> np.ndarray:
    """The 3×4 ``P = K [R | t]`` PMVS uses (distortion ignored: pass an undistorted camera)."""
    return camera.P


def read_pmvs_image_list(folder) -> dict[str, str]:
    """``image_list.txt`` of a PMVS folder as {"00000000": "original.jpg"}; empty when absent."""
    p = Path(folder) / "image_list.txt"
    if not p.is_file():
        return {}
    out = {}
    for ln in read_text_file(p, "PMVS image list").splitlines():
        tok = ln.split()
        if len(tok) >= 2:
            out[tok[0]] = tok[1]
    return out


def _image_for(txt_path: Path) -> Path | None:
    root = txt_path.parent.parent
    for suf in _IMAGE_SUFFIXES:
        cand = root / "visualize" / (txt_path.stem + suf)
        if cand.is_file():
            return cand
    return None


def read_pmvs_camera(path, image_size: tuple[int, int] | None = None, name: str | None = None) -> Camera:
    """One ``txt/NNNNNNNN.txt`` as an (undistorted) :class:`Camera`.

    The image size is ``image_size`` or that of ``visualize/NNNNNNNN.*`` next to ``txt/``.
    The name is ``name``, else the original name from ``image_list.txt``, else ``NNNNNNNN``.
    """
    path = Path(path)
    text = read_text_file(path, "PMVS camera file")
    tok = text.split()
    if not tok or tok[0] != "CONTOUR":
        raise InputError(f"expected 'CONTOUR' then 12 numbers, the file starts with {text[:20]!r}", path=path,
                         field="CONTOUR")
    if len(tok) < 13:
        raise InputError(f"the projection matrix has {len(tok) - 1} numbers, expected 12 (3 rows of 4); the file is "
                         "truncated", path=path, field="P")
    try:
        P = np.array([float(v) for v in tok[1:13]]).reshape(3, 4)
    except ValueError:
        raise InputError("the projection matrix holds non-numbers", path=path, field="P") from None
    if not np.isfinite(P).all() or abs(np.linalg.det(P[:, :3])) < 1e-300:
        raise InputError("the projection matrix is singular or not finite", path=path, field="P")
    if image_size is None:
        img = _image_for(path)
        if img is None:
            raise InputError("no visualize/ image next to txt/ to give the image size (PMVS reads its images from "
                             "visualize/NNNNNNNN.jpg; put them there, or pass image_size=(w, h) from Python)",
                             path=path, field="image_size")
        image_size = _probe_size(img)
    if name is None:
        name = read_pmvs_image_list(path.parent.parent).get(path.stem, path.stem)
    M = P[:, :3] * np.sign(np.linalg.det(P[:, :3]))
    K, _ = rq(M)
    if abs(K[0, 1]) > 1e-6 * abs(K[0, 0]):
        log.warning("%s: projection has skew %.3g px (K[0,1]/K[2,2]); it is dropped", path, K[0, 1] / K[2, 2])
    w, h = image_size
    with located(path):
        return Camera.from_projection(P, w, h, name=name)


def _camera_files(folder: Path) -> tuple[Path, list[Path]]:
    """The ``txt/`` folder of a PMVS folder (or the ``txt`` folder itself) and its ``NNNNNNNN.txt`` files."""
    txt = folder if folder.name == "txt" and not (folder / "txt").is_dir() else folder / "txt"
    return txt, sorted(p for p in txt.glob("*.txt") if re.fullmatch(r"\d+", p.stem))


def pmvs_image_stems(folder) -> dict[str, str]:
    """{camera name: ``NNNNNNNN``} for the cameras of a PMVS folder that ``image_list.txt`` names after their
    original photo (:func:`read_pmvs_camera`): their image is ``visualize/NNNNNNNN.*``. Empty for a path that
    is no PMVS folder."""
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    txt, files = _camera_files(folder)
    names = read_pmvs_image_list(txt.parent)
    return {names[p.stem]: p.stem for p in files if p.stem in names}


def read_pmvs_cameras(folder, image_size: tuple[int, int] | None = None) -> list[Camera]:
    """Every ``txt/NNNNNNNN.txt`` of a PMVS folder (or of the ``txt`` folder itself), in index order."""
    txt, files = _camera_files(Path(folder))
    if not files:
        raise InputError("no txt/NNNNNNNN.txt camera files", path=txt)
    return [read_pmvs_camera(p, image_size=image_size) for p in files]


def write_pmvs_cameras(folder, cameras: Sequence[Camera], *, undistort: bool = False, image_names=None,
                       write_image_list: bool = True) -> list[Path]:
    """Write ``txt/NNNNNNNN.txt`` for each camera (index = position) and ``image_list.txt``.

    Cameras with distortion raise :class:`InputError` unless ``undistort=True`` (then their
    :func:`undistorted_camera` is written; the caller writes the matching undistorted images to
    ``visualize/NNNNNNNN.jpg``). ``image_list.txt`` (``NNNNNNNN name``) records the names
    (``image_names`` or the cameras' names) when ``write_image_list`` and names are known.
    """
    folder = Path(folder)
    cameras = list(cameras)
    out = []
    for i, c in enumerate(cameras):
        if c.has_distortion:
            if not undistort:
                raise InputError(f"camera {i} ({c.name!r}) has lens distortion {c.dist.tolist()}; PMVS needs "
                                 "undistorted images: pass undistort=True and write each image resampled with "
                                 "camera.undistort_image(img, undistorted_camera(camera))", field="dist")
            c = undistorted_camera(c)
        P = pmvs_projection(c)
        body = "CONTOUR\n" + "\n".join(fmt_floats(row) for row in P) + "\n"
        out.append(atomic_write(folder / "txt" / f"{i:08d}.txt", body))
    for stale in sorted((folder / "txt").glob("*.txt")):
        if re.fullmatch(r"\d+", stale.stem) and int(stale.stem) >= len(cameras):
            log.info("%s: removing stale camera file %s", folder, stale.name)
            stale.unlink()
    names = [str(n) for n in image_names] if image_names is not None else [c.name for c in cameras]
    if len(names) != len(cameras):
        raise InputError(f"{len(names)} image names for {len(cameras)} cameras", field="image_names")
    if write_image_list and all(names):
        for n in names:
            if any(ch.isspace() for ch in n):
                raise InputError(f"image name {n!r} contains whitespace, which image_list.txt cannot hold",
                                 field="image_names")
        out.append(atomic_write(folder / "image_list.txt",
                                "".join(f"{i:08d} {n}\n" for i, n in enumerate(names))))
    return out


# =========================================================================================== models, options, folder
# PMVS2 writes, for an option file ``option-0000``, ``models/option-0000.patch`` (every patch with
# its visibility), ``models/option-0000.ply`` (the same points, oriented, with colour) and
# ``models/option-0000.pset`` (``x y z nx ny nz`` per line, for Poisson reconstruction).
#
# Patch file (PMVS2 ``Patch::operator<<``; image indices are the ``NNNNNNNN`` numbers of txt/)::
#
#     PATCHES                       (header)
#     <number of patches>
#     PATCHS                        (one block per patch; PATCHA blocks carry 2 more numbers)
#     x y z w                       position, homogeneous (w = 1)
#     nx ny nz 0                    normal
#     ncc dscale ascale             photo-consistency score and two debug values
#     <n>                           images where the patch is visible (texture agrees)
#     i_1 ... i_n
#     <m>                           images where it is possibly visible (not used for the NCC)
#     j_1 ... j_m
#
# The layout is free (PMVS reads it with ``>>``), so the reader works on tokens and keeps the line
# of each one for its error messages.

@dataclass
class OrientedPoints:
    """An oriented point cloud of a PMVS model (``.ply`` or ``.pset``)."""

    xyz: np.ndarray  # (N, 3) float64
    normals: np.ndarray | None = None  # (N, 3) float64
    colors: np.ndarray | None = None  # (N, 3) uint8 RGB
    quality: np.ndarray | None = None  # (N,) float32 (the PLY's ``quality``: the patch NCC score)
    source: str = ""

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass
class PatchSet:
    """The patches of a ``.patch`` file, as arrays.

    ``visible`` / ``possibly_visible`` are ragged lists stored CSR-style: the images of patch
    ``i`` are ``visible_idx[visible_ptr[i]:visible_ptr[i + 1]]`` (PMVS image numbers).
    """

    positions: np.ndarray  # (P, 3) float64 (homogeneous coordinate divided out)
    normals: np.ndarray  # (P, 3) float64
    scores: np.ndarray  # (P, 3) float64: ncc, dscale, ascale
    visible_ptr: np.ndarray  # (P + 1,) int64
    visible_idx: np.ndarray  # int64
    possible_ptr: np.ndarray  # (P + 1,) int64
    possible_idx: np.ndarray  # int64
    lines: np.ndarray  # (P,) int64, line of each patch's PATCHS tag (1-based)
    header_count: int = 0
    source: str = ""

    def __len__(self) -> int:
        return len(self.positions)

    def visible(self, i: int) -> np.ndarray:
        return self.visible_idx[self.visible_ptr[i]:self.visible_ptr[i + 1]]

    def possibly_visible(self, i: int) -> np.ndarray:
        return self.possible_idx[self.possible_ptr[i]:self.possible_ptr[i + 1]]

    def visibility_matrix(self, image_ids: Sequence[int], *, possibly: bool = False):
        """Sparse bool (P, len(image_ids)) matrix: column k is image ``image_ids[k]``.

        ``possibly=True`` adds the possibly-visible images. Indices not in ``image_ids`` raise
        :class:`InputError` naming the patch's line.
        """
        import scipy.sparse as sp

        col = {int(v): k for k, v in enumerate(image_ids)}
        ptr, idx = self.visible_ptr, self.visible_idx
        rows = np.repeat(np.arange(len(self)), np.diff(ptr))
        if possibly:
            rows = np.concatenate([rows, np.repeat(np.arange(len(self)), np.diff(self.possible_ptr))])
            idx = np.concatenate([idx, self.possible_idx])
        lut = np.full(int(max(idx.max(initial=0), max(col, default=0))) + 1, -1, np.int64)
        for v, k in col.items():
            if v >= 0:
                lut[v] = k
        cols = np.where((idx >= 0) & (idx < len(lut)), lut[np.clip(idx, 0, len(lut) - 1)], -1)
        if (cols < 0).any():
            j = int(np.flatnonzero(cols < 0)[0])
            raise InputError(f"line {self.lines[rows[j]]}: patch {rows[j]} refers to image {idx[j]}, which is not one "
                             f"of the {len(col)} images", path=self.source or None, field="image index")
        m = sp.csr_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(len(self), len(col)))
        m.sum_duplicates()
        return m


class _PatchTokens:
    def __init__(self, text: str, path: Path):
        tok: list[str] = []
        line: list[int] = []
        for no, ln in enumerate(text.splitlines(), 1):
            parts = ln.split()
            if parts:
                tok += parts
                line += [no] * len(parts)
        self.tok, self.line, self.i, self.path = tok, line, 0, path
        self.nlines = text.count("\n") + (0 if text.endswith("\n") else 1)

    def at(self) -> int:
        return self.line[self.i] if self.i < len(self.line) else self.nlines

    def _need(self, n: int, what: str):
        if self.i + n > len(self.tok):
            raise InputError(f"line {self.at()}: the file ends inside {what}; the file is truncated",
                             path=self.path, field=what)

    def word(self, what: str) -> str:
        self._need(1, what)
        self.i += 1
        return self.tok[self.i - 1]

    def floats(self, n: int, what: str) -> list[float]:
        self._need(n, what)
        try:
            v = [float(x) for x in self.tok[self.i:self.i + n]]
        except ValueError:
            k = next(k for k in range(n) if not _is_number(self.tok[self.i + k]))
            raise InputError(f"line {self.line[self.i + k]}: {what}: {self.tok[self.i + k]!r} is not a number",
                             path=self.path, field=what) from None
        self.i += n
        return v

    def ints(self, n: int, what: str) -> list[int]:
        self._need(n, what)
        out = []
        for k in range(n):
            s = self.tok[self.i + k]
            try:
                v = int(s)
            except ValueError:
                raise InputError(f"line {self.line[self.i + k]}: {what}: {s!r} is not an integer", path=self.path,
                                 field=what) from None
            out.append(v)
        self.i += n
        return out

    def count(self, what: str) -> int:
        ln = self.at()
        v = self.ints(1, what)[0]
        if v < 0:
            raise InputError(f"line {ln}: {what} is negative ({v})", path=self.path, field=what)
        return v


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def read_pmvs_patches(path, image_ids: Sequence[int] | None = None) -> PatchSet:
    """Parse a PMVS ``.patch`` file.

    The number of blocks must equal the header's count; ``image_ids`` (the image numbers of the
    folder, e.g. ``range(16)``), when given, bounds the image indices. Malformed files (truncated,
    wrong counts, non-numbers, image indices out of range, w = 0) raise :class:`InputError` naming
    the line and the reason.
    """
    path = Path(path)
    text = read_text_file(path, "PMVS patch file")
    tk = _PatchTokens(text, path)
    if not tk.tok:
        raise InputError("the file is empty; expected 'PATCHES' and a count", path=path, field="PATCHES")
    head = tk.word("header")
    if head != "PATCHES":
        raise InputError(f"line {tk.line[0]}: expected 'PATCHES', found {head[:20]!r}", path=path, field="PATCHES")
    n = tk.count("number of patches")
    valid = None if image_ids is None else {int(v) for v in image_ids}
    pos = np.zeros((n, 3))
    nrm = np.zeros((n, 3))
    sc = np.zeros((n, 3))
    lines = np.zeros(n, np.int64)
    vptr = np.zeros(n + 1, np.int64)
    pptr = np.zeros(n + 1, np.int64)
    vis: list[int] = []
    pvis: list[int] = []
    for p in range(n):
        if tk.i >= len(tk.tok):
            raise InputError(f"line {tk.nlines}: the header announces {n} patches but the file ends after {p}; the "
                             "file is truncated or the count is wrong", path=path, field="number of patches")
        ln = tk.at()
        tag = tk.word(f"patch {p} tag")
        if tag not in ("PATCHS", "PATCHA"):
            raise InputError(f"line {ln}: expected 'PATCHS' (patch {p} of {n}), found {tag[:20]!r}", path=path,
                             field="PATCHS")
        lines[p] = ln
        x = tk.floats(4, f"patch {p} position")
        if x[3] == 0 or not np.isfinite(x).all():
            raise InputError(f"line {tk.line[tk.i - 1]}: patch {p} position has w = {x[3]} (homogeneous "
                             "coordinate must be finite and non-zero)", path=path, field="position")
        pos[p] = np.array(x[:3]) / x[3]
        nrm[p] = tk.floats(4, f"patch {p} normal")[:3]
        sc[p] = tk.floats(3, f"patch {p} scores")
        if tag == "PATCHA":
            tk.floats(2, f"patch {p} PATCHA extras")
        for which, out, ptr in (("visible", vis, vptr), ("possibly visible", pvis, pptr)):
            ln_c = tk.at()
            k = tk.count(f"patch {p} {which} image count")
            if k > 100000:
                raise InputError(f"line {ln_c}: patch {p} has an implausible {which} image count {k}", path=path,
                                 field=f"{which} image count")
            ii = tk.ints(k, f"patch {p} {which} images ({k} announced)")
            if ii and (min(ii) < 0 or (valid is not None and not valid.issuperset(ii))):
                bad = next(v for v in ii if v < 0 or (valid is not None and v not in valid))
                j = tk.i - k + ii.index(bad)
                rng = f"one of {len(valid)} images" if valid is not None else "non-negative"
                raise InputError(f"line {tk.line[j]}: patch {p} lists image {bad} as {which}; image indices must be "
                                 f"{rng}", path=path, field="image index")
            out += ii
            ptr[p + 1] = len(out)
    if tk.i < len(tk.tok):
        extra = tk.tok[tk.i]
        what = "another patch" if extra in ("PATCHS", "PATCHA") else f"{extra[:20]!r}"
        raise InputError(f"line {tk.at()}: {what} after the {n} patches the header announces; the count is wrong or "
                         "the file is malformed", path=path, field="number of patches")
    nn = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = nrm / np.where(nn > 0, nn, 1.0)
    return PatchSet(pos, nrm, sc, vptr, np.asarray(vis, np.int64), pptr, np.asarray(pvis, np.int64), lines,
                    header_count=n, source=str(path))


def read_pmvs_ply(path) -> OrientedPoints:
    """A PMVS ``.ply`` (ASCII or binary): x y z, nx ny nz, diffuse colour, quality when present."""
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise InputError("PMVS point cloud not found", path=path)
    try:
        ply = PlyData.read(str(path))
    except Exception as e:  # noqa: BLE001 - plyfile raises several kinds
        raise InputError(f"cannot parse PLY: {e}", path=path) from None
    if "vertex" not in ply:
        raise InputError("PLY has no 'vertex' element", path=path, field="vertex")
    v = ply["vertex"].data
    names = {n.lower(): n for n in v.dtype.names}
    miss = [k for k in "xyz" if k not in names]
    if miss:
        raise InputError(f"PLY vertex element lacks {', '.join(miss)}", path=path, field="vertex")
    xyz = np.stack([np.asarray(v[names[k]], np.float64) for k in "xyz"], axis=1)
    normals = colors = quality = None
    if all(k in names for k in ("nx", "ny", "nz")):
        normals = np.stack([np.asarray(v[names[k]], np.float64) for k in ("nx", "ny", "nz")], axis=1)
    for trip in (("diffuse_red", "diffuse_green", "diffuse_blue"), ("red", "green", "blue")):
        if all(k in names for k in trip):
            colors = np.stack([np.asarray(v[names[k]]) for k in trip], axis=1).astype(np.uint8)
            break
    if "quality" in names:
        quality = np.asarray(v[names["quality"]], np.float32)
    if not np.isfinite(xyz).all():
        bad = int(np.flatnonzero(~np.isfinite(xyz).all(1))[0])
        raise InputError(f"vertex {bad} has a non-finite coordinate", path=path, field="vertex")
    return OrientedPoints(xyz, normals, colors, quality, source=str(path))


def read_pmvs_pset(path) -> OrientedPoints:
    """A PMVS ``.pset``: one ``x y z nx ny nz`` line per point."""
    path = Path(path)
    text = read_text_file(path, "PMVS pset file")
    tok = text.split()
    if len(tok) % 6 == 0:
        try:
            a = np.array(tok, dtype=np.float64).reshape(-1, 6)
            if np.isfinite(a).all():
                return OrientedPoints(a[:, :3].copy(), a[:, 3:].copy(), source=str(path))
        except ValueError:
            pass
    for no, ln in enumerate(text.splitlines(), 1):  # find the offending line
        parts = ln.split()
        if not parts:
            continue
        if len(parts) != 6:
            raise InputError(f"line {no}: {len(parts)} numbers, expected 6 (x y z nx ny nz)", path=path,
                             field="point")
        if not all(_is_number(s) and np.isfinite(float(s)) for s in parts):
            raise InputError(f"line {no}: not 6 finite numbers: {ln.strip()[:80]!r}", path=path, field="point")
    raise InputError("unreadable pset file", path=path)  # pragma: no cover - one of the lines above is bad


def _image_list_option(tok: list[str], path: Path, key: str) -> list[int]:
    try:
        vals = [int(x) for x in tok]
    except ValueError:
        raise InputError(f"{key}: non-integer value in {' '.join(tok)!r}", path=path, field=key) from None
    if not vals:
        raise InputError(f"{key} has no value", path=path, field=key)
    if vals[0] == -1:
        if len(vals) != 3 or vals[2] < vals[1]:
            raise InputError(f"{key} -1 expects a range 'begin end', got {' '.join(tok)!r}", path=path, field=key)
        return list(range(vals[1], vals[2]))
    if len(vals) != vals[0] + 1:
        raise InputError(f"{key} announces {vals[0]} images but lists {len(vals) - 1}", path=path, field=key)
    return vals[1:]


def read_pmvs_options(path) -> dict:
    """A PMVS option file as ``{key: value}`` (numbers converted), with ``timages``/``oimages`` as lists.

    ``timages -1 b e`` means images ``b … e−1``; ``timages n i1 … in`` lists them.
    """
    path = Path(path)
    out: dict = {}
    for no, ln in enumerate(read_text_file(path, "PMVS option file").splitlines(), 1):
        s = ln.split("#", 1)[0].split()
        if not s:
            continue
        key, val = s[0], s[1:]
        if key in ("timages", "oimages"):
            out[key] = _image_list_option(val, path, key)
            continue
        if not val:
            raise InputError(f"line {no}: option {key!r} has no value", path=path, field=key)
        conv = []
        for x in val:
            try:
                conv.append(int(x))
            except ValueError:
                try:
                    conv.append(float(x))
                except ValueError:
                    conv.append(x)
        out[key] = conv[0] if len(conv) == 1 else conv
    return out


def read_cameras_v2(path, image_sizes=None) -> list[Camera]:
    """VisualSFM's ``cameras_v2.txt`` (PMVS export) as undistorted cameras, in file order.

    Each record: PMVS image name, original name, focal, principal point, T, C, axis-angle,
    quaternion, 3 rows of R, radial distortion, trailing zeros (blank line between records).
    ``P = K [R | T]`` is the camera of the PMVS (undistorted) image, with the principal point in
    the same pixel convention as ``txt/``: the cameras equal :func:`read_pmvs_camera`'s.
    Sizes come from ``image_sizes`` ({name: (w, h)} or one (w, h)) or ``visualize/`` next to the file;
    the camera's name is the original image name.
    """
    path = Path(path)
    text = read_text_file(path, "VisualSFM cameras_v2.txt")
    lines = [ln.strip() for ln in text.splitlines()]
    recs, cur, start = [], [], None
    for no, ln in enumerate(lines, 1):
        if ln.startswith("#"):
            continue
        if not ln:
            if cur:
                recs.append((start, cur))
                cur = []
            continue
        if not cur:
            start = no
        cur.append(ln)
    if cur:
        recs.append((start, cur))
    if not recs:
        raise InputError("no camera records", path=path)
    out = []
    for start, r in recs:
        if len(r) < 12:
            raise InputError(f"line {start}: camera record has {len(r)} lines, expected at least 12 (name, original "
                             "name, focal, principal point, T, C, axis-angle, quaternion, 3 rows of R, distortion); "
                             "the file is truncated or malformed", path=path, field="record")

        def nums(k, n, what, _r=r, _start=start):
            try:
                v = [float(x) for x in _r[k].split()]
            except ValueError:
                v = []
            if len(v) != n:
                raise InputError(f"line {_start + k}: {what}: expected {n} numbers, got {_r[k][:60]!r}", path=path,
                                 field=what)
            return np.array(v)

        name, orig = r[0], r[1]
        f = nums(2, 1, "focal")[0]
        pp = nums(3, 2, "principal point")
        T = nums(4, 3, "translation")
        R = np.stack([nums(8 + k, 3, "rotation") for k in range(3)])
        if abs(np.linalg.det(R) - 1) > 1e-3:
            raise InputError(f"line {start + 8}: R is not a rotation (det {np.linalg.det(R):.4f})", path=path,
                             field="rotation")
        if isinstance(image_sizes, dict):
            wh = image_sizes.get(name) or image_sizes.get(orig)
        elif image_sizes is not None:
            wh = tuple(image_sizes)
        else:
            img = _image_for(path.parent / "txt" / (Path(name).stem + ".txt"))
            wh = _probe_size(img) if img is not None else None
        if wh is None:
            raise InputError(f"line {start}: no size for image {name!r} (no visualize/ image); pass image_sizes",
                             path=path, field="image_sizes")
        with located(path, f"line {start}"):
            out.append(Camera(wh[0], wh[1], f, f, pp[0], pp[1], np.zeros(5), R, T, orig))
    return out


@dataclass
class PmvsFolder:
    """What a PMVS folder holds (the readers' results; nothing is computed here)."""

    root: Path
    cameras: list  # Camera per txt/ file, in index order
    image_ids: list  # the NNNNNNNN number of each camera
    image_paths: list  # visualize/ image of each camera (None if missing)
    image_names: dict  # image_list.txt: "NNNNNNNN" -> original name
    option: str | None  # the option file the models belong to
    options: dict  # parsed option file (empty when missing)
    points: OrientedPoints | None  # models/<option>.ply (else the pset)
    pset: OrientedPoints | None
    patches: PatchSet | None
    bundler_cameras: list = field(default_factory=list)  # bundle.out (registered, in order), when present
    cameras_v2: list = field(default_factory=list)  # cameras_v2.txt, when present
    report: dict = field(default_factory=dict)


def _models_of(root: Path, option: str | None) -> tuple[str | None, Path]:
    models = root / "models"
    if option is not None:
        return option, models
    stems = sorted({p.stem for p in models.glob("*") if p.suffix in (".patch", ".ply", ".pset")})
    opts = sorted(p.name for p in root.glob("option*") if p.is_file())
    for o in opts:
        if o in stems:
            return o, models
    return (stems[0] if stems else None), models


def read_pmvs_folder(folder, option: str | None = None, *, read_bundler_cameras: bool = True) -> PmvsFolder:
    """Read a PMVS folder: txt/ cameras, visualize/ image paths, image_list.txt, the option file,
    models/<option>.{patch,ply,pset}, and bundle.out / cameras_v2.txt where present.

    ``option`` picks the model (``option-0000``); by default the first option file that has models,
    else the first model found. A folder without a .patch (or without a .ply) still reads: the
    missing parts are ``None`` and the report says so.
    """
    root = Path(folder)
    if not root.is_dir():
        raise InputError("PMVS folder not found", path=root)
    if not (root / "txt").is_dir():
        raise InputError("not a PMVS folder: no txt/ camera folder", path=root, field="txt")
    cameras = read_pmvs_cameras(root)
    files = sorted(p for p in (root / "txt").glob("*.txt") if re.fullmatch(r"\d+", p.stem))
    ids = [int(p.stem) for p in files]
    paths = [_image_for(p) for p in files]
    names = read_pmvs_image_list(root)
    opt, models = _models_of(root, option)
    options = {}
    if opt is not None and (root / opt).is_file():
        options = read_pmvs_options(root / opt)
    patches = points = pset = None
    if opt is not None:
        if (models / f"{opt}.patch").is_file():
            patches = read_pmvs_patches(models / f"{opt}.patch", image_ids=ids)
        if (models / f"{opt}.ply").is_file():
            points = read_pmvs_ply(models / f"{opt}.ply")
        if (models / f"{opt}.pset").is_file():
            pset = read_pmvs_pset(models / f"{opt}.pset")
    if points is None and pset is None and patches is None:
        have = sorted({q.stem for q in models.glob("*") if q.suffix in (".ply", ".pset", ".patch")}) \
            if models.is_dir() else []
        raise InputError(f"no model {opt or '<option>'}.ply / .pset / .patch in {models}"
                         + (f"; the models there: {', '.join(have)} (choose one with --option)" if have else ""),
                         path=models, field="option")
    if points is None:
        points = pset if pset is not None else OrientedPoints(patches.positions.copy(), patches.normals.copy(),
                                                              source=patches.source)
    rep: dict = {"folder": str(root), "cameras": len(cameras), "images_found": sum(p is not None for p in paths),
                 "option": opt, "points": len(points), "points_source": points.source,
                 "patches": len(patches) if patches is not None else None,
                 "patches_header": patches.header_count if patches is not None else None,
                 "pset_points": len(pset) if pset is not None else None}
    if "timages" in options:
        rep["timages"] = len(options["timages"])
    bcams, v2 = [], []
    if read_bundler_cameras and (root / "bundle.out").is_file():
        bcams = _bundler_for(root, cameras, ids, names)
        if bcams:
            rep["bundler_vs_txt"] = _compare(cameras, bcams)
    if (root / "cameras_v2.txt").is_file():
        sizes = {Path(p).name: c.size for p, c in zip(paths, cameras) if p is not None}
        v2 = read_cameras_v2(root / "cameras_v2.txt", image_sizes=sizes or None)
        if len(v2) == len(cameras):
            rep["cameras_v2_vs_txt"] = _compare(cameras, v2)
    return PmvsFolder(root, cameras, ids, paths, names, opt, options, points, pset, patches, bcams, v2, rep)


def _bundler_for(root: Path, cameras, ids, names) -> list[Camera]:
    """bundle.out cameras matched to the PMVS cameras: Bundle2PMVS writes the registered ones in order."""
    from .bundler import camera_from_bundler, read_bundle_out

    b = read_bundle_out(root / "bundle.out")
    reg = np.flatnonzero(b.registered)
    listed = None
    if (root / "list.txt").is_file():
        from .bundler import read_list_file

        listed = read_list_file(root / "list.txt")
        if len(listed) < len(b.f):
            log.warning("%s: list.txt names %d images for %d cameras; using image_list.txt", root, len(listed),
                        len(b.f))
            listed = None
    if len(reg) != len(cameras):
        log.warning("%s: bundle.out has %d registered cameras for %d PMVS cameras; not compared", root, len(reg),
                    len(cameras))
        return []
    out = []
    for c, i, pid in zip(cameras, reg, ids):
        name = listed[i] if listed is not None else names.get(f"{pid:08d}", f"camera_{i:04d}")
        out.append(camera_from_bundler(b.f[i], b.k[i, 0], b.k[i, 1], b.R[i], b.t[i], c.width, c.height, name))
    return out


def _compare(a: Sequence[Camera], b: Sequence[Camera]) -> dict:
    """Largest rotation (deg), centre (scene units) and focal (relative) difference between two camera lists."""
    rot, cen, foc = [], [], []
    for x, y in zip(a, b):
        c = np.clip((np.trace(x.R @ y.R.T) - 1) / 2, -1, 1)
        rot.append(float(np.degrees(np.arccos(c))))
        cen.append(float(np.linalg.norm(x.center - y.center)))
        foc.append(float(abs(x.fx - y.fx) / x.fx))
    return {"max_rotation_deg": max(rot), "max_center_diff": max(cen), "max_focal_rel": max(foc)}
