//! The `scv-rerun` thread: turns [`FrameRecord`]s into Rerun archetypes.
//!
//! Entity layout (per stream `s`, see `docs/rerun.md`):
//! `/s/input/{left,right}` JPEG, `/s/output/{disparity,confidence,error}`,
//! `/s/scene/camera` pinhole with `/s/scene/camera/depth`, `/s/scene/points`,
//! `/s/net/*` internals, `/s/timings/*` and `/s/state/*` and `/s/metrics/*`
//! scalars, `/s/log` text; `/telemetry/*` for the logger itself.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use rerun::datatypes::{ChannelDatatype, TensorBuffer, TensorData};
use scv_kernels::jpeg::JpegEncoder;
use scv_kernels::maps::MapKernels;
use scv_kernels::{ImageRef, PixelFormat};

use super::blob_batch::BlobBatch;
use super::cpu_budget::{self, CpuBudget, LoggingCpuMeter};
use super::record::{Calibration, FrameRecord, ImageFormat};
use super::{BATCH_MAX_BYTES, Message, Shared, blueprint};

/// Colour range of the disparity image when the record does not say.
const DEFAULT_MAX_DISPARITY_PX: f32 = 192.0;
/// Disparity is quantised to u16 with this many steps per pixel (KITTI's convention).
const DISPARITY_STEPS_PER_PX: f32 = 256.0;
/// Depth is quantised to u16 millimetres.
///
/// Depth ranges (`with_depth_range`) are in these stored units, not in pixels or metres.
const DEPTH_STEPS_PER_METER: f32 = 1000.0;
/// Upper end of the error map's colour range, in pixels.
const ERROR_RANGE_PX: f64 = 8.0;
/// The error map is quantised to u8 with this many steps per pixel: 1/16 px
/// up to 15.94 px (larger errors saturate there, beyond the colour range).
const ERROR_STEPS_PER_PX: f32 = 16.0;
/// An error above this many pixels counts as "bad" in the `bad2_percent` series.
const BAD_THRESHOLD_PX: f32 = 2.0;
/// Every n-th pixel (in x and y) becomes a point of the colour point cloud.
const POINT_STRIDE: usize = 4;
/// How long `finish` waits when no shutdown deadline was given.
const DEFAULT_FLUSH: Duration = Duration::from_secs(5);
/// Nice value of the logging thread and the Rerun threads it starts, where
/// `SCHED_IDLE` is refused (see [`lower_thread_priority`]).
const LOGGER_NICE: i32 = 19;

/// Settings fixed at start.
#[derive(Debug, Clone, Copy)]
pub(super) struct LoggerOptions {
    pub jpeg_quality: u8,
    pub image_codec: super::ImageCodec,
    pub calibration: Option<Calibration>,
    /// The depth image keeps every n-th pixel in x and y (at least 1).
    pub depth_stride: usize,
    /// The batching time: every entity's rows are sent on at least this often.
    pub flush_every: Duration,
    /// `--rerun-cpu-limit` in percent of all cores (`None`: no limit).
    pub cpu_limit_percent: Option<f64>,
}

/// `--rerun-cpu-limit` at work: the budget, the meter, and when it last read.
struct CpuLimiter {
    budget: CpuBudget,
    meter: LoggingCpuMeter,
    percent: f64,
    cores: usize,
    started: Instant,
    /// The engine's idle time since `started` ([`cpu_budget::EngineIdle`]).
    engine_idle: Duration,
    last_sample: Option<Instant>,
    /// Whether the text entry saying the limit applies was logged.
    announced: bool,
    /// Whether the text entry saying a backlog thins frames was logged.
    announced_backlog: bool,
}

/// Why an input image could not be JPEG-encoded.
#[derive(Debug, thiserror::Error)]
pub(super) enum JpegError {
    #[error(transparent)]
    Image(#[from] scv_kernels::ImageError),
    #[error(transparent)]
    Encode(#[from] scv_kernels::jpeg::JpegError),
}

/// What was already logged statically for one stream.
#[derive(Debug, Default)]
struct StreamState {
    /// Entity root `/<sanitised stream>`.
    root: String,
    /// Calibration and image size of the last logged pinhole.
    pinhole: Option<(Calibration, usize, usize)>,
    /// The last frames' disparities, for ground truth that arrives later.
    recent: VecDeque<Kept>,
    /// Ground truth that arrived before its frame's disparity.
    pending_truth: VecDeque<Kept>,
    /// Frames since ground truth last came for this stream (with the frame or on its own).
    frames_without_truth: usize,
    /// The rows of the stream's maps not yet sent ([`BlobBatch`]).
    maps: StreamMaps,
}

/// A stream's map batches, created with their first row.
#[derive(Default)]
struct StreamMaps {
    left: Option<BlobBatch<u8>>,
    right: Option<BlobBatch<u8>>,
    disparity: Option<BlobBatch<u16>>,
    error: Option<BlobBatch<u8>>,
    depth: Option<BlobBatch<u16>>,
}

impl std::fmt::Debug for StreamMaps {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamMaps")
            .field("pending_rows", &self.rows())
            .finish()
    }
}

impl StreamMaps {
    /// Rows waiting in the batches.
    fn rows(&self) -> usize {
        self.left.as_ref().map_or(0, BlobBatch::rows)
            + self.right.as_ref().map_or(0, BlobBatch::rows)
            + self.disparity.as_ref().map_or(0, BlobBatch::rows)
            + self.error.as_ref().map_or(0, BlobBatch::rows)
            + self.depth.as_ref().map_or(0, BlobBatch::rows)
    }

    /// Sends every batch's rows.
    fn send(&mut self, rec: &rerun::RecordingStream, shared: &Shared) {
        let results = [
            self.left.as_mut().map(|b| b.send(rec)),
            self.right.as_mut().map(|b| b.send(rec)),
            self.disparity.as_mut().map(|b| b.send(rec)),
            self.error.as_mut().map(|b| b.send(rec)),
            self.depth.as_mut().map(|b| b.send(rec)),
        ];
        for err in results.into_iter().flatten().filter_map(Result::err) {
            count_failure(shared, &err);
        }
    }
}

/// The batch in `slot` for `descriptor` (a byte-list component of type `datatype`) at
/// `path`, made on first use.
fn batch_in<'a, T: rerun::external::arrow::datatypes::ArrowNativeType>(
    slot: &'a mut Option<BlobBatch<T>>,
    path: &str,
    descriptor: fn() -> rerun::ComponentDescriptor,
    datatype: fn() -> rerun::external::arrow::datatypes::DataType,
) -> &'a mut BlobBatch<T> {
    slot.get_or_insert_with(|| {
        let max_bytes = usize::try_from(BATCH_MAX_BYTES).unwrap_or(usize::MAX);
        BlobBatch::new(path, descriptor(), datatype(), max_bytes)
    })
}

/// The batch of a depth image's buffer at `path`, made on first use.
fn depth_buffer_batch<'a, T: rerun::external::arrow::datatypes::ArrowNativeType>(
    slot: &'a mut Option<BlobBatch<T>>,
    path: &str,
) -> &'a mut BlobBatch<T> {
    batch_in(
        slot,
        path,
        rerun::DepthImage::descriptor_buffer,
        <rerun::components::ImageBuffer as rerun::Loggable>::arrow_datatype,
    )
}

/// A stream's batch of the left or the right input image.
type ImageSlot = fn(&mut StreamMaps) -> &mut Option<BlobBatch<u8>>;

/// The error map's components other than its pixels, for a `resolution` map.
fn error_fields(resolution: [u32; 2]) -> rerun::DepthImage {
    rerun::DepthImage::update_fields()
        .with_format(rerun::components::ImageFormat::depth(
            resolution,
            ChannelDatatype::U8,
        ))
        .with_meter(ERROR_STEPS_PER_PX)
        .with_colormap(rerun::components::Colormap::Inferno)
        .with_depth_range([0.0, ERROR_RANGE_PX * f64::from(ERROR_STEPS_PER_PX)])
}

/// Counts a logging failure, saying so on the first.
fn count_failure(shared: &Shared, err: &dyn std::fmt::Display) {
    if shared.log_errors.fetch_add(1, Ordering::Relaxed) == 0 {
        eprintln!("scvd: warning: Rerun logging failed (further errors are only counted): {err}");
    }
}

/// A plane kept until its counterpart (disparity or ground truth) arrives.
#[derive(Debug, Default)]
struct Kept {
    sequence: u64,
    capture_time_nanos: u64,
    width: usize,
    height: usize,
    values: Vec<f32>,
}

/// Frames (per stream) whose disparity or ground truth waits for the other.
const KEPT_FRAMES: usize = 8;
/// Frames without any ground truth after which a stream's disparities are no longer kept for
/// it (a camera stream has none; copying each disparity for nothing cost about 0.1 ms and kept
/// [`KEPT_FRAMES`] full-resolution maps per stream). Ground truth arriving again resumes it.
const KEEP_WITHOUT_TRUTH_FRAMES: usize = 2 * KEPT_FRAMES;

/// Keeps a copy of `values` in `ring`, reusing the oldest entry's buffer.
fn keep(ring: &mut VecDeque<Kept>, sequence: u64, capture: u64, dims: [usize; 2], values: &[f32]) {
    let mut kept = if ring.len() >= KEPT_FRAMES {
        ring.pop_front().unwrap_or_default()
    } else {
        Kept::default()
    };
    kept.sequence = sequence;
    kept.capture_time_nanos = capture;
    [kept.height, kept.width] = dims;
    kept.values.clear();
    kept.values.extend_from_slice(values);
    ring.push_back(kept);
}

/// The shortest interval at which the logging thread flushes every entity itself
/// ([`Logger::flush_when_due`]).
const MIN_FORCED_FLUSH: Duration = Duration::from_millis(100);

pub(super) struct Logger {
    rec: rerun::RecordingStream,
    options: LoggerOptions,
    shared: Arc<Shared>,
    streams: HashMap<String, StreamState>,
    /// Stream names in the order they appeared (the blueprint's tabs).
    stream_roots: Vec<String>,
    reported_dropped: u64,
    /// Bytes the next JPEG is expected to take (the last one and some headroom): what its
    /// batch makes room for before the encoder appends it.
    jpeg_capacity: usize,
    /// The input images' encoder (its working rows are kept between frames).
    jpeg: JpegEncoder,
    maps: MapKernels,
    /// When the batcher was last told to send every entity's rows on.
    last_flush: Instant,
    limiter: Option<CpuLimiter>,
}

impl Logger {
    pub(super) fn new(
        rec: rerun::RecordingStream,
        options: LoggerOptions,
        shared: Arc<Shared>,
    ) -> Self {
        let limiter = options.cpu_limit_percent.map(|percent| {
            let cores = std::thread::available_parallelism().map_or(1, usize::from);
            let mut budget = CpuBudget::new(percent, cores);
            let mut meter = LoggingCpuMeter::default();
            // The first reading: what the logging threads took so far (opening the
            // recording) counts against the bucket.
            if let Some(cpu_nanos) = meter.logging_cpu_nanos() {
                let over = budget.update(0, cpu_nanos, 0);
                shared.over_cpu_limit.store(over, Ordering::Relaxed);
            }
            CpuLimiter {
                budget,
                meter,
                percent,
                cores,
                started: Instant::now(),
                engine_idle: Duration::ZERO,
                last_sample: None,
                announced: false,
                announced_backlog: false,
            }
        });
        let logger = Self {
            rec,
            options,
            shared,
            streams: HashMap::new(),
            stream_roots: Vec::new(),
            reported_dropped: 0,
            jpeg_capacity: 0,
            jpeg: JpegEncoder::with_clamped_quality(options.jpeg_quality),
            maps: MapKernels::new(),
            last_flush: Instant::now(),
            limiter,
        };
        logger.log_static(
            "/telemetry/dropped_frames",
            &rerun::SeriesLines::new().with_names(["dropped frames (total)"]),
        );
        if logger.limiter.is_some() {
            logger.log_static(
                "/telemetry/thinned_frames",
                &rerun::SeriesLines::new()
                    .with_names(["frames with only the disparity: over the CPU limit (total)"]),
            );
        }
        logger
    }

    /// Handles messages until `Shutdown` (returns its deadline) or until every
    /// sender is gone (returns `None`). While map rows wait in a batch, it wakes up for the
    /// next flush even when no message comes (a camera that stopped sending).
    pub(super) fn run(&mut self, receiver: Receiver<Message>) -> Option<Instant> {
        loop {
            let message = if self.has_pending_maps() {
                let due = self.last_flush + self.flush_interval();
                match receiver.recv_timeout(due.saturating_duration_since(Instant::now())) {
                    Ok(message) => message,
                    Err(RecvTimeoutError::Timeout) => {
                        self.flush_when_due();
                        continue;
                    }
                    Err(RecvTimeoutError::Disconnected) => return None,
                }
            } else {
                match receiver.recv() {
                    Ok(message) => message,
                    Err(_) => return None,
                }
            };
            match message {
                Message::Frame(record) => {
                    self.shared.queued_frames.fetch_sub(1, Ordering::Relaxed);
                    if record.disparity_only {
                        self.announce_backlog();
                    }
                    self.log_frame(&record);
                    self.shared.logged.fetch_add(1, Ordering::Relaxed);
                    self.shared.give_back(record);
                }
                Message::GroundTruth(record) => {
                    self.log_late_truth(&record);
                    self.shared.give_back(record);
                }
                Message::Text {
                    stream,
                    level,
                    text,
                } => {
                    let path = match stream {
                        Some(s) => format!("/{}/log", sanitize(&s)),
                        None => "/telemetry/log".to_owned(),
                    };
                    self.log(&path, &rerun::TextLog::new(text).with_level(level));
                }
                Message::Shutdown { deadline } => return Some(deadline),
            }
            self.flush_when_due();
            self.apply_cpu_limit();
        }
    }

    /// Reads the logging threads' CPU (at most every [`cpu_budget::SAMPLE_EVERY`]) and tells
    /// the inference side whether it is over `--rerun-cpu-limit`.
    fn apply_cpu_limit(&mut self) {
        let Some(limiter) = &mut self.limiter else {
            return;
        };
        let now = Instant::now();
        if limiter
            .last_sample
            .is_some_and(|last| now.duration_since(last) < cpu_budget::SAMPLE_EVERY)
        {
            return;
        }
        limiter.last_sample = Some(now);
        let Some(cpu_nanos) = limiter.meter.logging_cpu_nanos() else {
            return;
        };
        if let Ok(mut idle) = self.shared.engine_idle.lock() {
            limiter.engine_idle += idle.take(now);
        }
        let nanos = |d: Duration| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        // The inference threads' hand-offs are logging work too.
        let handoff_nanos = self.shared.handoff_nanos.load(Ordering::Relaxed);
        let over = limiter.budget.update(
            nanos(now.duration_since(limiter.started)),
            cpu_nanos.saturating_add(handoff_nanos),
            nanos(limiter.engine_idle),
        );
        self.shared.over_cpu_limit.store(over, Ordering::Relaxed);
        if over && !limiter.announced {
            limiter.announced = true;
            let text = format!(
                "Rerun logging over its CPU limit ({}% of {} cores beyond the time the engine \
                 waits for frames, --rerun-cpu-limit): while it is, frames are logged with \
                 their disparity but without input images, error map, depth and internals \
                 (/telemetry/thinned_frames counts them)",
                limiter.percent, limiter.cores
            );
            self.log(
                "/telemetry/log",
                &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::WARN),
            );
        }
    }

    /// Logs, once, that frames are being thinned because the logging is behind, when a thinned
    /// frame arrives while the logging threads are within their CPU limit.
    fn announce_backlog(&mut self) {
        let Some(limiter) = &mut self.limiter else {
            return;
        };
        if limiter.announced_backlog || self.shared.over_cpu_limit.load(Ordering::Relaxed) {
            return;
        }
        limiter.announced_backlog = true;
        self.log(
            "/telemetry/log",
            &rerun::TextLog::new(
                "Rerun logging is behind (frames waiting for it): frames are logged with their \
                 disparity but without input images, error map, depth and internals until it \
                 catches up (/telemetry/thinned_frames counts them)",
            )
            .with_level(rerun::TextLogLevel::WARN),
        );
    }

    /// How often every entity's rows are sent on ([`Logger::flush_when_due`]).
    fn flush_interval(&self) -> Duration {
        self.options.flush_every.max(MIN_FORCED_FLUSH)
    }

    /// Whether any stream's map batch holds rows.
    fn has_pending_maps(&self) -> bool {
        self.streams.values().any(|state| state.maps.rows() > 0)
    }

    /// Sends every entity's pending rows on once [`LoggerOptions::flush_every`] (at least
    /// [`MIN_FORCED_FLUSH`]) has passed.
    ///
    /// The maps and JPEGs wait in the logger's own batches ([`BlobBatch`]), sent here. Rerun's
    /// batcher, which takes the other rows, flushes on its own timer, but it skips a tick after
    /// any entity reached its byte limit ([`BATCH_MAX_BYTES`]: every ninth 640x480 frame with
    /// `--rerun-image-codec raw`) in between, so without the flush here the scalar series
    /// could stay in memory until the recording closed, unseen by a viewer and lost from a
    /// killed daemon's file. The lower bound keeps the short batches of `connect` and `spawn`
    /// (8 ms) from a flush of the whole pipeline, which waits for the batcher, after every
    /// frame.
    fn flush_when_due(&mut self) {
        if self.last_flush.elapsed() < self.flush_interval() {
            return;
        }
        self.last_flush = Instant::now();
        self.send_map_batches();
        if let Err(err) = self.rec.flush_async()
            && self.shared.log_errors.fetch_add(1, Ordering::Relaxed) == 0
        {
            eprintln!("scvd: warning: Rerun flush failed (further errors are only counted): {err}");
        }
    }

    /// Flushes until `deadline` and closes the stream (writing the file
    /// footer). A stream that cannot flush in time is leaked instead of
    /// dropped, since dropping it would wait for the sink.
    pub(super) fn finish(mut self, deadline: Option<Instant>) {
        self.report_drops();
        self.send_map_batches();
        let timeout = deadline
            .map(|d| d.saturating_duration_since(Instant::now()))
            .unwrap_or(DEFAULT_FLUSH);
        match self.rec.flush_with_timeout(timeout) {
            Ok(()) => drop(self.rec),
            Err(err) => {
                eprintln!("scvd: warning: Rerun flush failed: {err}");
                std::mem::forget(self.rec);
            }
        }
    }

    fn log<AS: ?Sized + rerun::AsComponents>(&self, path: &str, value: &AS) {
        if let Err(err) = self.rec.log(path, value) {
            self.count_error(&err);
        }
        pause();
    }

    /// Logs `value` at `path` now as a chunk of its own, past Rerun's batcher: for the internals
    /// (megabytes a frame, one row per entity and batch interval), whose rows the batcher would
    /// copy once more into its chunks.
    fn log_chunk<AS: rerun::AsComponents>(&self, path: &str, value: &AS) {
        let chunk = rerun::log::Chunk::builder(path)
            .with_archetype(rerun::log::RowId::new(), self.rec.now(), value)
            .build();
        match chunk {
            Ok(chunk) => self.rec.send_chunk(chunk),
            Err(err) => count_failure(&self.shared, &err),
        }
        pause();
    }

    fn log_static<AS: ?Sized + rerun::AsComponents>(&self, path: &str, value: &AS) {
        if let Err(err) = self.rec.log_static(path, value) {
            self.count_error(&err);
        }
    }

    fn count_error(&self, err: &rerun::RecordingStreamError) {
        count_failure(&self.shared, err);
    }

    /// Sends every stream's map batches.
    fn send_map_batches(&mut self) {
        for state in self.streams.values_mut() {
            state.maps.send(&self.rec, &self.shared);
        }
    }

    /// Logs the cumulative drop (and thinning) counts, and a text entry when drops grew.
    fn report_drops(&mut self) {
        if self.limiter.is_some() {
            let thinned = self.shared.thinned.load(Ordering::Relaxed);
            #[expect(clippy::cast_precision_loss, reason = "a frame count far below 2^52")]
            self.log(
                "/telemetry/thinned_frames",
                &rerun::Scalars::single(thinned as f64),
            );
        }
        let dropped = self.shared.dropped.load(Ordering::Relaxed);
        #[expect(clippy::cast_precision_loss, reason = "a frame count far below 2^52")]
        self.log(
            "/telemetry/dropped_frames",
            &rerun::Scalars::single(dropped as f64),
        );
        if dropped > self.reported_dropped {
            self.log(
                "/telemetry/log",
                &rerun::TextLog::new(format!(
                    "Rerun logging behind: dropped {} frame(s), {dropped} in total",
                    dropped - self.reported_dropped
                ))
                .with_level(rerun::TextLogLevel::WARN),
            );
            self.reported_dropped = dropped;
        }
    }

    /// The stream's state, logging its static parts (and a new blueprint) the
    /// first time the stream is seen.
    fn stream_root(&mut self, stream: &str) -> String {
        if let Some(state) = self.streams.get(stream) {
            return state.root.clone();
        }
        let root = format!("/{}", sanitize(stream));
        self.streams.insert(
            stream.to_owned(),
            StreamState {
                root: root.clone(),
                ..StreamState::default()
            },
        );
        self.stream_roots.push(root.clone());
        self.log_static(&format!("{root}/scene"), &rerun::ViewCoordinates::RDF());
        for (name, _) in super::record::StageTimings::default().named() {
            self.log_static(
                &format!("{root}/timings/{name}"),
                &rerun::SeriesLines::new().with_names([format!("{name} (ms)")]),
            );
        }
        for (path, name) in [
            ("state/warm", "warm start (1) / cold (0)"),
            ("state/iterations", "GRU iterations"),
            ("net/final_residual", "last iteration mean |ΔD| (1/4 px)"),
            ("metrics/epe_px", "end-point error (px)"),
            ("metrics/bad2_percent", "pixels with error > 2 px (%)"),
        ] {
            self.log_static(
                &format!("{root}/{path}"),
                &rerun::SeriesLines::new().with_names([name]),
            );
        }
        let layout = blueprint::layout(&self.stream_roots);
        if let Err(err) = layout.send(
            &self.rec,
            rerun::blueprint::BlueprintActivation {
                make_active: true,
                make_default: true,
            },
        ) {
            self.count_error(&err);
        }
        root
    }

    fn log_frame(&mut self, record: &FrameRecord) {
        let root = self.stream_root(&record.stream);
        self.set_frame_time(record.sequence, record.capture_time_nanos);

        self.log_images(&root, record);
        self.log_disparity(&root, record);
        self.log_internals(&root, record);
        self.log_scalars(&root, record);
        self.report_drops();
    }

    fn log_images(&mut self, root: &str, record: &FrameRecord) {
        let sides: [(&str, _, ImageSlot); 2] = [
            ("left", &record.left, |maps| &mut maps.left),
            ("right", &record.right, |maps| &mut maps.right),
        ];
        for (side, image, slot) in sides {
            let Some((data, width, height, format)) = image.get() else {
                continue;
            };
            if self.options.image_codec == super::ImageCodec::Raw {
                let color_model = match format {
                    ImageFormat::Gray8 => rerun::ColorModel::L,
                    ImageFormat::Rgb8 => rerun::ColorModel::RGB,
                    ImageFormat::Bgr8 => rerun::ColorModel::BGR,
                };
                self.log(
                    &format!("{root}/input/{side}"),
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
            let path = format!("{root}/input/{side}");
            let batch = batch_in(
                slot(&mut state.maps),
                &path,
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
                    &format!("{root}/log"),
                    &rerun::TextLog::new(format!(
                        "JPEG encoding of the {side} image failed: {err}"
                    ))
                    .with_level(rerun::TextLogLevel::ERROR),
                ),
            }
        }
    }

    fn log_disparity(&mut self, root: &str, record: &FrameRecord) {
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
        let disparity_path = format!("{root}/output/disparity");
        let error_path = format!("{root}/output/error");
        let depth_path = format!("{root}/scene/camera/depth");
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
            &disparity_path,
        )
        .push_row(&self.rec, time.clone(), &disparity_fields, n);
        let (error_row, error_sent) =
            match truth {
                Some(_) => {
                    let (row, sent) = depth_buffer_batch(&mut state.maps.error, &error_path)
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
                    let (row, sent) = depth_buffer_batch(&mut state.maps.depth, &depth_path)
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
            self.log_error_stats(root, error_stats);
        } else if !light && let Some(state) = self.streams.get_mut(&record.stream) {
            let truth = state.pending_truth.iter().position(|k| {
                k.sequence == record.sequence && (k.width, k.height) == (width, height)
            });
            match truth.and_then(|i| state.pending_truth.remove(i)) {
                Some(truth) => {
                    state.frames_without_truth = 0;
                    self.log_error_map(&record.stream, root, disparity, &truth.values, resolution);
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
        let pinhole_path = format!("{root}/scene/camera");
        let state = self.streams.get_mut(&record.stream);
        let changed = state
            .as_ref()
            .is_none_or(|s| s.pinhole != Some((calibration, width, height)));
        if changed {
            if let Some(state) = state {
                state.pinhole = Some((calibration, width, height));
            }
            self.log_static(
                &pinhole_path,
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
                &format!("{root}/scene/points"),
                &rerun::Points3D::new(positions)
                    .with_colors(colors)
                    .with_radii([rerun::components::Radius::new_ui_points(1.5)]),
            );
        }
    }

    /// Logs the error map of `disparity` against `gt` (of the stream `stream`, rooted at
    /// `root`), at the current frame time.
    fn log_error_map(
        &mut self,
        stream: &str,
        root: &str,
        disparity: &[f32],
        gt: &[f32],
        resolution: [u32; 2],
    ) {
        let Some(state) = self.streams.get_mut(stream) else {
            return;
        };
        let n = disparity.len().min(gt.len());
        let path = format!("{root}/output/error");
        let (row, sent) = depth_buffer_batch(&mut state.maps.error, &path).push_row(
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
        self.log_error_stats(root, stats);
    }

    /// The error map's statistics (the map itself is in the stream's error batch).
    fn log_error_stats(&self, root: &str, stats: Option<(f64, f64)>) {
        if let Some((epe, bad)) = stats {
            self.log(
                &format!("{root}/metrics/epe_px"),
                &rerun::Scalars::single(epe),
            );
            self.log(
                &format!("{root}/metrics/bad2_percent"),
                &rerun::Scalars::single(bad * 100.0),
            );
        }
    }

    /// Ground truth sent on its own (by the camera side, e.g. the demo's
    /// synthetic scene): matched with the frame's disparity by sequence
    /// number, whichever arrives first.
    fn log_late_truth(&mut self, record: &FrameRecord) {
        let Some(([_, height, width], gt)) = record.ground_truth.get() else {
            return;
        };
        let root = self.stream_root(&record.stream);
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
        self.log_error_map(&record.stream, &root, &frame.values, gt, resolution);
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

    fn log_internals(&self, root: &str, record: &FrameRecord) {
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
                &format!("{root}/output/confidence"),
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
                &format!("{root}/net/topk_cost"),
                &rerun::Tensor::new(tensor([k, h, w], costs, ["k", "height", "width"])),
            );
        }
        if let Some((dims, disp)) = internals.topk_disparity.get() {
            self.log_chunk(
                &format!("{root}/net/topk_disparity"),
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
                &format!("{root}/net/encoded_cost"),
                &rerun::Tensor::new(
                    TensorData::new(shape.to_vec(), TensorBuffer::F16(to_f16(encoded).into()))
                        .with_dim_names(["level", "bin", "height", "width"]),
                ),
            );
            self.log(
                &format!("{root}/net/encoded_cost_iteration"),
                &rerun::Scalars::single(f64::from(internals.encoded_cost_iteration)),
            );
        }
        if let Some((dims, iters)) = internals.iteration_disparity.get() {
            self.log_chunk(
                &format!("{root}/net/iteration_disparity"),
                &rerun::Tensor::new(tensor(dims, iters, ["iteration", "height", "width"]))
                    .with_value_range([0.0, max_quarter]),
            );
        }
    }

    fn log_scalars(&self, root: &str, record: &FrameRecord) {
        for (name, time) in record.timings.named() {
            if let Some(time) = time {
                self.log(
                    &format!("{root}/timings/{name}"),
                    &rerun::Scalars::single(time.as_secs_f64() * 1e3),
                );
            }
        }
        if !record.residuals.is_empty() {
            self.log(
                &format!("{root}/net/residuals"),
                &rerun::BarChart::new(record.residuals.as_slice()),
            );
            if let Some(&last) = record.residuals.last() {
                self.log(
                    &format!("{root}/net/final_residual"),
                    &rerun::Scalars::single(f64::from(last)),
                );
            }
        }
        #[expect(clippy::cast_precision_loss, reason = "iteration counts are small")]
        self.log(
            &format!("{root}/state/iterations"),
            &rerun::Scalars::single(record.residuals.len() as f64),
        );
        self.log(
            &format!("{root}/state/warm"),
            &rerun::Scalars::single(if record.warm { 1.0 } else { 0.0 }),
        );
        if let Some(reason) = record.reset_reason {
            self.log(
                &format!("{root}/log"),
                &rerun::TextLog::new(format!("frame {}: cold start ({reason})", record.sequence))
                    .with_level(rerun::TextLogLevel::INFO),
            );
        }
    }
}

/// Entity-path-safe stream name.
fn sanitize(stream: &str) -> String {
    let s: String = stream
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() { "stream".to_owned() } else { s }
}

fn dim_u32(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

fn dim_u64(n: usize) -> u64 {
    u64::try_from(n).unwrap_or(u64::MAX)
}

/// An f16 tensor of f32 values.
///
/// The internals are logged as f16 (3 significant digits; quarter-resolution
/// disparities to 1/32 px below 64 px): half the bytes for Rerun to encode
/// and LZ4-compress, which on these incompressible floats was most of an
/// internals frame's cost. The confidence map is computed from the f32 costs.
fn tensor(dims: [usize; 3], values: &[f32], names: [&str; 3]) -> TensorData {
    TensorData::new(
        dims.map(dim_u64).to_vec(),
        TensorBuffer::F16(to_f16(values).into()),
    )
    .with_dim_names(names)
}

/// f32 -> f16, with F16C when the CPU has it (`half` detects it at run time).
fn to_f16(values: &[f32]) -> Vec<half::f16> {
    use half::slice::HalfFloatSliceExt as _;
    let mut out = vec![half::f16::ZERO; values.len()];
    out.as_mut_slice().convert_from_f32_slice(values);
    out
}

/// Values a map loop handles between two [`pause`]s (a few tens of microseconds).
const PAUSE_EVERY_VALUES: usize = 1 << 15;

/// Offers the core to any other runnable thread (an inference thread woken for its next
/// parallel pass) between pieces of logging work of at most about 0.1 ms.
///
/// At nice 19 (the fallback of [`lower_thread_priority`]) a running thread keeps its core for
/// the rest of its time slice (milliseconds) even when a thread of higher priority wakes up; the
/// engine's fork-join passes are shorter than that, so an inference thread waiting for the
/// logger's core stalls the whole pass. Yielding this often cut the frames/s lost to `save`
/// from -16/-18% to -12% in back-to-back runs, before `SCHED_IDLE` (docs/rerun.md).
pub(super) fn pause() {
    std::thread::yield_now();
}

/// The depth image a frame's maps include: every `stride`-th pixel, `focal_baseline` (focal
/// length in pixels times baseline in metres) over the disparity.
#[derive(Clone, Copy)]
pub(super) struct DepthRequest {
    pub stride: usize,
    pub focal_baseline: f32,
    /// `cx − right_cx` of the rectified rig: depth is `focal_baseline / (d − offset)`.
    pub disparity_offset_px: f32,
}

/// An error map in 1/16 px and `(mean error, fraction above 2 px)` over its valid pixels
/// ([`error_map`]).
#[cfg(test)]
pub(super) type ErrorMap = (Vec<u8>, Option<(f64, f64)>);

/// The maps of one frame's disparity, each when asked for (else empty or `None`): its
/// quantisation to u16 in 1/256 px (`MapKernels::quantize_u16`: non-finite and negative values
/// become 0, large ones saturate), the error map and its statistics against a ground truth,
/// and a depth image.
#[cfg(test)]
pub(super) struct FrameMaps {
    pub disparity: Vec<u16>,
    pub error: Option<ErrorMap>,
    pub depth: Option<Vec<u16>>,
}

/// [`FrameMaps`] of a `width`-wide disparity map (the quantised disparity if `quantize`, the
/// error map against `truth`, the depth of `depth`), through [`frame_maps_into`].
#[cfg(test)]
pub(super) fn frame_maps(
    maps: &MapKernels,
    disparity: &[f32],
    width: usize,
    quantize: bool,
    truth: Option<&[f32]>,
    depth: Option<DepthRequest>,
) -> FrameMaps {
    let width = width.max(1);
    let height = disparity.len() / width;
    let n = height * width;
    let truth = truth.filter(|gt| gt.len() >= n);
    let depth_len = depth.map_or(0, |d| depth_len(width, height, d.stride));
    let mut quantized = if quantize { vec![0u16; n] } else { Vec::new() };
    let mut error = truth.map(|_| vec![0u8; n]);
    let mut depth_mm = depth.map(|_| vec![0u16; depth_len]);
    let rows = MapRows {
        quantized: quantize.then_some(quantized.as_mut_slice()),
        error: error.as_deref_mut(),
        depth: depth_mm.as_deref_mut(),
    };
    let stats = frame_maps_into(maps, disparity, width, truth, depth, rows);
    FrameMaps {
        disparity: quantized,
        error: error.map(|e| (e, stats)),
        depth: depth_mm,
    }
}

/// Values of the depth image of a `width x height` disparity map at `stride`.
pub(super) fn depth_len(width: usize, height: usize, stride: usize) -> usize {
    let stride = stride.max(1);
    width.div_ceil(stride) * height.div_ceil(stride)
}

/// Where [`frame_maps_into`] writes each map it is asked for: the quantised disparity and
/// the error map with one value per disparity value, the depth image with
/// [`depth_len`] values. A map of another length is left as it is.
pub(super) struct MapRows<'a> {
    pub quantized: Option<&'a mut [u16]>,
    pub error: Option<&'a mut [u8]>,
    pub depth: Option<&'a mut [u16]>,
}

/// Writes the maps of a `width`-wide disparity map into `rows` (the error map against
/// `truth`, the depth image of `depth`) in one pass of pieces of rows (a multiple of the depth
/// stride), each read from memory once for all the maps while it is in cache, with a
/// [`pause`] after each piece: the same values as the whole-map kernels. Returns the error
/// map's statistics when it was written.
pub(super) fn frame_maps_into(
    maps: &MapKernels,
    disparity: &[f32],
    width: usize,
    truth: Option<&[f32]>,
    depth: Option<DepthRequest>,
    rows: MapRows<'_>,
) -> Option<(f64, f64)> {
    let width = width.max(1);
    let height = disparity.len() / width;
    let disparity = &disparity[..height * width];
    let n = disparity.len();
    let truth = truth.filter(|gt| gt.len() >= n);
    let stride = depth.map_or(1, |d| d.stride.max(1));
    let depth_width = width.div_ceil(stride);
    let mut quantized = rows.quantized.filter(|q| q.len() == n);
    let mut error = rows.error.filter(|e| e.len() == n && truth.is_some());
    let mut depth_mm = rows
        .depth
        .filter(|d| depth.is_some() && d.len() == depth_len(width, height, stride));
    let wrote_error = error.is_some();
    let mut sums = scv_kernels::maps::ErrorSums::default();
    let rows_per_piece = (PAUSE_EVERY_VALUES / width / stride).max(1) * stride;
    let piece = rows_per_piece * width;
    for (index, rows) in disparity.chunks(piece).enumerate() {
        let start = index * piece;
        let range = start..start + rows.len();
        // Equal lengths (and whole rows for depth): all the kernels check.
        if let Some(quantized) = quantized.as_deref_mut() {
            maps.quantize_u16(rows, DISPARITY_STEPS_PER_PX, &mut quantized[range.clone()])
                .ok();
        }
        if let (Some(error), Some(gt)) = (error.as_deref_mut(), truth)
            && let Ok(part) = maps.error_u8(
                rows,
                &gt[range.clone()],
                ERROR_STEPS_PER_PX,
                BAD_THRESHOLD_PX,
                &mut error[range],
            )
        {
            sums += part;
        }
        if let (Some(out), Some(request)) = (depth_mm.as_deref_mut(), depth) {
            let out_start = index * (rows_per_piece / stride) * depth_width;
            let out_rows = rows.len() / width;
            let out_len = out_rows.div_ceil(stride) * depth_width;
            maps.depth_u16(
                rows,
                width,
                stride,
                request.focal_baseline,
                request.disparity_offset_px,
                DEPTH_STEPS_PER_METER,
                &mut out[out_start..out_start + out_len],
            )
            .ok();
        }
        pause();
    }
    wrote_error.then(|| sums.mean_and_bad_fraction()).flatten()
}

/// An image buffer for Rerun made from `values` without a copy (their bytes are the host's,
/// little-endian on every target the daemon builds for).
fn blob<T: rerun::external::arrow::datatypes::ArrowNativeType>(
    values: Vec<T>,
) -> rerun::datatypes::Blob {
    rerun::external::arrow::buffer::Buffer::from_vec(values).into()
}

/// Depth in millimetres of every `stride`-th pixel in x and y of a `width`-wide disparity map,
/// `focal_baseline / (d − disparity_offset_px)` (`MapKernels::depth_u16`; 0 is unknown),
/// through [`frame_maps_into`].
pub(super) fn depth_image(
    maps: &MapKernels,
    disparity: &[f32],
    width: usize,
    stride: usize,
    focal_baseline: f32,
    disparity_offset_px: f32,
) -> Vec<u16> {
    if width == 0 {
        return Vec::new();
    }
    let request = DepthRequest {
        stride,
        focal_baseline,
        disparity_offset_px,
    };
    let mut depth = vec![0u16; depth_len(width, disparity.len() / width, stride)];
    let rows = MapRows {
        quantized: None,
        error: None,
        depth: Some(&mut depth),
    };
    frame_maps_into(maps, disparity, width, None, Some(request), rows);
    depth
}

/// The camera of the depth image: the full-resolution pinhole scaled to the
/// image that keeps every `stride`-th pixel (pixel `i` of it is pixel
/// `stride·i` of the full image, so rays through pixel centres agree).
#[expect(clippy::cast_precision_loss, reason = "image sizes are small")]
fn depth_pinhole(
    calibration: &Calibration,
    stride: usize,
    depth_width: usize,
    depth_height: usize,
) -> rerun::Pinhole {
    let s = stride.max(1) as f32;
    let f = calibration.focal_length_px / s;
    // Full-resolution centre of pixel stride·i is stride·i + 0.5; here it is i + 0.5.
    let offset = 0.5 - 0.5 / s;
    let [cx, cy] = calibration.principal_point_px;
    rerun::Pinhole::from_focal_length_and_resolution(
        [f, f],
        [depth_width as f32, depth_height as f32],
    )
    .with_principal_point([cx / s + offset, cy / s + offset])
    .with_image_plane_distance(1.0)
}

/// `|d − gt|` in 1/16 px as u8 (saturating at 255 = 15.94 px), where the ground truth
/// is valid (finite, ≥ 0; otherwise 0), and `(mean error, fraction above
/// 2 px)` over the valid pixels (`MapKernels::error_u8`), over the values both maps have,
/// through [`frame_maps_into`].
#[cfg(test)]
pub(super) fn error_map(maps: &MapKernels, disparity: &[f32], gt: &[f32]) -> ErrorMap {
    let n = disparity.len().min(gt.len());
    // Width 1: the rules are per pixel, and rows of one value are cut into the usual pieces.
    frame_maps(maps, &disparity[..n], 1, false, Some(&gt[..n]), None)
        .error
        .unwrap_or_default()
}

/// The answer's confidence on the quarter grid (`scv_kernels::confidence`): per pixel, the
/// softmax mass of the K kept candidates (`costs`, `disparities`: `[K, pixels]`) within the
/// confidence radius of `answer` (`[pixels]`, quarter pixels: the last iteration's disparity).
/// Pixels without a candidate or an answer get 0.
pub(super) fn answer_confidence(
    k: usize,
    pixels: usize,
    costs: &[f32],
    disparities: &[f32],
    answer: &[f32],
) -> Vec<f32> {
    let mut cost = vec![0.0; k];
    let mut disparity = vec![0.0; k];
    (0..pixels)
        .map(|p| {
            for i in 0..k {
                let (Some(&c), Some(&d)) =
                    (costs.get(i * pixels + p), disparities.get(i * pixels + p))
                else {
                    return 0.0;
                };
                cost[i] = c;
                disparity[i] = d;
            }
            let d = answer.get(p).copied().unwrap_or(f32::NAN);
            scv_kernels::confidence::quarter_pixel_confidence(&cost, &disparity, d)
        })
        .collect()
}

/// The pixels of a depth image that keeps every `POINT_STRIDE`-th pixel of a `width`-wide
/// frame ([`depth_image`], millimetres, 0 unknown), back-projected into the left camera (RDF,
/// metres) and coloured from the left image.
pub(super) fn point_cloud(
    depth_mm: &[u16],
    width: usize,
    calibration: &Calibration,
    pixels: &[u8],
    format: ImageFormat,
) -> (Vec<[f32; 3]>, Vec<rerun::Color>) {
    let f = calibration.focal_length_px;
    let [cx, cy] = calibration.principal_point_px;
    let channels = format.channels();
    let kept_width = width.div_ceil(POINT_STRIDE).max(1);
    let mut positions = Vec::new();
    let mut colors = Vec::new();
    for (k, &mm) in depth_mm.iter().enumerate() {
        if mm == 0 {
            continue;
        }
        let (x, y) = (k % kept_width * POINT_STRIDE, k / kept_width * POINT_STRIDE);
        let i = y * width + x;
        let z = f32::from(mm) / DEPTH_STEPS_PER_METER;
        #[expect(clippy::cast_precision_loss, reason = "image coordinates are small")]
        let (u, v) = (x as f32, y as f32);
        positions.push([(u - cx) * z / f, (v - cy) * z / f, z]);
        let px = pixels.get(i * channels..(i + 1) * channels).unwrap_or(&[]);
        colors.push(match (format, px) {
            (ImageFormat::Rgb8, &[r, g, b]) => rerun::Color::from_rgb(r, g, b),
            (ImageFormat::Bgr8, &[b, g, r]) => rerun::Color::from_rgb(r, g, b),
            (ImageFormat::Gray8, &[l]) => rerun::Color::from_rgb(l, l, l),
            _ => rerun::Color::from_rgb(128, 128, 128),
        });
    }
    (positions, colors)
}

/// JPEG bytes of a packed 8-bit image (`scv_kernels::jpeg`): grey as one channel, colour as
/// YCbCr 4:2:0 (the usual camera and video subsampling).
pub(super) fn encode_jpeg(
    encoder: &mut JpegEncoder,
    data: &[u8],
    width: usize,
    height: usize,
    format: ImageFormat,
    out: &mut Vec<u8>,
) -> Result<(), JpegError> {
    let format = match format {
        ImageFormat::Gray8 => PixelFormat::Gray8,
        ImageFormat::Rgb8 => PixelFormat::Rgb8,
        ImageFormat::Bgr8 => PixelFormat::Bgr8,
    };
    let row_bytes = width.saturating_mul(format.bytes_per_pixel());
    let image = ImageRef::new(data, width, height, row_bytes, format)?;
    encoder.encode_pausing(image, out, pause)?;
    Ok(())
}

/// Allocations at least this large are mapped fresh from the kernel, and freed ones returned
/// to it (glibc `M_MMAP_THRESHOLD`; its default starts at 128 KiB).
const MMAP_THRESHOLD_BYTES: i32 = 64 << 20;
/// Free memory at the top of the heap that glibc keeps instead of returning (`M_TRIM_THRESHOLD`).
const TRIM_THRESHOLD_BYTES: i32 = 256 << 20;
/// Malloc arenas (`M_ARENA_MAX`; glibc's default is eight per core).
const ARENA_MAX: i32 = 2;

/// Lets glibc reuse the memory of the buffers each logged frame allocates and frees instead of
/// mapping fresh, zeroed pages for every one.
///
/// Rerun takes ownership of each map and image buffer (about 1.5 MB a 640x480 frame) and copies
/// it into its own messages once or twice more; with glibc's defaults each of these is a fresh
/// mapping, so every frame pays page faults and page zeroing for several megabytes. With
/// large buffers served from the heap, kept when freed, and few arenas (the buffers are freed
/// on other threads than the one that allocated them), the logging threads' CPU per 640x480
/// frame fell by about 1 ms (docs/rerun.md). Process-wide; set only when telemetry starts.
/// Elsewhere than glibc, nothing is changed.
pub(super) fn reuse_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[expect(unsafe_code, reason = "mallopt has no safe wrapper")]
    // SAFETY: mallopt takes two integers and only changes allocator parameters; glibc
    // serialises it with allocation, so calling it while other threads allocate is allowed.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES);
        libc::mallopt(libc::M_ARENA_MAX, ARENA_MAX);
    }
}

/// Lowers the calling thread's scheduling priority so that inference threads
/// get the CPU first (threads it starts inherit it); failure only costs
/// priority, so it is ignored.
///
/// Linux `SCHED_IDLE`: the thread gets a core when normal threads leave it
/// idle (and a sliver of time otherwise), and a waking inference thread
/// preempts it at once. Nice 19 is set first, for kernels that refuse
/// `SCHED_IDLE`.
pub(super) fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    #[expect(
        unsafe_code,
        reason = "setpriority and sched_setscheduler have no safe wrapper in std"
    )]
    // SAFETY: gettid and setpriority take plain integers and touch no memory of ours; on
    // Linux PRIO_PROCESS with a thread id changes only that thread's nice value.
    // sched_setscheduler(0, ..) changes only the calling thread's policy and reads the
    // local `param`, which lives across the call.
    unsafe {
        let tid = libc::gettid();
        #[expect(clippy::cast_sign_loss, reason = "thread ids are positive")]
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, LOGGER_NICE);
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
    }
}
