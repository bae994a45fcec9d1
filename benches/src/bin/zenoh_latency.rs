//! What crossing the host boundary costs: latency from the daemon's publish to a subscriber's
//! receipt on the local iceoryx2 path and, in the same run and the same process, over loopback
//! Zenoh through `scv-zenoh publish` (the ROS 2 `stereo_msgs/DisparityImage` and the plain
//! 16-bit key), the bytes each carries per second, and the bridge's CPU time per frame.
//!
//! It starts `scvd serve`, a synthetic camera (`scv stream`) and `scv-zenoh publish` (listening
//! on a loopback port this process connects to as a Zenoh peer), then records every answer's
//! publish time (iceoryx2 header) and the arrival of each Zenoh message on the same clock.
//!
//! `cargo run --release -p scv-bench --bin zenoh_latency [-- --size 1242x375 --fps 15 --seconds 20]`

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::Parser;
use iceoryx2::prelude::ipc;
use scv_bridge::compact;
use scv_bridge::msgs;
use scv_client::clock::monotonic_nanos;
use scv_client::ipc::{StreamSubscriber, create_node};
use scv_client::protocol::StreamName;
use zenoh::Wait;

#[derive(Parser)]
struct Args {
    /// Frame size.
    #[arg(long, default_value = "1242x375", value_parser = scv_bench::parse_size)]
    size: (usize, usize),
    /// Camera frames per second.
    #[arg(long, default_value_t = 15.0)]
    fps: f64,
    /// Seconds measured (after a 3 s warm-up).
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// The daemon's engine threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Where scvd, scv and scv-zenoh are (default: beside this binary).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

struct Kill(Child);

impl Drop for Kill {
    fn drop(&mut self) {
        // SIGTERM lets each process stop cleanly; a stuck one is killed.
        let _ = Command::new("kill").arg(self.0.id().to_string()).status();
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(bin: &std::path::Path, args: &[&str], domain: &str) -> anyhow::Result<Kill> {
    let child = Command::new(bin)
        .args(args)
        .env("SCV_DOMAIN", domain)
        .env("IOX2_LOG_LEVEL", "Error")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", bin.display()))?;
    Ok(Kill(child))
}

/// User + system CPU time of a process, seconds.
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let after = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    // Fields 14 and 15 of stat (utime, stime) are 12 and 13 after the command.
    (ticks(11) + ticks(12)) / 100.0
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

#[derive(Default)]
struct Arrivals {
    /// (key kind, arrival monotonic ns, sequence or stamp ns, payload bytes)
    rows: Vec<(u8, u64, i64, usize)>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (width, height) = args.size;
    let bin_dir = match &args.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .context("the bench binary's directory")?
            .to_path_buf(),
    };
    let domain = format!("zbench{}", std::process::id());
    let stream = StreamName::new("bench")?;
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0")?;
        l.local_addr()?.port()
    };
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let model = scv_bench::shipped_fast_model();
    let model = model.to_string_lossy();
    let threads = args.threads.to_string();
    let _daemon = spawn(
        &bin_dir.join("scvd"),
        &[
            "serve",
            "--stream",
            "bench",
            "--threads",
            &threads,
            "--model",
            &model,
        ],
        &domain,
    )?;
    let size = format!("{width}x{height}");
    let fps = args.fps.to_string();
    let _camera = spawn(
        &bin_dir.join("scv"),
        &[
            "stream",
            "--stream",
            "bench",
            "--synthetic",
            "--size",
            &size,
            "--rate",
            &fps,
            "--wait",
            "60",
            "--quiet",
        ],
        &domain,
    )?;
    let bridge = spawn(
        &bin_dir.join("scv-zenoh"),
        &["publish", "--stream", "bench", "--listen", &endpoint],
        &domain,
    )?;
    let bridge_pid = bridge.0.id();

    let node = create_node::<ipc::Service>(&domain, "zenoh-bench")?;
    let local = StreamSubscriber::connect(&node, &stream, false, Some(Duration::from_secs(60)))?;
    let mut conf = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k}: {e}"))
    };
    set(&mut conf, "mode", "\"peer\"")?;
    set(&mut conf, "connect/endpoints", &format!("[\"{endpoint}\"]"))?;
    set(&mut conf, "listen/endpoints", "[]")?;
    set(&mut conf, "scouting/multicast/enabled", "false")?;
    set(&mut conf, "connect/timeout_ms", "0")?;
    set(&mut conf, "connect/exit_on_failure", "false")?;
    let session = zenoh::open(conf)
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh open: {e}"))?;
    let arrivals = Arc::new(Mutex::new(Arrivals::default()));
    let ros_key = format!(
        "0/bench/disparity/{}/*",
        msgs::dds_type_name(&msgs::DISPARITY_IMAGE)
    );
    let a = arrivals.clone();
    let _ros = session
        .declare_subscriber(ros_key)
        .callback(move |s| {
            let now = monotonic_nanos();
            let bytes = s.payload().to_bytes();
            // header.stamp is the first field after the encapsulation header.
            if bytes.len() >= 12 {
                let sec = i32::from_le_bytes([bytes[4], bytes[5], bytes[6], bytes[7]]) as i64;
                let ns = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as i64;
                if let Ok(mut a) = a.lock() {
                    a.rows.push((0, now, sec * 1_000_000_000 + ns, bytes.len()));
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh subscribe: {e}"))?;
    let a = arrivals.clone();
    let _plain = session
        .declare_subscriber("scv/bench/disparity")
        .callback(move |s| {
            let now = monotonic_nanos();
            let bytes = s.payload().to_bytes();
            if let Ok((info, _)) = compact::decode(&bytes)
                && let Ok(mut a) = a.lock()
            {
                a.rows.push((1, now, info.sequence as i64, bytes.len()));
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh subscribe: {e}"))?;

    // Warm-up: wait for the first remote messages.
    let warm_until = Instant::now() + Duration::from_secs(60);
    while Instant::now() < warm_until {
        local.wait(Duration::from_millis(100))?;
        while local.receive_disparity()?.is_some() {}
        let n = arrivals.lock().map(|a| a.rows.len()).unwrap_or(0);
        if n >= 10 {
            break;
        }
    }
    std::thread::sleep(Duration::from_secs(3));
    if let Ok(mut a) = arrivals.lock() {
        a.rows.clear();
    }
    // (sequence, capture ns, publish ns, local arrival ns)
    let mut answers: Vec<(u64, u64, u64, u64)> = Vec::new();
    let cpu0 = cpu_seconds(bridge_pid);
    let wall0 = Instant::now();
    let offset = scv_bridge::rmw::system_nanos() - monotonic_nanos() as i64;
    while wall0.elapsed().as_secs_f64() < args.seconds {
        local.wait(Duration::from_millis(100))?;
        while let Some(s) = local.receive_disparity()? {
            let now = monotonic_nanos();
            let h = s.user_header();
            answers.push((h.sequence, h.capture_time_nanos, h.publish_time_nanos, now));
        }
    }
    let wall = wall0.elapsed().as_secs_f64();
    let cpu = cpu_seconds(bridge_pid) - cpu0;
    std::thread::sleep(Duration::from_millis(300));
    let rows = arrivals.lock().map(|a| a.rows.clone()).unwrap_or_default();

    let mut local_ms: Vec<f64> = answers
        .iter()
        .map(|&(_, _, p, a)| (a.saturating_sub(p)) as f64 / 1e6)
        .collect();
    let mut ros_ms = Vec::new();
    let mut plain_ms = Vec::new();
    let (mut ros_bytes, mut plain_bytes, mut ros_n, mut plain_n) = (0usize, 0usize, 0usize, 0usize);
    for &(kind, arrival, id, bytes) in &rows {
        let publish = if kind == 0 {
            answers
                .iter()
                .min_by_key(|(_, c, _, _)| ((*c as i64 + offset) - id).abs())
                .filter(|(_, c, _, _)| ((*c as i64 + offset) - id).abs() < 3_000_000)
                .map(|(_, _, p, _)| *p)
        } else {
            answers
                .iter()
                .find(|(s, _, _, _)| *s as i64 == id)
                .map(|(_, _, p, _)| *p)
        };
        let Some(p) = publish else { continue };
        let ms = arrival.saturating_sub(p) as f64 / 1e6;
        if kind == 0 {
            ros_ms.push(ms);
            ros_bytes += bytes;
            ros_n += 1;
        } else {
            plain_ms.push(ms);
            plain_bytes += bytes;
            plain_n += 1;
        }
    }
    let frames = answers.len().max(1);
    println!(
        "zenoh_latency: {width}x{height} at {} fps for {:.0} s, daemon threads {}; CPU {} (ISA chosen at run time by the daemon; this bench measures transport)",
        args.fps,
        wall,
        args.threads,
        scv_bench::cpu_model()
    );
    println!(
        "answers {} ({:.1}/s)",
        answers.len(),
        answers.len() as f64 / wall
    );
    let row = |name: &str, v: &mut Vec<f64>, n: usize, bytes: usize| {
        let rate = n as f64 / wall;
        let per = bytes.checked_div(n).unwrap_or(0);
        println!(
            "{name:<38} p50 {:>7.3} ms  p99 {:>7.3} ms  n {:>4}  {:>8} B/msg  {:>7.2} MB/s",
            percentile(v, 0.5),
            percentile(v, 0.99),
            n,
            per,
            per as f64 * rate / 1e6
        );
    };
    let n_local = local_ms.len();
    row(
        "local iceoryx2 disparity (in place)",
        &mut local_ms,
        n_local,
        0,
    );
    row(
        "zenoh ROS 2 DisparityImage (f32)",
        &mut ros_ms,
        ros_n,
        ros_bytes,
    );
    row(
        "zenoh plain scv/bench/disparity (u16)",
        &mut plain_ms,
        plain_n,
        plain_bytes,
    );
    let p50 = |v: &mut Vec<f64>| percentile(v, 0.5);
    println!(
        "ratio zenoh ROS p50 / local p50: {:.1}; bytes raw f32 / compact u16: {:.2}",
        p50(&mut ros_ms) / p50(&mut local_ms),
        (ros_bytes as f64 / ros_n.max(1) as f64) / (plain_bytes as f64 / plain_n.max(1) as f64)
    );
    println!(
        "bridge CPU {:.2} ms per frame ({:.1}% of one core at {:.1} frames/s)",
        cpu * 1e3 / frames as f64,
        100.0 * cpu / wall,
        frames as f64 / wall
    );
    Ok(())
}
