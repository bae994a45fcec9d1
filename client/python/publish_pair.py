"""Publish one stereo pair to scvd over shared memory (zero copy into the sample).

    python publish_pair.py --stream cam0 [--left l.png --right r.png] [--raw] [--count N]

--raw marks the pair as raw (as the camera took it): a stream served with a calibration
rectifies it before the network.

Without images it sends a synthetic pair (a random texture and the same
texture shifted by 8 pixels, i.e. disparity 8 everywhere it is defined).
Prints the sequence numbers it sent, then waits for the daemon's answer to each
(`--answer-timeout`) and prints them: a frame lives in this process's shared memory until
the daemon takes it, so a camera that exits right after sending can lose frames the daemon
had not yet connected to (docs/protocol.md, "Cameras that exit"). Exits 1 naming the frames
left unanswered. Needs numpy (and Pillow for images).
"""

import argparse
import ctypes
import time

import iceoryx2 as iox2
import numpy as np

import scv_protocol as scv


def load_pair(args):
    if args.left and args.right:
        from PIL import Image

        left = np.asarray(Image.open(args.left).convert("RGB"), dtype=np.uint8)
        right = np.asarray(Image.open(args.right).convert("RGB"), dtype=np.uint8)
        return left, right
    rng = np.random.default_rng(1)
    texture = rng.integers(0, 256, size=(args.height, args.width + 8, 3), dtype=np.uint8)
    # left(x) = T(x), right(x) = T(x + 8): the left pixel x is the right pixel x - 8.
    return np.ascontiguousarray(texture[:, :-8]), np.ascontiguousarray(texture[:, 8:])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stream", default="cam0")
    parser.add_argument("--domain", default=None)
    parser.add_argument("--left")
    parser.add_argument("--right")
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--count", type=int, default=1)
    parser.add_argument("--raw", action="store_true", help="the images are raw: the daemon rectifies them")
    parser.add_argument("--rectified-from", type=int, default=None,
                        help="with --raw: frames from this index on are sent as rectified (the camera switches)")
    parser.add_argument("--first-sequence", type=int, default=0)
    parser.add_argument("--interval", type=float, default=0.2, help="seconds between frames")
    parser.add_argument("--wait-answer", action="store_true",
                        help="before each frame after the first, wait for a line on stdin")
    parser.add_argument("--wait", type=float, default=10.0,
                        help="seconds to wait for a daemon to subscribe before sending (frames sent "
                             "before that reach nobody)")
    parser.add_argument("--answer-timeout", type=float, default=30.0,
                        help="seconds to wait for the answers of the frames sent before exiting "
                             "(0: exit at once, and risk losing frames the daemon has not taken)")
    args = parser.parse_args()

    left, right = load_pair(args)
    height, width, _ = left.shape
    image_bytes = left.nbytes
    node = scv.create_node("py-publish-pair", args.domain)
    name = iox2.ServiceName.new(f"scv/{args.stream}/frames")
    service = scv.open_with_retry(
        lambda: node.service_builder(name)
        .publish_subscribe(iox2.Slice[ctypes.c_uint8])
        .user_header(scv.FrameHeader)
        .open()
    )
    event = scv.open_with_retry(lambda: node.service_builder(name).event().open())
    # The answers of every camera of the stream; subscribed before the first frame is sent.
    answers_name = iox2.ServiceName.new(f"scv/{args.stream}/answers")
    answers_service = scv.open_with_retry(
        lambda: node.service_builder(answers_name).publish_subscribe(scv.DisparityHeader).open()
    )
    answers = answers_service.subscriber_builder().create()
    publisher = service.publisher_builder().initial_max_slice_len(2 * image_bytes).create()
    notifier = event.notifier_builder().default_event_id(iox2.EventId.new(scv.EVENT_FRAME_READY)).create()
    # scvd creates a stream's services before it subscribes to them.
    deadline = time.monotonic() + args.wait
    while service.dynamic_config.number_of_subscribers == 0 and time.monotonic() < deadline:
        time.sleep(0.01)

    pending = {}  # sequence -> send time of the frames not answered yet

    def take_answers():
        while True:
            got = answers.receive()
            if got is None:
                return
            a = got.payload().contents
            seq, send_time, status, code = a.sequence, a.frame_send_time_nanos, a.status, a.error_code
            message = a.message_text()
            # Frames of ours overwritten in the queue before the daemon took them are named by
            # the next answer (no answer of their own).
            skipped = list(a.overwritten_sequences()) if pending.get(seq) == send_time else []
            got.delete()
            if pending.get(seq) == send_time:
                del pending[seq]
                detail = f" code {code}: {message}" if status != 0 else ""
                print(f"answered sequence {seq} {scv.STATUS_NAMES.get(status, '?')}{detail}", flush=True)
                for s in skipped:
                    if s in pending:
                        del pending[s]
                        print(f"answered sequence {s} overwritten", flush=True)

    for i in range(args.count):
        take_answers()
        sample = publisher.loan_slice_uninit(2 * image_bytes)
        # Pixels go straight into the shared-memory sample.
        ctypes.memmove(sample.payload_ptr, left.ctypes.data, image_bytes)
        ctypes.memmove(sample.payload_ptr + image_bytes, right.ctypes.data, image_bytes)
        header = sample.user_header().contents
        header.protocol_version = scv.PROTOCOL_VERSION
        header.pixel_format = scv.PIXEL_FORMATS["rgb8"]
        header.width = width
        header.height = height
        header.row_stride_bytes = width * 3
        raw = args.raw and (args.rectified_from is None or i < args.rectified_from)
        header.flags = scv.FLAG_RAW if raw else 0
        header.sequence = header_sequence = args.first_sequence + i
        now = time.monotonic_ns()
        header.capture_time_nanos = now
        header.send_time_nanos = now
        header.right_offset_bytes = image_bytes
        receivers = sample.assume_init().send()
        notifier.notify()
        pending[header_sequence] = now
        print(f"sent sequence {args.first_sequence + i} {width}x{height} to {receivers} daemon(s)", flush=True)
        if i + 1 < args.count:
            time.sleep(args.interval)
            if args.wait_answer:
                input()  # the caller says when to send the next frame
    # Stay until the daemon has answered every frame: leaving earlier can lose the frames it
    # has not taken yet.
    deadline = time.monotonic() + args.answer_timeout
    while pending and time.monotonic() < deadline:
        take_answers()
        time.sleep(0.002)
    if pending and args.answer_timeout > 0:
        raise SystemExit(f"no answer within {args.answer_timeout:g} s for sequence(s) {sorted(pending)}")


if __name__ == "__main__":
    main()
