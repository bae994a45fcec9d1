//! [`FrameRecord`]: everything the Rerun thread logs about one frame, in
//! buffers that are reused from frame to frame.
//!
//! The inference side fills a record with plain copies (`set_*` methods that
//! copy into buffers kept at the last frame's size, with the kernels' streaming
//! copy: non-temporal stores that leave the inference core's caches alone; once
//! a record has seen a frame of a size it never allocates again for that size)
//! and hands it to
//! [`super::Telemetry::submit`]. All conversion (JPEG, quantisation,
//! confidence, depth, point clouds) happens on the `scv-rerun` thread.

use std::time::Duration;

use scv_kernels::PixelFormat;
use scv_kernels::maps::MapKernels;

/// Gives `buf` exactly `len` elements: nothing to do when a frame has the size of the last one
/// (the usual case), so the copy that follows writes the buffer only once.
fn fit<T: Copy + Default>(buf: &mut Vec<T>, len: usize) {
    if buf.len() != len {
        buf.resize(len, T::default());
    }
}

/// Why a record could not take a buffer.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum RecordError {
    /// The slice is shorter than the stated size requires.
    #[error("{what} needs {needed} elements for its stated size, got {actual}")]
    TooShort {
        what: &'static str,
        needed: usize,
        actual: usize,
    },
    /// A size is zero or overflows.
    #[error("{what} has an invalid size {dims:?}")]
    InvalidSize {
        what: &'static str,
        dims: [usize; 3],
    },
}

/// A tightly packed 8-bit image (rows without padding).
#[derive(Debug, Default)]
pub struct Image8 {
    width: usize,
    height: usize,
    format: Option<PixelFormat>,
    data: Vec<u8>,
}

impl Image8 {
    /// Copies an image with any row stride (in bytes) into this buffer.
    pub fn set(
        &mut self,
        bytes: &[u8],
        width: usize,
        height: usize,
        row_stride_bytes: usize,
        format: PixelFormat,
    ) -> Result<(), RecordError> {
        let row = width
            .checked_mul(format.bytes_per_pixel())
            .filter(|&r| r > 0 && height > 0 && row_stride_bytes >= r)
            .ok_or(RecordError::InvalidSize {
                what: "image",
                dims: [height, width, row_stride_bytes],
            })?;
        let needed = row_stride_bytes * (height - 1) + row;
        if bytes.len() < needed {
            return Err(RecordError::TooShort {
                what: "image",
                needed,
                actual: bytes.len(),
            });
        }
        let copier = MapKernels::new();
        fit(&mut self.data, row * height);
        if row_stride_bytes == row {
            copier.copy_u8(&bytes[..needed], &mut self.data).ok();
        } else {
            for (line, out) in bytes
                .chunks(row_stride_bytes)
                .zip(self.data.chunks_exact_mut(row))
            {
                // Whole rows on both sides: the lengths agree.
                copier.copy_u8(&line[..row], out).ok();
            }
        }
        self.width = width;
        self.height = height;
        self.format = Some(format);
        Ok(())
    }

    /// Forgets the image (keeps the buffer).
    pub fn clear(&mut self) {
        self.format = None;
    }

    /// `(bytes, width, height, format)` when an image is set.
    pub fn get(&self) -> Option<(&[u8], usize, usize, PixelFormat)> {
        self.format
            .map(|f| (self.data.as_slice(), self.width, self.height, f))
    }
}

/// `planes` f32 planes of `height x width`, plane-major (`[planes, height, width]`).
#[derive(Debug, Default)]
pub struct Planes {
    dims: [usize; 3],
    present: bool,
    data: Vec<f32>,
}

impl Planes {
    /// Copies `[planes, height, width]` values.
    pub fn set(
        &mut self,
        planes: usize,
        height: usize,
        width: usize,
        values: &[f32],
    ) -> Result<(), RecordError> {
        let dims = [planes, height, width];
        let needed = planes
            .checked_mul(height)
            .and_then(|n| n.checked_mul(width))
            .filter(|&n| n > 0)
            .ok_or(RecordError::InvalidSize {
                what: "planes",
                dims,
            })?;
        let Some(values) = values.get(..needed) else {
            return Err(RecordError::TooShort {
                what: "planes",
                needed,
                actual: values.len(),
            });
        };
        fit(&mut self.data, needed);
        // Equal lengths, which is all the copy checks.
        MapKernels::new().copy_f32(values, &mut self.data).ok();
        self.dims = dims;
        self.present = true;
        Ok(())
    }

    /// Copies planes one at a time (e.g. per-iteration disparities that live
    /// in separate buffers); every plane must hold `height * width` values.
    pub fn set_from_planes<'a>(
        &mut self,
        height: usize,
        width: usize,
        planes: impl IntoIterator<Item = &'a [f32]>,
    ) -> Result<(), RecordError> {
        let plane_len =
            height
                .checked_mul(width)
                .filter(|&n| n > 0)
                .ok_or(RecordError::InvalidSize {
                    what: "plane",
                    dims: [0, height, width],
                })?;
        self.data.clear();
        self.present = false;
        let mut count = 0;
        for plane in planes {
            let Some(plane) = plane.get(..plane_len) else {
                return Err(RecordError::TooShort {
                    what: "plane",
                    needed: plane_len,
                    actual: plane.len(),
                });
            };
            self.data.extend_from_slice(plane);
            count += 1;
        }
        if count == 0 {
            return Err(RecordError::InvalidSize {
                what: "planes",
                dims: [0, height, width],
            });
        }
        self.dims = [count, height, width];
        self.present = true;
        Ok(())
    }

    /// Forgets the values (keeps the buffer).
    pub fn clear(&mut self) {
        self.present = false;
    }

    /// `([planes, height, width], values)` when set.
    pub fn get(&self) -> Option<([usize; 3], &[f32])> {
        self.present.then_some((self.dims, self.data.as_slice()))
    }
}

/// Rectified-pair calibration, in the full-resolution image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub focal_length_px: f32,
    pub principal_point_px: [f32; 2],
    pub baseline_meters: f32,
    /// The disparity of a point at infinity, the rectified principal points' `cx − right_cx`
    /// (0 for `CALIB_ZERO_DISPARITY` rigs): depth is `f·B / (d − disparity_offset_px)`.
    pub disparity_offset_px: f32,
}

/// Per-stage wall times of one frame; `None` for a stage that did not run or
/// was not measured.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageTimings {
    pub encoder: Option<Duration>,
    pub cost_volume: Option<Duration>,
    pub iterations: Option<Duration>,
    pub upsampling: Option<Duration>,
    /// The full-resolution sub-pixel refinement.
    pub refinement: Option<Duration>,
    /// Shared-memory receive plus publish (serve only).
    pub transport: Option<Duration>,
    /// The whole frame as the caller sees it.
    pub total: Option<Duration>,
}

impl StageTimings {
    /// `(series name, time)` for every stage, in a fixed order.
    pub fn named(&self) -> [(&'static str, Option<Duration>); 7] {
        [
            ("encoder", self.encoder),
            ("cost_volume", self.cost_volume),
            ("iterations", self.iterations),
            ("upsampling", self.upsampling),
            ("refinement", self.refinement),
            ("transport", self.transport),
            ("total", self.total),
        ]
    }
}

/// The network internals of one frame (filled only on frames where
/// [`super::Telemetry::wants_internals`] said so and the engine captured them).
#[derive(Debug, Default)]
pub struct InternalsRecord {
    /// Top-K candidate disparities, `[K, h, w]`, in quarter-resolution pixels.
    pub topk_disparity: Planes,
    /// Their costs, `[K, h, w]`, sorted descending along K.
    pub topk_cost: Planes,
    /// The encoded displacement features `[levels * bins, h, w]` of one iteration.
    pub encoded_cost: Planes,
    /// Which iteration (1-based) `encoded_cost` belongs to.
    pub encoded_cost_iteration: u32,
    /// Pyramid levels `L` of `encoded_cost` (its bins per level are
    /// `channels / levels`); 0 means "treat as one level".
    pub encoded_cost_levels: u32,
    /// Quarter-resolution disparity after each GRU iteration, `[N, h, w]`.
    pub iteration_disparity: Planes,
}

impl InternalsRecord {
    fn clear(&mut self) {
        self.topk_disparity.clear();
        self.topk_cost.clear();
        self.encoded_cost.clear();
        self.iteration_disparity.clear();
        self.encoded_cost_iteration = 0;
        self.encoded_cost_levels = 0;
    }

    /// Whether any internal was set.
    pub fn any(&self) -> bool {
        self.topk_disparity.get().is_some()
            || self.topk_cost.get().is_some()
            || self.encoded_cost.get().is_some()
            || self.iteration_disparity.get().is_some()
    }
}

/// Everything logged about one frame of one stream.
///
/// Taken from the pool with [`super::Telemetry::record`], filled, and given
/// back with [`super::Telemetry::submit`]. A taken record is already cleared.
#[derive(Debug, Default)]
pub struct FrameRecord {
    /// Stream name; entities are logged under `/<stream>/...`.
    pub stream: String,
    /// The frame sequence number (the `frame` timeline).
    pub sequence: u64,
    /// Capture time, `CLOCK_MONOTONIC` nanoseconds as in the wire protocol
    /// (the `capture_time` duration timeline); 0 when unknown (then only
    /// `frame` is set).
    pub capture_time_nanos: u64,
    pub left: Image8,
    pub right: Image8,
    /// Full-resolution disparity `[1, H, W]` in pixels.
    pub disparity: Planes,
    /// Ground-truth disparity `[1, H, W]` (non-finite or negative: unknown).
    pub ground_truth: Planes,
    /// Calibration of this stream, if known (falls back to `--rerun-calibration`).
    pub calibration: Option<Calibration>,
    /// Largest disparity the model searches, in full-resolution pixels (fixes
    /// the colour range of the disparity image); 0 uses 192.
    pub max_disparity_px: f32,
    pub internals: InternalsRecord,
    /// Mean |ΔD| of each iteration (quarter-resolution pixels).
    pub residuals: Vec<f32>,
    pub timings: StageTimings,
    /// Whether the frame started from the previous frame's state.
    pub warm: bool,
    /// Why the stream's warm state was reset before this frame (cold frames).
    pub reset_reason: Option<&'static str>,
    /// Logged over `--rerun-cpu-limit`: of the maps only the disparity (no error map, depth or
    /// point cloud, and it is not kept for a ground truth that arrives later).
    pub disparity_only: bool,
}

impl FrameRecord {
    /// Copies the stream name without reallocating when it fits.
    pub fn set_stream(&mut self, stream: &str) {
        self.stream.clear();
        self.stream.push_str(stream);
    }

    /// Copies the per-iteration residuals.
    pub fn set_residuals(&mut self, residuals: &[f32]) {
        self.residuals.clear();
        self.residuals.extend_from_slice(residuals);
    }

    /// Resets every field, keeping the buffers.
    pub fn clear(&mut self) {
        self.stream.clear();
        self.sequence = 0;
        self.capture_time_nanos = 0;
        self.left.clear();
        self.right.clear();
        self.disparity.clear();
        self.ground_truth.clear();
        self.calibration = None;
        self.max_disparity_px = 0.0;
        self.internals.clear();
        self.residuals.clear();
        self.timings = StageTimings::default();
        self.warm = false;
        self.reset_reason = None;
        self.disparity_only = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_with_stride_is_packed() {
        let mut img = Image8::default();
        // 2x2 RGB with a stride of 8 bytes (2 bytes padding per row).
        let bytes = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12];
        img.set(&bytes, 2, 2, 8, PixelFormat::Rgb8).unwrap();
        let (data, w, h, f) = img.get().unwrap();
        assert_eq!((w, h, f), (2, 2, PixelFormat::Rgb8));
        assert_eq!(data, &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
    }

    #[test]
    fn short_inputs_are_rejected() {
        let mut img = Image8::default();
        assert!(matches!(
            img.set(&[0; 5], 2, 1, 6, PixelFormat::Rgb8),
            Err(RecordError::TooShort { needed: 6, .. })
        ));
        let mut planes = Planes::default();
        assert!(planes.set(2, 2, 2, &[0.0; 7]).is_err());
        assert!(planes.set(0, 2, 2, &[]).is_err());
        assert!(planes.get().is_none());
    }

    #[test]
    fn buffers_are_reused_after_clear() {
        let mut rec = FrameRecord::default();
        rec.disparity.set(1, 4, 4, &[1.0; 16]).unwrap();
        let ptr = rec.disparity.get().unwrap().1.as_ptr();
        rec.clear();
        assert!(rec.disparity.get().is_none());
        rec.disparity.set(1, 4, 4, &[2.0; 16]).unwrap();
        assert_eq!(rec.disparity.get().unwrap().1.as_ptr(), ptr);
    }

    #[test]
    fn planes_from_separate_buffers() {
        let mut planes = Planes::default();
        let a = [1.0, 2.0];
        let b = [3.0, 4.0];
        planes
            .set_from_planes(1, 2, [a.as_slice(), b.as_slice()])
            .unwrap();
        assert_eq!(
            planes.get().unwrap(),
            ([2, 1, 2], [1.0, 2.0, 3.0, 4.0].as_slice())
        );
    }
}
