//! The map kernels on every ISA against per-pixel references written from their rules, and the
//! streaming copies against `copy_from_slice`.

use scv_kernels::Isa;
use scv_kernels::maps::{ErrorSums, MapError, MapKernels};

mod common;
use common::per_isa;

/// A deterministic mix of ordinary values and every special case the rules name.
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let special = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        0.0,
        -0.0,
        -1.5,
        1e-30,
        f32::MIN_POSITIVE,
        f32::MAX,
        0.5 / 64.0,
        1.5 / 64.0,
        1023.99,
        65535.0 / 64.0,
    ];
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|i| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            if i % 37 == 5 {
                special[(state % special.len() as u64) as usize]
            } else {
                (state >> 40) as f32 / (1u64 << 24) as f32 * scale
            }
        })
        .collect()
}

fn quantize_reference(v: f32, steps: f32) -> u16 {
    if !(v.is_finite() && v > 0.0) {
        return 0;
    }
    let x = (v * steps + 0.5).floor();
    if x >= 65535.0 { 65535 } else { x as u16 }
}

fn depth_reference(d: f32, focal_baseline: f32, steps_per_meter: f32) -> u16 {
    if !(d.is_finite() && d > 0.0) {
        return 0;
    }
    let steps = focal_baseline * steps_per_meter / d + 0.5;
    if steps.is_finite() && steps < 65535.0 {
        steps.floor() as u16
    } else {
        0
    }
}

per_isa!(quantize_matches_the_rule);
fn quantize_matches_the_rule(isa: Isa) {
    for n in [0, 1, 15, 16, 17, 1000, 640 * 48 + 3] {
        let v = values(n, n as u64 + 1, 1200.0);
        let expected: Vec<u16> = v.iter().map(|&x| quantize_reference(x, 64.0)).collect();
        let kernels = MapKernels::with_isa(isa);
        let mut out = vec![7u16; n];
        kernels.quantize_u16(&v, 64.0, &mut out).unwrap();
        for (i, (&o, &e)) in out.iter().zip(&expected).enumerate() {
            assert_eq!(o, e, "{isa}: n {n}, value {i} = {}", v[i]);
        }
    }
}

per_isa!(depth_matches_the_rule_for_every_stride_and_offset);
fn depth_matches_the_rule_for_every_stride_and_offset(isa: Isa) {
    let (focal_baseline, steps) = (0.54 * 720.0, 1000.0);
    for (width, rows) in [(1, 1), (7, 5), (16, 3), (33, 9), (640, 12)] {
        let d = values(width * rows, (width * 31 + rows) as u64, 200.0);
        for (stride, offset) in (1..=4).flat_map(|s| [(s, 0.0f32), (s, 3.5)]) {
            let (ow, oh) = (width.div_ceil(stride), rows.div_ceil(stride));
            let mut expected = Vec::new();
            for y in (0..rows).step_by(stride) {
                for x in (0..width).step_by(stride) {
                    expected.push(depth_reference(
                        d[y * width + x] - offset,
                        focal_baseline,
                        steps,
                    ));
                }
            }
            let mut out = vec![9u16; ow * oh];
            MapKernels::with_isa(isa)
                .depth_u16(&d, width, stride, focal_baseline, offset, steps, &mut out)
                .unwrap();
            assert_eq!(
                out, expected,
                "{isa}: {width}x{rows}, stride {stride}, offset {offset}"
            );
        }
    }
}

per_isa!(error_map_and_sums_match_the_rule);
fn error_map_and_sums_match_the_rule(isa: Isa) {
    let (steps, threshold) = (16.0, 2.0);
    for n in [0, 1, 15, 16, 17, 4095, 4096, 4097, 640 * 480] {
        // Errors near f32::MAX would overflow the f32 block sums (documented); 1e6 px stands in.
        let finite = |v: Vec<f32>| -> Vec<f32> {
            v.into_iter()
                .map(|x| if x == f32::MAX { 1e6 } else { x })
                .collect()
        };
        let d = finite(values(n, 3 + n as u64, 100.0));
        let mut gt = finite(values(n, 11 + n as u64, 100.0));
        // Most truths close to the estimate, so the error's full range is exercised.
        for (i, g) in gt.iter_mut().enumerate() {
            if i % 3 != 0 && g.is_finite() && d[i].is_finite() {
                *g = d[i] + (*g - 50.0) / 10.0;
            }
        }
        let mut expected = vec![0u8; n];
        let (mut sum, mut valid, mut bad) = (0.0f64, 0u64, 0u64);
        for i in 0..n {
            let (dv, gv) = (d[i], gt[i]);
            if gv.is_finite() && gv >= 0.0 && dv.is_finite() {
                let e = (dv - gv).abs();
                sum += f64::from(e);
                valid += 1;
                bad += u64::from(e > threshold);
                let q = (e * steps + 0.5).floor();
                expected[i] = if q >= 255.0 { 255 } else { q as u8 };
            }
        }
        let mut out = vec![3u8; n];
        let sums = MapKernels::with_isa(isa)
            .error_u8(&d, &gt, steps, threshold, &mut out)
            .unwrap();
        assert_eq!(out, expected, "{isa}: n {n}");
        assert_eq!((sums.valid, sums.bad), (valid, bad), "{isa}: n {n}");
        let tolerance = 1e-5 * sum.max(1.0);
        assert!(
            (sums.abs_error_sum_px - sum).abs() <= tolerance,
            "{isa}: n {n}: sum {} vs {sum}",
            sums.abs_error_sum_px
        );
    }
}

#[test]
fn mean_and_bad_fraction_need_valid_pixels() {
    assert_eq!(ErrorSums::default().mean_and_bad_fraction(), None);
    let sums = ErrorSums {
        abs_error_sum_px: 6.0,
        valid: 4,
        bad: 1,
    };
    assert_eq!(sums.mean_and_bad_fraction(), Some((1.5, 0.25)));
}

#[test]
fn wrong_lengths_are_refused_with_what_was_wrong() {
    let kernels = MapKernels::new();
    let err = kernels
        .quantize_u16(&[1.0; 10], 64.0, &mut [0; 9])
        .unwrap_err();
    assert_eq!(
        err,
        MapError::Length {
            what: "output",
            expected: 10,
            actual: 9
        }
    );
    assert_eq!(
        err.to_string(),
        "the output holds 9 values, but the map needs 10"
    );
    let err = kernels
        .error_u8(&[1.0; 10], &[1.0; 12], 16.0, 2.0, &mut [0; 10])
        .unwrap_err();
    assert_eq!(
        err.to_string(),
        "the ground truth holds 12 values, but the map needs 10"
    );
    let err = kernels
        .depth_u16(&[1.0; 10], 3, 1, 1.0, 0.0, 1000.0, &mut [0; 10])
        .unwrap_err();
    assert_eq!(
        err.to_string(),
        "a map of width 3 cannot hold 10 values in whole rows"
    );
    let err = kernels
        .depth_u16(&[1.0; 12], 4, 2, 1.0, 0.0, 1000.0, &mut [0; 5])
        .unwrap_err();
    assert_eq!(
        err,
        MapError::Length {
            what: "output",
            expected: 4,
            actual: 5
        }
    );
    assert!(
        kernels
            .depth_u16(&[], 0, 1, 1.0, 0.0, 1.0, &mut [])
            .is_err()
    );
}

per_isa!(streaming_copies_match_copy_from_slice_at_every_length_and_alignment);
fn streaming_copies_match_copy_from_slice_at_every_length_and_alignment(isa: Isa) {
    let bytes: Vec<u8> = (0..5000u32).map(|i| (i * 131 % 251) as u8).collect();
    let floats = values(3000, 9, 100.0);
    let maps = MapKernels::with_isa(isa);
    // Lengths around the 32- and 64-byte blocks, offsets that misalign source and
    // destination differently, and a frame-sized copy.
    let lengths = (0..200).chain([255, 256, 257, 1000, 4096, 4900]);
    for len in lengths {
        for (src_off, dst_off) in [(0, 0), (1, 0), (0, 3), (5, 17), (31, 1), (63, 62)] {
            let src = &bytes[src_off..src_off + len];
            let mut dst = vec![0xAAu8; len + 64];
            maps.copy_u8(src, &mut dst[dst_off..dst_off + len]).unwrap();
            assert_eq!(
                &dst[dst_off..dst_off + len],
                src,
                "{isa}: {len} bytes at +{src_off} -> +{dst_off}"
            );
            assert!(
                dst[..dst_off].iter().all(|&b| b == 0xAA),
                "{isa}: wrote before the destination"
            );
            assert!(
                dst[dst_off + len..].iter().all(|&b| b == 0xAA),
                "{isa}: wrote past the destination"
            );
        }
    }
    for (len, off) in [
        (0, 0),
        (1, 0),
        (15, 1),
        (16, 3),
        (17, 7),
        (1000, 5),
        (2990, 9),
    ] {
        let src = &floats[off..off + len];
        let mut dst = vec![0.0f32; len];
        maps.copy_f32(src, &mut dst).unwrap();
        // Bit for bit, NaNs included.
        assert!(
            src.iter()
                .zip(&dst)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{isa}: {len} f32"
        );
    }
    assert_eq!(
        maps.copy_f32(&floats[..4], &mut [0.0; 3]),
        Err(MapError::Length {
            what: "copy's destination",
            expected: 4,
            actual: 3
        })
    );
    assert!(maps.copy_u8(&bytes[..2], &mut [0; 5]).is_err());
}
