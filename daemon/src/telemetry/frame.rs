//! [`FrameView`]: one frame as the engine and the stream worker see it, and
//! the copy of it into a pooled [`FrameRecord`] — the single call the
//! inference side makes per frame ([`TelemetryHandle::submit_frame`]).

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use scv_kernels::{ImageRef, InferReport, Internals};

use super::TelemetryHandle;
use super::record::{Calibration, FrameRecord, RecordError, StageTimings};

/// Borrowed views of everything logged about one frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    pub stream: &'a str,
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` nanoseconds; 0 when unknown.
    pub capture_time_nanos: u64,
    pub left: ImageRef<'a>,
    pub right: ImageRef<'a>,
    /// Full-resolution disparity, `height x width`, pixels.
    pub disparity: &'a [f32],
    /// Ground-truth disparity of the same size (synthetic streams).
    pub ground_truth: Option<&'a [f32]>,
    pub report: &'a InferReport,
    /// The engine's internals, when this frame captured them.
    pub internals: Option<&'a Internals>,
    /// Pyramid levels of the encoded costs (the model's `levels`).
    pub levels: usize,
    /// The model's `max_disparity_px` (fixes the disparity colour range).
    pub max_disparity_px: f32,
    pub warm: bool,
    /// Why the warm state was reset (cold frames).
    pub reset_reason: Option<&'static str>,
    /// Shared-memory receive and publish time (serve).
    pub transport: Option<Duration>,
    /// Frame time as the caller sees it (e.g. receive to publish); defaults
    /// to the engine's total.
    pub total: Option<Duration>,
    pub calibration: Option<Calibration>,
}

fn copy_image(dst: &mut super::record::Image8, src: &ImageRef<'_>) -> Result<(), RecordError> {
    dst.set(
        src.bytes(),
        src.width(),
        src.height(),
        src.row_stride_bytes(),
        src.format(),
    )
}

/// Which of a frame's images and maps a record takes ([`FrameRecord::fill`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameContent {
    /// The input images, the disparity and the ground truth: the frame's every map.
    Everything,
    /// Of the maps only the disparity (over `--rerun-cpu-limit`).
    DisparityOnly,
    /// No image or map (frames off the `--rerun-images-every` cadence).
    ScalarsOnly,
}

impl FrameRecord {
    /// Copies `frame` into this record: its images and maps as `content` says, the engine's
    /// internals when `frame.internals` is set, and always its timings and state.
    pub fn fill(
        &mut self,
        frame: &FrameView<'_>,
        content: FrameContent,
    ) -> Result<(), RecordError> {
        self.set_stream(frame.stream);
        self.sequence = frame.sequence;
        self.capture_time_nanos = frame.capture_time_nanos;
        let (width, height) = (frame.left.width(), frame.left.height());
        if content == FrameContent::Everything {
            copy_image(&mut self.left, &frame.left)?;
            copy_image(&mut self.right, &frame.right)?;
            if let Some(gt) = frame.ground_truth {
                self.ground_truth.set(1, height, width, gt)?;
            }
        }
        if content != FrameContent::ScalarsOnly {
            self.disparity.set(1, height, width, frame.disparity)?;
        }
        self.disparity_only = content == FrameContent::DisparityOnly;
        self.calibration = frame.calibration;
        self.max_disparity_px = frame.max_disparity_px;
        self.set_residuals(frame.report.residuals());
        let t = &frame.report.timings;
        self.timings = StageTimings {
            encoder: Some(t.resample + t.encode + t.context),
            cost_volume: Some(t.cost_volume),
            iterations: Some(t.iterations),
            upsampling: Some(t.upsample),
            refinement: (t.refine > std::time::Duration::ZERO).then_some(t.refine),
            transport: frame.transport,
            total: Some(frame.total.unwrap_or(t.total)),
        };
        self.warm = frame.warm;
        self.reset_reason = frame.reset_reason;
        if let Some(internals) = frame.internals {
            self.fill_internals(internals, frame.levels)?;
        }
        Ok(())
    }

    fn fill_internals(&mut self, internals: &Internals, levels: usize) -> Result<(), RecordError> {
        let (h, w) = (internals.quarter_height, internals.quarter_width);
        let plane = h * w;
        if plane == 0 {
            return Ok(());
        }
        let out = &mut self.internals;
        if !internals.topk_cost.is_empty() {
            let k = internals.topk_cost.len() / plane;
            out.topk_cost.set(k, h, w, &internals.topk_cost)?;
        }
        if !internals.topk_disp.is_empty() {
            let k = internals.topk_disp.len() / plane;
            out.topk_disparity.set(k, h, w, &internals.topk_disp)?;
        }
        if !internals.encoded_cost.is_empty() {
            let c = internals.encoded_cost.len() / plane;
            out.encoded_cost.set(c, h, w, &internals.encoded_cost)?;
            out.encoded_cost_iteration =
                u32::try_from(internals.encoded_cost_iteration).unwrap_or(0);
            out.encoded_cost_levels = u32::try_from(levels).unwrap_or(0);
        }
        if !internals.disp_iters.is_empty() {
            out.iteration_disparity.set_from_planes(
                h,
                w,
                internals.disp_iters.iter().map(Vec::as_slice),
            )?;
        }
        Ok(())
    }
}

impl TelemetryHandle {
    /// Copies `frame` into a pooled record and queues it; never blocks. While the logging is
    /// over `--rerun-cpu-limit`, the input images, the ground truth and the internals are left
    /// out and of the maps only the disparity is taken (counted as a thinned frame). Returns
    /// whether it was queued (false: dropped and counted, or a size mismatch, which is logged
    /// as a text entry of the stream).
    ///
    /// Call it once per frame of a stream, right after the engine's work on it: the time from
    /// one call's end to the next call's end, less the next frame's engine time and this
    /// hand-off, is what the limit takes as the engine's idle time; the hand-off itself counts
    /// as logging CPU. Without a limit none of this is measured.
    pub fn submit_frame(&self, frame: &FrameView<'_>) -> bool {
        if !self.cadence.limited {
            return self.queue_frame(frame);
        }
        let handoff_start = Instant::now();
        let queued = self.queue_frame(frame);
        let now = Instant::now();
        let handoff = now.saturating_duration_since(handoff_start);
        self.shared.handoff_nanos.fetch_add(
            u64::try_from(handoff.as_nanos()).unwrap_or(u64::MAX),
            Ordering::Relaxed,
        );
        let busy = frame.report.timings.total + handoff;
        if let Ok(mut idle) = self.shared.engine_idle.lock() {
            idle.frame_done(frame.stream, busy, now);
        }
        queued
    }

    fn queue_frame(&self, frame: &FrameView<'_>) -> bool {
        let Some(mut record) = self.record() else {
            return false;
        };
        let images = self.wants_images(frame.sequence);
        let mut frame = *frame;
        let thinned = (images || frame.internals.is_some()) && self.thins_frames();
        let content = match (images, thinned) {
            (false, _) => FrameContent::ScalarsOnly,
            (true, false) => FrameContent::Everything,
            // The disparity, the service's output, stays on every frame of the cadence.
            (true, true) => FrameContent::DisparityOnly,
        };
        if thinned {
            frame.internals = None;
        }
        let filled = record.fill(&frame, content);
        if let Err(err) = filled {
            self.shared.give_back(record);
            self.log_text(
                Some(frame.stream),
                "ERROR",
                format!("frame {}: not logged: {err}", frame.sequence),
            );
            return false;
        }
        let queued = self.submit(record);
        if queued && thinned {
            self.shared.thinned.fetch_add(1, Ordering::Relaxed);
        }
        queued
    }
}
