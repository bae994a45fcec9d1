//! Whether a frame's views match the way a rectified left/right pair must: evidence for the
//! set-up faults that give a plausible-looking but wrong map (views exchanged, one view without
//! texture), read off the features the network already computed.
//!
//! For a rectified pair the left pixel `(x, y)` is the right pixel `(x - d, y)` with `d >= 0`, so
//! the best feature correlation of a textured pixel lies at a non-negative disparity. With the
//! views exchanged the true matches lie at negative disparities, which the network never searches:
//! the correlation there beats every searched candidate on most textured pixels. Negative
//! disparities within [`GUARD_CANDIDATES`] quarter pixels of 0 are left out: a distant scene
//! (true disparities near 0) matches about as well on either side of 0. A view without texture
//! (a covered lens, a dead camera) is told by the images: its pixel differences are a small
//! fraction of the other view's ([`texture_px`]).

/// What [`check_matches`] found on a sample of the quarter grid.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MatchCheck {
    /// Quarter-grid pixels sampled (those with at least [`MIN_CANDIDATES`] candidates on both
    /// sides).
    pub sampled_pixels: usize,
    /// Of the sampled pixels that are not flat, the fraction whose best correlation over the
    /// negative disparities `-(GUARD_CANDIDATES + 1) ..= -candidates` beats the best over the
    /// searched `0 .. candidates`. Measured with the shipped `fast`: 0.04 on Middlebury's
    /// Motorcycle and 0.97 with its views exchanged.
    pub negative_fraction: f32,
    /// Fraction of the sampled pixels whose searched correlations are flat: their spread
    /// (max - min) is at most [`FLAT_RELATIVE_SPREAD`] of their largest magnitude.
    pub flat_fraction: f32,
    /// The less textured view's [`texture_px`] over the more textured one's (1 for equal, 0
    /// when one view is uniform); set by the caller that has the images, 1 otherwise.
    pub texture_ratio: f32,
}

/// Candidates each side of a sampled pixel must have in the image.
pub const MIN_CANDIDATES: usize = 4;

/// Negative disparities next to 0 that the check leaves out (quarter pixels).
pub const GUARD_CANDIDATES: usize = 1;

/// Mean absolute difference between horizontally neighbouring grey values (0..255) over every
/// `step`-th row and column: how much texture a view shows (sensor noise alone gives a few grey
/// levels). 0 for an image narrower than 2 pixels.
pub fn texture_px(image: crate::ImageRef<'_>, step: usize) -> f32 {
    let step = step.max(1);
    let (w, h) = (image.width(), image.height());
    if w < 2 {
        return 0.0;
    }
    let grey = |x: usize, y: usize| {
        let [r, g, b] = image.rgb_clamped(x, y);
        (u32::from(r) * 77 + u32::from(g) * 150 + u32::from(b) * 29) as f32 / 256.0
    };
    let (mut sum, mut n) = (0.0f64, 0usize);
    for y in (0..h).step_by(step) {
        for x in (0..w - 1).step_by(step) {
            sum += f64::from((grey(x + 1, y) - grey(x, y)).abs());
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { (sum / n as f64) as f32 }
}

/// Relative spread at or below which a pixel's correlations count as flat.
pub const FLAT_RELATIVE_SPREAD: f32 = 1e-3;

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Correlates the left features of every `step`-th pixel of every `step`-th row with the right
/// features at disparities `-candidates ..= candidates - 1` (quarter pixels) and summarises.
///
/// `left` and `right` are `[h, w, channels]` channels-last feature maps of the same grid. An
/// empty sample (a grid too small) gives all fields 0. Panics if the slices are shorter than
/// `h * w * channels` (a caller's invariant: the engine's own scratch).
pub fn check_matches(
    left: &[f32],
    right: &[f32],
    h: usize,
    w: usize,
    channels: usize,
    candidates: usize,
    step: usize,
) -> MatchCheck {
    let f = channels;
    let step = step.max(1);
    assert!(left.len() >= h * w * f && right.len() >= h * w * f);
    let (mut sampled, mut flat, mut negative) = (0usize, 0usize, 0usize);
    for y in (step / 2..h).step_by(step) {
        for x in (step / 2..w).step_by(step) {
            let positive = candidates.min(x + 1);
            let negative_n = candidates.min(w - 1 - x);
            if positive < MIN_CANDIDATES || negative_n < MIN_CANDIDATES + GUARD_CANDIDATES {
                continue;
            }
            sampled += 1;
            let l = feat(left, w, f, y, x);
            let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
            for d in 0..positive {
                let c = dot(l, feat(right, w, f, y, x - d));
                lo = lo.min(c);
                hi = hi.max(c);
            }
            if hi - lo <= FLAT_RELATIVE_SPREAD * hi.abs().max(lo.abs()) {
                flat += 1;
                continue;
            }
            let best_negative = (GUARD_CANDIDATES + 1..=negative_n)
                .map(|d| dot(l, feat(right, w, f, y, x + d)))
                .fold(f32::NEG_INFINITY, f32::max);
            if best_negative > hi {
                negative += 1;
            }
        }
    }
    let textured = sampled - flat;
    MatchCheck {
        sampled_pixels: sampled,
        negative_fraction: if textured == 0 {
            0.0
        } else {
            negative as f32 / textured as f32
        },
        flat_fraction: if sampled == 0 {
            0.0
        } else {
            flat as f32 / sampled as f32
        },
        texture_ratio: 1.0,
    }
}

/// How well a disparity map is supported by the features: the mean correlation of each
/// quarter-grid pixel's left feature with the right feature at its disparity (linear between the
/// two neighbouring columns; pixels whose match falls outside the image are left out).
///
/// `disparity_quarter(y, x)` gives the disparity of quarter pixel `(y, x)` in quarter pixels.
/// Of two estimates of the same frame, the one with the higher support agrees better with the
/// images. 0 when no pixel counts.
pub fn support(
    left: &[f32],
    right: &[f32],
    h: usize,
    w: usize,
    channels: usize,
    disparity_quarter: impl Fn(usize, usize) -> f32,
) -> f32 {
    let f = channels;
    assert!(left.len() >= h * w * f && right.len() >= h * w * f);
    let (mut sum, mut n) = (0.0f64, 0usize);
    for y in 0..h {
        for x in 0..w {
            let xr = x as f32 - disparity_quarter(y, x);
            if !(xr >= 0.0 && xr <= (w - 1) as f32) {
                continue;
            }
            let x0 = (xr.floor() as usize).min(w - 1);
            let x1 = (x0 + 1).min(w - 1);
            let a = xr - x0 as f32;
            let l = feat(left, w, f, y, x);
            let c =
                (1.0 - a) * dot(l, feat(right, w, f, y, x0)) + a * dot(l, feat(right, w, f, y, x1));
            sum += f64::from(c);
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { (sum / n as f64) as f32 }
}

fn feat(map: &[f32], w: usize, f: usize, y: usize, x: usize) -> &[f32] {
    &map[(y * w + x) * f..(y * w + x + 1) * f]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Features of a textured row pattern, and the right view's features for a pair whose
    /// true disparity is `shift` (negative: the views exchanged).
    fn pair(h: usize, w: usize, f: usize, shift: isize) -> (Vec<f32>, Vec<f32>) {
        // splitmix64 of the coordinates: independent values per pixel and channel
        let value = |x: isize, y: usize, c: usize| {
            let mut z =
                ((x as u64) << 32 ^ (y as u64) << 8 ^ c as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        let mut l = vec![0.0; h * w * f];
        let mut r = vec![0.0; h * w * f];
        for y in 0..h {
            for x in 0..w {
                for c in 0..f {
                    l[(y * w + x) * f + c] = value(x as isize, y, c);
                    // right pixel x shows the left pixel x + shift
                    r[(y * w + x) * f + c] = value(x as isize + shift, y, c);
                }
            }
        }
        (l, r)
    }

    #[test]
    fn a_rectified_pair_matches_at_positive_disparities() {
        let (l, r) = pair(24, 64, 32, 5);
        let m = check_matches(&l, &r, 24, 64, 32, 16, 2);
        assert!(m.sampled_pixels > 100, "{m:?}");
        // the few pixels left of x = 5 have no true match among their candidates
        assert!(m.negative_fraction < 0.1, "{m:?}");
        assert_eq!(m.flat_fraction, 0.0);
    }

    #[test]
    fn exchanged_views_match_at_negative_disparities() {
        let (l, r) = pair(24, 64, 32, -9);
        let m = check_matches(&l, &r, 24, 64, 32, 16, 2);
        assert!(m.negative_fraction > 0.85, "{m:?}");
    }

    #[test]
    fn a_view_without_texture_is_flat() {
        let (l, _) = pair(24, 64, 8, 0);
        let r = vec![0.25; 24 * 64 * 8];
        let m = check_matches(&l, &r, 24, 64, 8, 16, 2);
        assert_eq!(m.flat_fraction, 1.0, "{m:?}");
        assert_eq!(m.negative_fraction, 0.0);
    }

    #[test]
    fn a_distant_scene_is_not_taken_for_exchanged_views() {
        // True disparity 0: the negative side's nearest candidates are left out.
        let (l, r) = pair(24, 64, 32, 0);
        assert_eq!(
            check_matches(&l, &r, 24, 64, 32, 16, 2).negative_fraction,
            0.0
        );
    }

    #[test]
    fn texture_is_the_mean_grey_difference_of_neighbours() {
        let (w, h) = (8, 2);
        let stripes: Vec<u8> = (0..w * h)
            .map(|i| if i % 2 == 0 { 10 } else { 50 })
            .collect();
        let img =
            crate::ImageRef::new(&stripes, w, h, w, crate::PixelFormat::Gray8).expect("image");
        assert!(
            (texture_px(img, 1) - 40.0).abs() < 0.5,
            "{}",
            texture_px(img, 1)
        );
        let flat = vec![128u8; w * h];
        let img = crate::ImageRef::new(&flat, w, h, w, crate::PixelFormat::Gray8).expect("image");
        assert_eq!(texture_px(img, 1), 0.0);
    }

    #[test]
    fn the_true_disparity_has_the_highest_support() {
        let (l, r) = pair(16, 48, 32, 5);
        let at = |d: f32| support(&l, &r, 16, 48, 32, |_, _| d);
        assert!(
            at(5.0) > at(4.0) && at(5.0) > at(6.0) && at(5.0) > at(0.0),
            "{} {} {}",
            at(4.0),
            at(5.0),
            at(6.0)
        );
        // Halfway between two candidates: the mean of their correlations.
        assert!((at(4.5) - 0.5 * (at(4.0) + at(5.0))).abs() < 0.05 * at(5.0).abs());
        assert_eq!(support(&l, &r, 16, 48, 32, |_, _| 1000.0), 0.0);
    }

    #[test]
    fn a_grid_too_small_samples_nothing() {
        let (l, r) = pair(4, 6, 2, 1);
        let m = check_matches(&l, &r, 4, 6, 2, 16, 1);
        assert_eq!(
            (m.sampled_pixels, m.negative_fraction, m.flat_fraction),
            (0, 0.0, 0.0)
        );
    }
}
