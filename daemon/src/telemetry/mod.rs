//! Rerun telemetry: what the daemon sees and what the network does inside,
//! streamed live or to a file, without ever making inference wait.
//!
//! Brief overview: [`RerunArgs`] (the `--rerun …` flags shared by `scvd infer`,
//! `serve` and `demo`) start a [`Telemetry`] with [`Telemetry::start`], which
//! returns `None` when Rerun is off (then nothing Rerun-related exists). The
//! inference side takes a recycled [`FrameRecord`] with
//! [`TelemetryHandle::record`], fills it (plain copies into buffers that keep
//! their capacity), and gives it back with [`TelemetryHandle::submit`]. Both
//! never block: when the `scv-rerun` thread is behind, the frame is dropped
//! and counted. The thread owns the `RecordingStream`, does all encoding
//! (JPEG, quantisation, confidence, depth, point clouds), logs, and returns the
//! record to the pool. [`Telemetry::shutdown`] flushes with a timeout.
//!
//! The entity layout, the CLI syntax and the blueprint are described in
//! `docs/rerun.md`.

mod args;
mod blob_batch;
mod blueprint;
mod cpu_budget;
mod direct_file;
mod frame;
mod grpc_sink;
mod logger;
mod maps;
pub mod paths;
mod priority;
mod record;
mod rrd_file;

use scv_kernels::Capture;
use std::fmt;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use args::{
    Compression, CpuLimit, DEFAULT_CONNECT_URL, DEFAULT_CPU_LIMIT_PERCENT, DEFAULT_PORT,
    ImageCodec, RerunArgs, RerunMode, RerunModeError, parse_cpu_limit, parse_iteration,
};
pub use frame::FrameView;
pub use record::{Calibration, FrameRecord};

/// Rerun's batching time where no viewer is known to watch (`save`, `serve`). Every entity's
/// rows leave as one chunk per batch (or once they hold [`BATCH_MAX_BYTES`]; the logging thread
/// flushes every entity at this interval itself, because Rerun skips its next tick after such
/// a flush). Each chunk costs Rerun's encoder and writer a fixed amount, but each batch is also
/// a burst of work for the writer (or the gRPC path) that delays frames whose inference it
/// overlaps; this interval was chosen by the frame latency it gives (docs/rerun.md, "Overhead").
/// A viewer attached to `serve` sees a frame up to this late.
const UNWATCHED_FLUSH_MS: u64 = 250;
/// Bytes of one entity's rows at which they are sent on before the batch time is up, by the
/// logger's own map and JPEG batches and by Rerun's batcher (whose default is 2 MiB): large
/// enough that a 640x480 stream's disparity maps leave as one chunk a batch (fewer, larger
/// chunks cost the logging threads less), small enough to bound the memory an entity's pending
/// rows take at larger sizes.
const BATCH_MAX_BYTES: u64 = 16 << 20;
/// Rerun's batching time towards a viewer (`connect`, `spawn`): Rerun's own for live streams.
const WATCHED_FLUSH_MS: u64 = 8;

/// Records queued for the logging thread before frames are dropped.
const QUEUE_CAPACITY: usize = 4;
/// Records in the pool: the queue, the one being logged, and a few being filled.
const POOL_SIZE: usize = QUEUE_CAPACITY + 4;
/// Frames waiting in the queue at which, under a CPU limit, the next frames are thinned (logged
/// with only their disparity, which the logging thread gets through several times faster)
/// until it catches up, rather than dropped once the queue is full.
const THIN_WHEN_QUEUED: usize = QUEUE_CAPACITY / 2;

/// Why telemetry could not start.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    #[error("could not start the Rerun recording ({mode})")]
    Recording {
        mode: RerunMode,
        #[source]
        source: rerun::RecordingStreamError,
    },
    #[error("invalid --rerun-memory-limit {value:?}: {message}")]
    MemoryLimit { value: String, message: String },
    #[error("could not open the Rerun file")]
    File(#[from] rrd_file::RrdFileError),
    #[error(transparent)]
    Serve(#[from] grpc_sink::GrpcServeError),
    #[error("could not start the scv-rerun thread")]
    Thread(#[source] std::io::Error),
    #[error("the scv-rerun thread ended while opening the recording")]
    ThreadDied,
}

/// Counters, readable at any time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TelemetryStats {
    /// Records accepted by [`TelemetryHandle::submit`].
    pub submitted: u64,
    /// Frames dropped because the logging thread was behind.
    pub dropped: u64,
    /// Frames logged with only their disparity (no input images, other maps or internals)
    /// because the logging threads were over `--rerun-cpu-limit`, or behind by
    /// [`THIN_WHEN_QUEUED`] frames under that limit.
    pub thinned: u64,
    /// Records fully logged.
    pub logged: u64,
    /// Rerun calls that returned an error.
    pub log_errors: u64,
}

impl fmt::Display for TelemetryStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} frames logged, {} of them without images (over --rerun-cpu-limit, or behind); \
             {} dropped (logging behind); {} Rerun errors",
            self.logged, self.thinned, self.dropped, self.log_errors
        )
    }
}

/// What the logging thread receives.
enum Message {
    Frame(Box<FrameRecord>),
    /// Only `stream`, `sequence`, `capture_time_nanos` and `ground_truth` are set.
    GroundTruth(Box<FrameRecord>),
    Text {
        stream: Option<String>,
        level: &'static str,
        text: String,
    },
    /// Log what is queued, then flush until `deadline`.
    Shutdown {
        deadline: Instant,
    },
}

/// State shared by the handles and the logging thread.
struct Shared {
    #[expect(
        clippy::vec_box,
        reason = "records travel boxed through the queue and back; the pool keeps the boxes"
    )]
    pool: Mutex<Vec<Box<FrameRecord>>>,
    /// Signalled when a record returns to the pool (for `--rerun-lossless`).
    returned: Condvar,
    submitted: AtomicU64,
    dropped: AtomicU64,
    thinned: AtomicU64,
    /// Frames in the queue, not yet taken by the logging thread.
    queued_frames: AtomicUsize,
    logged: AtomicU64,
    log_errors: AtomicU64,
    closing: AtomicBool,
    /// Set by the logging thread while its threads are over `--rerun-cpu-limit`.
    over_cpu_limit: AtomicBool,
    /// The inference threads' waits between frames, which the CPU limit gives the logging.
    engine_idle: Mutex<cpu_budget::EngineIdle>,
    /// Time the inference threads spent handing frames over (copying them into records), in
    /// nanoseconds: logging work that the CPU limit charges with the logging threads' own.
    handoff_nanos: AtomicU64,
}

impl Shared {
    fn give_back(&self, mut record: Box<FrameRecord>) {
        record.clear();
        if let Ok(mut pool) = self.pool.lock() {
            pool.push(record);
        }
        self.returned.notify_one();
    }

    fn stats(&self) -> TelemetryStats {
        TelemetryStats {
            submitted: self.submitted.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            thinned: self.thinned.load(Ordering::Relaxed),
            logged: self.logged.load(Ordering::Relaxed),
            log_errors: self.log_errors.load(Ordering::Relaxed),
        }
    }
}

/// Logging cadence.
#[derive(Debug, Clone, Copy)]
struct Cadence {
    internals_every: u32,
    /// `--rerun-encoded-cost-iteration`.
    encoded_cost_iteration: usize,
    images_every: u32,
    /// Wait for the logging thread instead of dropping.
    lossless: bool,
    /// Whether a CPU limit applies (`--rerun-cpu-limit` other than `none`, not lossless).
    limited: bool,
}

/// A cheap, cloneable handle for inference threads (one per stream worker).
/// Never blocks.
#[derive(Clone)]
pub struct TelemetryHandle {
    sender: SyncSender<Message>,
    shared: Arc<Shared>,
    cadence: Cadence,
}

impl fmt::Debug for TelemetryHandle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TelemetryHandle")
            .field("stats", &self.shared.stats())
            .finish_non_exhaustive()
    }
}

impl TelemetryHandle {
    /// Whether the frame with this sequence number should capture the network
    /// internals (ask the engine for them only then): on their cadence, and not while the
    /// logging is over `--rerun-cpu-limit`.
    pub fn wants_internals(&self, sequence: u64) -> bool {
        self.cadence.internals_every > 0
            && sequence.is_multiple_of(u64::from(self.cadence.internals_every))
            && !self.thins_frames()
    }

    /// What the engine should capture of the frame with this sequence number: the matching
    /// internals (the top-K candidates, the encoded costs, the disparity of each iteration)
    /// when [`Self::wants_internals`], else nothing.
    pub fn capture(&self, sequence: u64) -> Capture {
        if self.wants_internals(sequence) {
            Capture::Matching
        } else {
            Capture::None
        }
    }

    /// Which iteration's encoded displacement features a capture should record (the engine's
    /// `InferRequest::encoded_cost_iteration`): `--rerun-encoded-cost-iteration`.
    pub fn encoded_cost_iteration(&self) -> usize {
        self.cadence.encoded_cost_iteration
    }

    /// Whether the frame with this sequence number logs images (copy them
    /// into the record only then): their cadence, whatever the CPU limit says.
    pub fn wants_images(&self, sequence: u64) -> bool {
        sequence.is_multiple_of(u64::from(self.cadence.images_every))
    }

    /// Whether frames are thinned now: under a CPU limit (never with `--rerun-lossless` or
    /// `--rerun-cpu-limit none`), while the logging threads are over it or the logging thread
    /// is [`THIN_WHEN_QUEUED`] frames behind.
    pub fn thins_frames(&self) -> bool {
        self.cadence.limited
            && (self.shared.over_cpu_limit.load(Ordering::Relaxed)
                || self.shared.queued_frames.load(Ordering::Relaxed) >= THIN_WHEN_QUEUED)
    }

    /// A cleared record from the pool, or `None` (counted as a dropped frame)
    /// when every record is still queued or being logged. With
    /// `--rerun-lossless` it waits for a record instead.
    pub fn record(&self) -> Option<Box<FrameRecord>> {
        if self.shared.closing.load(Ordering::Relaxed) {
            return None;
        }
        let mut pool = self.shared.pool.lock().ok()?;
        if self.cadence.lossless {
            while pool.is_empty() && !self.shared.closing.load(Ordering::Relaxed) {
                pool = self.shared.returned.wait(pool).ok()?;
            }
        }
        let record = pool.pop();
        drop(pool);
        if record.is_none() {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        }
        record
    }

    /// Queues a filled record; when the queue is full the frame is dropped,
    /// counted, and the record goes back to the pool (with
    /// `--rerun-lossless` it waits for room instead). Returns whether it was
    /// queued.
    pub fn submit(&self, record: Box<FrameRecord>) -> bool {
        if self.shared.closing.load(Ordering::Relaxed) {
            self.shared.give_back(record);
            return false;
        }
        // Counted before it is sent, so the logging thread's decrement never comes first.
        self.shared.queued_frames.fetch_add(1, Ordering::Relaxed);
        let sent = if self.cadence.lossless {
            self.sender
                .send(Message::Frame(record))
                .map_err(|mpsc::SendError(m)| TrySendError::Disconnected(m))
        } else {
            self.sender.try_send(Message::Frame(record))
        };
        match sent {
            Ok(()) => {
                self.shared.submitted.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Full(Message::Frame(record)))
            | Err(TrySendError::Disconnected(Message::Frame(record))) => {
                self.shared.queued_frames.fetch_sub(1, Ordering::Relaxed);
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                self.shared.give_back(record);
                false
            }
            Err(_) => false,
        }
    }

    /// Sends the ground-truth disparity (`height x width`, pixels) of a frame
    /// from a place other than the one that submits the frame (the demo's
    /// synthetic camera); the logging thread pairs it with the frame's
    /// disparity by stream and sequence number, whichever comes first, and
    /// logs the error map and metrics. Never blocks; returns whether it was
    /// queued.
    pub fn submit_ground_truth(
        &self,
        stream: &str,
        sequence: u64,
        width: usize,
        height: usize,
        ground_truth: &[f32],
    ) -> bool {
        if !self.wants_images(sequence) {
            return false;
        }
        let Some(mut record) = self.record() else {
            return false;
        };
        record.set_stream(stream);
        record.sequence = sequence;
        if record
            .ground_truth
            .set(1, height, width, ground_truth)
            .is_err()
        {
            self.shared.give_back(record);
            return false;
        }
        match self.sender.try_send(Message::GroundTruth(record)) {
            Ok(()) => true,
            Err(TrySendError::Full(Message::GroundTruth(record)))
            | Err(TrySendError::Disconnected(Message::GroundTruth(record))) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                self.shared.give_back(record);
                false
            }
            Err(_) => false,
        }
    }

    /// Logs a text entry (a dropped or failed frame, a state change) under
    /// `/<stream>/log`, or `/telemetry/log` without a stream. `level` is one
    /// of rerun's `TextLogLevel` names ("ERROR", "WARN", "INFO", ...). Dropped
    /// (and counted) when the queue is full; returns whether it was queued.
    pub fn log_text(
        &self,
        stream: Option<&str>,
        level: &'static str,
        text: impl Into<String>,
    ) -> bool {
        let message = Message::Text {
            stream: stream.map(str::to_owned),
            level,
            text: text.into(),
        };
        let queued = self.sender.try_send(message).is_ok();
        if !queued {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
        }
        queued
    }

    /// Current counters.
    pub fn stats(&self) -> TelemetryStats {
        self.shared.stats()
    }
}

/// The running telemetry: the `scv-rerun` thread and a handle to it.
pub struct Telemetry {
    handle: TelemetryHandle,
    thread: Option<JoinHandle<()>>,
    done: Receiver<()>,
    mode: RerunMode,
    viewer_url: Option<String>,
}

impl fmt::Debug for Telemetry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Telemetry")
            .field("mode", &self.mode)
            .field("stats", &self.handle.stats())
            .finish_non_exhaustive()
    }
}

impl std::ops::Deref for Telemetry {
    type Target = TelemetryHandle;

    fn deref(&self) -> &TelemetryHandle {
        &self.handle
    }
}

/// How long [`Drop`] waits for the logging thread when `shutdown` was not called.
const DROP_FLUSH_TIMEOUT: Duration = Duration::from_secs(10);

impl Telemetry {
    /// Starts telemetry as `args` say; `Ok(None)` when `--rerun off`.
    /// `application_id` names the recording (e.g. `"scvd serve"`).
    pub fn start(
        args: &RerunArgs,
        application_id: &'static str,
    ) -> Result<Option<Self>, TelemetryError> {
        if args.rerun == RerunMode::Off {
            return Ok(None);
        }
        // Validate what can fail before any thread exists.
        let memory_limit = match &args.rerun {
            RerunMode::Serve { .. } => Some(
                rerun::MemoryLimit::parse(&args.rerun_memory_limit).map_err(|message| {
                    TelemetryError::MemoryLimit {
                        value: args.rerun_memory_limit.clone(),
                        message,
                    }
                })?,
            ),
            _ => None,
        };
        let shared = Arc::new(Shared {
            pool: Mutex::new((0..POOL_SIZE).map(|_| Box::default()).collect()),
            returned: Condvar::new(),
            submitted: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            thinned: AtomicU64::new(0),
            queued_frames: AtomicUsize::new(0),
            logged: AtomicU64::new(0),
            log_errors: AtomicU64::new(0),
            closing: AtomicBool::new(false),
            over_cpu_limit: AtomicBool::new(false),
            engine_idle: Mutex::new(cpu_budget::EngineIdle::new(Instant::now())),
            handoff_nanos: AtomicU64::new(0),
        });
        let (sender, receiver) = mpsc::sync_channel(QUEUE_CAPACITY);
        let (done_tx, done) = mpsc::sync_channel(1);
        let (opened_tx, opened) = mpsc::sync_channel(1);
        // `--rerun-lossless` lifts the CPU limit.
        let cpu_limit_percent = args.rerun_cpu_limit.0.filter(|_| !args.rerun_lossless);
        let cadence = Cadence {
            internals_every: args.rerun_internals_every,
            encoded_cost_iteration: args.rerun_encoded_cost_iteration,
            images_every: args.rerun_images_every.max(1),
            lossless: args.rerun_lossless,
            limited: cpu_limit_percent.is_some(),
        };
        let options = logger::LoggerOptions {
            jpeg_quality: args.rerun_jpeg_quality,
            image_codec: args.rerun_image_codec,
            depth_stride: usize::try_from(args.rerun_depth_stride).unwrap_or(1).max(1),
            calibration: args.rerun_calibration,
            flush_every: flush_tick(&args.rerun, args.rerun_flush_ms),
            cpu_limit_percent,
        };
        let mode = args.rerun.clone();
        let compression = args.rerun_compression;
        let flush_ms = args.rerun_flush_ms;
        let file_footer = args.rerun_file_footer;
        let thread_shared = shared.clone();
        priority::reuse_freed_memory();
        // The recording is opened on the logging thread after its priority is
        // lowered, so Rerun's own threads (batcher, sinks, server) inherit it.
        let thread = std::thread::Builder::new()
            .name("scv-rerun".to_owned())
            .spawn(move || {
                priority::lower_thread_priority();
                // The logger is made (and has taken its first CPU reading, `--rerun-cpu-limit`)
                // before `start` returns, so the first frame already sees the limit's state.
                let mut logger = match open_recording(
                    &mode,
                    memory_limit,
                    compression,
                    flush_ms,
                    file_footer,
                    application_id,
                ) {
                    Ok((rec, viewer_url)) => {
                        let logger = logger::Logger::new(rec, options, thread_shared);
                        opened_tx.send(Ok(viewer_url)).ok();
                        logger
                    }
                    Err(err) => {
                        opened_tx.send(Err(err)).ok();
                        return;
                    }
                };
                let deadline = logger.run(receiver);
                logger.finish(deadline);
                done_tx.send(()).ok();
            })
            .map_err(TelemetryError::Thread)?;
        let viewer_url = match opened.recv() {
            Ok(Ok(url)) => url,
            Ok(Err(err)) => {
                thread.join().ok();
                return Err(err);
            }
            Err(_) => return Err(TelemetryError::ThreadDied),
        };
        Ok(Some(Self {
            handle: TelemetryHandle {
                sender,
                shared,
                cadence,
            },
            thread: Some(thread),
            done,
            mode: args.rerun.clone(),
            viewer_url,
        }))
    }

    /// Where viewers connect (`rerun+http://IP:PORT/proxy`) when this process serves them
    /// (`--rerun serve`, with port 0 resolved); `None` for the other modes.
    pub fn viewer_url(&self) -> Option<&str> {
        self.viewer_url.as_deref()
    }

    /// Says on stderr where viewers connect, when this process serves them.
    pub fn announce(&self) {
        if let Some(url) = self.viewer_url() {
            eprintln!("scvd: Rerun viewers connect to {url}");
        }
    }

    /// A handle for another thread.
    pub fn handle(&self) -> TelemetryHandle {
        self.handle.clone()
    }

    /// Logs what is queued, flushes the sink, and stops the thread, waiting
    /// at most `timeout` in all. Returns the final counters; a thread that
    /// did not finish in time (e.g. a viewer that never connected) is left
    /// behind, detached.
    pub fn shutdown(mut self, timeout: Duration) -> TelemetryStats {
        self.stop(timeout);
        self.handle.stats()
    }

    fn stop(&mut self, timeout: Duration) {
        let Some(thread) = self.thread.take() else {
            return;
        };
        let deadline = Instant::now() + timeout;
        self.handle.shared.closing.store(true, Ordering::Relaxed);
        self.handle.shared.returned.notify_all();
        // The queue may be full; the thread is draining it, so retry until the deadline.
        let mut message = Message::Shutdown { deadline };
        loop {
            match self.handle.sender.try_send(message) {
                Ok(()) | Err(TrySendError::Disconnected(_)) => break,
                Err(TrySendError::Full(m)) => {
                    if Instant::now() >= deadline {
                        return;
                    }
                    message = m;
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
        }
        match self
            .done
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
        {
            Ok(()) | Err(RecvTimeoutError::Disconnected) => {
                thread.join().ok();
            }
            Err(RecvTimeoutError::Timeout) => {
                eprintln!(
                    "scvd: warning: Rerun did not flush within {timeout:?} ({}); continuing without it",
                    self.mode
                );
            }
        }
    }
}

impl Drop for Telemetry {
    fn drop(&mut self) {
        self.stop(DROP_FLUSH_TIMEOUT);
    }
}

/// The batching time of `mode` (`--rerun-flush-ms`, else the mode's default).
pub fn flush_tick(mode: &RerunMode, flush_ms: Option<u64>) -> Duration {
    let watched = matches!(mode, RerunMode::Connect(_) | RerunMode::Spawn);
    Duration::from_millis(flush_ms.unwrap_or(if watched {
        WATCHED_FLUSH_MS
    } else {
        UNWATCHED_FLUSH_MS
    }))
}

/// The recording for `mode` with its sink (ours for `--rerun-compression off`, Rerun's for
/// `lz4`; a `save` file ends with the chunk manifest only if `file_footer`), and the address
/// viewers connect to when this process serves them.
fn open_recording(
    mode: &RerunMode,
    memory_limit: Option<rerun::MemoryLimit>,
    compression: Compression,
    flush_ms: Option<u64>,
    file_footer: bool,
    application_id: &'static str,
) -> Result<(rerun::RecordingStream, Option<String>), TelemetryError> {
    let flush_tick = flush_tick(mode, flush_ms);
    let builder = rerun::RecordingStreamBuilder::new(application_id).batcher_config(
        rerun::log::ChunkBatcherConfig {
            flush_tick,
            flush_num_bytes: BATCH_MAX_BYTES,
            ..rerun::log::ChunkBatcherConfig::DEFAULT
        },
    );
    let wrap = |source| TelemetryError::Recording {
        mode: mode.clone(),
        source,
    };
    // Rerun's own sinks compress; ours do not.
    let with_sink = |builder: rerun::RecordingStreamBuilder,
                     sink: Box<dyn rerun::sink::LogSink>| {
        let rec = builder.buffered().map_err(wrap)?;
        rec.set_sink(sink);
        Ok(rec)
    };
    let rec = match (mode, compression) {
        (RerunMode::Off, _) => Ok(rerun::RecordingStream::disabled()),
        (RerunMode::Spawn, Compression::Lz4) => builder.spawn().map_err(wrap),
        (RerunMode::Spawn, Compression::Off) => {
            let port = rerun::spawn(&rerun::SpawnOptions::default())
                .map_err(|source| wrap(source.into()))?
                .port;
            let viewer = std::net::SocketAddr::from((std::net::Ipv4Addr::LOCALHOST, port));
            let uri = grpc_sink::viewer_uri(viewer);
            with_sink(builder, Box::new(grpc_sink::UncompressedGrpcSink::new(uri)))
        }
        (RerunMode::Connect(url), Compression::Lz4) => {
            builder.connect_grpc_opts(url.clone()).map_err(wrap)
        }
        (RerunMode::Connect(url), Compression::Off) => {
            let uri = grpc_sink::proxy_uri(url).map_err(wrap)?;
            with_sink(builder, Box::new(grpc_sink::UncompressedGrpcSink::new(uri)))
        }
        (RerunMode::Serve { bind_ip, port }, compression) => {
            let addr = grpc_sink::listen_addr(bind_ip, *port)?;
            let url = grpc_sink::viewer_uri(addr).to_string();
            let options = rerun::ServerOptions {
                memory_limit: memory_limit
                    .unwrap_or_else(|| rerun::MemoryLimit::from_bytes(512 << 20)),
                playback_behavior: rerun::PlaybackBehavior::NewestFirst,
                ..Default::default()
            };
            let rec = match compression {
                Compression::Lz4 => builder
                    .serve_grpc_opts(bind_ip, addr.port(), options)
                    .map_err(wrap)?,
                Compression::Off => {
                    let server = grpc_sink::UncompressedServer::start(addr, options)?;
                    with_sink(builder, Box::new(server))?
                }
            };
            return Ok((rec, Some(url)));
        }
        (RerunMode::Save(path), Compression::Lz4) => {
            let options = rerun::sink::FileSinkOptions {
                write_footer: file_footer,
            };
            let sink = rerun::sink::FileSink::with_options(path, options)
                .map_err(|source| wrap(source.into()))?;
            with_sink(builder, Box::new(sink))
        }
        (RerunMode::Save(path), Compression::Off) => {
            let sink = rrd_file::UncompressedFileSink::create(path, file_footer)?;
            with_sink(builder, Box::new(sink))
        }
    };
    rec.map(|rec| (rec, None))
}

#[cfg(test)]
mod tests;
