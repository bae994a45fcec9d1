"""Model-level contract: padding/cropping, convex upsampling, warm start."""
import cv2
import numpy as np
import pytest
import torch

from scv.config import ScvConfig, preset
from scv.model import (ScvStereo, area_downsample_disparity, convex_upsample,
                       pad_to_multiple, resize_u8, scaled_len, splat)


def small_model(seed=0, **kw):
    torch.manual_seed(seed)
    return ScvStereo(ScvConfig(**kw)).double().eval()


def images(seed, H, W, B=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randint(0, 256, (B, H, W, 3), generator=g, dtype=torch.uint8),
            torch.randint(0, 256, (B, H, W, 3), generator=g, dtype=torch.uint8))


def test_pad_replicates_bottom_right():
    x = torch.arange(2 * 3 * 5, dtype=torch.float64).view(1, 2, 3, 5)
    p = pad_to_multiple(x, 8)
    assert p.shape == (1, 2, 8, 8)
    assert torch.equal(p[..., :3, :5], x)
    assert torch.equal(p[..., 7, :5], x[..., 2, :])
    assert torch.equal(p[..., :3, 7], x[..., :, 4])


def test_odd_sizes_crop_back_and_quarter_is_padded():
    m = small_model()
    l, r = images(0, 37, 61)
    out = m(l, r, iters=3)
    assert out["disp_full"][-1].shape == (1, 37, 61)
    assert out["disp"].shape == (1, 1, 10, 16)  # H_pad=40, W_pad=64
    assert out["hidden"].shape == (1, 32, 10, 16)
    # the cropped output equals running on the explicitly replicate-padded image
    lp = pad_to_multiple(l.permute(0, 3, 1, 2).double(), 8).permute(0, 2, 3, 1)
    rp = pad_to_multiple(r.permute(0, 3, 1, 2).double(), 8).permute(0, 2, 3, 1)
    out_p = m(lp, rp, iters=3)
    assert torch.allclose(out_p["disp_full"][-1][:, :37, :61], out["disp_full"][-1], atol=1e-12)


def test_uint8_and_float_inputs_agree():
    m = small_model()
    l, r = images(1, 16, 32)
    a = m(l, r, iters=2)["disp_full"][-1]
    b = m(l.double(), r.double(), iters=2)["disp_full"][-1]
    assert torch.equal(a, b)


def test_convex_upsample_constant_and_weights():
    D = torch.full((1, 1, 3, 4), 2.5, dtype=torch.float64)
    mask = torch.randn(1, 144, 3, 4, dtype=torch.float64)
    assert torch.allclose(convex_upsample(D, mask), torch.full((1, 12, 16), 10.0, dtype=torch.float64))
    # a mask that puts all weight on neighbour n=(dy=+1,dx=-1)=6 reads D at (y+1, x-1) clamped
    D = torch.arange(12, dtype=torch.float64).view(1, 1, 3, 4)
    mask = torch.full((1, 144, 3, 4), -1e4, dtype=torch.float64)
    mask[:, 6 * 16: 7 * 16] = 0.0
    up = convex_upsample(D, mask)[0]
    for y in range(3):
        for x in range(4):
            src = 4 * D[0, 0, min(y + 1, 2), max(x - 1, 0)]
            assert torch.all(up[4 * y: 4 * y + 4, 4 * x: 4 * x + 4] == src)


def test_cold_start_state():
    m = small_model()
    l, r = images(2, 16, 32)
    out = m(l, r, iters=2, return_internals=True)
    it = out["internals"]
    trunk = m.enc(torch.cat([m_in(l)], 0))[1]
    y = m.ctx.conv(trunk)
    assert torch.allclose(it["hidden.init"], torch.tanh(y[:, :32]))
    assert torch.allclose(it["context"], torch.relu(y[:, 32:]))
    assert torch.allclose(it["corr.iter1"], splat(it["topk.cost"], it["topk.disp"].long(),
                                                  torch.zeros(1, 1, 4, 8, dtype=torch.float64), 4, 5))


def m_in(img):
    from scv.model import normalise_input
    return pad_to_multiple(normalise_input(img, torch.float64))


def test_warm_start_offsets_relative_to_initial_disparity_from_iteration_1():
    m = small_model(3)
    l, r = images(3, 32, 64)
    h, w = 8, 16
    g = torch.Generator().manual_seed(5)
    D0 = torch.rand(1, 1, h, w, generator=g, dtype=torch.float64) * 10
    H0 = torch.rand(1, 32, h, w, generator=g, dtype=torch.float64) * 2 - 1
    out = m(l, r, iters=3, init_disp=D0, init_hidden=H0, return_internals=True)
    it = out["internals"]
    assert torch.equal(it["hidden.init"], H0)
    expected = splat(it["topk.cost"], it["topk.disp"].long(), D0, 4, 5)
    assert torch.allclose(it["corr.iter1"], expected, atol=1e-12)
    cold_corr = splat(it["topk.cost"], it["topk.disp"].long(), torch.zeros_like(D0), 4, 5)
    assert not torch.allclose(it["corr.iter1"], cold_corr)
    # iteration 1 starts at D0: D1 = D0 + head(GRU(H0, ...)) computed by hand
    hid, dD = m.upd(H0, it["context"], expected, D0)
    assert torch.allclose(it["disp.iter1"], D0 + dD, atol=1e-12)
    # the returned state is the last iteration's
    assert torch.equal(out["disp"], it["disp.iter3"])
    assert torch.equal(out["hidden"], it["hidden.final"])


def test_warm_start_argument_checks():
    m = small_model()
    l, r = images(4, 16, 32)
    import pytest
    with pytest.raises(ValueError, match="both"):
        m(l, r, iters=1, init_disp=torch.zeros(1, 1, 4, 8, dtype=torch.float64))
    with pytest.raises(ValueError, match="init_disp must be"):
        m(l, r, iters=1, init_disp=torch.zeros(1, 1, 5, 8, dtype=torch.float64),
          init_hidden=torch.zeros(1, 32, 4, 8, dtype=torch.float64))


def test_training_mode_upsamples_every_iteration_and_presets_build():
    m = small_model().train()
    l, r = images(5, 16, 32)
    out = m(l, r, iters=4)
    assert len(out["disp_full"]) == 4
    for name in ("fast", "accurate", "paper"):
        cfg = preset(name)
        assert ScvConfig.from_json(cfg.to_json()) == cfg


def test_resize_u8_is_bilinear_on_the_opencv_grid():
    """Bilinear samples at ((X + 1/2) W / W' - 1/2, ...) clamped to the image, 11-bit weights
    rounded half up, the value rounded half up (the Rust engine computes the same bytes:
    kernels/src/image.rs), at every input scale; at 2x the weights are 9/16, 3/16, 3/16, 1/16;
    and it is within 1 of OpenCV's INTER_LINEAR."""
    rng = np.random.default_rng(3)
    for h, w, c in [(1, 1, 3), (5, 3, 3), (4, 7, 1), (21, 37, 3)]:
        img = rng.integers(0, 256, (h, w, c), dtype=np.uint8)
        f = img.astype(np.float64)
        for q in range(4, 17):
            H2, W2 = scaled_len(h, q / 4), scaled_len(w, q / 4)
            out = resize_u8(img, H2, W2)
            assert out.shape == (H2, W2, c) and out.dtype == np.uint8

            def taps(o, n, m):
                pos = (o + 0.5) * n / m - 0.5
                if pos <= 0:
                    return 0, 0, 0.0
                if pos >= n - 1:
                    return n - 1, n - 1, 0.0
                lo = int(np.floor(pos))
                return lo, lo + 1, np.floor((pos - lo) * 2048 + 0.5) / 2048

            for yo in range(H2):
                y0, y1, fy = taps(yo, h, H2)
                for xo in range(W2):
                    x0, x1, fx = taps(xo, w, W2)
                    v = (1 - fy) * ((1 - fx) * f[y0, x0] + fx * f[y0, x1]) \
                        + fy * ((1 - fx) * f[y1, x0] + fx * f[y1, x1])
                    np.testing.assert_array_equal(out[yo, xo], np.floor(v + 0.5).astype(np.uint8))
            # OpenCV's fixed-point vertical pass truncates in between: within 1 of it.
            ref = cv2.resize(img, (W2, H2), interpolation=cv2.INTER_LINEAR).reshape(H2, W2, c)
            assert np.abs(out.astype(int) - ref).max() <= 1, f"{h}x{w} x{q / 4}"
        up = resize_u8(img, 2 * h, 2 * w).astype(np.int64)
        a = img.astype(np.int64)
        if h > 2 and w > 3:
            # (5, 3) samples (2.25, 1.25): nearest (2, 1).
            assert up[3, 5, 0] == (9 * a[1, 2, 0] + 3 * a[1, 3, 0] + 3 * a[2, 2, 0] + a[2, 3, 0] + 8) >> 4
    with pytest.raises(ValueError, match="uint8"):
        resize_u8(np.zeros((2, 2, 3), np.float32), 4, 4)
    with pytest.raises(ValueError, match="1.3"):
        scaled_len(10, 1.3)


def test_area_downsample_disparity_averages_footprints_in_input_pixels():
    rng = np.random.default_rng(4)
    h, w = 5, 7
    for q in range(4, 17):
        H2, W2 = scaled_len(h, q / 4), scaled_len(w, q / 4)
        d = rng.uniform(0, 50, (H2, W2)).astype(np.float32)
        out = area_downsample_disparity(d, h, w)
        sx, sy = W2 / w, H2 / h
        for y in range(h):
            for x in range(w):
                acc = 0.0
                for j in range(H2):
                    oy = max(0.0, min((y + 1) * sy, j + 1) - max(y * sy, j))
                    for i in range(W2):
                        ox = max(0.0, min((x + 1) * sx, i + 1) - max(x * sx, i))
                        acc += ox * oy * d[j, i]
                assert out[y, x] == pytest.approx(acc / (sx * sy) / sx, rel=1e-5)
    d = np.arange(24, dtype=np.float32).reshape(4, 6)
    out = area_downsample_disparity(d, 2, 3)
    assert out[1, 2] == pytest.approx((d[2, 4] + d[2, 5] + d[3, 4] + d[3, 5]) / 8)
