//! `scv-zenoh`: scv-stereo streams on Zenoh, as ROS 2 topics (rmw_zenoh_cpp) and plain keys.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand, ValueEnum};
use scv_bridge::compact::Encoding;
use scv_bridge::publish::{Bridge, PublishOptions, TopicTemplates};
use scv_bridge::rmw::{Durability, NodeName, Qos, Reliability};
use scv_bridge::session::{self, SessionOptions};
use scv_client::ipc::default_domain;
use scv_client::protocol::StreamName;

/// Carries scv-stereo streams across hosts on Zenoh: ROS 2 topics in rmw_zenoh_cpp's wire
/// format (a ROS 2 node with RMW_IMPLEMENTATION=rmw_zenoh_cpp sees them), and plain compact
/// keys for non-ROS consumers. docs/ros2.md.
#[derive(Debug, Parser)]
#[command(name = "scv-zenoh", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Publish the daemon's streams on Zenoh.
    #[command(
        after_help = "Example: scv-zenoh publish --stream cam0 --connect tcp/192.168.1.10:7447"
    )]
    Publish(PublishArgs),
}

#[derive(Debug, Args)]
struct ZenohArgs {
    /// Zenoh configuration file (JSON5); default $ZENOH_SESSION_CONFIG_URI, else rmw_zenoh_cpp's
    /// defaults (a peer connecting to a router at tcp/localhost:7447).
    #[arg(long)]
    zenoh_config: Option<std::path::PathBuf>,
    /// Zenoh mode: peer, client or router.
    #[arg(long)]
    mode: Option<String>,
    /// Endpoint to connect to (repeatable), e.g. tcp/10.0.0.2:7447.
    #[arg(long)]
    connect: Vec<String>,
    /// Endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7448.
    #[arg(long)]
    listen: Vec<String>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ReliabilityArg {
    Reliable,
    BestEffort,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum DurabilityArg {
    Volatile,
    TransientLocal,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum PlainEncoding {
    /// 16-bit fixed point, up to 256 counts a pixel.
    U16,
    /// 32-bit float, as computed.
    F32,
}

#[derive(Debug, Args)]
struct PublishArgs {
    /// iceoryx2 domain of the daemon ($SCV_DOMAIN).
    #[arg(long, default_value_t = default_domain())]
    domain: String,
    /// Stream to carry (repeatable); default: every stream the daemon serves, now and later.
    #[arg(long)]
    stream: Vec<StreamName>,
    /// ROS domain id (default $ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    ros_domain_id: Option<u32>,
    /// ROS namespace of the node and of relative topic names.
    #[arg(long, default_value = "/")]
    namespace: String,
    /// ROS node name.
    #[arg(long, default_value = "scv_stereo")]
    node_name: String,
    /// stereo_msgs/DisparityImage topic ({stream}: the stream's name).
    #[arg(long, default_value = "{stream}/disparity")]
    disparity_topic: String,
    /// sensor_msgs/Image 32FC1 depth topic (calibrated streams).
    #[arg(long, default_value = "{stream}/depth/image_rect")]
    depth_topic: String,
    /// sensor_msgs/PointCloud2 topic (calibrated streams).
    #[arg(long, default_value = "{stream}/points2")]
    points_topic: String,
    /// sensor_msgs/CameraInfo of the rectified left camera (calibrated streams).
    #[arg(long, default_value = "{stream}/left/camera_info")]
    camera_info_topic: String,
    /// header.frame_id of every message.
    #[arg(long, default_value = "{stream}_left_optical_frame")]
    frame_id: String,
    /// QoS reliability announced.
    #[arg(long, value_enum, default_value = "reliable")]
    reliability: ReliabilityArg,
    /// QoS durability announced.
    #[arg(long, value_enum, default_value = "volatile")]
    durability: DurabilityArg,
    /// QoS history depth announced (KEEP_LAST).
    #[arg(long, default_value_t = 10)]
    depth: u32,
    /// Do not publish ROS 2 topics.
    #[arg(long)]
    no_ros: bool,
    /// Prefix of the plain keys (<prefix>/<stream>/disparity, .../depth_mm).
    #[arg(long, default_value = "scv")]
    plain_prefix: String,
    /// Do not publish plain keys.
    #[arg(long)]
    no_plain: bool,
    /// Encoding of the plain disparity.
    #[arg(long, value_enum, default_value = "u16")]
    plain_encoding: PlainEncoding,
    /// Print per-stream counters this often, seconds (0: never).
    #[arg(long, default_value_t = 0.0)]
    report_every: f64,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

fn publish(args: PublishArgs) -> anyhow::Result<()> {
    let ros_domain_id = match args.ros_domain_id {
        Some(d) => d,
        None => match std::env::var("ROS_DOMAIN_ID") {
            Ok(v) if !v.is_empty() => v
                .parse()
                .with_context(|| format!("ROS_DOMAIN_ID={v:?} is not a number"))?,
            _ => 0,
        },
    };
    let node = NodeName::new(ros_domain_id, &args.namespace, &args.node_name)?;
    let options = PublishOptions {
        scv_domain: args.domain,
        streams: args.stream,
        node,
        topics: TopicTemplates {
            disparity: args.disparity_topic,
            depth: args.depth_topic,
            points: args.points_topic,
            camera_info: args.camera_info_topic,
        },
        frame_id: args.frame_id,
        qos: Qos {
            reliability: match args.reliability {
                ReliabilityArg::Reliable => Reliability::Reliable,
                ReliabilityArg::BestEffort => Reliability::BestEffort,
            },
            durability: match args.durability {
                DurabilityArg::Volatile => Durability::Volatile,
                DurabilityArg::TransientLocal => Durability::TransientLocal,
            },
            depth: args.depth,
        },
        ros: !args.no_ros,
        plain_prefix: (!args.no_plain).then_some(args.plain_prefix),
        plain_encoding: match args.plain_encoding {
            PlainEncoding::U16 => Encoding::U16,
            PlainEncoding::F32 => Encoding::F32,
        },
    };
    let stop = Arc::new(AtomicBool::new(false));
    let session = session::open(&SessionOptions {
        config_file: args.zenoh.zenoh_config,
        mode: args.zenoh.mode,
        connect: args.zenoh.connect,
        listen: args.zenoh.listen,
    })?;
    eprintln!("scv-zenoh: Zenoh session {} open", session.zid());
    let mut bridge = Bridge::start(session.clone(), options, stop.clone())?;
    println!("publishing");
    let mut last_report = Instant::now();
    while !scv_client::signals::termination_requested() {
        bridge.follow_new_streams()?;
        std::thread::sleep(Duration::from_millis(250));
        if args.report_every > 0.0 && last_report.elapsed().as_secs_f64() >= args.report_every {
            last_report = Instant::now();
            for (stream, c) in bridge.counters() {
                println!(
                    "stream {stream}: answers {} put {} put errors {} busy {:.1} ms",
                    c.answers_read.load(Ordering::Relaxed),
                    c.messages_put.load(Ordering::Relaxed),
                    c.put_errors.load(Ordering::Relaxed),
                    c.busy_nanos.load(Ordering::Relaxed) as f64 / 1e6,
                );
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    bridge.join();
    let _ = zenoh::Wait::wait(session.close());
    eprintln!("scv-zenoh: stopped");
    Ok(())
}

fn main() -> std::process::ExitCode {
    scv_client::signals::install();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Publish(args) => publish(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("scv-zenoh: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
