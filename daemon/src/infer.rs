//! `scvd infer`: the disparity of one rectified stereo pair from image files.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context as _, bail};
use scv_kernels::{
    Capture, Engine, EngineOptions, ImageRef, InferReport, InferRequest, Isa, PixelFormat,
    WarmStart,
};

use crate::pair::load_pair;
use crate::telemetry::{FrameView, Telemetry};
use crate::warm::{CameraWarm, FrameFacts, Outcome, Plan, WarmConfig, mean_abs_difference};

/// Arguments of `scvd infer`.
#[derive(Debug, clap::Args)]
pub struct InferArgs {
    /// Left image (PNG or JPEG; RGB or grey).
    #[arg(long, value_name = "FILE")]
    pub left: PathBuf,
    /// Right image, same size as the left.
    #[arg(long, value_name = "FILE")]
    pub right: PathBuf,
    /// Where to write the disparity: `.pfm` (f32), `.png` (16-bit, disparity x 256, the KITTI
    /// convention; 0 = invalid) or `.npy` (f32, `[H, W]`).
    #[arg(long, short, value_name = "FILE")]
    pub output: Option<PathBuf>,
    #[command(flatten)]
    pub network: crate::args::NetworkArgs,
    /// Instruction set: scalar | avx2 | avx512 (default: `$SCV_ISA`, else the best available).
    #[arg(long)]
    pub isa: Option<Isa>,
    /// Run 3x3 convolutions directly instead of by Winograd (a numerical and speed baseline;
    /// results differ by rounding only).
    #[arg(long)]
    pub direct_convolutions: bool,
    /// Run the pair N times and print the median per-frame compute time.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub repeat: u32,
    /// With `--repeat`, warm-start every run after the first from the previous one with this
    /// many iterations (0: every run is cold).
    #[arg(long, default_value_t = 0)]
    pub warm_iters: usize,
    /// With `--repeat` and `--warm-iters`: the warm-start keyframes, as `scvd serve` runs them.
    #[command(flatten)]
    pub keyframes: crate::warm::KeyframeArgs,
    #[command(flatten)]
    pub calibration: crate::rectify::CalibrationArgs,
    /// The images are raw, not rectified: undistort and rectify them with --calibration
    /// before the network (the disparity is of the rectified left image).
    #[arg(long, requires = "calibration")]
    pub raw: bool,
    /// Where to write depth (needs --calibration): `.npy` (f32, `[H, W]`, in the unit of the
    /// calibration's baseline; NaN where invalid) or `.png` (16-bit millimetres from metres,
    /// 0 = invalid: ROS's 16UC1).
    #[arg(long, value_name = "FILE", requires = "calibration")]
    pub depth: Option<PathBuf>,
    /// Where to write the organised point cloud in the left rectified camera's frame (needs
    /// --calibration): `.npy` (f32, `[H, W, 3]`, NaN where invalid) or `.ply` (binary, the valid
    /// points with the left image's colours).
    #[arg(long, value_name = "FILE", requires = "calibration")]
    pub points: Option<PathBuf>,
    /// Where to write the network's confidence in each pixel's disparity (0..=1, docs/model.md
    /// section 8): `.npy` (f32, `[H, W]`).
    #[arg(long, value_name = "FILE")]
    pub confidence: Option<PathBuf>,
    /// Mark --depth and --points invalid where the confidence is below this (0..=1; 0: off).
    #[arg(long, value_name = "0..1", default_value_t = 0.0, value_parser = crate::args::parse_min_confidence)]
    pub min_confidence: f32,
    #[command(flatten)]
    pub rerun: crate::telemetry::RerunArgs,
}

enum OutputKind {
    Pfm,
    Png,
    Npy,
}

fn output_kind(path: &Path) -> anyhow::Result<OutputKind> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("pfm") => Ok(OutputKind::Pfm),
        Some("png") => Ok(OutputKind::Png),
        Some("npy") => Ok(OutputKind::Npy),
        _ => bail!(
            "cannot tell the output format of {}: use a .pfm, .png or .npy name",
            path.display()
        ),
    }
}

/// Encodes a disparity map in the format of `kind`.
fn encode_output(
    kind: &OutputKind,
    disp: &[f32],
    width: usize,
    height: usize,
) -> anyhow::Result<Vec<u8>> {
    Ok(match kind {
        OutputKind::Pfm => {
            // Grey PFM, little-endian (negative scale), rows stored bottom to top.
            let mut out = format!("Pf\n{width} {height}\n-1.0\n").into_bytes();
            for row in disp.chunks_exact(width).rev() {
                for v in row {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
            out
        }
        OutputKind::Npy => scv_client::npy::encode_f32(disp, &[height, width]),
        OutputKind::Png => {
            let values: Vec<u16> = disp
                .iter()
                .map(|&d| {
                    if d.is_finite() && d > 0.0 {
                        (d * 256.0).round().clamp(1.0, 65535.0) as u16
                    } else {
                        0
                    }
                })
                .collect();
            png_u16(values, width, height)?
        }
    })
}

enum DepthKind {
    Npy,
    PngMillimetres,
}

fn depth_kind(path: &Path) -> anyhow::Result<DepthKind> {
    match output_kind(path) {
        Ok(OutputKind::Npy) => Ok(DepthKind::Npy),
        Ok(OutputKind::Png) => Ok(DepthKind::PngMillimetres),
        _ => bail!(
            "cannot tell the depth format of {}: use a .npy (f32) or .png (16-bit mm) name",
            path.display()
        ),
    }
}

enum PointsKind {
    Npy,
    Ply,
}

fn points_kind(path: &Path) -> anyhow::Result<PointsKind> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("npy") => Ok(PointsKind::Npy),
        Some("ply") => Ok(PointsKind::Ply),
        _ => bail!(
            "cannot tell the point cloud format of {}: use a .npy or .ply name",
            path.display()
        ),
    }
}

fn png_u16(values: Vec<u16>, width: usize, height: usize) -> anyhow::Result<Vec<u8>> {
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        width as u32,
        height as u32,
        values,
    )
    .context("16-bit image buffer size")?;
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .context("cannot encode the 16-bit PNG")?;
    Ok(out.into_inner())
}

/// A binary little-endian PLY of the finite points of `points` (x y z per pixel) with the
/// colours of `rgb`.
fn ply(points: &[f32], rgb: &[u8]) -> Vec<u8> {
    let valid: Vec<usize> = (0..points.len() / 3)
        .filter(|&i| points[3 * i + 2].is_finite())
        .collect();
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\n\
         property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n\
         property uchar blue\nend_header\n",
        valid.len()
    )
    .into_bytes();
    for i in valid {
        for v in &points[3 * i..3 * i + 3] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&rgb[3 * i..3 * i + 3]);
    }
    out
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Runs `scvd infer`.
pub fn run(args: InferArgs) -> anyhow::Result<()> {
    let kind = args.output.as_deref().map(output_kind).transpose()?;
    let depth_kind = args.depth.as_deref().map(depth_kind).transpose()?;
    let points_kind = args.points.as_deref().map(points_kind).transpose()?;
    if let Some(path) = &args.confidence
        && path.extension().and_then(|e| e.to_str()) != Some("npy")
    {
        anyhow::bail!(
            "cannot tell the confidence format of {}: use a .npy name",
            path.display()
        );
    }
    let calibration = args.calibration.load()?;
    let (mut left, mut right) = load_pair(&args.left, &args.right)?;
    if let Some(calibration) = &calibration {
        calibration.check_size(left.width, left.height)?;
        if args.raw {
            let (w, h) = (left.width, left.height);
            let isa = match args.isa {
                Some(isa) => isa,
                None => Isa::from_env_or_best()?,
            };
            let rectifier =
                crate::rectify::Rectifier::new(calibration, w, h, PixelFormat::Rgb8, 3 * w, isa)?;
            let (mut lo, mut ro) = (vec![0u8; 3 * w * h], vec![0u8; 3 * w * h]);
            rectifier.run(
                &ImageRef::new(&left.rgb, w, h, 3 * w, PixelFormat::Rgb8)?,
                &ImageRef::new(&right.rgb, w, h, 3 * w, PixelFormat::Rgb8)?,
                &mut lo,
                &mut ro,
            )?;
            left.rgb = lo;
            right.rgb = ro;
        }
    }
    let network = args.network.load()?;
    let (model, model_path, iters) = (network.model, network.model_path, network.cold_iters);
    crate::args::check_iters("--warm-iters", args.warm_iters, 0)?;
    let mut engine = Engine::new(
        model.clone(),
        EngineOptions {
            threads: args.network.threads,
            isa: args.isa,
            thread_name: "scv-kernel-infer".to_owned(),
            direct_convolutions: args.direct_convolutions,
            input_scale: network.input_scale,
            refine_iters: network.refine_iters,
        },
    )
    .context("cannot start the inference engine")?;
    let (width, height) = (left.width, left.height);
    let li = ImageRef::new(&left.rgb, width, height, 3 * width, PixelFormat::Rgb8)?;
    let ri = ImageRef::new(&right.rgb, width, height, 3 * width, PixelFormat::Rgb8)?;
    let telemetry = Telemetry::start(&args.rerun, "scvd infer").context("cannot start Rerun")?;
    if let Some(telemetry) = &telemetry {
        telemetry.announce();
    }
    let mut disparity = vec![0f32; width * height];
    let mut times = Vec::with_capacity(args.repeat as usize);
    let mut last: Option<InferReport> = None;
    // The repeated pair is a camera on a tripod: the stream's warm-start policy, keyframes
    // included, decides each run after the first.
    let warm_config = WarmConfig {
        enabled: args.warm_iters > 0,
        ..args.keyframes.config()
    };
    let mut policy = CameraWarm::default();
    let mut keyframe_warm = vec![0f32; width * height];
    let mut keyframe_state = scv_kernels::WarmState::default();
    // A keyframe that kept its warm result: the next run starts from that state.
    let mut from_keyframe_state = false;
    let (mut keyframes, mut kept_warm, mut drifts) = (0u64, 0u64, Vec::new());
    for i in 0..u64::from(args.repeat) {
        let facts = FrameFacts {
            sequence: i,
            max_sequence_step: 1,
            width: width as u32,
            height: height as u32,
            capture_time_nanos: i * 33_000_000,
            reset_flag: false,
            new_camera: false,
        };
        let plan = policy.plan(&facts, &warm_config);
        let (capture, encoded_cost_iteration) =
            telemetry.as_ref().map_or((Capture::None, 1), |t| {
                (t.handle().capture(i), t.handle().encoded_cost_iteration())
            });
        let explicit = std::mem::take(&mut from_keyframe_state);
        let run = |engine: &mut Engine, warm: bool, out: &mut [f32]| {
            let request = InferRequest {
                iters: if warm { args.warm_iters } else { iters },
                warm: match (warm, explicit) {
                    (false, _) => WarmStart::Cold,
                    (true, true) => WarmStart::Explicit(&keyframe_state),
                    (true, false) => WarmStart::Previous,
                },
                capture,
                encoded_cost_iteration,
            };
            engine
                .infer(li, ri, &request, out)
                .context("inference failed")
        };
        let (report, warm, drift) = if plan == Plan::Keyframe {
            let warm_report = run(&mut engine, true, &mut keyframe_warm)?;
            let warm_support = engine.support(&keyframe_warm, width, height);
            let warm_state = engine.state().clone();
            let cold_report = run(&mut engine, false, &mut disparity)?;
            let cold_support = engine.support(&disparity, width, height);
            let d = mean_abs_difference(&keyframe_warm, &disparity);
            drifts.push(d);
            keyframes += 1;
            times.push(warm_report.timings.total + cold_report.timings.total);
            match (warm_support, cold_support) {
                (Some(w), Some(c)) if w > c => {
                    disparity.copy_from_slice(&keyframe_warm);
                    keyframe_state = warm_state;
                    from_keyframe_state = true;
                    kept_warm += 1;
                    (warm_report, true, Some(d))
                }
                _ => (cold_report, false, Some(d)),
            }
        } else {
            let warm = plan == Plan::Warm;
            let report = run(&mut engine, warm, &mut disparity)?;
            times.push(report.timings.total);
            (report, warm, None)
        };
        if i == 0
            && let Some(check) = crate::warm::check_views(&engine, li, ri)
            && let Some(warning) = crate::warm::MatchWarning::from_check(&check)
        {
            writeln!(
                std::io::stderr(),
                "scvd infer: warning: {}",
                warning.message(&check)
            )?;
        }
        policy.computed(
            &facts,
            Outcome {
                cold: !warm,
                final_residual: report.residuals().last().copied().unwrap_or(0.0),
                keyframe_drift_px: drift,
            },
            &warm_config,
        );
        if let Some(t) = &telemetry {
            t.handle().submit_frame(&FrameView {
                stream: "infer",
                sequence: i,
                capture_time_nanos: 0,
                left: li,
                right: ri,
                disparity: &disparity,
                ground_truth: None,
                report: &report,
                internals: engine.internals(),
                levels: model.config().levels,
                max_disparity_px: model.config().max_disparity_px as f32,
                warm,
                reset_reason: (!warm).then_some(if plan == Plan::Keyframe {
                    "keyframe"
                } else {
                    "first-frame"
                }),
                transport: None,
                total: None,
                calibration: calibration.as_ref().map(|c| {
                    let rig = c.rig();
                    crate::telemetry::Calibration {
                        focal_length_px: rig.fx_px as f32,
                        principal_point_px: [rig.cx_px as f32, rig.cy_px as f32],
                        baseline_meters: rig.baseline_m as f32,
                        disparity_offset_px: (rig.cx_px - rig.right_cx_px) as f32,
                    }
                }),
            });
        }
        last = Some(report);
    }
    let report = last.context("no frame ran")?;
    let t = report.timings;
    let mut err = std::io::stderr().lock();
    writeln!(
        err,
        "scvd infer: {width}x{height}, model {:?} ({}), isa {}, {} threads, {} iterations, input scale {}",
        model.name(),
        model_path.display(),
        engine.isa(),
        engine.threads(),
        report.iters_run,
        engine.input_scale()
    )?;
    writeln!(
        err,
        "  last frame: resample {:.1} ms, encode {:.1} ms, context {:.1} ms, cost volume {:.1} ms, iterations {:.1} ms, upsample {:.1} ms, refine {:.1} ms, total {:.1} ms; final residual {:.4}",
        ms(t.resample),
        ms(t.encode),
        ms(t.context),
        ms(t.cost_volume),
        ms(t.iterations),
        ms(t.upsample),
        ms(t.refine),
        ms(t.total),
        report.residuals().last().copied().unwrap_or(0.0)
    )?;
    if args.repeat > 1 {
        let first = times[0];
        writeln!(
            err,
            "  {} runs: median compute time {:.2} ms per frame, mean {:.2} ms (first {:.2} ms{})",
            args.repeat,
            ms(median(times.clone())),
            ms(times.iter().sum::<Duration>() / times.len().max(1) as u32),
            ms(first),
            if args.warm_iters > 0 {
                format!(", later runs warm with {} iterations", args.warm_iters)
            } else {
                String::new()
            }
        )?;
        if keyframes > 0 {
            writeln!(
                err,
                "  {keyframes} keyframes (warm and cold, the better supported kept: warm {kept_warm} \
                 times): drift |warm - cold| mean {:.4} px, last {:.4} px; interval now {} frames",
                drifts.iter().sum::<f32>() / drifts.len() as f32,
                drifts.last().copied().unwrap_or(0.0),
                policy.keyframe_interval()
            )?;
        }
    }
    if let (Some(path), Some(kind)) = (&args.output, &kind) {
        let bytes = encode_output(kind, &disparity, width, height)?;
        std::fs::write(path, bytes)
            .with_context(|| format!("cannot write the disparity to {}", path.display()))?;
        writeln!(err, "  wrote {}", path.display())?;
    }
    let mut confidence = Vec::new();
    if args.confidence.is_some() || args.min_confidence > 0.0 {
        confidence.resize(width * height, 0.0);
        engine.confidence(&disparity, width, height, &mut confidence)?;
    }
    if let Some(path) = &args.confidence {
        std::fs::write(
            path,
            scv_client::npy::encode_f32(&confidence, &[height, width]),
        )
        .with_context(|| format!("cannot write the confidence to {}", path.display()))?;
        writeln!(err, "  wrote {}", path.display())?;
    }
    if args.min_confidence > 0.0 {
        // Depth and points of the pixels under the threshold are invalid.
        for (d, &c) in disparity.iter_mut().zip(&confidence) {
            if c < args.min_confidence {
                *d = f32::NAN;
            }
        }
    }
    if let Some(calibration) = &calibration {
        let reprojection = calibration.reprojection()?.with_isa(engine.isa());
        if let (Some(path), Some(kind)) = (&args.depth, &depth_kind) {
            let bytes = match kind {
                DepthKind::Npy => {
                    let mut depth = vec![0f32; width * height];
                    reprojection.depth(&disparity, width, 0, &mut depth)?;
                    scv_client::npy::encode_f32(&depth, &[height, width])
                }
                DepthKind::PngMillimetres => {
                    let mut depth = vec![0u16; width * height];
                    reprojection.depth_u16(&disparity, width, 0, 1000.0, &mut depth)?;
                    png_u16(depth, width, height)?
                }
            };
            std::fs::write(path, bytes)
                .with_context(|| format!("cannot write the depth to {}", path.display()))?;
            writeln!(err, "  wrote {}", path.display())?;
        }
        if let (Some(path), Some(kind)) = (&args.points, &points_kind) {
            let mut points = vec![0f32; 3 * width * height];
            reprojection.points(&disparity, width, 0, &mut points)?;
            let bytes = match kind {
                PointsKind::Npy => scv_client::npy::encode_f32(&points, &[height, width, 3]),
                PointsKind::Ply => ply(&points, &left.rgb),
            };
            std::fs::write(path, bytes)
                .with_context(|| format!("cannot write the point cloud to {}", path.display()))?;
            writeln!(err, "  wrote {}", path.display())?;
        }
    }
    if let Some(t) = telemetry {
        let stats = t.shutdown(Duration::from_secs(10));
        writeln!(err, "  rerun: {stats}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pair::{MAX_IMAGE_SIDE_PX, load_image};

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: InferArgs,
    }

    /// `--input-scale 2`, `1.5` and `model` end to end on the shipped `fast` model: the output
    /// has the input's size and is finite; scales off the quarter grid or above 4 are refused by
    /// name.
    #[test]
    fn input_scales_run_end_to_end_and_bad_ones_are_refused() {
        use clap::Parser;
        let dir = std::env::temp_dir().join(format!("scvd-infer-scale-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (w, h) = (48u32, 32u32);
        // A textured pair with a 4 px shift.
        let texture = |x: u32, y: u32| -> [u8; 3] {
            let v = (x.wrapping_mul(2_654_435_761) ^ y.wrapping_mul(40_503)) >> 7;
            [
                (v & 255) as u8,
                ((v >> 8) & 255) as u8,
                ((v >> 16) & 255) as u8,
            ]
        };
        let l: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).flat_map(move |x| texture(x + 4, y)))
            .collect();
        let r: Vec<u8> = (0..h)
            .flat_map(|y| (0..w).flat_map(move |x| texture(x, y)))
            .collect();
        let (lp, rp, out) = (dir.join("l.png"), dir.join("r.png"), dir.join("d.npy"));
        image::RgbImage::from_raw(w, h, l)
            .unwrap()
            .save(&lp)
            .unwrap();
        image::RgbImage::from_raw(w, h, r)
            .unwrap()
            .save(&rp)
            .unwrap();
        let model = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/fast.safetensors");
        let argv = |scale: &str| {
            vec![
                "infer".to_owned(),
                "--left".into(),
                lp.display().to_string(),
                "--right".into(),
                rp.display().to_string(),
                "--output".into(),
                out.display().to_string(),
                "--model".into(),
                model.into(),
                "--threads".into(),
                "1".into(),
                "--input-scale".into(),
                scale.into(),
            ]
        };
        for bad in ["1.3", "5", "two"] {
            let err = Cli::try_parse_from(argv(bad)).unwrap_err().to_string();
            assert!(
                err.contains(&format!("{bad:?}")) && err.contains("0.25"),
                "{err}"
            );
        }
        for scale in ["2", "1.5", "model"] {
            run(Cli::try_parse_from(argv(scale)).unwrap().args).unwrap();
            let bytes = std::fs::read(&out).unwrap();
            let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
            let header = std::str::from_utf8(&bytes[10..10 + hlen]).unwrap();
            assert!(header.contains(&format!("({h}, {w})")), "{scale}: {header}");
            let values: Vec<f32> = bytes[10 + hlen..]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            assert_eq!(values.len(), (w * h) as usize);
            assert!(values.iter().all(|v| v.is_finite()), "{scale}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn npy_header_is_aligned_and_parsable() {
        let out = encode_output(&OutputKind::Npy, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3, 2).unwrap();
        let hlen = u16::from_le_bytes([out[8], out[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let header = std::str::from_utf8(&out[10..10 + hlen]).unwrap();
        assert!(header.contains("'shape': (2, 3)"));
        assert_eq!(out.len(), 10 + hlen + 24);
        assert_eq!(&out[10 + hlen..10 + hlen + 4], &1f32.to_le_bytes());
    }

    #[test]
    fn pfm_is_bottom_up() {
        let out = encode_output(&OutputKind::Pfm, &[1.0, 2.0, 3.0, 4.0], 2, 2).unwrap();
        let header = b"Pf\n2 2\n-1.0\n";
        assert_eq!(&out[..header.len()], header);
        assert_eq!(&out[header.len()..header.len() + 4], &3f32.to_le_bytes());
    }

    #[test]
    fn png_is_kitti_16_bit() {
        let out = encode_output(&OutputKind::Png, &[1.5, 0.0, -2.0, 300.0], 2, 2).unwrap();
        let img = image::load_from_memory(&out).unwrap().to_luma16();
        assert_eq!(img.as_raw(), &vec![384, 0, 0, 65535]);
    }

    #[test]
    fn unknown_output_extension_is_an_error() {
        assert!(output_kind(Path::new("x.tiff")).is_err());
        assert!(output_kind(Path::new("x.PFM")).is_ok());
    }

    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = 0xffff_ffffu32;
        for &b in bytes {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xedb8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let crc = crc32(&out[start..]);
        out.extend_from_slice(&crc.to_be_bytes());
    }

    /// A PNG of a few bytes that declares a `width x height` grey image.
    fn bomb(width: u32, height: u32) -> Vec<u8> {
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&width.to_be_bytes());
        ihdr.extend_from_slice(&height.to_be_bytes());
        ihdr.extend_from_slice(&[8, 0, 0, 0, 0]); // 8-bit grey, deflate, no filter, no interlace
        chunk(&mut png, b"IHDR", &ihdr);
        chunk(
            &mut png,
            b"IDAT",
            &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
        );
        chunk(&mut png, b"IEND", &[]);
        png
    }

    #[test]
    fn a_decompression_bomb_is_refused_from_its_declared_size() {
        let dir = std::env::temp_dir().join(format!("scvd-bomb-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        for (w, h) in [(20_000, 20_000), (MAX_IMAGE_SIDE_PX + 1, 16), (16, 100_000)] {
            let path = dir.join(format!("bomb-{w}x{h}.png"));
            std::fs::write(&path, bomb(w, h)).expect("write");
            // A limits error: the image crate checks the declared dimensions against them
            // before it allocates for the pixels.
            let err = load_image(&path, "left").err().expect("refused");
            let text = format!("{err:#}");
            assert!(text.contains("too large to decode"), "{w}x{h}: {text}");
            assert!(text.contains("left image"), "{text}");
        }
        // Within the limits the same kind of file is an ordinary decode error, not a refusal.
        let path = dir.join("small.png");
        std::fs::write(&path, bomb(64, 64)).expect("write");
        let text = format!("{:#}", load_image(&path, "right").err().expect("bad data"));
        assert!(!text.contains("too large"), "{text}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
