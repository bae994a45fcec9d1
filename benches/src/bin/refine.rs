//! The sub-pixel refinement (`scv_kernels::refine`, docs/model.md section 9): its time alone on
//! every ISA this CPU has, and the whole engine frame with it on (the default 3 steps) and off,
//! taken in one interleaved run (cold 8 iterations and warm 3), with the ratio: what the
//! refinement adds to a frame.
//!
//! `cargo run --release -p scv-bench --bin refine [-- --size 1242x375 --threads 2 --reps 21]`

use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;
use scv_kernels::refine::{DEFAULT_ITERS, Refiner};
use scv_kernels::testing::synthetic_pair;
use scv_kernels::*;

#[derive(Parser)]
struct Args {
    /// Frame size.
    #[arg(long, default_value = "1242x375", value_parser = scv_bench::parse_size)]
    size: (usize, usize),
    /// Engine threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Timed runs per cell (the median is printed).
    #[arg(long, default_value_t = 21)]
    reps: usize,
}

fn median_ms(mut v: Vec<Duration>) -> f64 {
    v.sort();
    v[v.len() / 2].as_secs_f64() * 1e3
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (w, h) = args.size;
    println!(
        "CPU: {}; best ISA {}; {w}x{h} RGB, {} threads, {} reps (medians)",
        scv_bench::cpu_model(),
        Isa::best(),
        args.threads,
        args.reps
    );
    let (l, r) = synthetic_pair(w, h, 3, 1);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8)?;
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build()?;
    let base: Vec<f32> = (0..w * h).map(|i| 20.0 + (i % 7) as f32 * 0.1).collect();

    println!("\nrefinement alone, {DEFAULT_ITERS} steps, the tiers interleaved:");
    println!("| ISA | ms | vs portable |");
    println!("|---|---|---|");
    let tiers: Vec<Isa> = [Isa::Scalar, Isa::Avx2Fma, Isa::Avx512]
        .into_iter()
        .filter(|isa| {
            let ok = isa.is_available();
            if !ok {
                println!("| {isa} | SKIPPED: not available on this CPU | |");
            }
            ok
        })
        .collect();
    let mut refiners: Vec<Refiner> = tiers.iter().map(|&isa| Refiner::new(isa)).collect();
    let mut times = vec![Vec::with_capacity(args.reps); tiers.len()];
    let mut d = base.clone();
    for rep in 0..args.reps + 1 {
        for (refiner, t_tier) in refiners.iter_mut().zip(&mut times) {
            d.copy_from_slice(&base);
            let t = Instant::now();
            pool.install(|| refiner.refine(left, right, &mut d, DEFAULT_ITERS, args.threads))?;
            if rep > 0 {
                t_tier.push(t.elapsed());
            }
        }
    }
    let medians: Vec<f64> = times.into_iter().map(median_ms).collect();
    for (isa, ms) in tiers.iter().zip(&medians) {
        println!("| {isa} | {ms:.2} | {:.2}x |", medians[0] / ms);
    }
    println!(
        "(buffers: {:.1} MiB for this size and thread count)",
        refiners[0].capacity_bytes() as f64 / f64::from(1u32 << 20)
    );

    let model = Arc::new(Model::load(scv_bench::shipped_fast_model())?);
    let engine = |refine_iters| {
        Engine::new(
            model.clone(),
            EngineOptions {
                threads: args.threads,
                thread_name: "scv-bench".into(),
                refine_iters,
                ..Default::default()
            },
        )
    };
    let (mut off, mut on) = (engine(0)?, engine(DEFAULT_ITERS)?);
    let mut out = vec![0f32; w * h];
    let request = |iters, warm| InferRequest {
        iters,
        warm,
        capture: Capture::None,
        encoded_cost_iteration: 1,
    };
    for e in [&mut off, &mut on] {
        e.infer(left, right, &request(8, WarmStart::Cold), &mut out)?;
    }
    println!(
        "\nwhole frame, shipped fast at input scale 1, ISA {}, interleaved:",
        on.isa()
    );
    println!("| frame | refinement off (ms) | on (ms) | on / off | refinement stage (ms) |");
    println!("|---|---|---|---|---|");
    for (label, iters, warm) in [
        ("cold 8", 8, WarmStart::Cold),
        ("warm 3", 3, WarmStart::Previous),
    ] {
        let (mut t_off, mut t_on, mut stage) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..args.reps {
            let t = Instant::now();
            off.infer(left, right, &request(iters, warm), &mut out)?;
            t_off.push(t.elapsed());
            let t = Instant::now();
            let report = on.infer(left, right, &request(iters, warm), &mut out)?;
            t_on.push(t.elapsed());
            stage.push(report.timings.refine);
        }
        let (a, b) = (median_ms(t_off), median_ms(t_on));
        println!(
            "| {label} | {a:.1} | {b:.1} | {:.3} | {:.2} |",
            b / a,
            median_ms(stage)
        );
    }
    Ok(())
}
