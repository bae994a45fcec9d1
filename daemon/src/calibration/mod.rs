//! Stereo calibrations: read from the files people have, checked, and turned into the
//! rectification maps and the reprojection of a stream (docs/calibration.md).
//!
//! Two formats:
//! - OpenCV `FileStorage`, YAML or XML, one file: `M1 D1 M2 D2` (camera matrices and distortion),
//!   `R1 R2 P1 P2` (the rectification of `stereoRectify`), optionally `R T Q`, `image_width` /
//!   `image_height` (or `image_size: [w, h]`) and `distortion_model`. A file of
//!   `stereoCalibrate` alone (`M1 D1 M2 D2 R T` and the image size) is rectified here as
//!   `cv2.stereoRectify` does with its defaults ([`stereo_rectify`]).
//! - A pair of ROS camera_info YAML files (left, right) as `camera_calibration` writes them.
//!
//! A calibration that cannot describe a row-aligned rig with a positive baseline is refused
//! with an error naming the file and the field: the daemon never computes depth from it.

mod files;
pub mod stereo_rectify;

use std::path::{Path, PathBuf};

use files::{Node, Nodes};
use scv_kernels::rectify::{CameraModel, Distortion, Mat3, RectifyError, RectifyMap};
use scv_kernels::reproject::{ReprojectError, Reprojection};

/// Largest calibration file read, bytes.
pub const MAX_CALIBRATION_FILE_BYTES: u64 = 1 << 20;

/// Why a calibration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("cannot read the calibration file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("the calibration file {path} is {bytes} bytes; a calibration is at most {max}")]
    TooLarge { path: PathBuf, bytes: u64, max: u64 },
    #[error("the calibration file {path} is not valid {format}: {reason}")]
    Syntax {
        path: PathBuf,
        format: &'static str,
        reason: String,
    },
    #[error("the calibration file {path} has no {field}{hint}")]
    Missing {
        path: PathBuf,
        field: String,
        hint: &'static str,
    },
    #[error("{field} in the calibration file {path} is invalid: {reason}")]
    Field {
        path: PathBuf,
        field: String,
        reason: String,
    },
    #[error(
        "the calibration {path} is for {calibrated_width}x{calibrated_height} images, but the \
         frames are {width}x{height}"
    )]
    ImageSize {
        path: PathBuf,
        calibrated_width: usize,
        calibrated_height: usize,
        width: usize,
        height: usize,
    },
    #[error("the calibration {path} cannot rectify: {source}")]
    Rectify { path: PathBuf, source: RectifyError },
    #[error("the calibration {path} cannot reproject: {source}")]
    Reproject {
        path: PathBuf,
        source: ReprojectError,
    },
}

/// One camera of a rig: its intrinsics and lens, and its rectification.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraCalibration {
    pub camera: CameraModel,
    /// The rotation into the rectified frame (R1 / R2, ROS's rectification_matrix).
    pub rectification: Mat3,
    /// The rectified camera's projection (P1 / P2, ROS's projection_matrix), 3x4.
    pub projection: [[f64; 4]; 3],
}

/// The rectified rig: what depth and the answer headers need.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rig {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    /// The right rectified camera's principal point x; `cx_px − right_cx_px` is the disparity
    /// of a point at infinity.
    pub right_cx_px: f64,
    /// Distance between the rectified cameras' centres, in the unit of the calibration's
    /// translation (metres for ROS camera_info).
    pub baseline_m: f64,
}

/// A checked stereo calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoCalibration {
    /// The file(s) it was read from, for messages.
    pub path: PathBuf,
    /// The image size it is for, where the file says (OpenCV files may not).
    pub image_size: Option<(usize, usize)>,
    pub left: CameraCalibration,
    pub right: CameraCalibration,
}

fn read_text(path: &Path) -> Result<String, CalibrationError> {
    let read = |source| CalibrationError::Read {
        path: path.to_owned(),
        source,
    };
    let bytes = std::fs::metadata(path).map_err(read)?.len();
    if bytes > MAX_CALIBRATION_FILE_BYTES {
        return Err(CalibrationError::TooLarge {
            path: path.to_owned(),
            bytes,
            max: MAX_CALIBRATION_FILE_BYTES,
        });
    }
    let raw = std::fs::read(path).map_err(read)?;
    String::from_utf8(raw).map_err(|e| CalibrationError::Syntax {
        path: path.to_owned(),
        format: "UTF-8 text",
        reason: e.to_string(),
    })
}

/// Reads fields of one parsed file, naming the file in every error.
struct Fields<'a> {
    path: &'a Path,
    nodes: Nodes,
}

impl Fields<'_> {
    fn invalid(&self, field: &str, reason: impl Into<String>) -> CalibrationError {
        CalibrationError::Field {
            path: self.path.to_owned(),
            field: field.to_owned(),
            reason: reason.into(),
        }
    }

    fn first<'k>(&self, names: &[&'k str]) -> Option<(&'k str, &Node)> {
        names
            .iter()
            .find_map(|&n| self.nodes.get(n).map(|node| (n, node)))
    }

    fn missing(&self, names: &[&str], hint: &'static str) -> CalibrationError {
        CalibrationError::Missing {
            path: self.path.to_owned(),
            field: names.join(" (or ") + &")".repeat(names.len() - 1),
            hint,
        }
    }

    /// A `rows x cols` matrix under one of `names`, every entry finite.
    fn matrix(
        &self,
        names: &[&str],
        rows: usize,
        cols: usize,
        hint: &'static str,
    ) -> Result<Vec<f64>, CalibrationError> {
        let (name, node) = self.first(names).ok_or_else(|| self.missing(names, hint))?;
        self.matrix_node(name, node, rows, cols)
    }

    fn matrix_node(
        &self,
        name: &str,
        node: &Node,
        rows: usize,
        cols: usize,
    ) -> Result<Vec<f64>, CalibrationError> {
        let Node::Matrix {
            rows: r,
            cols: c,
            data,
        } = node
        else {
            return Err(self.invalid(
                name,
                format!("expected a {rows}x{cols} matrix, found {}", node.describe()),
            ));
        };
        if (*r, *c) != (rows, cols) && !(rows == 1 || cols == 1) || *r * *c != rows * cols {
            return Err(self.invalid(
                name,
                format!("expected a {rows}x{cols} matrix, found {r}x{c}"),
            ));
        }
        if data.len() != r * c {
            return Err(self.invalid(
                name,
                format!(
                    "declares {r}x{c} = {} values but holds {}",
                    r * c,
                    data.len()
                ),
            ));
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(self.invalid(name, format!("value {i} is {}, not finite", data[i])));
        }
        Ok(data.clone())
    }

    /// A vector of any length under `name` (a 1xN or Nx1 matrix, or a plain sequence).
    fn vector(&self, name: &str) -> Result<Option<Vec<f64>>, CalibrationError> {
        let Some(node) = self.nodes.get(name) else {
            return Ok(None);
        };
        let data = match node {
            Node::Matrix { rows, cols, data } if *rows <= 1 || *cols <= 1 => {
                if data.len() != rows * cols {
                    return Err(self.invalid(
                        name,
                        format!(
                            "declares {rows}x{cols} = {} values but holds {}",
                            rows * cols,
                            data.len()
                        ),
                    ));
                }
                data.clone()
            }
            Node::Numbers(v) => v.clone(),
            other => {
                return Err(self.invalid(
                    name,
                    format!("expected a vector, found {}", other.describe()),
                ));
            }
        };
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(self.invalid(name, format!("value {i} is {}, not finite", data[i])));
        }
        Ok(Some(data))
    }

    fn text(&self, name: &str) -> Result<Option<String>, CalibrationError> {
        match self.nodes.get(name) {
            None => Ok(None),
            Some(Node::Text(t)) => Ok(Some(t.clone())),
            Some(other) => {
                Err(self.invalid(name, format!("expected text, found {}", other.describe())))
            }
        }
    }

    fn size_value(&self, name: &str, v: f64) -> Result<usize, CalibrationError> {
        if v.fract() == 0.0 && (2.0..=scv_kernels::rectify::MAX_RECTIFY_SIDE_PX as f64).contains(&v)
        {
            Ok(v as usize)
        } else {
            Err(self.invalid(
                name,
                format!(
                    "{v} is not a whole number of pixels from 2 to {}",
                    scv_kernels::rectify::MAX_RECTIFY_SIDE_PX
                ),
            ))
        }
    }

    /// The image size, from `image_width` + `image_height` or a two-value `image_size` /
    /// `imageSize`.
    fn image_size(&self, required: bool) -> Result<Option<(usize, usize)>, CalibrationError> {
        let number = |name: &str| match self.nodes.get(name) {
            None => Ok(None),
            Some(Node::Number(v)) => self.size_value(name, *v).map(Some),
            Some(other) => Err(self.invalid(
                name,
                format!("expected a number, found {}", other.describe()),
            )),
        };
        match (number("image_width")?, number("image_height")?) {
            (Some(w), Some(h)) => return Ok(Some((w, h))),
            (Some(_), None) => return Err(self.missing(&["image_height"], "")),
            (None, Some(_)) => return Err(self.missing(&["image_width"], "")),
            (None, None) => {}
        }
        for name in ["image_size", "imageSize"] {
            if let Some(v) = self.vector(name)? {
                if v.len() != 2 {
                    return Err(self.invalid(
                        name,
                        format!("holds {} values, not [width, height]", v.len()),
                    ));
                }
                return Ok(Some((
                    self.size_value(name, v[0])?,
                    self.size_value(name, v[1])?,
                )));
            }
        }
        if required {
            Err(self.missing(&["image_width"], ""))
        } else {
            Ok(None)
        }
    }

    /// A camera matrix: fx, fy positive, no skew, last row (0, 0, 1).
    fn camera_matrix(
        &self,
        names: &[&str],
        hint: &'static str,
    ) -> Result<[f64; 4], CalibrationError> {
        let k = self.matrix(names, 3, 3, hint)?;
        let name = self.first(names).map_or(names[0], |(n, _)| n);
        let (fx, fy) = (k[0], k[4]);
        if fx <= 0.0 || fy <= 0.0 {
            return Err(self.invalid(
                name,
                format!("the focal lengths are fx = {fx}, fy = {fy}; both must be positive"),
            ));
        }
        if k[1] != 0.0 {
            return Err(self.invalid(
                name,
                format!(
                    "the skew K[0][1] is {}; only cameras without skew are modelled",
                    k[1]
                ),
            ));
        }
        if k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || (k[8] - 1.0).abs() > 1e-12 {
            return Err(self.invalid(
                name,
                format!(
                    "is not a camera matrix: K[1][0], K[2][0], K[2][1] must be 0 and K[2][2] 1, \
                     found {}, {}, {}, {}",
                    k[3], k[6], k[7], k[8]
                ),
            ));
        }
        Ok([fx, fy, k[2], k[5]])
    }

    /// The distortion under `name` for `model` (None: radial-tangential, by its length).
    fn distortion(
        &self,
        name: &str,
        model: Option<&str>,
        model_field: &str,
    ) -> Result<Distortion, CalibrationError> {
        let d = self.vector(name)?.unwrap_or_default();
        let model = model.unwrap_or(match d.len() {
            4 | 5 => "plumb_bob",
            _ => "rational_polynomial",
        });
        if d.iter().all(|&v| v == 0.0) {
            return Ok(Distortion::None);
        }
        match model {
            "plumb_bob" | "rational_polynomial" => {
                // OpenCV's order: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]; the thin
                // prism and tilt terms are not modelled and must be 0.
                if !matches!(d.len(), 4 | 5 | 8 | 12 | 14) {
                    return Err(self.invalid(
                        name,
                        format!(
                            "holds {} coefficients; OpenCV's model has 4, 5, 8, 12 or 14",
                            d.len()
                        ),
                    ));
                }
                if let Some(i) = d.iter().skip(8).position(|&v| v != 0.0) {
                    return Err(self.invalid(
                        name,
                        format!(
                            "coefficient {} (a thin-prism or tilt term) is {}; only k1-k6, p1 and p2 are modelled",
                            i + 8,
                            d[i + 8]
                        ),
                    ));
                }
                let mut k = [0.0; 8];
                for (dst, src) in k.iter_mut().zip(&d) {
                    *dst = *src;
                }
                Ok(Distortion::RadialTangential(k))
            }
            "equidistant" | "fisheye" => {
                if d.len() != 4 {
                    return Err(self.invalid(
                        name,
                        format!(
                            "holds {} coefficients; the equidistant model has 4 (k1-k4)",
                            d.len()
                        ),
                    ));
                }
                Ok(Distortion::Equidistant([d[0], d[1], d[2], d[3]]))
            }
            other => Err(self.invalid(
                model_field,
                format!(
                    "{other:?} is not a distortion model scvd knows: plumb_bob, \
                     rational_polynomial or equidistant"
                ),
            )),
        }
    }

    fn rotation(&self, names: &[&str], hint: &'static str) -> Result<Mat3, CalibrationError> {
        let r = self.matrix(names, 3, 3, hint)?;
        let name = self.first(names).map_or(names[0], |(n, _)| n);
        let m = [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]];
        // Orthonormal with determinant +1, to the precision files are written with.
        let mut worst = 0.0f64;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| m[k][i] * m[k][j]).sum();
                worst = worst.max((dot - if i == j { 1.0 } else { 0.0 }).abs());
            }
        }
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        if worst > 1e-4 || det < 0.0 {
            return Err(self.invalid(
                name,
                format!("is not a rotation (|RᵀR − I| reaches {worst:.2e}, det {det:.6})"),
            ));
        }
        Ok(m)
    }

    fn projection(
        &self,
        names: &[&str],
        hint: &'static str,
    ) -> Result<[[f64; 4]; 3], CalibrationError> {
        let p = self.matrix(names, 3, 4, hint)?;
        let name = self.first(names).map_or(names[0], |(n, _)| n);
        let m = [
            [p[0], p[1], p[2], p[3]],
            [p[4], p[5], p[6], p[7]],
            [p[8], p[9], p[10], p[11]],
        ];
        if m[0][0] <= 0.0 || m[1][1] <= 0.0 {
            return Err(self.invalid(
                name,
                format!(
                    "the focal lengths are {} and {}; both must be positive",
                    m[0][0], m[1][1]
                ),
            ));
        }
        if m[0][1] != 0.0 || m[1][0] != 0.0 || m[2] != [0.0, 0.0, 1.0, 0.0] {
            return Err(self.invalid(
                name,
                "is not a rectified projection [f 0 cx Tx; 0 f cy Ty; 0 0 1 0]",
            ));
        }
        Ok(m)
    }
}

/// The left 3x3 of a projection.
fn projection_3x3(p: &[[f64; 4]; 3]) -> Mat3 {
    [
        [p[0][0], p[0][1], p[0][2]],
        [p[1][0], p[1][1], p[1][2]],
        [p[2][0], p[2][1], p[2][2]],
    ]
}

fn parse_file(path: &Path) -> Result<Fields<'_>, CalibrationError> {
    let text = read_text(path)?;
    let xml = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("xml"))
        || text.trim_start().starts_with("<?xml")
        || text.trim_start().starts_with("<opencv_storage");
    let nodes = if xml {
        files::parse_xml(&text).map_err(|reason| CalibrationError::Syntax {
            path: path.to_owned(),
            format: "OpenCV FileStorage XML",
            reason,
        })?
    } else {
        files::parse_yaml(&text).map_err(|reason| CalibrationError::Syntax {
            path: path.to_owned(),
            format: "YAML",
            reason,
        })?
    };
    Ok(Fields { path, nodes })
}

const NO_RECTIFICATION: &str = ": a file with any of R1 R2 P1 P2 (cv2.stereoRectify's rectification) \
                                 needs all four";
const NO_EXTRINSICS: &str = ": without R1 R2 P1 P2 the file needs the extrinsics R and T of \
                              cv2.stereoCalibrate (and the image size) to be rectified";

impl StereoCalibration {
    /// An OpenCV `FileStorage` calibration (YAML or XML).
    pub fn load_opencv(path: &Path) -> Result<Self, CalibrationError> {
        let f = parse_file(path)?;
        let model = f.text("distortion_model")?;
        let camera = |k: &[&str], d: &str| -> Result<CameraModel, CalibrationError> {
            let [fx, fy, cx, cy] = f.camera_matrix(k, "")?;
            Ok(CameraModel {
                fx_px: fx,
                fy_px: fy,
                cx_px: cx,
                cy_px: cy,
                distortion: f.distortion(d, model.as_deref(), "distortion_model")?,
            })
        };
        let (left_camera, right_camera) =
            (camera(&["M1", "K1"], "D1")?, camera(&["M2", "K2"], "D2")?);
        let has_rectification = ["R1", "R2", "P1", "P2"]
            .iter()
            .any(|k| f.nodes.contains_key(*k));
        let (left, right, image_size) = if has_rectification {
            let left = CameraCalibration {
                camera: left_camera,
                rectification: f.rotation(&["R1"], NO_RECTIFICATION)?,
                projection: f.projection(&["P1"], NO_RECTIFICATION)?,
            };
            let right = CameraCalibration {
                camera: right_camera,
                rectification: f.rotation(&["R2"], NO_RECTIFICATION)?,
                projection: f.projection(&["P2"], NO_RECTIFICATION)?,
            };
            (left, right, f.image_size(false)?)
        } else {
            // A stereoCalibrate file: rectified here, as cv2.stereoRectify would.
            let r = f.rotation(&["R"], NO_EXTRINSICS)?;
            let t = f
                .vector("T")?
                .ok_or_else(|| f.missing(&["T"], NO_EXTRINSICS))?;
            let t: [f64; 3] = t
                .as_slice()
                .try_into()
                .map_err(|_| f.invalid("T", format!("holds {} values, not 3", t.len())))?;
            let size = f
                .image_size(true)?
                .ok_or_else(|| f.missing(&["image_width"], ""))?;
            let rect = stereo_rectify::stereo_rectify(&left_camera, &right_camera, &r, t, size)
                .map_err(|e| f.invalid("R and T", e.to_string()))?;
            let left = CameraCalibration {
                camera: left_camera,
                rectification: rect.r1,
                projection: rect.p1,
            };
            let right = CameraCalibration {
                camera: right_camera,
                rectification: rect.r2,
                projection: rect.p2,
            };
            (left, right, Some(size))
        };
        let calibration = Self {
            path: path.to_owned(),
            image_size,
            left,
            right,
        }
        .checked(&f)?;
        // The optional stereo extrinsics and Q must agree with the rectification.
        let rig = calibration.rig();
        if let Some(t) = f.vector("T")? {
            if t.len() != 3 {
                return Err(f.invalid("T", format!("holds {} values, not 3", t.len())));
            }
            let norm = t.iter().map(|v| v * v).sum::<f64>().sqrt();
            if norm == 0.0 {
                return Err(f.invalid("T", "is zero: a baseline of 0 cannot give depth"));
            }
            if (norm - rig.baseline_m).abs() > 1e-3 * norm {
                return Err(f.invalid(
                    "T",
                    format!(
                        "has length {norm}, but P2 gives a baseline of {}: T and P2 are of different calibrations",
                        rig.baseline_m
                    ),
                ));
            }
        }
        if f.nodes.contains_key("Q") {
            let q = f.matrix(&["Q"], 4, 4, "")?;
            let ours = calibration.reprojection()?.q();
            // Q's sign convention varies with OpenCV versions only in Q[3][3] of a zero value;
            // compare entry by entry relative to the matrix's scale.
            let scale = ours.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
            for (i, (&a, &b)) in q.iter().zip(ours.iter().flatten()).enumerate() {
                if (a - b).abs() > 1e-6 * scale.max(1.0) + 1e-6 * b.abs().max(a.abs()) {
                    return Err(f.invalid(
                        "Q",
                        format!(
                            "Q[{}][{}] is {a}, but P1 and P2 give {b}: Q is of another rectification",
                            i / 4,
                            i % 4
                        ),
                    ));
                }
            }
        }
        Ok(calibration)
    }

    /// A pair of ROS camera_info YAML files.
    pub fn load_ros(left_path: &Path, right_path: &Path) -> Result<Self, CalibrationError> {
        let camera =
            |f: &Fields<'_>| -> Result<(CameraCalibration, (usize, usize)), CalibrationError> {
                let [fx, fy, cx, cy] = f.camera_matrix(&["camera_matrix"], "")?;
                let model = f.text("distortion_model")?;
                let rectification = if f.nodes.contains_key("rectification_matrix") {
                    f.rotation(&["rectification_matrix"], "")?
                } else {
                    return Err(f.missing(&["rectification_matrix"], ""));
                };
                Ok((
                    CameraCalibration {
                        camera: CameraModel {
                            fx_px: fx,
                            fy_px: fy,
                            cx_px: cx,
                            cy_px: cy,
                            distortion: f.distortion(
                                "distortion_coefficients",
                                model.as_deref(),
                                "distortion_model",
                            )?,
                        },
                        rectification,
                        projection: f.projection(&["projection_matrix"], "")?,
                    },
                    f.image_size(true)?.unwrap_or((0, 0)),
                ))
            };
        let lf = parse_file(left_path)?;
        let rf = parse_file(right_path)?;
        let (left, left_size) = camera(&lf)?;
        let (right, right_size) = camera(&rf)?;
        if left_size != right_size {
            return Err(rf.invalid(
                "image_width",
                format!(
                    "the right camera is {}x{} but the left ({}) is {}x{}",
                    right_size.0,
                    right_size.1,
                    left_path.display(),
                    left_size.0,
                    left_size.1
                ),
            ));
        }
        if left.projection[0][3] != 0.0 {
            return Err(lf.invalid(
                "projection_matrix",
                format!(
                    "P[0][3] is {}; the left camera's Tx must be 0 (is this the right camera's file?)",
                    left.projection[0][3]
                ),
            ));
        }
        Self {
            path: PathBuf::from(format!(
                "{} + {}",
                left_path.display(),
                right_path.display()
            )),
            image_size: Some(left_size),
            left,
            right,
        }
        .checked(&rf)
    }

    /// The rig-level checks: both projections share rows, the right camera lies to the right.
    fn checked(self, right_file: &Fields<'_>) -> Result<Self, CalibrationError> {
        let (p1, p2) = (&self.left.projection, &self.right.projection);
        let field = right_file
            .first(&["P2", "projection_matrix"])
            .map_or("P2", |(n, _)| n);
        if (p1[1][1] - p2[1][1]).abs() > 1e-6 * p1[1][1] || (p1[1][2] - p2[1][2]).abs() > 1e-3 {
            return Err(right_file.invalid(
                field,
                format!(
                    "the rectified cameras do not share rows (fy {} vs {}, cy {} vs {}): the \
                     pair is not row-aligned",
                    p1[1][1], p2[1][1], p1[1][2], p2[1][2]
                ),
            ));
        }
        if p2[1][3] != 0.0 || p1[1][3] != 0.0 {
            return Err(right_file.invalid(
                field,
                "has a vertical translation Ty: only horizontal rigs (left and right) are served",
            ));
        }
        let baseline = -p2[0][3] / p2[0][0];
        if baseline.is_nan() || baseline <= 0.0 {
            return Err(right_file.invalid(
                field,
                if baseline == 0.0 {
                    "has Tx = 0: a baseline of 0 cannot give depth".to_owned()
                } else {
                    format!(
                        "has Tx = {} > 0: the right camera lies left of the left one (are the \
                         cameras swapped?)",
                        p2[0][3]
                    )
                },
            ));
        }
        Ok(self)
    }

    /// The rectified rig.
    pub fn rig(&self) -> Rig {
        let (p1, p2) = (&self.left.projection, &self.right.projection);
        Rig {
            fx_px: p1[0][0],
            fy_px: p1[1][1],
            cx_px: p1[0][2],
            cy_px: p1[1][2],
            right_cx_px: p2[0][2],
            baseline_m: -p2[0][3] / p2[0][0],
        }
    }

    /// The reprojection matrix Q of the rectified rig.
    pub fn reprojection(&self) -> Result<Reprojection, CalibrationError> {
        let r = self.rig();
        Reprojection::from_rig(r.fx_px, r.cx_px, r.cy_px, r.right_cx_px, r.baseline_m).map_err(
            |source| CalibrationError::Reproject {
                path: self.path.clone(),
                source,
            },
        )
    }

    /// Checks that frames of `width x height` are what the calibration is for.
    pub fn check_size(&self, width: usize, height: usize) -> Result<(), CalibrationError> {
        match self.image_size {
            Some((cw, ch)) if (cw, ch) != (width, height) => Err(CalibrationError::ImageSize {
                path: self.path.clone(),
                calibrated_width: cw,
                calibrated_height: ch,
                width,
                height,
            }),
            _ => Ok(()),
        }
    }

    /// The left and right rectification maps for raw frames of `width x height` (rectified
    /// images of the same size).
    pub fn maps(&self, width: usize, height: usize) -> Result<[RectifyMap; 2], CalibrationError> {
        self.check_size(width, height)?;
        let map = |c: &CameraCalibration| {
            RectifyMap::new(
                &c.camera,
                &c.rectification,
                &projection_3x3(&c.projection),
                (width, height),
                (width, height),
            )
            .map_err(|source| CalibrationError::Rectify {
                path: self.path.clone(),
                source,
            })
        };
        Ok([map(&self.left)?, map(&self.right)?])
    }
}

#[cfg(test)]
mod tests;
