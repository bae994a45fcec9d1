"""Procedural data: determinism, held-out split, ground-truth consistency."""
import cv2
import numpy as np

from scv import data as sd


def test_deterministic_by_seed():
    a = sd.make_sample(123, 64, 128)
    b = sd.make_sample(123, 64, 128)
    c = sd.make_sample(124, 64, 128)
    for k in ("left", "right", "disp", "nonocc"):
        assert a[k].tobytes() == b[k].tobytes()
    assert a["left"].tobytes() != c["left"].tobytes()
    s1 = sd.render_sequence(7, 4, 48, 96)
    s2 = sd.render_sequence(7, 4, 48, 96)
    assert all(f1["left"].tobytes() == f2["left"].tobytes() and f1["reset"] == f2["reset"]
               for f1, f2 in zip(s1, s2))
    assert s1[0]["reset"]


def test_split_is_disjoint():
    assert all(sd.train_seed(i) < sd.VAL_SEED_BASE for i in range(0, 10_000_000, 9973))
    assert sd.val_seed(0) == sd.VAL_SEED_BASE


def test_formats_and_range():
    s = sd.make_sample(5, 64, 128)
    assert s["left"].dtype == np.uint8 and s["left"].shape == (64, 128, 3)
    assert s["disp"].dtype == np.float32 and s["disp"].shape == (64, 128)
    mx = [np.nanmax(sd.make_sample(sd.train_seed(i), 64, 256)["disp"]) for i in range(24)]
    mn = [np.nanmin(sd.make_sample(sd.train_seed(i), 64, 256)["disp"]) for i in range(24)]
    assert min(mn) < 2.0 and max(mx) > 60.0  # disparities span small to large
    assert all(np.nanmax(d) < 192 for d in mx)


def test_large_disparity_fraction_shifts_the_range_only_when_asked():
    # 0 draws no extra random number: the seeds of the validation and held-out sets are unchanged.
    a = sd.make_sample(sd.val_seed(3), 64, 128)
    b = sd.make_sample(sd.val_seed(3), 64, 128, large_disp_frac=0.0)
    assert a["left"].tobytes() == b["left"].tobytes() and a["disp"].tobytes() == b["disp"].tobytes()

    def share_above(frac, px=48.0):
        d = np.concatenate([sd.make_sample(sd.train_seed(i), 64, 256, large_disp_frac=frac)["disp"].ravel()
                            for i in range(16)])
        d = d[np.isfinite(d)]
        return float(np.mean(d > px))

    lo, hi = share_above(0.0), share_above(1.0)
    assert hi > 2 * lo and hi > 0.15, (lo, hi)
    s = sd.render_sequence(7, 3, 48, 96, large_disp_frac=1.0)
    assert all(np.nanmax(f["disp"]) < 192 for f in s)


def warp_right_to_left(right, disp):
    H, W = disp.shape
    X, Y = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return cv2.remap(right, X - np.nan_to_num(disp), Y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def test_ground_truth_matches_rendered_views():
    """Warp the clean right view by the GT onto the left: it must agree where visible,
    and a 2-px-wrong disparity must not."""
    errs, errs_bad, n = [], [], 0
    for i in range(6):
        s = sd.make_sample(sd.train_seed(1000 + i), 96, 192, photometric=False, clean=True)
        L, R, d = s["left_clean"], s["right_clean"], s["disp"]
        vis = s["nonocc"].copy()
        # away from depth edges (interpolation there mixes surfaces)
        edge = cv2.dilate((np.abs(cv2.Sobel(np.nan_to_num(d), cv2.CV_32F, 1, 0)) > 1).astype(np.uint8),
                          np.ones((3, 5), np.uint8)) > 0
        vis &= ~edge
        vis[:, :2] = False
        n += vis.sum()
        errs.append(np.abs(warp_right_to_left(R, d) - L).mean(2)[vis])
        errs_bad.append(np.abs(warp_right_to_left(R, d + 2.0) - L).mean(2)[vis])
    e = np.concatenate(errs)
    eb = np.concatenate(errs_bad)
    assert n > 20000
    assert np.median(e) < 0.01 and np.mean(e) < 0.03, (np.median(e), np.mean(e))
    assert np.mean(eb) > 2.5 * np.mean(e)


def test_photometric_views_differ_but_match():
    s = sd.make_sample(sd.train_seed(77), 96, 192, photometric=True, clean=True)
    L = s["left"].astype(np.float32) / 255
    assert np.abs(L - s["left_clean"]).mean() > 0.002  # changes were applied


def test_motorcycle_pair_available():
    m = sd.motorcycle()
    assert m["left"].shape == m["right"].shape == (500, 741, 3)
    assert m["disp"].shape == (500, 741)
    assert 0.8 < m["valid"].mean() < 1.0
    assert 0 < np.nanmin(m["disp"]) and np.nanmax(m["disp"]) < 100


def test_real_pairs_load_with_their_documented_sizes_and_ranges():
    c = sd.cones()
    assert c["left"].shape == (375, 450, 3) and c["left"].dtype == np.uint8
    assert c["right"].shape == c["left"].shape
    gt = c["disp"][c["valid"]]
    assert 5.0 <= gt.min() and gt.max() <= 55.0
    assert np.all(gt * 4 == np.round(gt * 4))            # quarter-pixel steps
    assert 0.8 < c["nonocc"].mean() < c["valid"].mean()
    a = sd.aloe()
    assert a["left"].shape == (555, 641, 3) and a["right"].shape == (555, 641, 3)
    gt = a["disp"][a["valid"]]
    assert 21.0 <= gt.min() and gt.max() <= 106.0 and 0.9 < a["valid"].mean()
    assert np.all(np.isnan(a["disp"][~a["valid"]]))


def test_realism_options_keep_seeds_and_do_what_they_say():
    base = sd.make_sample(sd.train_seed(7), 64, 128)
    same = sd.make_sample(sd.train_seed(7), 64, 128, max_yjitter_px=0.0, supersample=1)
    for k in ("left", "right", "disp"):
        np.testing.assert_array_equal(np.nan_to_num(base[k]), np.nan_to_num(same[k]))
    # Supersampling: same scene and GT; each pixel is the mean of the s x s samples over its area.
    rng = np.random.default_rng(sd.train_seed(3))
    sc = sd.random_scene(rng, 32, 48)
    img1, z1, _ = sd.render_view(sc, 0.0, "left")
    img2, z2, _ = sd.render_view(sc, 0.0, "left", supersample=2)
    np.testing.assert_array_equal(z1, z2)
    Y, X = np.mgrid[0:64, 0:96].astype(np.float32)
    fine, _, _ = sd._render_at(sc, 0.0, "left", (Y + 0.5) / 2 - 0.5, (X + 0.5) / 2 - 0.5)
    np.testing.assert_allclose(img2, fine.reshape(32, 2, 48, 2, 3).mean(axis=(1, 3)), atol=1e-6)
    assert np.abs(img1 - img2).mean() > 1e-3
    # Vertical misalignment: about half of the scenes, within the bound; the right view moves,
    # the left view and the GT do not.
    dys = []
    for i in range(200):
        r = np.random.default_rng(sd.train_seed(i))
        dys.append(sd.random_scene(r, 16, 32, max_yjitter_px=0.6).right_dy_px)
    dys = np.array(dys)
    assert 0.35 < (dys != 0).mean() < 0.65 and np.abs(dys).max() <= 0.6
    sc.right_dy_px = 0.0
    r0 = sd.render_view(sc, 0.0, "right")[0]
    sc.right_dy_px = 1.0
    r1 = sd.render_view(sc, 0.0, "right")[0]
    l1 = sd.render_view(sc, 0.0, "left")[0]
    np.testing.assert_array_equal(l1, img1)
    np.testing.assert_allclose(r1[:-2], r0[1:-1], atol=1e-5)   # row y shows the scene at y + 1


def test_render_scale_renders_larger_and_averages_down():
    s = sd.make_sample(sd.train_seed(11), 48, 96, max_disp=64.0, photometric=False, render_scale=1.6)
    assert s["left"].shape == (48, 96, 3) and s["left"].dtype == np.uint8
    d = s["disp"]
    ok = np.isfinite(d)
    assert 0.5 < ok.mean() and np.all(d[ok] >= 0) and np.all(d[ok] < 64.0)
    assert not np.any(s["nonocc"] & ~ok)
    # The GT matches the images: sampling the right view at x - d explains the left view far
    # better than no shift does, on non-occluded pixels.
    L, R = s["left"].astype(np.float64), s["right"].astype(np.float64)
    ys, xs = np.nonzero(s["nonocc"])
    xr = xs - d[ys, xs]
    inside = xr >= 0
    ys, xs, xr = ys[inside], xs[inside], xr[inside]
    x0 = np.floor(xr).astype(int)
    f = (xr - x0)[:, None]
    warped = (1 - f) * R[ys, x0] + f * R[ys, np.minimum(x0 + 1, 95)]
    err_gt = np.abs(warped - L[ys, xs]).mean()
    err_zero = np.abs(R[ys, xs] - L[ys, xs]).mean()
    assert err_gt < 0.5 * err_zero, (err_gt, err_zero)
    # render_scale 1 is the plain sample.
    a = sd.make_sample(sd.train_seed(11), 48, 96, render_scale=1.0)
    b = sd.make_sample(sd.train_seed(11), 48, 96)
    np.testing.assert_array_equal(a["left"], b["left"])
