"""Model-level contract: padding/cropping, convex upsampling, warm start."""
import numpy as np
import pytest
import torch

from scv.config import ScvConfig, preset
from scv.model import (ScvStereo, convex_upsample, downsample2x_disparity,
                       pad_to_multiple, splat, upsample2x_u8)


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


def test_upsample2x_u8_is_bilinear_on_the_opencv_grid():
    """Bilinear samples at (X/2 - 1/4, Y/2 - 1/4) with replicate padding, rounded half up (the
    Rust engine's InputScale::Two computes the same bytes: kernels/src/image.rs)."""
    rng = np.random.default_rng(3)
    for h, w, c in [(1, 1, 3), (5, 3, 3), (4, 7, 1)]:
        img = rng.integers(0, 256, (h, w, c), dtype=np.uint8)
        out = upsample2x_u8(img)
        assert out.shape == (2 * h, 2 * w, c) and out.dtype == np.uint8
        f = img.astype(np.float64)
        for yo in range(2 * h):
            for xo in range(2 * w):
                sx, sy = xo / 2 - 0.25, yo / 2 - 0.25
                x0, y0 = int(np.floor(sx)), int(np.floor(sy))
                fx, fy = sx - x0, sy - y0
                at = lambda x, y: f[min(max(y, 0), h - 1), min(max(x, 0), w - 1)]
                v = (1 - fy) * ((1 - fx) * at(x0, y0) + fx * at(x0 + 1, y0)) \
                    + fy * ((1 - fx) * at(x0, y0 + 1) + fx * at(x0 + 1, y0 + 1))
                np.testing.assert_array_equal(out[yo, xo], np.floor(v + 0.5).astype(np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        upsample2x_u8(np.zeros((2, 2, 3), np.float32))


def test_downsample2x_disparity_averages_blocks_and_halves():
    d = np.arange(24, dtype=np.float32).reshape(4, 6)
    out = downsample2x_disparity(d)
    assert out.shape == (2, 3)
    assert out[1, 2] == pytest.approx((d[2, 4] + d[2, 5] + d[3, 4] + d[3, 5]) / 8)
