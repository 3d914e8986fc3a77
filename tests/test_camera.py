"""Camera model: round trips (hypothesis) and agreement with OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from photoreg.camera import Camera, rotation_from_rvec, rvec_from_rotation
from photoreg.errors import InputError

finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def cameras(draw, distortion=True):
    w = draw(st.integers(64, 4000))
    h = draw(st.integers(64, 3000))
    f = draw(st.floats(0.3, 3.0, **finite)) * max(w, h)
    aspect = draw(st.floats(0.95, 1.05, **finite))
    cx = w / 2 + draw(st.floats(-0.05, 0.05, **finite)) * w
    cy = h / 2 + draw(st.floats(-0.05, 0.05, **finite)) * h
    d = np.zeros(5)
    if distortion:
        d = np.array([draw(st.floats(-0.3, 0.3, **finite)), draw(st.floats(-0.1, 0.1, **finite)),
                      draw(st.floats(-0.003, 0.003, **finite)), draw(st.floats(-0.003, 0.003, **finite)),
                      draw(st.floats(-0.02, 0.02, **finite))])
    rvec = np.array([draw(st.floats(-3, 3, **finite)) for _ in range(3)])
    t = np.array([draw(st.floats(-1e3, 1e3, **finite)) for _ in range(3)])
    return Camera(w, h, f, f * aspect, cx, cy, d, rotation_from_rvec(rvec), t)


def _points_in_view(cam: Camera, rng, n=200, margin=0.1):
    """World points whose projections fall inside the (slightly shrunk) image."""
    u = rng.uniform(cam.width * margin, cam.width * (1 - margin), n)
    v = rng.uniform(cam.height * margin, cam.height * (1 - margin), n)
    xy = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy], axis=1)  # treated as normalized coords
    r = np.linalg.norm(xy, axis=1)
    rmax = min(cam.monotone_radius(), 2.0) * 0.8  # stay where the distortion is invertible
    xy = xy * np.minimum(1.0, rmax / np.maximum(r, 1e-12))[:, None]
    z = rng.uniform(0.5, 50, n)
    Xc = np.hstack([xy * z[:, None], z[:, None]])
    return (Xc - cam.t) @ cam.R


@settings(max_examples=60, deadline=None)
@given(cameras(), st.integers(0, 2**31 - 1))
def test_project_unproject_round_trip(cam, seed):
    rng = np.random.default_rng(seed)
    X = _points_in_view(cam, rng)
    uv, z = cam.project(X, return_depth=True)
    X2 = cam.unproject(uv, z)
    scale = np.abs(X).max() + 1
    assert np.abs(X2 - X).max() < 1e-7 * scale


@settings(max_examples=60, deadline=None)
@given(cameras(), st.integers(0, 2**31 - 1))
def test_distort_undistort_round_trip(cam, seed):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.4, 0.4, (300, 2)) * np.array([cam.width / cam.fx, cam.height / cam.fy])
    r = np.linalg.norm(xy, axis=1)
    rmax = min(cam.monotone_radius(), 2.0) * 0.7
    xy = xy * np.minimum(1.0, rmax / np.maximum(r, 1e-12))[:, None]
    xy2 = cam.undistort_normalized(cam.distort_normalized(xy))
    # Only where the distortion model is monotone (it is for these moderate coefficients inside the frame)
    assert np.abs(xy2 - xy).max() < 1e-9


@settings(max_examples=60, deadline=None)
@given(cameras())
def test_projection_matrix_decomposition(cam):
    for scale in (1.0, -2.5, 1e-3):
        c2 = Camera.from_projection(scale * cam.P, cam.width, cam.height)
        assert np.allclose(c2.K, cam.K, rtol=1e-8, atol=1e-6)
        assert np.allclose(c2.R, cam.R, atol=1e-9)
        assert np.linalg.det(c2.R) == pytest.approx(1.0, abs=1e-9)
        assert c2.fx > 0 and c2.fy > 0
        assert np.allclose(c2.center, cam.center, atol=1e-6 * (1 + np.abs(cam.center).max()))


@settings(max_examples=40, deadline=None)
@given(cameras(), st.integers(0, 2**31 - 1))
def test_matches_opencv_projection(cam, seed):
    rng = np.random.default_rng(seed)
    X = _points_in_view(cam, rng, 100)
    ours = cam.project(X)
    # (our rvec: cv2.Rodrigues(R) returns 0 for rotations below 1e-5 rad, 1.2e-4 px off at R = I + 1e-6 skew)
    cv, _ = cv2.projectPoints(X, rvec_from_rotation(cam.R), cam.t, cam.K, cam.dist)
    assert np.abs(ours - cv[:, 0]).max() < 1e-4 + 1e-7 * max(cam.width, cam.height)
    # our inverse recovers the points' normalized coordinates, and agrees with OpenCV's undistortPoints
    # wherever that converged (a fixed-point iteration: at fx = 20 px, k2 = -0.098 on a 64 px image it ends
    # 1.9e-6 off after 100 iterations, or at another root 0.3 away, where ours is exact to 1e-14)
    Xc = X @ cam.R.T + cam.t
    truth = Xc[:, :2] / Xc[:, 2:3]
    mine = cam.pixels_to_normalized(ours)
    assert np.abs(mine - truth).max() < 1e-9 * (1 + np.abs(truth).max())
    und = cv2.undistortPoints(ours.reshape(-1, 1, 2), cam.K, cam.dist, None, None, None,
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))[:, 0]
    conv = np.abs(cam.project((np.c_[und, np.ones(len(und))] - cam.t) @ cam.R) - ours).max(axis=1) < 1e-7
    assert np.abs(und - mine)[conv].max(initial=0.0) < 1e-8


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-3.1, 3.1, **finite), min_size=3, max_size=3))
def test_rvec_round_trip(r):
    R = rotation_from_rvec(r)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.allclose(rotation_from_rvec(rvec_from_rotation(R)), R, atol=1e-9)


def test_look_at_points_camera_at_target():
    cam = Camera.look_at([3.0, -2.0, 1.5], [0.0, 0.5, 1.0], width=640, height=480, fov_deg=60)
    uv, z = cam.project(np.array([[0.0, 0.5, 1.0], [0.0, 0.5, 2.0]]), return_depth=True)
    assert np.allclose(uv[0], [cam.cx, cam.cy], atol=1e-9)
    assert z[0] > 0
    assert uv[1, 1] < cam.cy  # world up is image up
    assert np.allclose(cam.center, [3.0, -2.0, 1.5])
    assert np.linalg.det(cam.R) == pytest.approx(1.0)


def test_pixel_centre_convention_and_scaling():
    cam = Camera(100, 80, 50, 50, 49.5, 39.5)  # principal point at the exact image centre
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (50, 40)
    assert half.cx == pytest.approx(24.5) and half.cy == pytest.approx(19.5)
    X = np.array([[0.3, -0.2, 2.0]])
    # the same ray lands at the same relative image position
    u1 = (cam.project(X)[0] + 0.5) / [100, 80]
    u2 = (half.project(X)[0] + 0.5) / [50, 40]
    assert np.allclose(u1, u2, atol=1e-12)


def test_behind_camera_is_nan():
    cam = Camera(100, 100, 80, 80, 50, 50)
    uv = cam.project(np.array([[0, 0, -1.0], [0, 0, 1.0]]))
    assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


def test_undistort_image_inverts_distort_image():
    cam = Camera(320, 240, 300, 300, 159.5, 119.5, dist=[-0.2, 0.05, 0, 0, 0])
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 3)
    back = cam.undistort_image(cam.distort_image(img))
    inner = (slice(40, 200), slice(60, 260))
    assert np.abs(back[inner] - img[inner]).mean() < 0.5


@pytest.mark.parametrize("dist", [[-0.2, 0.05, 0, 0, 0], [0.12, 0, 0.002, -0.001, 0], [-0.05, 0, 0, 0, 0]])
def test_undistorted_exports_have_no_black_border(dist):
    """The photos resampled for PMVS, mvs-texturing and OpenMVS kept K: with pincushion distortion (k1 > 0) their
    corners came from outside the photo (7 % black on the grotto), which texturing from them baked into the atlas;
    with barrel distortion they lost the photo's periphery. The distortion-free camera's focal is scaled to the
    smallest value with every pixel inside (the widest view without black), and the resampled photo agrees with
    the original at every scene point's projection."""
    from photoreg.formats.pmvs import undistorted_camera

    cam = Camera.look_at([0, 0, 0], [0, 0, 5], width=320, height=240, f=300, dist=dist)
    cam = cam.copy(cx=163.2, cy=117.9)
    und = undistorted_camera(cam)
    assert not und.has_distortion and (und.cx, und.cy, und.width, und.height) == (cam.cx, cam.cy, 320, 240)
    rng = np.random.default_rng(2)
    img = cv2.GaussianBlur(rng.uniform(50, 255, (240, 320)).astype(np.float32), (0, 0), 2)
    out = cam.undistort_image(img, und)
    assert (out < 1).mean() == 0.0  # no black pixel (it was 2-8 % with the same K and barrel distortion)
    blackened = cam.undistort_image(img, cam.copy(dist=np.zeros(5)))
    if dist[0] > 0:  # pincushion: the same K's corners come from outside the photo
        assert (blackened < 1).mean() > 0.005
    # the smallest scale: 1 % less focal puts some border pixels outside the photo
    wider = und.copy(fx=und.fx * 0.99, fy=und.fy * 0.99)
    assert (cam.undistort_image(img, wider) < 1).mean() > 0
    # geometry: a scene point is where both cameras put it
    X = np.stack([rng.uniform(-2, 2, 300), rng.uniform(-1.5, 1.5, 300), np.full(300, 5.0)], 1)
    a, b = cam.project(X), und.project(X)
    ok = cam.in_image(a) & und.in_image(b) & (b[:, 0] > 2) & (b[:, 1] > 2) & (b[:, 0] < 317) & (b[:, 1] < 237)
    va = cv2.remap(img, a[ok, 0].astype(np.float32)[None], a[ok, 1].astype(np.float32)[None], cv2.INTER_LINEAR)
    vb = cv2.remap(out, b[ok, 0].astype(np.float32)[None], b[ok, 1].astype(np.float32)[None], cv2.INTER_LINEAR)
    assert ok.sum() > 100 and np.abs(va - vb).mean() < 1.0


def test_invalid_cameras_raise_input_error():
    with pytest.raises(InputError, match="focal"):
        Camera(100, 100, -1, 1, 0, 0)
    with pytest.raises(InputError, match="size"):
        Camera(0, 100, 1, 1, 0, 0)
    with pytest.raises(InputError, match="lacks field 'fx'"):
        Camera.from_dict({"width": 1, "height": 1}, source="cams.json")


def test_dict_round_trip_exact():
    cam = Camera.look_at([1e5 + 0.123456789, 2e6, 300.0], [1e5, 2e6 + 5, 300.0], width=4000, height=3000,
                         f=3500.25, dist=[0.01, -0.002, 1e-4, -2e-4, 3e-5], name="IMG_1")
    c2 = Camera.from_dict(cam.to_dict())
    assert np.array_equal(c2.R, cam.R) and np.array_equal(c2.t, cam.t) and np.array_equal(c2.dist, cam.dist)
    assert (c2.fx, c2.fy, c2.cx, c2.cy, c2.name) == (cam.fx, cam.fy, cam.cx, cam.cy, cam.name)
    assert np.array_equal(c2.center, cam.center)
