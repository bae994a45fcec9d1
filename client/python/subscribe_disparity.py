"""Subscribe to a stream's disparity (or another output) from scvd and print one line per image.

    python subscribe_disparity.py --stream cam0
        [--output disparity|depth|depth_mm|points|rectified_left|confidence]
                                  [--count N] [--timeout S] [--save LAST.npy]

Reads the image in place from shared memory with numpy (no copy), sleeping on the stream's
event between images. confidence exists for every stream, the other outputs for streams
served with a calibration; each is computed only while someone subscribes (docs/protocol.md). --save writes
the last image received as .npy (points: [H, W, 4] f32, x y z and the packed colour) and its
header's camera fields as a .json beside it.
"""

import argparse
import ctypes
import json
import time

import iceoryx2 as iox2
import numpy as np

import scv_protocol as scv


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stream", default="cam0")
    parser.add_argument("--domain", default=None)
    parser.add_argument("--count", type=int, default=1)
    parser.add_argument("--timeout", type=float, default=60.0)
    parser.add_argument("--output", default="disparity", choices=["disparity", *scv.OUTPUTS])
    parser.add_argument("--save", help="write the last image as .npy and its header as .json")
    args = parser.parse_args()

    element = ctypes.c_float if args.output == "disparity" else scv.OUTPUTS[args.output][0]
    node = scv.create_node("py-subscribe-" + args.output.replace("_", "-"), args.domain)
    name = iox2.ServiceName.new(f"scv/{args.stream}/{args.output}")
    service = scv.open_with_retry(
        lambda: node.service_builder(name)
        .publish_subscribe(iox2.Slice[element])
        .user_header(scv.DisparityHeader)
        .open(),
        args.timeout,
    )
    # Every answer is announced on the disparity event, outputs included.
    event_name = iox2.ServiceName.new(f"scv/{args.stream}/disparity")
    event = scv.open_with_retry(lambda: node.service_builder(event_name).event().open(), args.timeout)
    subscriber = service.subscriber_builder().create()
    listener = event.listener_builder().create()
    print("subscribed", flush=True)

    deadline = time.monotonic() + args.timeout
    seen = 0
    while seen < args.count and time.monotonic() < deadline:
        listener.timed_wait(iox2.Duration.from_millis(100))
        while True:
            sample = subscriber.receive()
            if sample is None:
                break
            header = sample.user_header().contents
            image = np.ctypeslib.as_array(scv.payload_array(sample, element))
            n = image.size
            channels = n // max(header.height * header.width, 1)
            shape = (header.height, header.width) + ((channels,) if channels > 1 else ())
            image = image.reshape(shape)
            latency_ms = (time.monotonic_ns() - header.capture_time_nanos) / 1e6
            values = image[..., 2] if args.output == "points" else image
            finite = values[np.isfinite(values)] if values.dtype.kind == "f" else values[values > 0]
            median = float(np.median(finite)) if finite.size else float("nan")
            if args.save:
                np.save(args.save, np.array(image))
                fields = ["sequence", "width", "height", "fx_px", "fy_px", "cx_px", "cy_px", "right_cx_px",
                          "baseline", "min_disparity_px", "max_disparity_px", "delta_disparity_px", "valid_x",
                          "valid_y", "valid_width", "valid_height", "frame_flags", "outputs", "min_confidence"]
                with open(args.save.rsplit(".", 1)[0] + ".json", "w") as f:
                    json.dump({k: getattr(header, k) for k in fields}, f)
            print(
                f"sequence {header.sequence} {scv.STATUS_NAMES.get(header.status, '?')} "
                f"{header.width}x{header.height} {scv.START_NAMES.get(header.start, '?')} "
                f"iters {header.iterations} {args.output} median {median:.3f} "
                f"latency {latency_ms:.1f} ms "
                f"overwritten before it {len(header.overwritten_sequences())} "
                f"f {header.fx_px:.2f} baseline {header.baseline:.4f} outputs {header.outputs}",
                flush=True,
            )
            del image, values, finite
            sample.delete()
            seen += 1
    if seen < args.count:
        raise SystemExit(f"received {seen} of {args.count} {args.output} images before the timeout")


if __name__ == "__main__":
    main()
