"""Per-pixel confidence of the network's answer and how to measure it (docs/model.md section 8).

The confidence of quarter pixel ``q`` is the probability mass, under a softmax over its ``K``
sparse candidates' costs, of the candidates within ``radius`` quarter pixels of the answer's
disparity ``D(q)`` there::

    conf(q) = sum_k softmax_k(C(q, d_k)) * [ |d_k - D(q)| <= radius ]

The costs are the logits the cost-volume cross-entropy trains (``scale * <f_l, f_r>``), so the
softmax is the network's own distribution over candidates: a peaked distribution around ``D``
gives a value near 1, costs split between distant candidates (repetition, occlusion, no
texture) or an answer away from every strong candidate give a low one. ``D(q)`` is read from
the full-resolution answer: quarter pixel ``(y, x)`` sits on network pixel ``(4y, 4x)``, input
pixel ``(4y / s, 4x / s)`` at input scale ``s`` (rounded, clamped), converted to quarter pixels
of the network grid. The full-resolution map is bilinear on the quarter grid, input pixel
``(Y, X)`` at quarter position ``(Y s / 4, X s / 4)``, clamped at the borders. The Rust engine
computes the same numbers (``kernels/src/confidence.rs``, ``Engine::confidence``).

Measured by sparsification: remove the least confident pixels first and follow the error of
those kept; the oracle removes the largest errors first; AUSE is the area between the two.
"""
from __future__ import annotations

import numpy as np
import torch

# Chosen on Motorcycle (validation): of 0.5, 1, 1.5, 2, 3 the lowest sum of both shipped models'
# AUSE (docs/accuracy.md, "Confidence"); CONFIDENCE_RADIUS_QUARTER_PX in kernels/src/confidence.rs.
RADIUS_QUARTER_PX = 1.5


def candidate_confidence(cost: torch.Tensor, disp: torch.Tensor, D: torch.Tensor,
                         radius: float = RADIUS_QUARTER_PX) -> torch.Tensor:
    """Quarter-grid confidence ``[B,h,w]`` from the top-K ``cost``/``disp`` ``[B,K,h,w]`` and
    the final disparity ``D [B,1,h,w]`` (quarter pixels)."""
    p = torch.softmax(cost.to(torch.float64), dim=1)
    D = D.to(torch.float64)
    near = (disp.to(torch.float64) - D).abs() <= radius
    out = (p * near).sum(1)
    return torch.where(torch.isfinite(D[:, 0]), out, torch.zeros_like(out)).to(cost.dtype)


def quarter_answer(disp_full: np.ndarray, h: int, w: int, factor: float = 1.0) -> np.ndarray:
    """``D(q)`` in quarter pixels of the network grid, ``[h, w]``, read from the full-resolution
    answer ``disp_full [H, W]`` (input pixels) at input pixel ``(4y / s, 4x / s)``."""
    H, W = disp_full.shape
    ys = np.minimum(np.floor(4 * np.arange(h) / factor + 0.5).astype(np.int64), H - 1)
    xs = np.minimum(np.floor(4 * np.arange(w) / factor + 0.5).astype(np.int64), W - 1)
    return np.asarray(disp_full, np.float64)[ys][:, xs] * factor / 4.0


def confidence_map(cost: torch.Tensor, disp: torch.Tensor, disp_full: np.ndarray,
                   factor: float = 1.0, radius: float = RADIUS_QUARTER_PX) -> np.ndarray:
    """The full-resolution confidence ``[H, W]`` of the answer ``disp_full`` (input pixels)
    from one frame's top-K ``cost`` / ``disp`` ``[1,K,h,w]`` or ``[K,h,w]``."""
    if cost.dim() == 3:
        cost, disp = cost[None], disp[None]
    h, w = cost.shape[2], cost.shape[3]
    D = torch.from_numpy(quarter_answer(disp_full, h, w, factor))[None, None]
    cq = candidate_confidence(cost.to(torch.float64), disp.to(torch.float64), D, radius)[0].numpy()
    H, W = disp_full.shape
    return upsample_quarter(cq, H, W, factor)


def upsample_quarter(conf_q: np.ndarray, height: int, width: int, factor: float = 1.0) -> np.ndarray:
    """``[h, w]`` quarter-grid values -> ``[height, width]`` input pixels, bilinear with quarter
    pixel ``(y, x)`` at input position ``(4y / factor, 4x / factor)``, clamped at the borders."""
    h, w = conf_q.shape
    c = np.asarray(conf_q, np.float64)

    def axis(n, m):
        pos = np.clip(np.arange(m, dtype=np.float64) * factor / 4.0, 0.0, float(n - 1))
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, n - 1)
        return lo, hi, pos - lo

    ly, hy, fy = axis(h, height)
    lx, hx, fx = axis(w, width)
    top = c[ly][:, lx] * (1 - fx) + c[ly][:, hx] * fx
    bot = c[hy][:, lx] * (1 - fx) + c[hy][:, hx] * fx
    return (top * (1 - fy[:, None]) + bot * fy[:, None]).astype(np.float32)


FRACTIONS = np.linspace(0.0, 0.95, 20)


def sparsification(err: np.ndarray, conf: np.ndarray, fractions=FRACTIONS) -> np.ndarray:
    """Mean of ``err`` over the pixels kept after removing each fraction of the least
    ``conf``ident ones (ties broken by position). ``err`` and ``conf`` are flat, same length."""
    order = np.argsort(-np.asarray(conf, np.float64), kind="stable")
    e = np.asarray(err, np.float64)[order]
    csum = np.cumsum(e)
    n = e.size
    out = []
    for f in fractions:
        keep = max(1, int(round(n * (1.0 - f))))
        out.append(csum[keep - 1] / keep)
    return np.array(out)


def oracle(err: np.ndarray, fractions=FRACTIONS) -> np.ndarray:
    """The best possible curve: the largest errors removed first."""
    return sparsification(err, -np.asarray(err, np.float64), fractions)


def ause(curve: np.ndarray, best: np.ndarray, fractions=FRACTIONS) -> float:
    """Area between a sparsification curve and the oracle's, over the removed fraction."""
    d = np.asarray(curve) - np.asarray(best)
    return float(np.sum((d[1:] + d[:-1]) * np.diff(fractions)) / 2.0)


def kept_error_at_density(err: np.ndarray, conf: np.ndarray, density: float) -> float:
    """Mean error of the ``density`` fraction (0..1] of the most confident pixels."""
    return float(sparsification(err, conf, [1.0 - density])[0])


# ---------------------------------------------------------------------------
# Evaluation on real pairs (docs/accuracy.md, "Confidence"; called by training/eval.py)
# ---------------------------------------------------------------------------

RADII_TRIED = (0.5, 1.0, 1.5, 2.0, 3.0)
SGBM_UNIQUENESS = (0, 5, 10, 15, 25, 40)
CHOOSING_PAIR = "motorcycle"


def _answer_and_candidates(model, pair, iters=8):
    with torch.no_grad():
        o = model(torch.from_numpy(pair["left"][None]), torch.from_numpy(pair["right"][None]),
                  iters=iters, return_internals=True)
    it = o["internals"]
    return o["disp_full"][-1][0].numpy(), it["topk.cost"], it["topk.disp"]


def evaluate(models: dict, pairs: dict, sgbm_raw, asset_dir, iters: int = 8) -> list[str]:
    """Sparsification of every model's confidence on every pair of ``pairs`` (name -> (pair
    dict with ``left``, ``right``, ``disp``, SGBM numDisparities)), at input scale 1, beside
    StereoSGBM's own invalid mask at several uniqueness ratios (``sgbm_raw(left, right,
    num_disp, uniqueness)`` -> disparity with negative values where SGBM refuses). Writes
    ``confidence.png`` into ``asset_dir`` and returns the markdown lines of the section."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = {}
    for pname, (p, num_disp) in pairs.items():
        v = np.isfinite(p["disp"])
        gt = p["disp"][v]
        r = {"models": {}, "sgbm": []}
        for n, m in models.items():
            d, cost, disp = _answer_and_candidates(m, p, iters)
            err = np.abs(d[v] - gt)
            best = oracle(err)
            by_radius = {}
            for rad in RADII_TRIED:
                conf = confidence_map(cost, disp, d, radius=rad)[v]
                curve = sparsification(err, conf)
                by_radius[rad] = {"curve": curve, "ause": ause(curve, best), "conf": conf}
            rnd = sparsification(err, np.random.default_rng(0).random(err.size))
            r["models"][n] = {"err": err, "oracle": best, "by_radius": by_radius,
                              "random_ause": ause(rnd, best), "epe": float(err.mean())}
        for ur in SGBM_UNIQUENESS:
            ds = sgbm_raw(p["left"], p["right"], num_disp, ur)
            ok = ds[v] >= 0
            es = np.abs(ds[v] - gt)[ok]
            r["sgbm"].append({"uniqueness": ur, "density": float(ok.mean()), "epe": float(es.mean()),
                              "bad1": 100.0 * float((es > 1).mean())})
        res[pname] = r

    choice = {rad: sum(res[CHOOSING_PAIR]["models"][n]["by_radius"][rad]["ause"] for n in models)
              for rad in RADII_TRIED}
    chosen = min(choice, key=choice.get)

    fig, axes = plt.subplots(1, len(res), figsize=(5 * len(res), 4), squeeze=False)
    for ax, (pname, r) in zip(axes[0], res.items()):
        for n, mr in r["models"].items():
            ax.plot(FRACTIONS, mr["by_radius"][RADIUS_QUARTER_PX]["curve"], label=f"{n} (confidence)")
            ax.plot(FRACTIONS, mr["oracle"], "--", alpha=0.6, label=f"{n} (oracle)")
        ax.plot([1 - s["density"] for s in r["sgbm"]], [s["epe"] for s in r["sgbm"]], "ks",
                label="StereoSGBM invalid mask (uniqueness 0..40)")
        ax.set_title(pname)
        ax.set_xlabel("fraction of pixels removed")
        ax.set_ylabel("EPE of the kept pixels (px)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    asset_dir.mkdir(parents=True, exist_ok=True)
    fig.savefig(asset_dir / "confidence.png", dpi=90)
    plt.close(fig)

    L = ["## Confidence\n"]
    L.append("Each stream's `confidence` output (and `scvd serve --min-confidence`) is the network's "
             "probability mass near its answer: a softmax over each quarter pixel's K=8 sparse "
             "candidates' costs (the logits the cost-volume cross-entropy trains), summed over the "
             f"candidates within {RADIUS_QUARTER_PX:g} quarter pixels of the answer, bilinear to full "
             "resolution (docs/model.md section 8; `training/scv/confidence.py`, "
             "`kernels/src/confidence.rs`). It costs no extra network pass.\n")
    L.append("Sparsification: remove the least confident pixels first and follow the EPE of those kept; "
             "the oracle removes the largest errors first; AUSE is the area between the two (lower is "
             "better; a random order is given for scale). StereoSGBM has no confidence, only an invalid "
             "mask: its points are the density and EPE of the pixels it keeps (no hole filling) at "
             "uniqueness ratios " + ", ".join(str(u) for u in SGBM_UNIQUENESS) + " (the other settings "
             "as above); next to each, the EPE of the same fraction of our most confident pixels. "
             "Input scale 1, 8 cold iterations, all pixels with ground truth.\n")
    L.append(f"**The radius** was chosen on {CHOOSING_PAIR} (validation; the other pairs choose nothing): "
             "of " + ", ".join(f"{r:g}" for r in RADII_TRIED) + " quarter pixels, the lowest sum of the "
             "shipped models' AUSE. Sums in this run: " +
             ", ".join(f"{r:g}: {choice[r]:.4f}" for r in RADII_TRIED) +
             f" -> {chosen:g} (the engine uses {RADIUS_QUARTER_PX:g}" +
             ("" if chosen == RADIUS_QUARTER_PX else "; this run would choose another: re-check") + ").\n")
    L.append("![sparsification](accuracy/confidence.png)\n")
    L.append("| pair | model | EPE | AUSE | AUSE of a random order | EPE kept at 50% / 80% density | oracle at 80% |")
    L.append("|---|---|---|---|---|---|---|")
    for pname, r in res.items():
        for n, mr in r["models"].items():
            br = mr["by_radius"][RADIUS_QUARTER_PX]
            k50 = kept_error_at_density(mr["err"], br["conf"], 0.5)
            k80 = kept_error_at_density(mr["err"], br["conf"], 0.8)
            o80 = kept_error_at_density(mr["err"], -mr["err"], 0.8)
            L.append(f"| {pname} | {n} | {mr['epe']:.3f} | {br['ause']:.3f} | {mr['random_ause']:.3f} | "
                     f"{k50:.3f} / {k80:.3f} | {o80:.3f} |")
    L.append("")
    names = list(models)
    L.append("Against StereoSGBM's invalid mask, at the density SGBM keeps (EPE of the kept pixels; "
             "bold: the lower):\n")
    L.append("| pair | SGBM uniqueness | density | SGBM kept EPE / bad-1 | " +
             " | ".join(f"{n} at that density" for n in names) + " |")
    L.append("|---|---|---|---|" + "---|" * len(names))
    wins = {n: 0 for n in names}
    total = 0
    for pname, r in res.items():
        for s in r["sgbm"]:
            ours = {n: kept_error_at_density(r["models"][n]["err"],
                                             r["models"][n]["by_radius"][RADIUS_QUARTER_PX]["conf"],
                                             s["density"]) for n in names}
            total += 1
            cells = []
            for n in names:
                better = ours[n] < s["epe"]
                wins[n] += better
                cells.append(f"**{ours[n]:.3f}**" if better else f"{ours[n]:.3f}")
            sg = f"{s['epe']:.3f} / {s['bad1']:.1f}%"
            if all(ours[n] >= s["epe"] for n in names):
                sg = f"**{s['epe']:.3f}** / {s['bad1']:.1f}%"
            L.append(f"| {pname} | {s['uniqueness']} | {100 * s['density']:.1f}% | {sg} | " + " | ".join(cells) + " |")
    L.append("")
    L.append("- " + "; ".join(f"`{n}` keeps a lower EPE than SGBM at SGBM's own density in {wins[n]} of "
                               f"{total} settings" for n in names) + ".\n")
    return L
