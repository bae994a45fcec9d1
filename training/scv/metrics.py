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
    gts, errs = [], []
    for pred, gt in pairs:
        gt = np.asarray(gt, np.float64).ravel()
        v = np.isfinite(gt)
        e = np.asarray(pred, np.float64).ravel()[v] - gt[v]
        gts.append(gt[v])
        errs.append(np.where(np.isfinite(e), e, 1e6))
    g = np.concatenate(gts) if gts else np.zeros(0)
    e = np.concatenate(errs) if errs else np.zeros(0)
    which = np.digitize(g, edges) - 1  # bin i holds edges[i] <= gt < edges[i + 1]
    out = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        b = e[which == i]
        n = int(b.size)
        nan = float("nan")
        out.append({"lo": lo, "hi": hi, "n": n,
                    "epe": float(np.abs(b).mean()) if n else nan,
                    "bias": float(b.mean()) if n else nan,
                    "bad2": 100.0 * float((np.abs(b) > 2).mean()) if n else nan})
    return out
