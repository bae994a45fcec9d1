//! The JPEG encoder on every ISA tier: its transform against a naive DCT-II written from the
//! definition, the same bytes as the portable tier, and files that an independent decoder (the
//! `image` crate) reads back close to the input. A tier the machine lacks prints that it was
//! skipped.

use scv_kernels::jpeg::{JpegEncoder, JpegError, reference_block, transform_block_with};
use scv_kernels::testing::{Rng, psnr_db as psnr};
use scv_kernels::{ImageRef, Isa, PixelFormat};

mod common;
use common::per_isa;

/// A smooth pattern with texture and noise, like a camera frame.
fn test_image(width: usize, height: usize, channels: usize, seed: u64) -> Vec<u8> {
    let mut rng = Rng::new(seed);
    let mut out = Vec::with_capacity(width * height * channels);
    for y in 0..height {
        for x in 0..width {
            for c in 0..channels {
                #[expect(clippy::cast_precision_loss, reason = "small coordinates")]
                let (fx, fy, fc) = (x as f32, y as f32, c as f32);
                let v = 128.0
                    + 60.0 * (fx * 0.05 + fc).sin() * (fy * 0.07).cos()
                    + 30.0 * ((fx + fy) * 0.3).sin()
                    + rng.uniform(-8.0, 8.0);
                #[expect(
                    clippy::cast_possible_truncation,
                    clippy::cast_sign_loss,
                    reason = "clamped"
                )]
                out.push(v.clamp(0.0, 255.0) as u8);
            }
        }
    }
    out
}

per_isa!(transform_matches_the_dct_definition);
fn transform_matches_the_dct_definition(isa: Isa) {
    let mut rng = Rng::new(11);
    let mut mismatches = 0;
    for case in 0..300 {
        let mut block = [0f32; 64];
        for v in &mut block {
            *v = rng.uniform(-128.0, 127.0);
        }
        if case % 3 == 0 {
            // Smooth blocks too: few nonzero coefficients, as in real images.
            for (i, v) in block.iter_mut().enumerate() {
                #[expect(clippy::cast_precision_loss, reason = "i < 64")]
                let (x, y) = ((i % 8) as f32, (i / 8) as f32);
                *v = 40.0 * (0.3 * x).cos() - 20.0 * (0.2 * y).sin();
            }
        }
        for quality in [10, 50, 80, 95, 100] {
            for luma in [true, false] {
                let ours = transform_block_with(isa, &block, quality, luma);
                let naive = reference_block(&block, quality, luma);
                for (k, (&a, &b)) in ours.iter().zip(&naive).enumerate() {
                    // f32 against f64 may round a coefficient that sits on .5 the other way.
                    assert!(
                        (a - b).abs() <= 1,
                        "{isa}: case {case} q{quality} luma {luma}: coefficient {k}: {a} vs {b}"
                    );
                    mismatches += usize::from(a != b);
                }
            }
        }
    }
    // 300 blocks x 10 settings x 64 coefficients: off-by-one roundings stay rare.
    assert!(
        mismatches < 300,
        "{isa}: {mismatches} coefficients off by one"
    );
}

per_isa!(writes_the_same_bytes_as_the_portable_tier);
fn writes_the_same_bytes_as_the_portable_tier(isa: Isa) {
    for (format, channels) in [
        (PixelFormat::Rgb8, 3),
        (PixelFormat::Bgr8, 3),
        (PixelFormat::Gray8, 1),
    ] {
        // Odd sizes exercise the padding of the last MCU column and row.
        let (w, h) = (77, 45);
        let pixels = test_image(w, h, channels, 3);
        let image = ImageRef::new(&pixels, w, h, w * channels, format).unwrap();
        let mut expected = Vec::new();
        JpegEncoder::with_isa(80, Isa::Scalar)
            .unwrap()
            .encode(image, &mut expected)
            .unwrap();
        let mut encoder = JpegEncoder::with_isa(80, isa).unwrap();
        assert_eq!(encoder.isa(), isa);
        let mut out = Vec::new();
        encoder.encode(image, &mut out).unwrap();
        assert!(
            out == expected,
            "{isa} {format:?}: bytes differ from the portable code"
        );
    }
}

per_isa!(decodes_close_to_the_input_at_every_size_and_format);
fn decodes_close_to_the_input_at_every_size_and_format(isa: Isa) {
    for (w, h) in [(1, 1), (8, 8), (16, 16), (17, 9), (640, 480), (123, 37)] {
        for (format, channels) in [
            (PixelFormat::Rgb8, 3),
            (PixelFormat::Bgr8, 3),
            (PixelFormat::Gray8, 1),
        ] {
            let pixels = test_image(w, h, channels, 5);
            // A stride larger than the row: the encoder must read only the pixels.
            let stride = w * channels + 5;
            let mut padded = vec![0xAAu8; stride * h];
            for (dst, src) in padded.chunks_mut(stride).zip(pixels.chunks(w * channels)) {
                dst[..src.len()].copy_from_slice(src);
            }
            let image = ImageRef::new(&padded, w, h, stride, format).unwrap();
            let mut encoder = JpegEncoder::with_isa(90, isa).unwrap();
            let mut out = Vec::new();
            encoder.encode(image, &mut out).unwrap();
            // A second image through the same encoder must not depend on the first.
            let mut again = Vec::new();
            encoder.encode(image, &mut again).unwrap();
            assert!(
                out == again,
                "{isa} {w}x{h} {format:?}: encoder state leaked"
            );
            let decoded = image::load_from_memory_with_format(&out, image::ImageFormat::Jpeg)
                .unwrap_or_else(|e| panic!("{isa} {w}x{h} {format:?}: {e}"));
            assert_eq!(
                (decoded.width() as usize, decoded.height() as usize),
                (w, h)
            );
            let (decoded, original) = match format {
                PixelFormat::Gray8 => (decoded.to_luma8().into_raw(), pixels),
                PixelFormat::Rgb8 => (decoded.to_rgb8().into_raw(), pixels),
                PixelFormat::Bgr8 => {
                    // Decoded as RGB: swap the input to compare.
                    let rgb: Vec<u8> = pixels
                        .chunks_exact(3)
                        .flat_map(|p| [p[2], p[1], p[0]])
                        .collect();
                    (decoded.to_rgb8().into_raw(), rgb)
                }
            };
            let db = psnr(&decoded, &original);
            // Quality 90; colour loses more to the 4:2:0 subsampling of this test pattern.
            let floor = if channels == 1 { 36.0 } else { 28.0 };
            assert!(db > floor, "{isa} {w}x{h} {format:?}: PSNR {db:.1} dB");
        }
    }
}

#[test]
fn quality_orders_size_and_fidelity() {
    let (w, h) = (160, 120);
    let pixels = test_image(w, h, 3, 9);
    let image = ImageRef::new(&pixels, w, h, w * 3, PixelFormat::Rgb8).unwrap();
    let mut last: Option<(usize, f64)> = None;
    for quality in [20, 50, 80, 95] {
        let mut out = Vec::new();
        JpegEncoder::new(quality)
            .unwrap()
            .encode(image, &mut out)
            .unwrap();
        let decoded = image::load_from_memory_with_format(&out, image::ImageFormat::Jpeg)
            .unwrap()
            .to_rgb8()
            .into_raw();
        let db = psnr(&decoded, &pixels);
        if let Some((size, prev_db)) = last {
            assert!(out.len() > size, "quality {quality}: {} bytes", out.len());
            assert!(db > prev_db, "quality {quality}: {db:.2} dB");
        }
        last = Some((out.len(), db));
    }
}

#[test]
fn refuses_what_jpeg_cannot_hold() {
    assert_eq!(
        JpegEncoder::new(0).err(),
        Some(JpegError::Quality { quality: 0 })
    );
    assert!(JpegEncoder::new(101).is_err());
    let wide = vec![0u8; 70_000];
    let image = ImageRef::new(&wide, 70_000, 1, 70_000, PixelFormat::Gray8).unwrap();
    let err = JpegEncoder::new(80)
        .unwrap()
        .encode(image, &mut Vec::new())
        .unwrap_err();
    assert_eq!(
        err,
        JpegError::TooLarge {
            width: 70_000,
            height: 1
        }
    );
    assert!(err.to_string().contains("70000x1"), "{err}");
}
