//! Whole-frame time of the Rust engine (cold 8 iterations / warm 2 / warm 1), 1 and 2 threads, at
//! 640x480, 1242x375 and 1920x1080, with scratch and peak memory; then the sparse (top-K)
//! versus dense cost volume: memory and time.
//!
//! `cargo run --release -p scv-bench --bin frame [-- --reps 5 --model models/fast.safetensors]`

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use scv_kernels::testing::{Rng, synthetic_pair};
use scv_kernels::*;

/// Whole-frame benchmark of the Rust engine, then sparse vs dense cost volume.
#[derive(Debug, clap::Parser)]
struct Args {
    /// Timed runs per cell (the median is printed).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Weights file (default: the shipped fast model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Frame sizes, WIDTHxHEIGHT, comma separated.
    #[arg(long, value_delimiter = ',', value_parser = scv_bench::parse_size,
          default_value = "640x480,1242x375,1920x1080")]
    sizes: Vec<(usize, usize)>,
    /// Only the engine's Winograd 3x3 convolutions (default: also the direct baseline, side by
    /// side, with the ratios).
    #[arg(long)]
    no_baseline: bool,
}

fn median(mut v: Vec<Duration>) -> f64 {
    v.sort();
    v[v.len() / 2].as_secs_f64() * 1e3
}

/// `VmHWM` (peak resident set) of this process in MiB.
fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn main() -> anyhow::Result<()> {
    let Args {
        reps,
        model,
        sizes,
        no_baseline,
    } = <Args as clap::Parser>::parse();
    let convs: &[bool] = if no_baseline {
        &[false]
    } else {
        &[false, true]
    };
    let reps = reps.max(1);
    let model_path = model.unwrap_or_else(scv_bench::shipped_fast_model);
    let model = Arc::new(Model::load(&model_path)?);
    let isa = Isa::from_env_or_best()?;
    println!(
        "model {:?} ({}), isa {isa}, {reps} timed runs per cell (median), rss before engines {:.0} MiB",
        model.name(),
        model_path.display(),
        peak_rss_mib()
    );
    println!(
        "| size | threads | 3x3 conv | cold 8 ms | cold fps | warm 2 ms | warm fps | warm 1 ms | warm 1 fps | stages of a cold frame (enc/ctx/cost/iters/up ms) | scratch MiB |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let mut ratios = Vec::new();
    for &(w, h) in &sizes {
        let (l, r) = synthetic_pair(w, h, 20, 1);
        let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8)?;
        let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8)?;
        let mut out = vec![0f32; w * h];
        for (threads, &direct_convolutions) in [1, 2]
            .into_iter()
            .flat_map(|t| convs.iter().map(move |d| (t, d)))
        {
            let mut e = Engine::new(
                model.clone(),
                EngineOptions {
                    threads,
                    isa: Some(isa),
                    thread_name: "scv-bench".into(),
                    direct_convolutions,
                    // The network alone; the refinement after it has its own bench (`refine`).
                    refine_iters: 0,
                    ..Default::default()
                },
            )?;
            let cold = InferRequest {
                iters: 8,
                warm: WarmStart::Cold,
                capture: Capture::None,
                encoded_cost_iteration: 1,
            };
            let warm = InferRequest {
                iters: 2,
                warm: WarmStart::Previous,
                capture: Capture::None,
                encoded_cost_iteration: 1,
            };
            e.infer(left, right, &cold, &mut out)?;
            let mut tc = Vec::new();
            let mut last = None;
            for _ in 0..reps {
                let rep = e.infer(left, right, &cold, &mut out)?;
                tc.push(rep.timings.total);
                last = Some(rep.timings);
            }
            let mut tw = Vec::new();
            for _ in 0..reps {
                tw.push(e.infer(left, right, &warm, &mut out)?.timings.total);
            }
            let warm1 = InferRequest { iters: 1, ..warm };
            let mut tw1 = Vec::new();
            for _ in 0..reps {
                tw1.push(e.infer(left, right, &warm1, &mut out)?.timings.total);
            }
            let (c, wm, wm1) = (median(tc), median(tw), median(tw1));
            ratios.push((w, h, threads, c, wm, wm1));
            let st = last.unwrap_or_default();
            let ms = |d: Duration| d.as_secs_f64() * 1e3;
            println!(
                "| {w}x{h} | {threads} | {} | {c:.1} | {:.1} | {wm:.1} | {:.1} | {wm1:.1} | {:.1} | {:.1}/{:.1}/{:.1}/{:.1}/{:.1} | {:.1} |",
                if direct_convolutions {
                    "direct"
                } else {
                    "winograd"
                },
                1e3 / c,
                1e3 / wm,
                1e3 / wm1,
                ms(st.encode),
                ms(st.context),
                ms(st.cost_volume),
                ms(st.iterations),
                ms(st.upsample),
                e.scratch_bytes() as f64 / (1 << 20) as f64
            );
        }
    }
    if !no_baseline {
        println!("\nWinograd / direct time (same run; below 1 = Winograd faster):");
        for pair in ratios.chunks_exact(2) {
            let ((w, h, t, c, wm, wm1), (_, _, _, dc, dwm, dwm1)) = (pair[0], pair[1]);
            println!(
                "  {w}x{h} {t} thread(s): cold 8 {:.3}, warm 2 {:.3}, warm 1 {:.3}",
                c / dc,
                wm / dwm,
                wm1 / dwm1
            );
        }
    }
    println!("peak RSS of the whole run: {:.0} MiB", peak_rss_mib());
    sparse_vs_dense(model.config());
    Ok(())
}

/// Top-K volume plus the per-iteration sparse encoding, against a dense quarter-resolution
/// volume with a RAFT-style pyramid (average-pooled along disparity) and its per-iteration
/// lookup (linear interpolation at 2*radius+1 offsets per level). Both in plain Rust on one
/// thread; the dense volume uses the same dot products as the engine's kernel.
fn sparse_vs_dense(c: &ModelConfig) {
    let (h, w) = (94usize, 312usize);
    let (f, dq, k, levels, radius) = (
        c.feature_channels,
        c.num_candidates(),
        c.top_k,
        c.levels,
        c.radius,
    );
    let n = h * w;
    let mut rng = Rng::new(3);
    let mut feats = |n: usize| {
        let mut v: Vec<f32> = (0..n * f).map(|_| rng.uniform(-1.0, 1.0)).collect();
        for px in v.chunks_mut(f) {
            let s = px.iter().map(|x| x * x).sum::<f32>().sqrt();
            px.iter_mut().for_each(|x| *x /= s);
        }
        v
    };
    let fl = feats(n);
    let fr = feats(n);
    let isa = Isa::best();
    // Sparse: the engine's dot-product + top-K kernel.
    let mut tc = vec![0f32; n * k];
    let mut td = vec![0f32; n * k];
    let t = Instant::now();
    kernels::cost_topk(isa, &fl, &fr, h, w, f, dq, k, 10.0, &mut tc, &mut td);
    let sparse_build = t.elapsed();
    // Dense: every candidate stored, then the pyramid.
    let t = Instant::now();
    let mut vol = vec![0f32; n * dq];
    for y in 0..h {
        for x in 0..w {
            let l = &fl[(y * w + x) * f..][..f];
            let dst = &mut vol[(y * w + x) * dq..][..dq];
            for (d, o) in dst.iter_mut().enumerate().take(x + 1) {
                let r = &fr[(y * w + x - d) * f..][..f];
                *o = 10.0 * l.iter().zip(r).map(|(a, b)| a * b).sum::<f32>();
            }
        }
    }
    let mut pyramid = vec![vol];
    for _ in 1..levels {
        let prev = pyramid.last().map_or(&[][..], |v| v.as_slice());
        let pd = prev.len() / n;
        let nd = pd / 2;
        let mut next = vec![0f32; n * nd.max(1)];
        for p in 0..n {
            for d in 0..nd {
                next[p * nd + d] = 0.5 * (prev[p * pd + 2 * d] + prev[p * pd + 2 * d + 1]);
            }
        }
        pyramid.push(next);
    }
    let dense_build = t.elapsed();
    let dense_floats: usize = pyramid.iter().map(Vec::len).sum();
    // Per-iteration: sparse splat vs dense lookups, at a random current disparity.
    let disp: Vec<f32> = (0..n).map(|_| rng.uniform(0.0, dq as f32)).collect();
    let bins = 2 * radius + 1;
    let mut corr = vec![0f32; n * levels * bins];
    let t = Instant::now();
    for p in 0..n {
        let out = &mut corr[p * levels * bins..][..levels * bins];
        out.fill(0.0);
        for j in 0..k {
            let dd = td[p * k + j] - disp[p];
            let mut inv = 1.0;
            for l in 0..levels {
                let r = dd * inv;
                let t = r as i64;
                let b0 = if (t as f32) > r { t - 1 } else { t };
                let a = r - b0 as f32;
                for (b, wgt) in [(b0, 1.0 - a), (b0 + 1, a)] {
                    if b.unsigned_abs() as usize <= radius {
                        out[l * bins + (b + radius as i64) as usize] += wgt * tc[p * k + j];
                    }
                }
                inv *= 0.5;
            }
        }
    }
    let sparse_iter = t.elapsed();
    std::hint::black_box(&corr);
    let t = Instant::now();
    for p in 0..n {
        let out = &mut corr[p * levels * bins..][..levels * bins];
        for (l, lvl) in pyramid.iter().enumerate() {
            let pd = lvl.len() / n;
            let centre = disp[p] / (1 << l) as f32;
            for b in 0..bins {
                let pos = centre + b as f32 - radius as f32;
                let t = pos as i64 as f32;
                let i0 = if t > pos { t - 1.0 } else { t };
                let a = pos - i0;
                let at = |i: f32| {
                    if i >= 0.0 && (i as usize) < pd {
                        lvl[p * pd + i as usize]
                    } else {
                        0.0
                    }
                };
                out[l * bins + b] = (1.0 - a) * at(i0) + a * at(i0 + 1.0);
            }
        }
    }
    let dense_iter = t.elapsed();
    std::hint::black_box(&corr);
    let mib = |floats: usize| floats as f64 * 4.0 / (1 << 20) as f64;
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!();
    println!(
        "sparse vs dense cost volume, quarter grid {h}x{w} (1242x375), {dq} candidates, K={k}, {levels} levels, 1 thread:"
    );
    println!("| | memory MiB | build ms | per-iteration encoding/lookup ms |");
    println!("|---|---|---|---|");
    println!(
        "| sparse top-{k} (cost + disparity) | {:.2} | {:.1} | {:.2} |",
        mib(2 * n * k),
        ms(sparse_build),
        ms(sparse_iter)
    );
    println!(
        "| dense volume + {levels}-level pyramid | {:.2} | {:.1} | {:.2} |",
        mib(dense_floats),
        ms(dense_build),
        ms(dense_iter)
    );
}
