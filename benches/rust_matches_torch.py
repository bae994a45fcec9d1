#!/usr/bin/env python3
"""The Rust engine and the PyTorch reference on the real pairs at each model's serving input
scale: both EPEs and how far the two disparity maps are apart.

    VENV=$(.ci/venv.sh)
    cargo build --release -p scv-daemon
    $VENV/bin/python benches/rust_matches_torch.py
"""
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "training"))
sys.path.insert(0, str(ROOT / "benches"))
import numpy as np, torch
import eval as ev
from scv import data as sdata
from scv.export import load_model
from scv.metrics import disparity_metrics
from torch_vs_rust import write_png

torch.set_num_threads(2)
tmp = Path(tempfile.mkdtemp())
for name in ("fast", "accurate"):
    m, meta = load_model(ROOT / "models" / f"{name}.safetensors")
    sc = float(meta.get("input_scale", "1"))
    for pair in ev.REAL_PAIRS:
        p = ev.REAL_PAIRS[pair][0]()
        write_png(tmp / "l.png", p["left"])
        write_png(tmp / "r.png", p["right"])
        # scvd's default --input-scale is the model file's, the same `sc`.
        subprocess.run([str(ROOT / "target/release/scvd"), "infer", "--left", str(tmp / "l.png"), "--right",
                        str(tmp / "r.png"), "--model", name, "--threads", "2", "-o", str(tmp / "d.npy")],
                       check=True, capture_output=True)
        dr = np.load(tmp / "d.npy")
        dp = ev.run_scaled(m, p["left"], p["right"], sc, 8)
        er, ep = disparity_metrics(dr, p["disp"]), disparity_metrics(dp, p["disp"])
        diff = np.abs(dr - dp)
        print(f"{name} x{sc} {pair}: Rust EPE {er['epe']:.4f} bad-2 {er['bad2']:.2f} | PyTorch EPE {ep['epe']:.4f} bad-2 {ep['bad2']:.2f} | "
              f"|diff| median {np.median(diff):.2e} max {diff.max():.3f}, >0.1 px: {(diff > 0.1).sum()} of {diff.size}", flush=True)
