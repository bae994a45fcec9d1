"""OpenCV as the oracle of scvd's calibration reading, rectification and reprojection.

Calibrates a real stereo camera from OpenCV's sample chessboard pairs (Debian's opencv-doc:
samples/data/left01..right14.jpg) with cv2.stereoCalibrate and cv2.stereoRectify, writes the
calibration in every format scvd reads (OpenCV FileStorage YAML and XML, a ROS camera_info
pair, plus an equidistant-fisheye variant, and a stereoCalibrate file without rectification that
scvd must rectify as cv2.stereoRectify does), runs `scvd rectify` and `scvd infer` on raw pairs,
and checks:

- the rectified images equal cv2.remap(INTER_LINEAR) of cv2.initUndistortRectifyMap's float maps
  to within 1 grey level (scvd's default, fine precision; reports how many pixels are exactly
  equal), and with --remap-precision opencv-fixed-point they equal, bit for bit, cv2.remap of the
  CV_16SC2 maps cv2.convertMaps makes (OpenCV's fixed-point path, ROS image_geometry's);
- the chessboard corners of each rectified pair lie on the same rows (mean |dy| well under
  0.5 px; the raw pairs' |dy| is printed beside);
- the organised point cloud `scvd infer --points` writes equals cv2.reprojectImageTo3D with the
  calibration's Q, and its depth output equals f*B/d;
- with --serve: `scvd serve --calibration` takes the raw pair over shared memory from the Python
  client (client/python/publish_pair.py --raw), and its depth, depth_mm, points and
  rectified_left services, read by Python subscribers, agree with OpenCV run on the disparity the
  disparity service published; the answer header carries the rectified camera; a rectified frame
  after a raw one is answered as rectified, and a bad calibration file is refused by name.

Usage: rectify_oracle.py --scvd PATH --work DIR [--data DIR] [--serve]. Prints one JSON summary line;
exits 1 on a failed check, 2 if the sample images are missing.
"""

import argparse
import glob
import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np

BOARD = (9, 6)
SQUARE_M = 0.025  # the printed square's side is not recorded; depth is in this unit
DEFAULT_DATA = "/usr/share/doc/opencv-doc/examples/data"


MIN_CONFIDENCE = 0.5  # scvd serve --min-confidence in the serve checks


def find_corners(gray):
    ok, corners = cv2.findChessboardCorners(gray, BOARD, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
    return cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), crit).reshape(-1, 1, 2)


def calibrate(data):
    pairs = []
    for left in sorted(glob.glob(os.path.join(data, "left[0-9][0-9].jpg"))):
        right = left.replace("left", "right")
        if not os.path.exists(right):
            continue
        gl, gr = cv2.imread(left, cv2.IMREAD_GRAYSCALE), cv2.imread(right, cv2.IMREAD_GRAYSCALE)
        cl, cr = find_corners(gl), find_corners(gr)
        if cl is not None and cr is not None:
            pairs.append((left, right, cl, cr))
    size = (gl.shape[1], gl.shape[0])
    obj = np.zeros((BOARD[0] * BOARD[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0 : BOARD[0], 0 : BOARD[1]].T.reshape(-1, 2) * SQUARE_M
    objs = [obj] * len(pairs)
    _, m1, d1, _, _ = cv2.calibrateCamera(objs, [p[2] for p in pairs], size, None, None)
    _, m2, d2, _, _ = cv2.calibrateCamera(objs, [p[3] for p in pairs], size, None, None)
    rms, m1, d1, m2, d2, r, t, _, _ = cv2.stereoCalibrate(
        objs, [p[2] for p in pairs], [p[3] for p in pairs], m1, d1, m2, d2, size, flags=cv2.CALIB_FIX_INTRINSIC
    )
    r1, r2, p1, p2, q, _, _ = cv2.stereoRectify(m1, d1, m2, d2, size, r, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    cal = dict(M1=m1, D1=d1, M2=m2, D2=d2, R=r, T=t, R1=r1, R2=r2, P1=p1, P2=p2, Q=q)
    return pairs, size, rms, cal


def write_opencv(path, cal, size=None, model=None):
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_WRITE)
    if size is not None:
        fs.write("image_width", size[0])
        fs.write("image_height", size[1])
    if model is not None:
        fs.write("distortion_model", model)
    for k, v in cal.items():
        fs.write(k, np.asarray(v, np.float64))
    fs.release()


def write_ros(path, name, size, k, d, r, p, model="plumb_bob"):
    def mat(key, m):
        m = np.asarray(m, np.float64)
        rows, cols = (1, m.size) if key == "distortion_coefficients" else m.shape
        data = ", ".join(repr(float(v)) for v in m.ravel())
        return f"{key}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"

    with open(path, "w") as f:
        f.write(f"image_width: {size[0]}\nimage_height: {size[1]}\ncamera_name: {name}\n")
        f.write(mat("camera_matrix", k))
        f.write(f"distortion_model: {model}\n")
        f.write(mat("distortion_coefficients", d))
        f.write(mat("rectification_matrix", r))
        f.write(mat("projection_matrix", p))


def scvd(binary, *args):
    out = subprocess.run([binary, *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"scvd {' '.join(args)} failed ({out.returncode}):\n{out.stdout}\n{out.stderr}")
    return out.stdout


def compare(ours_path, want):
    ours = cv2.imread(ours_path, cv2.IMREAD_GRAYSCALE)
    diff = np.abs(ours.astype(np.int32) - want.astype(np.int32))
    return int(diff.max()), float((diff == 0).mean())


def row_error(gl, gr):
    cl, cr = find_corners(gl), find_corners(gr)
    if cl is None or cr is None:
        return None
    return float(np.abs(cl[:, 0, 1] - cr[:, 0, 1]).mean())


_READ = {}


def wait_for_line(proc, text, timeout_s):
    """Reads proc's stdout (unbuffered) until what it printed contains text."""
    import select

    deadline = time.monotonic() + timeout_s
    fd = proc.stdout.fileno()
    while time.monotonic() < deadline:
        if text in _READ.get(fd, ""):
            return
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            chunk = os.read(fd, 65536)
            if not chunk:
                break
            _READ[fd] = _READ.get(fd, "") + chunk.decode(errors="replace")
    raise SystemExit(f"timed out waiting for {text!r}; read {_READ.get(fd, '')!r}; exit {proc.poll()}; "
                     f"stderr {open(proc.stderr_path).read()[-800:] if hasattr(proc, 'stderr_path') else ''}")


def serve_checks(args, w, cal, lmap, summary, failures):
    """scvd serve with a calibration: raw frames over shared memory, the image outputs in Python."""
    python = sys.executable
    examples = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "client", "python")
    domain = f"scvcal{os.getpid()}"
    env = dict(os.environ, SCV_DOMAIN=domain)
    # A bad calibration is refused by name before anything is served.
    with open(w("bad.yml"), "w") as f:
        f.write(open(w("stereo.yml")).read().replace("P2: !!opencv-matrix", "P3: !!opencv-matrix"))
    bad = subprocess.run([args.scvd, "serve", "--calibration", f"rig={w('bad.yml')}"], capture_output=True,
                         text=True, env=env, timeout=60)
    summary["checks"]["bad calibration refused"] = bad.returncode != 0 and "P2" in bad.stderr
    if not summary["checks"]["bad calibration refused"]:
        failures.append(f"scvd serve with a calibration lacking P2 did not refuse it by name: {bad.stderr[-500:]}")
    daemon = subprocess.Popen(
        [args.scvd, "serve", "--stream", "plain", "--calibration", f"rig={w('stereo.xml')}", "--threads", "2",
         "--initial-size", "640x480", "--cold-iters", "2", "--warm-iters", "1", "--max-cameras", "4",
         "--min-confidence", str(MIN_CONFIDENCE)],
        stdout=subprocess.DEVNULL, stderr=open(w("daemon.log"), "w"), env=env)
    subs = []
    try:
        outputs = ["disparity", "depth", "depth_mm", "points", "rectified_left", "confidence"]
        for out in outputs:
            p = subprocess.Popen([python, os.path.join(examples, "subscribe_disparity.py"), "--stream", "rig",
                                  "--output", out, "--count", "2", "--timeout", "240", "--save", w(f"srv_{out}.npy")],
                                 stdout=subprocess.PIPE, stderr=open(w(f"sub_{out}.log"), "w"), env=env)
            p.stderr_path = w(f"sub_{out}.log")
            subs.append(p)
            wait_for_line(p, "subscribed", 120)
        rgb = cv2.cvtColor(cv2.imread(w("raw_l0.png")), cv2.COLOR_BGR2RGB)
        # One camera sends the raw pair, then (on a line from us) the same pair marked rectified.
        camera = subprocess.Popen(
            [python, os.path.join(examples, "publish_pair.py"), "--stream", "rig", "--left", w("raw_l0.png"),
             "--right", w("raw_r0.png"), "--raw", "--rectified-from", "1", "--count", "2", "--wait-answer"],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True, env=env)
        # Wait for the first image on every output, then read the saved files.
        for p in subs:
            wait_for_line(p, "sequence 0 ok", 240)
        got = {out: np.load(w(f"srv_{out}.npy")) for out in outputs}
        head = json.load(open(w("srv_depth.json")))
        disp = got["disparity"]
        q = cal["Q"]
        want = cv2.reprojectImageTo3D(disp, q)
        points = got["points"]
        valid = np.isfinite(points[..., 2])
        rel = np.abs(points[..., :3][valid] - want[valid]) / np.maximum(np.abs(want[valid]), 1e-3)
        f, b = cal["P1"][0, 0], -cal["P2"][0, 3] / cal["P2"][0, 0]
        doffs = cal["P1"][0, 2] - cal["P2"][0, 2]
        z = f * b / (disp - doffs)
        depth_ok = np.isfinite(got["depth"]) == valid
        depth_rel = np.abs(got["depth"][valid] - z[valid]) / z[valid]
        mm = np.where(valid, np.round(z * 1000.0), 0)
        mm = np.where((mm >= 1) & (mm <= 65535), mm, 0)
        mm_diff = np.abs(got["depth_mm"].astype(np.int64) - mm.astype(np.int64)).max()
        colours = points[..., 3].copy().view(np.uint32)
        packed = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2]
        want_left = np.stack([cv2.remap(rgb[..., c], *lmap, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                        borderValue=0) for c in range(3)], -1)
        left_diff = int(np.abs(got["rectified_left"].astype(np.int32) - want_left.astype(np.int32)).max())
        want_packed = (want_left[..., 0].astype(np.uint32) << 16) | (want_left[..., 1].astype(np.uint32) << 8) | want_left[..., 2]
        colour_diff = int(np.abs((colours & 0xFF).astype(np.int32) - (want_packed & 0xFF).astype(np.int32)).max())
        # --min-confidence: depth and points are invalid exactly where the confidence is under it
        # (or the point is behind the rig), and the confidence is the one scvd infer writes for
        # the same pair (same engine, 2 cold iterations).
        conf = got["confidence"]
        conf_in_range = bool(np.isfinite(conf).all() and conf.min() >= 0 and conf.max() <= 1)
        expect_valid = np.isfinite(disp) & (disp - doffs > 0) & (conf >= MIN_CONFIDENCE)
        conf_mask_ok = bool((valid == expect_valid).all()) and bool((got["depth_mm"][~expect_valid] == 0).all())
        conf_vs_infer = float(np.abs(conf - np.load(w("conf.npy"))).max())
        summary["checks"]["confidence"] = dict(
            in_range=conf_in_range, mean=float(conf.mean()), masked_fraction=float((conf < MIN_CONFIDENCE).mean()),
            mask_matches=conf_mask_ok, max_diff_vs_infer=conf_vs_infer, min_confidence=head["min_confidence"])
        if not conf_in_range or not conf_mask_ok or conf_vs_infer > 1e-6 or head["min_confidence"] != MIN_CONFIDENCE:
            failures.append(f"serve: confidence or --min-confidence wrong: {summary['checks']['confidence']}")
        header_ok = (abs(head["fx_px"] - f) < 1e-3 * f and abs(head["baseline"] - b) < 1e-4 * abs(b)
                     and abs(head["cx_px"] - cal["P1"][0, 2]) < 1e-3 and abs(head["right_cx_px"] - cal["P2"][0, 2]) < 1e-3
                     and head["frame_flags"] == 2 and head["outputs"] == 63 and head["valid_width"] > 0
                     and head["valid_x"] + head["valid_width"] <= disp.shape[1] and head["max_disparity_px"] > 0)
        summary["checks"]["serve"] = dict(
            points_max_rel_error=float(rel.max()) if rel.size else None, valid_fraction=float(valid.mean()),
            depth_max_rel_error=float(depth_rel.max()) if depth_rel.size else None, depth_mm_max_diff=int(mm_diff),
            rectified_left_max_diff=left_diff, colour_max_diff=colour_diff, header=head)
        if not rel.size or rel.max() > 1e-4:
            failures.append("serve: points differ from cv2.reprojectImageTo3D of the published disparity")
        if not depth_ok.all() or not depth_rel.size or depth_rel.max() > 1e-5:
            failures.append("serve: depth is not f*B/d where valid and NaN elsewhere")
        if mm_diff > 1:
            failures.append(f"serve: depth_mm differs from round(1000 z) by {mm_diff}")
        if left_diff > 1 or colour_diff > 1:
            failures.append(f"serve: rectified_left / point colours differ from cv2.remap by {left_diff} / {colour_diff}")
        if not header_ok:
            failures.append(f"serve: the answer header does not carry the rectified camera: {head}")
        # A rectified frame after the raw one (the camera switches): answered ok, not rectified again.
        camera.stdin.write("\n")
        camera.stdin.flush()
        for p in subs:
            wait_for_line(p, "sequence 1 ok", 240)
        head1 = json.load(open(w("srv_depth.json")))
        summary["checks"]["switch raw to rectified"] = head1["frame_flags"] == 0 and head1["sequence"] == 1
        if not summary["checks"]["switch raw to rectified"]:
            failures.append(f"serve: the rectified frame after a raw one was not answered as rectified: {head1}")
        camera.wait(timeout=60)
        # A camera that switches to another size than the calibration's: answered invalid-frame
        # with code 13 naming both sizes, over shared memory; the stream goes on serving.
        other = subprocess.run([python, os.path.join(examples, "publish_pair.py"), "--stream", "rig", "--raw",
                                "--width", "320", "--height", "240", "--count", "1", "--first-sequence", "7"],
                               capture_output=True, text=True, env=env, timeout=120)
        wrong_size = "answered sequence 7 invalid-frame code 13" in other.stdout and "640x480" in other.stdout
        summary["checks"]["another size than the calibration's"] = other.stdout.strip().splitlines()[-1:]
        if not wrong_size:
            failures.append(f"serve: a 320x240 raw frame on a 640x480 calibration was not refused with code 13: "
                            f"{other.stdout[-400:]}{other.stderr[-400:]}")
        # A raw frame on a stream without calibration is refused (code 12): tests/tests/transport.rs.
        log = open(w("daemon.log")).read()
        if daemon.poll() is not None:
            failures.append(f"serve: the daemon exited ({daemon.returncode}): {log[-800:]}")
    finally:
        for p in subs + ([camera] if "camera" in locals() else []):
            p.kill()
        daemon.send_signal(2)
        try:
            daemon.wait(timeout=60)
        except subprocess.TimeoutExpired:
            daemon.kill()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scvd", required=True)
    ap.add_argument("--work", required=True)
    ap.add_argument("--data", default=DEFAULT_DATA)
    ap.add_argument("--pairs", type=int, default=4, help="raw pairs to rectify through scvd")
    ap.add_argument("--serve", action="store_true", help="also check scvd serve's calibrated outputs")
    args = ap.parse_args()
    if not glob.glob(os.path.join(args.data, "left01.jpg")):
        print(f"the OpenCV sample chessboards are not in {args.data} (install Debian's opencv-doc)", file=sys.stderr)
        return 2
    os.makedirs(args.work, exist_ok=True)
    w = lambda name: os.path.join(args.work, name)
    pairs, size, rms, cal = calibrate(args.data)
    files = {"yaml": w("stereo.yml"), "xml": w("stereo.xml")}
    write_opencv(files["yaml"], cal)
    write_opencv(files["xml"], cal, size)
    write_ros(w("left.yaml"), "left", size, cal["M1"], cal["D1"], cal["R1"], cal["P1"])
    write_ros(w("right.yaml"), "right", size, cal["M2"], cal["D2"], cal["R2"], cal["P2"])
    # Read back what the files hold, so the oracle uses exactly the numbers scvd reads.
    fs = cv2.FileStorage(files["yaml"], cv2.FILE_STORAGE_READ)
    cal = {k: fs.getNode(k).mat() for k in cal}
    fs.release()
    summary = dict(calibration_pairs=len(pairs), stereo_rms_px=rms, size=size, checks={})
    failures = []

    def maps(m, d, r, p, fisheye=False):
        if fisheye:
            return cv2.fisheye.initUndistortRectifyMap(m, d, r, p, size, cv2.CV_32FC1)
        return cv2.initUndistortRectifyMap(m, d, r, p, size, cv2.CV_32FC1)

    lmap = maps(cal["M1"], cal["D1"], cal["R1"], cal["P1"])
    rmap = maps(cal["M2"], cal["D2"], cal["R2"], cal["P2"])
    # An equidistant (fisheye) rig: the same cameras with a fisheye lens model.
    kf = np.array([0.05, -0.01, 0.002, -0.0003])
    write_ros(w("fe_left.yaml"), "left", size, cal["M1"], kf, cal["R1"], cal["P1"], "equidistant")
    write_ros(w("fe_right.yaml"), "right", size, cal["M2"], kf * 0.9, cal["R2"], cal["P2"], "equidistant")
    fe_lmap = maps(cal["M1"], kf, cal["R1"], cal["P1"], True)
    fe_rmap = maps(cal["M2"], kf * 0.9, cal["R2"], cal["P2"], True)
    flags = {
        "yaml": ["--calibration", files["yaml"]],
        "xml": ["--calibration", files["xml"]],
        "ros": ["--calibration", w("left.yaml"), "--calibration-right", w("right.yaml")],
    }
    dy_raw, dy_rect = [], []
    for i, (left, right, cl, cr) in enumerate(pairs[: args.pairs]):
        gl, gr = cv2.imread(left, cv2.IMREAD_GRAYSCALE), cv2.imread(right, cv2.IMREAD_GRAYSCALE)
        # PNG inputs: scvd and OpenCV read the same pixels (JPEG decoders may differ).
        cv2.imwrite(w(f"raw_l{i}.png"), gl)
        cv2.imwrite(w(f"raw_r{i}.png"), gr)
        want_l = cv2.remap(gl, *lmap, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        want_r = cv2.remap(gr, *rmap, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # OpenCV's fixed-point path: bit-exact.
        out_l, out_r = w(f"rect_fixed_l{i}.png"), w(f"rect_fixed_r{i}.png")
        scvd(args.scvd, "rectify", *flags["yaml"], "--remap-precision", "opencv-fixed-point", "--left",
             w(f"raw_l{i}.png"), "--right", w(f"raw_r{i}.png"), "--left-out", out_l, "--right-out", out_r)
        for side, ours, gray, m in (("left", out_l, gl, lmap), ("right", out_r, gr, rmap)):
            fixed = cv2.remap(gray, *cv2.convertMaps(*m, cv2.CV_16SC2), cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            max_diff, exact = compare(ours, fixed)
            summary["checks"][f"remap opencv-fixed-point pair {i} {side}"] = dict(max_diff=max_diff, exact=round(exact, 6))
            if max_diff != 0:
                failures.append(f"opencv-fixed-point pair {i} {side}: differs from cv2.remap of CV_16SC2 maps by {max_diff}")
        for fmt, fl in flags.items():
            out_l, out_r = w(f"rect_{fmt}_l{i}.png"), w(f"rect_{fmt}_r{i}.png")
            scvd(args.scvd, "rectify", *fl, "--left", w(f"raw_l{i}.png"), "--right", w(f"raw_r{i}.png"),
                 "--left-out", out_l, "--right-out", out_r)
            for side, ours, want in (("left", out_l, want_l), ("right", out_r, want_r)):
                max_diff, exact = compare(ours, want)
                summary["checks"][f"remap {fmt} pair {i} {side}"] = dict(max_diff=max_diff, exact=round(exact, 6))
                if max_diff > 1:
                    failures.append(f"{fmt} pair {i} {side}: rectified image differs from cv2.remap by {max_diff} grey levels")
        dy_raw.append(float(np.abs(cl[:, 0, 1] - cr[:, 0, 1]).mean()))
        dy = row_error(cv2.imread(w(f"rect_ros_l{i}.png"), 0), cv2.imread(w(f"rect_ros_r{i}.png"), 0))
        if dy is None:
            failures.append(f"pair {i}: no chessboard found in the rectified pair")
        else:
            dy_rect.append(dy)
        # Fisheye model.
        out_l, out_r = w(f"rect_fe_l{i}.png"), w(f"rect_fe_r{i}.png")
        scvd(args.scvd, "rectify", "--calibration", w("fe_left.yaml"), "--calibration-right", w("fe_right.yaml"),
             "--left", w(f"raw_l{i}.png"), "--right", w(f"raw_r{i}.png"), "--left-out", out_l, "--right-out", out_r)
        for side, ours, (gray, m) in (("left", out_l, (gl, fe_lmap)), ("right", out_r, (gr, fe_rmap))):
            want = cv2.remap(gray, *m, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            max_diff, exact = compare(ours, want)
            summary["checks"][f"remap equidistant pair {i} {side}"] = dict(max_diff=max_diff, exact=round(exact, 6))
            if max_diff > 1:
                failures.append(f"equidistant pair {i} {side}: differs from cv2.remap by {max_diff} grey levels")
    summary["mean_abs_dy_raw_px"] = float(np.mean(dy_raw))
    summary["mean_abs_dy_rectified_px"] = float(np.mean(dy_rect)) if dy_rect else None
    # A stereoCalibrate file (M1 D1 M2 D2 R T and the image size, no rectification): scvd
    # rectifies it as cv2.stereoRectify does with its defaults (CALIB_ZERO_DISPARITY, alpha -1).
    mdrt = {k: cal[k] for k in ("M1", "D1", "M2", "D2", "R", "T")}
    write_opencv(w("mdrt.yml"), mdrt, size)
    r1, r2, p1, p2, _, _, _ = cv2.stereoRectify(cal["M1"], cal["D1"], cal["M2"], cal["D2"], size, cal["R"], cal["T"])
    gl, gr = cv2.imread(w("raw_l0.png"), 0), cv2.imread(w("raw_r0.png"), 0)
    scvd(args.scvd, "rectify", "--calibration", w("mdrt.yml"), "--left", w("raw_l0.png"), "--right",
         w("raw_r0.png"), "--left-out", w("rect_mdrt_l.png"), "--right-out", w("rect_mdrt_r.png"))
    mdrt_diff = {}
    for side, gray, m, d, r, p in (("left", gl, cal["M1"], cal["D1"], r1, p1), ("right", gr, cal["M2"], cal["D2"], r2, p2)):
        want = cv2.remap(gray, *maps(m, d, r, p), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        mdrt_diff[side] = compare(w(f"rect_mdrt_{side[0]}.png"), want)
    summary["checks"]["stereoRectify of a stereoCalibrate file"] = dict(
        P1=np.asarray(p1).round(4).tolist(), P2_tx=float(p2[0, 3]),
        **{f"{k}_max_diff": v[0] for k, v in mdrt_diff.items()}, **{f"{k}_exact": round(v[1], 6) for k, v in mdrt_diff.items()})
    if max(v[0] for v in mdrt_diff.values()) > 1:
        failures.append(f"a stereoCalibrate file is not rectified as cv2.stereoRectify does: {mdrt_diff}")

    if dy_rect and max(dy_rect) >= 0.25:
        failures.append(f"rectified corners are {max(dy_rect):.3f} px apart in rows (must be under 0.25)")

    # Reprojection: scvd infer on the raw pair 0 with the calibration writes disparity, depth
    # and points; OpenCV's reprojectImageTo3D with the file's Q is the oracle.
    scvd(args.scvd, "infer", *flags["yaml"], "--raw", "--left", w("raw_l0.png"), "--right", w("raw_r0.png"),
         "-o", w("disp.npy"), "--depth", w("depth.npy"), "--points", w("points.npy"), "--cold-iters", "2",
         "--confidence", w("conf.npy"))
    disp = np.load(w("disp.npy"))
    depth = np.load(w("depth.npy"))
    points = np.load(w("points.npy"))
    want = cv2.reprojectImageTo3D(disp, cal["Q"])
    valid = np.isfinite(points[..., 2])
    wv = want[valid]
    rel = np.abs(points[valid] - wv) / np.maximum(np.abs(wv), 1e-3)
    f, b = cal["P1"][0, 0], -cal["P2"][0, 3] / cal["P2"][0, 0]
    doffs = cal["P1"][0, 2] - cal["P2"][0, 2]
    expect_valid = np.isfinite(disp) & (disp - doffs > 0)
    depth_rel = np.abs(depth[valid] - f * b / (disp[valid] - doffs)) / (f * b / (disp[valid] - doffs))
    summary["checks"]["reprojection"] = dict(
        valid_fraction=float(valid.mean()),
        max_rel_error=float(rel.max()) if rel.size else None,
        depth_max_rel_error=float(depth_rel.max()) if depth_rel.size else None,
        mask_matches=bool((valid == expect_valid).all()),
    )
    if not rel.size or rel.max() > 1e-4:
        failures.append(f"points differ from cv2.reprojectImageTo3D (max relative error {rel.max() if rel.size else 'n/a'})")
    if not (valid == expect_valid).all():
        failures.append("the valid-point mask is not finite disparity with d - doffs > 0")
    if not depth_rel.size or depth_rel.max() > 1e-5 or not np.isnan(depth[~valid]).all():
        failures.append("depth is not f*B/d where valid and NaN elsewhere")
    if args.serve:
        serve_checks(args, w, cal, lmap, summary, failures)
    summary["failures"] = failures
    print(json.dumps(summary))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
