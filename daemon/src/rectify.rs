//! `scvd rectify`: a raw stereo pair undistorted and rectified with a calibration, written as
//! images; and the calibration flags `infer` shares.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use scv_kernels::rectify::{RectifyMap, RemapPlan, RemapPrecision};
use scv_kernels::{ImageRef, Isa, PixelFormat};

use crate::calibration::StereoCalibration;

/// Where a stereo calibration comes from.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrationArgs {
    /// Stereo calibration: an OpenCV FileStorage file (.yml, .yaml or .xml with M1 D1 M2 D2 R1
    /// R2 P1 P2), or the left camera's ROS camera_info YAML together with
    /// --calibration-right (docs/calibration.md).
    #[arg(long, value_name = "FILE")]
    pub calibration: Option<PathBuf>,
    /// The right camera's ROS camera_info YAML (with --calibration as the left's).
    #[arg(long, value_name = "FILE", requires = "calibration")]
    pub calibration_right: Option<PathBuf>,
}

impl CalibrationArgs {
    /// The calibration the flags name, read and checked; `None` without --calibration.
    pub fn load(&self) -> anyhow::Result<Option<StereoCalibration>> {
        let Some(path) = &self.calibration else {
            return Ok(None);
        };
        let calibration = match &self.calibration_right {
            Some(right) => StereoCalibration::load_ros(path, right)?,
            None => StereoCalibration::load_opencv(path)?,
        };
        Ok(Some(calibration))
    }
}

/// Arguments of `scvd rectify`.
#[derive(Debug, clap::Args)]
pub struct RectifyArgs {
    #[command(flatten)]
    pub calibration: CalibrationArgs,
    /// The raw left image (PNG or JPEG).
    #[arg(long, value_name = "FILE")]
    pub left: PathBuf,
    /// The raw right image, same size as the left.
    #[arg(long, value_name = "FILE")]
    pub right: PathBuf,
    /// Where to write the rectified left image (PNG).
    #[arg(long, value_name = "FILE")]
    pub left_out: PathBuf,
    /// Where to write the rectified right image (PNG).
    #[arg(long, value_name = "FILE")]
    pub right_out: PathBuf,
    /// Instruction set: scalar | avx2 | avx512 (default: `$SCV_ISA`, else the best available).
    #[arg(long)]
    pub isa: Option<Isa>,
    /// `fine`: within 1 grey level of a float bilinear remap; `opencv-fixed-point`: bit-exact
    /// with OpenCV's `remap` of CV_16SC2 maps (ROS image_geometry's rectification).
    #[arg(long, value_enum, default_value_t = PrecisionArg::Fine)]
    pub remap_precision: PrecisionArg,
}

/// `--remap-precision` ([`RemapPrecision`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PrecisionArg {
    Fine,
    OpencvFixedPoint,
}

impl From<PrecisionArg> for RemapPrecision {
    fn from(p: PrecisionArg) -> Self {
        match p {
            PrecisionArg::Fine => RemapPrecision::Fine,
            PrecisionArg::OpencvFixedPoint => RemapPrecision::OpenCvFixedPoint,
        }
    }
}

/// The two rectifiers of a calibration for raw frames of one size and layout.
pub struct Rectifier {
    plans: [RemapPlan; 2],
    isa: Isa,
    valid_window: (u32, u32, u32, u32),
}

/// The valid window of a rectified pair: a rectangle `(x, y, width, height)` of rectified
/// pixels whose sources lie inside both raw images (ROS's `valid_window`). Starts from the
/// bounding box of the valid pixels and drops, while any border line holds an invalid pixel,
/// the border line with the most of them; `(0, 0, 0, 0)` where no pixel is valid.
pub fn valid_window(maps: &[RectifyMap; 2]) -> (u32, u32, u32, u32) {
    let (w, h) = maps[0].size();
    let valid: Vec<bool> = (0..w * h)
        .map(|i| {
            maps.iter().all(|m| {
                let (sw, sh) = m.source_size();
                let (x, y) = (m.map_x()[i], m.map_y()[i]);
                x >= 0.0 && y >= 0.0 && x <= (sw - 1) as f32 && y <= (sh - 1) as f32
            })
        })
        .collect();
    let (mut x0, mut y0, mut x1, mut y1) = (w, h, 0, 0);
    for (i, _) in valid.iter().enumerate().filter(|(_, v)| **v) {
        let (u, v) = (i % w, i / w);
        (x0, y0, x1, y1) = (x0.min(u), y0.min(v), x1.max(u + 1), y1.max(v + 1));
    }
    while x0 < x1 && y0 < y1 {
        let bad_row = |v: usize| (x0..x1).filter(|&u| !valid[v * w + u]).count();
        let bad_col = |u: usize| (y0..y1).filter(|&v| !valid[v * w + u]).count();
        let sides = [bad_row(y0), bad_row(y1 - 1), bad_col(x0), bad_col(x1 - 1)];
        let (worst, &count) = sides
            .iter()
            .enumerate()
            .max_by_key(|(_, c)| **c)
            .unwrap_or((0, &0));
        if count == 0 {
            break;
        }
        match worst {
            0 => y0 += 1,
            1 => y1 -= 1,
            2 => x0 += 1,
            _ => x1 -= 1,
        }
    }
    if x0 >= x1 || y0 >= y1 {
        return (0, 0, 0, 0);
    }
    (x0 as u32, y0 as u32, (x1 - x0) as u32, (y1 - y0) as u32)
}

impl Rectifier {
    /// The rectifiers of `calibration` for `width x height` frames of `format` with rows
    /// `row_stride_bytes` apart, in [`RemapPrecision::Fine`].
    pub fn new(
        calibration: &StereoCalibration,
        width: usize,
        height: usize,
        format: PixelFormat,
        row_stride_bytes: usize,
        isa: Isa,
    ) -> anyhow::Result<Self> {
        Self::with_precision(
            calibration,
            width,
            height,
            format,
            row_stride_bytes,
            isa,
            RemapPrecision::Fine,
        )
    }

    /// [`Self::new`] in `precision`.
    pub fn with_precision(
        calibration: &StereoCalibration,
        width: usize,
        height: usize,
        format: PixelFormat,
        row_stride_bytes: usize,
        isa: Isa,
        precision: RemapPrecision,
    ) -> anyhow::Result<Self> {
        let [l, r] = calibration.maps(width, height)?;
        let plan = |m| {
            RemapPlan::with_precision(m, format, row_stride_bytes, precision).with_context(|| {
                format!(
                    "cannot plan the rectification of {}",
                    calibration.path.display()
                )
            })
        };
        let maps = [l, r];
        Ok(Self {
            plans: [plan(&maps[0])?, plan(&maps[1])?],
            isa,
            valid_window: valid_window(&maps),
        })
    }

    /// The valid window of the rectified pair ([`valid_window`]).
    pub fn valid_window(&self) -> (u32, u32, u32, u32) {
        self.valid_window
    }

    /// Rectifies `left` and `right` into the two tightly packed outputs.
    pub fn run(
        &self,
        left: &ImageRef<'_>,
        right: &ImageRef<'_>,
        left_out: &mut [u8],
        right_out: &mut [u8],
    ) -> anyhow::Result<()> {
        self.plans[0]
            .remap(self.isa, left, left_out)
            .context("cannot rectify the left image")?;
        self.plans[1]
            .remap(self.isa, right, right_out)
            .context("cannot rectify the right image")?;
        Ok(())
    }
}

fn save_rgb(path: &Path, rgb: Vec<u8>, width: usize, height: usize) -> anyhow::Result<()> {
    let img = image::RgbImage::from_raw(width as u32, height as u32, rgb)
        .context("rectified image buffer size")?;
    img.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Runs `scvd rectify`.
pub fn run(args: RectifyArgs) -> anyhow::Result<()> {
    let calibration = args
        .calibration
        .load()?
        .context("scvd rectify needs --calibration")?;
    let (left, right) = crate::pair::load_pair(&args.left, &args.right)?;
    let (w, h) = (left.width, left.height);
    let isa = match args.isa {
        Some(isa) => isa,
        None => Isa::from_env_or_best()?,
    };
    let started = Instant::now();
    let rectifier = Rectifier::with_precision(
        &calibration,
        w,
        h,
        PixelFormat::Rgb8,
        3 * w,
        isa,
        args.remap_precision.into(),
    )?;
    let planned = started.elapsed();
    let li = ImageRef::new(&left.rgb, w, h, 3 * w, PixelFormat::Rgb8)?;
    let ri = ImageRef::new(&right.rgb, w, h, 3 * w, PixelFormat::Rgb8)?;
    let (mut lo, mut ro) = (vec![0u8; 3 * w * h], vec![0u8; 3 * w * h]);
    let started = Instant::now();
    rectifier.run(&li, &ri, &mut lo, &mut ro)?;
    let remapped = started.elapsed();
    save_rgb(&args.left_out, lo, w, h)?;
    save_rgb(&args.right_out, ro, w, h)?;
    let rig = calibration.rig();
    let (vx, vy, vw, vh) = rectifier.valid_window();
    println!(
        "rectified {w}x{h} with {} ({isa}): maps {:.1} ms, remap of both {:.2} ms; rectified \
         f = {:.3} px, c = ({:.3}, {:.3}), right cx = {:.3}, baseline = {:.6}, valid window \
         x {vx} y {vy} {vw}x{vh}",
        calibration.path.display(),
        planned.as_secs_f64() * 1e3,
        remapped.as_secs_f64() * 1e3,
        rig.fx_px,
        rig.cx_px,
        rig.cy_px,
        rig.right_cx_px,
        rig.baseline_m
    );
    Ok(())
}
