//! `scv-zenoh`: scv-stereo streams on Zenoh, as ROS 2 topics (rmw_zenoh_cpp) and plain keys.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand, ValueEnum};
use scv_bridge::compact::Encoding;
use scv_bridge::feed::{Feed, FeedOptions, FeedState};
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
    /// Feed a ROS 2 stereo pair (rectified left/right sensor_msgs/Image) to the daemon and
    /// publish its disparity back (stereo_image_proc's disparity node).
    #[command(
        after_help = "Example: scv-zenoh feed --stream ros --namespace /stereo --disparity-topic disparity\n  (reads /stereo/left/image_rect, /stereo/right/image_rect and their camera_info)"
    )]
    Feed(FeedArgs),
}

#[derive(Debug, Args)]
struct PublishArgs {
    /// Stream to carry (repeatable); default: every stream the daemon serves, now and later.
    #[arg(long)]
    stream: Vec<StreamName>,
    #[command(flatten)]
    out: OutArgs,
}

#[derive(Debug, Args)]
struct FeedArgs {
    /// The daemon's stream the pairs are sent on (scvd serve --stream).
    #[arg(long)]
    stream: StreamName,
    /// Left rectified image topic (sensor_msgs/Image: rgb8, bgr8 or mono8).
    #[arg(long, default_value = "left/image_rect")]
    left_topic: String,
    /// Right rectified image topic.
    #[arg(long, default_value = "right/image_rect")]
    right_topic: String,
    /// Left camera_info topic (sensor_msgs/CameraInfo).
    #[arg(long, default_value = "left/camera_info")]
    left_info_topic: String,
    /// Right camera_info topic: its projection gives the DisparityImage's f and T when scvd has
    /// no calibration for the stream.
    #[arg(long, default_value = "right/camera_info")]
    right_info_topic: String,
    /// Do not subscribe to the camera_info topics.
    #[arg(long)]
    no_camera_info: bool,
    /// Largest difference of a pair's left and right stamps, milliseconds.
    #[arg(long, default_value_t = 1.0)]
    stamp_tolerance_ms: f64,
    #[command(flatten)]
    out: OutArgs,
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
enum ColorEncoding {
    Rgb8,
    Bgr8,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum PlainEncoding {
    /// 16-bit fixed point, up to 256 counts a pixel.
    U16,
    /// 32-bit float, as computed.
    F32,
}

#[derive(Debug, Args)]
struct OutArgs {
    /// iceoryx2 domain of the daemon ($SCV_DOMAIN).
    #[arg(long, default_value_t = default_domain())]
    domain: String,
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
    /// sensor_msgs/Image topic of the rectified left image (calibrated streams).
    #[arg(long, default_value = "{stream}/left/image_rect_color")]
    left_image_topic: String,
    /// Encoding of 3-byte rectified left images, the camera's channel order (1-byte images
    /// are mono8).
    #[arg(long, value_enum, default_value = "rgb8")]
    color_encoding: ColorEncoding,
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

fn ros_domain_id(arg: Option<u32>) -> anyhow::Result<u32> {
    Ok(match arg {
        Some(d) => d,
        None => match std::env::var("ROS_DOMAIN_ID") {
            Ok(v) if !v.is_empty() => v
                .parse()
                .with_context(|| format!("ROS_DOMAIN_ID={v:?} is not a number"))?,
            _ => 0,
        },
    })
}

fn qos(out: &OutArgs) -> Qos {
    Qos {
        reliability: match out.reliability {
            ReliabilityArg::Reliable => Reliability::Reliable,
            ReliabilityArg::BestEffort => Reliability::BestEffort,
        },
        durability: match out.durability {
            DurabilityArg::Volatile => Durability::Volatile,
            DurabilityArg::TransientLocal => Durability::TransientLocal,
        },
        depth: out.depth,
    }
}

fn publish_options(
    out: &OutArgs,
    node: NodeName,
    streams: Vec<StreamName>,
    feeds: Vec<(StreamName, Arc<FeedState>)>,
) -> PublishOptions {
    PublishOptions {
        scv_domain: out.domain.clone(),
        streams,
        node,
        topics: TopicTemplates {
            disparity: out.disparity_topic.clone(),
            depth: out.depth_topic.clone(),
            points: out.points_topic.clone(),
            camera_info: out.camera_info_topic.clone(),
            left_image: out.left_image_topic.clone(),
        },
        color_encoding: match out.color_encoding {
            ColorEncoding::Rgb8 => "rgb8",
            ColorEncoding::Bgr8 => "bgr8",
        },
        frame_id: out.frame_id.clone(),
        qos: qos(out),
        ros: !out.no_ros,
        plain_prefix: (!out.no_plain).then(|| out.plain_prefix.clone()),
        plain_encoding: match out.plain_encoding {
            PlainEncoding::U16 => Encoding::U16,
            PlainEncoding::F32 => Encoding::F32,
        },
        feeds,
    }
}

fn open_session(out: &OutArgs) -> anyhow::Result<zenoh::Session> {
    let session = session::open(&SessionOptions {
        config_file: out.zenoh.zenoh_config.clone(),
        mode: out.zenoh.mode.clone(),
        connect: out.zenoh.connect.clone(),
        listen: out.zenoh.listen.clone(),
    })?;
    eprintln!("scv-zenoh: Zenoh session {} open", session.zid());
    Ok(session)
}

/// Runs until SIGINT/SIGTERM, printing the counters every `--report-every` seconds.
fn serve_until_stopped(
    bridge: &mut Bridge,
    feed: Option<&Feed>,
    report_every: f64,
) -> anyhow::Result<()> {
    println!("publishing");
    let mut last_report = Instant::now();
    while !scv_client::signals::termination_requested() {
        bridge.follow_new_streams()?;
        std::thread::sleep(Duration::from_millis(250));
        if report_every > 0.0 && last_report.elapsed().as_secs_f64() >= report_every {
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
            if let Some(f) = feed {
                println!("feed: {}", f.state.counters.render());
            }
        }
    }
    Ok(())
}

fn publish(args: PublishArgs) -> anyhow::Result<()> {
    let out = &args.out;
    let node = node_name(out)?;
    let options = publish_options(out, node, args.stream, Vec::new());
    let stop = Arc::new(AtomicBool::new(false));
    let session = open_session(out)?;
    let mut bridge = Bridge::start(session.clone(), options, stop.clone())?;
    serve_until_stopped(&mut bridge, None, out.report_every)?;
    shut_down(&stop, bridge, None, &session);
    Ok(())
}

fn feed(args: FeedArgs) -> anyhow::Result<()> {
    let out = &args.out;
    let node = node_name(out)?;
    anyhow::ensure!(
        args.stamp_tolerance_ms.is_finite() && args.stamp_tolerance_ms >= 0.0,
        "--stamp-tolerance-ms {} is not a duration",
        args.stamp_tolerance_ms
    );
    let stop = Arc::new(AtomicBool::new(false));
    let session = open_session(out)?;
    let entity_ids = std::sync::atomic::AtomicU64::new(1_000);
    let feed = Feed::start(
        &session,
        FeedOptions {
            scv_domain: out.domain.clone(),
            stream: args.stream.clone(),
            node: node.clone(),
            left_topic: args.left_topic,
            right_topic: args.right_topic,
            left_info_topic: (!args.no_camera_info).then_some(args.left_info_topic),
            right_info_topic: (!args.no_camera_info).then_some(args.right_info_topic),
            stamp_tolerance_nanos: (args.stamp_tolerance_ms * 1e6) as i64,
            qos: qos(out),
        },
        &entity_ids,
        stop.clone(),
    )?;
    let options = publish_options(
        out,
        node,
        vec![args.stream.clone()],
        vec![(args.stream, feed.state.clone())],
    );
    let mut bridge = Bridge::start(session.clone(), options, stop.clone())?;
    serve_until_stopped(&mut bridge, Some(&feed), out.report_every)?;
    shut_down(&stop, bridge, Some(feed), &session);
    Ok(())
}

/// The ROS node the bridge is, from the output flags.
fn node_name(out: &OutArgs) -> anyhow::Result<NodeName> {
    Ok(NodeName::new(
        ros_domain_id(out.ros_domain_id)?,
        &out.namespace,
        &out.node_name,
    )?)
}

/// Stops every thread, joins them and closes the Zenoh session (its liveliness tokens go with
/// it, so remote graphs see the node leave).
fn shut_down(stop: &AtomicBool, bridge: Bridge, feed: Option<Feed>, session: &zenoh::Session) {
    stop.store(true, Ordering::Relaxed);
    bridge.join();
    if let Some(feed) = feed {
        feed.join();
    }
    let _ = zenoh::Wait::wait(session.close());
    eprintln!("scv-zenoh: stopped");
}

fn main() -> std::process::ExitCode {
    scv_client::signals::install();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Publish(args) => publish(args),
        Command::Feed(args) => feed(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("scv-zenoh: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
