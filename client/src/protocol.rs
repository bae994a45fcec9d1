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

/// Reads a NUL-padded UTF-8 field (lossy).
pub fn read_padded(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// Writes `text` NUL padded into `N` bytes, truncated at a character boundary.
pub fn write_padded<const N: usize>(text: &str) -> [u8; N] {
    let mut out = [0u8; N];
    let mut end = text.len().min(N);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&text.as_bytes()[..end]);
    out
}

/// Stream names are 1 to 31 bytes of `A-Z a-z 0-9 _ - .`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct StreamName(String);

/// A stream name that breaks the naming rule.
#[derive(Debug, Clone, thiserror::Error)]
#[error(
    "stream name {name:?} is invalid: use 1 to {max} characters from A-Z a-z 0-9 _ - .",
    max = STREAM_NAME_CAPACITY - 1
)]
pub struct InvalidStreamName {
    /// The rejected name.
    pub name: String,
}

impl StreamName {
    /// Validates a stream name.
    pub fn new(name: &str) -> Result<Self, InvalidStreamName> {
        let valid = !name.is_empty()
            && name.len() < STREAM_NAME_CAPACITY
            && name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'));
        if valid {
            Ok(Self(name.to_owned()))
        } else {
            Err(InvalidStreamName {
                name: name.to_owned(),
            })
        }
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The name as a NUL-padded header field.
    pub fn to_field(&self) -> [u8; STREAM_NAME_CAPACITY] {
        write_padded(&self.0)
    }

    /// `scv/<stream>/frames`: publish-subscribe (camera -> daemon) and event.
    pub fn frames_service(&self) -> String {
        format!("scv/{}/frames", self.0)
    }

    /// `scv/<stream>/disparity`: publish-subscribe (daemon -> subscribers) and event.
    pub fn disparity_service(&self) -> String {
        format!("scv/{}/disparity", self.0)
    }

    /// `scv/<stream>/answers`: publish-subscribe, one header per frame taken.
    pub fn answers_service(&self) -> String {
        format!("scv/{}/answers", self.0)
    }

    /// `scv/<stream>/status`: publish-subscribe, [`StreamStatus`] about once a second.
    pub fn status_service(&self) -> String {
        format!("scv/{}/status", self.0)
    }

    /// `scv/<stream>/<output>`: the service of one of a calibrated stream's image outputs.
    pub fn output_service(&self, output: ImageOutput) -> String {
        format!("scv/{}/{}", self.0, output.name())
    }
}

/// The image outputs a calibrated stream publishes besides disparity, each on its own service
/// (`scv/<stream>/<name>`) and computed only while it has a subscriber.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ImageOutput {
    /// `[f32]`, `width * height`: depth in the calibration's unit, NaN where invalid.
    Depth,
    /// `[u16]`, `width * height`: depth in millimetres, 0 where invalid.
    DepthMm,
    /// `[f32]`, `4 * width * height`: x, y, z (NaN where invalid) and the colour packed
    /// `0x00RRGGBB` in an f32's bits.
    Points,
    /// `[u8]`, `height * width * bytes_per_pixel`: the rectified left image in the frame's
    /// pixel format.
    RectifiedLeft,
    /// `[f32]`, `width * height`: the network's confidence in each pixel's disparity, 0..=1.
    Confidence,
}

impl ImageOutput {
    /// Every output, in the order of their [`DisparityHeader::outputs`] bits.
    pub const ALL: [Self; 5] = [
        Self::Depth,
        Self::DepthMm,
        Self::Points,
        Self::RectifiedLeft,
        Self::Confidence,
    ];

    /// The last part of the service name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Depth => "depth",
            Self::DepthMm => "depth_mm",
            Self::Points => "points",
            Self::RectifiedLeft => "rectified_left",
            Self::Confidence => "confidence",
        }
    }

    /// The [`DisparityHeader::outputs`] bit of this output.
    pub fn bit(self) -> u32 {
        match self {
            Self::Depth => OUTPUT_DEPTH,
            Self::DepthMm => OUTPUT_DEPTH_MM,
            Self::Points => OUTPUT_POINTS,
            Self::RectifiedLeft => OUTPUT_RECTIFIED_LEFT,
            Self::Confidence => OUTPUT_CONFIDENCE,
        }
    }
}

impl std::str::FromStr for ImageOutput {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|o| o.name() == s)
            .ok_or_else(|| {
                format!(
                    "{s:?} is not an output: depth, depth_mm, points, rectified_left or confidence"
                )
            })
    }
}

impl std::fmt::Display for StreamName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for StreamName {
    type Err = InvalidStreamName;

    fn from_str(value: &str) -> Result<Self, Self::Err> {
        Self::new(value)
    }
}

/// Extracts the stream from a service name `scv/<stream>/<kind>`.
pub fn stream_of_service(service_name: &str, kind: &str) -> Option<StreamName> {
    let rest = service_name.strip_prefix("scv/")?;
    let stream = rest.strip_suffix(kind)?.strip_suffix('/')?;
    StreamName::new(stream).ok()
}

/// The daemon's default largest frame side in pixels (`--max-width`, `--max-height`): a 2048 x
/// 2048 frame needs about 1.2 GB of daemon memory and grows the stream's segments to about
/// 0.3 GB, what a small robot computer can afford (docs/protocol.md, "Validation").
pub const DEFAULT_MAX_SIDE_PX: u32 = 2048;

/// Limits a daemon applies to incoming frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLimits {
    /// Largest accepted width in pixels.
    pub max_width: u32,
    /// Largest accepted height in pixels.
    pub max_height: u32,
}

impl Default for FrameLimits {
    fn default() -> Self {
        Self {
            max_width: DEFAULT_MAX_SIDE_PX,
            max_height: DEFAULT_MAX_SIDE_PX,
        }
    }
}

/// The geometry of a frame that passed validation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameGeometry {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes per row.
    pub row_stride_bytes: u32,
    /// Pixel format.
    pub pixel_format: PixelFormat,
    /// Offset of the right image in the payload.
    pub right_offset_bytes: usize,
}

impl FrameGeometry {
    /// Bytes of one image (`height * row_stride_bytes`).
    pub fn image_bytes(&self) -> usize {
        self.height as usize * self.row_stride_bytes as usize
    }

    /// Number of pixels of one image.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// Why a frame was rejected. Each variant has a stable [`FrameError::code`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The header's protocol version is not [`PROTOCOL_VERSION`].
    #[error(
        "protocol version {found} is not supported (this daemon speaks {PROTOCOL_VERSION} and \
         accepts frames of {PROTOCOL_VERSION_FRAMES_V1})"
    )]
    UnsupportedVersion {
        /// The version in the header.
        found: u32,
    },
    /// Width or height is zero.
    #[error("frame size {width}x{height} has a zero dimension")]
    ZeroDimension {
        /// Width in the header.
        width: u32,
        /// Height in the header.
        height: u32,
    },
    /// Width or height exceeds the daemon's limit.
    #[error("frame size {width}x{height} exceeds the limit {max_width}x{max_height}")]
    Oversized {
        /// Width in the header.
        width: u32,
        /// Height in the header.
        height: u32,
        /// The daemon's width limit.
        max_width: u32,
        /// The daemon's height limit.
        max_height: u32,
    },
    /// The pixel format is not one of [`PixelFormat`].
    #[error("pixel format {found} is unknown (1 = rgb8, 2 = bgr8, 3 = gray8)")]
    UnknownFormat {
        /// The wire value in the header.
        found: u32,
    },
    /// The row stride is shorter than a row of pixels.
    #[error(
        "row stride {row_stride_bytes} bytes is smaller than a row of {width} {format} pixels ({min_bytes} bytes)"
    )]
    StrideTooSmall {
        /// Stride in the header.
        row_stride_bytes: u32,
        /// Width in the header.
        width: u32,
        /// Pixel format name.
        format: &'static str,
        /// Smallest valid stride.
        min_bytes: u64,
    },
    /// Left and right images have different sizes.
    #[error("left image has {left_bytes} bytes but right image has {right_bytes} bytes")]
    LeftRightMismatch {
        /// Bytes before `right_offset_bytes`.
        left_bytes: u64,
        /// Bytes from `right_offset_bytes` to the end of the payload.
        right_bytes: u64,
    },
    /// The payload length disagrees with the header.
    #[error(
        "payload has {actual} bytes but the header describes {expected} (2 images of {height} rows x {row_stride_bytes} bytes)"
    )]
    PayloadLength {
        /// Payload bytes received.
        actual: u64,
        /// Bytes the header implies.
        expected: u64,
        /// Height in the header.
        height: u32,
        /// Stride in the header.
        row_stride_bytes: u32,
    },
    /// Flags this protocol version does not define.
    #[error("flags {flags:#x} contain unknown bits {unknown:#x}")]
    UnknownFlags {
        /// Flags in the header.
        flags: u32,
        /// The unknown bits.
        unknown: u32,
    },
    /// The stream field names another stream.
    #[error("frame names stream {found:?} but was sent on stream {expected:?}")]
    WrongStream {
        /// Stream named in the header.
        found: String,
        /// The service's stream.
        expected: String,
    },
    /// The sample's claimed length runs past the shared memory mapped for it: the length field
    /// the sender wrote into its segment does not match the memory it loaned.
    #[error(
        "the sample claims {claimed_bytes} payload bytes but only {mapped_bytes} bytes of shared memory are mapped from its start (a forged or corrupt sample length)"
    )]
    OutsideMapping {
        /// Payload bytes the sample's length field claims.
        claimed_bytes: u64,
        /// Bytes mapped from the payload's start to the end of its mapping.
        mapped_bytes: u64,
    },
    /// A raw frame (flag bit 1) on a stream served without a calibration.
    #[error(
        "the frame is raw (flag bit 1) but stream {stream:?} is served without a calibration: \
         send rectified frames or start scvd serve with --calibration {stream}=FILE"
    )]
    RawWithoutCalibration {
        /// The stream.
        stream: String,
    },
    /// The frame's size is not the one the stream's calibration is for.
    #[error(
        "the frame is {width}x{height} but stream {stream:?}'s calibration {calibration} is for \
         {calibrated_width}x{calibrated_height} images"
    )]
    CalibrationSize {
        /// The stream.
        stream: String,
        /// The calibration file(s).
        calibration: String,
        /// Width in the header.
        width: u32,
        /// Height in the header.
        height: u32,
        /// The calibration's width.
        calibrated_width: u32,
        /// The calibration's height.
        calibrated_height: u32,
    },
    /// The sequence number did not increase.
    #[error(
        "sequence {sequence} does not follow the previous frame's {previous} (sequence went backwards)"
    )]
    SequenceBackwards {
        /// Sequence in the header.
        sequence: u64,
        /// Sequence of the previous frame of the same camera.
        previous: u64,
    },
}

impl FrameError {
    /// Stable numeric code carried in [`DisparityHeader::error_code`].
    pub fn code(&self) -> u32 {
        match self {
            Self::UnsupportedVersion { .. } => 1,
            Self::ZeroDimension { .. } => 2,
            Self::Oversized { .. } => 3,
            Self::UnknownFormat { .. } => 4,
            Self::StrideTooSmall { .. } => 5,
            Self::LeftRightMismatch { .. } => 6,
            Self::PayloadLength { .. } => 7,
            Self::UnknownFlags { .. } => 8,
            Self::WrongStream { .. } => 9,
            Self::SequenceBackwards { .. } => 10,
            Self::OutsideMapping { .. } => 11,
            Self::RawWithoutCalibration { .. } => 12,
            Self::CalibrationSize { .. } => 13,
        }
    }
}

/// Error code carried with [`AnswerStatus::EngineError`].
pub const ENGINE_ERROR_CODE: u32 = 100;

/// `error_code` of an `ok` answer whose matches say the left and right views are exchanged: most
/// textured pixels match better at negative disparities, which the network never searches. The
/// disparity is still published; it is not to be trusted.
pub const WARNING_VIEWS_SWAPPED: u32 = 201;

/// `error_code` of an `ok` answer whose matches are flat: nearly every pixel's candidates
/// correlate alike (one view without texture: a covered lens, a dead camera).
pub const WARNING_NO_TEXTURE: u32 = 202;

/// Checks a frame header against its payload length and the daemon's
/// limits. The sequence check needs the previous frame and is done by the
/// daemon ([`FrameError::SequenceBackwards`]).
pub fn validate_frame(
    header: &FrameHeader,
    payload_len: usize,
    stream: &StreamName,
    limits: &FrameLimits,
) -> Result<FrameGeometry, FrameError> {
    if header.protocol_version != PROTOCOL_VERSION
        && header.protocol_version != PROTOCOL_VERSION_FRAMES_V1
    {
        return Err(FrameError::UnsupportedVersion {
            found: header.protocol_version,
        });
    }
    if header.stream != [0; STREAM_NAME_CAPACITY] && header.stream != stream.to_field() {
        return Err(FrameError::WrongStream {
            found: read_padded(&header.stream),
            expected: stream.as_str().to_owned(),
        });
    }
    let unknown = header.flags & !KNOWN_FLAGS;
    if unknown != 0 {
        return Err(FrameError::UnknownFlags {
            flags: header.flags,
            unknown,
        });
    }
    let (width, height) = (header.width, header.height);
    if width == 0 || height == 0 {
        return Err(FrameError::ZeroDimension { width, height });
    }
    if width > limits.max_width || height > limits.max_height {
        return Err(FrameError::Oversized {
            width,
            height,
            max_width: limits.max_width,
            max_height: limits.max_height,
        });
    }
    let Some(pixel_format) = PixelFormat::from_wire(header.pixel_format) else {
        return Err(FrameError::UnknownFormat {
            found: header.pixel_format,
        });
    };
    let min_stride = u64::from(width) * pixel_format.bytes_per_pixel() as u64;
    if u64::from(header.row_stride_bytes) < min_stride {
        return Err(FrameError::StrideTooSmall {
            row_stride_bytes: header.row_stride_bytes,
            width,
            format: pixel_format.name(),
            min_bytes: min_stride,
        });
    }
    let payload = payload_len as u64;
    let left_bytes = header.right_offset_bytes.min(payload);
    let right_bytes = payload - left_bytes;
    if left_bytes != right_bytes {
        return Err(FrameError::LeftRightMismatch {
            left_bytes,
            right_bytes,
        });
    }
    let image_bytes = u64::from(height) * u64::from(header.row_stride_bytes);
    if left_bytes != image_bytes {
        return Err(FrameError::PayloadLength {
            actual: payload,
            expected: 2 * image_bytes,
            height,
            row_stride_bytes: header.row_stride_bytes,
        });
    }
    Ok(FrameGeometry {
        width,
        height,
        row_stride_bytes: header.row_stride_bytes,
        pixel_format,
        right_offset_bytes: left_bytes as usize,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good_header() -> FrameHeader {
        FrameHeader {
            pixel_format: PixelFormat::Rgb8.to_wire(),
            width: 4,
            height: 2,
            row_stride_bytes: 12,
            right_offset_bytes: 24,
            ..FrameHeader::default()
        }
    }

    fn stream() -> StreamName {
        StreamName::new("cam0").expect("valid name")
    }

    #[test]
    fn accepts_a_consistent_frame() {
        let geometry = validate_frame(&good_header(), 48, &stream(), &FrameLimits::default())
            .expect("valid frame");
        assert_eq!(geometry.right_offset_bytes, 24);
        assert_eq!(geometry.image_bytes(), 24);
    }

    #[test]
    fn names_each_problem() {
        let limits = FrameLimits {
            max_width: 8,
            max_height: 8,
        };
        let cases: Vec<(FrameHeader, usize, u32)> = vec![
            (
                FrameHeader {
                    protocol_version: 9,
                    ..good_header()
                },
                48,
                1,
            ),
            (
                FrameHeader {
                    width: 0,
                    ..good_header()
                },
                48,
                2,
            ),
            (
                FrameHeader {
                    width: 9,
                    row_stride_bytes: 27,
                    ..good_header()
                },
                48,
                3,
            ),
            (
                FrameHeader {
                    pixel_format: 77,
                    ..good_header()
                },
                48,
                4,
            ),
            (
                FrameHeader {
                    row_stride_bytes: 11,
                    ..good_header()
                },
                48,
                5,
            ),
            (good_header(), 40, 6),
            (
                FrameHeader {
                    right_offset_bytes: 20,
                    ..good_header()
                },
                40,
                7,
            ),
            (
                FrameHeader {
                    flags: 0x10,
                    ..good_header()
                },
                48,
                8,
            ),
            (
                FrameHeader {
                    stream: write_padded("other"),
                    ..good_header()
                },
                48,
                9,
            ),
        ];
        for (header, len, code) in cases {
            let err = validate_frame(&header, len, &stream(), &limits).expect_err("invalid");
            assert_eq!(err.code(), code, "{err}");
            assert!(!err.to_string().is_empty());
        }
    }

    #[test]
    fn stream_names_follow_the_rule() {
        assert!(StreamName::new("cam_0-left.x").is_ok());
        assert!(StreamName::new("").is_err());
        assert!(StreamName::new("a/b").is_err());
        assert!(StreamName::new(&"x".repeat(32)).is_err());
        let name = stream();
        assert_eq!(
            stream_of_service(&name.status_service(), "status"),
            Some(name)
        );
    }

    #[test]
    fn overwritten_sequences_are_the_open_interval_below_the_sequence() {
        let answer = |sequence, taken_sequence_delta| DisparityHeader {
            sequence,
            taken_sequence_delta,
            ..DisparityHeader::default()
        };
        assert_eq!(answer(5, 0).overwritten_sequences(), 5..5);
        assert_eq!(answer(5, 1).overwritten_sequences(), 5..5);
        assert_eq!(answer(5, 5).overwritten_sequences(), 1..5);
        assert_eq!(answer(10, 3).overwritten_sequences(), 8..10);
        // A header that claims more than the sequence allows stays in range.
        assert_eq!(answer(2, 9).overwritten_sequences(), 0..2);
        assert_eq!(answer(0, 9).overwritten_sequences(), 0..0);
        let far = answer(u64::MAX, u32::MAX).overwritten_sequences();
        assert_eq!(far.end - far.start, u64::from(u32::MAX) - 1);
    }

    #[test]
    fn padded_text_round_trips_and_truncates() {
        let field: [u8; 2] = write_padded("héllo");
        assert_eq!(read_padded(&field), "h");
        let mut header = DisparityHeader::default();
        header.set_message("bad stride");
        assert_eq!(header.message_text(), "bad stride");
    }
}
