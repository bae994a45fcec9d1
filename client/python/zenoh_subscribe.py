"""Subscribe to a stream's disparity over Zenoh, from another process or another host, without
ROS: the plain keys scv-zenoh publishes (docs/ros2.md, "Plain Zenoh keys").

    python zenoh_subscribe.py --connect tcp/ROBOT:7447 --stream cam0 [--key depth_mm]
                              [--count N] [--save LAST.npy]

Decodes the 64-byte SCVZ header and the 16-bit (or f32) map with numpy and prints one line per
map: its sequence, size, median and the latency from its capture (the hosts' clocks must agree).
Needs eclipse-zenoh and numpy.
"""

import argparse
import json
import queue
import time

import numpy as np
import zenoh

HEADER_BYTES = 64


def decode(payload: bytes):
    """The header as a dict and the map as float32 (disparity in pixels, depth in millimetres)."""
    if len(payload) < HEADER_BYTES or payload[:4] != b"SCVZ":
        raise ValueError(f"not an SCVZ message ({len(payload)} bytes)")
    version, encoding = np.frombuffer(payload, "<u2", 2, 4)
    if version != 1 or encoding not in (1, 2):
        raise ValueError(f"SCVZ version {version} encoding {encoding} is not known here")
    width, height = (int(v) for v in np.frombuffer(payload, "<u4", 2, 8))
    sequence = int(np.frombuffer(payload, "<u8", 1, 16)[0])
    stamp_nanos = int(np.frombuffer(payload, "<i8", 1, 24)[0])
    counts, fx, baseline, cx, right_cx, dmin, dmax = (float(v) for v in np.frombuffer(payload, "<f4", 7, 32))
    dtype = "<u2" if encoding == 1 else "<f4"
    body = np.frombuffer(payload, dtype, width * height, HEADER_BYTES).reshape(height, width)
    values = body.astype(np.float32) / (counts if encoding == 1 and counts > 0 else 1.0)
    header = dict(sequence=sequence, width=width, height=height, stamp_nanos=stamp_nanos,
                  counts_per_unit=counts, fx_px=fx, baseline=baseline, cx_px=cx, right_cx_px=right_cx,
                  min_disparity_px=dmin, max_disparity_px=dmax, encoding="u16" if encoding == 1 else "f32")
    return header, values


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint (repeatable)")
    ap.add_argument("--mode", default="client", choices=["client", "peer"])
    ap.add_argument("--prefix", default="scv")
    ap.add_argument("--stream", default="cam0")
    ap.add_argument("--key", default="disparity", choices=["disparity", "depth_mm"])
    ap.add_argument("--count", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=30.0)
    ap.add_argument("--save", help="write the last map as .npy and its header as .json")
    args = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    maps = queue.Queue(maxsize=4)

    def on_sample(sample):
        try:
            maps.put_nowait((sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            pass

    with zenoh.open(conf) as session:
        key = f"{args.prefix}/{args.stream}/{args.key}"
        session.declare_subscriber(key, on_sample)
        print(f"subscribed to {key}", flush=True)
        deadline = time.monotonic() + args.timeout
        seen = 0
        while seen < args.count and time.monotonic() < deadline:
            try:
                payload, arrival = maps.get(timeout=0.2)
            except queue.Empty:
                continue
            header, values = decode(payload)
            finite = values[values > 0]
            median = float(np.median(finite)) if finite.size else float("nan")
            print(f"sequence {header['sequence']} {header['width']}x{header['height']} {args.key} "
                  f"median {median:.3f} {len(payload)} bytes latency {(arrival - header['stamp_nanos']) / 1e6:.1f} ms",
                  flush=True)
            if args.save:
                np.save(args.save, values)
                with open(args.save.rsplit(".", 1)[0] + ".json", "w") as f:
                    json.dump(header, f)
            seen += 1
    if seen < args.count:
        raise SystemExit(f"received {seen} of {args.count} maps before the timeout")


if __name__ == "__main__":
    main()
