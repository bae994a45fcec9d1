"""Subscribe to a stream's disparity from scvd and print one line per map.

    python subscribe_disparity.py --stream cam0 [--count N] [--timeout S]

Reads the f32 disparity in place from shared memory with numpy (no copy),
sleeping on the stream's event between maps.
"""

import argparse
import ctypes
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
    args = parser.parse_args()

    node = scv.create_node("py-subscribe-disparity", args.domain)
    name = iox2.ServiceName.new(f"scv/{args.stream}/disparity")
    service = scv.open_with_retry(
        lambda: node.service_builder(name)
        .publish_subscribe(iox2.Slice[ctypes.c_float])
        .user_header(scv.DisparityHeader)
        .open(),
        args.timeout,
    )
    event = scv.open_with_retry(lambda: node.service_builder(name).event().open(), args.timeout)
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
            # Slice.len() counts bytes for f32 in iceoryx2 0.10 (issue #1533):
            # take the element count from the iceoryx2 header instead.
            n = sample.header.number_of_elements
            disparity = np.ctypeslib.as_array((ctypes.c_float * n).from_address(sample.payload_ptr))
            disparity = disparity.reshape(header.height, header.width)
            latency_ms = (time.monotonic_ns() - header.capture_time_nanos) / 1e6
            print(
                f"sequence {header.sequence} {scv.STATUS_NAMES.get(header.status, '?')} "
                f"{header.width}x{header.height} {scv.START_NAMES.get(header.start, '?')} "
                f"iters {header.iterations} median {float(np.median(disparity)):.3f} px "
                f"latency {latency_ms:.1f} ms "
                f"overwritten before it {len(header.overwritten_sequences())}",
                flush=True,
            )
            del disparity
            sample.delete()
            seen += 1
    if seen < args.count:
        raise SystemExit(f"received {seen} of {args.count} disparity maps before the timeout")


if __name__ == "__main__":
    main()
