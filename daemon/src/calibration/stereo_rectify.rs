//! The rectification of a calibrated stereo rig from its cameras and extrinsics (`M1 D1 M2 D2
//! R T`), as OpenCV's `stereoRectify` computes it with its defaults (`CALIB_ZERO_DISPARITY`,
//! `alpha = -1`, the new image size equal to the calibration's): each camera is turned half of
//! the relative rotation towards the other, then both about the axis that makes the baseline
//! horizontal; the new focal length is the mean of the two cameras' `fy` (for a horizontal rig),
//! and the principal point centres the undistorted image corners, shared by both cameras.

use scv_kernels::rectify::{CameraModel, Distortion, Mat3};

/// `R1 R2 P1 P2` of a rig.
#[derive(Debug, Clone, PartialEq)]
pub struct Rectification {
    pub r1: Mat3,
    pub r2: Mat3,
    pub p1: [[f64; 4]; 3],
    pub p2: [[f64; 4]; 3],
}

/// Why a rig cannot be rectified here.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StereoRectifyError {
    #[error("T is zero: the cameras are at the same place")]
    NoBaseline,
    #[error(
        "the cameras use the equidistant (fisheye) model, whose rectification is \
         cv2.fisheye.stereoRectify's: write its R1 R2 P1 P2 into the file"
    )]
    Fisheye,
    #[error("the image corners of camera {camera} do not undistort to finite points")]
    Corners { camera: usize },
}

fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

fn transpose(a: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| a[j][i]))
}

fn apply(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| (0..3).map(|k| a[i][k] * v[k]).sum())
}

fn norm(v: [f64; 3]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// The rotation of axis-angle vector `w` (Rodrigues' formula).
pub fn rotation_of(w: [f64; 3]) -> Mat3 {
    let theta = norm(w);
    if theta < f64::EPSILON {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let [x, y, z] = w.map(|v| v / theta);
    let (s, c) = theta.sin_cos();
    let c1 = 1.0 - c;
    [
        [c + x * x * c1, x * y * c1 - z * s, x * z * c1 + y * s],
        [y * x * c1 + z * s, c + y * y * c1, y * z * c1 - x * s],
        [z * x * c1 - y * s, z * y * c1 + x * s, c + z * z * c1],
    ]
}

/// The axis-angle vector of rotation `r` (the inverse of [`rotation_of`]), angle in `[0, π]`.
pub fn axis_angle_of(r: &Mat3) -> [f64; 3] {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let cos = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0);
    let theta = cos.acos();
    let v = [r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]];
    let s = norm(v) / 2.0; // sin(theta)
    if s > 1e-5 {
        return v.map(|x| x * theta / (2.0 * s));
    }
    if cos > 0.0 {
        // Near the identity: θ ≈ |v| / 2.
        return v.map(|x| x / 2.0);
    }
    // Near π: the axis from the diagonal of (R + I) / 2 = a aᵀ.
    let mut a: [f64; 3] = std::array::from_fn(|i| ((r[i][i] + 1.0) / 2.0).max(0.0).sqrt());
    // Signs from the off-diagonal terms, relative to the largest component.
    let big = (0..3).max_by(|&i, &j| a[i].total_cmp(&a[j])).unwrap_or(0);
    for i in 0..3 {
        if i != big && r[big][i] + r[i][big] < 0.0 {
            a[i] = -a[i];
        }
    }
    a.map(|x| x * theta)
}

/// OpenCV's iterative undistortion of pixel `(u, v)` of `camera` (five fixed-point iterations,
/// as `cv::undistortPoints` runs without a criterion): the normalised coordinates `(x, y)`.
fn undistort_normalised(camera: &CameraModel, u: f64, v: f64) -> (f64, f64) {
    let x0 = (u - camera.cx_px) / camera.fx_px;
    let y0 = (v - camera.cy_px) / camera.fy_px;
    let Distortion::RadialTangential([k1, k2, p1, p2, k3, k4, k5, k6]) = camera.distortion else {
        return (x0, y0);
    };
    let (mut x, mut y) = (x0, y0);
    for _ in 0..5 {
        let r2 = x * x + y * y;
        let inverse =
            (1.0 + ((k6 * r2 + k5) * r2 + k4) * r2) / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2);
        if inverse < 0.0 {
            return (x0, y0);
        }
        let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        x = (x0 - dx) * inverse;
        y = (y0 - dy) * inverse;
    }
    (x, y)
}

/// The rectification of a horizontal or vertical rig: `r` and `t` take points of the left
/// camera into the right one's frame (`stereoCalibrate`'s `R`, `T`), `image_size` is
/// `(width, height)`.
pub fn stereo_rectify(
    left: &CameraModel,
    right: &CameraModel,
    r: &Mat3,
    t: [f64; 3],
    image_size: (usize, usize),
) -> Result<Rectification, StereoRectifyError> {
    if matches!(left.distortion, Distortion::Equidistant(_))
        || matches!(right.distortion, Distortion::Equidistant(_))
    {
        return Err(StereoRectifyError::Fisheye);
    }
    // Half of the relative rotation, backwards, brings both cameras to the mean orientation.
    let half = rotation_of(axis_angle_of(r).map(|v| -0.5 * v));
    let t_half = apply(&half, t);
    let idx = usize::from(t_half[0].abs() <= t_half[1].abs());
    let c = t_half[idx];
    let nt = norm(t_half);
    if nt == 0.0 || !nt.is_finite() {
        return Err(StereoRectifyError::NoBaseline);
    }
    // The rotation about the axis t × e_idx that takes the baseline onto that axis.
    let mut u = [0.0; 3];
    u[idx] = if c > 0.0 { 1.0 } else { -1.0 };
    let mut w = [
        t_half[1] * u[2] - t_half[2] * u[1],
        t_half[2] * u[0] - t_half[0] * u[2],
        t_half[0] * u[1] - t_half[1] * u[0],
    ];
    let nw = norm(w);
    if nw > 0.0 {
        let angle = (c.abs() / nt).clamp(-1.0, 1.0).acos();
        w = w.map(|v| v * angle / nw);
    }
    let wr = rotation_of(w);
    let r1 = mul(&wr, &transpose(&half));
    let r2 = mul(&wr, &half);
    let t_new = apply(&r2, t);

    let (width, height) = (image_size.0 as f64, image_size.1 as f64);
    let focal = |m: &CameraModel| if idx == 1 { m.fx_px } else { m.fy_px };
    let f_new = (focal(left) + focal(right)) / 2.0;
    // The principal point that centres each camera's undistorted, rotated image corners; the
    // corners and their projections are single precision, as in OpenCV.
    let mut centre = [(0.0f64, 0.0f64); 2];
    for (k, (camera, rk)) in [(left, &r1), (right, &r2)].into_iter().enumerate() {
        let (mut sx, mut sy) = (0.0f64, 0.0f64);
        for (u, v) in [
            (0.0, 0.0),
            (width - 1.0, 0.0),
            (0.0, height - 1.0),
            (width - 1.0, height - 1.0),
        ] {
            let (x, y) = undistort_normalised(camera, u, v);
            let (x, y) = (f64::from(x as f32), f64::from(y as f32));
            let p = apply(rk, [x, y, 1.0]);
            if !(p[2].is_finite() && p[2] != 0.0) {
                return Err(StereoRectifyError::Corners { camera: k + 1 });
            }
            sx += f64::from((f_new * p[0] / p[2]) as f32);
            sy += f64::from((f_new * p[1] / p[2]) as f32);
        }
        centre[k] = (
            (width - 1.0) / 2.0 - sx / 4.0,
            (height - 1.0) / 2.0 - sy / 4.0,
        );
        if !(centre[k].0.is_finite() && centre[k].1.is_finite()) {
            return Err(StereoRectifyError::Corners { camera: k + 1 });
        }
    }
    // CALIB_ZERO_DISPARITY: one principal point for both.
    let cx = (centre[0].0 + centre[1].0) / 2.0;
    let cy = (centre[0].1 + centre[1].1) / 2.0;
    let p1 = [
        [f_new, 0.0, cx, 0.0],
        [0.0, f_new, cy, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ];
    let mut p2 = p1;
    p2[idx][3] = t_new[idx] * f_new;
    Ok(Rectification { r1, r2, p1, p2 })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Mat3, b: &Mat3, tol: f64) -> bool {
        (0..3).all(|i| (0..3).all(|j| (a[i][j] - b[i][j]).abs() <= tol))
    }

    #[test]
    fn rotations_and_axis_angles_invert_each_other() {
        for w in [
            [0.0, 0.0, 0.0],
            [0.01, -0.02, 0.005],
            [0.3, 1.1, -0.4],
            [0.0, 3.0, 0.0],
            [1e-9, 0.0, 2e-9],
        ] {
            let r = rotation_of(w);
            let back = axis_angle_of(&r);
            assert!(close(&rotation_of(back), &r, 1e-9), "{w:?} -> {back:?}");
            assert!(close(
                &mul(&r, &transpose(&r)),
                &rotation_of([0.0; 3]),
                1e-12
            ));
        }
    }

    #[test]
    fn an_ideal_rig_is_rectified_by_the_identity() {
        let camera = CameraModel {
            fx_px: 500.0,
            fy_px: 500.0,
            cx_px: 319.5,
            cy_px: 239.5,
            distortion: Distortion::None,
        };
        let identity = rotation_of([0.0; 3]);
        let rect = stereo_rectify(&camera, &camera, &identity, [-0.1, 0.0, 0.0], (640, 480))
            .expect("rectifies");
        assert!(close(&rect.r1, &identity, 1e-12) && close(&rect.r2, &identity, 1e-12));
        assert!((rect.p1[0][2] - 319.5).abs() < 1e-4 && (rect.p1[1][2] - 239.5).abs() < 1e-4);
        assert!((rect.p2[0][3] - -50.0).abs() < 1e-9, "{:?}", rect.p2);
        // The rectified cameras look the same way: the baseline lies on their x axis.
        let t = apply(&rect.r2, [-0.1, 0.0, 0.0]);
        assert!(t[1].abs() < 1e-12 && t[2].abs() < 1e-12);
    }

    #[test]
    fn a_rotated_rig_ends_with_a_horizontal_baseline_and_shared_rows() {
        let camera = |fy: f64| CameraModel {
            fx_px: 520.0,
            fy_px: fy,
            cx_px: 330.0,
            cy_px: 240.0,
            distortion: Distortion::RadialTangential([
                -0.2, 0.05, 0.001, -0.0005, 0.0, 0.0, 0.0, 0.0,
            ]),
        };
        let r = rotation_of([0.01, -0.03, 0.004]);
        let t = [-0.09, 0.004, 0.002];
        let rect = stereo_rectify(&camera(521.0), &camera(519.0), &r, t, (640, 480)).unwrap();
        // Both rectified frames differ by a pure translation along x.
        let relative = mul(&rect.r2, &mul(&r, &transpose(&rect.r1)));
        assert!(close(&relative, &rotation_of([0.0; 3]), 1e-12));
        let tr = apply(&rect.r2, t);
        assert!(tr[1].abs() < 1e-12 && tr[2].abs() < 1e-12 && tr[0] < 0.0);
        assert_eq!(rect.p1[1], rect.p2[1]);
        assert!((rect.p1[0][0] - 520.0).abs() < 1e-9);
        assert!(matches!(
            stereo_rectify(&camera(520.0), &camera(520.0), &r, [0.0; 3], (640, 480)),
            Err(StereoRectifyError::NoBaseline)
        ));
    }
}
