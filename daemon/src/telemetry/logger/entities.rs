//! What the logger logs of one frame: the input images, the disparity with its derived maps
//! (error, depth, point cloud), the network's internals and the per-frame scalars.

use std::time::Duration;

use rerun::datatypes::{ChannelDatatype, TensorBuffer, TensorData};

use super::super::maps::{
    DEPTH_STEPS_PER_METER, DISPARITY_STEPS_PER_PX, DepthRequest, MapRows, POINT_STRIDE,
    answer_confidence, blob, depth_image, depth_pinhole, dim_u32, dim_u64, encode_jpeg,
    frame_maps_into, point_cloud, tensor, to_f16,
};
use super::super::paths::StreamPaths;
use scv_kernels::PixelFormat;

use super::super::record::FrameRecord;
use super::*;

impl Logger {
    pub(super) fn log_frame(&mut self, record: &FrameRecord) {
        let paths = self.stream_paths(&record.stream);
        self.set_frame_time(record.sequence, record.capture_time_nanos);

        self.log_images(&paths, record);
        self.log_disparity(&paths, record);
        self.log_internals(&paths, record);
        self.log_scalars(&paths, record);
        self.report_drops();
    }

    fn log_images(&mut self, paths: &StreamPaths, record: &FrameRecord) {
        let sides: [(&str, &str, _, ImageSlot); 2] = [
            ("left", &paths.input_left, &record.left, |maps| {
                &mut maps.left
            }),
            ("right", &paths.input_right, &record.right, |maps| {
                &mut maps.right
            }),
        ];
        for (side, path, image, slot) in sides {
            let Some((data, width, height, format)) = image.get() else {
                continue;
            };
            if self.options.image_codec == super::super::ImageCodec::Raw {
                let color_model = match format {
                    PixelFormat::Gray8 => rerun::ColorModel::L,
                    PixelFormat::Rgb8 => rerun::ColorModel::RGB,
                    PixelFormat::Bgr8 => rerun::ColorModel::BGR,
                };
                self.log(
                    path,
                    &rerun::Image::from_color_model_and_bytes(
                        data.to_vec(),
                        [dim_u32(width), dim_u32(height)],
                        color_model,
                        rerun::ChannelDatatype::U8,
                    ),
                );
                continue;
            }
            let Some(state) = self.streams.get_mut(&record.stream) else {
                return;
            };
            let batch = batch_in(
                slot(&mut state.maps),
                path,
                rerun::EncodedImage::descriptor_blob,
                <rerun::components::Blob as rerun::Loggable>::arrow_datatype,
            );
            let fields =
                rerun::EncodedImage::update_fields().with_media_type(rerun::MediaType::JPEG);
            let jpeg = &mut self.jpeg;
            // The encoder appends the file to the batch's bytes.
            let (encoded, sent) = batch.push_row_with(
                &self.rec,
                self.rec.now(),
                &fields,
                self.jpeg_capacity,
                |bytes| {
                    let start = bytes.len();
                    let encoded = encode_jpeg(jpeg, data, width, height, format, bytes);
                    encoded.map(|()| bytes.len() - start)
                },
            );
            if let Err(err) = sent {
                count_failure(&self.shared, &err);
            }
            match encoded {
                Ok(len) => {
                    // A little headroom: the next frame's JPEG is rarely much larger.
                    self.jpeg_capacity = len + len / 8 + 4096;
                }
                Err(err) => self.log(
                    &paths.log,
                    &rerun::TextLog::new(format!(
                        "JPEG encoding of the {side} image failed: {err}"
                    ))
                    .with_level(rerun::TextLogLevel::ERROR),
                ),
            }
        }
    }

    fn log_disparity(&mut self, paths: &StreamPaths, record: &FrameRecord) {
        let Some(([_, height, width], disparity)) = record.disparity.get() else {
            return;
        };
        let resolution = [dim_u32(width), dim_u32(height)];
        let max_disparity = if record.max_disparity_px > 0.0 {
            record.max_disparity_px
        } else {
            DEFAULT_MAX_DISPARITY_PX
        };
        // A thinned frame (its record took no ground truth): no depth, and its disparity is
        // not kept for a ground truth that arrives later.
        let light = record.disparity_only;
        let truth = record
            .ground_truth
            .get()
            .filter(|&([_, gh, gw], _)| (gh, gw) == (height, width))
            .map(|(_, gt)| gt);
        let calibration = if light {
            None
        } else {
            record.calibration.or(self.options.calibration)
        };
        let stride = self.options.depth_stride.max(1);
        let depth = calibration.map(|c| DepthRequest {
            stride,
            focal_baseline: c.focal_length_px * c.baseline_meters,
            disparity_offset_px: c.disparity_offset_px,
        });
        // One pass over the disparity for all its maps, written straight into the rows of the
        // stream's batches: each piece is read from memory once.
        let (disparity_path, error_path, depth_path) =
            (&paths.disparity, &paths.error, &paths.depth);
        let Some(state) = self.streams.get_mut(&record.stream) else {
            return;
        };
        let time = self.rec.now();
        let n = width * height;
        let (depth_width, depth_height) = (width.div_ceil(stride), height.div_ceil(stride));
        let disparity_fields = rerun::DepthImage::update_fields()
            .with_format(rerun::components::ImageFormat::depth(
                resolution,
                ChannelDatatype::U16,
            ))
            .with_meter(DISPARITY_STEPS_PER_PX)
            .with_colormap(rerun::components::Colormap::Turbo)
            .with_depth_range([0.0, f64::from(max_disparity * DISPARITY_STEPS_PER_PX)]);
        let (quantized, disparity_sent) = depth_buffer_batch(
            &mut state.maps.disparity,
            disparity_path,
        )
        .push_row(&self.rec, time.clone(), &disparity_fields, n);
        let (error_row, error_sent) =
            match truth {
                Some(_) => {
                    let (row, sent) = depth_buffer_batch(&mut state.maps.error, error_path)
                        .push_row(&self.rec, time.clone(), &error_fields(resolution), n);
                    (Some(row), sent)
                }
                None => (None, Ok(())),
            };
        let (depth_row, depth_sent) =
            match depth {
                Some(request) => {
                    // Depth beyond half the focal length times the baseline (disparity under 2 px)
                    // or 65 m (u16 millimetres) is past the colour range.
                    let far_mm = (f64::from(request.focal_baseline) / 2.0).min(65.0)
                        * f64::from(DEPTH_STEPS_PER_METER);
                    let fields = rerun::DepthImage::update_fields()
                        .with_format(rerun::components::ImageFormat::depth(
                            [dim_u32(depth_width), dim_u32(depth_height)],
                            ChannelDatatype::U16,
                        ))
                        .with_meter(DEPTH_STEPS_PER_METER)
                        .with_colormap(rerun::components::Colormap::Turbo)
                        .with_depth_range([0.0, far_mm]);
                    let (row, sent) = depth_buffer_batch(&mut state.maps.depth, depth_path)
                        .push_row(&self.rec, time, &fields, depth_width * depth_height);
                    (Some(row), sent)
                }
                None => (None, Ok(())),
            };
        let rows = MapRows {
            quantized: Some(quantized),
            error: error_row,
            depth: depth_row,
        };
        let error_stats = frame_maps_into(&self.maps, disparity, width, truth, depth, rows);
        for sent in [disparity_sent, error_sent, depth_sent] {
            if let Err(err) = sent {
                count_failure(&self.shared, &err);
            }
        }

        if truth.is_some() {
            if let Some(state) = self.streams.get_mut(&record.stream) {
                state.frames_without_truth = 0;
            }
            self.log_error_stats(paths, error_stats);
        } else if !light && let Some(state) = self.streams.get_mut(&record.stream) {
            let truth = state.pending_truth.iter().position(|k| {
                k.sequence == record.sequence && (k.width, k.height) == (width, height)
            });
            match truth.and_then(|i| state.pending_truth.remove(i)) {
                Some(truth) => {
                    state.frames_without_truth = 0;
                    self.log_error_map(&record.stream, paths, disparity, &truth.values, resolution);
                }
                None if state.frames_without_truth < KEEP_WITHOUT_TRUTH_FRAMES => {
                    state.frames_without_truth += 1;
                    keep(
                        &mut state.recent,
                        record.sequence,
                        record.capture_time_nanos,
                        [height, width],
                        disparity,
                    );
                }
                None => {
                    // No ground truth for a while: stop copying, and free what is kept.
                    state.recent = VecDeque::new();
                }
            }
        }

        let (Some(calibration), Some(request)) = (calibration, depth) else {
            return;
        };
        let state = self.streams.get_mut(&record.stream);
        let changed = state
            .as_ref()
            .is_none_or(|s| s.pinhole != Some((calibration, width, height)));
        if changed {
            if let Some(state) = state {
                state.pinhole = Some((calibration, width, height));
            }
            self.log_static(
                &paths.camera,
                &depth_pinhole(&calibration, stride, depth_width, depth_height),
            );
        }
        if record.internals.any()
            && let Some((pixels, iw, ih, format)) = record.left.get()
            && (iw, ih) == (width, height)
        {
            let depth_mm = depth_image(
                &self.maps,
                disparity,
                width,
                POINT_STRIDE,
                request.focal_baseline,
                request.disparity_offset_px,
            );
            let (positions, colors) = point_cloud(&depth_mm, width, &calibration, pixels, format);
            self.log(
                &paths.points,
                &rerun::Points3D::new(positions)
                    .with_colors(colors)
                    .with_radii([rerun::components::Radius::new_ui_points(1.5)]),
            );
        }
    }

    /// Logs the error map of `disparity` against `gt` (of the stream `stream`, at `paths`), at
    /// the current frame time.
    fn log_error_map(
        &mut self,
        stream: &str,
        paths: &StreamPaths,
        disparity: &[f32],
        gt: &[f32],
        resolution: [u32; 2],
    ) {
        let Some(state) = self.streams.get_mut(stream) else {
            return;
        };
        let n = disparity.len().min(gt.len());
        let (row, sent) = depth_buffer_batch(&mut state.maps.error, &paths.error).push_row(
            &self.rec,
            self.rec.now(),
            &error_fields(resolution),
            n,
        );
        if let Err(err) = sent {
            count_failure(&self.shared, &err);
        }
        let rows = MapRows {
            quantized: None,
            error: Some(row),
            depth: None,
        };
        // Width 1: the rules are per pixel, and rows of one value are cut into the usual pieces.
        let stats = frame_maps_into(&self.maps, &disparity[..n], 1, Some(&gt[..n]), None, rows);
        self.log_error_stats(paths, stats);
    }

    /// The error map's statistics (the map itself is in the stream's error batch).
    fn log_error_stats(&self, paths: &StreamPaths, stats: Option<(f64, f64)>) {
        if let Some((epe, bad)) = stats {
            self.log(&paths.epe, &rerun::Scalars::single(epe));
            self.log(&paths.bad2, &rerun::Scalars::single(bad * 100.0));
        }
    }

    /// Ground truth sent on its own (by the camera side, e.g. the demo's
    /// synthetic scene): matched with the frame's disparity by sequence
    /// number, whichever arrives first.
    pub(super) fn log_late_truth(&mut self, record: &FrameRecord) {
        let Some(([_, height, width], gt)) = record.ground_truth.get() else {
            return;
        };
        let paths = self.stream_paths(&record.stream);
        let Some(state) = self.streams.get_mut(&record.stream) else {
            return;
        };
        state.frames_without_truth = 0;
        let found = state
            .recent
            .iter()
            .position(|k| k.sequence == record.sequence && (k.width, k.height) == (width, height));
        let Some(frame) = found.and_then(|i| state.recent.remove(i)) else {
            keep(
                &mut state.pending_truth,
                record.sequence,
                record.capture_time_nanos,
                [height, width],
                gt,
            );
            return;
        };
        self.set_frame_time(frame.sequence, frame.capture_time_nanos);
        let resolution = [dim_u32(width), dim_u32(height)];
        self.log_error_map(&record.stream, &paths, &frame.values, gt, resolution);
    }

    fn set_frame_time(&self, sequence: u64, capture_time_nanos: u64) {
        #[expect(
            clippy::cast_possible_wrap,
            reason = "sequence numbers stay far below 2^63"
        )]
        self.rec.set_time_sequence("frame", sequence as i64);
        if capture_time_nanos != 0 {
            self.rec
                .set_time("capture_time", Duration::from_nanos(capture_time_nanos));
        } else {
            self.rec.disable_timeline("capture_time");
        }
    }

    fn log_internals(&self, paths: &StreamPaths, record: &FrameRecord) {
        let internals = &record.internals;
        let max_quarter = f64::from(if record.max_disparity_px > 0.0 {
            record.max_disparity_px
        } else {
            DEFAULT_MAX_DISPARITY_PX
        }) / 4.0;
        if let Some(([k, h, w], costs)) = internals.topk_cost.get()
            && let Some((_, disparities)) = internals.topk_disparity.get()
            && let Some(([iterations, _, _], iters)) = internals.iteration_disparity.get()
            && iterations > 0
        {
            let answer = &iters[(iterations - 1) * h * w..];
            self.log_chunk(
                &paths.confidence,
                &rerun::DepthImage::from_data_type_and_bytes(
                    blob(answer_confidence(k, h * w, costs, disparities, answer)),
                    [dim_u32(w), dim_u32(h)],
                    ChannelDatatype::F32,
                )
                .with_meter(1.0)
                .with_colormap(rerun::components::Colormap::Viridis)
                .with_depth_range([0.0, 1.0]),
            );
        }
        if let Some(([k, h, w], costs)) = internals.topk_cost.get() {
            self.log_chunk(
                &paths.topk_cost,
                &rerun::Tensor::new(tensor([k, h, w], costs, ["k", "height", "width"])),
            );
        }
        if let Some((dims, disp)) = internals.topk_disparity.get() {
            self.log_chunk(
                &paths.topk_disparity,
                &rerun::Tensor::new(tensor(dims, disp, ["k", "height", "width"]))
                    .with_value_range([0.0, max_quarter]),
            );
        }
        if let Some(([c, h, w], encoded)) = internals.encoded_cost.get() {
            let levels = usize::try_from(internals.encoded_cost_levels)
                .ok()
                .filter(|&l| l > 0 && c.is_multiple_of(l))
                .unwrap_or(1);
            let shape = [levels, c / levels, h, w].map(dim_u64);
            self.log_chunk(
                &paths.encoded_cost,
                &rerun::Tensor::new(
                    TensorData::new(shape.to_vec(), TensorBuffer::F16(to_f16(encoded).into()))
                        .with_dim_names(["level", "bin", "height", "width"]),
                ),
            );
            self.log(
                &paths.encoded_cost_iteration,
                &rerun::Scalars::single(f64::from(internals.encoded_cost_iteration)),
            );
        }
        if let Some((dims, iters)) = internals.iteration_disparity.get() {
            self.log_chunk(
                &paths.iteration_disparity,
                &rerun::Tensor::new(tensor(dims, iters, ["iteration", "height", "width"]))
                    .with_value_range([0.0, max_quarter]),
            );
        }
    }

    fn log_scalars(&self, paths: &StreamPaths, record: &FrameRecord) {
        for ((_, time), path) in record.timings.named().into_iter().zip(&paths.timings) {
            if let Some(time) = time {
                self.log(path, &rerun::Scalars::single(time.as_secs_f64() * 1e3));
            }
        }
        if !record.residuals.is_empty() {
            self.log(
                &paths.residuals,
                &rerun::BarChart::new(record.residuals.as_slice()),
            );
            if let Some(&last) = record.residuals.last() {
                self.log(
                    &paths.final_residual,
                    &rerun::Scalars::single(f64::from(last)),
                );
            }
        }
        #[expect(clippy::cast_precision_loss, reason = "iteration counts are small")]
        self.log(
            &paths.iterations,
            &rerun::Scalars::single(record.residuals.len() as f64),
        );
        self.log(
            &paths.warm,
            &rerun::Scalars::single(if record.warm { 1.0 } else { 0.0 }),
        );
        if let Some(reason) = record.reset_reason {
            self.log(
                &paths.log,
                &rerun::TextLog::new(format!("frame {}: cold start ({reason})", record.sequence))
                    .with_level(rerun::TextLogLevel::INFO),
            );
        }
    }
}
