#!/usr/bin/env python3
"""Rust engine time per frame at every input scale (`scvd infer --input-scale S --repeat N`), the
network alone (`--refine-iters 0`; the sub-pixel refinement's cost is the `refine` bench's),
cold with the model's iterations and warm with `scvd serve`'s default 3 warm iterations; the
median over interleaved rounds, so that a noisy minute on a shared machine hits every cell.

    VENV=$(.ci/venv.sh)
    cargo build --release -p scv-daemon
    $VENV/bin/python benches/input_scales.py [--size 1242x375] [--threads 2] [--reps 7] \\
        [--json docs/accuracy/rust_times.json]

Prints one row per (model, scale) with both medians; with `--json` also writes them for
`training/eval.py`, which puts them beside each scale's accuracy in docs/accuracy.md.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

from torch_vs_rust import ROOT, rust_time, synthetic_pair, write_png

SCALES = ("1", "1.25", "1.5", "1.75", "2")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["fast", "accurate"])
    ap.add_argument("--scales", default=",".join(SCALES))
    ap.add_argument("--size", default="1242x375")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds over all cells (this VM's "
                    "neighbours make single runs noisy)")
    ap.add_argument("--warm-iters", type=int, default=3, help="scvd serve's default")
    ap.add_argument("--scvd", default=str(ROOT / "target/release/scvd"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    left, right = synthetic_pair(w, h, 12)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        lp, rp = Path(tmp) / "l.png", Path(tmp) / "r.png"
        write_png(lp, left)
        write_png(rp, right)
        print(f"{'model':<10} {'scale':>6} {'cold ms':>9} {'warm ms':>9}  ({args.size}, {args.threads} threads, "
              f"median of {args.rounds} interleaved rounds of {args.reps}-run medians; spread min..max)")
        cells = [(name, scale) for name in args.models for scale in args.scales.split(",")]
        samples = {c: ([], []) for c in cells}
        for _ in range(args.rounds):
            for name, scale in cells:
                model = ROOT / "models" / f"{name}.safetensors"
                extra = ["--input-scale", scale]
                cold, warm = samples[(name, scale)]
                cold.append(rust_time(args.scvd, model, lp, rp, args.threads, args.reps, None, 0, extra))
                warm.append(rust_time(args.scvd, model, lp, rp, args.threads, args.reps, None, args.warm_iters, extra))
        for (name, scale), (cold, warm) in samples.items():
            c, w_ = statistics.median(cold), statistics.median(warm)
            rows.append({"model": name, "scale": float(scale), "cold_ms": c, "warm_ms": w_,
                         "cold_rounds_ms": cold, "warm_rounds_ms": warm})
            print(f"{name:<10} {scale:>6} {c:9.1f} {w_:9.1f}  (cold {min(cold):.0f}..{max(cold):.0f}, "
                  f"warm {min(warm):.0f}..{max(warm):.0f})", flush=True)
    if args.json:
        args.json.write_text(json.dumps({
            "command": "benches/input_scales.py " + " ".join(
                f"--{k.replace('_', '-')} {v}" for k, v in (("size", args.size), ("threads", args.threads),
                                                          ("reps", args.reps), ("rounds", args.rounds),
                                                          ("warm_iters", args.warm_iters))),
            "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores",
            "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
