#!/usr/bin/env python3
"""Whole-frame time of the PyTorch reference (training/scv/model.py) and the Rust engine
(`scvd infer --repeat`) on the same weights, the same input and the same thread count.

    VENV=$(.ci/venv.sh)
    cargo build --release -p scv-daemon
    $VENV/bin/python benches/torch_vs_rust.py [--sizes 1242x375,640x480] [--threads 1,2] [--reps 5] \
        [--model models/accurate.safetensors] [--input-scale 1|model|FACTOR]

Prints one row per (size, threads, cold 8 / warm 2) with both medians and the ratio rust/torch.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "training"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from scv.export import load_model  # noqa: E402
from scv.model import area_downsample_disparity, resize_u8, scaled_len  # noqa: E402


def synthetic_pair(width: int, height: int, shift: int, seed: int = 0):
    """A smooth random texture; true disparity `shift` px everywhere (the right view's pixel
    `x - shift` shows what the left view's pixel `x` shows)."""
    rng = np.random.default_rng(seed)
    tex = rng.random((height, width + shift + 16, 3)).astype(np.float32)
    k = np.ones(5, np.float32) / 5
    for axis in (0, 1):
        tex = np.apply_along_axis(lambda v: np.convolve(v, k, mode="same"), axis, tex)
    tex = (255 * (tex - tex.min()) / (tex.max() - tex.min())).astype(np.uint8)
    left = np.ascontiguousarray(tex[:, 8:8 + width])
    right = np.ascontiguousarray(tex[:, shift + 8:shift + 8 + width])
    return left, right


def write_png(path: Path, rgb: np.ndarray) -> None:
    import zlib, struct
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))
    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 1)) + chunk(b"IEND", b"")
    path.write_bytes(png)


def torch_times(model, left, right, threads, reps, cold_iters, warm_iters, scale=1.0):
    """Median ms of a cold and of a warm frame in PyTorch; at ``scale`` above 1 the frame time
    includes resizing the pair and averaging the output back, as the engine's does."""
    torch.set_num_threads(threads)
    H, W = left.shape[:2]
    h2, w2 = scaled_len(H, scale), scaled_len(W, scale)

    def frame(iters, state=None):
        l, r = (left, right) if scale == 1 else (resize_u8(left, h2, w2), resize_u8(right, h2, w2))
        kw = {} if state is None else {"init_disp": state["disp"], "init_hidden": state["hidden"]}
        out = model(torch.from_numpy(l)[None], torch.from_numpy(r)[None], iters=iters, **kw)
        if scale != 1:
            area_downsample_disparity(out["disp_full"][-1][0].numpy(), H, W)
        return out

    cold, warm = [], []
    with torch.inference_mode():
        out = frame(cold_iters)
        for _ in range(reps):
            t = time.perf_counter()
            out = frame(cold_iters)
            cold.append(time.perf_counter() - t)
        for _ in range(reps):
            t = time.perf_counter()
            out = frame(warm_iters, out)
            warm.append(time.perf_counter() - t)
    return 1e3 * float(np.median(cold)), 1e3 * float(np.median(warm))


def rust_time(scvd, model_path, lp, rp, threads, reps, iters, warm_iters, extra=("--input-scale", "1")):
    """Median ms per frame of `scvd infer --repeat`, the network alone (`--refine-iters 0`: the
    sub-pixel refinement after it has its own bench, `refine`); `iters` None: the model's;
    `extra`: more arguments (by default the network at the input's own size, as PyTorch runs it
    here)."""
    cmd = [str(scvd), "infer", "--left", str(lp), "--right", str(rp), "--model", str(model_path),
           "--threads", str(threads), "--repeat", str(reps + 1), "--refine-iters", "0", *extra]
    if iters is not None:
        cmd += ["--cold-iters", str(iters)]
    if warm_iters:
        cmd += ["--warm-iters", str(warm_iters)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    m = re.search(r"median compute time ([0-9.]+) ms", res.stderr)
    if not m:
        raise RuntimeError(res.stderr)
    return float(m.group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(ROOT / "models/fast.safetensors"))
    ap.add_argument("--scvd", default=str(ROOT / "target/release/scvd"))
    ap.add_argument("--sizes", default="640x480,1242x375,1920x1080")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--cold-iters", type=int, default=8)
    ap.add_argument("--warm-iters", type=int, default=2)
    ap.add_argument("--input-scale", default="1",
                    help="the network on the pair resized by this factor in both (`model`: the file's "
                         "serving scale)")
    args = ap.parse_args()
    model, meta = load_model(args.model)
    model.eval()
    scale = float(meta.get("input_scale", "1")) if args.input_scale == "model" else float(args.input_scale)
    extra = ("--input-scale", f"{scale:g}")
    print(f"torch {torch.__version__}, model {meta.get('name', '?')} ({args.model}), input scale {scale:g}")
    print("| size | threads | mode | PyTorch ms | Rust ms | Rust / PyTorch |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes.split(","):
            w, h = map(int, size.split("x"))
            left, right = synthetic_pair(w, h, shift=24)
            lp, rp = Path(tmp) / "l.png", Path(tmp) / "r.png"
            write_png(lp, left)
            write_png(rp, right)
            for threads in map(int, args.threads.split(",")):
                tc, tw = torch_times(model, left, right, threads, args.reps, args.cold_iters, args.warm_iters,
                                     scale)
                rc = rust_time(args.scvd, args.model, lp, rp, threads, args.reps, args.cold_iters, 0, extra)
                # With --warm-iters, the median over runs 2..N is the warm time (run 1 is cold).
                rw = rust_time(args.scvd, args.model, lp, rp, threads, 2 * args.reps, args.cold_iters,
                               args.warm_iters, extra)
                print(f"| {w}x{h} | {threads} | cold {args.cold_iters} | {tc:.1f} | {rc:.1f} | {rc / tc:.2} |", flush=True)
                print(f"| {w}x{h} | {threads} | warm {args.warm_iters} | {tw:.1f} | {rw:.1f} | {rw / tw:.2} |", flush=True)


if __name__ == "__main__":
    main()
