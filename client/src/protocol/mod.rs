//! Wire protocol v2: service names, `#[repr(C)]` headers and frame validation.
//!
//! The normative description is `docs/protocol.md`; this module is its Rust
//! form. Every struct here has a fixed layout without padding (checked by the
//! `const` assertions below) and an explicit iceoryx2 type name, so Python,
//! C or C++ processes can declare the same layout and connect.
#![expect(
    unsafe_code,
    reason = "ZeroCopySend is an unsafe marker trait; each impl states why the type may live in shared memory"
)]

use iceoryx2::prelude::ZeroCopySend;

mod frame;
mod names;
#[cfg(test)]
mod tests;

pub use frame::{
    DEFAULT_MAX_SIDE_PX, ENGINE_ERROR_CODE, FrameError, FrameGeometry, FrameLimits,
    WARNING_NO_TEXTURE, WARNING_VIEWS_SWAPPED, validate_frame,
};
pub use names::{
    ImageOutput, InvalidStreamName, StreamName, read_padded, stream_of_service, write_padded,
};

/// The protocol version carried in every header. A daemon answers frames with a version other
/// than this one or [`PROTOCOL_VERSION_FRAMES_V1`] with [`FrameError::UnsupportedVersion`].
pub const PROTOCOL_VERSION: u32 = 2;

/// Version 1 frames are still accepted: the frame header is unchanged since then (version 1
/// had no [`FLAG_RAW`]).
pub const PROTOCOL_VERSION_FRAMES_V1: u32 = 1;

/// Bytes reserved for a stream name in headers (NUL padded, UTF-8).
pub const STREAM_NAME_CAPACITY: usize = 32;

/// Bytes reserved for a status message in [`DisparityHeader`] (NUL padded, UTF-8).
pub const MESSAGE_CAPACITY: usize = 128;

/// Event id a camera notifies on `scv/<stream>/frames` after sending a frame.
pub const EVENT_FRAME_READY: usize = 1;
/// Event id the daemon notifies on `scv/<stream>/disparity` after publishing an answer.
pub const EVENT_ANSWER_READY: usize = 1;
/// Event id the daemon uses internally on `scv/<stream>/frames` to wake its
/// own receiver at shutdown; cameras never send it.
pub const EVENT_SHUTDOWN: usize = 2;
/// Largest event id used on any scv event service.
pub const EVENT_ID_MAX: usize = 7;

/// Frame flag: discard the warm-start state and start this frame cold.
pub const FLAG_RESET_WARM_START: u32 = 1;
/// Frame flag: the images are raw (as the camera took them); the daemon undistorts and
/// rectifies them with the stream's calibration before the network.
pub const FLAG_RAW: u32 = 2;
/// All flags this protocol version defines; other bits are rejected.
pub const KNOWN_FLAGS: u32 = FLAG_RESET_WARM_START | FLAG_RAW;

/// [`DisparityHeader::outputs`] bit: the disparity was published on `scv/<stream>/disparity`.
pub const OUTPUT_DISPARITY: u32 = 1;
/// [`DisparityHeader::outputs`] bit: depth (f32) on `scv/<stream>/depth`.
pub const OUTPUT_DEPTH: u32 = 2;
/// [`DisparityHeader::outputs`] bit: depth in millimetres (u16) on `scv/<stream>/depth_mm`.
pub const OUTPUT_DEPTH_MM: u32 = 4;
/// [`DisparityHeader::outputs`] bit: the point cloud on `scv/<stream>/points`.
pub const OUTPUT_POINTS: u32 = 8;
/// [`DisparityHeader::outputs`] bit: the rectified left image on `scv/<stream>/rectified_left`.
pub const OUTPUT_RECTIFIED_LEFT: u32 = 16;
/// [`DisparityHeader::outputs`] bit: the confidence (f32 in 0..=1) on `scv/<stream>/confidence`.
pub const OUTPUT_CONFIDENCE: u32 = 32;

/// Pixel formats of the images in a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum PixelFormat {
    /// 3 bytes per pixel: red, green, blue.
    Rgb8 = 1,
    /// 3 bytes per pixel: blue, green, red.
    Bgr8 = 2,
    /// 1 byte per pixel, grey.
    Gray8 = 3,
}

impl PixelFormat {
    /// Decodes the wire value.
    pub fn from_wire(value: u32) -> Option<Self> {
        match value {
            1 => Some(Self::Rgb8),
            2 => Some(Self::Bgr8),
            3 => Some(Self::Gray8),
            _ => None,
        }
    }

    /// The wire value.
    pub fn to_wire(self) -> u32 {
        self as u32
    }

    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Gray8 => 1,
        }
    }

    /// Lower-case name (`rgb8`, `bgr8`, `gray8`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Rgb8 => "rgb8",
            Self::Bgr8 => "bgr8",
            Self::Gray8 => "gray8",
        }
    }
}

impl std::str::FromStr for PixelFormat {
    type Err = String;

    fn from_str(value: &str) -> Result<Self, Self::Err> {
        match value.to_ascii_lowercase().as_str() {
            "rgb8" => Ok(Self::Rgb8),
            "bgr8" => Ok(Self::Bgr8),
            "gray8" | "grey8" => Ok(Self::Gray8),
            other => Err(format!(
                "unknown pixel format {other:?} (rgb8, bgr8, gray8)"
            )),
        }
    }
}

/// User header of a `scv/<stream>/frames` sample (type name `ScvFrameHeaderV1`).
///
/// The payload (`[u8]`) holds the left image in bytes `0..right_offset_bytes`
/// and the right image in `right_offset_bytes..`; each image is `height`
/// rows of `row_stride_bytes` bytes, of which the first
/// `width * bytes_per_pixel` are pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(C)]
pub struct FrameHeader {
    /// [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// [`PixelFormat`] wire value.
    pub pixel_format: u32,
    /// Image width in pixels (both images).
    pub width: u32,
    /// Image height in pixels (both images).
    pub height: u32,
    /// Bytes from one row to the next (both images).
    pub row_stride_bytes: u32,
    /// `FLAG_*` bits.
    pub flags: u32,
    /// Camera frame counter; must increase from frame to frame of one camera.
    pub sequence: u64,
    /// When the pair was captured, `CLOCK_MONOTONIC` nanoseconds of this host.
    pub capture_time_nanos: u64,
    /// When the camera sent the sample, `CLOCK_MONOTONIC` nanoseconds.
    pub send_time_nanos: u64,
    /// Offset of the right image in the payload, in bytes.
    pub right_offset_bytes: u64,
    /// Stream name, NUL padded; all zero means "the service's stream".
    pub stream: [u8; STREAM_NAME_CAPACITY],
}

impl Default for FrameHeader {
    fn default() -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            pixel_format: 0,
            width: 0,
            height: 0,
            row_stride_bytes: 0,
            flags: 0,
            sequence: 0,
            capture_time_nanos: 0,
            send_time_nanos: 0,
            right_offset_bytes: 0,
            stream: [0; STREAM_NAME_CAPACITY],
        }
    }
}

// SAFETY: FrameHeader is #[repr(C)], holds only integers and byte arrays (no
// pointers, no invalid bit patterns, no padding: checked below), so any
// process may read it from shared memory; the type name is fixed by the
// protocol and shared with other languages.
unsafe impl ZeroCopySend for FrameHeader {
    unsafe fn type_name() -> &'static str {
        "ScvFrameHeaderV1"
    }
}

/// Answer status in [`DisparityHeader::status`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum AnswerStatus {
    /// The payload holds the disparity.
    Ok = 0,
    /// The frame was taken but not computed: a newer frame replaced it
    /// (newest wins) or the daemon shut down before starting it.
    Dropped = 1,
    /// The frame failed validation; `error_code` and `message` say why.
    InvalidFrame = 2,
    /// The engine failed on a valid frame; `message` says why.
    EngineError = 3,
}

impl AnswerStatus {
    /// Decodes the wire value.
    pub fn from_wire(value: u32) -> Option<Self> {
        match value {
            0 => Some(Self::Ok),
            1 => Some(Self::Dropped),
            2 => Some(Self::InvalidFrame),
            3 => Some(Self::EngineError),
            _ => None,
        }
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Dropped => "dropped",
            Self::InvalidFrame => "invalid-frame",
            Self::EngineError => "engine-error",
        }
    }
}

/// How the engine started a frame, in [`DisparityHeader::start`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum StartKind {
    /// Not computed (dropped or error).
    None = 0,
    /// Cold start (`reset_reason` says why).
    Cold = 1,
    /// Warm start from the previous frame of the stream.
    Warm = 2,
}

impl StartKind {
    /// Decodes the wire value.
    pub fn from_wire(value: u32) -> Option<Self> {
        match value {
            0 => Some(Self::None),
            1 => Some(Self::Cold),
            2 => Some(Self::Warm),
            _ => None,
        }
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Cold => "cold",
            Self::Warm => "warm",
        }
    }
}

/// Why a frame started cold, in [`DisparityHeader::reset_reason`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ResetReason {
    /// Warm start (or not computed).
    None = 0,
    /// First frame of the stream (or of a new camera).
    FirstFrame = 1,
    /// More frames than the configured gap passed since the state's frame.
    SequenceGap = 2,
    /// The image size changed.
    SizeChanged = 3,
    /// The camera set [`FLAG_RESET_WARM_START`].
    ResetFlag = 4,
    /// The capture times are further apart than the configured pause.
    LongPause = 5,
    /// The warm result looked diverged; the frame was recomputed cold.
    Diverged = 6,
    /// The daemon runs with warm start disabled.
    WarmDisabled = 7,
    /// The previous frame of the stream failed in the engine.
    PreviousFailed = 8,
    /// A keyframe: the warm state reached its age limit, so the frame was computed warm and
    /// cold and the result the frame's features support better published, with `start` saying
    /// which (their difference sets the next keyframe interval). The only reason that may come
    /// with a warm start.
    Keyframe = 9,
}

impl ResetReason {
    /// Decodes the wire value.
    pub fn from_wire(value: u32) -> Option<Self> {
        match value {
            0 => Some(Self::None),
            1 => Some(Self::FirstFrame),
            2 => Some(Self::SequenceGap),
            3 => Some(Self::SizeChanged),
            4 => Some(Self::ResetFlag),
            5 => Some(Self::LongPause),
            6 => Some(Self::Diverged),
            7 => Some(Self::WarmDisabled),
            8 => Some(Self::PreviousFailed),
            9 => Some(Self::Keyframe),
            _ => None,
        }
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::FirstFrame => "first-frame",
            Self::SequenceGap => "sequence-gap",
            Self::SizeChanged => "size-changed",
            Self::ResetFlag => "reset-flag",
            Self::LongPause => "long-pause",
            Self::Diverged => "diverged",
            Self::WarmDisabled => "warm-disabled",
            Self::PreviousFailed => "previous-failed",
            Self::Keyframe => "keyframe",
        }
    }
}

/// User header of a `scv/<stream>/disparity` sample (and of the depth, depth_mm, points and
/// rectified_left samples of a calibrated stream) and payload of a `scv/<stream>/answers`
/// sample (type name `ScvDisparityHeaderV2`).
///
/// With `status == Ok` the disparity sample's payload (`[f32]`) holds
/// `width * height` disparities in full-resolution pixels, row-major, no
/// padding. Other answers carry no payload and are published on `answers`
/// only. The rectified camera fields (`fx_px` to `valid_height`) describe the stream's
/// calibration and are 0 for a stream without one.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C)]
pub struct DisparityHeader {
    /// [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// [`AnswerStatus`] wire value.
    pub status: u32,
    /// [`FrameError::code`] for `InvalidFrame`, 0 otherwise.
    pub error_code: u32,
    /// [`StartKind`] wire value.
    pub start: u32,
    /// [`ResetReason`] wire value.
    pub reset_reason: u32,
    /// Update iterations the engine ran.
    pub iterations: u32,
    /// Disparity width in pixels (the frame's, when it was readable).
    pub width: u32,
    /// Disparity height in pixels.
    pub height: u32,
    /// The frame's sequence number (echoed).
    pub sequence: u64,
    /// The frame's capture time (echoed).
    pub capture_time_nanos: u64,
    /// The frame's send time (echoed).
    pub frame_send_time_nanos: u64,
    /// When the daemon took the frame, `CLOCK_MONOTONIC` nanoseconds.
    pub receive_time_nanos: u64,
    /// When the daemon published this answer, `CLOCK_MONOTONIC` nanoseconds.
    pub publish_time_nanos: u64,
    /// Engine time for this frame, nanoseconds (0 when not computed).
    pub compute_nanos: u64,
    /// Mean |ΔD| of the last update iteration (quarter-resolution pixels).
    pub final_residual: f32,
    /// This frame's sequence minus the highest sequence the daemon took
    /// before from the same camera (same publisher), in sequence numbers;
    /// 0 for a camera's first frame taken and for a frame whose sequence is
    /// not above that one; saturates at `u32::MAX`. Every frame the camera
    /// sent with a sequence strictly between `sequence - delta` and
    /// `sequence` was overwritten in the frames queue and never taken (it
    /// gets no other answer): see [`DisparityHeader::overwritten_sequences`].
    /// (Offset 84 was `reserved`, always 0, in earlier builds of version 1.)
    pub taken_sequence_delta: u32,
    /// Stream name, NUL padded.
    pub stream: [u8; STREAM_NAME_CAPACITY],
    /// Human-readable status message, NUL padded UTF-8 (empty for `Ok`).
    pub message: [u8; MESSAGE_CAPACITY],
    /// Focal length of the rectified left camera, pixels (P1\[0\]\[0\]); 0 without a
    /// calibration.
    pub fx_px: f32,
    /// P1\[1\]\[1\], pixels.
    pub fy_px: f32,
    /// Principal point x of the rectified left camera, pixels.
    pub cx_px: f32,
    /// Principal point y of the rectified left camera, pixels.
    pub cy_px: f32,
    /// Principal point x of the rectified right camera, pixels: depth is
    /// `fx_px * baseline / (d - (cx_px - right_cx_px))`.
    pub right_cx_px: f32,
    /// Distance between the rectified cameras' centres in the calibration's unit (metres for
    /// ROS files).
    pub baseline: f32,
    /// Smallest disparity searched, full-resolution pixels.
    pub min_disparity_px: f32,
    /// Largest disparity searched at this frame's size and input scale, full-resolution pixels.
    pub max_disparity_px: f32,
    /// The disparity's step; 0: continuous.
    pub delta_disparity_px: f32,
    /// Left column of the valid window (rectified pixels whose source lies in both raw images).
    pub valid_x: u32,
    /// Top row of the valid window.
    pub valid_y: u32,
    /// Width of the valid window.
    pub valid_width: u32,
    /// Height of the valid window.
    pub valid_height: u32,
    /// The frame's flags, echoed.
    pub frame_flags: u32,
    /// The services that published this frame ([`OUTPUT_DISPARITY`] ...); 0 unless `Ok`.
    pub outputs: u32,
    /// The stream's confidence threshold: depth, depth in millimetres and points are invalid
    /// where the confidence is below it; 0: none. (Offset 308 was `reserved`, always 0.)
    pub min_confidence: f32,
}

impl Default for DisparityHeader {
    fn default() -> Self {
        Self {
            protocol_version: PROTOCOL_VERSION,
            status: AnswerStatus::Ok as u32,
            error_code: 0,
            start: StartKind::None as u32,
            reset_reason: ResetReason::None as u32,
            iterations: 0,
            width: 0,
            height: 0,
            sequence: 0,
            capture_time_nanos: 0,
            frame_send_time_nanos: 0,
            receive_time_nanos: 0,
            publish_time_nanos: 0,
            compute_nanos: 0,
            final_residual: 0.0,
            taken_sequence_delta: 0,
            stream: [0; STREAM_NAME_CAPACITY],
            message: [0; MESSAGE_CAPACITY],
            fx_px: 0.0,
            fy_px: 0.0,
            cx_px: 0.0,
            cy_px: 0.0,
            right_cx_px: 0.0,
            baseline: 0.0,
            min_disparity_px: 0.0,
            max_disparity_px: 0.0,
            delta_disparity_px: 0.0,
            valid_x: 0,
            valid_y: 0,
            valid_width: 0,
            valid_height: 0,
            frame_flags: 0,
            outputs: 0,
            min_confidence: 0.0,
        }
    }
}

impl DisparityHeader {
    /// The decoded status (`None` for an unknown wire value).
    pub fn answer_status(&self) -> Option<AnswerStatus> {
        AnswerStatus::from_wire(self.status)
    }

    /// The decoded start kind.
    pub fn start_kind(&self) -> Option<StartKind> {
        StartKind::from_wire(self.start)
    }

    /// The decoded reset reason.
    pub fn reset(&self) -> Option<ResetReason> {
        ResetReason::from_wire(self.reset_reason)
    }

    /// The status message as text.
    pub fn message_text(&self) -> String {
        read_padded(&self.message)
    }

    /// The stream name as text.
    pub fn stream_name(&self) -> String {
        read_padded(&self.stream)
    }

    /// Sets the message, truncated at a character boundary to fit.
    pub fn set_message(&mut self, text: &str) {
        self.message = write_padded(text);
    }

    /// The sequences of the answered camera's frames that were overwritten
    /// in the frames queue before the daemon took them: the open interval
    /// `(sequence - taken_sequence_delta, sequence)` as a half-open range
    /// (empty when the delta is 0 or 1).
    ///
    /// Contract: the daemon takes a camera's frames in the order they were
    /// sent, so a frame of **this answer's camera** sent with a sequence in
    /// this range was never taken and gets no answer of its own; frames the
    /// camera did not send (sequences it skipped) are simply absent. The
    /// range says nothing about other cameras of the stream: apply it only
    /// to an answer to one of your own frames (match the sequence and
    /// `frame_send_time_nanos`, as [`crate::ipc::Sent::is_answered_by`]
    /// does). A delta of `u32::MAX` (saturated) means at least that many.
    pub fn overwritten_sequences(&self) -> std::ops::Range<u64> {
        let delta = u64::from(self.taken_sequence_delta);
        let start = if delta == 0 {
            self.sequence
        } else {
            // The previously taken frame is `sequence - delta`; a delta above
            // the sequence (never sent by a correct daemon) covers 0 too.
            self.sequence
                .checked_sub(delta)
                .map_or(0, |previous| previous + 1)
        };
        start..self.sequence
    }
}

// SAFETY: DisparityHeader is #[repr(C)], holds only integers, f32s and
// byte arrays (every bit pattern valid, no pointers, no padding: checked
// below); the type name is fixed by the protocol.
unsafe impl ZeroCopySend for DisparityHeader {
    unsafe fn type_name() -> &'static str {
        "ScvDisparityHeaderV2"
    }
}

/// Payload of a `scv/<stream>/status` sample (type name `ScvStreamStatusV2`),
/// published by the daemon about once a second. Counters count since the
/// daemon started; latencies cover the last status period (0 when no frame).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[repr(C)]
pub struct StreamStatus {
    /// [`PROTOCOL_VERSION`].
    pub protocol_version: u32,
    /// Process id of the daemon.
    pub daemon_pid: u32,
    /// Frames the daemon took from the frames service.
    pub frames_taken: u64,
    /// Answers with status `Ok`.
    pub frames_ok: u64,
    /// Answers with status `Dropped`.
    pub frames_dropped: u64,
    /// Answers with status `InvalidFrame`.
    pub frames_invalid: u64,
    /// Answers with status `EngineError`.
    pub frames_failed: u64,
    /// Ok answers computed with a warm start.
    pub frames_warm: u64,
    /// Ok answers computed cold.
    pub frames_cold: u64,
    /// Frames lost in the frames queue before the daemon could take them:
    /// the sum of `taken_sequence_delta - 1` over the answers with a delta
    /// above 1 (sequence numbers skipped per camera; 0 unless the daemon
    /// could not run for longer than the queue holds).
    pub frames_overwritten: u64,
    /// Sequence number of the last frame taken.
    pub last_sequence: u64,
    /// Take -> publish latency p50 over the last period, nanoseconds.
    pub latency_p50_nanos: u64,
    /// Take -> publish latency p99 over the last period, nanoseconds.
    pub latency_p99_nanos: u64,
    /// Engine compute p50 over the last period, nanoseconds.
    pub compute_p50_nanos: u64,
    /// Camera send -> daemon take p50 over the last period, nanoseconds.
    pub handoff_p50_nanos: u64,
    /// Camera send -> daemon take p99 over the last period, nanoseconds.
    pub handoff_p99_nanos: u64,
    /// Heap allocations of at least [`LARGE_ALLOCATION_BYTES`] made by the
    /// daemon's transport path (receive, validate, loan, publish) since start.
    pub transport_large_allocations: u64,
    /// Daemon uptime, nanoseconds.
    pub uptime_nanos: u64,
    /// Stream name, NUL padded.
    pub stream: [u8; STREAM_NAME_CAPACITY],
    /// `Ok` answers that carried a warning (the views do not match: codes 201, 202).
    pub frames_warned: u64,
    /// The warning code of the last `Ok` answer (0: it had none).
    pub last_warning_code: u32,
    /// 0.
    pub reserved: u32,
}

/// Allocation size from which [`StreamStatus::transport_large_allocations`] counts.
pub const LARGE_ALLOCATION_BYTES: usize = 64 * 1024;

// SAFETY: StreamStatus is #[repr(C)] with integer fields and a byte array
// only (no pointers, no padding: checked below); the type name is fixed.
unsafe impl ZeroCopySend for StreamStatus {
    unsafe fn type_name() -> &'static str {
        "ScvStreamStatusV2"
    }
}

impl StreamStatus {
    /// The stream name as text.
    pub fn stream_name(&self) -> String {
        read_padded(&self.stream)
    }
}

const _: () = {
    assert!(std::mem::size_of::<FrameHeader>() == 88);
    assert!(std::mem::align_of::<FrameHeader>() == 8);
    assert!(std::mem::size_of::<DisparityHeader>() == 312);
    assert!(std::mem::align_of::<DisparityHeader>() == 8);
    assert!(std::mem::size_of::<StreamStatus>() == 8 + 16 * 8 + STREAM_NAME_CAPACITY + 16);
};
