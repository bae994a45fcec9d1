//! `scvd serve`: serve stereo streams over iceoryx2 shared memory.
//!
//! The main thread owns the iceoryx2 node and sleeps on a WaitSet that
//! wakes for SIGINT/SIGTERM and a status interval (publish per-stream
//! status, clean up nodes of processes that died). Each stream runs its own
//! receiver and worker threads ([`crate::stream`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use scv_client::ipc::{self, ABANDONED_CREATION_AGE, StreamQos};
use scv_client::protocol::{FrameLimits, PixelFormat, StreamName};

use crate::args::{
    NetworkArgs, check_iters, check_scaled_limits, parse_min_confidence, parse_size,
};
use crate::calibration::StereoCalibration;
use crate::service::Ipc;
use crate::stream::{RunningStream, StreamConfig};
use crate::warm::WarmConfig;

/// Arguments of `scvd serve`.
#[derive(Debug, clap::Args)]
#[command(after_help = "\
Each stream NAME gets the services scv/NAME/frames (camera -> daemon, with a \
wake-up event), scv/NAME/disparity (daemon -> subscribers, with an event), \
scv/NAME/answers (one header per frame taken) and scv/NAME/status. \
See docs/protocol.md.

Examples:
  scvd serve --stream cam0
  scvd serve --stream left_rig --stream right_rig --threads 4 --warm-iters 3
  scv stream --stream cam0 --synthetic --rate 10   (in another shell)")]
pub struct ServeArgs {
    #[command(flatten)]
    pub daemon: DaemonArgs,
    #[command(flatten)]
    pub rerun: crate::telemetry::RerunArgs,
}

/// Options shared by `scvd serve` and `scvd demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DaemonArgs {
    /// Stream to serve (repeat for several); each has its own engine and warm state. Default:
    /// the streams of --streams-file, else `cam0`.
    #[arg(long = "stream", value_name = "NAME")]
    pub streams: Vec<StreamName>,
    /// A stream's stereo calibration, `STREAM=FILE` (an OpenCV FileStorage file) or
    /// `STREAM=LEFT.yaml,RIGHT.yaml` (a ROS camera_info pair); repeat for several streams (the
    /// stream is served). The stream then takes raw frames (flag bit 1) and publishes depth,
    /// depth_mm, points and rectified_left (docs/calibration.md).
    #[arg(long = "calibration", value_name = "STREAM=FILE[,RIGHT]", value_parser = parse_stream_calibration)]
    pub calibrations: Vec<StreamCalibrationArg>,
    /// A YAML file of streams and their calibrations, for many streams:
    /// `streams: [{name: cam0, calibration: rig.yml}, {name: cam1, calibration: l.yaml,
    /// calibration_right: r.yaml}]` (relative paths are relative to the file).
    #[arg(long, value_name = "FILE")]
    pub streams_file: Option<PathBuf>,
    /// iceoryx2 domain: processes only meet within one domain ($SCV_DOMAIN).
    #[arg(long, default_value_t = ipc::default_domain())]
    pub domain: String,
    #[command(flatten)]
    pub network: NetworkArgs,
    /// Update iterations of a warm start.
    #[arg(long, default_value_t = 3)]
    pub warm_iters: usize,
    /// Never start warm (every frame cold).
    #[arg(long)]
    pub no_warm_start: bool,
    /// Start cold when the camera's sequence jumped by more than this between two frames the
    /// daemon took since the state's frame (frames the daemon dropped itself under newest-wins
    /// do not count, so an overloaded stream stays warm).
    #[arg(long, value_name = "FRAMES", default_value_t = 4)]
    pub warm_max_gap: u64,
    /// Start cold when capture times are further apart than this.
    #[arg(long, value_name = "MS", default_value_t = 1000)]
    pub warm_max_pause_ms: u64,
    /// Recompute a warm frame cold when its final residual exceeds this many
    /// times the stream's typical cold final residual.
    #[arg(long, default_value_t = 4.0)]
    pub divergence_factor: f32,
    #[command(flatten)]
    pub keyframes: crate::warm::KeyframeArgs,
    /// Largest accepted frame width; larger frames are answered with an error. Memory grows
    /// with the frame: about 0.7 GB for 1920x1080, 1.4 GB for 2048x2048, 5.4 GB for 4096x4096
    /// (the network's arena, plus 44 bytes per pixel for the sub-pixel refinement).
    #[arg(long, value_name = "PX", default_value_t = scv_client::protocol::DEFAULT_MAX_SIDE_PX)]
    pub max_width: u32,
    /// Largest accepted frame height.
    #[arg(long, value_name = "PX", default_value_t = scv_client::protocol::DEFAULT_MAX_SIDE_PX)]
    pub max_height: u32,
    /// Disparity subscribers per stream (each costs shared memory, see docs/protocol.md).
    #[arg(long, default_value_t = 4)]
    pub max_subscribers: usize,
    /// Cameras per stream.
    #[arg(long, default_value_t = 2)]
    pub max_cameras: usize,
    /// Mark depth, depth_mm and points invalid (NaN, 0, NaN) where the network's confidence
    /// (the `confidence` output, 0..=1) is below this; the disparity is never masked. 0: off.
    /// How many pixels a threshold keeps and how good they are: docs/accuracy.md, "Confidence".
    #[arg(long, value_name = "0..1", default_value_t = 0.0, value_parser = parse_min_confidence)]
    pub min_confidence: f32,
    /// Frames a camera may queue for the daemon.
    #[arg(long, default_value_t = 2)]
    pub frame_queue: usize,
    /// Frame size the disparity segment is first sized for, WIDTHxHEIGHT (it grows).
    #[arg(long, value_name = "WxH", default_value = "640x480", value_parser = parse_size)]
    pub initial_size: (u32, u32),
    /// How often per-stream status is published.
    #[arg(long, value_name = "MS", default_value_t = 1000)]
    pub status_period_ms: u64,
    /// While a stream's engine is idle and its camera sends at a steady rate, spin up to this
    /// long around each predicted frame instead of sleeping through it: the hand-off skips the
    /// host's wake-up latency (tens of us). 0 sleeps only. Irregular or stopped cameras are
    /// never spun for.
    #[arg(long, value_name = "US", default_value_t = 250)]
    pub spin_us: u64,
}

/// `--calibration STREAM=FILE[,RIGHT]`.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamCalibrationArg {
    pub stream: StreamName,
    pub file: PathBuf,
    pub right_file: Option<PathBuf>,
}

impl StreamCalibrationArg {
    /// The calibration, read and checked.
    pub fn load(&self) -> anyhow::Result<crate::outputs::StreamCalibration> {
        let calibration = match &self.right_file {
            Some(right) => StereoCalibration::load_ros(&self.file, right)?,
            None => StereoCalibration::load_opencv(&self.file)?,
        };
        Ok(crate::outputs::StreamCalibration::new(calibration)?)
    }
}

pub fn parse_stream_calibration(value: &str) -> Result<StreamCalibrationArg, String> {
    let (stream, files) = value
        .split_once('=')
        .ok_or_else(|| format!("{value:?} is not STREAM=FILE or STREAM=LEFT.yaml,RIGHT.yaml"))?;
    let stream = StreamName::new(stream).map_err(|e| e.to_string())?;
    let (file, right_file) = match files.split_once(',') {
        Some((l, r)) => (PathBuf::from(l), Some(PathBuf::from(r))),
        None => (PathBuf::from(files), None),
    };
    if file.as_os_str().is_empty()
        || right_file
            .as_ref()
            .is_some_and(|r| r.as_os_str().is_empty())
    {
        return Err(format!("{value:?} names an empty file"));
    }
    Ok(StreamCalibrationArg {
        stream,
        file,
        right_file,
    })
}

fn report_removed(paths: &[PathBuf]) {
    for path in paths {
        eprintln!(
            "scvd: removed {}, a service file a killed process left half-written",
            path.display()
        );
    }
}

/// While it lives, a named thread that removes the domain's abandoned half-created service
/// files ([`scv_client::domain::remove_abandoned_service_configs`]) every 200 ms: the daemon's
/// own service creation may be waiting on one. Stopped and joined on drop.
struct AbandonedCreationWatchdog {
    stop: Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl AbandonedCreationWatchdog {
    fn start(domain: &str) -> Self {
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        report_removed(&scv_client::domain::remove_abandoned_service_configs(
            domain,
            ABANDONED_CREATION_AGE,
        ));
        let (flag, domain) = (stop.clone(), domain.to_owned());
        let thread = std::thread::Builder::new()
            .name("scvd-creation-watchdog".to_owned())
            .spawn(move || {
                while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(200));
                    report_removed(&scv_client::domain::remove_abandoned_service_configs(
                        &domain,
                        ABANDONED_CREATION_AGE,
                    ));
                }
            })
            .ok();
        Self { stop, thread }
    }
}

impl Drop for AbandonedCreationWatchdog {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// The streams of a `--streams-file`: their names and calibrations.
pub fn read_streams_file(
    path: &Path,
) -> anyhow::Result<Vec<(StreamName, Option<StreamCalibrationArg>)>> {
    use yaml_rust2::{Yaml, YamlLoader};
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the streams file {}", path.display()))?;
    let docs = YamlLoader::load_from_str(&text).map_err(|e| {
        anyhow::anyhow!("the streams file {} is not valid YAML: {e}", path.display())
    })?;
    let base = path.parent().unwrap_or(Path::new("."));
    let Some(Yaml::Array(entries)) = docs.first().map(|d| &d["streams"]) else {
        anyhow::bail!(
            "the streams file {} has no `streams:` list (streams: [{{name: cam0, calibration: rig.yml}}])",
            path.display()
        );
    };
    let mut streams = Vec::new();
    for (i, entry) in entries.iter().enumerate() {
        let field = |key: &str| -> anyhow::Result<Option<String>> {
            match &entry[key] {
                Yaml::BadValue | Yaml::Null => Ok(None),
                Yaml::String(s) => Ok(Some(s.clone())),
                other => anyhow::bail!(
                    "entry {i} of the streams file {}: `{key}` is {other:?}, not text",
                    path.display()
                ),
            }
        };
        let name = field("name")?.with_context(|| {
            format!(
                "entry {i} of the streams file {} has no `name`",
                path.display()
            )
        })?;
        let name = StreamName::new(&name).map_err(|e| {
            anyhow::anyhow!("entry {i} of the streams file {}: {e}", path.display())
        })?;
        let calibration = field("calibration")?.map(|f| base.join(f));
        let right = field("calibration_right")?.map(|f| base.join(f));
        anyhow::ensure!(
            right.is_none() || calibration.is_some(),
            "entry {i} ({name}) of the streams file {} has calibration_right without calibration",
            path.display()
        );
        let calibration = calibration.map(|file| StreamCalibrationArg {
            stream: name.clone(),
            file,
            right_file: right,
        });
        streams.push((name, calibration));
    }
    Ok(streams)
}

/// Runs `scvd serve`.
pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let telemetry = crate::telemetry::Telemetry::start(&args.rerun, "scvd serve")
        .context("cannot start Rerun")?;
    if let Some(telemetry) = &telemetry {
        telemetry.announce();
    }
    let daemon = Daemon::start(&args.daemon, telemetry.as_ref().map(|t| t.handle()))?;
    eprintln!(
        "scvd: serving {} in domain {:?} with model {} (pid {})",
        daemon
            .streams
            .iter()
            .map(|s| s.name.to_string())
            .collect::<Vec<_>>()
            .join(", "),
        args.daemon.domain,
        daemon.model_name,
        std::process::id()
    );
    let stop = AtomicBool::new(false);
    let reason = daemon.run_until(&stop, |_| {})?;
    eprintln!("scvd: {reason}; finishing the frames in flight");
    let result = daemon.shutdown();
    if let Some(t) = telemetry {
        let stats = t.shutdown(Duration::from_secs(10));
        eprintln!("scvd: rerun: {stats}");
    }
    result
}

/// A running daemon: its node and streams.
pub struct Daemon {
    node: Node<Ipc>,
    /// The served streams.
    pub streams: Vec<RunningStream>,
    /// The model's name.
    pub model_name: String,
    started: Instant,
    status_period: Duration,
}

impl Daemon {
    /// Loads the model, creates every stream's services and starts its threads.
    pub fn start(
        args: &DaemonArgs,
        telemetry: Option<crate::telemetry::TelemetryHandle>,
    ) -> anyhow::Result<Self> {
        let network = args.network.load()?;
        check_iters("--warm-iters", args.warm_iters, 1)?;
        let (model, cold_iters, input_scale, refine_iters) = (
            network.model,
            network.cold_iters,
            network.input_scale,
            network.refine_iters,
        );
        let model_name = format!("{} ({})", model.name(), network.model_path.display());
        check_scaled_limits(input_scale, args.max_width, args.max_height)?;
        eprintln!("scvd: network input scale {input_scale}");
        let mut names = args.streams.clone();
        let mut calibration_args = args.calibrations.clone();
        if let Some(file) = &args.streams_file {
            for (name, calibration) in read_streams_file(file)? {
                names.push(name);
                calibration_args.extend(calibration);
            }
        }
        names.extend(calibration_args.iter().map(|c| c.stream.clone()));
        if names.is_empty() {
            names.push(StreamName::new("cam0")?);
        }
        names.sort_by(|a, b| a.as_str().cmp(b.as_str()));
        names.dedup();
        let mut calibrations = std::collections::HashMap::new();
        for arg in &calibration_args {
            anyhow::ensure!(
                !calibrations.contains_key(&arg.stream),
                "stream {} has two calibrations",
                arg.stream
            );
            let calibration = arg.load()?;
            let rig = calibration.rig;
            eprintln!(
                "scvd: stream {}: calibration {}: rectified f {:.2} px, baseline {:.4}{}",
                arg.stream,
                calibration.calibration.path.display(),
                rig.fx_px,
                rig.baseline_m,
                calibration
                    .calibration
                    .image_size
                    .map_or(String::new(), |(w, h)| format!(", {w}x{h} frames"))
            );
            calibrations.insert(arg.stream.clone(), Arc::new(calibration));
        }
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        let threads = if args.network.threads == 0 {
            (cores / names.len().max(1)).max(1)
        } else {
            args.network.threads
        };
        let node = ipc::create_node::<Ipc>(&args.domain, "scvd")?;
        // Resources of a daemon (or client) that was killed are removed now,
        // before the services are opened again.
        node.try_cleanup_dead_nodes();
        // A process killed while it created a service leaves half-written files that make
        // this daemon wait for them (iceoryx2 waits for a dynamic configuration without end):
        // a watchdog removes such files while the services are created.
        let watchdog = AbandonedCreationWatchdog::start(&args.domain);
        let qos = StreamQos {
            frame_queue: args.frame_queue.max(1),
            max_cameras: args.max_cameras.max(1),
            max_subscribers: args.max_subscribers.max(1),
            ..StreamQos::default()
        };
        let (initial_width, initial_height) = args.initial_size;
        let mut streams = Vec::new();
        for name in names {
            let config = StreamConfig {
                name: name.clone(),
                cold_iters,
                warm_iters: args.warm_iters,
                warm: WarmConfig {
                    enabled: !args.no_warm_start,
                    max_sequence_gap: args.warm_max_gap.max(1),
                    max_pause: Duration::from_millis(args.warm_max_pause_ms),
                    divergence_factor: args.divergence_factor,
                    ..args.keyframes.config()
                },
                limits: FrameLimits {
                    max_width: args.max_width,
                    max_height: args.max_height,
                },
                qos,
                threads,
                input_scale,
                refine_iters,
                initial_pixels: initial_width as usize * initial_height as usize,
                telemetry: telemetry.clone(),
                spin: scv_client::wait::SpinPolicy::from_micros(args.spin_us),
                calibration: calibrations.get(&name).cloned(),
                min_confidence: args.min_confidence,
            };
            let footprint =
                qos.footprint_bytes(initial_width, initial_height, PixelFormat::Rgb8, 1);
            eprintln!(
                "scvd: stream {name}: shared memory about {:.1} MiB for one {initial_width}x{initial_height} RGB camera",
                footprint as f64 / (1024.0 * 1024.0)
            );
            let stream = match RunningStream::start(&node, config.clone(), model.clone()) {
                Err(e) if format!("{e:?}").contains("HangsInCreation") => {
                    // A creator that died before this daemon started: the open waited for it
                    // for iceoryx2's creation timeout, so its files are abandoned now.
                    let removed = scv_client::domain::remove_abandoned_service_configs(
                        &args.domain,
                        Duration::from_millis(500),
                    );
                    anyhow::ensure!(
                        !removed.is_empty(),
                        "stream {name}: {e} (no abandoned service file found to remove)"
                    );
                    report_removed(&removed);
                    RunningStream::start(&node, config, model.clone())?
                }
                other => other?,
            };
            streams.push(stream);
        }
        drop(watchdog);
        Ok(Self {
            node,
            streams,
            model_name,
            started: Instant::now(),
            status_period: Duration::from_millis(args.status_period_ms.max(10)),
        })
    }

    /// Sleeps on the WaitSet until SIGINT/SIGTERM or until `stop` is set
    /// (checked at every status tick); `on_tick` sees each status round.
    /// Returns why it stopped.
    pub fn run_until(
        &self,
        stop: &AtomicBool,
        mut on_tick: impl FnMut(&[scv_client::protocol::StreamStatus]),
    ) -> anyhow::Result<&'static str> {
        let waitset = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<Ipc>()
            .map_err(|e| anyhow::anyhow!("cannot create the WaitSet: {e:?}"))?;
        let tick = waitset
            .attach_interval(self.status_period)
            .map_err(|e| anyhow::anyhow!("cannot attach the status interval: {e:?}"))?;
        self.publish_status();
        loop {
            let mut ticked = false;
            let result = waitset
                .wait_and_process_once(|id| {
                    if id.has_event_from(&tick) {
                        ticked = true;
                    }
                    CallbackProgression::Continue
                })
                .map_err(|e| anyhow::anyhow!("WaitSet wait failed: {e:?}"))?;
            match result {
                WaitSetRunResult::TerminationRequest => {
                    return Ok("signal received (SIGINT or SIGTERM)");
                }
                // An interrupted wait is no termination request by itself:
                // SIGSTOP + SIGCONT (Ctrl-Z, a debugger, `kill -STOP`) make
                // epoll_wait fail with EINTR too. SIGINT and SIGTERM set
                // iceoryx2's termination flag, which the next wait reports
                // as `TerminationRequest` before it sleeps.
                WaitSetRunResult::Interrupt => {}
                WaitSetRunResult::StopRequest | WaitSetRunResult::AllEventsHandled => {}
            }
            if ticked {
                self.node.try_cleanup_dead_nodes();
                let statuses = self.publish_status();
                on_tick(&statuses);
                if let Some(stream) = self.streams.iter().find(|s| s.is_finished()) {
                    anyhow::bail!("stream {} stopped unexpectedly", stream.name);
                }
            }
            if stop.load(Ordering::SeqCst) {
                return Ok("stop requested");
            }
        }
    }

    fn publish_status(&self) -> Vec<scv_client::protocol::StreamStatus> {
        let uptime = self.started.elapsed().as_nanos() as u64;
        self.streams
            .iter()
            .map(|s| s.publish_status(uptime))
            .collect()
    }

    /// Stops every stream (in-flight frames are finished and published),
    /// publishes a last status and reports the totals.
    pub fn shutdown(self) -> anyhow::Result<()> {
        for stream in &self.streams {
            stream.request_stop();
        }
        let uptime = self.started.elapsed().as_nanos() as u64;
        let mut clean = true;
        for stream in self.streams {
            let name = stream.name.clone();
            let counters = stream.counters.clone();
            clean &= stream.join();
            let s = counters.snapshot(&name, uptime);
            eprintln!(
                "scvd: stream {name}: taken {} = ok {} + dropped {} + invalid {} + failed {}",
                s.frames_taken, s.frames_ok, s.frames_dropped, s.frames_invalid, s.frames_failed
            );
        }
        anyhow::ensure!(clean, "a stream thread panicked");
        Ok(())
    }
}
