//! The `--rerun …` flags shared by `scvd infer`, `serve` and `demo`, and their parsers.

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use super::record::Calibration;

/// Default gRPC port (the viewer's default too).
pub const DEFAULT_PORT: u16 = 9876;
/// Default URL for `--rerun connect`.
pub const DEFAULT_CONNECT_URL: &str = "rerun+http://127.0.0.1:9876/proxy";
/// How the input images are logged (`--rerun-image-codec`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ImageCodec {
    /// JPEG at `--rerun-jpeg-quality`.
    Jpeg,
    /// The pixels as they came, uncompressed.
    Raw,
}

/// Whether Rerun's messages are compressed on their way out (`--rerun-compression`): into the
/// `.rrd` file of `save`, the history of `serve`, and the stream of `connect` and `spawn`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Compression {
    /// As they are, through the daemon's own sinks: the least CPU per frame; larger files, and
    /// as much more on the wire to a viewer (docs/rerun.md).
    Off,
    /// LZ4, through Rerun's own sinks (more CPU per frame, docs/rerun.md).
    Lz4,
}

/// Where Rerun data goes.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum RerunMode {
    /// Nothing is logged; no Rerun object is created.
    #[default]
    Off,
    /// Start a `rerun` viewer from `PATH` (or reuse one on port 9876) and stream to it.
    Spawn,
    /// Stream to a running viewer's gRPC proxy (`rerun+http://HOST:PORT/proxy`).
    Connect(String),
    /// Host a gRPC server that viewers attach to; keeps a bounded history.
    Serve { bind_ip: String, port: u16 },
    /// Write an `.rrd` file.
    Save(PathBuf),
}

/// Why a `--rerun` value could not be parsed.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum RerunModeError {
    #[error(
        "unknown Rerun mode {0:?}; expected off, spawn, connect[=URL], serve[=[IP:]PORT] or save=FILE"
    )]
    Unknown(String),
    #[error("`save` needs a file: --rerun save=FILE.rrd")]
    MissingFile,
    #[error("`{mode}` takes no value, got {value:?}")]
    UnexpectedValue { mode: &'static str, value: String },
    #[error("invalid port {0:?} for --rerun serve (expected serve=PORT or serve=IP:PORT)")]
    InvalidPort(String),
}

impl FromStr for RerunMode {
    type Err = RerunModeError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (mode, value) = match s.split_once('=') {
            Some((m, v)) => (m.trim(), Some(v.trim())),
            None => (s.trim(), None),
        };
        match (mode, value) {
            ("off" | "none", None) => Ok(Self::Off),
            ("spawn", None) => Ok(Self::Spawn),
            ("off" | "none", Some(v)) => Err(RerunModeError::UnexpectedValue {
                mode: "off",
                value: v.to_owned(),
            }),
            ("spawn", Some(v)) => Err(RerunModeError::UnexpectedValue {
                mode: "spawn",
                value: v.to_owned(),
            }),
            ("connect", None | Some("")) => Ok(Self::Connect(DEFAULT_CONNECT_URL.to_owned())),
            ("connect", Some(url)) => Ok(Self::Connect(connect_url(url))),
            ("serve", None | Some("")) => Ok(Self::Serve {
                bind_ip: "127.0.0.1".to_owned(),
                port: DEFAULT_PORT,
            }),
            ("serve", Some(v)) => {
                let (ip, port) = match v.rsplit_once(':') {
                    Some((ip, port)) => (ip.trim_matches(['[', ']']), port),
                    None => ("127.0.0.1", v),
                };
                let port = port
                    .parse::<u16>()
                    .map_err(|_| RerunModeError::InvalidPort(v.to_owned()))?;
                Ok(Self::Serve {
                    bind_ip: ip.to_owned(),
                    port,
                })
            }
            ("save", None | Some("")) => Err(RerunModeError::MissingFile),
            ("save", Some(path)) => Ok(Self::Save(PathBuf::from(path))),
            _ => Err(RerunModeError::Unknown(s.to_owned())),
        }
    }
}

/// `HOST:PORT` or a full `rerun+http://…/proxy` URL.
fn connect_url(value: &str) -> String {
    if value.contains("://") {
        value.to_owned()
    } else {
        format!("rerun+http://{value}/proxy")
    }
}

impl fmt::Display for RerunMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Off => f.write_str("off"),
            Self::Spawn => f.write_str("spawn"),
            Self::Connect(url) => write!(f, "connect={url}"),
            Self::Serve { bind_ip, port } => write!(f, "serve={bind_ip}:{port}"),
            Self::Save(path) => write!(f, "save={}", path.display()),
        }
    }
}

/// Parses `FX,CX,CY,BASELINE_M`.
fn parse_calibration(s: &str) -> Result<Calibration, String> {
    let values: Vec<f32> = s
        .split(',')
        .map(|v| v.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("calibration {s:?}: {e}"))?;
    let [fx, cx, cy, baseline] = values[..] else {
        return Err(format!(
            "calibration {s:?} must be FOCAL_PX,CX_PX,CY_PX,BASELINE_M"
        ));
    };
    if !(fx > 0.0 && baseline > 0.0) {
        return Err(format!(
            "calibration {s:?}: focal length and baseline must be positive"
        ));
    }
    Ok(Calibration {
        focal_length_px: fx,
        principal_point_px: [cx, cy],
        baseline_meters: baseline,
        disparity_offset_px: 0.0,
    })
}

/// `--rerun-cpu-limit`'s default, percent of all cores.
pub const DEFAULT_CPU_LIMIT_PERCENT: f64 = 5.0;

/// The `--rerun*` flags of `scvd infer`, `scvd serve` and `scvd demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct RerunArgs {
    /// Stream to Rerun: off | spawn | connect[=URL or HOST:PORT] | serve[=[IP:]PORT] | save=FILE.rrd
    #[arg(long, value_name = "MODE", default_value = "off")]
    pub rerun: RerunMode,
    /// Log the network internals (cost volume, encoded costs, per-iteration
    /// disparity, colour point cloud) every N frames; 0 never.
    #[arg(long, value_name = "N", default_value_t = 10)]
    pub rerun_internals_every: u32,
    /// Which GRU iteration's 45-channel encoded displacement features an internals frame logs
    /// (`/S/net/encoded_cost`): N counts from 1, `last` is each frame's last (a frame with fewer
    /// iterations, such as a warm start's, logs its last); `/S/net/encoded_cost_iteration` says
    /// which it was.
    #[arg(long, value_name = "N|last", default_value = "1", value_parser = parse_iteration)]
    pub rerun_encoded_cost_iteration: usize,
    /// Log the input images, disparity and maps every N frames (timings,
    /// residuals and state are logged every frame).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub rerun_images_every: u32,
    /// History kept by `--rerun serve` for viewers that connect late (oldest dropped first).
    #[arg(long, value_name = "SIZE", default_value = "512MiB")]
    pub rerun_memory_limit: String,
    /// Calibration for depth and the 3D view when the stream does not carry
    /// one: FOCAL_PX,CX_PX,CY_PX,BASELINE_M.
    #[arg(long, value_name = "F,CX,CY,B", value_parser = parse_calibration)]
    pub rerun_calibration: Option<Calibration>,
    /// Wait for the logging thread instead of dropping frames: for offline
    /// runs (`scvd infer --repeat`, tests) that want every frame; never for
    /// a live camera.
    #[arg(long)]
    pub rerun_lossless: bool,
    /// JPEG quality of the logged input images (1-100).
    #[arg(long, value_name = "Q", default_value_t = 80, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub rerun_jpeg_quality: u8,
    /// How the input images are logged: `jpeg` (small, lossy: about 80 KB per 640x480 image),
    /// or `raw` (the exact pixels, 3 bytes per pixel: for looking at matching at the pixel level
    /// without compression artefacts; recordings grow about 10x and the logging thread copies
    /// each image once more).
    #[arg(long, value_enum, value_name = "CODEC", default_value_t = ImageCodec::Jpeg)]
    pub rerun_image_codec: ImageCodec,
    /// The depth image under the pinhole (the 3D view's point cloud) keeps
    /// every N-th pixel in x and y: 2 logs a quarter of the pixels; 1 full
    /// resolution.
    #[arg(long, value_name = "N", default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub rerun_depth_stride: u32,
    /// Whether the messages are compressed: `off` (the least CPU; larger files and more bytes
    /// to a viewer) or `lz4` (Rerun's own sinks: smaller, more CPU per frame). Applies to
    /// `save`, `serve`, `connect` and `spawn`.
    #[arg(long, alias = "rerun-file-compression", value_enum, value_name = "CODEC", default_value_t = Compression::Off)]
    pub rerun_compression: Compression,
    /// How long Rerun gathers logged rows before sending them on, in ms (an entity's rows also
    /// leave once they hold 16 MiB). Default: 250 for `save` and `serve` (a viewer attached to
    /// `serve` sees frames up to a quarter second late, and a killed daemon's file lacks up to
    /// the last quarter second; longer batches are larger bursts of work that delay the frames
    /// they overlap, shorter ones cost more CPU per frame), 8 for `connect` and `spawn`, where
    /// a viewer watches.
    #[arg(long, value_name = "MS", value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub rerun_flush_ms: Option<u64>,
    /// End a `save` file with Rerun's footer, the manifest of every chunk: Rerun's tools use it
    /// for random access, and `rerun rrd verify` requires it. The manifest keeps metadata of
    /// every chunk in memory until the file is closed, so it grows for as long as the daemon
    /// records; `false` leaves it out for recordings of many hours (then `rerun rrd optimize
    /// in.rrd > out.rrd` adds one to the finished file).
    #[arg(long, value_name = "BOOL", default_value_t = true, action = clap::ArgAction::Set)]
    pub rerun_file_footer: bool,
    /// The most CPU the logging threads (and the hand-off on the inference threads) may take
    /// beyond the time the engine waits for frames, in percent of all cores (a token bucket
    /// that holds one second of it), or `none`. Above it, and while the logging thread is two
    /// frames behind, frames are logged without their input images, error map, depth and
    /// internals (the disparity, timings, residuals and state still are) and counted in
    /// `/telemetry/thinned_frames`: on a machine the engine keeps busy, the frames/s lost to
    /// logging is about this share. Not applied with `--rerun-lossless`.
    #[arg(long, value_name = "PERCENT|none", default_value = "5", value_parser = parse_cpu_limit)]
    pub rerun_cpu_limit: CpuLimit,
}

/// `--rerun-cpu-limit`: a share of all cores, in percent, or no limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpuLimit(pub Option<f64>);

impl fmt::Display for CpuLimit {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.0 {
            Some(percent) => write!(f, "{percent}"),
            None => f.write_str("none"),
        }
    }
}

/// Parses an iteration number from 1 or `last` (`usize::MAX`, which the engine takes as each
/// frame's last iteration).
pub fn parse_iteration(s: &str) -> Result<usize, String> {
    if s.eq_ignore_ascii_case("last") {
        return Ok(usize::MAX);
    }
    match s.parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err(format!(
            "iteration {s:?} must be a number from 1 (the first GRU iteration) or `last`"
        )),
    }
}

/// Parses `none` or a percentage above 0 and at most 100.
pub fn parse_cpu_limit(s: &str) -> Result<CpuLimit, String> {
    if s.eq_ignore_ascii_case("none") {
        return Ok(CpuLimit(None));
    }
    match s.trim_end_matches('%').parse::<f64>() {
        Ok(percent) if percent > 0.0 && percent <= 100.0 => Ok(CpuLimit(Some(percent))),
        _ => Err(format!(
            "CPU limit {s:?} must be a percentage of all cores above 0 and at most 100, or `none`"
        )),
    }
}

impl Default for RerunArgs {
    fn default() -> Self {
        Self {
            rerun: RerunMode::Off,
            rerun_internals_every: 10,
            rerun_encoded_cost_iteration: 1,
            rerun_images_every: 1,
            rerun_memory_limit: "512MiB".to_owned(),
            rerun_calibration: None,
            rerun_lossless: false,
            rerun_jpeg_quality: 80,
            rerun_image_codec: ImageCodec::Jpeg,
            rerun_depth_stride: 2,
            rerun_compression: Compression::Off,
            rerun_flush_ms: None,
            rerun_file_footer: true,
            rerun_cpu_limit: CpuLimit(Some(DEFAULT_CPU_LIMIT_PERCENT)),
        }
    }
}
