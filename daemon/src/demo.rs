//! `scvd demo`: the daemon plus a synthetic moving stereo camera over
//! shared memory, printing live per-frame latency and error.
//!
//! The daemon runs exactly as `scvd serve` does (same threads, same
//! services); the camera and subscriber are an iceoryx2 client in a thread
//! of the same process, so frames still travel through shared memory.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::Context as _;
use iceoryx2::prelude::ipc;
use scv_client::ipc::create_node;
use scv_client::protocol::{AnswerStatus, PixelFormat, ResetReason, StartKind, StreamName};
use scv_client::session::{FrameReport, FrameSource, SessionOptions, run_session};
use scv_client::synthetic::SyntheticScene;

use crate::args::parse_size;
use crate::serve::{Daemon, DaemonArgs};

/// Arguments of `scvd demo`.
#[derive(Debug, clap::Args)]
#[command(after_help = "\
Examples:
  scvd demo                       (100 frames at 10 fps, 320x240)
  scvd demo --seconds 30 --size 640x480 --rate 5
Ctrl-C stops the camera, waits for the frames in flight and prints the summary.")]
pub struct DemoArgs {
    #[command(flatten)]
    pub daemon: DaemonArgs,
    /// Frames to send (ignored with --seconds).
    #[arg(long, default_value_t = 100)]
    pub frames: u64,
    /// Run for this many seconds instead of a frame count.
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Camera frame rate (0: next frame as soon as the previous is answered).
    #[arg(long, default_value_t = 10.0)]
    pub rate: f64,
    /// Size of the synthetic scene.
    #[arg(long, value_name = "WxH", default_value = "320x240", value_parser = parse_size)]
    pub size: (u32, u32),
    /// Pixel format of the synthetic camera (rgb8, bgr8, gray8).
    #[arg(long, default_value = "rgb8")]
    pub format: PixelFormat,
    #[command(flatten)]
    pub rerun: crate::telemetry::RerunArgs,
}

/// Runs `scvd demo`.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let mut daemon_args = args.daemon.clone();
    daemon_args.status_period_ms = daemon_args.status_period_ms.min(200);
    if daemon_args.streams.is_empty() {
        daemon_args.streams.push(StreamName::new("cam0")?);
    }
    let stream = daemon_args
        .streams
        .first()
        .cloned()
        .ok_or_else(|| anyhow::anyhow!("no stream given"))?;
    let telemetry = crate::telemetry::Telemetry::start(&args.rerun, "scvd demo")
        .context("cannot start Rerun")?;
    if let Some(telemetry) = &telemetry {
        telemetry.announce();
    }
    let daemon = Daemon::start(&daemon_args, telemetry.as_ref().map(|t| t.handle()))?;
    let (width, height) = args.size;
    println!(
        "scvd demo: model {}, stream {stream}, synthetic {width}x{height} {} camera at {} fps",
        daemon.model_name,
        args.format.name(),
        args.rate
    );
    let options = SessionOptions {
        rate_hz: args.rate,
        frames: if args.seconds.is_some() {
            None
        } else {
            Some(args.frames)
        },
        duration: args
            .seconds
            .map(Duration::try_from_secs_f64)
            .transpose()
            .map_err(|e| anyhow::anyhow!("--seconds: {e}"))?,
        wait_for_daemon: Duration::from_secs(5),
        answer_timeout: Duration::from_secs(30),
        reset_first: false,
    };
    let source = FrameSource::Synthetic {
        scene: SyntheticScene::new(width, height),
        format: args.format,
    };
    let camera_done = Arc::new(AtomicBool::new(false));
    let stop_camera = Arc::new(AtomicBool::new(false));
    let domain = daemon_args.domain.clone();
    let mut truth = telemetry
        .as_ref()
        .map(|t| (t.handle(), SyntheticScene::new(width, height), Vec::new()));
    let camera = {
        let (camera_done, stop_camera) = (camera_done.clone(), stop_camera.clone());
        std::thread::Builder::new()
            .name("scv-demo-camera".to_owned())
            .spawn(move || {
                let result = create_node::<ipc::Service>(&domain, "scvd-demo-camera")
                    .map_err(anyhow::Error::from)
                    .and_then(|node| {
                        run_session(&node, &stream, &source, &options, &stop_camera, |report| {
                            print_frame(report);
                            // The camera knows the scene's ground truth; Rerun pairs it
                            // with the daemon's disparity of the same frame.
                            if let Some((handle, scene, gt)) = &mut truth {
                                gt.resize(scene.width() as usize * scene.height() as usize, 0.0);
                                scene.ground_truth(report.header.sequence, gt);
                                handle.submit_ground_truth(
                                    stream.as_str(),
                                    report.header.sequence,
                                    scene.width() as usize,
                                    scene.height() as usize,
                                    gt,
                                );
                            }
                        })
                        .map_err(anyhow::Error::from)
                    });
                camera_done.store(true, Ordering::SeqCst);
                result
            })?
    };
    let reason = daemon.run_until(&camera_done, |_| {});
    stop_camera.store(true, Ordering::SeqCst);
    let summary = camera
        .join()
        .map_err(|_| anyhow::anyhow!("the demo camera thread panicked"))?;
    daemon.shutdown()?;
    if let Some(t) = telemetry {
        let stats = t.shutdown(Duration::from_secs(10));
        eprintln!("scvd demo: rerun: {stats}");
    }
    let reason = reason?;
    let summary = summary?;
    println!("scvd demo: {reason}\n{}", summary.render());
    Ok(())
}

fn print_frame(report: &FrameReport) {
    let h = &report.header;
    let overwritten = h.overwritten_sequences();
    if !overwritten.is_empty() {
        println!(
            "frames {}..={} overwritten in the queue (never taken)",
            overwritten.start,
            overwritten.end - 1
        );
    }
    let status = h.answer_status().map_or("unknown", AnswerStatus::name);
    if h.answer_status() != Some(AnswerStatus::Ok) {
        println!("frame {:>5} {status}: {}", h.sequence, h.message_text());
        return;
    }
    let start = h.start_kind().map_or("?", StartKind::name);
    let reason = h
        .reset()
        .filter(|r| *r != ResetReason::None)
        .map_or(String::new(), |r| format!(" ({})", r.name()));
    let epe = report
        .epe_px
        .map_or("EPE -".to_owned(), |e| format!("EPE {e:.2} px"));
    println!(
        "frame {:>5} {start}{reason} iters {} | latency {:.1} ms (compute {:.1} ms, transport+queue {:.3} ms) | {epe}",
        h.sequence,
        h.iterations,
        report.end_to_end_nanos as f64 / 1e6,
        h.compute_nanos as f64 / 1e6,
        report.end_to_end_nanos.saturating_sub(h.compute_nanos) as f64 / 1e6,
    );
}
