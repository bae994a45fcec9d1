//! Frames/s of the engine on a synthetic moving stereo sequence with Rerun
//! off, saving to a file, and serving with no viewer connected — the same
//! `Telemetry` code as `scvd` (the daemon library's `telemetry`), images
//! every frame and internals every `--internals-every` frames.
//!
//! `--rate FPS` paces the frames like a camera (a fixed schedule, below the
//! engine's capacity) instead of running them back to back: then what counts is
//! each frame's latency (inference plus the hand-off to the logger), printed as
//! p50/p99 per mode, while the logging threads use the idle time between frames.
//!
//! Modes run interleaved (`--rounds` times each, in turn, the order rotating by one mode
//! each round) so that machine noise hits all of them alike; the median round of each is
//! reported, and, as the figure to compare, the median over rounds of each mode's frames/s
//! relative to the baseline's in the same round (with the spread of those ratios).
//!
//! `cargo run --release -p scv-bench --bin rerun_overhead -- --size 640x480 --frames 40`

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::Parser;
use scv_client::protocol::PixelFormat as WirePixelFormat;
use scv_client::synthetic::SyntheticScene;
use scv_kernels::{
    Capture, Engine, EngineOptions, ImageRef, InferRequest, Model, ModelConfig, PixelFormat,
    WarmStart,
};

use scv_daemon::telemetry::{
    self, Calibration, Compression, CpuLimit, FrameView, RerunArgs, RerunMode, Telemetry,
};

#[derive(Debug, Parser)]
struct Args {
    /// Image size.
    #[arg(long, default_value = "640x480", value_parser = scv_bench::parse_size)]
    size: (usize, usize),
    /// Timed frames per round and mode. Rerun's batches leave every `--rerun-flush-ms` (250 ms
    /// for `save` and `serve`) and the CPU limit's bucket holds a second's allowance, so a window
    /// of several seconds is needed for the logging threads' work in it to match the frames in
    /// it and for a limited mode to show its steady state.
    #[arg(long, default_value_t = 150)]
    frames: u64,
    /// Untimed frames before each round: at least a batch interval's worth, so that the timed
    /// window starts with the logging pipeline in its steady state.
    #[arg(long, default_value_t = 30)]
    warmup: u64,
    /// Rounds (each runs every mode once).
    #[arg(long, default_value_t = 3)]
    rounds: usize,
    /// Model weights; default the shipped `models/fast.safetensors`, else
    /// random weights of the `fast` configuration.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Input scale of the network (`model`: the model file's serving scale, as `scvd`).
    #[arg(long, default_value = "model")]
    input_scale: String,
    /// Engine threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Iterations of the first (cold) frame and of the warm frames after it.
    #[arg(long, default_value_t = 8)]
    cold_iters: usize,
    #[arg(long, default_value_t = 3)]
    warm_iters: usize,
    /// Log the internals every N frames.
    #[arg(long, default_value_t = 10)]
    internals_every: u32,
    /// Log the images and maps every N frames (`--rerun-images-every`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    images_every: u32,
    /// Camera rate, frames/s: frames start on a fixed schedule instead of back to back.
    #[arg(long)]
    rate: Option<f64>,
    /// Modes to compare (the first is the baseline): off, save, save-lz4, save-no-footer
    /// (`--rerun-file-footer false`), serve, or any `--rerun` value; a `-unlimited` suffix
    /// (`save-unlimited`, `serve-unlimited`) lifts `--cpu-limit`; `burn-nice19`, `burn-idle`
    /// and `burn-normal` run with Rerun off beside a spinning thread of that scheduling class
    /// (see `--burn-percent`); `burn-idle-copy`
    /// copies 8 MiB buffers instead of spinning, `burn-idle-yield` yields its core every
    /// 20 µs, `burn-idle-copy-yield` copies 128 KiB between yields (all under `SCHED_IDLE`).
    #[arg(long, value_delimiter = ',', default_value = "off,save,serve")]
    modes: Vec<String>,
    /// Leave the ground truth out, as a real camera stream would: no error map, no EPE.
    #[arg(long)]
    no_ground_truth: bool,
    /// Leave the calibration out: no depth image, no point cloud.
    #[arg(long)]
    no_calibration: bool,
    /// What the engine captures on internals frames: `matching` (what the daemon logs) or `all`
    /// (every tensor of the reference trace as well, about 3.6x the copies), to see what the
    /// capture costs.
    #[arg(long, default_value = "matching", value_parser = ["matching", "all"])]
    capture: String,
    /// `--rerun-flush-ms` for every mode (default: the daemon's, 250 ms for save and serve).
    #[arg(long)]
    flush_ms: Option<u64>,
    /// `--rerun-cpu-limit` for every mode but those named `*-unlimited` (`save-unlimited`,
    /// `serve-unlimited`: no limit).
    #[arg(long, default_value = "5", value_parser = telemetry::parse_cpu_limit)]
    cpu_limit: CpuLimit,
    /// CPU the `burn-*` modes' thread takes: this percentage of one core in every 20 ms
    /// (when it gets the core).
    #[arg(long, default_value_t = 25.0)]
    burn_percent: f64,
}

/// CPU time of the whole process (all threads, live and exited), seconds.
fn process_cpu_seconds() -> f64 {
    // Fields 14 and 15 of /proc/self/stat: utime and stime in USER_HZ (100 on Linux).
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|stat| {
            let after_comm = stat.rsplit_once(')')?.1;
            let fields: Vec<&str> = after_comm.split_whitespace().collect();
            let utime: f64 = fields.get(11)?.parse().ok()?;
            let stime: f64 = fields.get(12)?.parse().ok()?;
            Some((utime + stime) / 100.0)
        })
        .unwrap_or(0.0)
}

/// CPU seconds of every thread of this process that is not the main thread
/// or an engine worker (`scv-kernel*`): the `scv-rerun` thread and the
/// threads Rerun starts from it, from `/proc/self/task/*/schedstat` (time on
/// the CPU, nanoseconds). Threads that exited are not seen, so this is read
/// before the telemetry shuts down.
fn logging_threads_cpu_seconds() -> f64 {
    let pid = std::process::id().to_string();
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    let nanos: u64 = tasks
        .filter_map(Result::ok)
        .filter(|task| task.file_name().to_str() != Some(pid.as_str()))
        .filter(|task| {
            std::fs::read_to_string(task.path().join("comm"))
                .is_ok_and(|comm| !comm.starts_with("scv-kernel"))
        })
        .filter_map(|task| std::fs::read_to_string(task.path().join("schedstat")).ok())
        .filter_map(|stat| stat.split_whitespace().next()?.parse::<u64>().ok())
        .sum();
    #[expect(clippy::cast_precision_loss, reason = "nanoseconds of a short run")]
    let seconds = nanos as f64 / 1e9;
    seconds
}

/// What a burner does with its share of the core.
#[derive(Clone, Copy)]
enum BurnWork {
    Spin,
    /// Spins 20 µs at a time, yielding between.
    SpinYielding,
    /// Copies between two 8 MiB buffers, one copy at a time.
    Copy,
    /// Copies 128 KiB at a time, yielding between.
    CopyYielding,
}

/// A thread that spins for a share of every 20 ms in a given scheduling class, standing in
/// for logging work of a known CPU cost (its CPU shows in the logging-threads column).
struct Burner {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Burner {
    const PERIOD: Duration = Duration::from_millis(20);

    fn start(class: &str, percent: f64) -> anyhow::Result<Self> {
        // The `idle-*` variants tell the cost of sharing the cores (spin) from that of sharing
        // caches and memory bandwidth (copy), and long stretches on a core from short ones
        // (yield).
        let (class, work) = match class {
            "nice19" | "idle" | "normal" => (class, BurnWork::Spin),
            "idle-copy" => ("idle", BurnWork::Copy),
            "idle-yield" => ("idle", BurnWork::SpinYielding),
            "idle-copy-yield" => ("idle", BurnWork::CopyYielding),
            other => anyhow::bail!(
                "unknown burner class {other:?}; expected nice19, idle, idle-copy, idle-yield, \
                 idle-copy-yield or normal"
            ),
        };
        let class = class.to_owned();
        let on = Self::PERIOD.mul_f64((percent / 100.0).clamp(0.0, 1.0));
        let stop = Arc::new(AtomicBool::new(false));
        let thread_stop = stop.clone();
        let thread = std::thread::Builder::new()
            .name("burner".to_owned())
            .spawn(move || {
                set_scheduling_class(&class);
                let copy_bytes = match work {
                    BurnWork::Copy | BurnWork::CopyYielding => 8 << 20,
                    BurnWork::Spin | BurnWork::SpinYielding => 0,
                };
                let (mut from, mut to) = (vec![1u8; copy_bytes], vec![0u8; copy_bytes]);
                let mut next = Instant::now();
                while !thread_stop.load(Ordering::Relaxed) {
                    next += Self::PERIOD;
                    // Spin until this thread has had `on` of CPU or the period is over.
                    let cpu_start = thread_cpu_time();
                    while thread_cpu_time().saturating_sub(cpu_start) < on && Instant::now() < next
                    {
                        match work {
                            BurnWork::Spin => std::hint::spin_loop(),
                            BurnWork::SpinYielding => {
                                let until = Instant::now() + Duration::from_micros(20);
                                while Instant::now() < until {
                                    std::hint::spin_loop();
                                }
                                std::thread::yield_now();
                            }
                            BurnWork::Copy => {
                                to.copy_from_slice(&from);
                                std::mem::swap(&mut from, &mut to);
                            }
                            BurnWork::CopyYielding => {
                                for (to, from) in
                                    to.chunks_mut(128 << 10).zip(from.chunks(128 << 10))
                                {
                                    to.copy_from_slice(from);
                                    std::thread::yield_now();
                                }
                                std::mem::swap(&mut from, &mut to);
                            }
                        }
                    }
                    std::thread::sleep(next.saturating_duration_since(Instant::now()));
                }
            })?;
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for Burner {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            thread.join().ok();
        }
    }
}

/// CPU time of the calling thread.
fn thread_cpu_time() -> Duration {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    #[expect(unsafe_code, reason = "clock_gettime has no safe wrapper in std")]
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &raw mut ts) };
    if rc != 0 {
        return Duration::ZERO;
    }
    Duration::new(
        u64::try_from(ts.tv_sec).unwrap_or(0),
        u32::try_from(ts.tv_nsec).unwrap_or(0),
    )
}

/// Puts the calling thread at nice 19, under `SCHED_IDLE`, or leaves it as it is (`normal`).
fn set_scheduling_class(class: &str) {
    #[expect(
        unsafe_code,
        reason = "setpriority and sched_setscheduler have no safe wrapper in std"
    )]
    // SAFETY: both calls take plain integers (and a pointer to the local `param`, alive across
    // the call) and change only the calling thread's scheduling.
    unsafe {
        match class {
            "nice19" => {
                let tid = libc::gettid();
                #[expect(clippy::cast_sign_loss, reason = "thread ids are positive")]
                libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, 19);
            }
            "idle" => {
                let param = libc::sched_param { sched_priority: 0 };
                libc::sched_setscheduler(0, libc::SCHED_IDLE, &raw const param);
            }
            _ => {}
        }
    }
}

/// One timed run.
struct RoundResult {
    fps: f64,
    /// Process CPU per timed frame, milliseconds.
    cpu_ms_per_frame: f64,
    /// CPU of the logging threads (`logging_threads_cpu_seconds`) per timed frame, milliseconds.
    logging_ms_per_frame: f64,
    dropped: u64,
    /// Frames logged with only their disparity, over the CPU limit.
    thinned: u64,
    logged: u64,
    /// Per timed frame: inference plus the hand-off to the logger.
    latencies: Vec<Duration>,
    /// Per timed frame: the hand-off alone (`submit_frame`: the copy into a pooled record), on
    /// the inference thread.
    handoffs: Vec<Duration>,
}

fn load_model(args: &Args) -> anyhow::Result<(Arc<Model>, String)> {
    let shipped = scv_bench::shipped_fast_model();
    let path = args
        .model
        .clone()
        .or_else(|| shipped.exists().then_some(shipped));
    Ok(match path {
        Some(path) => {
            let model =
                Model::load(&path).with_context(|| format!("loading {}", path.display()))?;
            (Arc::new(model), path.display().to_string())
        }
        None => {
            let bytes = scv_kernels::testing::synthetic_model_bytes(&ModelConfig::FAST, 7);
            (
                Arc::new(Model::from_bytes(&bytes, "synthetic-fast")?),
                "random weights, fast configuration".to_owned(),
            )
        }
    })
}

fn mode_args(
    mode: &str,
    dir: &std::path::Path,
    round: usize,
    args: &Args,
) -> anyhow::Result<RerunArgs> {
    let (mode, unlimited) = match mode.strip_suffix("-unlimited") {
        Some(base) => (base, true),
        None => (mode, false),
    };
    let compression = if mode.ends_with("-lz4") {
        Compression::Lz4
    } else {
        Compression::Off
    };
    let rerun = match mode {
        burn if burn == "off" || burn.starts_with("burn-") => RerunMode::Off,
        "save" | "save-lz4" | "save-no-footer" => {
            RerunMode::Save(dir.join(format!("round{round}-{mode}.rrd")))
        }
        "serve" | "serve-lz4" => RerunMode::Serve {
            bind_ip: "127.0.0.1".to_owned(),
            port: 0,
        },
        other => other.parse().map_err(|e| anyhow::anyhow!("{e}"))?,
    };
    Ok(RerunArgs {
        rerun,
        rerun_internals_every: args.internals_every,
        rerun_images_every: args.images_every,
        rerun_compression: compression,
        rerun_flush_ms: args.flush_ms,
        rerun_file_footer: mode != "save-no-footer",
        rerun_cpu_limit: if unlimited {
            CpuLimit(None)
        } else {
            args.cpu_limit
        },
        ..RerunArgs::default()
    })
}

/// Timed window from which a CPU-limited mode's figures are its steady state: the bucket's
/// initial second of allowance is then at most a fifth of the window's.
const LIMITED_STEADY_WINDOW: Duration = Duration::from_secs(5);

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (width, height) = args.size;
    let (model, model_name) = load_model(&args)?;
    let config = *model.config();
    let input_scale = if args.input_scale == "model" {
        model.input_scale()
    } else {
        args.input_scale.parse()?
    };
    let mut engine = Engine::new(
        model,
        EngineOptions {
            threads: args.threads,
            isa: None,
            thread_name: "scv-kernel-bench".to_owned(),
            input_scale,
            ..Default::default()
        },
    )?;
    let scene = SyntheticScene::new(u32::try_from(width)?, u32::try_from(height)?);
    // Frames are rendered up front: the camera is not what is measured.
    let ring = 30u64;
    let stride = width * 3;
    let frames: Vec<(Vec<u8>, Vec<u8>, Vec<f32>)> = (0..ring)
        .map(|i| {
            let mut left = vec![0u8; stride * height];
            let mut right = vec![0u8; stride * height];
            let mut gt = vec![0f32; width * height];
            scene.render(i, WirePixelFormat::Rgb8, stride, &mut left, &mut right);
            scene.ground_truth(i, &mut gt);
            (left, right, gt)
        })
        .collect();
    #[expect(clippy::cast_precision_loss, reason = "image sizes are small")]
    let calibration = Calibration {
        focal_length_px: width as f32,
        principal_point_px: [width as f32 / 2.0, height as f32 / 2.0],
        baseline_meters: 0.1,
        disparity_offset_px: 0.0,
    };
    let dir = std::env::temp_dir().join(format!("scv-rerun-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut output = vec![0f32; width * height];

    println!(
        "rerun_overhead: {width}x{height}, model {model_name} at input scale {input_scale}, isa {}, {} engine threads, {} cores, \
         {} timed frames x {} rounds per mode, cold {} / warm {} iterations, internals every {}, \
         images every {}, ground truth {}, calibration {}",
        engine.isa().name(),
        engine.threads(),
        std::thread::available_parallelism().map_or(1, usize::from),
        args.frames,
        args.rounds,
        args.cold_iters,
        args.warm_iters,
        args.internals_every,
        args.images_every,
        if args.no_ground_truth { "no" } else { "yes" },
        if args.no_calibration { "no" } else { "yes" },
    );

    let mut results: Vec<Vec<RoundResult>> = args.modes.iter().map(|_| Vec::new()).collect();
    let mut sequence = 0u64;
    let mut warned_short_window = false;
    let mut warned_short_limited = false;
    for round in 0..args.rounds {
        let n = args.modes.len();
        for m in (0..n).map(|i| (i + round) % n) {
            let mode = &args.modes[m];
            let rerun_args = mode_args(mode, &dir, round, &args)?;
            let telemetry = Telemetry::start(&rerun_args, "scv-bench")?;
            let burner = mode
                .strip_prefix("burn-")
                .map(|class| Burner::start(class, args.burn_percent))
                .transpose()?;
            let handle = telemetry.as_ref().map(Telemetry::handle);
            let mut first = true;
            let period = args
                .rate
                .map(|fps| Duration::from_secs_f64(1.0 / fps.max(1e-3)));
            let mut run = |n: u64,
                           sequence: &mut u64,
                           latencies: &mut Vec<Duration>,
                           handoffs: &mut Vec<Duration>|
             -> anyhow::Result<Duration> {
                let start = Instant::now();
                let mut next = start;
                for _ in 0..n {
                    if let Some(period) = period {
                        std::thread::sleep(next.saturating_duration_since(Instant::now()));
                        next += period;
                    }
                    let frame_start = Instant::now();
                    let seq = *sequence;
                    *sequence += 1;
                    let Some((left, right, gt)) =
                        usize::try_from(seq % ring).ok().and_then(|i| frames.get(i))
                    else {
                        anyhow::bail!("frame ring index out of range");
                    };
                    let left = ImageRef::new(left, width, height, stride, PixelFormat::Rgb8)?;
                    let right = ImageRef::new(right, width, height, stride, PixelFormat::Rgb8)?;
                    let capture = match handle.as_ref().map(|h| h.capture(seq)) {
                        Some(Capture::Matching) if args.capture == "all" => Capture::All,
                        Some(capture) => capture,
                        None => Capture::None,
                    };
                    let warm = !first;
                    first = false;
                    let report = engine.infer(
                        left,
                        right,
                        &InferRequest {
                            iters: if warm {
                                args.warm_iters
                            } else {
                                args.cold_iters
                            },
                            warm: if warm {
                                WarmStart::Previous
                            } else {
                                WarmStart::Cold
                            },
                            capture,
                            encoded_cost_iteration: handle
                                .as_ref()
                                .map_or(1, |h| h.encoded_cost_iteration()),
                        },
                        &mut output,
                    )?;
                    if let Some(handle) = &handle {
                        let handoff_start = Instant::now();
                        #[expect(clippy::cast_precision_loss, reason = "small integer")]
                        handle.submit_frame(&FrameView {
                            stream: "bench",
                            sequence: seq,
                            capture_time_nanos: 1 + seq * 33_333_333,
                            left,
                            right,
                            disparity: &output,
                            ground_truth: (!args.no_ground_truth).then_some(gt),
                            report: &report,
                            internals: if capture.any() {
                                engine.internals()
                            } else {
                                None
                            },
                            levels: config.levels,
                            max_disparity_px: config.max_disparity_px as f32,
                            warm,
                            reset_reason: (!warm).then_some("first frame"),
                            transport: None,
                            total: None,
                            calibration: (!args.no_calibration).then_some(calibration),
                        });
                        handoffs.push(handoff_start.elapsed());
                    }
                    latencies.push(frame_start.elapsed());
                }
                Ok(start.elapsed())
            };
            run(args.warmup, &mut sequence, &mut Vec::new(), &mut Vec::new())?;
            let cpu_before = process_cpu_seconds();
            let logging_before = logging_threads_cpu_seconds();
            let mut latencies = Vec::with_capacity(usize::try_from(args.frames).unwrap_or(0));
            let mut handoffs = Vec::with_capacity(latencies.capacity());
            let elapsed = run(args.frames, &mut sequence, &mut latencies, &mut handoffs)?;
            let batch = telemetry
                .as_ref()
                .map(|_| telemetry::flush_tick(&rerun_args.rerun, rerun_args.rerun_flush_ms));
            if batch.is_some_and(|batch| elapsed < 3 * batch) && !warned_short_window {
                warned_short_window = true;
                eprintln!(
                    "note: a timed window of {:.1} s holds few of Rerun's {:.1} s batches; the \
                     logging threads' CPU and frames/s in it are not steady-state figures (more \
                     --frames)",
                    elapsed.as_secs_f64(),
                    batch.unwrap_or_default().as_secs_f64()
                );
            }
            // The limit's bucket starts each mode full with a second's allowance (the daemon's
            // `CpuBudget::BURST`), which a short window spends on top of the limit.
            let limited = batch.is_some() && rerun_args.rerun_cpu_limit.0.is_some();
            if limited && elapsed < LIMITED_STEADY_WINDOW && !warned_short_limited {
                warned_short_limited = true;
                eprintln!(
                    "note: a timed window of {:.1} s is short for a CPU limit, whose bucket starts \
                     full with a second's allowance: the limited modes take more than their limit \
                     in it (at least {} s for their steady state: more --frames)",
                    elapsed.as_secs_f64(),
                    LIMITED_STEADY_WINDOW.as_secs()
                );
            }
            let cpu = process_cpu_seconds() - cpu_before;
            let logging = logging_threads_cpu_seconds() - logging_before;
            #[expect(clippy::cast_precision_loss, reason = "small frame counts")]
            let (fps, cpu_ms_per_frame, logging_ms_per_frame) = (
                args.frames as f64 / elapsed.as_secs_f64(),
                cpu * 1e3 / args.frames as f64,
                logging * 1e3 / args.frames as f64,
            );
            drop(burner);
            let stats = telemetry
                .map(|t| t.shutdown(Duration::from_secs(30)))
                .unwrap_or_default();
            println!(
                "  round {round} {mode:>6}: {fps:7.2} frames/s, {cpu_ms_per_frame:6.1} CPU ms/frame, \
                 {logging_ms_per_frame:5.1} of it logging threads (dropped {}, thinned {}, logged {})",
                stats.dropped, stats.thinned, stats.logged
            );
            if let Some(r) = results.get_mut(m) {
                r.push(RoundResult {
                    fps,
                    cpu_ms_per_frame,
                    logging_ms_per_frame,
                    dropped: stats.dropped,
                    thinned: stats.thinned,
                    logged: stats.logged,
                    latencies,
                    handoffs,
                });
            }
        }
    }

    let median = |values: Vec<f64>| {
        let mut values = values;
        values.sort_by(f64::total_cmp);
        values.get(values.len() / 2).copied().unwrap_or(0.0)
    };
    let fps: Vec<f64> = results
        .iter()
        .map(|r| median(r.iter().map(|x| x.fps).collect()))
        .collect();
    let cpu: Vec<f64> = results
        .iter()
        .map(|r| median(r.iter().map(|x| x.cpu_ms_per_frame).collect()))
        .collect();
    let logging: Vec<f64> = results
        .iter()
        .map(|r| median(r.iter().map(|x| x.logging_ms_per_frame).collect()))
        .collect();
    let (base_fps, base_cpu) = (
        fps.first().copied().unwrap_or(0.0),
        cpu.first().copied().unwrap_or(0.0),
    );
    let base = args.modes.first().map_or("-", String::as_str);
    // Per-round frames/s relative to the baseline's round: machine drift between rounds
    // cancels out of each ratio.
    let paired: Vec<(f64, f64, f64)> = results
        .iter()
        .map(|rounds| {
            let mut ratios: Vec<f64> = rounds
                .iter()
                .zip(results.first().into_iter().flatten())
                .map(|(r, b)| (r.fps / b.fps - 1.0) * 100.0)
                .collect();
            ratios.sort_by(f64::total_cmp);
            let lo = ratios.first().copied().unwrap_or(0.0);
            let hi = ratios.last().copied().unwrap_or(0.0);
            (median(ratios), lo, hi)
        })
        .collect();
    println!();
    // Latency percentiles over every timed frame of every round.
    let percentile = |rounds: &[RoundResult], q: f64| {
        let mut all: Vec<f64> = rounds
            .iter()
            .flat_map(|r| r.latencies.iter().map(|d| d.as_secs_f64() * 1e3))
            .collect();
        all.sort_by(f64::total_cmp);
        #[expect(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            clippy::cast_precision_loss,
            reason = "an index into a short list"
        )]
        let i = ((all.len().saturating_sub(1)) as f64 * q).round() as usize;
        all.get(i).copied().unwrap_or(0.0)
    };
    let base_p50 = results.first().map_or(0.0, |r| percentile(r, 0.5));
    match args.rate {
        Some(rate) => println!("camera-paced at {rate} frames/s"),
        None => println!("frames back to back"),
    }
    println!(
        "| mode | frames/s (median of {}) | vs {base} | vs {base}, paired by round: median (min .. max) | frame latency p50 / p99 ms (all rounds) | p50 vs {base} | CPU ms/frame (median) | extra CPU vs {base} | logging threads CPU ms/frame (median) | hand-off p50 µs | dropped / thinned / logged (all rounds) |",
        args.rounds
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for (((((mode, fps), cpu), logging), rounds), (paired, lo, hi)) in args
        .modes
        .iter()
        .zip(&fps)
        .zip(&cpu)
        .zip(&logging)
        .zip(&results)
        .zip(&paired)
    {
        let dropped: u64 = rounds.iter().map(|r| r.dropped).sum();
        let thinned: u64 = rounds.iter().map(|r| r.thinned).sum();
        let logged: u64 = rounds.iter().map(|r| r.logged).sum();
        let (p50, p99) = (percentile(rounds, 0.5), percentile(rounds, 0.99));
        let mut handoffs: Vec<f64> = rounds
            .iter()
            .flat_map(|r| r.handoffs.iter().map(|d| d.as_secs_f64() * 1e6))
            .collect();
        handoffs.sort_by(f64::total_cmp);
        let handoff = handoffs.get(handoffs.len() / 2).copied().unwrap_or(0.0);
        println!(
            "| {mode} | {fps:.2} | {:+.1}% | {paired:+.1}% ({lo:+.1} .. {hi:+.1}) | {p50:.1} / {p99:.1} | {:+.1}% | {cpu:.0} | {:+.1}% | {logging:.1} | {handoff:.0} | {dropped} / {thinned} / {logged} |",
            (fps / base_fps - 1.0) * 100.0,
            (p50 / base_p50 - 1.0) * 100.0,
            (cpu / base_cpu - 1.0) * 100.0,
        );
    }
    let mut sizes: Vec<String> = std::fs::read_dir(&dir)?
        .filter_map(Result::ok)
        .filter_map(|e| {
            let len = e.metadata().ok()?.len();
            Some(format!(
                "{} {:.1} MB",
                e.file_name().to_string_lossy(),
                len as f64 / 1e6
            ))
        })
        .collect();
    sizes.sort();
    if !sizes.is_empty() {
        println!("\nsaved files: {}", sizes.join(", "));
    }
    std::fs::remove_dir_all(&dir).ok();
    Ok(())
}
