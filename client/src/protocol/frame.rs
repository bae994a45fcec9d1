//! Frame validation: the limits a daemon applies, the geometry of a frame that passed, and
//! every reason a frame is refused with its wire code.

use super::*;

/// The daemon's default largest frame side in pixels (`--max-width`, `--max-height`): the
/// largest frame whose daemon memory and segments a small robot computer can afford
/// (docs/protocol.md, "Validation", has the footprint).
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
