"""Camera model: pinhole intrinsics, OpenCV distortion, world→camera pose.

Conventions (defined here, used everywhere):

* **Pose** is world→camera: ``x_cam = R @ X + t`` (COLMAP / OpenCV). The camera centre is
  ``C = -R.T @ t``. Camera axes: x right, y down, z forward (looking direction).
* **Pixels** follow OpenCV: ``(0, 0)`` is the *centre* of the top-left pixel; pixel ``(u, v)``
  covers ``[u-0.5, u+0.5] × [v-0.5, v+0.5]``. COLMAP puts that centre at ``(0.5, 0.5)``; the
  conversion lives in ``photoreg/formats/colmap.py`` and nowhere else.
* **Distortion** is OpenCV's 5-parameter model ``(k1, k2, p1, p2, k3)`` applied to normalized
  coordinates ``(x, y) = (X/Z, Y/Z)``::

      r² = x² + y²;  s = 1 + k1 r² + k2 r⁴ + k3 r⁶
      x' = x s + 2 p1 x y + p2 (r² + 2 x²);   y' = y s + p1 (r² + 2 y²) + 2 p2 x y
      u = fx x' + cx;   v = fy y' + cy

* Units: metres for the pose, pixels for the intrinsics. Everything is float64.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

__all__ = ["Camera", "rotation_from_rvec", "rvec_from_rotation", "look_at_rotation", "rq"]


def rotation_from_rvec(rvec) -> np.ndarray:
    """Rodrigues vector → 3×3 rotation matrix (float64)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        k = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        return np.eye(3) + k
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * (kx @ kx)


def rvec_from_rotation(R) -> np.ndarray:
    """3×3 rotation matrix → Rodrigues vector (robust near 0 and π)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def look_at_rotation(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World→camera rotation of a camera at ``eye`` looking at ``target``.

    The image's "up" (−y camera axis) is as close to the world ``up`` vector as possible.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    nz = np.linalg.norm(z)
    if nz < 1e-12:
        raise InputError("look_at: eye and target coincide", field="target")
    z /= nz
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows are camera axes in world coordinates


def rq(M) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition ``M = K @ R`` with positive diagonal of K and det(R) = +1.

    A negative determinant of M (P given up to a negative scale) is the caller's business:
    :meth:`Camera.from_projection` flips the sign of P first.
    """
    from scipy.linalg import rq as _rq

    M = np.asarray(M, dtype=np.float64)
    K, R = _rq(M)
    S = np.diag(np.where(np.diag(K) < 0, -1.0, 1.0))
    K = K @ S
    R = S @ R
    if np.linalg.det(R) < 0:  # only when det(M) < 0: the caller flips P's sign first
        R = -R
        K = -K
    return K, R


@dataclass(eq=False)
class Camera:
    """A pinhole camera with OpenCV distortion and a world→camera pose.

    ``dist`` is ``(k1, k2, p1, p2, k3)``; ``R`` (3×3) and ``t`` (3,) map world to camera.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = ""

    def __post_init__(self):
        def conv(name, fn, expected):
            try:
                return fn(getattr(self, name))
            except (TypeError, ValueError):
                v = getattr(self, name)
                shape = f" of shape {np.shape(v)}" if np.ndim(v) else ""
                raise InputError(f"expected {expected}, got {v!r}"[:200] + shape, field=name) from None

        def whole(v):
            if float(v) != int(v):
                raise ValueError(v)
            return int(v)

        for k in ("width", "height"):
            setattr(self, k, conv(k, whole, "a whole number of pixels"))
        for k in ("fx", "fy", "cx", "cy"):
            setattr(self, k, conv(k, float, "a number (pixels)"))
        d = np.zeros(5)
        dd = conv("dist", lambda v: np.asarray(v, dtype=np.float64).ravel(), "up to 5 numbers (k1 k2 p1 p2 k3)")
        if dd.size > 5:
            raise InputError(f"distortion has {dd.size} coefficients; expected at most 5 (k1 k2 p1 p2 k3)",
                             field="dist")
        d[: dd.size] = dd
        self.dist = d
        self.R = conv("R", lambda v: np.asarray(v, dtype=np.float64).reshape(3, 3), "a 3×3 rotation matrix")
        self.t = conv("t", lambda v: np.asarray(v, dtype=np.float64).reshape(3), "3 numbers (translation)")
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"image size must be positive, got {self.width}×{self.height}", field="width/height")
        if not (self.fx > 0 and self.fy > 0) or not np.isfinite([self.fx, self.fy, self.cx, self.cy]).all():
            raise InputError(f"focal lengths must be positive and finite, got fx={self.fx}, fy={self.fy}",
                             field="fx/fy")

    # ---------------------------------------------------------------- constructors
    @classmethod
    def from_K(cls, K, width, height, dist=None, R=None, t=None, name="") -> Camera:
        K = np.asarray(K, dtype=np.float64)
        return cls(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                   np.zeros(5) if dist is None else dist,
                   np.eye(3) if R is None else R, np.zeros(3) if t is None else t, name)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0), *, width, height, f=None, fov_deg=None,
                dist=None, name="") -> Camera:
        """Camera at ``eye`` looking at ``target``; focal from ``f`` (px) or horizontal ``fov_deg``."""
        if f is None:
            if fov_deg is None:
                raise InputError("look_at needs f or fov_deg", field="f")
            f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
        R = look_at_rotation(eye, target, up)
        t = -R @ np.asarray(eye, dtype=np.float64)
        return cls(width, height, f, f, (width - 1) / 2, (height - 1) / 2,
                   np.zeros(5) if dist is None else dist, R, t, name)

    @classmethod
    def from_projection(cls, P, width, height, dist=None, name="") -> Camera:
        """Decompose a 3×4 projection ``P ≃ K [R | t]`` (any scale, either sign).

        Skew is dropped (reported by :func:`rq` users if they need it).
        """
        P = np.asarray(P, dtype=np.float64).reshape(3, 4)
        M = P[:, :3]
        if np.linalg.det(M) < 0:
            P = -P
            M = -M
        K, R = rq(M)
        scale = K[2, 2]
        K = K / scale
        t = np.linalg.solve(K, P[:, 3] / scale)
        return cls(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2],
                   np.zeros(5) if dist is None else dist, R, t, name)

    def copy(self, **changes) -> Camera:
        c = dataclasses.replace(self, **changes)
        c.dist = np.array(c.dist, dtype=np.float64)
        c.R = np.array(c.R, dtype=np.float64)
        c.t = np.array(c.t, dtype=np.float64)
        return c

    # ---------------------------------------------------------------- properties
    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def P(self) -> np.ndarray:
        """3×4 projection K [R | t] (ignores distortion)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    @property
    def world_to_cam(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    @property
    def cam_to_world(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = self.center
        return T

    @property
    def viewing_direction(self) -> np.ndarray:
        return self.R[2].copy()

    def with_pose(self, R, t) -> Camera:
        return self.copy(R=np.asarray(R, dtype=np.float64), t=np.asarray(t, dtype=np.float64))

    def shifted(self, origin) -> Camera:
        """The same camera in the frame whose origin is ``origin`` (``X_local = X − origin``): t + R·origin.

        Georeferenced work: solvers run on local coordinates (``shifted(o)``) and their result goes back
        with ``shifted(−o)``; float64 keeps both exact to ~1e-9 m at 10⁷ m."""
        o = np.asarray(origin, dtype=np.float64).reshape(3)
        return self.copy(t=self.t + self.R @ o)

    def with_center(self, R, C) -> Camera:
        R = np.asarray(R, dtype=np.float64)
        return self.copy(R=R, t=-R @ np.asarray(C, dtype=np.float64))

    def scaled(self, s: float) -> Camera:
        """The same camera for an image resized by ``s`` (pixel-centre convention kept)."""
        return self.copy(width=max(1, round(self.width * s)), height=max(1, round(self.height * s)),
                         fx=self.fx * s, fy=self.fy * s,
                         cx=(self.cx + 0.5) * s - 0.5, cy=(self.cy + 0.5) * s - 0.5)

    # ---------------------------------------------------------------- geometry
    def to_camera(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return X @ self.R.T + self.t

    def distort_normalized(self, xy) -> np.ndarray:
        """Apply the distortion to normalized coordinates (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        s = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * s + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * s + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def _radial_inverse(self, rd: np.ndarray) -> np.ndarray:
        """Solve ``r (1 + k1 r² + k2 r⁴ + k3 r⁶) = rd`` for r on the monotone branch.

        Safeguarded Newton (bisection fallback); NaN where ``rd`` is beyond the branch.
        """
        k1, k2, _, _, k3 = self.dist
        rmax = self.monotone_radius()
        hi = np.where(np.isfinite(rmax), rmax, np.maximum(rd, 1e-12) * (1.0 if min(k1, k2, k3) >= 0 else 4.0) + 1.0)
        hi = np.broadcast_to(hi, rd.shape).astype(np.float64).copy()
        lo = np.zeros_like(rd)

        def f(r):
            r2 = r * r
            return r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) - rd

        beyond = f(hi) < 0
        r = np.minimum(rd, hi)
        for _ in range(60):
            r2 = r * r
            fr = r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) - rd
            dfr = 1 + r2 * (3 * k1 + r2 * (5 * k2 + r2 * 7 * k3))
            lo = np.where(fr < 0, r, lo)
            hi = np.where(fr > 0, r, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                rn = r - fr / dfr
            bad = ~np.isfinite(rn) | (rn <= lo) | (rn >= hi)
            rn = np.where(bad, 0.5 * (lo + hi), rn)
            done = np.abs(rn - r) <= 1e-15 * (1 + np.abs(r))
            r = rn
            if done.all():
                break
        r[beyond] = np.nan
        return r

    def undistort_normalized(self, xyd, iterations: int = 40) -> np.ndarray:
        """Invert the distortion on normalized coordinates (float64).

        The radial part is solved exactly on its monotone branch; the tangential part by fixed
        point iteration, then two Newton polish steps. NaN where no inverse exists.
        """
        xyd = np.asarray(xyd, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return xyd.copy()
        k1, k2, p1, p2, k3 = self.dist
        xy = xyd.copy()
        for _ in range(iterations):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            dt = np.stack([2 * p1 * x * y + p2 * (r2 + 2 * x * x), p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], axis=1)
            q = xyd - dt
            rd = np.linalg.norm(q, axis=1)
            r = self._radial_inverse(rd)
            with np.errstate(divide="ignore", invalid="ignore"):
                scale = np.where(rd > 1e-300, r / rd, 1.0)
            new = q * scale[:, None]
            step = np.nanmax(np.abs(new - xy), initial=0.0)
            xy = new
            if (p1 == 0 and p2 == 0) or step < 1e-15:
                break
        for _ in range(2):  # Newton polish on the full model
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            s = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            ds = k1 + r2 * (2 * k2 + 3 * k3 * r2)
            fx_ = x * s + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xyd[:, 0]
            fy_ = y * s + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - xyd[:, 1]
            j11 = s + 2 * x * x * ds + 2 * p1 * y + 6 * p2 * x
            j12 = 2 * x * y * ds + 2 * p1 * x + 2 * p2 * y
            j22 = s + 2 * y * y * ds + 6 * p1 * y + 2 * p2 * x
            det = j11 * j22 - j12 * j12
            with np.errstate(divide="ignore", invalid="ignore"):
                xy = xy - np.stack([(j22 * fx_ - j12 * fy_) / det, (-j12 * fx_ + j11 * fy_) / det], axis=1)
        return xy

    def monotone_radius(self) -> float:
        """Normalized radius up to which the radial distortion is monotone (invertible).

        Beyond it, points fold back into the image: projections there are not meaningful.
        ``inf`` when the model is monotone everywhere.
        """
        k1, k2, _, _, k3 = self.dist
        if k1 >= 0 and k2 >= 0 and k3 >= 0:
            return math.inf
        # d/dr [r (1 + k1 r² + k2 r⁴ + k3 r⁶)] = 1 + 3 k1 r² + 5 k2 r⁴ + 7 k3 r⁶ ; roots in s = r²
        coefs = np.array([7 * k3, 5 * k2, 3 * k1, 1.0])
        coefs[np.abs(coefs) < 1e-15] = 0.0
        roots = np.roots(coefs) if np.isfinite(coefs).all() else []
        pos = [r.real for r in roots if np.isfinite(r) and abs(r.imag) < 1e-9 * max(1.0, abs(r)) and r.real > 0]
        return math.sqrt(min(pos)) if pos else math.inf

    def normalized_to_pixels(self, xy) -> np.ndarray:
        """Normalized (undistorted) coordinates → distorted pixel coordinates."""
        d = self.distort_normalized(xy)
        return np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)

    def pixels_to_normalized(self, uv) -> np.ndarray:
        """Distorted pixel coordinates → undistorted normalized coordinates."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xyd = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        return self.undistort_normalized(xyd)

    def project(self, X, return_depth: bool = False):
        """World points (N, 3) → pixel coordinates (N, 2), with distortion.

        Points behind the camera (z ≤ 0), or beyond the radius where the distortion stops being
        monotone (they would fold back into the image), get NaN pixels. With ``return_depth`` also returns z.
        """
        Xc = self.to_camera(X)
        z = Xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = Xc[:, :2] / z[:, None]
        uv = self.normalized_to_pixels(xy)
        bad = ~(z > 0)
        rmax = self.monotone_radius()
        if math.isfinite(rmax):
            bad |= (xy * xy).sum(axis=1) > rmax * rmax
        uv[bad] = np.nan
        return (uv, z) if return_depth else uv

    def unproject(self, uv, depth=None) -> np.ndarray:
        """Pixels (N, 2) → rays (unit directions in world, N×3), or points if ``depth`` (z) given."""
        xy = self.pixels_to_normalized(uv)
        d_cam = np.hstack([xy, np.ones((xy.shape[0], 1))])
        if depth is not None:
            Xc = d_cam * np.asarray(depth, dtype=np.float64).reshape(-1, 1)
            return (Xc - self.t) @ self.R
        d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
        return d_cam @ self.R

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        return ((uv[:, 0] >= -0.5 + margin) & (uv[:, 0] < self.width - 0.5 - margin)
                & (uv[:, 1] >= -0.5 + margin) & (uv[:, 1] < self.height - 0.5 - margin))

    def undistort_maps(self, camera_out: Camera | None = None):
        """OpenCV remap maps (float32) from an undistorted image of ``camera_out`` to this one."""
        out = camera_out or self.copy(dist=np.zeros(5))
        u, v = np.meshgrid(np.arange(out.width, dtype=np.float64), np.arange(out.height, dtype=np.float64))
        xy = np.stack([(u.ravel() - out.cx) / out.fx, (v.ravel() - out.cy) / out.fy], axis=1)
        src = self.normalized_to_pixels(xy)
        return (src[:, 0].reshape(out.height, out.width).astype(np.float32),
                src[:, 1].reshape(out.height, out.width).astype(np.float32))

    def border_free(self, camera_out: Camera) -> Camera:
        """``camera_out`` (distortion-free) with its focal lengths scaled, principal point and size kept, so that
        every pixel of an image undistorted into it samples inside this camera's photo: no black borders or
        corners (what COLMAP's undistorter does with no blank pixels). The smallest such scale, so the widest view:
        above 1 for pincushion distortion (k1 > 0: zoomed in), below 1 for barrel (the periphery kept)."""
        out = camera_out
        n = 96
        xs, ys = np.linspace(0.0, out.width - 1.0, n), np.linspace(0.0, out.height - 1.0, n)
        border = np.concatenate([np.stack([xs, np.zeros(n)], 1), np.stack([xs, np.full(n, out.height - 1.0)], 1),
                                 np.stack([np.zeros(n), ys], 1), np.stack([np.full(n, out.width - 1.0), ys], 1)])
        off = border - [out.cx, out.cy]

        def inside(s: float) -> bool:
            with np.errstate(all="ignore"):
                src = self.normalized_to_pixels(off / (np.array([out.fx, out.fy]) * s))
            return bool(np.isfinite(src).all() and (src[:, 0] >= 0).all() and (src[:, 0] <= self.width - 1).all()
                        and (src[:, 1] >= 0).all() and (src[:, 1] <= self.height - 1).all())

        lo, hi = 0.25, 4.0
        if not inside(hi) or inside(lo):  # no scale in range keeps the view inside (or any does): leave it
            return out
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if inside(mid) else (mid, hi)
        return out.copy(fx=out.fx * hi, fy=out.fy * hi)

    def undistort_image(self, image, camera_out: Camera | None = None, interpolation=None):
        """Resample ``image`` (taken by this camera) into the distortion-free ``camera_out``."""
        import cv2

        mx, my = self.undistort_maps(camera_out)
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR if interpolation is None else interpolation,
                         borderMode=cv2.BORDER_CONSTANT)

    def distort_image(self, image, camera_in: Camera | None = None, interpolation=None):
        """Resample an undistorted image of ``camera_in`` into this (distorted) camera."""
        import cv2

        cin = camera_in or self.copy(dist=np.zeros(5))
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        xy = self.pixels_to_normalized(np.stack([u.ravel(), v.ravel()], axis=1))
        mx = (xy[:, 0] * cin.fx + cin.cx).reshape(self.height, self.width).astype(np.float32)
        my = (xy[:, 1] * cin.fy + cin.cy).reshape(self.height, self.width).astype(np.float32)
        return cv2.remap(image, mx, my, cv2.INTER_LINEAR if interpolation is None else interpolation,
                         borderMode=cv2.BORDER_CONSTANT)

    # ---------------------------------------------------------------- comparison / io
    def pose_error(self, other: Camera) -> tuple[float, float]:
        """(rotation error in degrees, centre distance) between this pose and ``other``'s."""
        dR = self.R @ other.R.T
        c = np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)
        return math.degrees(math.acos(c)), float(np.linalg.norm(self.center - other.center))

    def to_dict(self) -> dict:
        return {"name": self.name, "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "dist": self.dist.tolist(), "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict, source=None) -> Camera:
        """A camera from a :meth:`to_dict` mapping (a camera file's entry, ``source`` names the file in errors).

        The values are typed as JSON writes them: numbers (a boolean or a string is not one), finite, and ``R``
        a rotation (RᵀR = I and det R = +1 within 1e-5, i.e. float noise of a written file)."""
        if not isinstance(d, dict):
            raise InputError(f"expected a camera object, got {d!r}"[:200], path=source)
        if not isinstance(d.get("name", ""), str):
            raise InputError(f"expected the camera's name as a string, got {d['name']!r}"[:200], path=source,
                             field="name")
        label = f" (camera {d['name']!r})" if d.get("name") else ""
        for k, what in _DICT_FIELDS.items():
            if k in d and not (_number(d[k]) if k in _SCALARS else _numbers(d[k])):
                raise InputError(f"expected {what}, got {d[k]!r}"[:200] + label, path=source, field=k)
        try:
            cam = cls(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"],
                      d.get("dist", np.zeros(5)), d.get("R", np.eye(3)), d.get("t", np.zeros(3)),
                      d.get("name", ""))
        except KeyError as e:
            raise InputError(f"camera entry lacks field {e.args[0]!r}; expected width, height, fx, fy, "
                             "cx, cy and optionally dist, R, t", path=source, field=e.args[0]) from None
        except InputError as e:
            if e.path is not None or source is None:
                raise
            raise InputError(e.message + label, path=source, field=e.field) from None
        except (TypeError, ValueError) as e:
            raise InputError(f"camera entry is malformed: {e}", path=source) from None
        for k in ("dist", "R", "t"):
            if not np.isfinite(getattr(cam, k)).all():
                raise InputError(f"{k} has non-finite values: {getattr(cam, k).tolist()}{label}", path=source,
                                 field=k)
        err = float(np.abs(cam.R.T @ cam.R - np.eye(3)).max())
        det = float(np.linalg.det(cam.R))
        if not (err <= 1e-5 and abs(det - 1.0) <= 1e-5):
            raise InputError(f"R is not a rotation (RᵀR ≠ I or det ≠ +1): max |RᵀR − I| = {err:.3g}, "
                             f"det = {det:.6g}{label}", path=source, field="R")
        return cam


_SCALARS = ("width", "height", "fx", "fy", "cx", "cy")
_DICT_FIELDS = {"width": "a whole number of pixels", "height": "a whole number of pixels",
                "fx": "a number (pixels)", "fy": "a number (pixels)", "cx": "a number (pixels)",
                "cy": "a number (pixels)", "dist": "a list of up to 5 numbers (k1 k2 p1 p2 k3)",
                "R": "a 3×3 rotation matrix (3 lists of 3 numbers)", "t": "3 numbers (translation)"}


def _number(v) -> bool:
    """A JSON number: booleans and strings are not."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _numbers(v) -> bool:
    """A (nested) list or array of numbers."""
    if isinstance(v, np.ndarray):
        return v.dtype.kind in "iuf"
    return isinstance(v, (list, tuple)) and all(_number(x) or _numbers(x) for x in v)
