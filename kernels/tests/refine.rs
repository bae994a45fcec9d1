//! The sub-pixel refinement on every ISA against a per-pixel reference written from its
//! equations (kernels/src/refine.rs, docs/model.md section 9), against the Python reference's
//! fixture (tests/fixtures/refine.safetensors, made by tests/fixtures/make_refine_fixture.py),
//! and on a pair of known sub-pixel disparity.

use std::path::PathBuf;

use scv_kernels::refine::{
    DEFAULT_ITERS, MAX_ITERS, MAX_STEP_PX, MIN_ENERGY, RADIUS_PX, RefineError, Refiner, SIGMA_PX,
};
use scv_kernels::testing::Rng;
use scv_kernels::{ImageRef, Isa, PixelFormat, parse_header};

mod common;
use common::per_isa;

/// An image as planes of f64, `[c][y][x]`.
type Planes = Vec<Vec<Vec<f64>>>;

fn planes(bytes: &[u8], width: usize, height: usize, channels: usize) -> Planes {
    (0..channels)
        .map(|c| {
            (0..height)
                .map(|y| {
                    (0..width)
                        .map(|x| f64::from(bytes[(y * width + x) * channels + c]))
                        .collect()
                })
                .collect()
        })
        .collect()
}

fn weight(k: isize) -> f64 {
    let s = f64::from(SIGMA_PX);
    let r = RADIUS_PX as isize;
    let total: f64 = (-r..=r)
        .map(|j| (-(j * j) as f64 / (2.0 * s * s)).exp())
        .sum();
    (-(k * k) as f64 / (2.0 * s * s)).exp() / total
}

/// `G(p)` at `(x, y)`: the separable window, coordinates clamped to the plane.
fn blurred(p: &[Vec<f64>], x: usize, y: usize) -> f64 {
    let (h, w) = (p.len() as isize, p[0].len() as isize);
    let r = RADIUS_PX as isize;
    let mut acc = 0.0;
    for j in -r..=r {
        let yy = (y as isize + j).clamp(0, h - 1) as usize;
        let mut row = 0.0;
        for i in -r..=r {
            let xx = (x as isize + i).clamp(0, w - 1) as usize;
            row += weight(i) * p[yy][xx];
        }
        acc += weight(j) * row;
    }
    acc
}

fn map(w: usize, h: usize, f: impl Fn(usize, usize) -> f64) -> Vec<Vec<f64>> {
    (0..h).map(|y| (0..w).map(|x| f(x, y)).collect()).collect()
}

/// `p` at `x` along row `y`, linear between samples, clamped to the row's ends.
fn sample(p: &[Vec<f64>], x: f64, y: usize) -> f64 {
    let w = p[0].len() as isize;
    let x0 = x.floor();
    let f = x - x0;
    let a = (x0 as isize).clamp(0, w - 1) as usize;
    let b = (x0 as isize + 1).clamp(0, w - 1) as usize;
    (1.0 - f) * p[y][a] + f * p[y][b]
}

/// The refinement, pixel by pixel from its equations, in f64.
fn reference(
    left: &Planes,
    right: &Planes,
    initial: &[f32],
    width: usize,
    height: usize,
    iters: usize,
) -> Vec<f32> {
    let lc: Planes = left
        .iter()
        .map(|p| map(width, height, |x, y| p[y][x] - blurred(p, x, y)))
        .collect();
    let rx: Planes = right
        .iter()
        .map(|p| {
            map(width, height, |x, y| {
                (p[y][(x + 1).min(width - 1)] - p[y][x.saturating_sub(1)]) / 2.0
            })
        })
        .collect();
    let d0: Vec<f64> = initial
        .iter()
        .map(|&v| if v.is_finite() { f64::from(v) } else { 0.0 })
        .collect();
    let mut d = d0.clone();
    for _ in 0..iters {
        let mut a = vec![vec![0.0; width]; height];
        let mut b = vec![vec![0.0; width]; height];
        for c in 0..left.len() {
            let rw = map(width, height, |x, y| {
                sample(&right[c], x as f64 - d[y * width + x], y)
            });
            let g = map(width, height, |x, y| {
                sample(&rx[c], x as f64 - d[y * width + x], y)
            });
            for y in 0..height {
                for x in 0..width {
                    let centred = rw[y][x] - blurred(&rw, x, y);
                    a[y][x] += (lc[c][y][x] - centred) * g[y][x];
                    b[y][x] += g[y][x] * g[y][x];
                }
            }
        }
        let max = f64::from(MAX_STEP_PX);
        for y in 0..height {
            for x in 0..width {
                let (aa, bb) = (blurred(&a, x, y), blurred(&b, x, y));
                let step = if bb > f64::from(MIN_ENERGY) {
                    -aa / bb
                } else {
                    0.0
                };
                let i = y * width + x;
                d[i] = if initial[i].is_finite() {
                    (d[i] + step.clamp(-max, max)).clamp(d0[i] - max, d0[i] + max)
                } else {
                    0.0
                };
            }
        }
    }
    d.iter()
        .zip(initial)
        .map(|(&v, &i)| if i.is_finite() { v as f32 } else { i })
        .collect()
}

/// A textured pair: smooth random texture, the right view's pixel `x` showing the texture at
/// `x + right_disparity(x, y)` (a disparity defined on the right view's grid).
fn textured_pair(
    width: usize,
    height: usize,
    channels: usize,
    seed: u64,
    right_disparity: impl Fn(usize, usize) -> f64,
) -> (Vec<u8>, Vec<u8>) {
    let mut rng = Rng::new(seed);
    let waves: Vec<(f64, f64, f64, f64)> = (0..24)
        .map(|_| {
            (
                f64::from(rng.uniform(0.05, 0.9)),
                f64::from(rng.uniform(-0.5, 0.5)),
                f64::from(rng.uniform(0.0, 6.3)),
                f64::from(rng.uniform(4.0, 14.0)),
            )
        })
        .collect();
    let tex = |x: f64, y: f64, c: usize| -> u8 {
        let v: f64 = waves
            .iter()
            .enumerate()
            .map(|(i, &(fx, fy, ph, amp))| {
                amp * (fx * x + fy * y + ph + (i * 7 + c * 3) as f64).sin()
            })
            .sum();
        (128.0 + v).round().clamp(0.0, 255.0) as u8
    };
    let mut l = vec![0u8; width * height * channels];
    let mut r = vec![0u8; width * height * channels];
    for y in 0..height {
        for x in 0..width {
            for c in 0..channels {
                let i = (y * width + x) * channels + c;
                l[i] = tex(x as f64, y as f64, c);
                r[i] = tex(x as f64 + right_disparity(x, y), y as f64, c);
            }
        }
    }
    (l, r)
}

fn format(channels: usize) -> PixelFormat {
    if channels == 1 {
        PixelFormat::Gray8
    } else {
        PixelFormat::Rgb8
    }
}

per_isa!(the_refinement_matches_its_equations);
fn the_refinement_matches_its_equations(isa: Isa) {
    for (width, height, channels) in [(37, 11, 3), (5, 3, 1), (64, 20, 1), (9, 30, 3)] {
        let (l, r) = textured_pair(width, height, channels, (width * height) as u64, |x, _| {
            6.0 + 0.05 * x as f64
        });
        let mut rng = Rng::new(11);
        let mut initial: Vec<f32> = (0..width * height)
            .map(|i| 6.0 + 0.05 * (i % width) as f32 + rng.uniform(-1.4, 1.4))
            .collect();
        initial[width + 1] = f32::NAN;
        initial[2] = f32::INFINITY;
        let expected = reference(
            &planes(&l, width, height, channels),
            &planes(&r, width, height, channels),
            &initial,
            width,
            height,
            3,
        );
        let mut refiner = Refiner::new(isa);
        let mut d = initial.clone();
        let fmt = format(channels);
        let left = ImageRef::new(&l, width, height, width * channels, fmt).unwrap();
        let right = ImageRef::new(&r, width, height, width * channels, fmt).unwrap();
        refiner.refine(left, right, &mut d, 3, 3).unwrap();
        for (i, (&got, &want)) in d.iter().zip(&expected).enumerate() {
            if !want.is_finite() {
                assert!(
                    got.to_bits() == want.to_bits(),
                    "{isa} {width}x{height}x{channels}: pixel {i} was {want}, became {got}"
                );
                continue;
            }
            assert!(
                (got - want).abs() <= 2e-3,
                "{isa} {width}x{height}x{channels}: pixel {i}: {got} vs the reference's {want}"
            );
        }
    }
}

per_isa!(the_refinement_matches_the_python_reference);
fn the_refinement_matches_the_python_reference(isa: Isa) {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/refine.safetensors");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let header = parse_header(&bytes, &path).unwrap();
    let data = &bytes[header.data_start as usize..];
    let tensor = |name: &str| -> (Vec<usize>, Vec<f32>) {
        let t = header
            .tensors
            .iter()
            .find(|t| t.name == name)
            .unwrap_or_else(|| panic!("the fixture lacks {name}"));
        let v = data[t.begin as usize..t.end as usize]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        (t.shape.clone(), v)
    };
    let iters: usize = header.metadata["iters"].parse().unwrap();
    for case in ["rgb", "grey"] {
        let (shape, l) = tensor(&format!("{case}.left"));
        let (_, r) = tensor(&format!("{case}.right"));
        let (_, initial) = tensor(&format!("{case}.initial"));
        let (_, expected) = tensor(&format!("{case}.refined"));
        let (height, width, channels) = (shape[0], shape[1], shape[2]);
        let (l, r): (Vec<u8>, Vec<u8>) = (
            l.iter().map(|&v| v as u8).collect(),
            r.iter().map(|&v| v as u8).collect(),
        );
        let fmt = format(channels);
        let left = ImageRef::new(&l, width, height, width * channels, fmt).unwrap();
        let right = ImageRef::new(&r, width, height, width * channels, fmt).unwrap();
        let mut d = initial.clone();
        Refiner::new(isa)
            .refine(left, right, &mut d, iters, 2)
            .unwrap();
        let mut worst = 0f32;
        for (i, (&got, &want)) in d.iter().zip(&expected).enumerate() {
            if want.is_nan() {
                assert!(got.is_nan(), "{isa} {case}: pixel {i} lost its NaN");
                continue;
            }
            worst = worst.max((got - want).abs());
        }
        assert!(
            worst <= 2e-3,
            "{isa} {case}: {worst} px from the Python reference"
        );
    }
}

per_isa!(the_refinement_finds_a_known_sub_pixel_disparity);
fn the_refinement_finds_a_known_sub_pixel_disparity(isa: Isa) {
    let (width, height) = (160, 48);
    // A slanted plane: `a + b x' + c y` on the right view's grid is `(a + b x + c y) / (1 + b)`
    // at the left view's `x` (solve `d = a + b (x - d) + c y`).
    let (a, b, c) = (12.37, 0.01, 0.02);
    let (l, r) = textured_pair(width, height, 3, 5, |x, y| a + b * x as f64 + c * y as f64);
    let truth = |x: usize, y: usize| (a + b * x as f64 + c * y as f64) / (1.0 + b);
    // A smooth error, as a network's is: up to 0.8 px, varying over tens of pixels.
    let initial: Vec<f32> = (0..width * height)
        .map(|i| {
            let (x, y) = ((i % width) as f64, (i / width) as f64);
            (truth(i % width, i / width) + 0.8 * (x / 13.0).sin() * (y / 9.0 + 1.0).cos()) as f32
        })
        .collect();
    let left = ImageRef::new(&l, width, height, width * 3, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, width, height, width * 3, PixelFormat::Rgb8).unwrap();
    let refined = |iters| {
        let mut d = initial.clone();
        Refiner::new(isa)
            .refine(left, right, &mut d, iters, 2)
            .unwrap();
        d
    };
    let d = refined(DEFAULT_ITERS);
    let error = |v: &[f32]| -> f64 {
        let mut sum = 0.0;
        let mut n = 0;
        // Away from the left and right ends, where the right view leaves the texture.
        for y in 0..height {
            for x in 24..width - 24 {
                sum += (f64::from(v[y * width + x]) - truth(x, y)).abs();
                n += 1;
            }
        }
        sum / f64::from(n)
    };
    let (before, after) = (error(&initial), error(&d));
    let longer = error(&refined(2 * DEFAULT_ITERS));
    assert!(
        after < 0.1 && after < before / 3.0 && longer < after,
        "{isa}: mean error {before:.3} px before, {after:.3} px after {DEFAULT_ITERS} steps, \
         {longer:.3} px after twice as many"
    );
}

#[test]
fn the_channel_order_does_not_matter() {
    let (width, height) = (40, 12);
    let (l, r) = textured_pair(width, height, 3, 9, |_, _| 4.5);
    let swap =
        |v: &[u8]| -> Vec<u8> { v.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]).collect() };
    let (lb, rb) = (swap(&l), swap(&r));
    let initial = vec![4.0f32; width * height];
    let mut rgb = initial.clone();
    let mut bgr = initial.clone();
    let mut refiner = Refiner::new(Isa::best());
    let img = |v, f| ImageRef::new(v, width, height, width * 3, f).unwrap();
    refiner
        .refine(
            img(&l, PixelFormat::Rgb8),
            img(&r, PixelFormat::Rgb8),
            &mut rgb,
            2,
            1,
        )
        .unwrap();
    refiner
        .refine(
            img(&lb, PixelFormat::Bgr8),
            img(&rb, PixelFormat::Bgr8),
            &mut bgr,
            2,
            1,
        )
        .unwrap();
    for (a, b) in rgb.iter().zip(&bgr) {
        assert!((a - b).abs() <= 1e-4, "RGB {a} vs BGR {b}");
    }
}

#[test]
fn bad_requests_are_refused_by_name() {
    let (l, r) = (vec![0u8; 8 * 4 * 3], vec![0u8; 8 * 4]);
    let left = ImageRef::new(&l, 8, 4, 24, PixelFormat::Rgb8).unwrap();
    let grey = ImageRef::new(&r, 8, 4, 8, PixelFormat::Gray8).unwrap();
    let small = ImageRef::new(&r, 4, 4, 4, PixelFormat::Gray8).unwrap();
    let mut refiner = Refiner::new(Isa::Scalar);
    let mut d = vec![1.0f32; 32];
    let err = refiner.refine(left, grey, &mut d, 1, 1).unwrap_err();
    assert_eq!(err, RefineError::ChannelMismatch { left: 3, right: 1 });
    let err = refiner.refine(grey, small, &mut d, 1, 1).unwrap_err();
    assert!(
        err.to_string().contains("8x4") && err.to_string().contains("4x4"),
        "{err}"
    );
    let err = refiner.refine(left, left, &mut d[..31], 1, 1).unwrap_err();
    assert!(err.to_string().contains("31"), "{err}");
    let err = refiner
        .refine(left, left, &mut d, MAX_ITERS + 1, 1)
        .unwrap_err();
    assert!(matches!(err, RefineError::Iters { .. }), "{err}");
    // No steps: the map is left as it is.
    let mut d = vec![1.25f32; 32];
    refiner.refine(left, left, &mut d, 0, 1).unwrap();
    assert!(d.iter().all(|&v| v == 1.25));
}
