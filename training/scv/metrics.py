"""Disparity error metrics over valid ground-truth pixels.

``epe`` = mean |d - gt|; ``bad-t`` = % of pixels with |d - gt| > t px;
``d1`` = KITTI D1: % with error > 3 px **and** > 5 % of gt.
"""
from __future__ import annotations

import numpy as np


def disparity_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Metrics over pixels with finite gt (and ``valid`` if given). Returns EPE in px,
    bad-1/2/3 and D1 in percent, and the pixel count ``n``."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ")
    v = np.isfinite(gt)
    if valid is not None:
        v &= valid
    n = int(v.sum())
    if n == 0:
        return {"epe": float("nan"), "bad1": float("nan"), "bad2": float("nan"),
                "bad3": float("nan"), "d1": float("nan"), "n": 0}
    e = np.abs(pred[v] - gt[v])
    e = np.where(np.isfinite(e), e, 1e6)
    return {"epe": float(e.mean()), "bad1": 100.0 * float((e > 1).mean()),
            "bad2": 100.0 * float((e > 2).mean()), "bad3": 100.0 * float((e > 3).mean()),
            "d1": 100.0 * float(((e > 3) & (e > 0.05 * gt[v])).mean()), "n": n}


def accumulate(rows: list[dict]) -> dict:
    """Pixel-weighted mean of several :func:`disparity_metrics` results."""
    n = sum(r["n"] for r in rows)
    if n == 0:
        return {"epe": float("nan"), "bad1": float("nan"), "bad2": float("nan"),
                "bad3": float("nan"), "d1": float("nan"), "n": 0}
    out = {k: sum(r[k] * r["n"] for r in rows if r["n"]) / n for k in ("epe", "bad1", "bad2", "bad3", "d1")}
    out["n"] = n
    return out


def errors_by_range(pairs: list[tuple[np.ndarray, np.ndarray]], edges: list[float]) -> list[dict]:
    """Error by ground-truth disparity range over several ``(pred, gt)`` pairs: for each bin
    ``edges[i] <= gt < edges[i + 1]`` (finite gt only) the pixel count ``n``, ``epe``, the mean
    signed error ``bias`` (pred - gt; negative = too far) and ``bad2`` in percent."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        n, abs_sum, signed_sum, bad2 = 0, 0.0, 0.0, 0
        for pred, gt in pairs:
            pred = np.asarray(pred, np.float64)
            gt = np.asarray(gt, np.float64)
            sel = np.isfinite(gt) & (gt >= lo) & (gt < hi)
            e = pred[sel] - gt[sel]
            e = np.where(np.isfinite(e), e, 1e6)
            n += int(sel.sum())
            abs_sum += float(np.abs(e).sum())
            signed_sum += float(e.sum())
            bad2 += int((np.abs(e) > 2).sum())
        nan = float("nan")
        out.append({"lo": lo, "hi": hi, "n": n,
                    "epe": abs_sum / n if n else nan, "bias": signed_sum / n if n else nan,
                    "bad2": 100.0 * bad2 / n if n else nan})
    return out
