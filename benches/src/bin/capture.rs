//! What capturing the network's internals costs a frame: warm frames of the shipped `fast`
//! model at its serving scale with `Capture::None`, `Capture::Matching` (what the daemon logs to
//! Rerun on its internals frames) and `Capture::All` (every tensor of the reference trace),
//! interleaved frame by frame so that the host's drift falls on all three alike. Prints the median
//! frame time of each and the extra time over `None`.
//!
//! `cargo run --release -p scv-bench --bin capture [-- --size 640x480 --reps 31 --threads 0]`

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context as _;
use clap::Parser;
use scv_client::protocol::PixelFormat as WirePixelFormat;
use scv_client::synthetic::SyntheticScene;
use scv_kernels::{
    Capture, Engine, EngineOptions, ImageRef, InferRequest, Model, PixelFormat, WarmStart,
};

#[derive(Parser)]
struct Args {
    /// Frame size.
    #[arg(long, default_value = "640x480", value_parser = scv_bench::parse_size)]
    size: (usize, usize),
    /// Timed frames per capture level (the median is printed).
    #[arg(long, default_value_t = 31)]
    reps: usize,
    /// Engine threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Iterations of each warm frame.
    #[arg(long, default_value_t = 3)]
    iters: usize,
}

const LEVELS: [(Capture, &str); 3] = [
    (Capture::None, "none"),
    (Capture::Matching, "matching"),
    (Capture::All, "all"),
];

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (width, height) = args.size;
    let path = scv_bench::shipped_fast_model();
    let model =
        Arc::new(Model::load(&path).with_context(|| format!("loading {}", path.display()))?);
    let input_scale = model.input_scale();
    let mut engine = Engine::new(
        model,
        EngineOptions {
            threads: args.threads,
            input_scale,
            thread_name: "scv-capture-bench".to_owned(),
            ..Default::default()
        },
    )?;
    let scene = SyntheticScene::new(u32::try_from(width)?, u32::try_from(height)?);
    let stride = width * 3;
    let mut left = vec![0u8; stride * height];
    let mut right = vec![0u8; stride * height];
    scene.render(0, WirePixelFormat::Rgb8, stride, &mut left, &mut right);
    let left = ImageRef::new(&left, width, height, stride, PixelFormat::Rgb8)?;
    let right = ImageRef::new(&right, width, height, stride, PixelFormat::Rgb8)?;
    let mut out = vec![0f32; width * height];
    let cold = InferRequest {
        iters: 8,
        warm: WarmStart::Cold,
        capture: Capture::None,
        encoded_cost_iteration: 1,
    };
    engine.infer(left, right, &cold, &mut out)?;
    let mut times: Vec<Vec<Duration>> = LEVELS.iter().map(|_| Vec::new()).collect();
    let mut megabytes = [0.0f64; 3];
    // One untimed round first: the capture buffers are allocated on their first use.
    for rep in 0..=args.reps {
        for (i, &(capture, _)) in LEVELS.iter().enumerate() {
            let request = InferRequest {
                iters: args.iters,
                warm: WarmStart::Previous,
                capture,
                encoded_cost_iteration: 1,
            };
            let report = engine.infer(left, right, &request, &mut out)?;
            if rep > 0 {
                times[i].push(report.timings.total);
            }
            if let Some(int) = engine.internals() {
                let floats = int.tensors().iter().map(|(_, v)| v.len()).sum::<usize>()
                    + int.disp_iters.iter().map(Vec::len).sum::<usize>();
                #[expect(clippy::cast_precision_loss, reason = "tensor sizes are small")]
                let mb = floats as f64 * 4.0 / 1e6;
                megabytes[i] = mb;
            }
        }
    }
    println!(
        "capture: {width}x{height}, {} at input scale {input_scale}, isa {}, {} threads, warm {} \
         iterations, {} frames per level, interleaved",
        path.display(),
        engine.isa().name(),
        engine.threads(),
        args.iters,
        args.reps,
    );
    println!();
    println!("| capture | copied MB | frame ms (median) | extra ms vs none |");
    println!("|---|---|---|---|");
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    let medians: Vec<f64> = times
        .iter_mut()
        .map(|t| {
            t.sort_unstable();
            ms(t[t.len() / 2])
        })
        .collect();
    for (i, &(_, name)) in LEVELS.iter().enumerate() {
        println!(
            "| {name} | {:.1} | {:.2} | {:+.2} |",
            megabytes[i],
            medians[i],
            medians[i] - medians[0]
        );
    }
    Ok(())
}
