//! `scv`: send frames to `scvd` and watch what it publishes.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use iceoryx2::prelude::ipc;
use scv_client::clock::monotonic_nanos;
use scv_client::images::{list_pairs, load_pair};
use scv_client::ipc::{
    Camera, FrameSpec, StreamSubscriber, create_node, default_domain, list_streams, read_status,
};
use scv_client::pfm::{read_pfm, write_pfm};
use scv_client::protocol::{
    AnswerStatus, DisparityHeader, PixelFormat, ResetReason, StartKind, StreamName,
};
use scv_client::session::{FrameReport, FrameSource, SessionOptions, run_session};
use scv_client::stats::micros;
use scv_client::synthetic::SyntheticScene;

/// Client of the scv-stereo daemon (`scvd serve`): send stereo pairs over
/// shared memory, replay streams, watch disparity and status.
#[derive(Debug, Parser)]
#[command(name = "scv", version, about, long_about = None)]
struct Cli {
    /// iceoryx2 domain of the daemon ($SCV_DOMAIN).
    #[arg(long, global = true, default_value_t = default_domain())]
    domain: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Send one stereo pair through the daemon and print (or save) its disparity.
    #[command(after_help = "Example: scv send --left l.png --right r.png --output d.pfm")]
    Send(SendArgs),
    /// Replay a directory of pairs or the built-in synthetic moving scene at a
    /// rate; print latency p50/p99, drops and (with ground truth) EPE.
    #[command(after_help = "\
Examples:
  scv stream --synthetic --rate 10 --frames 100
  scv stream --dir pairs/ --rate 5 --seconds 30

A directory holds <pair>/left.png + <pair>/right.png (+ disp.pfm ground truth)
or <name>_left.png + <name>_right.png (+ <name>_disp.pfm).")]
    Stream(StreamArgs),
    /// Print every answer a stream publishes (one line per frame).
    Watch(WatchArgs),
    /// Show per-stream counters and latency published by the daemon.
    Status(StatusArgs),
}

#[derive(Debug, clap::Args)]
struct SendArgs {
    /// Stream to send on.
    #[arg(long, default_value = "cam0")]
    stream: StreamName,
    /// Left image (PNG or JPEG).
    #[arg(long)]
    left: PathBuf,
    /// Right image (same size as the left).
    #[arg(long)]
    right: PathBuf,
    /// Write the disparity here (PFM).
    #[arg(long)]
    output: Option<PathBuf>,
    /// Ground-truth disparity (PFM) to report the EPE against.
    #[arg(long)]
    ground_truth: Option<PathBuf>,
    /// Ask the daemon to start this frame cold.
    #[arg(long)]
    reset: bool,
    /// How long to wait for the daemon and the answer.
    #[arg(long, value_name = "SECONDS", default_value_t = 30.0)]
    timeout: f64,
}

#[derive(Debug, clap::Args)]
struct StreamArgs {
    /// Stream to send on.
    #[arg(long, default_value = "cam0")]
    stream: StreamName,
    /// Directory of pairs to replay (looped).
    #[arg(long, conflicts_with = "synthetic")]
    dir: Option<PathBuf>,
    /// Send the built-in synthetic moving scene (exact ground truth).
    #[arg(long)]
    synthetic: bool,
    /// Size of the synthetic scene.
    #[arg(long, value_name = "WxH", default_value = "640x480", value_parser = parse_size)]
    size: (u32, u32),
    /// Pixel format of the synthetic scene (rgb8, bgr8, gray8).
    #[arg(long, default_value = "rgb8")]
    format: PixelFormat,
    /// Frames per second (0: next frame when the previous is answered).
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Stop after N frames.
    #[arg(long)]
    frames: Option<u64>,
    /// Stop after S seconds.
    #[arg(long)]
    seconds: Option<f64>,
    /// Print only the summary.
    #[arg(long)]
    quiet: bool,
    /// How long to wait for the daemon to serve the stream.
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0)]
    wait: f64,
}

#[derive(Debug, clap::Args)]
struct WatchArgs {
    /// Stream to watch.
    #[arg(long, default_value = "cam0")]
    stream: StreamName,
    /// Exit after N answers.
    #[arg(long)]
    count: Option<u64>,
    /// Exit after S seconds.
    #[arg(long)]
    seconds: Option<f64>,
    /// How long to wait for the daemon to serve the stream.
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0)]
    wait: f64,
    /// Spin up to this long around each predicted answer of a steady stream instead of only
    /// sleeping on the event (skips the wake-up latency; costs that much CPU per frame).
    #[arg(long, value_name = "US", default_value_t = 0)]
    spin_us: u64,
}

#[derive(Debug, clap::Args)]
struct StatusArgs {
    /// Streams to show (default: every stream of the domain).
    #[arg(long = "stream")]
    streams: Vec<StreamName>,
    /// How long to wait for a status from each stream.
    #[arg(long, value_name = "SECONDS", default_value_t = 2.0)]
    timeout: f64,
}

fn parse_size(value: &str) -> Result<(u32, u32), String> {
    let (w, h) = value
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("{value:?} is not WIDTHxHEIGHT"))?;
    let parse = |s: &str| {
        s.parse::<u32>()
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| format!("{value:?} is not WIDTHxHEIGHT"))
    };
    Ok((parse(w)?, parse(h)?))
}

fn seconds(value: f64) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(value)
        .with_context(|| format!("{value} is not a duration in seconds"))
}

/// One line per answer.
fn describe(header: &DisparityHeader) -> String {
    let status = header.answer_status().map_or("unknown", AnswerStatus::name);
    let mut line = format!("seq {:>6} {:<13}", header.sequence, status);
    if header.answer_status() == Some(AnswerStatus::Ok) {
        let start = header.start_kind().map_or("?", StartKind::name);
        line.push_str(&format!(
            " {}x{} {start} iters {}",
            header.width, header.height, header.iterations
        ));
        if let Some(reason) = header.reset().filter(|r| *r != ResetReason::None) {
            line.push_str(&format!(" ({})", reason.name()));
        }
        line.push_str(&format!(
            " compute {:.2} ms daemon {:.2} ms",
            header.compute_nanos as f64 / 1e6,
            header
                .publish_time_nanos
                .saturating_sub(header.receive_time_nanos) as f64
                / 1e6
        ));
    } else {
        line.push_str(&format!(
            " code {} {}",
            header.error_code,
            header.message_text()
        ));
    }
    let overwritten = header.overwritten_sequences();
    if !overwritten.is_empty() {
        line.push_str(&format!(
            " [sequences {}..={} of its camera overwritten in the queue]",
            overwritten.start,
            overwritten.end - 1
        ));
    }
    line
}

fn send(domain: &str, args: SendArgs) -> anyhow::Result<()> {
    let pair = load_pair(&args.left, &args.right)?;
    let timeout = seconds(args.timeout)?;
    let node = create_node::<ipc::Service>(domain, "scv-send")?;
    let subscriber = StreamSubscriber::connect(&node, &args.stream, true, Some(timeout))?;
    let spec = FrameSpec::packed(pair.width, pair.height, pair.pixel_format);
    let mut camera = Camera::connect(&node, &args.stream, spec.pair_bytes(), Some(timeout))?;
    anyhow::ensure!(
        camera.wait_for_daemon(timeout),
        "no daemon subscribed to stream {} within {:?}",
        args.stream,
        timeout
    );
    let mut frame = camera.loan(&spec)?;
    if args.reset {
        frame.header_mut().flags |= scv_client::protocol::FLAG_RESET_WARM_START;
    }
    {
        let (left, right) = frame.images_mut();
        left.copy_from_slice(&pair.left);
        right.copy_from_slice(&pair.right);
    }
    let capture = monotonic_nanos();
    let sent = camera.send(frame, capture)?;
    anyhow::ensure!(
        sent.receivers > 0,
        "no daemon took the frame on stream {}",
        args.stream
    );
    let start = Instant::now();
    let mut answer = None;
    let mut disparity = None;
    while start.elapsed() < timeout && (answer.is_none() || (ok(&answer) && disparity.is_none())) {
        subscriber.wait(Duration::from_millis(100))?;
        while let Some(header) = subscriber.receive_answer()? {
            if header.sequence == sent.sequence {
                answer = Some(header);
            }
        }
        while let Some(sample) = subscriber.receive_disparity()? {
            if sample.user_header().sequence == sent.sequence {
                disparity = Some(sample.payload().to_vec());
            }
        }
    }
    let header = answer.context("no answer from the daemon before the timeout")?;
    println!("{}", describe(&header));
    println!(
        "latency capture->answer {:.2} ms",
        monotonic_nanos().saturating_sub(capture) as f64 / 1e6
    );
    anyhow::ensure!(
        header.answer_status() == Some(AnswerStatus::Ok),
        "the daemon answered {}: {}",
        header.answer_status().map_or("unknown", AnswerStatus::name),
        header.message_text()
    );
    let disparity = disparity.context("the disparity sample did not arrive")?;
    if let Some(gt) = &args.ground_truth {
        let (w, h, truth) = read_pfm(gt)?;
        anyhow::ensure!(
            (w, h) == (pair.width as usize, pair.height as usize),
            "ground truth is {w}x{h}"
        );
        match scv_client::synthetic::end_point_error(&disparity, &truth, w) {
            Some(epe) => println!("EPE {epe:.3} px"),
            None => println!("EPE n/a (no valid ground truth)"),
        }
    }
    if let Some(output) = &args.output {
        write_pfm(
            output,
            pair.width as usize,
            pair.height as usize,
            &disparity,
        )?;
        println!("wrote {}", output.display());
    }
    Ok(())
}

fn ok(answer: &Option<DisparityHeader>) -> bool {
    answer.is_some_and(|h| h.answer_status() == Some(AnswerStatus::Ok))
}

fn stream(domain: &str, args: StreamArgs) -> anyhow::Result<()> {
    let source = match (&args.dir, args.synthetic) {
        (Some(dir), _) => {
            let mut pairs = Vec::new();
            for (left, right, gt) in list_pairs(dir)? {
                let mut pair = load_pair(&left, &right)?;
                if let Some(gt) = gt {
                    let (w, h, truth) = read_pfm(&gt)?;
                    if (w, h) == (pair.width as usize, pair.height as usize) {
                        pair.ground_truth = Some(truth);
                    }
                }
                pairs.push(pair);
            }
            FrameSource::Pairs(pairs)
        }
        (None, _) => FrameSource::Synthetic {
            scene: SyntheticScene::new(args.size.0, args.size.1),
            format: args.format,
        },
    };
    let node = create_node::<ipc::Service>(domain, "scv-stream")?;
    let options = SessionOptions {
        rate_hz: args.rate,
        frames: args.frames,
        duration: args.seconds.map(seconds).transpose()?,
        wait_for_daemon: seconds(args.wait)?,
        answer_timeout: Duration::from_secs(10),
        reset_first: false,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let quiet = args.quiet;
    let summary = run_session(
        &node,
        &args.stream,
        &source,
        &options,
        &stop,
        |report: &FrameReport| {
            if !quiet {
                let epe = report
                    .epe_px
                    .map_or(String::new(), |e| format!(" EPE {e:.3} px"));
                println!(
                    "{} latency {:.2} ms{epe}",
                    describe(&report.header),
                    report.end_to_end_nanos as f64 / 1e6
                );
            }
        },
    )?;
    println!("{}", summary.render());
    anyhow::ensure!(
        summary.unanswered == 0,
        "{} frames got no answer",
        summary.unanswered
    );
    Ok(())
}

fn watch(domain: &str, args: WatchArgs) -> anyhow::Result<()> {
    let node = create_node::<ipc::Service>(domain, "scv-watch")?;
    let mut subscriber =
        StreamSubscriber::connect(&node, &args.stream, true, Some(seconds(args.wait)?))?;
    subscriber.set_spin_policy(scv_client::wait::SpinPolicy::from_micros(args.spin_us));
    let deadline = args
        .seconds
        .map(seconds)
        .transpose()?
        .map(|d| Instant::now() + d);
    let mut seen = 0u64;
    loop {
        if args.count.is_some_and(|n| seen >= n) || deadline.is_some_and(|d| Instant::now() >= d) {
            return Ok(());
        }
        subscriber.wait_spinning(Duration::from_millis(200))?;
        while let Some(header) = subscriber.receive_answer()? {
            let latency = monotonic_nanos().saturating_sub(header.capture_time_nanos);
            println!(
                "{} latency {:.2} ms",
                describe(&header),
                latency as f64 / 1e6
            );
            seen += 1;
        }
        // Keep the disparity queue short; watchers read headers only.
        while subscriber.receive_disparity()?.is_some() {}
    }
}

fn status(domain: &str, args: StatusArgs) -> anyhow::Result<()> {
    let streams = if args.streams.is_empty() {
        list_streams::<ipc::Service>(domain)?
    } else {
        args.streams
    };
    anyhow::ensure!(
        !streams.is_empty(),
        "no stream is served in domain {domain:?}"
    );
    let node = create_node::<ipc::Service>(domain, "scv-status")?;
    let timeout = seconds(args.timeout)?;
    for name in streams {
        match read_status(&node, &name, timeout)? {
            None => println!("{name}: no status within {:.1} s", timeout.as_secs_f64()),
            Some(s) => println!(
                "{name}: daemon pid {} up {:.0} s | taken {} ok {} (warm {} cold {}) dropped {} invalid {} failed {} unseen {} | warned {} (last code {}) | last seq {} | latency p50 {} us p99 {} us, compute p50 {} us, hand-off p50 {} us p99 {} us | transport allocations {}",
                s.daemon_pid,
                s.uptime_nanos as f64 / 1e9,
                s.frames_taken,
                s.frames_ok,
                s.frames_warm,
                s.frames_cold,
                s.frames_dropped,
                s.frames_invalid,
                s.frames_failed,
                s.frames_overwritten,
                s.frames_warned,
                s.last_warning_code,
                s.last_sequence,
                micros(s.latency_p50_nanos),
                micros(s.latency_p99_nanos),
                micros(s.compute_p50_nanos),
                micros(s.handoff_p50_nanos),
                micros(s.handoff_p99_nanos),
                s.transport_large_allocations
            ),
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Send(args) => send(&cli.domain, args),
        Command::Stream(args) => stream(&cli.domain, args),
        Command::Watch(args) => watch(&cli.domain, args),
        Command::Status(args) => status(&cli.domain, args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("scv: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
