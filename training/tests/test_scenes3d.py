"""3D scenes: the rasteriser's ground truth against closed forms, view consistency, occlusion,
determinism, long sequences; the texture library's exclusion of the evaluation images."""
import math

import numpy as np
import pytest

from scv import data as sd
from scv import scenes3d as s3
from scv import textures as stex


@pytest.fixture(autouse=True)
def procedural_textures(monkeypatch):
    # The photographic library is a download (scv.textures build); these tests need none.
    monkeypatch.setattr(s3, "PHOTO_FRAC", 0.0)


def plane(corners, texture=None):
    V = np.asarray(corners, float)
    F = np.array([[0, 1, 2], [1, 3, 2]])
    uv = np.array([[0, 0], [64, 0], [0, 64], [64, 64]], float)
    n = np.cross(V[1] - V[0], V[2] - V[0])
    n = np.repeat((n / np.linalg.norm(n))[None], 4, 0)
    if texture is None:
        yy, xx = np.mgrid[0:64, 0:64].astype(np.float32)
        texture = np.stack([0.5 + 0.4 * np.sin(xx * 0.9) * np.cos(yy * 0.7),
                            0.5 + 0.4 * np.sin(xx * 0.31 + yy * 0.53), 0.5 + 0.3 * np.cos(xx * 0.2)], -1)
    return s3.Mesh(V, F, uv, n, texture.astype(np.float32))


CAM = s3.Camera(f_px=100.0, cx=31.5, cy=23.5, baseline=0.5, height=48, width=64)


def test_slanted_plane_disparity_is_exact():
    # The plane z = 4 + 0.5 x - 0.25 y, far larger than the view.
    z = lambda x, y: 4 + 0.5 * x - 0.25 * y
    c = [(x, y, z(x, y)) for y in (-3, 3) for x in (-3, 3)]
    m = plane([c[0], c[1], c[2], c[3]])
    zbuf, tri, _, _ = s3.rasterise([m], CAM, "left")
    assert (tri >= 0).all()
    yy, xx = np.mgrid[0:48, 0:64].astype(float)
    # Ray (u, v, 1) * Z hits the plane where Z = 4 + 0.5 u Z - 0.25 v Z.
    u, v = (xx - CAM.cx) / CAM.f_px, (yy - CAM.cy) / CAM.f_px
    Z = 4 / (1 - 0.5 * u + 0.25 * v)
    np.testing.assert_allclose(zbuf, CAM.f_px * CAM.baseline / Z, rtol=1e-9, atol=1e-9)


def test_the_right_view_sees_the_left_views_point_at_x_minus_d():
    m = plane([(-3, -3, 5), (3, -3, 4), (-3, 3, 5), (3, 3, 4)])
    light = np.array([0.0, -5.0, 0.0])
    L = s3.shade([m], CAM, "left", light, 1.0)
    R = s3.shade([m], CAM, "right", light, 1.0)
    d, _, _, _ = s3.rasterise([m], CAM, "left")
    ys, xs = np.mgrid[0:48, 0:64]
    xr = xs - d
    ok = (xr >= 1) & (xr <= 62)
    x0 = np.floor(xr).astype(int)
    a = xr - x0
    x0c, x1c = np.clip(x0, 0, 63), np.clip(x0 + 1, 0, 63)
    Rs = (1 - a)[..., None] * R[ys, x0c] + a[..., None] * R[ys, x1c]
    err = np.abs(Rs - L)[ok]
    # Bilinear resampling of a smooth texture: small; a wrong disparity gives ~0.2.
    assert np.median(err) < 0.01 and ok.mean() > 0.8


def test_an_occluder_hides_the_background_and_occlusion_is_marked():
    back = plane([(-20, -20, 10), (20, -20, 10), (-20, 20, 10), (20, 20, 10)])
    front = plane([(-0.3, -1, 2), (0.3, -1, 2), (-0.3, 1, 2), (0.3, 1, 2)])
    gt, _, _, _ = s3.rasterise([back, front], CAM, "left")
    rz, _, _, _ = s3.rasterise([back, front], CAM, "right")
    d_back, d_front = CAM.f_px * CAM.baseline / 10, CAM.f_px * CAM.baseline / 2
    assert np.isclose(gt[24, 31], d_front) and np.isclose(gt[24, 55], d_back)
    noc = sd.nonoccluded(gt.astype(np.float32), rz.astype(np.float32))
    # The occluder covers left x in [16.5, 46.5]; the right camera sees it 25 px further left,
    # so the background left of it, x in [0, 16.5), is hidden from the right view.
    left_edge = CAM.cx - 0.3 * CAM.f_px / 2
    assert math.isclose(left_edge, 16.5)
    assert not noc[24, 3:16].any()
    # (front pixels left of x = 25 map outside the right image)
    assert noc[24, 31] and noc[24, 25:46].all() and noc[24, 48:58].all()


def test_samples_are_deterministic_and_in_range():
    a = s3.make_sample3d(sd.val_seed(3), 48, 96)
    b = s3.make_sample3d(sd.val_seed(3), 48, 96)
    c = s3.make_sample3d(sd.val_seed(4), 48, 96)
    for k in ("left", "right", "disp", "nonocc"):
        assert a[k].tobytes() == b[k].tobytes()
    assert a["left"].tobytes() != c["left"].tobytes()
    d = a["disp"][np.isfinite(a["disp"])]
    assert d.size > 0.9 * a["disp"].size and d.min() > 0 and d.max() < 192
    assert a["left"].dtype == np.uint8 and a["left"].shape == (48, 96, 3)


def test_a_static_sequence_keeps_its_geometry_and_changes_only_noise():
    frames = list(s3.render_long_sequence(sd.val_seed(9), "static", 3, 48, 96))
    assert all(np.array_equal(f["disp"], frames[0]["disp"], equal_nan=True) for f in frames)
    pan = list(s3.render_long_sequence(sd.val_seed(9), "fast-pan", 8, 48, 96))
    assert np.nanmean(np.abs(pan[7]["disp"] - pan[0]["disp"])) > 0
    with pytest.raises(ValueError, match="unknown sequence kind"):
        next(s3.render_long_sequence(1, "orbit", 1))


def test_no_evaluation_image_is_in_the_texture_library():
    rows = stex.read_manifest()
    assert len(rows) >= 300, "the library should hold hundreds of real images"
    evals = stex.evaluation_hashes()
    assert len(evals) >= 6
    for r in rows:
        assert r["source_sha256"] not in evals and r["pixels_sha256"] not in evals, r
    pinned = {p.name: p.version for p in stex.PACKAGES}
    assert all(pinned.get(r["package"]) == r["version"] and r["licence"] for r in rows)


def test_the_near_duplicate_signature_finds_a_rescaled_evaluation_image():
    import cv2
    im = sd.motorcycle()["left"]
    small = cv2.resize(im, (371, 250), interpolation=cv2.INTER_AREA)
    assert float(stex.thumbnail(im) @ stex.thumbnail(small)) > 0.95
    other = sd.cones()["left"]
    assert float(stex.thumbnail(im) @ stex.thumbnail(other)) < 0.95
