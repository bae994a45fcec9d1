//! Per-pixel confidence of an answer, from the sparse cost volume (docs/model.md, section 8).
//!
//! The confidence of quarter pixel `q` is the probability mass, under a softmax over its `K`
//! candidates' costs, of the candidates within [`CONFIDENCE_RADIUS_QUARTER_PX`] of the answer's
//! disparity there:
//!
//! ```text
//! conf(q) = sum_k softmax_k(C(q, d_k)) * [ |d_k - D(q)| <= radius ]
//! ```
//!
//! The costs are the logits the network's cost-volume cross-entropy is trained on, so the
//! softmax is the network's own distribution over candidates. `D(q)` is read from the answer
//! itself (the full-resolution map the caller publishes): quarter pixel `(y, x)` sits on network
//! pixel `(4y, 4x)`, which is input pixel `(4y / s, 4x / s)` at input scale `s`, rounded to the
//! nearest and clamped; the value is converted to quarter pixels of the network grid. The
//! full-resolution map is bilinear on the quarter grid, input pixel `(Y, X)` sitting at quarter
//! position `(Y s / 4, X s / 4)`, clamped at the borders. `training/scv/confidence.py` computes
//! the same numbers.

use rayon::prelude::*;

/// Candidates within this distance of the answer (quarter pixels of the network grid) count
/// towards its confidence. Chosen on the Motorcycle pair (validation, never a test pair): of
/// 0.5, 1, 1.5, 2 and 3, the one with the lowest sum of both shipped models' AUSE
/// (`docs/accuracy.md`, "Confidence").
pub const CONFIDENCE_RADIUS_QUARTER_PX: f32 = 1.5;

/// The sparse cost volume of one frame, pixel-major: `K` costs and `K` candidate disparities
/// (quarter pixels) per quarter pixel of a `height x width` quarter grid.
#[derive(Debug, Clone, Copy)]
pub struct Candidates<'a> {
    pub cost: &'a [f32],
    pub disparity: &'a [f32],
    pub k: usize,
    pub width: usize,
    pub height: usize,
}

/// The confidence of one quarter pixel whose candidates are `cost` / `disparity` (`K` each) and
/// whose answer is `d` quarter pixels. A NaN answer has confidence 0.
pub fn quarter_pixel_confidence(cost: &[f32], disparity: &[f32], d: f32) -> f32 {
    if let (Ok(c), Ok(dk)) = (
        <&[f32; 8]>::try_from(cost),
        <&[f32; 8]>::try_from(disparity),
    ) {
        return confidence_of::<8>(c, dk, d);
    }
    let max = cost.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !d.is_finite() || !max.is_finite() {
        return 0.0;
    }
    let (mut total, mut near) = (0.0f32, 0.0f32);
    for (&c, &dk) in cost.iter().zip(disparity) {
        let p = exp_nonpositive(c - max);
        total += p;
        if (dk - d).abs() <= CONFIDENCE_RADIUS_QUARTER_PX {
            near += p;
        }
    }
    ratio(near, total)
}

/// [`quarter_pixel_confidence`] for a fixed `K`: straight-line code the compiler vectorises.
#[inline]
fn confidence_of<const K: usize>(cost: &[f32; K], disparity: &[f32; K], d: f32) -> f32 {
    let max = cost.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !d.is_finite() || !max.is_finite() {
        return 0.0;
    }
    let p: [f32; K] = std::array::from_fn(|i| exp_nonpositive(cost[i] - max));
    let near: [f32; K] = std::array::from_fn(|i| {
        if (disparity[i] - d).abs() <= CONFIDENCE_RADIUS_QUARTER_PX {
            p[i]
        } else {
            0.0
        }
    });
    ratio(near.iter().sum(), p.iter().sum())
}

fn ratio(near: f32, total: f32) -> f32 {
    if total > 0.0 {
        (near / total).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Quarter-grid confidences of `candidates` into `out` (`width * height` of the quarter grid)
/// for an answer `answer` of `answer_width x answer_height` input pixels at input scale
/// `factor` (network pixels per input pixel).
///
/// # Panics
/// If `out`, `answer` or the candidate slices have other lengths than their sizes say (the
/// engine checks them first).
pub fn quarter_confidence(
    candidates: &Candidates<'_>,
    answer: &[f32],
    answer_width: usize,
    answer_height: usize,
    factor: f32,
    out: &mut [f32],
) {
    let Candidates {
        cost,
        disparity,
        k,
        width,
        height,
    } = *candidates;
    assert_eq!(cost.len(), width * height * k);
    assert_eq!(disparity.len(), width * height * k);
    assert_eq!(out.len(), width * height);
    assert_eq!(answer.len(), answer_width * answer_height);
    if width == 0 || answer_width == 0 || answer_height == 0 {
        out.fill(0.0);
        return;
    }
    let column = |x: usize| (((4 * x) as f32 / factor).round() as usize).min(answer_width - 1);
    out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
        let yi = (((4 * y) as f32 / factor).round() as usize).min(answer_height - 1);
        let answer_row = &answer[yi * answer_width..(yi + 1) * answer_width];
        for (x, o) in row.iter_mut().enumerate() {
            let q = (y * width + x) * k;
            let d = answer_row[column(x)] * factor / 4.0;
            *o = quarter_pixel_confidence(&cost[q..q + k], &disparity[q..q + k], d);
        }
    });
}

/// `e^x` for `x <= 0` (larger values are taken as 0), relative error under 3e-7:
/// `e^x = 2^n · e^r` with `n` the nearest integer to `x·log2(e)`, `r = x − n·ln 2` in two
/// parts (Cody and Waite), `|r| <= ln 2 / 2`, and a degree-7 polynomial for `e^r`, in plain
/// arithmetic the compiler vectorises for any ISA. Below -87 (and for NaN) it returns `e^-87`,
/// about 1.6e-38.
#[inline]
fn exp_nonpositive(x: f32) -> f32 {
    // Branch-free: NaN and values below -87 become -87 (e^-87 < 2e-38), positive ones 0.
    #[expect(
        clippy::manual_clamp,
        reason = "clamp keeps NaN; max turns it into -87"
    )]
    let x = x.max(-87.0).min(0.0);
    // Round to nearest by the float trick (|x·log2 e| < 2^22).
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23
    const LN2_HI: f32 = 0.693_145_75; // ln 2 with its low bits cleared: n·LN2_HI is exact
    const LN2_LO: f32 = 1.428_606_8e-6;
    let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // n is an integer in -126..=0 here: 2^n from its exponent bits.
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    p * scale
}

/// One axis of the bilinear quarter-grid -> input upsampling, per input pixel `i`: the lower
/// quarter index, the upper one and the weight of the upper one. Built once per frame size.
#[derive(Debug, Default, Clone)]
pub struct UpsampleAxis {
    taps: Vec<(u32, u32, f32)>,
    key: (usize, usize, u32),
}

impl UpsampleAxis {
    /// The table for `len` input pixels over `quarters` quarter pixels at input scale `factor`
    /// (kept when the arguments are those of the last call).
    pub fn prepare(&mut self, quarters: usize, len: usize, factor: f32) {
        let key = (quarters, len, factor.to_bits());
        if key == self.key && self.taps.len() == len {
            return;
        }
        self.key = key;
        self.taps.clear();
        let last = quarters.saturating_sub(1);
        self.taps.extend((0..len).map(|i| {
            let pos = (i as f32 * factor / 4.0).clamp(0.0, last as f32);
            let lo = pos.floor() as usize;
            (lo as u32, (lo + 1).min(last) as u32, pos - lo as f32)
        }));
    }

    fn tap(&self, i: usize) -> (usize, usize, f32) {
        let (lo, hi, w) = self.taps[i];
        (lo as usize, hi as usize, w)
    }
}

/// Rows `first_row ..` of the full-resolution confidence (`out` holds whole rows of `width`
/// input pixels) from the quarter grid `quarter` (`quarter_width x quarter_height`), bilinear:
/// first between the two quarter rows into `row` (`quarter_width` values), then along it.
/// `x_axis` and `y_axis` are [`UpsampleAxis`] tables for `width` and the image's height.
///
/// # Panics
/// If `quarter` is not `quarter_width * quarter_height` long, `out` not whole rows, `row`
/// shorter than `quarter_width` or an axis table shorter than its image side.
#[expect(
    clippy::too_many_arguments,
    reason = "one band's inputs, tables and scratch"
)]
pub fn upsample_rows(
    quarter: &[f32],
    quarter_width: usize,
    quarter_height: usize,
    x_axis: &UpsampleAxis,
    y_axis: &UpsampleAxis,
    first_row: usize,
    row: &mut [f32],
    out: &mut [f32],
) {
    assert_eq!(quarter.len(), quarter_width * quarter_height);
    let width = x_axis.taps.len();
    assert!(width > 0 && out.len().is_multiple_of(width));
    if quarter.is_empty() {
        out.fill(0.0);
        return;
    }
    let row = &mut row[..quarter_width];
    for (r, out_row) in out.chunks_exact_mut(width).enumerate() {
        let (y0, y1, fy) = y_axis.tap(first_row + r);
        let top = &quarter[y0 * quarter_width..(y0 + 1) * quarter_width];
        let bottom = &quarter[y1 * quarter_width..(y1 + 1) * quarter_width];
        for ((v, &t), &b) in row.iter_mut().zip(top).zip(bottom) {
            *v = t + (b - t) * fy;
        }
        for (o, &(x0, x1, fx)) in out_row.iter_mut().zip(&x_axis.taps) {
            let (a, b) = (row[x0 as usize], row[x1 as usize]);
            *o = a + (b - a) * fx;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition written out in f64, for one quarter pixel.
    fn naive(cost: &[f32], disparity: &[f32], d: f64) -> f64 {
        let e: Vec<f64> = cost.iter().map(|&c| f64::from(c).exp()).collect();
        let total: f64 = e.iter().sum();
        let near: f64 = e
            .iter()
            .zip(disparity)
            .filter(|(_, dk)| (f64::from(**dk) - d).abs() <= 1.5)
            .map(|(p, _)| p)
            .sum();
        near / total
    }

    #[test]
    fn one_quarter_pixel_matches_the_softmax_written_out() {
        let cost = [3.0, 2.5, -1.0, 0.0, 2.9, 1.0, -4.0, 0.5];
        let disp = [10.0, 11.0, 30.0, 2.0, 9.0, 40.0, 12.0, 13.0];
        for d in [10.0f32, 10.4, 11.6, 30.0, 0.0, 45.0] {
            let got = f64::from(quarter_pixel_confidence(&cost, &disp, d));
            let want = naive(&cost, &disp, f64::from(d));
            assert!((got - want).abs() < 1e-6, "d {d}: {got} vs {want}");
        }
        // every candidate near the answer: certain; none: 0; NaN answer: 0
        assert!((quarter_pixel_confidence(&cost, &[5.0; 8], 5.0) - 1.0).abs() < 1e-6);
        assert_eq!(quarter_pixel_confidence(&cost, &disp, 90.0), 0.0);
        assert_eq!(quarter_pixel_confidence(&cost, &disp, f32::NAN), 0.0);
        // huge costs do not overflow
        let big = [1e30f32, 1e30, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let c = quarter_pixel_confidence(&big, &disp, 10.0);
        assert!((c - 1.0).abs() < 1e-6, "{c}");
    }

    #[test]
    fn the_answer_is_read_at_each_quarter_pixels_input_position() {
        // 2x3 quarter grid, K = 1 candidate at 2 quarter px everywhere; at scale 1 the answer is
        // read at input (4y, 4x): an answer of 8 px there (= 2 quarter px) is confident, 40 px not.
        let (qw, qh, k) = (3, 2, 1);
        let cost = vec![0.0; qw * qh * k];
        let disparity = vec![2.0; qw * qh * k];
        let (w, h) = (10, 6);
        let mut answer = vec![40.0f32; w * h];
        for (y, x) in [(0, 0), (0, 4), (0, 8), (4, 0), (4, 4)] {
            answer[y * w + x] = 8.0;
        }
        let c = Candidates {
            cost: &cost,
            disparity: &disparity,
            k,
            width: qw,
            height: qh,
        };
        let mut out = vec![9.0; qw * qh];
        quarter_confidence(&c, &answer, w, h, 1.0, &mut out);
        // (1, 2) reads input (4, 8): 40 px -> 10 quarter px, far from the candidate
        assert_eq!(out, vec![1.0, 1.0, 1.0, 1.0, 1.0, 0.0]);
        // at scale 2 quarter (y, x) reads input (2y, 2x), all 40 px but (0, 0) and (0, 4) is
        // (0, 2) -> (0, 4): 8 px of input = 16 network px = 4 quarter px: not near 2 either
        quarter_confidence(&c, &answer, w, h, 2.0, &mut out);
        assert_eq!(out[0], 0.0);
        answer.fill(4.0); // 4 input px at scale 2 = 8 network px = 2 quarter px
        quarter_confidence(&c, &answer, w, h, 2.0, &mut out);
        assert!(out.iter().all(|&v| v == 1.0));
    }

    #[test]
    fn upsampling_is_bilinear_on_quarter_centres_and_clamped() {
        let (qw, qh) = (3, 2);
        let q = [0.0, 0.4, 0.8, 1.0, 0.6, 0.2];
        let (w, h) = (12, 8);
        let mut out = vec![0.0; w * h];
        let (mut xa, mut ya) = (UpsampleAxis::default(), UpsampleAxis::default());
        xa.prepare(qw, w, 1.0);
        ya.prepare(qh, h, 1.0);
        let mut row = vec![0.0; qw];
        upsample_rows(&q, qw, qh, &xa, &ya, 0, &mut row, &mut out);
        let at = |y: usize, x: usize| out[y * w + x];
        assert_eq!(at(0, 0), 0.0);
        assert!((at(0, 4) - 0.4).abs() < 1e-6);
        assert!((at(0, 2) - 0.2).abs() < 1e-6); // half way between quarter 0 and 1
        assert!((at(4, 8) - 0.2).abs() < 1e-6);
        assert!((at(2, 0) - 0.5).abs() < 1e-6); // half way down
        assert!((at(7, 11) - 0.2).abs() < 1e-6); // clamped past the last quarter centre
        // a band starting at row 4 gives the same rows
        let mut band = vec![0.0; 4 * w];
        upsample_rows(&q, qw, qh, &xa, &ya, 4, &mut row, &mut band);
        assert_eq!(&band[..], &out[4 * w..]);
    }

    #[test]
    fn the_fast_exponential_is_within_3e7_of_exp() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 0.0 {
            if x < -86.9 {
                x += 0.001;
                continue;
            }
            let want = f64::from(x).exp();
            let got = f64::from(exp_nonpositive(x));
            worst = worst.max((got - want).abs() / want);
            x += 0.001;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        for tiny in [-100.0, f32::NEG_INFINITY, f32::NAN] {
            assert!(exp_nonpositive(tiny) < 2e-38);
        }
    }
}
