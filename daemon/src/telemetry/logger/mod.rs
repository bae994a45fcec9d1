//! The `scv-rerun` thread: turns [`FrameRecord`]s into Rerun archetypes.
//!
//! The loop, batching, flushing and the CPU limit live here; what one frame logs is in
//! `entities`, the entity paths in [`super::paths`], the derived maps in `super::maps`.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use rerun::datatypes::ChannelDatatype;
use scv_kernels::jpeg::JpegEncoder;
use scv_kernels::maps::MapKernels;

use super::blob_batch::BlobBatch;
use super::cpu_budget::{self, CpuBudget, LoggingCpuMeter};
use super::maps::ERROR_STEPS_PER_PX;
use super::paths::{self, StreamPaths};
use super::priority::pause;
use super::record::Calibration;

mod entities;
use super::{BATCH_MAX_BYTES, Message, Shared, blueprint};

/// Colour range of the disparity image when the record does not say.
const DEFAULT_MAX_DISPARITY_PX: f32 = 192.0;
/// Upper end of the error map's colour range, in pixels.
const ERROR_RANGE_PX: f64 = 8.0;
/// How long `finish` waits when no shutdown deadline was given.
const DEFAULT_FLUSH: Duration = Duration::from_secs(5);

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

/// What was already logged statically for one stream.
#[derive(Debug)]
struct StreamState {
    /// Its entity paths.
    paths: Arc<StreamPaths>,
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
    /// Every stream seen, in order: the blueprint has a tab for each.
    stream_paths: Vec<Arc<StreamPaths>>,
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
            stream_paths: Vec::new(),
            reported_dropped: 0,
            jpeg_capacity: 0,
            jpeg: JpegEncoder::with_clamped_quality(options.jpeg_quality),
            maps: MapKernels::new(),
            last_flush: Instant::now(),
            limiter,
        };
        logger.log_static(
            paths::DROPPED_FRAMES,
            &rerun::SeriesLines::new().with_names(["dropped frames (total)"]),
        );
        if logger.limiter.is_some() {
            logger.log_static(
                paths::THINNED_FRAMES,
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
                    let text = rerun::TextLog::new(text).with_level(level);
                    match stream {
                        Some(s) => {
                            let paths = self.stream_paths(&s);
                            self.log(&paths.log, &text);
                        }
                        None => self.log(paths::TELEMETRY_LOG, &text),
                    }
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
                paths::TELEMETRY_LOG,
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
            paths::TELEMETRY_LOG,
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
                paths::THINNED_FRAMES,
                &rerun::Scalars::single(thinned as f64),
            );
        }
        let dropped = self.shared.dropped.load(Ordering::Relaxed);
        #[expect(clippy::cast_precision_loss, reason = "a frame count far below 2^52")]
        self.log(
            paths::DROPPED_FRAMES,
            &rerun::Scalars::single(dropped as f64),
        );
        if dropped > self.reported_dropped {
            self.log(
                paths::TELEMETRY_LOG,
                &rerun::TextLog::new(format!(
                    "Rerun logging behind: dropped {} frame(s), {dropped} in total",
                    dropped - self.reported_dropped
                ))
                .with_level(rerun::TextLogLevel::WARN),
            );
            self.reported_dropped = dropped;
        }
    }

    /// The stream's entity paths, logging its static parts (and a new blueprint) the first
    /// time the stream is seen.
    fn stream_paths(&mut self, stream: &str) -> Arc<StreamPaths> {
        if let Some(state) = self.streams.get(stream) {
            return state.paths.clone();
        }
        let paths = StreamPaths::new(paths::stream_root(stream));
        self.streams.insert(
            stream.to_owned(),
            StreamState {
                paths: paths.clone(),
                pinhole: None,
                recent: VecDeque::new(),
                pending_truth: VecDeque::new(),
                frames_without_truth: 0,
                maps: StreamMaps::default(),
            },
        );
        self.stream_paths.push(paths.clone());
        self.log_static(&paths.scene, &rerun::ViewCoordinates::RDF());
        let stages = super::record::StageTimings::default().named();
        for ((name, _), path) in stages.iter().zip(&paths.timings) {
            self.log_static(
                path,
                &rerun::SeriesLines::new().with_names([format!("{name} (ms)")]),
            );
        }
        for (path, name) in [
            (&paths.warm, "warm start (1) / cold (0)"),
            (&paths.iterations, "GRU iterations"),
            (&paths.final_residual, "last iteration mean |ΔD| (1/4 px)"),
            (&paths.epe, "end-point error (px)"),
            (&paths.bad2, "pixels with error > 2 px (%)"),
        ] {
            self.log_static(path, &rerun::SeriesLines::new().with_names([name]));
        }
        let layout = blueprint::layout(&self.stream_paths);
        if let Err(err) = layout.send(
            &self.rec,
            rerun::blueprint::BlueprintActivation {
                make_active: true,
                make_default: true,
            },
        ) {
            self.count_error(&err);
        }
        paths
    }
}
