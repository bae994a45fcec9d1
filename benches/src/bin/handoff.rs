//! Transport hand-off latency: camera -> daemon (a stereo pair) and
//! daemon -> subscriber (a disparity map) over the scv iceoryx2 services,
//! side by side with a baseline that copies the same bytes through a Unix
//! stream socket. Producer and consumer are separate processes; the
//! consumer sleeps on the event (or a blocking read) until woken, as the
//! daemon does. The iceoryx2 paths run twice: sleeping only, and with the
//! bounded spin around the predicted arrival (`scv_client::wait`, the
//! daemon's default `--spin-us` and a subscriber's `set_spin_policy`).
//!
//! Latency = from "frame ready in the producer's memory" (just before
//! `send`/`write`) to "consumer holds the whole frame" (after `receive` /
//! the last `read`), CLOCK_MONOTONIC in both processes.
//!
//! ```text
//! cargo run --release -p scv-bench --bin handoff -- --iterations 500
//! ```

use std::io::{Read as _, Write as _};
use std::os::unix::net::{UnixDatagram, UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::Context as _;
use clap::Parser;
use iceoryx2::prelude::*;
use scv_client::clock::monotonic_nanos;
use scv_client::ipc as scv_ipc;
use scv_client::ipc::{
    Camera, FrameSpec, Open, StreamQos, StreamSubscriber, create_node, loan_disparity,
};
use scv_client::protocol::{DisparityHeader, EVENT_ANSWER_READY, PixelFormat, StreamName};
use scv_client::stats::percentile;
use scv_client::wait::{SpinPolicy, SpinStats, Waiter, Wake, port_fd};

/// Hand-off latency of the scv transport vs a Unix socket copy.
#[derive(Debug, Parser)]
#[command(name = "handoff", about)]
struct Args {
    /// Frames per measurement.
    #[arg(long, default_value_t = 500)]
    iterations: usize,
    /// Gap between frames (the consumer is idle and asleep when a frame comes).
    #[arg(long, value_name = "MS", default_value_t = 2)]
    gap_ms: u64,
    /// Frame sizes.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "640x480,1242x375,1920x1080"
    )]
    sizes: Vec<String>,
    /// Spin budget per predicted arrival of the spinning iceoryx2 column (the daemon's
    /// `--spin-us` default).
    #[arg(long, value_name = "US", default_value_t = 250)]
    spin_us: u64,
    /// Pin the consumer and the producer to these CPUs (`taskset`), e.g. `0,1`, as
    /// latency-critical deployments do; unpinned, the scheduler may wake the producer on the
    /// CPU where the consumer spins, which preempts the spin.
    #[arg(long, value_name = "CONSUMER,PRODUCER", value_delimiter = ',')]
    pin: Option<Vec<usize>>,
    /// Internal: run as the consumer child.
    #[arg(long, hide = true)]
    role: Option<String>,
    /// Internal: bytes per frame (consumer).
    #[arg(long, hide = true, default_value_t = 0)]
    bytes: usize,
    /// Internal: iceoryx2 domain or socket path (consumer).
    #[arg(long, hide = true, default_value = "")]
    endpoint: String,
}

fn parse_size(value: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = value
        .split_once('x')
        .with_context(|| format!("{value:?} is not WxH"))?;
    Ok((w.parse()?, h.parse()?))
}

/// Latencies in ns: p50, p99.
fn summary(mut latencies: Vec<u64>) -> (u64, u64) {
    (
        percentile(&mut latencies, 50.0).unwrap_or(0),
        percentile(&mut latencies, 99.0).unwrap_or(0),
    )
}

/// Sequence number of the last frame: the consumer stops.
const END: u64 = u64::MAX;

fn print_latencies(latencies: Vec<u64>, spin: SpinStats) {
    let count = latencies.len();
    let (p50, p99) = summary(latencies);
    let spun_per_frame = spin.spun_nanos / count.max(1) as u64;
    println!(
        "{p50} {p99} {count} {spun_per_frame} {} {} {}",
        spin.hits,
        spin.early,
        spin.windows - spin.hits
    );
}

fn stream() -> StreamName {
    StreamName::new("bench").unwrap_or_else(|_| unreachable!("valid literal"))
}

/// Consumer of frames: the daemon's side (creates the services, waits like
/// the daemon's receiver: [`Waiter`] on the frames event).
fn frames_consumer(domain: &str, iterations: usize, spin: SpinPolicy) -> anyhow::Result<()> {
    let node = create_node::<ipc::Service>(domain, "bench-daemon")?;
    let qos = StreamQos::default();
    let s = stream();
    let frames = scv_ipc::frames_service(&node, &s, Open::CreateWith(&qos))?;
    let event = scv_ipc::frames_event(&node, &s, Open::CreateWith(&qos))?;
    let subscriber = frames
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let listener = event
        .listener_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let mut waiter = Waiter::new(spin);
    let mut latencies = Vec::with_capacity(iterations);
    let mut done = false;
    while !done {
        let wake = waiter.wait(
            port_fd(&listener),
            Duration::from_secs(10),
            true,
            || subscriber.has_samples().unwrap_or(false),
            || {
                listener.try_wait(|_| {}).ok();
            },
        )?;
        if wake == Wake::Event {
            listener.try_wait(|_| {}).ok();
        }
        while let Some(sample) = subscriber.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            let now = monotonic_nanos();
            let header = sample.user_header();
            waiter.observe(header.send_time_nanos.min(now));
            // Warm-up frames carry sequence 0, the end marker u64::MAX.
            match header.sequence {
                0 => {}
                END => done = true,
                _ => latencies.push(now.saturating_sub(header.send_time_nanos)),
            }
        }
    }
    print_latencies(latencies, waiter.stats());
    Ok(())
}

/// Producer of frames: a camera (the client library).
fn frames_producer(domain: &str, spec: &FrameSpec, args: &Args) -> anyhow::Result<()> {
    let node = create_node::<ipc::Service>(domain, "bench-camera")?;
    let mut camera = Camera::connect(
        &node,
        &stream(),
        spec.pair_bytes(),
        Some(Duration::from_secs(30)),
    )?;
    // Warm up until the daemon side is connected.
    loop {
        camera.set_next_sequence(0);
        let frame = camera.loan(spec)?;
        if camera.send(frame, 0)?.receivers > 0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(50));
    for i in 0..args.iterations {
        camera.set_next_sequence(i as u64 + 1);
        let mut frame = camera.loan(spec)?;
        // The camera writes its pixels before the clock starts (a driver
        // would DMA into the sample); touch the payload like a writer would.
        frame.payload_mut()[0] = i as u8;
        camera.send(frame, monotonic_nanos())?;
        std::thread::sleep(Duration::from_millis(args.gap_ms));
    }
    std::thread::sleep(Duration::from_millis(20));
    camera.set_next_sequence(END);
    let frame = camera.loan(spec)?;
    camera.send(frame, monotonic_nanos())?;
    Ok(())
}

/// Producer of disparity: the daemon's side.
fn disparity_producer(domain: &str, pixels: usize, args: &Args) -> anyhow::Result<()> {
    let node = create_node::<ipc::Service>(domain, "bench-daemon")?;
    let qos = StreamQos::default();
    let s = stream();
    let service = scv_ipc::disparity_service(&node, &s, Open::CreateWith(&qos))?;
    let event = scv_ipc::disparity_event(&node, &s, Open::CreateWith(&qos))?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(pixels)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(1)
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let notifier = event
        .notifier_builder()
        .default_event_id(EventId::new(EVENT_ANSWER_READY))
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    loop {
        let mut sample = loan_disparity(&publisher, &s, pixels)?;
        *sample.user_header_mut() = DisparityHeader::default();
        let receivers = sample.send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        if receivers > 0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(50));
    for i in 0..args.iterations {
        let mut sample = loan_disparity(&publisher, &s, pixels)?;
        sample.payload_mut()[0] = i as f32;
        let header = sample.user_header_mut();
        *header = DisparityHeader::default();
        header.sequence = i as u64 + 1;
        header.publish_time_nanos = monotonic_nanos();
        sample.send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
        std::thread::sleep(Duration::from_millis(args.gap_ms));
    }
    std::thread::sleep(Duration::from_millis(20));
    let mut sample = loan_disparity(&publisher, &s, pixels)?;
    *sample.user_header_mut() = DisparityHeader {
        sequence: END,
        ..DisparityHeader::default()
    };
    sample.send().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    notifier.notify().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok(())
}

/// Consumer of disparity: a subscriber (the client library).
fn disparity_consumer(domain: &str, iterations: usize, spin: SpinPolicy) -> anyhow::Result<()> {
    let node = create_node::<ipc::Service>(domain, "bench-subscriber")?;
    let mut subscriber =
        StreamSubscriber::connect(&node, &stream(), false, Some(Duration::from_secs(30)))?;
    subscriber.set_spin_policy(spin);
    let mut latencies = Vec::with_capacity(iterations);
    let mut done = false;
    while !done {
        subscriber.wait_spinning(Duration::from_secs(10))?;
        while let Some(sample) = subscriber.receive_disparity()? {
            let now = monotonic_nanos();
            let header = sample.user_header();
            match header.sequence {
                0 => {}
                END => done = true,
                _ => latencies.push(now.saturating_sub(header.publish_time_nanos)),
            }
        }
    }
    print_latencies(latencies, subscriber.spin_stats());
    Ok(())
}

/// Socket baseline consumer: reads 8-byte timestamp + `bytes` payload per frame.
fn socket_consumer(path: &str, bytes: usize, iterations: usize) -> anyhow::Result<()> {
    let listener = UnixListener::bind(path)?;
    println!("listening");
    std::io::stdout().flush()?;
    let (mut conn, _) = listener.accept()?;
    let mut buffer = vec![0u8; bytes];
    let mut stamp = [0u8; 8];
    let mut latencies = Vec::with_capacity(iterations);
    for _ in 0..iterations {
        conn.read_exact(&mut stamp)?;
        conn.read_exact(&mut buffer)?;
        latencies.push(monotonic_nanos().saturating_sub(u64::from_le_bytes(stamp)));
    }
    print_latencies(latencies, SpinStats::default());
    Ok(())
}

fn socket_producer(path: &str, bytes: usize, args: &Args) -> anyhow::Result<()> {
    let mut conn = UnixStream::connect(path)?;
    let buffer: Vec<u8> = (0..bytes).map(|i| i as u8).collect();
    for _ in 0..args.iterations {
        conn.write_all(&monotonic_nanos().to_le_bytes())?;
        conn.write_all(&buffer)?;
        std::thread::sleep(Duration::from_millis(args.gap_ms));
    }
    Ok(())
}

/// Wake-up floor consumer: a blocking read of 8-byte timestamps on a Unix datagram socket (the
/// mechanism iceoryx2's events use underneath): what the OS alone costs to wake a sleeping
/// process, with no payload at all.
fn wake_consumer(path: &str, iterations: usize) -> anyhow::Result<()> {
    let socket = UnixDatagram::bind(path)?;
    println!("listening");
    std::io::stdout().flush()?;
    let mut stamp = [0u8; 8];
    let mut latencies = Vec::with_capacity(iterations);
    for _ in 0..iterations {
        socket.recv(&mut stamp)?;
        latencies.push(monotonic_nanos().saturating_sub(u64::from_le_bytes(stamp)));
    }
    print_latencies(latencies, SpinStats::default());
    Ok(())
}

fn wake_producer(path: &str, args: &Args) -> anyhow::Result<()> {
    let socket = UnixDatagram::unbound()?;
    socket.connect(path)?;
    for _ in 0..args.iterations {
        socket.send(&monotonic_nanos().to_le_bytes())?;
        std::thread::sleep(Duration::from_millis(args.gap_ms));
    }
    Ok(())
}

/// One measurement: latency percentiles in ns, and the consumer's spinning.
struct Cell {
    p50: u64,
    p99: u64,
    spun_per_frame_nanos: u64,
    spin_hits: u64,
    spin_early: u64,
    spin_late: u64,
}

/// Runs one measurement: the consumer in a child process, the producer here.
fn measure(
    args: &Args,
    role: &str,
    bytes: usize,
    endpoint: &str,
    spin_us: u64,
    producer: impl FnOnce() -> anyhow::Result<()>,
) -> anyhow::Result<Cell> {
    let mut command = match &args.pin {
        Some(cpus) => {
            let mut c = Command::new("taskset");
            c.args(["-c", &cpus[0].to_string()])
                .arg(std::env::current_exe()?);
            c
        }
        None => Command::new(std::env::current_exe()?),
    };
    let mut child = command
        .args([
            "--role",
            role,
            "--bytes",
            &bytes.to_string(),
            "--endpoint",
            endpoint,
            "--iterations",
            &args.iterations.to_string(),
            "--spin-us",
            &spin_us.to_string(),
        ])
        .stdout(Stdio::piped())
        .spawn()?;
    let mut stdout = child.stdout.take().context("child stdout")?;
    if role == "socket" || role == "wake" {
        // Wait for "listening".
        let mut line = [0u8; 10];
        stdout.read_exact(&mut line)?;
    }
    producer()?;
    let mut out = String::new();
    stdout.read_to_string(&mut out)?;
    let status = child.wait()?;
    anyhow::ensure!(status.success(), "consumer {role} failed");
    let parts: Vec<u64> = out
        .split_whitespace()
        .map(str::parse::<u64>)
        .collect::<Result<_, _>>()
        .with_context(|| format!("consumer {role} printed {out:?}"))?;
    match parts[..] {
        [
            p50,
            p99,
            count,
            spun_per_frame_nanos,
            spin_hits,
            spin_early,
            spin_late,
        ] => {
            if count < args.iterations as u64 {
                eprintln!(
                    "handoff: {role}: {} of {} frames were overwritten before the consumer ran (machine overloaded)",
                    args.iterations as u64 - count,
                    args.iterations
                );
            }
            Ok(Cell {
                p50,
                p99,
                spun_per_frame_nanos,
                spin_hits,
                spin_early,
                spin_late,
            })
        }
        _ => anyhow::bail!("consumer {role} printed {out:?}"),
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let spin = SpinPolicy::from_micros(args.spin_us);
    match args.role.as_deref() {
        Some("frames") => return frames_consumer(&args.endpoint, args.iterations, spin),
        Some("disparity") => return disparity_consumer(&args.endpoint, args.iterations, spin),
        Some("socket") => return socket_consumer(&args.endpoint, args.bytes, args.iterations),
        Some("wake") => return wake_consumer(&args.endpoint, args.iterations),
        Some(other) => anyhow::bail!("unknown role {other}"),
        None => {}
    }
    println!(
        "hand-off latency, {} frames per cell, {} ms apart, consumer asleep until woken; p50 / p99 in us",
        args.iterations, args.gap_ms
    );
    println!(
        "iceoryx2 sleep: the consumer sleeps on the event; iceoryx2 spin: it also spins up to {} us around each predicted arrival (spin column: us spun per frame; frames caught spinning / early, during the sleep before the window / late, after it)",
        args.spin_us
    );
    if let Some(cpus) = &args.pin {
        anyhow::ensure!(cpus.len() == 2, "--pin takes two CPUs: CONSUMER,PRODUCER");
        let status = Command::new("taskset")
            .args(["-cp", &cpus[1].to_string(), &std::process::id().to_string()])
            .stdout(Stdio::null())
            .status()
            .context("taskset (util-linux) is needed for --pin")?;
        anyhow::ensure!(status.success(), "taskset could not pin the producer");
        println!(
            "pinned: consumer on CPU {}, producer on CPU {}",
            cpus[0], cpus[1]
        );
    }
    let us = |ns: u64| ns as f64 / 1000.0;
    let wake_path = std::env::temp_dir().join(format!("bench{}wake.sock", std::process::id()));
    std::fs::remove_file(&wake_path).ok();
    let wake_str = wake_path.display().to_string();
    let wake = measure(&args, "wake", 8, &wake_str, 0, || {
        wake_producer(&wake_str, &args)
    })?;
    std::fs::remove_file(&wake_path).ok();
    println!(
        "wake-up floor of this machine (8-byte Unix datagram to a sleeping process): p50 {:.1} / p99 {:.1}",
        us(wake.p50),
        us(wake.p99)
    );
    println!(
        "{:<30} {:>10} {:>18} {:>18} {:>20} {:>20} {:>10}",
        "path",
        "bytes",
        "iceoryx2 sleep",
        "iceoryx2 spin",
        "spin us, hit/early/late",
        "unix socket",
        "p99 ratio"
    );
    for size in &args.sizes {
        let (width, height) = parse_size(size)?;
        let spec = FrameSpec::packed(width, height, PixelFormat::Rgb8);
        let pixels = width as usize * height as usize;
        for (label, role, bytes) in [
            ("camera->daemon", "frames", spec.pair_bytes()),
            ("daemon->subscriber", "disparity", pixels * 4),
        ] {
            let mut iox = Vec::new();
            for (mode, spin_us) in [("sleep", 0), ("spin", args.spin_us)] {
                let domain = format!("bench{}{role}{mode}{width}", std::process::id());
                iox.push(match role {
                    "frames" => measure(&args, role, bytes, &domain, spin_us, || {
                        frames_producer(&domain, &spec, &args)
                    })?,
                    _ => measure(&args, role, bytes, &domain, spin_us, || {
                        disparity_producer(&domain, pixels, &args)
                    })?,
                });
            }
            let path: PathBuf =
                std::env::temp_dir().join(format!("bench{}{role}{width}.sock", std::process::id()));
            std::fs::remove_file(&path).ok();
            let path_str = path.display().to_string();
            let sock = measure(&args, "socket", bytes, &path_str, 0, || {
                socket_producer(&path_str, bytes, &args)
            })?;
            std::fs::remove_file(&path).ok();
            let best_p99 = iox[0].p99.min(iox[1].p99).max(1);
            println!(
                "{:<30} {:>10} {:>8.1} / {:>7.1} {:>8.1} / {:>7.1} {:>6.1}, {:>4}/{:>3}/{:>3} {:>9.1} / {:>8.1} {:>9.1}x",
                format!("{label} {size}"),
                bytes,
                us(iox[0].p50),
                us(iox[0].p99),
                us(iox[1].p50),
                us(iox[1].p99),
                us(iox[1].spun_per_frame_nanos),
                iox[1].spin_hits,
                iox[1].spin_early,
                iox[1].spin_late,
                us(sock.p50),
                us(sock.p99),
                sock.p99 as f64 / best_p99 as f64
            );
        }
    }
    Ok(())
}
