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
    if !d.is_finite() {
        return 0.0;
    }
    let max = cost.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() {
        return 0.0;
    }
    let (mut total, mut near) = (0.0f32, 0.0f32);
    for (&c, &dk) in cost.iter().zip(disparity) {
        let p = (c - max).exp();
        total += p;
        if (dk - d).abs() <= CONFIDENCE_RADIUS_QUARTER_PX {
            near += p;
        }
    }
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

/// One axis of the bilinear quarter-grid -> input upsampling: for input pixel `i`, the lower
/// quarter index, the upper one and the weight of the upper one.
fn axis(quarters: usize, factor: f32, i: usize) -> (usize, usize, f32) {
    let pos = (i as f32 * factor / 4.0).clamp(0.0, (quarters - 1) as f32);
    let lo = pos.floor() as usize;
    (lo, (lo + 1).min(quarters - 1), pos - lo as f32)
}

/// Rows `first_row ..` of the full-resolution confidence (`out` holds whole rows of `width`
/// input pixels) from the quarter grid `quarter` (`quarter_width x quarter_height`), bilinear.
///
/// # Panics
/// If `quarter` is not `quarter_width * quarter_height` long or `out` not whole rows.
pub fn upsample_rows(
    quarter: &[f32],
    quarter_width: usize,
    quarter_height: usize,
    factor: f32,
    width: usize,
    first_row: usize,
    out: &mut [f32],
) {
    assert_eq!(quarter.len(), quarter_width * quarter_height);
    assert!(width > 0 && out.len().is_multiple_of(width));
    if quarter.is_empty() {
        out.fill(0.0);
        return;
    }
    for (r, row) in out.chunks_exact_mut(width).enumerate() {
        let (y0, y1, fy) = axis(quarter_height, factor, first_row + r);
        let (top, bottom) = (
            &quarter[y0 * quarter_width..(y0 + 1) * quarter_width],
            &quarter[y1 * quarter_width..(y1 + 1) * quarter_width],
        );
        for (x, o) in row.iter_mut().enumerate() {
            let (x0, x1, fx) = axis(quarter_width, factor, x);
            let t = top[x0] + (top[x1] - top[x0]) * fx;
            let b = bottom[x0] + (bottom[x1] - bottom[x0]) * fx;
            *o = t + (b - t) * fy;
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
        upsample_rows(&q, qw, qh, 1.0, w, 0, &mut out);
        let at = |y: usize, x: usize| out[y * w + x];
        assert_eq!(at(0, 0), 0.0);
        assert!((at(0, 4) - 0.4).abs() < 1e-6);
        assert!((at(0, 2) - 0.2).abs() < 1e-6); // half way between quarter 0 and 1
        assert!((at(4, 8) - 0.2).abs() < 1e-6);
        assert!((at(2, 0) - 0.5).abs() < 1e-6); // half way down
        assert!((at(7, 11) - 0.2).abs() < 1e-6); // clamped past the last quarter centre
        // a band starting at row 4 gives the same rows
        let mut band = vec![0.0; 4 * w];
        upsample_rows(&q, qw, qh, 1.0, w, 4, &mut band);
        assert_eq!(&band[..], &out[4 * w..]);
    }
}
