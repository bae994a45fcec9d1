//! Kernel throughput at the shapes the `fast` network runs at 1242x375 (quarter grid 94x312):
//! GFLOP/s of every ISA and of the naive reference, next to the fp32 ceiling measured in the same
//! run (independent AVX-512 / AVX2 FMA chains on one core). Single thread.
//!
//! `cargo run --release -p scv-bench --bin kernels [-- --quick]`

use std::time::Duration;

use scv_bench::median_time;
use scv_kernels::kernels::{self, Activation, Conv2d};
use scv_kernels::reference::{self, Map};
use scv_kernels::testing::Rng;
use scv_kernels::{Isa, ModelConfig};

struct Layer {
    name: &'static str,
    cis: Vec<usize>,
    co: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    act: Activation,
    addend: bool,
    /// Times the layer runs per cold frame (8 iterations).
    per_frame: usize,
}

/// Kernel throughput at the fast model's shapes (1242x375), every ISA and the naive reference,
/// next to the machine's fp32 ceiling measured in the same run.
#[derive(Debug, clap::Parser)]
struct Args {
    /// 3 timed runs per cell instead of 9.
    #[arg(long)]
    quick: bool,
    /// Only the rows whose name contains this (e.g. `splat`, `gru`, `cost`).
    #[arg(long)]
    only: Option<String>,
}

fn main() {
    let args = <Args as clap::Parser>::parse();
    let only = args.only;
    let wanted = |name: &str| only.as_deref().is_none_or(|o| name.contains(o));
    let reps = if args.quick { 3 } else { 9 };
    let c = ModelConfig::FAST;
    let (h2, w2, h, w) = (188, 624, 94, 312);
    let (hc, m) = (c.hidden_channels, c.motion_channels);
    use Activation::{None as Id, Relu, Sigmoid, Tanh};
    let l = |name, cis: &[usize], co, h, w, k, stride, act, addend, per_frame| Layer {
        name,
        cis: cis.to_vec(),
        co,
        h,
        w,
        k,
        stride,
        act,
        addend,
        per_frame,
    };
    let layers = vec![
        l(
            "enc.stem 3x3/2 3->16",
            &[3],
            16,
            2 * h2,
            2 * w2,
            3,
            2,
            Relu,
            false,
            2,
        ),
        l(
            "enc.down 3x3/2 16->32",
            &[16],
            32,
            h2,
            w2,
            3,
            2,
            Relu,
            false,
            2,
        ),
        l(
            "enc.res conv 3x3 32->32",
            &[32],
            32,
            h,
            w,
            3,
            1,
            Relu,
            true,
            4,
        ),
        l("enc.head 1x1 32->32", &[32], 32, h, w, 1, 1, Id, false, 2),
        l("upd.corr 1x1 45->32", &[45], 32, h, w, 1, 1, Relu, false, 8),
        l(
            "upd.motion 3x3 33->31",
            &[m, 1],
            m - 1,
            h,
            w,
            3,
            1,
            Relu,
            false,
            8,
        ),
        l(
            "upd.gru.zr 1x1 64->64",
            &[hc, m - 1, 1],
            2 * hc,
            h,
            w,
            1,
            1,
            Sigmoid,
            true,
            8,
        ),
        l(
            "upd.gru.q 1x1 64->32",
            &[hc, m - 1, 1],
            hc,
            h,
            w,
            1,
            1,
            Tanh,
            true,
            8,
        ),
        l(
            "upd.head1 3x3 32->16",
            &[hc],
            c.head_channels,
            h,
            w,
            3,
            1,
            Relu,
            false,
            8,
        ),
        l(
            "upd.head2 3x3 16->1",
            &[c.head_channels],
            1,
            h,
            w,
            3,
            1,
            Id,
            false,
            8,
        ),
        l(
            "up.conv1 3x3 32->32",
            &[hc],
            c.upsample_channels,
            h,
            w,
            3,
            1,
            Relu,
            false,
            1,
        ),
        l(
            "up.conv2 1x1 32->144",
            &[c.upsample_channels],
            144,
            h,
            w,
            1,
            1,
            Id,
            false,
            1,
        ),
    ];
    println!(
        "machine: {} threads available; single-thread kernels; fast model shapes at 1242x375",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let mut peaks = Vec::new();
    for isa in Isa::ALL {
        match peak_gflops(isa) {
            None => println!("SKIPPED: {isa} not available"),
            Some(best) => {
                println!("fp32 ceiling ({isa} FMA chains, 1 core): {best:.1} GFLOP/s");
                peaks.push((isa, best));
            }
        }
    }
    let ceiling = peaks.iter().map(|p| p.1).fold(0.0, f64::max);
    println!();
    println!(
        "| kernel | MFLOP | naive GFLOP/s | {} | best % of ceiling | ms/frame (best, 1 thread) |",
        Isa::available()
            .iter()
            .map(|i| format!("{i} GFLOP/s"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!(
        "|---|---|---|{}---|---|",
        "---|".repeat(Isa::available().len())
    );
    let mut rng = Rng::new(1);
    let mut frame_ms = 0.0;
    for layer in layers.iter().filter(|l| wanted(l.name)) {
        let ci: usize = layer.cis.iter().sum();
        let inputs: Vec<Vec<f32>> = layer
            .cis
            .iter()
            .map(|&c| rng.vec(c * layer.h * layer.w, 1.0))
            .collect();
        let weight: Vec<f32> = rng
            .vec(layer.co * ci * layer.k * layer.k, 1.0)
            .iter()
            .map(|v| v * 0.2)
            .collect();
        let bias = rng.vec(layer.co, 1.0);
        let mut p = Conv2d {
            inputs: inputs
                .iter()
                .zip(&layer.cis)
                .map(|(d, &c)| (d.as_slice(), c))
                .collect(),
            in_h: layer.h,
            in_w: layer.w,
            weight: &weight,
            bias: &bias,
            co: layer.co,
            k: layer.k,
            stride: layer.stride,
            act: layer.act,
            addend: None,
        };
        let (oh, ow) = p.out_size();
        let addend = rng.vec(oh * ow * layer.co, 1.0);
        if layer.addend {
            p.addend = Some(&addend);
        }
        let flops = 2.0 * p.macs() as f64;
        let engine_packing = kernels::pack(&p);
        // 3x3 stride-1 layers run as Winograd in the engine: the direct convolution is shown
        // above it as the baseline (same flop count, so GFLOP/s are direct-equivalent).
        let mut variants = Vec::new();
        if engine_packing.is_winograd() {
            variants.push((
                format!("{} direct", layer.name),
                kernels::pack_direct(&p),
                false,
            ));
            variants.push((format!("{} Winograd", layer.name), engine_packing, true));
        } else {
            variants.push((layer.name.to_owned(), engine_packing, true));
        }
        let mut out = vec![0.0; oh * ow * layer.co];
        let x = Map::cat(
            &inputs
                .iter()
                .zip(&layer.cis)
                .map(|(d, &c)| Map::from_hwc(c, layer.h, layer.w, d))
                .collect::<Vec<_>>()
                .iter()
                .collect::<Vec<_>>(),
        );
        let t_naive = median_time(1, || {
            std::hint::black_box(reference::conv2d(
                &x,
                &weight,
                &bias,
                layer.co,
                layer.k,
                layer.stride,
            ));
        });
        for (name, packed, in_engine) in &variants {
            let mut cols = Vec::new();
            let mut best = Duration::MAX;
            for isa in Isa::available() {
                let t = median_time(reps, || {
                    kernels::conv2d(isa, &p, packed, &mut out);
                    std::hint::black_box(&out);
                });
                best = best.min(t);
                cols.push(format!("{:.1}", flops / t.as_secs_f64() / 1e9));
            }
            let best_gf = flops / best.as_secs_f64() / 1e9;
            if *in_engine {
                frame_ms += best.as_secs_f64() * 1e3 * layer.per_frame as f64;
            }
            println!(
                "| {} | {:.0} | {:.2} | {} | {:.0}% | {:.2} x{} |",
                name,
                flops / 1e6,
                flops / t_naive.as_secs_f64() / 1e9,
                cols.join(" | "),
                100.0 * best_gf / ceiling,
                best.as_secs_f64() * 1e3,
                layer.per_frame
            );
        }
    }
    // Cost volume: dot products over 48 candidates + top-8.
    if wanted("cost") {
        let (f, dq, k) = (c.feature_channels, c.num_candidates(), c.top_k);
        let norm = |v: Vec<f32>| {
            let mut v = v;
            for px in v.chunks_mut(f) {
                let n = px.iter().map(|x| x * x).sum::<f32>().sqrt();
                px.iter_mut().for_each(|x| *x /= n);
            }
            v
        };
        let fl = norm(rng.vec(h * w * f, 1.0));
        let fr = norm(rng.vec(h * w * f, 1.0));
        let flops = 2.0 * (h * w * dq * f) as f64;
        let (ml, mr) = (Map::from_hwc(f, h, w, &fl), Map::from_hwc(f, h, w, &fr));
        let t_naive = median_time(1, || {
            std::hint::black_box(reference::cost_topk(&ml, &mr, dq, k, 10.0));
        });
        let mut tc = vec![0.0; h * w * k];
        let mut td = vec![0.0; h * w * k];
        let mut cols = Vec::new();
        let mut best = Duration::MAX;
        for isa in Isa::available() {
            let t = median_time(reps, || {
                kernels::cost_topk(isa, &fl, &fr, h, w, f, dq, k, 10.0, &mut tc, &mut td);
            });
            best = best.min(t);
            cols.push(format!("{:.1}", flops / t.as_secs_f64() / 1e9));
        }
        frame_ms += best.as_secs_f64() * 1e3;
        println!(
            "| cost volume dots+top-8 (48 cand.) | {:.0} | {:.2} | {} | {:.0}% | {:.2} x1 |",
            flops / 1e6,
            flops / t_naive.as_secs_f64() / 1e9,
            cols.join(" | "),
            100.0 * flops / best.as_secs_f64() / 1e9 / ceiling,
            best.as_secs_f64() * 1e3
        );
    }
    // Sparse displacement splat of the top-K (once per GRU iteration).
    if wanted("splat") || wanted("gru") {
        let (k, levels, radius) = (c.top_k, c.levels, c.radius);
        let cost = rng.vec(h * w * k, 1.0);
        let disp: Vec<f32> = rng
            .vec(h * w, 1.0)
            .iter()
            .map(|v| 24.0 + 20.0 * v)
            .collect();
        let cand: Vec<f32> = (0..h * w * k)
            .map(|i| disp[i / k] + 6.0 * cost[(i * 7) % (h * w * k)])
            .collect();
        // Per candidate and level: scale, floor, 2 weights, 2 products, 2 adds (~8 flops).
        let flops = 8.0 * (h * w * k * levels) as f64;
        let (mc, md) = (Map::from_hwc(k, h, w, &cost), Map::from_hwc(k, h, w, &cand));
        let mdisp = Map::from_hwc(1, h, w, &disp);
        let t_naive = median_time(1, || {
            std::hint::black_box(reference::splat(&mc, &md, &mdisp, radius, levels));
        });
        let mut out = vec![0.0; h * w * c.corr_channels()];
        let mut cols = Vec::new();
        let mut best = Duration::MAX;
        for isa in Isa::available() {
            let t = median_time(reps, || {
                kernels::splat(isa, &cost, &cand, &disp, k, levels, radius, &mut out);
                std::hint::black_box(&out);
            });
            best = best.min(t);
            cols.push(format!("{:.1}", flops / t.as_secs_f64() / 1e9));
        }
        frame_ms += best.as_secs_f64() * 1e3 * 8.0;
        println!(
            "| upd.splat top-8 x 5 levels (8 flop/term est.) | {:.0} | {:.2} | {} | {:.0}% | {:.2} x8 |",
            flops / 1e6,
            flops / t_naive.as_secs_f64() / 1e9,
            cols.join(" | "),
            100.0 * flops / best.as_secs_f64() / 1e9 / ceiling,
            best.as_secs_f64() * 1e3
        );
    }
    // Convex upsampling (9-way softmax + weighted sum per output pixel).
    if wanted("upsample") {
        let mask = rng.vec(h * w * 144, 1.0);
        let disp = rng.vec(h * w, 1.0);
        let (height, width) = (375, 1242);
        // Per output pixel: 9 exp (~15 flops each) + 9 max + 9 fma + 1 div, counted as 170 flops.
        let flops = 170.0 * (height * width) as f64;
        let dm = Map {
            c: 1,
            h,
            w,
            data: disp.clone(),
        };
        let mm = Map::from_hwc(144, h, w, &mask);
        let t_naive = median_time(1, || {
            std::hint::black_box(reference::convex_upsample(&mm, &dm, height, width));
        });
        let mut out = vec![0.0; height * width];
        let mut cols = Vec::new();
        let mut best = Duration::MAX;
        for isa in Isa::available() {
            let t = median_time(reps, || {
                kernels::convex_upsample(isa, &mask, &disp, h, w, height, width, &mut out);
            });
            best = best.min(t);
            cols.push(format!("{:.1}", flops / t.as_secs_f64() / 1e9));
        }
        frame_ms += best.as_secs_f64() * 1e3;
        println!(
            "| convex upsample (170 flop/px est.) | {:.0} | {:.2} | {} | {:.0}% | {:.2} x1 |",
            flops / 1e6,
            flops / t_naive.as_secs_f64() / 1e9,
            cols.join(" | "),
            100.0 * flops / best.as_secs_f64() / 1e9 / ceiling,
            best.as_secs_f64() * 1e3
        );
    }
    println!();
    println!(
        "sum of the kernels of one cold frame (8 iterations), best ISA, 1 thread: {frame_ms:.1} ms"
    );
    // The probe again: on a shared machine a disturbed first probe shows as a ceiling that
    // moved (and percentages over 100%); the table is only as good as the two agree.
    let again = Isa::available()
        .into_iter()
        .filter_map(peak_gflops)
        .fold(0.0, f64::max);
    println!(
        "fp32 ceiling re-measured after the table: {again:.1} GFLOP/s (the table used {ceiling:.1}{})",
        if (again - ceiling).abs() > 0.1 * ceiling {
            "; they differ by more than 10%: the machine was disturbed, rerun"
        } else {
            ""
        }
    );
}

/// Best of 15 runs of the FMA-chain probe for `isa` (GFLOP/s, one core), `None` if the CPU
/// lacks it.
fn peak_gflops(isa: Isa) -> Option<f64> {
    kernels::fma_peak(isa, 1000)?;
    (0..15)
        .filter_map(|_| kernels::fma_peak(isa, 20_000_000 / isa.lanes()))
        .map(|(f, s)| f / s / 1e9)
        .reduce(f64::max)
}
