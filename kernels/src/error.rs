//! Error types: one enum per boundary (weights, images, inference).

use std::path::PathBuf;

/// Why a weights file could not be loaded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WeightsError {
    /// The file could not be opened, mapped or read.
    #[error("cannot read weights file: {source} (file: {path})")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The path names a directory (or something else that is not a file).
    #[error("cannot read weights file: {path} is not a file (a directory?)")]
    NotAFile {
        /// The path.
        path: PathBuf,
    },
    /// The file is shorter than its header says.
    #[error(
        "weights file is truncated: {what} needs {expected} bytes, found {found} (file: {path})"
    )]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Bytes needed.
        expected: u64,
        /// Bytes present.
        found: u64,
        /// The file.
        path: PathBuf,
    },
    /// The JSON header is malformed.
    #[error("weights header is not valid safetensors JSON: {reason} (file: {path})")]
    Header {
        /// What is wrong.
        reason: String,
        /// The file.
        path: PathBuf,
    },
    /// A `__metadata__` entry is missing or has the wrong value.
    #[error("metadata {key:?} is {found}, expected {expected} (file: {path})")]
    Metadata {
        /// The metadata key.
        key: String,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
        /// The file.
        path: PathBuf,
    },
    /// The configuration in the metadata is invalid.
    #[error("config.{key} is invalid: {reason} (file: {path})")]
    Config {
        /// The configuration key.
        key: String,
        /// What is wrong.
        reason: String,
        /// The file.
        path: PathBuf,
    },
    /// A tensor has a dtype other than F32.
    #[error("tensor {name:?} has dtype {found}, expected F32 (file: {path})")]
    Dtype {
        /// The tensor.
        name: String,
        /// The dtype found.
        found: String,
        /// The file.
        path: PathBuf,
    },
    /// A tensor's shape does not match the configuration.
    #[error("tensor {name:?} has shape {found:?}, expected {expected:?} (file: {path})")]
    Shape {
        /// The tensor.
        name: String,
        /// The shape implied by the configuration.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
        /// The file.
        path: PathBuf,
    },
    /// A tensor's byte range is inconsistent with its shape, out of bounds, or overlaps another.
    #[error("tensor {name:?} has data offsets [{begin}, {end}): {reason} (file: {path})")]
    Offsets {
        /// The tensor.
        name: String,
        /// First byte (relative to the data section).
        begin: u64,
        /// One past the last byte.
        end: u64,
        /// What is wrong.
        reason: String,
        /// The file.
        path: PathBuf,
    },
    /// A tensor's data does not start at a 4-byte-aligned file offset.
    #[error(
        "tensor {name:?} starts at file offset {file_offset}, not 4-byte aligned (file: {path})"
    )]
    Misaligned {
        /// The tensor.
        name: String,
        /// Its absolute file offset.
        file_offset: u64,
        /// The file.
        path: PathBuf,
    },
    /// A tensor the network needs is not in the file.
    #[error("tensor {name:?} is missing, expected shape {expected:?} (file: {path})")]
    Missing {
        /// The tensor.
        name: String,
        /// Its expected shape.
        expected: Vec<usize>,
        /// The file.
        path: PathBuf,
    },
    /// The file holds a tensor the network does not use.
    #[error("tensor {name:?} is not part of the network (file: {path})")]
    Unexpected {
        /// The tensor.
        name: String,
        /// The file.
        path: PathBuf,
    },
    /// A tensor holds NaN or infinity.
    #[error("tensor {name:?} holds a non-finite value at index {index} (file: {path})")]
    NonFinite {
        /// The tensor.
        name: String,
        /// Flat index of the first bad value.
        index: usize,
        /// The file.
        path: PathBuf,
    },
}

/// Why an image description was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ImageError {
    /// Width or height is zero.
    #[error("image is {width}x{height}; both sides must be at least 1")]
    Empty {
        /// Width in pixels.
        width: usize,
        /// Height in pixels.
        height: usize,
    },
    /// The row stride is smaller than one row of pixels.
    #[error(
        "row stride {row_stride_bytes} bytes is smaller than a row of {width} pixels ({row_bytes} bytes)"
    )]
    Stride {
        /// Given stride.
        row_stride_bytes: usize,
        /// Width in pixels.
        width: usize,
        /// Bytes one row needs.
        row_bytes: usize,
    },
    /// The buffer is too short for the described image.
    #[error(
        "image buffer holds {found} bytes, a {width}x{height} image with stride {row_stride_bytes} needs {expected}"
    )]
    TooShort {
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        found: usize,
        /// Width.
        width: usize,
        /// Height.
        height: usize,
        /// Row stride.
        row_stride_bytes: usize,
    },
}

/// Text that is not an input scale ([`crate::InputScale`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("input scale {text:?} is not a multiple of 0.25 from 1 to 4 (e.g. 1, 1.5, 2)")]
pub struct InputScaleError {
    /// The text given.
    pub text: String,
}

/// Why an engine could not be created.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EngineError {
    /// The requested instruction set is not available on this CPU.
    #[error("instruction set {isa} is not available on this CPU (available: {available})")]
    IsaUnavailable {
        /// The requested ISA.
        isa: crate::Isa,
        /// The ISAs this machine has.
        available: String,
    },
    /// `SCV_ISA` holds an unknown name.
    #[error("SCV_ISA={value:?} is not one of scalar, avx2, avx512")]
    IsaEnv {
        /// The value found.
        value: String,
    },
    /// The thread pool could not be built.
    #[error("cannot build the kernel thread pool: {0}")]
    ThreadPool(#[from] rayon::ThreadPoolBuildError),
    /// The model lacks a tensor its configuration needs, or holds one at another shape.
    #[error("cannot pack the model's weights: {0}")]
    Weights(Box<WeightsError>),
    /// More sub-pixel refinement steps than the refinement allows.
    #[error("{iters} sub-pixel refinement steps asked for; the most is {max}")]
    RefineIters {
        /// Steps asked for.
        iters: usize,
        /// The most allowed.
        max: usize,
    },
}

impl From<WeightsError> for EngineError {
    fn from(err: WeightsError) -> Self {
        Self::Weights(Box::new(err))
    }
}

/// Why one inference call failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum InferError {
    /// The sub-pixel refinement refused the frame.
    #[error("cannot refine the disparity: {0}")]
    Refine(#[from] crate::refine::RefineError),
    /// Left and right images differ in size.
    #[error(
        "left image is {left_width}x{left_height}, right image is {right_width}x{right_height}; they must match"
    )]
    SizeMismatch {
        /// Left width.
        left_width: usize,
        /// Left height.
        left_height: usize,
        /// Right width.
        right_width: usize,
        /// Right height.
        right_height: usize,
    },
    /// The input resized for the network is too large to describe ([`crate::InputScale`]).
    #[error("the input resized for the network's input scale is not a valid image: {0}")]
    Upsampled(#[from] ImageError),
    /// At this input scale the frame would exceed the network grid's largest side.
    #[error(
        "a {width}x{height} frame at input scale {scale} needs a {scaled_width}x{scaled_height} network grid; its sides may be at most {max} px (use a smaller scale or frame)"
    )]
    ResizedTooLarge {
        /// Frame width.
        width: usize,
        /// Frame height.
        height: usize,
        /// The engine's input scale.
        scale: crate::InputScale,
        /// Width on the network's grid.
        scaled_width: usize,
        /// Height on the network's grid.
        scaled_height: usize,
        /// [`crate::MAX_RESIZED_SIDE_PX`].
        max: usize,
    },
    /// The output slice has the wrong length.
    #[error("output buffer holds {found} values, expected width*height = {expected}")]
    OutputLength {
        /// Values needed.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// The warm-start state is for another frame size or model.
    #[error(
        "warm-start state is for a {found_width}x{found_height} quarter grid with {found_hidden} hidden channels, this frame needs {expected_width}x{expected_height} with {expected_hidden}"
    )]
    WarmState {
        /// Quarter width needed.
        expected_width: usize,
        /// Quarter height needed.
        expected_height: usize,
        /// Hidden channels needed.
        expected_hidden: usize,
        /// Quarter width of the state.
        found_width: usize,
        /// Quarter height of the state.
        found_height: usize,
        /// Hidden channels of the state.
        found_hidden: usize,
    },
    /// `WarmStart::Previous` was asked for but there is no previous frame of this size.
    #[error(
        "warm start from the previous frame asked for, but no previous {width}x{height} frame was run"
    )]
    NoPreviousState {
        /// Width of this frame.
        width: usize,
        /// Height of this frame.
        height: usize,
    },
    /// A confidence was asked for a frame the engine has not just run.
    #[error(
        "the confidence of a {width}x{height} answer needs that frame's cost volume, and the engine's last frame is not {width}x{height}"
    )]
    NoFrameToRate {
        /// Width of the answer.
        width: usize,
        /// Height of the answer.
        height: usize,
    },
    /// Iteration count out of range.
    #[error("iters = {iters} is out of range 1..={max}")]
    Iters {
        /// Requested.
        iters: usize,
        /// Maximum supported.
        max: usize,
    },
}
