//! JPEG encoding of logged input frames: the kernels crate's encoder on every ISA this CPU has,
//! side by side with the `jpeg-encoder` crate (its AVX2 path, chosen at run time), which the
//! daemon used before. Same image, same quality, colour as YCbCr 4:2:0 and grey; prints median
//! milliseconds per image, the ratio to `jpeg-encoder`, the file size, and the PSNR of each
//! decoded file against the input (decoded with the `image` crate). Single thread.
//!
//! `cargo run --release -p scv-bench --bin jpeg [-- --size 640x480 --reps 41 --quality 80]`

use clap::Parser;
use scv_bench::median_time;
use scv_client::protocol::PixelFormat as WirePixelFormat;
use scv_client::synthetic::SyntheticScene;
use scv_kernels::jpeg::JpegEncoder;
use scv_kernels::{ImageRef, Isa, PixelFormat};

#[derive(Parser)]
struct Args {
    /// Image size.
    #[arg(long, default_value = "640x480", value_parser = scv_bench::parse_size)]
    size: (usize, usize),
    /// Timed encodings per cell (the median is printed).
    #[arg(long, default_value_t = 41)]
    reps: usize,
    /// JPEG quality.
    #[arg(long, default_value_t = 80)]
    quality: u8,
}

/// PSNR (dB) of a decoded JPEG against the pixels it was made from (same channel count).
fn psnr(jpeg: &[u8], original: &[u8], channels: usize) -> anyhow::Result<f64> {
    let decoded = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)?;
    let pixels = if channels == 1 {
        decoded.to_luma8().into_raw()
    } else {
        decoded.to_rgb8().into_raw()
    };
    anyhow::ensure!(pixels.len() == original.len(), "decoded size differs");
    Ok(scv_kernels::testing::psnr_db(&pixels, original))
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (width, height) = args.size;
    let scene = SyntheticScene::new(u32::try_from(width)?, u32::try_from(height)?);
    let mut rgb = vec![0u8; width * height * 3];
    let mut right = rgb.clone();
    scene.render(3, WirePixelFormat::Rgb8, width * 3, &mut rgb, &mut right);
    let grey: Vec<u8> = rgb
        .chunks_exact(3)
        .map(|p| {
            let y = 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]);
            #[expect(
                clippy::cast_possible_truncation,
                clippy::cast_sign_loss,
                reason = "0..=255"
            )]
            let y = (y + 0.5) as u8;
            y
        })
        .collect();
    println!(
        "jpeg: {width}x{height} synthetic frame, quality {}, median of {} encodings, 1 thread",
        args.quality, args.reps
    );
    println!(
        "\n| image | encoder | ms per image | vs jpeg-encoder | bytes | PSNR dB |\n|---|---|---|---|---|---|"
    );
    for (name, pixels, format, channels) in [
        ("colour 4:2:0", &rgb, PixelFormat::Rgb8, 3),
        ("grey", &grey, PixelFormat::Gray8, 1),
    ] {
        let mut out = Vec::new();
        let baseline = median_time(args.reps, || {
            out.clear();
            let mut encoder = jpeg_encoder::Encoder::new(&mut out, args.quality);
            let color = if channels == 1 {
                jpeg_encoder::ColorType::Luma
            } else {
                encoder.set_sampling_factor(jpeg_encoder::SamplingFactor::R_4_2_0);
                jpeg_encoder::ColorType::Rgb
            };
            let (w16, h16) = (
                u16::try_from(width).unwrap_or(u16::MAX),
                u16::try_from(height).unwrap_or(u16::MAX),
            );
            if let Err(err) = encoder.encode(pixels, w16, h16, color) {
                eprintln!("jpeg-encoder failed: {err}");
            }
        });
        let base_ms = baseline.as_secs_f64() * 1e3;
        println!(
            "| {name} | jpeg-encoder 0.7 (AVX2) | {base_ms:.3} | 1.00x | {} | {:.2} |",
            out.len(),
            psnr(&out, pixels, channels)?
        );
        for isa in Isa::ALL {
            if !isa.is_available() {
                println!("| {name} | ours ({isa}) | skipped: not on this CPU | | | |");
                continue;
            }
            let image = ImageRef::new(pixels, width, height, width * channels, format)?;
            let mut encoder = JpegEncoder::with_isa(args.quality, isa)?;
            let mut out = Vec::new();
            let t = median_time(args.reps, || {
                out.clear();
                if let Err(err) = encoder.encode(image, &mut out) {
                    eprintln!("encoding failed: {err}");
                }
            });
            let ms = t.as_secs_f64() * 1e3;
            println!(
                "| {name} | ours ({isa}) | {ms:.3} | {:.2}x faster | {} | {:.2} |",
                base_ms / ms,
                out.len(),
                psnr(&out, pixels, channels)?
            );
        }
    }
    Ok(())
}
