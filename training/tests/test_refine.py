"""The sub-pixel refinement's reference (scv/refine.py, docs/model.md section 9)."""
import numpy as np

from scv import data as sdata
from scv import refine as R


def _slanted_pair(width=160, height=48, seed=5):
    """A textured pair of a slanted plane: the right view's pixel x shows the texture at
    x + a + b x + c y, i.e. the left disparity (a + b x + c y) / (1 + b)."""
    rng = np.random.default_rng(seed)
    waves = [(rng.uniform(0.05, 0.9), rng.uniform(-0.5, 0.5), rng.uniform(0, 6.3), rng.uniform(4, 14))
             for _ in range(24)]
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    a, b, c = 12.37, 0.01, 0.02

    def tex(x, y, ch):
        return 128 + sum(amp * np.sin(fx * x + fy * y + ph + (i * 7 + ch * 3))
                         for i, (fx, fy, ph, amp) in enumerate(waves))

    left = np.stack([tex(xx, yy, ch) for ch in range(3)], -1)
    right = np.stack([tex(xx + a + b * xx + c * yy, yy, ch) for ch in range(3)], -1)
    to_u8 = lambda v: np.clip(np.rint(v), 0, 255).astype(np.uint8)
    return to_u8(left), to_u8(right), (a + b * xx + c * yy) / (1 + b)


def test_the_refinement_removes_most_of_a_smooth_sub_pixel_error():
    left, right, truth = _slanted_pair()
    yy, xx = np.mgrid[0:truth.shape[0], 0:truth.shape[1]].astype(np.float64)
    initial = (truth + 0.8 * np.sin(xx / 13) * np.cos(yy / 9 + 1)).astype(np.float32)
    err = lambda d: float(np.abs(d - truth)[:, 24:-24].mean())
    out = R.refine(left, right, initial)
    assert err(out) < 0.1 and err(out) < err(initial) / 3
    assert np.all(np.abs(out - initial) <= R.MAX_STEP_PX + 1e-6)


def test_nan_pixels_keep_their_value_and_channel_order_does_not_matter():
    s = sdata.make_sample(sdata.val_seed(7001), 48, 80)
    d = np.where(np.isfinite(s["disp"]), s["disp"], 5.0).astype(np.float32)
    d[3, 4] = np.nan
    rgb = R.refine(s["left"], s["right"], d)
    bgr = R.refine(s["left"][..., ::-1], s["right"][..., ::-1], d)
    assert np.isnan(rgb[3, 4]) and np.isnan(bgr[3, 4])
    finite = np.isfinite(d)
    np.testing.assert_allclose(rgb[finite], bgr[finite], atol=1e-4)
    assert np.array_equal(R.refine(s["left"], s["right"], d, iters=0)[finite], d[finite])
