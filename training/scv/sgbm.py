"""StereoSGBM, the baseline every accuracy figure is measured beside (OpenCV's settings of
docs/accuracy.md), and the KITTI devkit's hole filling."""
from __future__ import annotations

import time

import cv2
import numpy as np


def fill_scanline(disp: np.ndarray, invalid: np.ndarray) -> np.ndarray:
    """KITTI devkit ``interpolateBackground``: fill invalid runs per row with the
    minimum of the two bordering valid values (nearest valid one at the row ends)."""
    out = disp.astype(np.float32).copy()
    H, W = out.shape
    for y in range(H):
        row, inv = out[y], invalid[y]
        if inv.all():
            row[:] = 0.0
            continue
        valid_idx = np.flatnonzero(~inv)
        x = 0
        while x < W:
            if not inv[x]:
                x += 1
                continue
            x1 = x
            while x1 < W and inv[x1]:
                x1 += 1
            left = row[x - 1] if x > 0 else None
            right = row[x1] if x1 < W else None
            if left is None:
                val = row[valid_idx[0]]
            elif right is None:
                val = left
            else:
                val = min(left, right)
            row[x:x1] = val
            x = x1
    return out


def sgbm_raw(left: np.ndarray, right: np.ndarray, num_disp: int, uniqueness: int = 10) -> np.ndarray:
    """SGBM disparity in px, negative where SGBM marks the pixel invalid (no filling)."""
    bs = 5
    m = cv2.StereoSGBM_create(minDisparity=0, numDisparities=int(num_disp), blockSize=bs,
                              P1=8 * 3 * bs * bs, P2=32 * 3 * bs * bs, disp12MaxDiff=1,
                              uniquenessRatio=int(uniqueness), speckleWindowSize=100, speckleRange=2,
                              mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
    lb = cv2.cvtColor(left, cv2.COLOR_RGB2BGR)
    rb = cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
    return m.compute(lb, rb).astype(np.float32) / 16.0


def sgbm(left: np.ndarray, right: np.ndarray, num_disp: int) -> tuple[np.ndarray, float]:
    """Dense SGBM disparity (holes filled) and its run time in seconds."""
    t0 = time.perf_counter()
    d = sgbm_raw(left, right, num_disp)
    dt = time.perf_counter() - t0
    return fill_scanline(d, d < 0), dt
