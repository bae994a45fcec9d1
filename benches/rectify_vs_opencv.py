"""scvd's rectification and reprojection beside OpenCV's, interleaved in one run.

Runs the `rectify` bench binary (benches/src/bin/rectify.rs) once with --maps-out to get its
maps, Q and disparity, then alternates rounds of the binary (--model none) and of cv2.remap
(INTER_LINEAR, both images, on the same maps) and cv2.reprojectImageTo3D (same Q and
disparity) with cv2.setNumThreads(--threads); prints the median of each over the rounds and
the ratios, with the CPU model. Also checks that the two remaps agree within 1 grey level.

python benches/rectify_vs_opencv.py --bin target/release/rectify [--threads 2 --rounds 5]
"""

import argparse
import json
import os
import statistics
import subprocess
import tempfile
import time

import cv2
import numpy as np


def median_ms(reps, fn):
    fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=21)
    ap.add_argument("--size", default="1242x375")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    base = [args.bin, "--size", args.size, "--threads", str(args.threads), "--reps", str(args.reps)]
    with tempfile.TemporaryDirectory() as d:
        first = json.loads(subprocess.run(base + ["--maps-out", d], check=True, capture_output=True, text=True).stdout)
        load = lambda n: np.load(os.path.join(d, n))
        maps = {s: (load(f"{s}_map_x.npy"), load(f"{s}_map_y.npy")) for s in ("left", "right")}
        q, disp = load("q.npy").astype(np.float64), load("disparity.npy")
        left = cv2.imread(os.path.join(d, "left.png"))
        ours_rect = cv2.imread(os.path.join(d, "left_rect.png"))
        ours_points = load("points.npy")
    right = left.copy()
    remap = lambda img, m: cv2.remap(img, m[0], m[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    diff = np.abs(remap(left, maps["left"]).astype(int) - ours_rect.astype(int))
    want = cv2.reprojectImageTo3D(disp, q)
    valid = np.isfinite(ours_points[..., 2])
    rel = float((np.abs(ours_points[valid] - want[valid]) / np.maximum(np.abs(want[valid]), 1e-3)).max())
    ours_remap, ours_points_ms, ours_depth_ms, cv_remap, cv_points = [], [], [], [], []
    best = first["best_isa"]
    for _ in range(args.rounds):
        r = json.loads(subprocess.run(base + ["--model", "none"], check=True, capture_output=True, text=True).stdout)
        ours_remap.append(r[f"remap_pair_ms_{best}"])
        ours_points_ms.append(r["points_ms"])
        ours_depth_ms.append(r["depth_f32_ms"] + r["depth_u16_ms"])
        cv_remap.append(median_ms(args.reps, lambda: (remap(left, maps["left"]), remap(right, maps["right"]))))
        cv_points.append(median_ms(args.reps, lambda: cv2.reprojectImageTo3D(disp, q)))
    m = statistics.median
    print(json.dumps({
        "cpu": first["cpu"], "isa": best, "size": args.size, "threads": args.threads, "rounds": args.rounds,
        "ours_remap_pair_ms": m(ours_remap), "opencv_remap_pair_ms": m(cv_remap),
        "remap_ratio_opencv_over_ours": m(cv_remap) / m(ours_remap),
        "ours_points_ms": m(ours_points_ms), "opencv_reproject_ms": m(cv_points),
        "points_ratio_opencv_over_ours": m(cv_points) / m(ours_points_ms),
        "ours_depth_f32_plus_u16_ms": m(ours_depth_ms),
        "remap_max_grey_diff": int(diff.max()), "remap_exact_fraction": float((diff == 0).mean()),
        "points_max_rel_error": rel,
        "frame_warm2_ms": first.get("frame_warm2_ms"), "frame_cold8_ms": first.get("frame_cold8_ms"),
        "added_ms": first["added_ms"], "added_share_of_warm2": first.get("added_share_of_warm2"),
    }))


if __name__ == "__main__":
    main()
