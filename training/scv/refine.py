"""Full-resolution sub-pixel refinement: the reference of the engine's last stage
(kernels/src/refine.rs, docs/model.md section 9).

The network's full-resolution disparity ``D0`` is refined by ``iters`` Gauss-Newton steps on the
photometric residual between the left image and the right image warped by the current disparity,
in a Gaussian window, with both images made zero-mean in that window (so a gain or offset between
the two cameras does not bias the step)::

    G(p)      = separable Gaussian blur, sigma SIGMA_PX, taps -RADIUS_PX..RADIUS_PX, edges clamped
    Lc        = L - G(L)                                    per channel, once
    Rx(x)     = (R(x + 1) - R(x - 1)) / 2                    per channel, edges clamped, once
    each step:
      Rw, g   = R and Rx sampled at x - d, linearly along the row (edges clamped)
      a       = sum_c (Lc - (Rw - G(Rw))) * g,   b = sum_c g * g
      A, B    = G(a), G(b)
      step    = -A / B where B > MIN_ENERGY, else 0
      d       = clamp(d + clamp(step, -MAX_STEP_PX, MAX_STEP_PX), D0 - MAX_STEP_PX, D0 + MAX_STEP_PX)

Channels are summed, so RGB and BGR give the same result; a grey image is one channel. Pixels
whose ``D0`` is not finite are left as they are. The parameters were chosen on validation data
only (training/runs/RULE-2026-12-25-refine.txt).
"""
from __future__ import annotations

import numpy as np

SIGMA_PX = 1.5
RADIUS_PX = 4
MAX_STEP_PX = 1.0
MIN_ENERGY = 1.0
DEFAULT_ITERS = 3


def gaussian_taps() -> np.ndarray:
    k = np.arange(-RADIUS_PX, RADIUS_PX + 1, dtype=np.float64)
    w = np.exp(-k * k / (2 * SIGMA_PX * SIGMA_PX))
    return (w / w.sum()).astype(np.float32)


def blur(p: np.ndarray) -> np.ndarray:
    """``G`` of a ``[H, W]`` float32 plane: rows first, then columns, edges clamped."""
    H, W = p.shape
    taps = gaussian_taps()
    tmp = np.zeros_like(p)
    for i, k in enumerate(range(-RADIUS_PX, RADIUS_PX + 1)):
        tmp += taps[i] * p[:, np.clip(np.arange(W) + k, 0, W - 1)]
    out = np.zeros_like(p)
    for i, k in enumerate(range(-RADIUS_PX, RADIUS_PX + 1)):
        out += taps[i] * tmp[np.clip(np.arange(H) + k, 0, H - 1)]
    return out


def _planes(img: np.ndarray) -> list[np.ndarray]:
    img = np.asarray(img)
    if img.ndim == 2:
        return [img.astype(np.float32)]
    return [img[..., c].astype(np.float32) for c in range(img.shape[2])]


def _sample_rows(p: np.ndarray, xs: np.ndarray) -> np.ndarray:
    H, W = p.shape
    x0 = np.floor(xs)
    f = (xs - x0).astype(np.float32)
    x0 = x0.astype(np.int64)
    a = np.clip(x0, 0, W - 1)
    b = np.clip(x0 + 1, 0, W - 1)
    rows = np.arange(H)[:, None]
    return (1 - f) * p[rows, a] + f * p[rows, b]


def refine(left: np.ndarray, right: np.ndarray, disp: np.ndarray, iters: int = DEFAULT_ITERS) -> np.ndarray:
    """The refined ``[H, W]`` float32 disparity (px) of ``disp`` for the pair ``left``/``right``
    (``[H, W, C]`` or ``[H, W]`` uint8)."""
    D0 = np.asarray(disp, np.float32)
    H, W = D0.shape
    finite = np.isfinite(D0)
    d = np.where(finite, D0, 0).astype(np.float32)
    base = d.copy()
    Ls, Rs = _planes(left), _planes(right)
    Lc = [p - blur(p) for p in Ls]
    cols = np.arange(W)
    Rx = [(p[:, np.minimum(cols + 1, W - 1)] - p[:, np.maximum(cols - 1, 0)]) * np.float32(0.5) for p in Rs]
    X = np.arange(W, dtype=np.float32)[None, :]
    for _ in range(iters):
        xs = X - d
        a = np.zeros((H, W), np.float32)
        b = np.zeros((H, W), np.float32)
        for lc, r, rx in zip(Lc, Rs, Rx):
            rw = _sample_rows(r, xs)
            g = _sample_rows(rx, xs)
            a += (lc - (rw - blur(rw))) * g
            b += g * g
        A, B = blur(a), blur(b)
        ok = B > MIN_ENERGY
        step = np.where(ok, -A / np.where(ok, B, 1), 0).astype(np.float32)
        d = d + np.clip(step, -MAX_STEP_PX, MAX_STEP_PX)
        d = np.clip(d, base - MAX_STEP_PX, base + MAX_STEP_PX).astype(np.float32)
        d = np.where(finite, d, 0).astype(np.float32)
    return np.where(finite, d, D0).astype(np.float32)
