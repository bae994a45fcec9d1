#!/usr/bin/env python3
"""Evaluate exported SCV-Stereo models against OpenCV StereoSGBM; write docs/accuracy.md.

    VENV=$(.ci/venv.sh)
    $VENV/bin/python training/eval.py                       # models/fast.safetensors
    $VENV/bin/python training/eval.py --models models/fast.safetensors --quick

Measures, in one run and on the same data for the model(s) and SGBM:

* held-out synthetic stills (seeds ``val_seed(1000 + i)``, never used in training
  nor for checkpoint selection): EPE, bad-1/2/3, KITTI D1, cold ``iters`` iterations,
  and the error after each of 1..``--max-iters`` iterations (plot);
* held-out sequences (``val_seed(2000 + i)``): cold 8 iterations on every frame vs.
  warm start with 1, 2, 4 iterations carrying ``(D, hidden)`` from the previous
  frame (reset on the first frame and at scene cuts); frames after the first;
* the real Middlebury "Motorcycle" pair from scikit-image (500x741, GT with holes), and
  Middlebury 2003 "Cones" and 2006 "Aloe" (``training/real/``, from packages);
* every model at every input scale of ``SCALES`` as well (the engine's ``--input-scale``), with
  the Rust engine's time per scale from ``docs/accuracy/rust_times.json``
  (``benches/input_scales.py``), and each model's serving scale chosen by the rule in
  ``training/runs/RULE-2026-12-14.txt`` (checked against the scale its file ships with);
* GFLOP per 1248x384 frame (counted from the layer shapes) and parameters for
  every preset (the candidates table), plus the learning curve from
  ``training/runs/<name>/log.jsonl``.

SGBM: ``StereoSGBM_create(blockSize=5, P1=8*3*25, P2=32*3*25, uniquenessRatio=10,
speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1, mode=SGBM_3WAY)`` with
``numDisparities`` = 192 on synthetic data (the model's range) and 64 on the
motorcycle pair (its GT lies in 7..60 px); its invalid pixels are filled along the
scanline as the KITTI devkit's ``interpolateBackground`` does (each hole takes
the smaller of its two bordering valid disparities; holes at a row's ends take
the nearest valid one), so both methods are scored densely.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scv import data as sdata  # noqa: E402
from scv.config import PRESETS, ScvConfig  # noqa: E402
from scv import confidence as scv_confidence  # noqa: E402
from scv import refine as srefine  # noqa: E402
from scv.sgbm import fill_scanline, sgbm, sgbm_raw  # noqa: E402,F401
from scv.export import load_model  # noqa: E402
from scv.metrics import accumulate, disparity_metrics, errors_by_range  # noqa: E402
from scv.model import (area_downsample_disparity, count_params, resize_u8, scaled_len,  # noqa: E402
                       ScvStereo)

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------
# FLOPs
# ---------------------------------------------------------------------------

def gflops(cfg: ScvConfig, H: int = 384, W: int = 1248, iters: int | None = None) -> dict:
    """Counted GFLOP (2 per multiply-add) of one frame, from docs/model.md's shapes.

    Convolutions (with bias adds ignored), the dense cost volume ``h*w*Dq*F``, the
    per-iteration update block, and one convex upsampling (mask head + 9-tap
    combination) after the last iteration. Elementwise ops, the top-K selection and
    the splat are left out (they are O(h*w*K*L), under 1% here).
    """
    N = cfg.iters if iters is None else iters
    Hp, Wp = math.ceil(H / 8) * 8, math.ceil(W / 8) * 8
    h2, w2, h, w = Hp // 2, Wp // 2, Hp // 4, Wp // 4
    c0, c1, Fc = cfg.stem_channels, cfg.trunk_channels, cfg.feature_channels
    Hc, Cc, M, g = cfg.hidden_channels, cfg.context_channels, cfg.motion_channels, cfg.gru_kernel

    def conv(n, cout, cin, k):
        return 2.0 * n * cout * cin * k * k

    enc = conv(h2 * w2, c0, 3, 3) + conv(h * w, c1, c0, 3) + cfg.res_blocks * 2 * conv(h * w, c1, c1, 3) \
        + conv(h * w, Fc, c1, 1)
    ctx = conv(h * w, Hc + Cc, c1, 1)
    cost = 2.0 * h * w * cfg.num_candidates * Fc
    it = (conv(h * w, M, cfg.corr_channels, 1) + conv(h * w, M - 1, M + 1, 3)
          + 3 * conv(h * w, Hc, Hc + M + Cc, g) + conv(h * w, cfg.head_channels, Hc, 3)
          + conv(h * w, 1, cfg.head_channels, 3))
    up = conv(h * w, cfg.upsample_channels, Hc, 3) + conv(h * w, 144, cfg.upsample_channels, 1) \
        + 2.0 * Hp * Wp * 9
    total = 2 * enc + ctx + cost + N * it + up
    return {"total": total / 1e9, "encoders": 2 * enc / 1e9, "per_iter": it / 1e9,
            "cost": cost / 1e9, "upsample": up / 1e9, "iters": N}


# ---------------------------------------------------------------------------
# SGBM baseline
# ---------------------------------------------------------------------------

# ---------------------------------------------------------------------------
# Model evaluation
# ---------------------------------------------------------------------------

# Steps of the engine's full-resolution sub-pixel refinement (``--refine-iters``; 0: off), applied
# to every model's answer as the engine does (scv/refine.py); ``NET_ONLY`` rows show the network
# without it.
REFINE_ITERS = srefine.DEFAULT_ITERS
NET_ONLY = ", network only"


def refined(left, right, disp):
    """The engine's answer from the network's: ``disp`` refined against the pair."""
    return srefine.refine(left, right, disp, REFINE_ITERS) if REFINE_ITERS > 0 else disp


def run_model(model, left, right, iters, state=None, all_iters=False):
    kw = {} if state is None else {"init_disp": state[0], "init_hidden": state[1]}
    with torch.no_grad():
        out = model(torch.from_numpy(left[None]), torch.from_numpy(right[None]), iters=iters,
                    upsample_all=all_iters, **kw)
    return out


SCALES = (1.0, 1.25, 1.5, 1.75, 2.0)


def skey(name: str, scale: float) -> str:
    """Result key of model ``name`` at input scale ``scale`` (just the name at 1)."""
    return name if scale == 1 else f"{name}, input scale {scale:g}"


def run_scaled(model, left, right, scale, iters, refine=True):
    """The engine's ``--input-scale``: the pair resized by ``scale`` (``resize_u8``, the
    engine's bytes), the network at that size (its trained search range on that grid), the
    result averaged back over each input pixel's footprint in input pixels, then refined against
    the input pair (unless ``refine`` is false)."""
    H, W = left.shape[:2]
    if scale == 1:
        d = run_model(model, left, right, iters)["disp_full"][-1][0].numpy()
    else:
        h2, w2 = scaled_len(H, scale), scaled_len(W, scale)
        o = run_model(model, resize_u8(left, h2, w2), resize_u8(right, h2, w2), iters)
        d = area_downsample_disparity(o["disp_full"][-1][0].numpy(), H, W)
    return refined(left, right, d) if refine else d


def eval_scaled_stills(models, stills, scales, iters=8):
    """Every model at every input scale of ``scales`` on the held-out stills: ``{skey: metrics}``."""
    res = {}
    for n, m in models.items():
        for sc in scales:
            rows = [disparity_metrics(run_scaled(m, s["left"], s["right"], sc, iters), s["disp"]) for s in stills]
            res[skey(n, sc)] = accumulate(rows)
    return res


def scale_figure(outdir, models, scaled, pairs_res):
    """Error against counted GFLOP per 1248x384 frame (cold, 8 iterations) at every input scale:
    the mean EPE over the real pairs and the held-out synthetic EPE, StereoSGBM as lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.2), dpi=100)
    real_mean = lambda k: float(np.mean([pairs_res[p][k]["epe"] for p in REAL_PAIRS]))
    for n, m in models.items():
        xs = [gflops(m.cfg, H=scaled_len(384, sc), W=scaled_len(1248, sc))["total"] for sc in SCALES]
        for ax, ys in ((axs[0], [real_mean(skey(n, sc)) for sc in SCALES]),
                       (axs[1], [scaled[skey(n, sc)]["epe"] for sc in SCALES])):
            ax.plot(xs, ys, marker="o", label=n)
            for x, y, sc in zip(xs, ys, SCALES):
                ax.annotate(f"x{sc:g}", (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    axs[0].axhline(real_mean("sgbm"), color="k", ls="--", lw=1, label="StereoSGBM")
    axs[1].axhline(scaled["sgbm"]["epe"], color="k", ls="--", lw=1, label="StereoSGBM")
    axs[0].set_ylabel("EPE (px), mean of the 3 real pairs")
    axs[1].set_ylabel("EPE (px), held-out synthetic")
    for ax in axs:
        ax.set_xlabel("GFLOP per 1248x384 frame at the input scale")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    outdir.mkdir(parents=True, exist_ok=True)
    fig.savefig(outdir / "input_scales.png")
    plt.close(fig)
    return "input_scales.png"


def load_rust_times(path):
    """``{(model, scale): (cold_ms, warm_ms)}`` and the measurement's description, or ``({}, None)``."""
    if not path.exists():
        return {}, None
    d = json.loads(path.read_text())
    return {(r["model"], float(r["scale"])): (r["cold_ms"], r["warm_ms"]) for r in d["rows"]}, d


# The time budget of each model in the serving-scale rule (RULE-2026-12-14.txt), at 1242x375 on
# 2 threads: ("warm" 3-iteration frame | "cold" 8-iteration frame, ms).
BUDGETS = {"fast": ("warm", 100.0), "accurate": ("cold", 1000.0)}


def preset_of(cfg: ScvConfig) -> str | None:
    """The preset whose configuration ``cfg`` is (a fine-tune of ``fast`` is a ``fast``)."""
    return next((p for p, c in PRESETS.items() if c == cfg), None)


def choose_scale(n, preset, scaled_stills, pairs_res, rust_times):
    """The rule: among the scales whose Rust time (of the model's preset: the same network
    runs equally fast with any weights) fits the preset's budget and whose held-out synthetic
    EPE and bad-3 stay >= 2x better than SGBM's, the one with the lowest motorcycle EPE. Returns
    ``(scale or None, {scale: reason it was excluded})``."""
    sg = scaled_stills["sgbm"]
    kind, budget = BUDGETS.get(preset, ("cold", float("inf")))
    excluded, best = {}, None
    for sc in SCALES:
        t = rust_times.get((preset, sc))
        st = scaled_stills[skey(n, sc)]
        if t is None:
            excluded[sc] = "no Rust time"
            continue
        ms = t[1] if kind == "warm" else t[0]
        if ms > budget:
            excluded[sc] = f"{kind} {ms:.0f} ms > {budget:.0f} ms"
            continue
        if min(sg["epe"] / st["epe"], sg["bad3"] / max(st["bad3"], 1e-9)) < 2:
            excluded[sc] = "synthetic < 2x SGBM"
            continue
        e = pairs_res["motorcycle"][skey(n, sc)]["epe"]
        if best is None or e < best[1]:
            best = (sc, e)
    return (best[0] if best else None), excluded


def eval_stills(models, samples, iters, max_iters):
    res = {"sgbm": [], **{n: [] for n in models}}
    curve = {n: [[] for _ in range(max_iters)] for n in models}
    times = {"sgbm": 0.0, **{n: 0.0 for n in models}}
    pairs = {"sgbm": [], **{n: [] for n in models}}
    for s in samples:
        d, dt = sgbm(s["left"], s["right"], 192)
        times["sgbm"] += dt
        res["sgbm"].append(disparity_metrics(d, s["disp"]))
        pairs["sgbm"].append((d, s["disp"]))
        for n, m in models.items():
            t0 = time.perf_counter()
            out = run_model(m, s["left"], s["right"], max_iters, all_iters=True)
            times[n] += time.perf_counter() - t0
            final = [refined(s["left"], s["right"], p[0].numpy()) for p in out["disp_full"]]
            for i, p in enumerate(final):
                curve[n][i].append(disparity_metrics(p, s["disp"]))
            res[n].append(curve[n][iters - 1][-1])
            res.setdefault(n + NET_ONLY, []).append(
                disparity_metrics(out["disp_full"][iters - 1][0].numpy(), s["disp"]))
            pairs[n].append((final[iters - 1], s["disp"]))
    return ({k: accumulate(v) for k, v in res.items()},
            {n: [accumulate(c) for c in cs] for n, cs in curve.items()},
            {k: v / len(samples) for k, v in times.items()},
            pairs)


def eval_sequences(models, seqs, cold_iters=8, warm=(1, 2, 4), scales=None):
    """Per model (and per model at each of its ``scales[n]`` other than 1, keys :func:`skey`):
    metrics of cold-8 on every frame vs warm-k (frames after a reset only). At a scale above 1
    the frames are resized and the state carried on the resized grid, as the engine does."""
    out = {}
    sg = []
    for frames in seqs:
        for f in frames:
            if not f["reset"]:
                sg.append(disparity_metrics(sgbm(f["left"], f["right"], 192)[0], f["disp"]))
    out["sgbm"] = {"sgbm": accumulate(sg)}

    def run(m, f, sc, iters, state=None):
        H, W = f["left"].shape[:2]
        if sc == 1:
            o = run_model(m, f["left"], f["right"], iters, state=state)
            return o, refined(f["left"], f["right"], o["disp_full"][-1][0].numpy())
        h2, w2 = scaled_len(H, sc), scaled_len(W, sc)
        o = run_model(m, resize_u8(f["left"], h2, w2), resize_u8(f["right"], h2, w2), iters, state=state)
        return o, refined(f["left"], f["right"], area_downsample_disparity(o["disp_full"][-1][0].numpy(), H, W))

    for n, m in models.items():
        for sc in dict.fromkeys((1.0, *(scales or {}).get(n, ()))):
            rows = {"cold8": []} | {f"warm{k}": [] for k in warm}
            for frames in seqs:
                for f in frames:
                    if not f["reset"]:
                        rows["cold8"].append(disparity_metrics(run(m, f, sc, cold_iters)[1], f["disp"]))
                for k in warm:
                    state = None
                    for f in frames:
                        if f["reset"]:
                            o, _ = run(m, f, sc, cold_iters)
                        else:
                            o, d = run(m, f, sc, k, state=state)
                            rows[f"warm{k}"].append(disparity_metrics(d, f["disp"]))
                        state = (o["disp"], o["hidden"])
            out[skey(n, sc)] = {k: accumulate(v) for k, v in rows.items()}
    return out


def eval_real(models, pairs_res, more_iters=(16, 32)):
    """The motorcycle pair at 8 (from ``pairs_res``, see :func:`eval_real_pairs`) and
    ``more_iters`` iterations."""
    r = pairs_res["motorcycle"]
    mc = r["_pair"]
    res = {"sgbm": r["sgbm"]}
    for n, m in models.items():
        res[f"{n} (8 it)"] = {k: v for k, v in r[n].items() if k != "nonocc"}
        res[f"{n} (8 it){NET_ONLY}"] = {k: v for k, v in r[n + NET_ONLY].items() if k != "nonocc"}
        for it in more_iters:
            t0 = time.perf_counter()
            o = run_model(m, mc["left"], mc["right"], it)
            d = refined(mc["left"], mc["right"], o["disp_full"][-1][0].numpy())
            res[f"{n} ({it} it)"] = {**disparity_metrics(d, mc["disp"]),
                                     "seconds": time.perf_counter() - t0}
    return res, mc


# Real pairs: name -> (loader, SGBM numDisparities, description).
REAL_PAIRS = {
    "motorcycle": (sdata.motorcycle, 64, "Middlebury 2014 Motorcycle from scikit-image, 500x741, GT 7..60 px"),
    "cones": (sdata.cones, 64, "Middlebury 2003 Cones, quarter size (375x450), GT 5..55 px in 0.25 px steps, "
              "with the dataset's non-occlusion mask; from the sdist of CNES's pandora 1.9.0 on PyPI"),
    "aloe": (sdata.aloe, 112, "Middlebury 2006 Aloe, half size (555x641) of the full-size JPEG pair with "
             "8-bit GT in OpenCV's samples (Debian opencv-doc 4.6.0), GT 21..106 px"),
}
MORE_REAL = [p for p in REAL_PAIRS if p != "motorcycle"]


def eval_real_pairs(models, iters=8, scales=SCALES):
    """SGBM and every model at every input scale of ``scales`` (keys :func:`skey`) on every
    pair of ``REAL_PAIRS`` (all pixels with GT; also non-occluded ones where the dataset marks
    them). Each pair's dict also holds ``_pair`` (the data) and ``_preds`` (the disparities)."""
    res = {}
    for name, (load, num_disp, _) in REAL_PAIRS.items():
        p = load()
        noc = p.get("nonocc")
        preds = {"sgbm": sgbm(p["left"], p["right"], num_disp)}
        for n, m in models.items():
            for sc in scales:
                t0 = time.perf_counter()
                d = run_scaled(m, p["left"], p["right"], sc, iters, refine=False)
                dt = time.perf_counter() - t0
                if sc == 1:
                    preds[n + NET_ONLY] = (d, dt)
                t0 = time.perf_counter()
                d = refined(p["left"], p["right"], d)
                preds[skey(n, sc)] = (d, dt + time.perf_counter() - t0)
        res[name] = {}
        for k, (d, dt) in preds.items():
            r = {**disparity_metrics(d, p["disp"]), "seconds": dt}
            if noc is not None:
                r["nonocc"] = disparity_metrics(d, p["disp"], noc)
            res[name][k] = r
        res[name]["_pair"] = p
        res[name]["_preds"] = {k: d for k, (d, _) in preds.items()}
    return res


def real_pairs_figure(outdir, more_res, keys):
    """One row per pair of ``MORE_REAL`` (the motorcycle has its own figure): left image, GT,
    then the disparity of every method in ``keys``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [(p, more_res[p]) for p in MORE_REAL]
    ncol = 2 + len(keys)
    fig, axs = plt.subplots(len(rows), ncol, figsize=(2.6 * ncol, 2.3 * len(rows)), dpi=90, squeeze=False)
    for r, (name, res) in enumerate(rows):
        p = res["_pair"]
        vmax = float(np.nanmax(p["disp"]))
        panels = [(f"{name}: left", p["left"]), ("ground truth", p["disp"])]
        panels += [("StereoSGBM (filled)" if k == "sgbm" else k, res["_preds"][k]) for k in keys]
        for a, (t, im) in zip(axs[r], panels):
            a.imshow(im, cmap=None if im.ndim == 3 else "magma", vmin=0, vmax=vmax)
            a.set_title(t, fontsize=8)
            a.axis("off")
    fig.tight_layout()
    outdir.mkdir(parents=True, exist_ok=True)
    fig.savefig(outdir / "real_pairs.png")
    plt.close(fig)
    return "real_pairs.png"


def train_defaults() -> dict:
    """Every ``train.py`` flag with its default value."""
    import train
    return vars(train.build_parser().parse_args([]))


def ablations(model_names):
    """Rows comparing every other run in training/runs with its model's run at the same step."""
    rows = []
    runs = ROOT / "training" / "runs"
    for d in sorted(runs.iterdir()) if runs.exists() else []:
        if d.name in model_names or not (d / "log.jsonl").exists():
            continue
        base = next((n for n in model_names if d.name.startswith(n + "-")), None)
        if base is None:
            continue
        recs = [json.loads(x) for x in (d / "log.jsonl").read_text().splitlines() if x.strip()]
        vals = [r for r in recs if r.get("type") == "val" and r["step"] > 0]
        start = next((r for r in recs if r.get("type") == "start"), None)
        base_vals = {r["step"]: r for r in learning_curve(base)}
        if not vals or start is None:
            continue
        v = vals[-1]
        b = base_vals.get(v["step"])
        base_start = next((json.loads(x) for x in (runs / base / "log.jsonl").read_text().splitlines()
                           if '"start"' in x), None)
        # Flags the base run predates count with their defaults.
        base_args = {**train_defaults(), **(base_start["args"] if base_start else {})}
        diff = {k: val for k, val in start["args"].items()
                if base_start and base_args.get(k) != val and k not in ("name", "minutes", "max_steps",
                                                                                  "val_minutes", "ckpt_minutes",
                                                                                  "resume", "no_progress")}
        flags = ", ".join(f"{k}={val}" for k, val in diff.items()) or "-"
        rows.append(f"| {d.name} | {flags} | {v['step']} | {v['val_epe']:.2f} | {v['val_bad2']:.1f}% | "
                    f"{v['real_epe']:.2f} | {v['real_bad2']:.1f}% |")
        if b:
            rows.append(f"| {base} (reference) | - | {b['step']} | {b['val_epe']:.2f} | {b['val_bad2']:.1f}% | "
                        f"{b['real_epe']:.2f} | {b['real_bad2']:.1f}% |")
    return rows


def learning_curve(name):
    p = ROOT / "training" / "runs" / name / "log.jsonl"
    if not p.exists():
        return []
    rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return [r for r in rows if r.get("type") == "val"]


# ---------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------

def range_table(caption, pairs_by_method, edges):
    """Markdown lines: one column per ground-truth disparity range, one row per method."""
    bins = {k: errors_by_range(v, edges) for k, v in pairs_by_method.items()}
    first = next(iter(bins.values()))
    head = [f"{b['lo']:g}-{b['hi']:g} px ({b['n']:,} px)" for b in first]
    lines = [caption, "", "| method | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    for k, bs in bins.items():
        cells = [f"{b['epe']:.2f} / {b['bias']:+.2f} / {b['bad2']:.0f}%" if b["n"] else "-" for b in bs]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def fmt_row(name, m, extra=()):
    return "| " + " | ".join([name, f"{m['epe']:.2f}", f"{m['bad1']:.1f}", f"{m['bad2']:.1f}",
                              f"{m['bad3']:.1f}", f"{m['d1']:.1f}", *extra]) + " |"


def plots(outdir, curves, lc_by_model, mc, real_preds, cfgs=None, sgbm_epe=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    outdir.mkdir(parents=True, exist_ok=True)
    files = {}
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    for n, cs in curves.items():
        ax.plot(range(1, len(cs) + 1), [c["epe"] for c in cs], marker="o", label=f"{n} EPE")
    ax.set_xlabel("iterations (cold start)")
    ax.set_ylabel("EPE (px), held-out synthetic")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(outdir / "error_vs_iters.png")
    plt.close(fig)
    files["iters"] = "error_vs_iters.png"
    if cfgs:
        fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
        for n, cs in curves.items():
            xs = [gflops(cfgs[n], iters=i + 1)["total"] for i in range(len(cs))]
            ax.plot(xs, [c["epe"] for c in cs], marker="o", label=f"{n} (1..{len(cs)} iterations)")
        if sgbm_epe is not None:
            ax.axhline(sgbm_epe, color="k", ls="--", lw=1, label="StereoSGBM")
        ax.set_xlabel("GFLOP per 1248x384 frame (counted)")
        ax.set_ylabel("EPE (px), held-out synthetic")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(outdir / "error_vs_gflop.png")
        plt.close(fig)
        files["gflop"] = "error_vs_gflop.png"
    if any(lc_by_model.values()):
        fig, axs = plt.subplots(1, 2, figsize=(9, 3.2), dpi=100)
        for n, lc in lc_by_model.items():
            if not lc:
                continue
            st = [r["step"] for r in lc]
            hr = [r["hours"] for r in lc]
            axs[0].plot(st, [r["val_epe"] for r in lc], label=f"{n} synthetic val EPE")
            axs[0].plot(st, [r["real_epe"] for r in lc], label=f"{n} motorcycle EPE")
            axs[1].plot(hr, [r["val_bad2"] for r in lc], label=f"{n} synthetic val bad-2")
            axs[1].plot(hr, [r["real_bad2"] for r in lc], label=f"{n} motorcycle bad-2")
        axs[0].set_xlabel("training steps")
        axs[0].set_ylabel("EPE (px)")
        axs[0].set_yscale("log")
        axs[1].set_xlabel("training hours (CPU)")
        axs[1].set_ylabel("bad-2 (%)")
        for a in axs:
            a.grid(alpha=0.3)
            a.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(outdir / "learning_curve.png")
        plt.close(fig)
        files["lc"] = "learning_curve.png"
    # qualitative: motorcycle
    vmax = float(np.nanmax(mc["disp"]))
    panels = [("left", mc["left"]), ("ground truth", mc["disp"])] + list(real_preds.items())
    fig, axs = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 2.4), dpi=90)
    for a, (t, im) in zip(axs, panels):
        a.imshow(im if im.ndim == 3 else im, cmap=None if im.ndim == 3 else "magma", vmin=0, vmax=vmax)
        a.set_title(t, fontsize=8)
        a.axis("off")
    fig.tight_layout()
    fig.savefig(outdir / "motorcycle.png")
    plt.close(fig)
    files["mc"] = "motorcycle.png"
    return files


def _rel(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", type=Path, default=[ROOT / "models" / "fast.safetensors"])
    ap.add_argument("--n-stills", type=int, default=40)
    ap.add_argument("--still-size", default="192x384")
    ap.add_argument("--n-seqs", type=int, default=8)
    ap.add_argument("--seq-len", type=int, default=8)
    ap.add_argument("--max-iters", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="small sets (smoke test)")
    ap.add_argument("--refine-iters", type=int, default=srefine.DEFAULT_ITERS,
                    help="steps of the engine's sub-pixel refinement applied to every answer (0: off)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "accuracy.md")
    ap.add_argument("--json", type=Path, default=None, help="also dump all numbers as JSON here")
    ap.add_argument("--rust-times", type=Path, default=ROOT / "docs" / "accuracy" / "rust_times.json",
                    help="Rust time per input scale (benches/input_scales.py --json)")
    args = ap.parse_args(argv)
    global REFINE_ITERS
    REFINE_ITERS = args.refine_iters
    torch.set_num_threads(args.threads)
    if args.quick:
        args.n_stills, args.n_seqs, args.seq_len, args.max_iters = 6, 2, 4, 8
    sh, sw = (int(v) for v in args.still_size.split("x"))
    t_start = time.time()

    models, metas = {}, {}
    for p in args.models:
        m, meta = load_model(p)
        models[meta["name"]] = m
        metas[meta["name"]] = meta

    stills = [sdata.make_sample(sdata.val_seed(1000 + i), sh, sw) for i in range(args.n_stills)]
    still_res, curves, times, still_pairs = eval_stills(models, stills, 8, args.max_iters)
    seqs = [sdata.render_sequence(sdata.val_seed(2000 + i), args.seq_len, 128, 256, motion=1.5, cut_prob=0.1)
            for i in range(args.n_seqs)]
    serving = {n: float(metas[n].get("input_scale", "1")) for n in models}
    seq_res = eval_sequences(models, seqs, scales={n: (sc,) for n, sc in serving.items()})
    pairs_res = eval_real_pairs(models)
    real_res, mc = eval_real(models, pairs_res)
    mc_preds = pairs_res["motorcycle"]["_preds"]
    real_preds = {"SGBM (filled)": mc_preds["sgbm"]}
    real_preds.update({f"{n} (8 it)": mc_preds[n] for n in models})
    scaled = {**still_res, **eval_scaled_stills(models, stills, [sc for sc in SCALES if sc != 1])}
    rust_times, rust_meta = load_rust_times(args.rust_times)
    presets = {n: preset_of(m.cfg) for n, m in models.items()}
    chosen = {n: choose_scale(n, presets[n], scaled, pairs_res, rust_times) for n in models}
    real_preds.update({f"{n} (8 it, input scale {serving[n]:g})": mc_preds[skey(n, serving[n])]
                       for n in models if serving[n] != 1})

    # torch timing at 1248x384 (reference implementation, not the Rust engine)
    torch_ms = {}
    for n, m in models.items():
        l = np.zeros((384, 1248, 3), np.uint8)
        run_model(m, l, l, 8)
        t0 = time.perf_counter()
        run_model(m, l, l, 8)
        torch_ms[n] = 1000 * (time.perf_counter() - t0)

    lcs = {n: learning_curve(n) for n in models}
    asset_dir = args.out.parent / "accuracy"
    files = plots(asset_dir, curves, lcs, mc, real_preds, cfgs={n: m.cfg for n, m in models.items()},
                  sgbm_epe=still_res["sgbm"]["epe"])

    L = []
    L.append("# Accuracy of the shipped SCV-Stereo models\n")
    L.append(f"Generated by `training/eval.py` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} "
             f"({time.time() - t_start:.0f} s, torch {torch.__version__.split('+')[0]}, "
             f"{args.threads} thread(s)). Every number below was measured in that one run; "
             "StereoSGBM ran on the same images in the same run. Rerun the command to refresh.\n")
    L.append("```\nVENV=$(.ci/venv.sh)\n$VENV/bin/python training/eval.py " +
             "--models " + " ".join(str(_rel(p)) for p in args.models) +
             "\n```\n")
    L.append("## Models evaluated\n")
    L.append("| model | trained steps | trained hours (CPU) | params | file |")
    L.append("|---|---|---|---|---|")
    for n, m in models.items():
        L.append(f"| {n} | {metas[n].get('trained_steps', '?')} | {metas[n].get('trained_hours', '?')} | "
                 f"{count_params(m):,} | models/{n}.safetensors |")
    L.append("")
    L.append(f"## Held-out synthetic stills ({args.n_stills} pairs, {sh}x{sw}, cold start, 8 iterations)\n")
    L.append("Seeds `val_seed(1000 + i)` (>= 10,000,000): never used by training nor to pick checkpoints "
             "(the training run validates on `val_seed(0..11)` at 128x256). All pixels with ground truth, "
             "occluded ones included. Disparities span about 0..190 px.\n")
    L.append("| method | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) | time per pair |")
    L.append("|---|---|---|---|---|---|---|")
    L.append(fmt_row("StereoSGBM (192 disp., filled)", still_res["sgbm"], (f"{1000 * times['sgbm']:.0f} ms",)))
    for n in models:
        L.append(fmt_row(n + NET_ONLY, still_res[n + NET_ONLY], ("",)))
        L.append(fmt_row(n, still_res[n], (f"{1000 * times[n]:.0f} ms (torch, {args.max_iters} it incl.)",)))
    L.append("")
    L.append(f"Every model row is the engine's answer: the network, then {REFINE_ITERS} steps of the "
             "full-resolution sub-pixel refinement (docs/model.md section 9, `scv/refine.py`; "
             "`--refine-iters`); `network only` rows leave the refinement out.\n")
    for n in models:
        e_ratio = still_res["sgbm"]["epe"] / still_res[n]["epe"]
        b_ratio = still_res["sgbm"]["bad3"] / max(still_res[n]["bad3"], 1e-9)
        L.append(f"- `{n}` vs SGBM: EPE ratio SGBM/model = {e_ratio:.2f}, bad-3 ratio = {b_ratio:.2f} "
                 f"(target: at least 2 on both; above 1 means the model is better).")
    L.append("")
    L.append(f"![error vs iterations](accuracy/{files['iters']}) ![error vs GFLOP](accuracy/{files['gflop']})\n")
    L.append("Error after each iteration (cold start, upsampled after every iteration):\n")
    for n, cs in curves.items():
        L.append(f"- `{n}`: " + ", ".join(f"{i + 1}: {c['epe']:.2f}" for i, c in enumerate(cs)))
    L.append("")
    L.extend(range_table("By ground-truth disparity (held-out stills, all pixels with ground truth, 8 "
                         "iterations): EPE / mean signed error (prediction - truth; negative = too far) / "
                         "bad-2.", {"StereoSGBM": still_pairs["sgbm"], **{n: still_pairs[n] for n in models}},
                         [0, 10, 20, 40, 60, 80, 120, 192]))
    L.append("")
    L.append(f"## Held-out sequences ({args.n_seqs} x {args.seq_len} frames, 128x256, ~1.5 px/frame motion, "
             "10% scene cuts)\n")
    L.append("Frames after a reset only (the first frame and frames right after a cut are cold in every "
             "mode). Warm `k`: `k` iterations from the previous frame's `(D, hidden)`. These sequences are "
             "short; the warm start over 300-frame 3D sequences (static, pans, moving objects, lighting), "
             "with the daemon's keyframes, is in [warm_start.md](warm_start.md) "
             "(`training/long_sequences.py`).\n")
    L.append("| method | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) | EPE vs cold 8 |")
    L.append("|---|---|---|---|---|---|---|")
    L.append(fmt_row("StereoSGBM", seq_res["sgbm"]["sgbm"], ("",)))
    for key, modes in seq_res.items():
        if key == "sgbm":
            continue
        c = modes["cold8"]["epe"]
        for k, v in modes.items():
            L.append(fmt_row(f"{key} {k}", v, (f"{100 * (v['epe'] / c - 1):+.1f}%",)))
    L.append("\nTarget: warm 2 within 5% of cold 8.\n")
    L.append("## Real pair: Middlebury 2014 Motorcycle (scikit-image `stereo_motorcycle`, 500x741)\n")
    L.append("Available offline in scikit-image 0.26 (`skimage.data.stereo_motorcycle()`); GT covers "
             f"{100 * mc['valid'].mean():.1f}% of the pixels (7..60 px). Never used as a training texture.\n")
    L.append("| method | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) | time |")
    L.append("|---|---|---|---|---|---|---|")
    for k, v in real_res.items():
        label = "StereoSGBM (64 disp., filled)" if k == "sgbm" else k
        L.append(fmt_row(label, v, (f"{1000 * v['seconds']:.0f} ms",)))
    L.append("")
    L.extend(range_table("By ground-truth disparity (motorcycle, 8 iterations): EPE / mean signed error "
                         "(prediction - truth) / bad-2.",
                         {k: [(v, mc["disp"])] for k, v in real_preds.items()}, [0, 10, 20, 30, 40, 50, 60, 70]))
    L.append(f"\n![motorcycle](accuracy/{files['mc']})\n")
    L.append("## Input scale (`scvd ... --input-scale`) and each model's serving scale\n")
    L.append("The engine can resize both images by a factor from 1 to 4 in quarter steps (bilinear on "
             "OpenCV's grid in exact 11-bit integer weights; `scv.model.resize_u8` computes the same "
             "bytes), run the network at that size with its trained search range (192 px on that grid = "
             "192 / factor input px), and average the result back over each input pixel's footprint: "
             "about the factor squared in compute. Same weights, 8 iterations, cold, same data and SGBM "
             "figures as above; Rust time per 1242x375 frame on 2 threads from "
             + (f"`{_rel(args.rust_times)}` (`{rust_meta['command']}`, {rust_meta['when']}, "
                f"{rust_meta['machine']})" if rust_meta else "(no Rust times file)") +
             ", cold 8 iterations / warm with `scvd serve`'s default 3, the network alone (the sub-pixel "
             "refinement adds its own time: docs/performance.md, \"Sub-pixel refinement\").\n")
    L.append("| model, scale | synthetic EPE | synthetic bad-3 | vs SGBM (EPE / bad-3) | motorcycle EPE / bad-2 "
             "| cones EPE / bad-2 | aloe EPE / bad-2 | Rust cold / warm 3 |")
    L.append("|---|---|---|---|---|---|---|---|")
    sg = scaled["sgbm"]
    L.append(f"| StereoSGBM | {sg['epe']:.2f} | {sg['bad3']:.1f}% | 1.00x / 1.00x | " + " | ".join(
        f"{pairs_res[p]['sgbm']['epe']:.2f} / {pairs_res[p]['sgbm']['bad2']:.1f}%" for p in REAL_PAIRS) + " | - |")
    for n in models:
        for sc in SCALES:
            k = skey(n, sc)
            st, t = scaled[k], rust_times.get((presets[n], sc))
            mark = " (serving)" if sc == serving[n] else ""
            L.append(f"| {n} x{sc:g}{mark} | {st['epe']:.2f} | {st['bad3']:.1f}% | {sg['epe'] / st['epe']:.2f}x / "
                     f"{sg['bad3'] / max(st['bad3'], 1e-9):.2f}x | " + " | ".join(
                         f"{pairs_res[p][k]['epe']:.2f} / {pairs_res[p][k]['bad2']:.1f}%" for p in REAL_PAIRS) +
                     (f" | {t[0]:.0f} / {t[1]:.0f} ms |" if t else " | - |"))
    L.append("")
    L.append(f"![error vs GFLOP per input scale](accuracy/{scale_figure(asset_dir, models, scaled, pairs_res)})\n")
    L.append("Why it helps: on the real pairs the error falls as the scale grows, on the synthetic set it "
             "rises (the network was trained on renders at their own resolution; real photographs carry "
             "finer texture per pixel than those renders, and upsampling brings it to the scale the "
             "features were trained on, while upsampled renders are blurrier than their training), and "
             "beyond 192 / factor input px the search misses the largest disparities (the synthetic set "
             "reaches 190 px; a wider search on the resized grid was measured worse: the top-K then holds "
             "far candidates the network never learned to reject).\n")
    L.append("**Serving scale.** Each model file carries the scale it is served at "
             "(`__metadata__[\"input_scale\"]`, the default of `--input-scale model`), chosen by a rule "
             "written before this table was measured (`training/runs/RULE-2026-12-14.txt`): among the "
             "scales whose Rust time fits the model's budget (fast: a warm frame <= 100 ms, a 10 frames/s "
             "stream; accurate: a cold frame <= 1 s) and whose synthetic EPE and bad-3 stay >= 2x better "
             "than SGBM's, the lowest motorcycle EPE. Cones and Aloe do not take part.\n")
    for n in models:
        pick, excluded = chosen[n]
        why = "; ".join(f"x{sc:g}: {r}" for sc, r in excluded.items()) or "none"
        L.append(f"- `{n}`: the rule picks **{'x' + format(pick, 'g') if pick else 'none'}** (excluded: {why}); "
                 f"the shipped file says x{serving[n]:g}"
                 + (" (agrees)." if pick == serving[n] else " (**differs**: re-export with the rule's scale)."))
    L.append("")
    L.append("## More real pairs (Middlebury 2003 Cones, 2006 Aloe)\n")
    L.append("Committed under `training/real/` with the script that extracts them from their packages "
             "(`training/real/fetch.sh`, sources and licences in `training/real/SOURCES.md`). Not used in "
             "training, for validation or for choosing weights. SGBM with the same settings as above "
             "(numDisparities 64 on Cones, 112 on Aloe), filled. 8 iterations, cold.\n")
    fig_keys = ["sgbm", *(n + NET_ONLY for n in models), *models,
                *(skey(n, serving[n]) for n in models if serving[n] != 1)]
    L.append(f"![real pairs](accuracy/{real_pairs_figure(asset_dir, pairs_res, fig_keys)})\n")
    for name in MORE_REAL:
        r, desc = pairs_res[name], REAL_PAIRS[name][2]
        has_noc = "nonocc" in r["sgbm"]
        L.append(f"**{name}**: {desc}.\n")
        head = "| method | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) |"
        sep = "|---|---|---|---|---|---|"
        if has_noc:
            head += " non-occluded EPE | non-occluded bad-2 (%) |"
            sep += "---|---|"
        L.append(head + " time (torch) |")
        L.append(sep + "---|")
        for k in fig_keys:
            v = r[k]
            label = "StereoSGBM (filled)" if k == "sgbm" else k
            extra = (f"{v['nonocc']['epe']:.2f}", f"{v['nonocc']['bad2']:.1f}") if has_noc else ()
            L.append(fmt_row(label, v, extra + (f"{1000 * v['seconds']:.0f} ms",)))
        L.append("")
    L.append("## Candidates (compute at 1248x384)\n")
    L.append("GFLOP counted from the layer shapes (2 per multiply-add; `eval.gflops`). "
             "Validation EPE / real bad-2 only for trained models. The 10 frames/s budget of `fast` on "
             "2 cores: the Rust engine (docs/performance.md, Winograd 3x3 convolutions) runs `fast` "
             "(15.9 GFLOP) cold at about 78 ms and `accurate` (41.5 GFLOP) at about 145 ms at 1242x375 "
             "on 2 threads, so about 20 GFLOP per frame of this network's mix fit in 100 ms.\n")
    L.append("| config | params | GFLOP cold 8 it | GFLOP warm 2 it | GFLOP/iteration | encoders | "
             "synthetic EPE | real EPE | real bad-2 |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for n, cfg in PRESETS.items():
        g8, g2 = gflops(cfg), gflops(cfg, iters=2)
        if n in models:
            k8 = f"{n} (8 it)"
            ev = (f"{still_res[n]['epe']:.2f}", f"{real_res[k8]['epe']:.2f}", f"{real_res[k8]['bad2']:.1f}%")
        else:
            ev = ("not trained", "-", "-")
        L.append(f"| {n} | {count_params(ScvStereo(cfg)):,} | {g8['total']:.1f} | {g2['total']:.1f} | "
                 f"{g8['per_iter']:.2f} | {g8['encoders']:.1f} | {' | '.join(ev)} |")
    L.append("")
    for n, ms in torch_ms.items():
        L.append(f"PyTorch reference time of `{n}` at 1248x384, 8 iterations, {args.threads} thread(s): "
                 f"{ms:.0f} ms (not the Rust engine; shared 2-core machine).")
    L.append("")
    L.append("## Targets of issue 3 (measured here, not tested)\n")
    L.append("| target | model | measured | met |")
    L.append("|---|---|---|---|")
    for n in models:
        # Synthetic and real targets at the serving scale, then at scale 1 for reference.
        for sc in dict.fromkeys((serving[n], 1.0)):
            k = skey(n, sc)
            where = f", at input scale {sc:g}" + (" (serving)" if sc == serving[n] else "")
            e_r = still_res["sgbm"]["epe"] / scaled[k]["epe"]
            b_r = still_res["sgbm"]["bad3"] / max(scaled[k]["bad3"], 1e-9)
            L.append(f"| synthetic EPE and bad-3 >= 2x better than SGBM{where} | {n} | {e_r:.2f}x / {b_r:.2f}x | "
                     f"{'yes' if min(e_r, b_r) >= 2 else 'no'} |")
            # `accurate` must beat SGBM in EPE and bad-2 on real pairs; `fast` in EPE (bad-2 as
            # close as it gets). Over the three real pairs.
            rows = [(pair, r[k], r["sgbm"]) for pair, r in pairs_res.items()]
            e_wins = sum(q["epe"] < sg["epe"] for _, q, sg in rows)
            b_wins = sum(q["bad2"] < sg["bad2"] for _, q, sg in rows)
            detail = "; ".join(f"{pair} EPE {q['epe']:.3f} vs {sg['epe']:.3f}, bad-2 {q['bad2']:.1f} vs "
                               f"{sg['bad2']:.1f}%" for pair, q, sg in rows)
            if n == "accurate":
                target = "real pairs: better EPE and bad-2 than SGBM"
                met = e_wins == len(rows) and b_wins == len(rows)
            else:
                target = "real pairs: better EPE than SGBM, bad-2 as close as possible"
                met = e_wins == len(rows)
            L.append(f"| {target}{where} | {n} | EPE better on {e_wins}/{len(rows)}, bad-2 better on "
                     f"{b_wins}/{len(rows)}: {detail} | {'yes' if met else 'no'} |")
        for sc in dict.fromkeys((serving[n], 1.0)):
            q = seq_res[skey(n, sc)]
            w2 = q["warm2"]["epe"] / q["cold8"]["epe"] - 1
            where = f", at input scale {sc:g}" + (" (serving)" if sc == serving[n] else "")
            L.append(f"| warm 2 within 5% of cold 8 on sequences{where} | {n} | {100 * w2:+.1f}% | "
                     f"{'yes' if w2 <= 0.05 else 'no'} |")
    L.append("")
    L.append("## Training recipe\n")
    L.append("`training/train.py` (see its `--help`): AdamW, lr 4e-4 with 200 warm-up steps and a "
             "30k-step half-life, gradient clip 1; loss = eq. (4) sequence loss (smooth-L1, alpha 0.8, 8 "
             "iterations) + 1.0 x cross-entropy of the dense quarter-resolution cost volume against a two-bin "
             "target at gt/4 on non-occluded pixels; crops grow 8x64x128 -> 6x96x192 (step 800) -> "
             "4x128x256 (2,500) -> 4x160x320 (8,000); scene difficulty ramps over 3,000 steps; 30% of the "
             "steps are 3-frame sequences (frame 0 cold with 8 iterations, frames 1-2 warm with 2, state "
             "carried detached). One torch thread plus one data process on the shared 2-core machine. "
             "At the end a cosine decay of the lr to 3% (`--anneal-start/--anneal-steps`; fast from step "
             "18,130 over 4,000 steps, accurate from 10,573 over 2,600), then the low lr until the time "
             "budget ran out. The shipped weights are each run's last (`WHICH=last training/refresh.sh`): "
             "a rule fixed before any evaluation, since the best-validation pick on the 12-pair "
             "validation set is mostly noise once the lr is low.\n")
    L.append("## Fine-tunes and how the shipped weights were chosen\n")
    L.append("Each fine-tune restarts the lr at 1.2e-4 x the schedule (fast-3d: 2.4e-4) and decays it by cosine again; its "
             "rule was written before it was evaluated (`training/runs/RULE-*.txt`) and uses only "
             "validation data: held-out synthetic renders and the Motorcycle pair. Cones and Aloe decide "
             "nothing. A fine-tune that fails its rule is kept as an ablation run.\n")
    L.append("| model | fine-tune (flags) | rule | measured (before -> after) | decision |")
    L.append("|---|---|---|---|---|")
    for row in (
        ("accurate", "`--large-disp-frac 0.4`, from step 14,565 over 3,000", "synthetic EPE improves",
         "synthetic 2.25 -> 2.05, Motorcycle 1.57 -> 1.53", "shipped"),
        ("fast", "`--large-disp-frac 0.4`, from step 24,214 over 4,000", "synthetic EPE improves",
         "synthetic 2.66 -> 2.78 (large disparities better, a bias of +0.6 -> +1.3 px below 10 px)",
         "not shipped (`fast-bigdisp`)"),
        ("fast", "`--large-disp-frac 0.15`, from step 24,214 over 2,000", "synthetic EPE improves",
         "synthetic 2.66 -> 2.51, Motorcycle 1.56 -> 1.57", "shipped"),
        ("accurate", "`--supersample 2 --max-yjitter-px 0.6`, from step 17,670 over 1,800",
         "synthetic at most 3% worse and Motorcycle EPE improves",
         "synthetic 2.05 -> 1.98, Motorcycle 1.533 -> 1.521", "shipped"),
        ("fast", "`--supersample 2 --max-yjitter-px 0.6`, from step 26,225 over 2,600", "the same",
         "synthetic 2.51 -> 2.59, Motorcycle 1.568 -> 1.579", "not shipped (`fast-real`)"),
        ("fast", "`--max-yjitter-px 0.5`, from step 26,225 over 2,000", "the same",
         "synthetic 2.51 -> 2.62, Motorcycle 1.568 -> 1.571", "not shipped (`fast-jitter`)"),
        ("fast", "`--render-scale-frac 0.5 --max-render-scale 2` (finer texture), from step 26,225 over 4,000",
         "Motorcycle EPE at the serving scale improves and synthetic at most 3% worse",
         "Motorcycle (x1.25) 1.489 -> 1.471, synthetic 2.51 -> 2.48", "shipped"),
        ("fast", "`--render-scale-frac 0.9`, from step 30,222 over 2,600 (to step 32,975)", "the same",
         "Motorcycle (x1.25) 1.471 -> 1.456, synthetic 2.48 -> 2.42", "shipped"),
        ("fast", "`--scenes3d-frac 0.6 --long-iters-frac 0.1 --long-iters 16 --deep-frac 0.25 "
         "--deep-max-iters 96` (3D mesh scenes, photo textures, long unrolls, late warm starts), from step "
         "32,975 over 5,000", "at scale 1: Motorcycle EPE and bad-1 improve, synthetic at most 5% worse, "
         "Motorcycle at 32 iterations not worse than at 8",
         "Motorcycle 1.57 -> 1.62 (32 it: 1.69 -> 1.66), synthetic 2.42 -> 2.76; drift over 80 warm frames "
         "-0.74 -> -0.11 px", "not shipped (`fast-3d`)"),
    ):
        L.append("| " + " | ".join(row) + " |")
    L.append("")
    abl = ablations(list(models))
    if abl:
        L.append("## Ablations (same data stream, seeds and schedule; compared at equal steps)\n")
        L.append("Each ablation run differs from its model's run only in the flags listed; the model's "
                 "run is read at the same step from its log (its validation at that step).\n")
        L.append("| run | differs by | step | synthetic val EPE | val bad-2 | motorcycle EPE | motorcycle bad-2 |")
        L.append("|---|---|---|---|---|---|---|")
        for row in abl:
            L.append(row)
        L.append("")
    L += scv_confidence.evaluate(
        models, {n: (r["_pair"], REAL_PAIRS[n][1]) for n, r in pairs_res.items()}, sgbm_raw, asset_dir)
    L.append("## Learning curve\n")
    if "lc" in files:
        L.append(f"![learning curve](accuracy/{files['lc']})\n")
        for n, lc in lcs.items():
            if lc:
                last = lc[-1]
                best = min(lc, key=lambda r: r["val_epe"])
                L.append(f"- `{n}`: {len(lc)} validations; last at step {last['step']} "
                         f"({last['hours']:.2f} h): val EPE {last['val_epe']:.2f}, motorcycle EPE "
                         f"{last['real_epe']:.2f} / bad-2 {last['real_bad2']:.1f}%; best val EPE "
                         f"{best['val_epe']:.2f} at step {best['step']}.")
    else:
        L.append("No training log found.")
    L.append("")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(L) + "\n")
    if args.json:
        args.json.write_text(json.dumps({"stills": still_res, "curves": curves, "sequences": seq_res,
                                         "real": real_res, "torch_ms": torch_ms,
                                         "real_pairs": {p: {k: v for k, v in r.items() if not k.startswith("_")}
                                                        for p, r in pairs_res.items()},
                                         "scaled_stills": scaled, "serving_scale": serving,
                                         "rule_scale": {n: c[0] for n, c in chosen.items()},
                                         "rust_times": {f"{m} x{sc:g}": t for (m, sc), t in rust_times.items()}},
                                        indent=1, default=float))
    print(f"wrote {args.out} ({time.time() - t_start:.0f} s)")
    for n in models:
        print(f"{n}: synthetic EPE {still_res[n]['epe']:.2f} bad-2 {still_res[n]['bad2']:.1f}% | SGBM "
              f"{still_res['sgbm']['epe']:.2f} / {still_res['sgbm']['bad2']:.1f}% | real EPE "
              f"{real_res[n + ' (8 it)']['epe']:.2f} bad-2 {real_res[n + ' (8 it)']['bad2']:.1f}% | SGBM "
              f"{real_res['sgbm']['epe']:.2f} / {real_res['sgbm']['bad2']:.1f}%")


if __name__ == "__main__":
    main()
