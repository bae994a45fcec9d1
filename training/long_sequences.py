#!/usr/bin/env python3
"""Warm start over long held-out sequences: error as a function of the frame index.

For every sequence kind of :func:`scv.scenes3d.render_long_sequence` (static, slow pan, fast pan,
static camera with moving objects, lighting changes), held-out seeds (>= 10,000,000), each model
runs every frame

* ``cold8``: cold with 8 iterations (the reference);
* ``warmK``: warm from the previous frame's state with K iterations, never reset (K = 1, 2, 3);
* ``warm3+kf``: the daemon's policy with ``scvd serve``'s defaults: warm 3, and a keyframe
  (warm and cold; the result the features support better kept) every 16 frames at first, the
  interval doubling up to 128 while the keyframe's mean |warm - cold| stays within 0.05 px and
  halving when it exceeds 0.1.

and writes ``docs/warm_start.md`` with the plot ``docs/accuracy/long_sequences.png``::

    VENV=$(.ci/venv.sh)
    $VENV/bin/python training/long_sequences.py --models models/fast.safetensors
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scv import data as sdata  # noqa: E402
from scv import scenes3d  # noqa: E402
from scv.export import load_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def epe(pred, gt):
    v = np.isfinite(gt)
    return float(np.abs(pred[v] - gt[v]).mean()) if v.any() else float("nan")


class Policy:
    """The daemon's keyframe policy (daemon/src/warm.rs) with its defaults."""

    def __init__(self, kmin=16, kmax=128, limit=0.1):
        self.kmin, self.kmax, self.limit = kmin, kmax, limit
        self.interval, self.warm_frames = kmin, 0

    def keyframe_due(self):
        return self.warm_frames + 1 >= self.interval

    def record(self, cold, drift=None):
        if drift is not None:
            if not drift <= self.limit:
                self.interval = max(self.interval // 2, self.kmin)
            elif drift <= 0.5 * self.limit:
                self.interval = min(self.interval * 2, self.kmax)
        self.warm_frames = 0 if cold else self.warm_frames + 1


def run(model, f, iters, state=None, features=False):
    kw = {} if state is None else {"init_disp": state[0], "init_hidden": state[1]}
    with torch.no_grad():
        o = model(torch.from_numpy(f["left"][None]), torch.from_numpy(f["right"][None]), iters=iters,
                  return_internals=features, **kw)
    out = o["disp_full"][-1][0].numpy(), (o["disp"], o["hidden"])
    if features:
        i = o["internals"]
        return out + ((i["features.left"][0].permute(1, 2, 0).numpy(), i["features.right"][0].permute(1, 2, 0).numpy()),)
    return out


def support(feats, disp):
    """The engine's ``Engine::support``: mean correlation of each quarter pixel's left feature
    with the right feature at its disparity (linear between columns), matches outside left out."""
    fl, fr = feats
    h, w, _ = fl.shape
    H, W = disp.shape
    ys, xs = np.mgrid[0:h, 0:w]
    d = disp[np.minimum(4 * ys, H - 1), np.minimum(4 * xs, W - 1)] / 4.0
    xr = xs - d
    ok = (xr >= 0) & (xr <= w - 1)
    x0 = np.clip(np.floor(xr).astype(int), 0, w - 1)
    x1 = np.minimum(x0 + 1, w - 1)
    a = xr - x0
    c0 = (fl * fr[ys, x0]).sum(-1)
    c1 = (fl * fr[ys, x1]).sum(-1)
    c = (1 - a) * c0 + a * c1
    return float(c[ok].mean()) if ok.any() else 0.0


def evaluate(model, frames, warm_ks=(1, 2, 3)):
    n = len(frames)
    res = {"cold8": np.zeros(n)} | {f"warm{k}": np.zeros(n) for k in warm_ks}
    res["warm3+kf"] = np.zeros(n)
    res["warm_vs_cold_px"] = {f"warm{k}": np.zeros(n) for k in warm_ks}
    states = {k: None for k in warm_ks}
    pol, kf_state, keyframes, its = Policy(), None, [], 0
    for i, f in enumerate(frames):
        cold, cold_state = run(model, f, 8)
        res["cold8"][i] = epe(cold, f["disp"])
        for k in warm_ks:
            if states[k] is None:
                d, states[k] = cold, cold_state
            else:
                d, states[k] = run(model, f, k, states[k])
            res[f"warm{k}"][i] = epe(d, f["disp"])
            res["warm_vs_cold_px"][f"warm{k}"][i] = float(np.abs(d - cold).mean())
        if kf_state is None:
            d, kf_state, its = cold, cold_state, its + 8
            pol.record(True)
        elif pol.keyframe_due():
            w, w_state, feats = run(model, f, 3, kf_state, features=True)
            drift = float(np.abs(w - cold).mean())
            keep_warm = support(feats, w) > support(feats, cold)
            d, kf_state = (w, w_state) if keep_warm else (cold, cold_state)
            its += 11
            pol.record(True, drift)
            keyframes.append((i, drift, bool(keep_warm)))
        else:
            d, kf_state = run(model, f, 3, kf_state)
            its += 3
            pol.record(False)
        res["warm3+kf"][i] = epe(d, f["disp"])
    res["keyframes"] = keyframes
    res["iterations_per_frame"] = {"cold8": 8.0, "warm3+kf": its / n}
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=[str(ROOT / "models/fast.safetensors")])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seeds", type=int, default=1, help="sequences per kind")
    ap.add_argument("--size", default="128x256")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "docs/warm_start.md"))
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    H, W = (int(v) for v in a.size.split("x"))
    t0 = time.time()
    models = {Path(p).stem: load_model(p)[0].eval() for p in a.models}
    results = {}
    for kind in scenes3d.SEQUENCE_KINDS:
        for s in range(a.seeds):
            seed = sdata.val_seed(50_000 + 100 * scenes3d.SEQUENCE_KINDS.index(kind) + s)
            frames = list(scenes3d.render_long_sequence(seed, kind, a.frames, H, W))
            for name, m in models.items():
                r = evaluate(m, frames)
                results.setdefault(name, {}).setdefault(kind, []).append(r)
                print(f"{name} {kind} seed {seed}: cold8 {r['cold8'].mean():.3f}, "
                      + ", ".join(f"{k} {r[k].mean():.3f}" for k in ("warm1", "warm2", "warm3", "warm3+kf"))
                      + f" ({time.time() - t0:.0f} s)", flush=True)
    write(a, results, H, W, time.time() - t0)


def write(a, results, H, W, seconds):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    outdir = ROOT / "docs/accuracy"
    outdir.mkdir(parents=True, exist_ok=True)
    modes = ("cold8", "warm1", "warm2", "warm3", "warm3+kf")
    lines = ["# Warm start over long sequences", "",
             f"Generated by `training/long_sequences.py` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} "
             f"({seconds:.0f} s, torch {torch.__version__}, {a.threads} thread(s)); every figure below is from that "
             "one run. Rerun it to refresh:", "", "```", "VENV=$(.ci/venv.sh)",
             f"$VENV/bin/python training/long_sequences.py --models {' '.join(a.models)} --frames {a.frames} --seeds {a.seeds}",
             "```", "",
             f"Held-out 3D sequences (`scv.scenes3d.render_long_sequence`, seeds >= 10,000,000, never trained on), "
             f"{a.frames} frames each at {H}x{W}, one camera model per sequence with fresh sensor noise on every frame. "
             "`warmK` runs K iterations from the previous frame's state on every frame after the first, with no reset; "
             "`warm3+kf` is `scvd serve`'s policy with its defaults (warm 3, keyframes from every 16 frames, "
             "adaptive up to 128, drift limit 0.1 px; a keyframe keeps the result the features support better). "
             "EPE in px over all pixels with ground truth.", ""]
    summary = {}
    for name, kinds in results.items():
        lines += [f"## `{name}`", "",
                  "| sequence | " + " | ".join(modes) + " | worst frame, warm3+kf vs cold8 | "
                  "mean \\|warm - cold\\| last 50 frames, warm1 / warm2 / warm3 (px) | keyframes | iterations per frame, warm3+kf |",
                  "|---|" + "---|" * (len(modes) + 4)]
        fig, axes = plt.subplots(1, len(kinds), figsize=(4 * len(kinds), 3.2), squeeze=False)
        for ax, (kind, runs) in zip(axes[0], kinds.items()):
            for r_i, r in enumerate(runs):
                means = {m: r[m].mean() for m in modes}
                rel = (r["warm3+kf"] - r["cold8"]) / np.maximum(r["cold8"], 1e-6)
                worst = int(np.argmax(rel))
                tail = " / ".join(f"{r['warm_vs_cold_px'][f'warm{k}'][-50:].mean():.3f}" for k in (1, 2, 3))
                lines.append(f"| {kind}{'' if len(runs) == 1 else f' #{r_i}'} | "
                             + " | ".join(f"{means[m]:.3f}" for m in modes)
                             + f" | {100 * rel[worst]:+.1f}% (frame {worst}) | {tail} | {len(r['keyframes'])} "
                             f"({sum(k[2] for k in r['keyframes'])} kept warm) | "
                             f"{r['iterations_per_frame']['warm3+kf']:.2f} |")
                summary.setdefault(name, {})[kind] = {m: float(means[m]) for m in modes}
                x = np.arange(len(r["cold8"]))
                for m, style in zip(modes, ("k-", "C0-", "C1-", "C2-", "C3--")):
                    ax.plot(x, r[m], style, lw=0.8, label=m if r_i == 0 else None)
            ax.set_title(f"{name}: {kind}")
            ax.set_xlabel("frame")
            ax.set_ylabel("EPE (px)")
        axes[0][0].legend(fontsize=7)
        fig.tight_layout()
        png = outdir / f"long_sequences_{name}.png"
        fig.savefig(png, dpi=90)
        plt.close(fig)
        lines += ["", f"![error vs frame index]({png.relative_to(ROOT / 'docs')})", ""]
    lines += ["Targets (issue: warm start that holds for hours): at every frame index the warm EPE within 5% of "
              "cold 8's on the same frame, and the warm stream at least 2x cheaper per frame than cold 8 on average, "
              "keyframes included (iterations: cold 8 = 8 per frame; a keyframe runs 3 + 8).", ""]
    Path(a.out).write_text("\n".join(lines) + "\n")
    (outdir / "long_sequences.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
