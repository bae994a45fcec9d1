//! Bounded soak of the shared-memory transport (issue 5; not run in CI):
//! one `scvd serve` with several streams, one camera thread per stream and
//! several subscribers per stream (one deliberately slow), for minutes.
//!
//! At the end it prints, per stream, the frames sent and how each was
//! accounted for by the protocol: an answer on `scv/S/answers` (ok, error,
//! dropped) or counted by the daemon as overwritten (`frames_overwritten`
//! of `scv/S/status`: frames replaced in the camera's queue before the
//! daemon took them). `unaccounted` = sent - ok - error - dropped -
//! overwritten must be 0, every frame must get at most one answer, and the
//! frames without an answer must be exactly the overwritten ones: the ones
//! the answers name through `taken_sequence_delta` (each stream has one
//! camera, so every answer on it is that camera's), as many as the daemon
//! counted. The
//! daemon's RSS is sampled from `/proc/<pid>/status` every few seconds:
//! memory must stay flat after warm-up.
//!
//! Each camera, subscriber and the accountant run on their own thread with
//! their own iceoryx2 node (as separate processes would). Cameras run at
//! different rates (one faster than the daemon computes, so newest-wins
//! drops and overwrites happen) and send an invalid frame (unknown pixel
//! format) every `--invalid-every` frames, so every kind of answer occurs.
//!
//! ```text
//! cargo build --release -p scv-daemon --bin scvd
//! cargo build --release -p scv-bench --bin soak
//! target/release/soak --seconds 120
//! ```
//!
//! Exit status 1 when a frame is unaccounted for, answered twice, or the
//! daemon does not exit 0 on SIGTERM.

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::Parser;
use iceoryx2::prelude::*;
use scv_client::clock::monotonic_nanos;
use scv_client::ipc::{Camera, FrameSpec, StreamSubscriber, create_node, read_status};
use scv_client::protocol::{AnswerStatus, PixelFormat, StreamName, StreamStatus};
use scv_client::synthetic::SyntheticScene;

/// Bounded soak: several cameras and subscribers against one `scvd serve`.
#[derive(Debug, Parser)]
#[command(name = "soak", about)]
struct Args {
    /// How long the cameras send.
    #[arg(long, default_value_t = 120)]
    seconds: u64,
    /// Camera rates in frames per second, one per stream (the number of
    /// streams follows).
    #[arg(long, value_delimiter = ',', default_value = "10,30,120")]
    rates: Vec<f64>,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, default_value = "160x120")]
    size: String,
    /// Disparity subscribers per stream besides the accountant; the last
    /// one is slow (holds each map `--slow-ms`).
    #[arg(long, default_value_t = 2)]
    subscribers: usize,
    /// How long the slow subscriber holds each map.
    #[arg(long, value_name = "MS", default_value_t = 250)]
    slow_ms: u64,
    /// Send an invalid frame (unknown pixel format) every this many frames (0: never).
    #[arg(long, default_value_t = 97)]
    invalid_every: u64,
    /// RSS sampling period.
    #[arg(long, value_name = "S", default_value_t = 5)]
    rss_every: u64,
    /// RSS samples before this are warm-up (not compared).
    #[arg(long, value_name = "S", default_value_t = 15)]
    warmup: u64,
    /// iceoryx2 domain (default: unique per run).
    #[arg(long)]
    domain: Option<String>,
    /// The `scvd` binary (default: next to this one).
    #[arg(long)]
    scvd: Option<PathBuf>,
    /// Model weights (default: the shipped model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Engine threads per stream.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Cold-start iterations.
    #[arg(long, default_value_t = 2)]
    cold_iters: usize,
    /// Warm-start iterations.
    #[arg(long, default_value_t = 1)]
    warm_iters: usize,
}

/// Per-stream tallies shared between threads.
#[derive(Debug, Default)]
struct Tally {
    sent: AtomicU64,
    sent_unreceived: AtomicU64,
    invalid_sent: AtomicU64,
    /// sequence -> answers by status (ok, dropped, invalid, failed).
    answers: Mutex<HashMap<u64, [u32; 4]>>,
    answers_seen: AtomicU64,
    /// Sequences the answers report overwritten in the frames queue
    /// (`DisparityHeader::overwritten_sequences`).
    overwritten: Mutex<HashSet<u64>>,
    fast_maps: AtomicU64,
    slow_maps: AtomicU64,
    bad_maps: AtomicU64,
    /// Sequences sent with receivers > 0, in order.
    delivered: Mutex<Vec<u64>>,
}

/// Kills the daemon if the soak panics or bails out early.
struct DaemonGuard(Option<Child>);

impl Drop for DaemonGuard {
    fn drop(&mut self) {
        if let Some(child) = &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn parse_size(value: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = value.split_once('x').context("size is WIDTHxHEIGHT")?;
    Ok((w.parse()?, h.parse()?))
}

fn rss_kib(pid: u32) -> Option<(u64, u64, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| {
        text.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
    };
    Some((field("VmRSS:")?, field("RssAnon:")?, field("RssShmem:")?))
}

fn camera_thread(
    domain: String,
    stream: StreamName,
    rate: f64,
    (width, height): (u32, u32),
    invalid_every: u64,
    sending: Arc<AtomicBool>,
    tally: Arc<Tally>,
) -> anyhow::Result<()> {
    let node = create_node::<ipc::Service>(&domain, &format!("soak-cam-{stream}"))?;
    let spec = FrameSpec::packed(width, height, PixelFormat::Rgb8);
    let mut camera = Camera::connect(
        &node,
        &stream,
        spec.pair_bytes(),
        Some(Duration::from_secs(60)),
    )?;
    let scene = SyntheticScene::new(width, height);
    let period = Duration::from_secs_f64(1.0 / rate);
    let mut next = Instant::now();
    let mut index: u64 = 0;
    while sending.load(Ordering::SeqCst) {
        let mut frame = camera.loan(&spec)?;
        {
            let (left, right) = frame.images_mut();
            scene.render(
                index,
                PixelFormat::Rgb8,
                spec.row_stride_bytes as usize,
                left,
                right,
            );
        }
        let invalid = invalid_every > 0 && index % invalid_every == invalid_every - 1;
        if invalid {
            frame.header_mut().pixel_format = 99;
        }
        let sent = camera.send(frame, monotonic_nanos())?;
        tally.sent.fetch_add(1, Ordering::Relaxed);
        if invalid {
            tally.invalid_sent.fetch_add(1, Ordering::Relaxed);
        }
        if sent.receivers == 0 {
            tally.sent_unreceived.fetch_add(1, Ordering::Relaxed);
        } else if let Ok(mut d) = tally.delivered.lock() {
            d.push(sent.sequence);
        }
        index += 1;
        next += period;
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        } else {
            next = now;
        }
    }
    Ok(())
}

/// Reads every answer of the stream (the protocol's accounting path).
fn accountant_thread(
    subscriber: StreamSubscriber<ipc::Service>,
    running: Arc<AtomicBool>,
    tally: Arc<Tally>,
) -> anyhow::Result<()> {
    // The disparity maps this subscriber's port receives are discarded; it
    // reads answers only.
    while running.load(Ordering::SeqCst) {
        subscriber.wait(Duration::from_millis(50))?;
        while subscriber.receive_disparity()?.is_some() {}
        while let Some(header) = subscriber.receive_answer()? {
            let slot = match header.answer_status() {
                Some(AnswerStatus::Ok) => 0,
                Some(AnswerStatus::Dropped) => 1,
                Some(AnswerStatus::InvalidFrame) => 2,
                Some(AnswerStatus::EngineError) | None => 3,
            };
            tally.answers_seen.fetch_add(1, Ordering::Relaxed);
            if let Ok(mut answers) = tally.answers.lock() {
                answers.entry(header.sequence).or_default()[slot] += 1;
            }
            let overwritten = header.overwritten_sequences();
            if !overwritten.is_empty()
                && let Ok(mut set) = tally.overwritten.lock()
            {
                set.extend(overwritten);
            }
        }
    }
    Ok(())
}

/// A disparity subscriber; `hold` > 0 makes it slow (it keeps each map
/// that long and skips the ones that arrive meanwhile).
fn subscriber_thread(
    subscriber: StreamSubscriber<ipc::Service>,
    hold: Duration,
    pixels: usize,
    running: Arc<AtomicBool>,
    tally: Arc<Tally>,
) -> anyhow::Result<()> {
    let counter = if hold.is_zero() {
        &tally.fast_maps
    } else {
        &tally.slow_maps
    };
    while running.load(Ordering::SeqCst) {
        subscriber.wait(Duration::from_millis(50))?;
        while let Some(sample) = subscriber.receive_disparity()? {
            let header = *sample.user_header();
            let ok = sample.payload().len() == pixels
                && header.answer_status() == Some(AnswerStatus::Ok)
                && sample.payload().iter().all(|d| d.is_finite());
            if !ok {
                tally.bad_maps.fetch_add(1, Ordering::Relaxed);
            }
            counter.fetch_add(1, Ordering::Relaxed);
            if !hold.is_zero() {
                std::thread::sleep(hold);
                // Answers of a slow reader overflow (safe overflow); take what is there.
                while subscriber.receive_answer()?.is_some() {}
                break;
            }
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (width, height) = parse_size(&args.size)?;
    let domain = args
        .domain
        .clone()
        .unwrap_or_else(|| format!("soak{}", std::process::id()));
    let scvd = match &args.scvd {
        Some(p) => p.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("exe dir")?
            .join("scvd"),
    };
    let model = args
        .model
        .clone()
        .unwrap_or_else(scv_bench::shipped_fast_model);
    let streams: Vec<StreamName> = (0..args.rates.len())
        .map(|i| StreamName::new(&format!("soak{i}")))
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let log_path = std::env::temp_dir().join(format!("scv-soak-{domain}.log"));
    let log = std::fs::File::create(&log_path)?;

    let mut command = Command::new(&scvd);
    command.args([
        "serve",
        "--domain",
        &domain,
        "--model",
        &model.display().to_string(),
        "--threads",
        &args.threads.to_string(),
        "--cold-iters",
        &args.cold_iters.to_string(),
        "--warm-iters",
        &args.warm_iters.to_string(),
        "--initial-size",
        &args.size,
        "--status-period-ms",
        "200",
    ]);
    for s in &streams {
        command.args(["--stream", s.as_str()]);
    }
    let child = command
        .stdout(log.try_clone()?)
        .stderr(log)
        .stdin(Stdio::null())
        .spawn()
        .with_context(|| format!("cannot start {}", scvd.display()))?;
    let pid = child.id();
    let mut daemon = DaemonGuard(Some(child));
    println!(
        "soak: scvd pid {pid}, domain {domain}, {} streams at {width}x{height}, rates {:?} fps, \
         {} subscribers per stream (last holds {} ms) + accountant, {} s; daemon log {}",
        streams.len(),
        args.rates,
        args.subscribers,
        args.slow_ms,
        args.seconds,
        log_path.display()
    );

    let running = Arc::new(AtomicBool::new(true));
    let sending = Arc::new(AtomicBool::new(true));
    let tallies: Vec<Arc<Tally>> = streams.iter().map(|_| Arc::default()).collect();
    let mut readers = Vec::new();
    let mut cameras = Vec::new();
    let pixels = width as usize * height as usize;
    for (i, stream) in streams.iter().enumerate() {
        // Subscribers connect (and are ready) before the camera sends.
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<anyhow::Result<()>>();
        for role in 0..=args.subscribers {
            let (domain, stream, running, tally, ready) = (
                domain.clone(),
                stream.clone(),
                running.clone(),
                tallies[i].clone(),
                ready_tx.clone(),
            );
            let hold = if role == args.subscribers && role > 0 {
                Duration::from_millis(args.slow_ms)
            } else {
                Duration::ZERO
            };
            readers.push(std::thread::spawn(move || -> anyhow::Result<()> {
                let node =
                    create_node::<ipc::Service>(&domain, &format!("soak-sub-{stream}-{role}"))?;
                let with_answers = role == 0 || !hold.is_zero();
                let subscriber = match StreamSubscriber::connect(
                    &node,
                    &stream,
                    with_answers,
                    Some(Duration::from_secs(60)),
                ) {
                    Ok(s) => {
                        let _ = ready.send(Ok(()));
                        s
                    }
                    Err(e) => {
                        let _ = ready.send(Err(anyhow::anyhow!("{e}")));
                        return Err(e.into());
                    }
                };
                if role == 0 {
                    accountant_thread(subscriber, running, tally)
                } else {
                    subscriber_thread(subscriber, hold, pixels, running, tally)
                }
            }));
        }
        drop(ready_tx);
        for _ in 0..=args.subscribers {
            ready_rx.recv().context("subscriber thread died")??;
        }
        let (domain, stream, sending, tally, rate, every) = (
            domain.clone(),
            stream.clone(),
            sending.clone(),
            tallies[i].clone(),
            args.rates[i],
            args.invalid_every,
        );
        cameras.push(std::thread::spawn(move || {
            camera_thread(domain, stream, rate, (width, height), every, sending, tally)
        }));
    }

    // RSS samples while the cameras send.
    let node = create_node::<ipc::Service>(&domain, "soak-main")?;
    let started = Instant::now();
    let mut rss: Vec<(u64, (u64, u64, u64))> = Vec::new();
    let mut first_status: Vec<Option<StreamStatus>> = vec![None; streams.len()];
    while started.elapsed() < Duration::from_secs(args.seconds) {
        let t = started.elapsed().as_secs();
        if let Some(sample) = rss_kib(pid) {
            rss.push((t, sample));
        } else {
            anyhow::bail!("scvd (pid {pid}) is gone; see {}", log_path.display());
        }
        if t >= args.warmup && first_status[0].is_none() {
            for (slot, stream) in first_status.iter_mut().zip(&streams) {
                *slot = read_status(&node, stream, Duration::from_secs(2))?;
            }
        }
        let sent: u64 = tallies.iter().map(|t| t.sent.load(Ordering::Relaxed)).sum();
        let answered: u64 = tallies
            .iter()
            .map(|t| t.answers_seen.load(Ordering::Relaxed))
            .sum();
        println!(
            "soak: t={t:>4}s sent {sent} answered {answered} scvd VmRSS {} KiB (anon {}, shmem {})",
            rss.last().map_or(0, |r| r.1.0),
            rss.last().map_or(0, |r| r.1.1),
            rss.last().map_or(0, |r| r.1.2)
        );
        std::thread::sleep(Duration::from_secs(args.rss_every));
    }
    sending.store(false, Ordering::SeqCst);
    for camera in cameras {
        camera
            .join()
            .map_err(|_| anyhow::anyhow!("camera panicked"))??;
    }
    if let Some(sample) = rss_kib(pid) {
        rss.push((started.elapsed().as_secs(), sample));
    }

    // Wait until the daemon's status accounts for every delivered frame
    // (taken + overwritten == delivered) and the accountant has every answer.
    let mut statuses: Vec<Option<StreamStatus>> = vec![None; streams.len()];
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let mut settled = true;
        for (i, stream) in streams.iter().enumerate() {
            let status = read_status(&node, stream, Duration::from_secs(2))?;
            let delivered = tallies[i].delivered.lock().map_or(0, |d| d.len()) as u64;
            let answered = tallies[i].answers_seen.load(Ordering::Relaxed);
            settled &= status.is_some_and(|s| {
                s.frames_taken + s.frames_overwritten >= delivered && answered >= s.frames_taken
            });
            statuses[i] = status;
        }
        if settled || Instant::now() > deadline {
            break;
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    // Let the status publish once more after the last answers.
    std::thread::sleep(Duration::from_millis(500));
    for (i, stream) in streams.iter().enumerate() {
        if let Some(s) = read_status(&node, stream, Duration::from_secs(2))? {
            statuses[i] = Some(s);
        }
    }
    running.store(false, Ordering::SeqCst);
    for reader in readers {
        reader
            .join()
            .map_err(|_| anyhow::anyhow!("subscriber panicked"))??;
    }

    // SIGTERM: the daemon must finish and exit 0.
    let mut child = daemon.0.take().context("daemon")?;
    let term = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()?;
    anyhow::ensure!(term.success(), "cannot SIGTERM scvd");
    let exit = child.wait()?;

    // Report.
    let mut failed = false;
    println!();
    println!(
        "| stream | rate | sent | ok | error | dropped | overwritten | overwritten (answers' delta) | unaccounted | no answer (client) | no answer, not overwritten | answered twice | maps fast / slow |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (i, stream) in streams.iter().enumerate() {
        let t = &tallies[i];
        let sent = t.sent.load(Ordering::Relaxed);
        let answers = t.answers.lock().map(|a| a.clone()).unwrap_or_default();
        let mut by = [0u64; 4];
        let mut twice = 0u64;
        for counts in answers.values() {
            for (slot, n) in counts.iter().enumerate() {
                by[slot] += u64::from(*n);
            }
            if counts.iter().sum::<u32>() > 1 {
                twice += 1;
            }
        }
        let delivered = t.delivered.lock().map(|d| d.clone()).unwrap_or_default();
        let no_answer = delivered
            .iter()
            .filter(|s| !answers.contains_key(s))
            .count() as u64;
        let named = t.overwritten.lock().map(|o| o.clone()).unwrap_or_default();
        let named_overwritten = named.len() as u64;
        // Frames that reached the daemon and got neither an answer nor a
        // mention as overwritten: must be none.
        let vanished = delivered
            .iter()
            .filter(|s| !answers.contains_key(s) && !named.contains(s))
            .count() as u64;
        // A frame named overwritten must not have been answered.
        let overwritten_and_answered = named.iter().filter(|s| answers.contains_key(s)).count();
        let overwritten = statuses[i].map_or(0, |s| s.frames_overwritten);
        let error = by[2] + by[3];
        let unaccounted = i128::from(sent)
            - i128::from(by[0])
            - i128::from(error)
            - i128::from(by[1])
            - i128::from(overwritten);
        println!(
            "| {stream} | {} fps | {sent} | {} | {error} | {} | {overwritten} | {named_overwritten} | {unaccounted} | {no_answer} | {vanished} | {twice} | {} / {} |",
            args.rates[i],
            by[0],
            by[1],
            t.fast_maps.load(Ordering::Relaxed),
            t.slow_maps.load(Ordering::Relaxed),
        );
        if let Some(s) = statuses[i] {
            let sum = s.frames_ok + s.frames_dropped + s.frames_invalid + s.frames_failed;
            println!(
                "  daemon status: taken {} = ok {} + dropped {} + invalid {} + failed {} ({}), overwritten {}, large transport allocations {} (at warm-up {})",
                s.frames_taken,
                s.frames_ok,
                s.frames_dropped,
                s.frames_invalid,
                s.frames_failed,
                if sum == s.frames_taken {
                    "holds"
                } else {
                    "DOES NOT HOLD"
                },
                s.frames_overwritten,
                s.transport_large_allocations,
                first_status[i].map_or(0, |f| f.transport_large_allocations),
            );
            failed |= sum != s.frames_taken;
        } else {
            println!("  daemon status: none");
            failed = true;
        }
        let unreceived = t.sent_unreceived.load(Ordering::Relaxed);
        let bad = t.bad_maps.load(Ordering::Relaxed);
        println!(
            "  invalid frames sent {}, sent to no daemon {unreceived}, bad maps {bad}",
            t.invalid_sent.load(Ordering::Relaxed)
        );
        failed |= unaccounted != 0 || twice != 0 || no_answer != overwritten || bad != 0;
        failed |=
            vanished != 0 || named_overwritten != overwritten || overwritten_and_answered != 0;
        failed |= unreceived != 0;
    }

    let after: Vec<_> = rss.iter().filter(|(t, _)| *t >= args.warmup).collect();
    let max = rss.iter().map(|(_, r)| r.0).max().unwrap_or(0);
    match (after.first(), after.last()) {
        (Some((t0, first)), Some((t1, last))) => println!(
            "scvd VmRSS: first after warm-up (t={t0}s) {} KiB (anon {}, shmem {}), last (t={t1}s) {} KiB (anon {}, shmem {}), change {:+} KiB, max {max} KiB over {} samples",
            first.0,
            first.1,
            first.2,
            last.0,
            last.1,
            last.2,
            last.0 as i64 - first.0 as i64,
            rss.len()
        ),
        _ => println!("scvd VmRSS: no samples after warm-up; max {max} KiB"),
    }
    println!(
        "scvd exit on SIGTERM: {exit}; loadavg {}",
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    failed |= !exit.success();
    if failed {
        println!(
            "soak: FAILED (see above; daemon log {})",
            log_path.display()
        );
        std::process::exit(1);
    }
    println!("soak: every frame accounted for");
    Ok(())
}
