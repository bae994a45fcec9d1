//! Helpers for tests and benchmarks: synthetic weights files, test images, tolerances.

use std::collections::{BTreeMap, HashMap};

use crate::ModelConfig;

/// A small deterministic generator (SplitMix64), so tests need no `rand`.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }

    /// `n` values uniform in `[-amplitude, amplitude)`.
    pub fn vec(&mut self, n: usize, amplitude: f32) -> Vec<f32> {
        (0..n)
            .map(|_| self.uniform(-amplitude, amplitude))
            .collect()
    }
}

/// Tensors of a model: name to `(shape, values)`.
pub type Tensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// Random weights for `cfg` (uniform, scaled by fan-in so activations stay in range).
pub fn synthetic_tensors(cfg: &ModelConfig, seed: u64) -> Tensors {
    let mut rng = Rng::new(seed);
    let mut out = Tensors::new();
    for (name, shape) in cfg.tensor_shapes() {
        let n: usize = shape.iter().product();
        let values = if name == "cost.log_scale" {
            vec![10f32.ln()]
        } else if name.ends_with(".bias") {
            (0..n).map(|_| rng.uniform(-0.1, 0.1)).collect()
        } else {
            let fan_in: usize = shape[1..].iter().product();
            let gain = if name.starts_with("upd.head2") {
                3.0
            } else {
                1.7
            };
            let a = gain / (fan_in as f32).sqrt();
            (0..n).map(|_| rng.uniform(-a, a)).collect()
        };
        out.insert(name, (shape, values));
    }
    out
}

/// The `__metadata__` of a valid file for `cfg`.
pub fn metadata(cfg: &ModelConfig, name: &str) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("format".to_owned(), "scv-stereo".to_owned()),
        ("format_version".to_owned(), "1".to_owned()),
        ("name".to_owned(), name.to_owned()),
        ("config".to_owned(), cfg.to_json()),
    ])
}

/// Serialises tensors and metadata with the reference safetensors writer.
pub fn serialize(tensors: &Tensors, metadata: &BTreeMap<String, String>) -> Vec<u8> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(name, (shape, values))| {
            let b = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            (name.clone(), shape.clone(), b)
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
        .iter()
        .map(|(name, shape, b)| {
            let view =
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b)
                    .expect("shape matches data");
            (name.clone(), view)
        })
        .collect();
    let meta: HashMap<String, String> = metadata.clone().into_iter().collect();
    safetensors::serialize(views, Some(meta)).expect("serialisable")
}

/// A complete synthetic weights file for `cfg`.
pub fn synthetic_model_bytes(cfg: &ModelConfig, seed: u64) -> Vec<u8> {
    serialize(&synthetic_tensors(cfg, seed), &metadata(cfg, "synthetic"))
}

/// A textured RGB pair where the right image is the left shifted by `shift_px` (rows with a
/// few distinct shifts, so the cost volume has structure). Returns `(left, right)`, stride `3w`.
pub fn synthetic_pair(
    width: usize,
    height: usize,
    shift_px: usize,
    seed: u64,
) -> (Vec<u8>, Vec<u8>) {
    let mut rng = Rng::new(seed);
    let tex_w = width + 4 * shift_px + 8;
    let mut tex = vec![0u8; tex_w * height * 3];
    for y in 0..height {
        for x in 0..tex_w {
            let base = ((x / 3 + y / 5) % 7) as f32 * 20.0;
            for c in 0..3 {
                tex[(y * tex_w + x) * 3 + c] = (base + rng.uniform(0.0, 100.0)) as u8;
            }
        }
    }
    let mut left = vec![0u8; width * height * 3];
    let mut right = vec![0u8; width * height * 3];
    for y in 0..height {
        let shift = shift_px + (y * 3 / height.max(1)) * shift_px / 2;
        for x in 0..width {
            for c in 0..3 {
                // left (x) sees what right sees at x - shift
                left[(y * width + x) * 3 + c] = tex[(y * tex_w + x + 2 * shift_px + 4) * 3 + c];
                right[(y * width + x) * 3 + c] =
                    tex[(y * tex_w + x + 2 * shift_px + 4 + shift) * 3 + c];
            }
        }
    }
    (left, right)
}

/// Named tolerance classes for comparing f32 results.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Tolerance {
    /// Bit-identical.
    Exact,
    /// Sums of products in another order: `|a - b| <= 1e-4 * (1 + |b|)`.
    F32Accum,
    /// After several layers or polynomial transcendentals: `|a - b| <= 1e-3 * (1 + |b|)`.
    Layered,
    /// Explicit absolute and relative bounds.
    Custom {
        /// Absolute part.
        abs: f32,
        /// Relative part.
        rel: f32,
    },
}

impl Tolerance {
    /// `(abs, rel)` bounds.
    pub fn bounds(self) -> (f32, f32) {
        match self {
            Self::Exact => (0.0, 0.0),
            Self::F32Accum => (1e-4, 1e-4),
            Self::Layered => (1e-3, 1e-3),
            Self::Custom { abs, rel } => (abs, rel),
        }
    }
}

/// Peak signal-to-noise ratio (dB) of 8-bit samples `a` against `b` (equal lengths; the mean
/// square error is floored at 1e-9, so identical inputs give about 138 dB).
pub fn psnr_db(a: &[u8], b: &[u8]) -> f64 {
    let se: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
        .sum();
    #[expect(clippy::cast_precision_loss, reason = "sample counts far below 2^52")]
    let mse = se / a.len().max(1) as f64;
    10.0 * (255.0 * 255.0 / mse.max(1e-9)).log10()
}

/// Largest `|a - b|` and its index.
pub fn max_abs_diff(actual: &[f32], expected: &[f32]) -> (f32, usize) {
    actual
        .iter()
        .zip(expected)
        .enumerate()
        .map(|(i, (a, b))| ((a - b).abs(), i))
        .fold((0.0, 0), |acc, x| if x.0 > acc.0 { x } else { acc })
}

/// Panics with the worst element if `actual` and `expected` differ beyond `tol`.
#[track_caller]
pub fn assert_close(what: &str, actual: &[f32], expected: &[f32], tol: Tolerance) {
    assert_eq!(actual.len(), expected.len(), "{what}: length differs");
    let (abs, rel) = tol.bounds();
    let mut bad = 0usize;
    let mut worst: Option<(usize, f32)> = None;
    for (i, (&a, &b)) in actual.iter().zip(expected).enumerate() {
        let err = (a - b).abs();
        let ok = if abs == 0.0 && rel == 0.0 {
            a.to_bits() == b.to_bits()
        } else {
            err <= abs + rel * b.abs()
        };
        if !ok || a.is_nan() != b.is_nan() {
            bad += 1;
            if worst.is_none_or(|(_, e)| err > e) {
                worst = Some((i, err));
            }
        }
    }
    if let Some((i, err)) = worst {
        panic!(
            "{what}: {bad} of {} values outside {tol:?}; worst at {i}: {} vs expected {} (|diff| {err})",
            actual.len(),
            actual[i],
            expected[i]
        );
    }
}
