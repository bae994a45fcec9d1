//! The remap kernels on every ISA against a per-pixel reference written from OpenCV's
//! `remap` (INTER_LINEAR, constant zero border) rules, the map builder against closed forms,
//! and the reprojection loops against `Q · (x, y, d, 1)` in f64.

use scv_kernels::rectify::{CameraModel, Distortion, RectifyMap, RemapPlan, RemapPrecision};
use scv_kernels::reproject::Reprojection;
use scv_kernels::testing::Rng;
use scv_kernels::{ImageRef, Isa, PixelFormat};

mod common;
use common::per_isa;

/// OpenCV's remap of one pixel, from its rules: the position rounded (half to even) to 1/32
/// pixel, saturated to i16, the weights `(32 − fx)(32 − fy)·32` ... summing to 2^15, taps
/// outside the image reading 0, `(Σ + 2^14) >> 15`.
fn reference(src: &ImageRef<'_>, mx: f32, my: f32, c: usize) -> u8 {
    let fixed = |v: f32| -> i32 {
        let s = (v * 32.0).round_ties_even();
        if s.is_nan() {
            0
        } else {
            s.clamp(i32::MIN as f32, i32::MAX as f32) as i32
        }
    };
    let (x, y) = (fixed(mx), fixed(my));
    let (sx, fx) = ((x >> 5).clamp(-32768, 32767), x & 31);
    let (sy, fy) = ((y >> 5).clamp(-32768, 32767), y & 31);
    let bpp = src.format().bytes_per_pixel();
    let tap = |tx: i32, ty: i32| -> i32 {
        if tx < 0 || ty < 0 || tx >= src.width() as i32 || ty >= src.height() as i32 {
            0
        } else {
            i32::from(src.bytes()[ty as usize * src.row_stride_bytes() + tx as usize * bpp + c])
        }
    };
    let sum = tap(sx, sy) * (32 - fx) * (32 - fy) * 32
        + tap(sx + 1, sy) * fx * (32 - fy) * 32
        + tap(sx, sy + 1) * (32 - fx) * fy * 32
        + tap(sx + 1, sy + 1) * fx * fy * 32;
    ((sum + (1 << 14)) >> 15) as u8
}

fn random_image(rng: &mut Rng, w: usize, h: usize, stride: usize) -> Vec<u8> {
    (0..(h - 1) * stride + w * 3)
        .map(|_| (rng.next_u64() & 0xff) as u8)
        .collect()
}

/// Positions of every kind: inside, on every edge, half outside, far outside, exact pixels,
/// halves (ties), NaN and huge values.
fn positions(rng: &mut Rng, n: usize, side: usize) -> Vec<f32> {
    let s = side as f32;
    let special = [
        f32::NAN,
        f32::INFINITY,
        -f32::INFINITY,
        -1e9,
        1e9,
        -1.0,
        -0.5,
        -0.015_625,
        0.0,
        s - 1.0,
        s - 0.5,
        s - 0.984_375,
        s,
        s + 0.5,
        40_000.0,
        -40_000.0,
        3.0 + 1.0 / 64.0,
    ];
    (0..n)
        .map(|i| match i % 7 {
            0 => special[(rng.next_u64() % special.len() as u64) as usize],
            1 => (rng.next_u64() % side as u64) as f32,
            2 => rng.uniform(-3.0, s + 3.0),
            _ => rng.uniform(0.0, s - 1.0),
        })
        .collect()
}

per_isa!(remap_matches_the_reference_on_every_format_and_stride);
fn remap_matches_the_reference_on_every_format_and_stride(isa: Isa) {
    let mut rng = Rng::new(7);
    for (format, (sw, sh), extra_stride, (w, h)) in [
        (PixelFormat::Rgb8, (37, 23), 0, (41, 19)),
        (PixelFormat::Bgr8, (64, 48), 5, (64, 48)),
        (PixelFormat::Gray8, (33, 17), 0, (29, 31)),
        (PixelFormat::Gray8, (50, 40), 3, (50, 40)),
        (PixelFormat::Rgb8, (2, 2), 0, (9, 5)),
    ] {
        let stride = sw * format.bytes_per_pixel() + extra_stride;
        let bytes = random_image(&mut rng, sw, sh, stride);
        let bytes = &bytes[..(sh - 1) * stride + sw * format.bytes_per_pixel()];
        let src = ImageRef::new(bytes, sw, sh, stride, format).unwrap();
        let map = RectifyMap::from_maps(
            (sw, sh),
            (w, h),
            positions(&mut rng, w * h, sw),
            positions(&mut rng, w * h, sh),
        )
        .unwrap();
        let plan =
            RemapPlan::with_precision(&map, format, stride, RemapPrecision::OpenCvFixedPoint)
                .unwrap();
        let bpp = format.bytes_per_pixel();
        let want: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let (mx, my) = (map.map_x()[i], map.map_y()[i]);
                (0..bpp).map(move |c| (mx, my, c))
            })
            .map(|(mx, my, c)| reference(&src, mx, my, c))
            .collect();
        let mut out = vec![0u8; w * h * bpp];
        plan.remap(isa, &src, &mut out).unwrap();
        let bad = out.iter().zip(&want).position(|(a, b)| a != b);
        assert_eq!(
            bad, None,
            "{isa} {format:?} {sw}x{sh} -> {w}x{h}: first difference"
        );
        // Row bands give the same bytes as the whole image.
        let mut band = vec![0u8; 3 * w * bpp];
        plan.remap_rows(
            isa,
            &src,
            1..4.min(h),
            &mut band[..(4.min(h) - 1) * w * bpp],
        )
        .unwrap();
        assert_eq!(
            &band[..(4.min(h) - 1) * w * bpp],
            &out[w * bpp..4.min(h) * w * bpp]
        );
    }
}

/// A floating-point bilinear remap of one pixel (taps outside the image read 0).
fn float_reference(src: &ImageRef<'_>, mx: f32, my: f32, c: usize) -> f64 {
    let (mx, my) = (f64::from(mx), f64::from(my));
    let (x0, y0) = (mx.floor(), my.floor());
    let (fx, fy) = (mx - x0, my - y0);
    let bpp = src.format().bytes_per_pixel();
    let tap = |tx: f64, ty: f64| -> f64 {
        if tx < 0.0 || ty < 0.0 || tx >= src.width() as f64 || ty >= src.height() as f64 {
            0.0
        } else {
            f64::from(src.bytes()[ty as usize * src.row_stride_bytes() + tx as usize * bpp + c])
        }
    };
    (1.0 - fx) * (1.0 - fy) * tap(x0, y0)
        + fx * (1.0 - fy) * tap(x0 + 1.0, y0)
        + (1.0 - fx) * fy * tap(x0, y0 + 1.0)
        + fx * fy * tap(x0 + 1.0, y0 + 1.0)
}

per_isa!(the_fine_remap_is_within_a_grey_level_of_float_bilinear);
fn the_fine_remap_is_within_a_grey_level_of_float_bilinear(isa: Isa) {
    let mut rng = Rng::new(9);
    let (sw, sh, w, h) = (40, 30, 45, 33);
    for format in [PixelFormat::Rgb8, PixelFormat::Gray8] {
        let stride = sw * format.bytes_per_pixel() + 3;
        let bytes = random_image(&mut rng, sw, sh, stride);
        let src = ImageRef::new(&bytes, sw, sh, stride, format).unwrap();
        let xs: Vec<f32> = (0..w * h)
            .map(|_| rng.uniform(-1.5, sw as f32 + 0.5))
            .collect();
        let ys: Vec<f32> = (0..w * h)
            .map(|_| rng.uniform(-1.5, sh as f32 + 0.5))
            .collect();
        let map = RectifyMap::from_maps((sw, sh), (w, h), xs, ys).unwrap();
        let plan = RemapPlan::new(&map, format, stride).unwrap();
        let bpp = format.bytes_per_pixel();
        let mut out = vec![0u8; w * h * bpp];
        plan.remap(isa, &src, &mut out).unwrap();
        let mut worst = 0.0f64;
        for (i, &o) in out.iter().enumerate() {
            let (p, c) = (i / bpp, i % bpp);
            let want = float_reference(&src, map.map_x()[p], map.map_y()[p], c);
            worst = worst.max((f64::from(o) - want).abs());
        }
        // Rounding (0.5) plus 1/2048 px of position and 2^-16 of weight error at a
        // gradient of at most 255 per pixel.
        assert!(
            worst < 0.8,
            "{isa} {format:?}: {worst} grey levels from float bilinear"
        );
    }
}

#[test]
fn remap_refuses_frames_and_outputs_of_another_layout() {
    let map = RectifyMap::from_maps((8, 6), (8, 6), vec![1.0; 48], vec![1.0; 48]).unwrap();
    let plan = RemapPlan::new(&map, PixelFormat::Rgb8, 24).unwrap();
    let bytes = vec![0u8; 200];
    let gray = ImageRef::new(&bytes, 8, 6, 8, PixelFormat::Gray8).unwrap();
    let err = plan.remap(Isa::Scalar, &gray, &mut [0u8; 144]).unwrap_err();
    assert!(err.to_string().contains("Gray8"), "{err}");
    let rgb = ImageRef::new(&bytes, 8, 6, 24, PixelFormat::Rgb8).unwrap();
    let err = plan.remap(Isa::Scalar, &rgb, &mut [0u8; 10]).unwrap_err();
    assert!(err.to_string().contains("holds 10 bytes"), "{err}");
    assert!(RectifyMap::from_maps((1, 6), (8, 6), vec![0.0; 48], vec![0.0; 48]).is_err());
    assert!(RectifyMap::from_maps((8, 6), (8, 6), vec![0.0; 47], vec![0.0; 48]).is_err());
}

fn identity() -> [[f64; 3]; 3] {
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

per_isa!(an_undistorted_camera_with_its_own_projection_maps_each_pixel_to_itself);
fn an_undistorted_camera_with_its_own_projection_maps_each_pixel_to_itself(isa: Isa) {
    let camera = CameraModel {
        fx_px: 500.0,
        fy_px: 480.0,
        cx_px: 31.5,
        cy_px: 20.25,
        distortion: Distortion::None,
    };
    let k = [[500.0, 0.0, 31.5], [0.0, 480.0, 20.25], [0.0, 0.0, 1.0]];
    let map = RectifyMap::new(&camera, &identity(), &k, (64, 40), (64, 40)).unwrap();
    for (i, (&x, &y)) in map.map_x().iter().zip(map.map_y()).enumerate() {
        assert!((x - (i % 64) as f32).abs() < 1e-4 && (y - (i / 64) as f32).abs() < 1e-4);
    }
    assert_eq!(map.valid_window(), Some((0, 0, 64, 40)));
    // With the same camera model on both sides the remap is the identity, bit for bit.
    let mut rng = Rng::new(3);
    let bytes = random_image(&mut rng, 64, 40, 192);
    let src = ImageRef::new(&bytes, 64, 40, 192, PixelFormat::Rgb8).unwrap();
    let plan = RemapPlan::new(&map, PixelFormat::Rgb8, 192).unwrap();
    let mut out = vec![0u8; bytes.len()];
    plan.remap(isa, &src, &mut out).unwrap();
    assert_eq!(out, bytes, "{isa}");
}

#[test]
fn the_map_distorts_with_the_closed_form_of_each_model() {
    let (k1, k2, p1, p2, k3) = (-0.28, 0.07, 0.001, -0.0005, -0.01);
    let rt = Distortion::RadialTangential([k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]);
    let (x, y) = (0.3, -0.2);
    let r2: f64 = x * x + y * y;
    let radial = 1.0 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2;
    let want = (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    );
    let got = rt.apply(x, y);
    assert!((got.0 - want.0).abs() < 1e-12 && (got.1 - want.1).abs() < 1e-12);
    let fe = Distortion::Equidistant([0.1, -0.02, 0.003, -0.0004]);
    let r: f64 = r2.sqrt();
    let t = r.atan();
    let td =
        t * (1.0 + 0.1 * t.powi(2) - 0.02 * t.powi(4) + 0.003 * t.powi(6) - 0.0004 * t.powi(8));
    let got = fe.apply(x, y);
    assert!((got.0 - x * td / r).abs() < 1e-12 && (got.1 - y * td / r).abs() < 1e-12);
    // The map applies the model at the rotated, re-projected ray of each pixel.
    let camera = CameraModel {
        fx_px: 400.0,
        fy_px: 410.0,
        cx_px: 50.0,
        cy_px: 40.0,
        distortion: rt,
    };
    let p = [[380.0, 0.0, 48.0], [0.0, 380.0, 41.0], [0.0, 0.0, 1.0]];
    let a: f64 = 0.05;
    let r = [
        [a.cos(), 0.0, a.sin()],
        [0.0, 1.0, 0.0],
        [-a.sin(), 0.0, a.cos()],
    ];
    let map = RectifyMap::new(&camera, &r, &p, (100, 80), (90, 70)).unwrap();
    for &(u, v) in &[(0usize, 0usize), (89, 0), (45, 35), (10, 69)] {
        let (xn, yn) = ((u as f64 - 48.0) / 380.0, (v as f64 - 41.0) / 380.0);
        // (P R)^-1 (u, v, 1) = R^T (xn, yn, 1).
        let ray = [
            r[0][0] * xn + r[1][0] * yn + r[2][0],
            r[0][1] * xn + r[1][1] * yn + r[2][1],
            r[0][2] * xn + r[1][2] * yn + r[2][2],
        ];
        let (xd, yd) = rt.apply(ray[0] / ray[2], ray[1] / ray[2]);
        let i = v * 90 + u;
        assert!(
            (map.map_x()[i] as f64 - (400.0 * xd + 50.0)).abs() < 1e-3,
            "{u},{v}"
        );
        assert!(
            (map.map_y()[i] as f64 - (410.0 * yd + 40.0)).abs() < 1e-3,
            "{u},{v}"
        );
    }
}

#[test]
fn bad_cameras_and_matrices_are_refused_by_name() {
    let camera = |fx: f64, d: Distortion| CameraModel {
        fx_px: fx,
        fy_px: 100.0,
        cx_px: 5.0,
        cy_px: 5.0,
        distortion: d,
    };
    let k = [[100.0, 0.0, 5.0], [0.0, 100.0, 5.0], [0.0, 0.0, 1.0]];
    let e = RectifyMap::new(
        &camera(0.0, Distortion::None),
        &identity(),
        &k,
        (10, 10),
        (10, 10),
    )
    .unwrap_err();
    assert!(e.to_string().contains("fx = 0"), "{e}");
    let nan = Distortion::RadialTangential([0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let e = RectifyMap::new(&camera(100.0, nan), &identity(), &k, (10, 10), (10, 10)).unwrap_err();
    assert!(e.to_string().contains("coefficient 1"), "{e}");
    let e = RectifyMap::new(
        &camera(100.0, Distortion::None),
        &[[0.0; 3]; 3],
        &k,
        (10, 10),
        (10, 10),
    )
    .unwrap_err();
    assert!(e.to_string().contains("singular"), "{e}");
    let e = RectifyMap::new(
        &camera(100.0, Distortion::None),
        &identity(),
        &k,
        (10, 10),
        (100_000, 10),
    )
    .unwrap_err();
    assert!(e.to_string().contains("100000x10"), "{e}");
}

per_isa!(reprojection_matches_q_in_f64);
fn reprojection_matches_q_in_f64(isa: Isa) {
    let (f, cx, cy, cx_r, b) = (700.0, 612.3, 180.7, 598.1, 0.54);
    let reprojection = Reprojection::from_rig(f, cx, cy, cx_r, b).unwrap();
    let q = reprojection.q();
    let (w, h, first_row) = (37, 9, 100);
    let mut rng = Rng::new(11);
    let mut disparity: Vec<f32> = (0..w * h).map(|_| rng.uniform(-20.0, 200.0)).collect();
    disparity[3] = f32::NAN;
    disparity[4] = f32::INFINITY;
    disparity[5] = (cx - cx_r) as f32; // W = 0: at infinity
    disparity[6] = 0.0;
    let r = reprojection.with_isa(isa);
    let mut depth = vec![0f32; w * h];
    let mut depth_mm = vec![0u16; w * h];
    let mut points = vec![0f32; w * h * 3];
    r.depth(&disparity, w, first_row, &mut depth).unwrap();
    r.depth_u16(&disparity, w, first_row, 1000.0, &mut depth_mm)
        .unwrap();
    r.points(&disparity, w, first_row, &mut points).unwrap();
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    let mut points_rgb = vec![0f32; w * h * 4];
    r.points_rgb(
        &disparity,
        w,
        first_row,
        &rgb,
        PixelFormat::Rgb8,
        &mut points_rgb,
    )
    .unwrap();
    let mut points_bgr = vec![0f32; w * h * 4];
    let bgr: Vec<u8> = rgb.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
    r.points_rgb(
        &disparity,
        w,
        first_row,
        &bgr,
        PixelFormat::Bgr8,
        &mut points_bgr,
    )
    .unwrap();
    for i in 0..w * h {
        let bits = u32::from(rgb[3 * i]) << 16
            | u32::from(rgb[3 * i + 1]) << 8
            | u32::from(rgb[3 * i + 2]);
        assert_eq!(points_rgb[4 * i + 3].to_bits(), bits, "{isa} colour of {i}");
        assert_eq!(
            points_bgr[4 * i + 3].to_bits(),
            bits,
            "{isa} BGR colour of {i}"
        );
        for k in 0..3 {
            let (a, b) = (points_rgb[4 * i + k], points[3 * i + k]);
            assert!(
                a == b || (a.is_nan() && b.is_nan()),
                "{isa} {i}.{k}: {a} vs {b}"
            );
        }
    }
    for (i, &d) in disparity.iter().enumerate() {
        let (x, y) = ((i % w) as f64, (i / w + first_row) as f64);
        let v = q.map(|row| row[0] * x + row[1] * y + row[2] * f64::from(d) + row[3]);
        let valid = d.is_finite() && v[3] > 1e-9;
        if !valid {
            assert!(
                depth[i].is_nan() && depth_mm[i] == 0,
                "{isa} pixel {i} d={d}"
            );
            assert!(
                points[3 * i..3 * i + 3].iter().all(|p| p.is_nan()),
                "{isa} {i}"
            );
            continue;
        }
        let z = v[2] / v[3];
        assert!((z - f * b / (f64::from(d) - (cx - cx_r))).abs() < 1e-9 * z.abs().max(1.0));
        assert!(
            ((f64::from(depth[i]) - z) / z).abs() < 1e-5,
            "{isa} {i}: {} vs {z}",
            depth[i]
        );
        let mm = (z * 1000.0).round();
        let want_mm = if (1.0..=65535.0).contains(&mm) {
            mm as u16
        } else {
            0
        };
        assert!(
            depth_mm[i].abs_diff(want_mm) <= 1,
            "{isa} {i}: {} vs {want_mm}",
            depth_mm[i]
        );
        for k in 0..3 {
            let want = v[k] / v[3];
            let got = f64::from(points[3 * i + k]);
            assert!(
                (got - want).abs() <= 1e-5 * want.abs().max(1e-3),
                "{isa} {i}.{k}: {got} vs {want}"
            );
        }
    }
    assert!(
        Reprojection::from_rig(f, cx, cy, cx_r, 0.0)
            .unwrap_err()
            .to_string()
            .contains("baseline 0")
    );
}
