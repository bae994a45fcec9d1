"""scv-stereo wire protocol v2 for Python (iceoryx2 0.10.0 from PyPI).

Mirrors client/src/protocol.rs; docs/protocol.md is the normative text.
The type names must match the Rust side byte for byte, or iceoryx2 refuses
to connect (IncompatibleTypes).
"""

import ctypes
import os
import time

import iceoryx2 as iox2

PROTOCOL_VERSION = 2
PIXEL_FORMATS = {"rgb8": 1, "bgr8": 2, "gray8": 3}
STATUS_NAMES = {0: "ok", 1: "dropped", 2: "invalid-frame", 3: "engine-error"}
START_NAMES = {0: "none", 1: "cold", 2: "warm"}
FLAG_RESET_WARM_START = 1
FLAG_RAW = 2
# The image outputs of a stream (confidence: every stream; the others: calibrated ones): service
# suffix, element ctype, elements per pixel
# (rectified_left: bytes per pixel of the frame's format), DisparityHeader.outputs bit.
OUTPUTS = {
    "depth": (ctypes.c_float, 1, 2),
    "depth_mm": (ctypes.c_uint16, 1, 4),
    "points": (ctypes.c_float, 4, 8),
    "rectified_left": (ctypes.c_uint8, None, 16),
    "confidence": (ctypes.c_float, 1, 32),
}
OUTPUT_DISPARITY = 1
EVENT_FRAME_READY = 1


class FrameHeader(ctypes.Structure):
    """User header of scv/<stream>/frames (ScvFrameHeaderV1, 88 bytes)."""

    _fields_ = [
        ("protocol_version", ctypes.c_uint32),
        ("pixel_format", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("row_stride_bytes", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("sequence", ctypes.c_uint64),
        ("capture_time_nanos", ctypes.c_uint64),
        ("send_time_nanos", ctypes.c_uint64),
        ("right_offset_bytes", ctypes.c_uint64),
        ("stream", ctypes.c_uint8 * 32),
    ]

    @staticmethod
    def type_name() -> str:
        return "ScvFrameHeaderV1"


class DisparityHeader(ctypes.Structure):
    """User header of scv/<stream>/disparity and the image outputs (ScvDisparityHeaderV2, 312 bytes)."""

    _fields_ = [
        ("protocol_version", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("error_code", ctypes.c_uint32),
        ("start", ctypes.c_uint32),
        ("reset_reason", ctypes.c_uint32),
        ("iterations", ctypes.c_uint32),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("sequence", ctypes.c_uint64),
        ("capture_time_nanos", ctypes.c_uint64),
        ("frame_send_time_nanos", ctypes.c_uint64),
        ("receive_time_nanos", ctypes.c_uint64),
        ("publish_time_nanos", ctypes.c_uint64),
        ("compute_nanos", ctypes.c_uint64),
        ("final_residual", ctypes.c_float),
        ("taken_sequence_delta", ctypes.c_uint32),
        ("stream", ctypes.c_uint8 * 32),
        ("message", ctypes.c_uint8 * 128),
        ("fx_px", ctypes.c_float),
        ("fy_px", ctypes.c_float),
        ("cx_px", ctypes.c_float),
        ("cy_px", ctypes.c_float),
        ("right_cx_px", ctypes.c_float),
        ("baseline", ctypes.c_float),
        ("min_disparity_px", ctypes.c_float),
        ("max_disparity_px", ctypes.c_float),
        ("delta_disparity_px", ctypes.c_float),
        ("valid_x", ctypes.c_uint32),
        ("valid_y", ctypes.c_uint32),
        ("valid_width", ctypes.c_uint32),
        ("valid_height", ctypes.c_uint32),
        ("frame_flags", ctypes.c_uint32),
        ("outputs", ctypes.c_uint32),
        ("min_confidence", ctypes.c_float),
    ]

    @staticmethod
    def type_name() -> str:
        return "ScvDisparityHeaderV2"

    def message_text(self) -> str:
        return bytes(self.message).split(b"\0", 1)[0].decode("utf-8", "replace")

    def overwritten_sequences(self) -> range:
        """Sequences of this answer's camera overwritten in the frames queue
        (never taken, no answer of their own): the open interval
        (sequence - taken_sequence_delta, sequence). Apply it only to answers
        to your own frames (match sequence and frame_send_time_nanos)."""
        delta = self.taken_sequence_delta
        if delta == 0:
            return range(self.sequence, self.sequence)
        return range(max(self.sequence - delta + 1, 0), self.sequence)


assert ctypes.sizeof(FrameHeader) == 88
assert ctypes.sizeof(DisparityHeader) == 312


def payload_array(sample, element):
    """The payload of a received slice sample as a ctypes array of `element` (wrap it with
    `numpy.ctypeslib.as_array`), a view into shared memory valid until `sample.delete()`.

    The element count comes from the iceoryx2 header: `Slice.len()` counts bytes for non-byte
    elements in iceoryx2 0.10 (issue #1533).
    """
    n = sample.header.number_of_elements
    return (element * n).from_address(sample.payload_ptr)


def domain_config(domain=None):
    """The iceoryx2 config of an scv domain: prefix '<domain>_' (default 'scv')."""
    domain = domain or os.environ.get("SCV_DOMAIN") or "scv"
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(domain + "_")
    return config


def create_node(name, domain=None):
    return (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(name))
        .config(domain_config(domain))
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )


def open_with_retry(open_fn, timeout_s=10.0):
    """Opens a service the daemon creates, retrying while it does not exist yet."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_fn()
        except Exception:  # iceoryx2 raises PublishSubscribeOpenError / EventOpenError
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)
