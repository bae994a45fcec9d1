//! The maps the daemon logs every frame (`scv_kernels::maps`): quantised disparity, depth at a
//! stride, and the error map with its sums, on every ISA this CPU has, side by side with a
//! plain per-pixel loop written from the same rules and compiled for the baseline target (what
//! the daemon ran before). Output buffers are allocated once, so this is the arithmetic alone;
//! prints median microseconds per map and the ratio to the plain loop. Single thread.
//!
//! `cargo run --release -p scv-bench --bin maps [-- --size 640x480 --reps 101]`

use clap::Parser;
use scv_bench::median_time;
use scv_kernels::Isa;
use scv_kernels::maps::MapKernels;

#[derive(Parser)]
struct Args {
    /// Map size.
    #[arg(long, default_value = "640x480", value_parser = scv_bench::parse_size)]
    size: (usize, usize),
    /// Timed runs per cell (the median is printed).
    #[arg(long, default_value_t = 101)]
    reps: usize,
}

const DISPARITY_STEPS_PER_PX: f32 = 256.0;
const DEPTH_STEPS_PER_METER: f32 = 1000.0;
const FOCAL_BASELINE_PX_M: f32 = 0.54 * 720.0;
const ERROR_STEPS_PER_PX: f32 = 16.0;
const BAD_THRESHOLD_PX: f32 = 2.0;
const DEPTH_STRIDE: usize = 2;

fn plain_quantize(values: &[f32], out: &mut [u16]) {
    for (o, &v) in out.iter_mut().zip(values) {
        *o = if v.is_finite() && v > 0.0 {
            (v * DISPARITY_STEPS_PER_PX + 0.5) as u16
        } else {
            0
        };
    }
}

fn plain_depth(disparity: &[f32], width: usize, out: &mut [u16]) {
    let out_w = width.div_ceil(DEPTH_STRIDE);
    for (out_row, row) in out
        .chunks_exact_mut(out_w)
        .zip(disparity.chunks_exact(width).step_by(DEPTH_STRIDE))
    {
        for (o, &d) in out_row.iter_mut().zip(row.iter().step_by(DEPTH_STRIDE)) {
            let mm = FOCAL_BASELINE_PX_M * DEPTH_STEPS_PER_METER / d + 0.5;
            *o = if d.is_finite() && d > 0.0 && mm < 65535.0 {
                mm as u16
            } else {
                0
            };
        }
    }
}

fn plain_error(disparity: &[f32], truth: &[f32], out: &mut [u8]) -> (f64, u64, u64) {
    let (mut sum, mut valid, mut bad) = (0.0f64, 0u64, 0u64);
    for ((o, &d), &g) in out.iter_mut().zip(disparity).zip(truth) {
        let ok = g.is_finite() && g >= 0.0 && d.is_finite();
        let e = if ok { (d - g).abs() } else { 0.0 };
        sum += f64::from(e);
        valid += u64::from(ok);
        bad += u64::from(e > BAD_THRESHOLD_PX);
        *o = (e * ERROR_STEPS_PER_PX + 0.5) as u8;
    }
    (sum, valid, bad)
}

/// One table row: median microseconds of the plain loop, then of the kernels on every ISA
/// this CPU has, with the ratio to the plain loop. Both write into `out`, which outlives the
/// timing and is read by `black_box` (the work cannot be dropped).
fn print_row<O: ?Sized>(
    name: &str,
    reps: usize,
    out: &mut O,
    mut plain: impl FnMut(&mut O),
    mut kernel: impl FnMut(&MapKernels, &mut O),
) {
    let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
    let base = us(median_time(reps, || {
        plain(out);
        std::hint::black_box(&*out);
    }));
    let mut cells = vec![format!("{base:.0}")];
    for isa in Isa::available() {
        let kernels = MapKernels::with_isa(isa);
        let t = us(median_time(reps, || {
            kernel(&kernels, out);
            std::hint::black_box(&*out);
        }));
        cells.push(format!("{t:.0} ({:.1}x)", base / t));
    }
    println!("| {name} | {} |", cells.join(" | "));
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let (width, height) = args.size;
    let n = width * height;
    let disparity: Vec<f32> = (0..n)
        .map(|i| 5.0 + ((i * 7919) % 10007) as f32 / 100.0)
        .collect();
    let truth: Vec<f32> = disparity
        .iter()
        .enumerate()
        .map(|(i, d)| {
            if i % 17 == 0 {
                f32::NAN
            } else {
                d + ((i % 13) as f32 - 6.0) / 2.0
            }
        })
        .collect();
    let depth_len = width.div_ceil(DEPTH_STRIDE) * height.div_ceil(DEPTH_STRIDE);
    let (mut q, mut depth, mut error) = (vec![0u16; n], vec![0u16; depth_len], vec![0u8; n]);

    println!(
        "maps: {width}x{height} disparity, median of {} runs, 1 thread, microseconds per map\n",
        args.reps
    );
    println!("| map | plain loop | {} |", {
        let names: Vec<String> = Isa::available()
            .iter()
            .map(|isa| format!("kernels ({isa})"))
            .collect();
        names.join(" | ")
    });
    println!("|---|---|{}", "---|".repeat(Isa::available().len()));
    print_row(
        "disparity u16",
        args.reps,
        &mut q[..],
        |q| plain_quantize(&disparity, q),
        |k, q| {
            k.quantize_u16(&disparity, DISPARITY_STEPS_PER_PX, q).ok();
        },
    );
    print_row(
        &format!("depth u16, stride {DEPTH_STRIDE}"),
        args.reps,
        &mut depth[..],
        |depth| plain_depth(&disparity, width, depth),
        |k, depth| {
            let (f_b, steps) = (FOCAL_BASELINE_PX_M, DEPTH_STEPS_PER_METER);
            k.depth_u16(&disparity, width, DEPTH_STRIDE, f_b, 0.0, steps, depth)
                .ok();
        },
    );
    let mut sums = None;
    print_row(
        "error u8 + sums",
        args.reps,
        &mut error[..],
        |error| {
            std::hint::black_box(plain_error(&disparity, &truth, error));
        },
        |k, error| {
            let steps = ERROR_STEPS_PER_PX;
            sums = k
                .error_u8(&disparity, &truth, steps, BAD_THRESHOLD_PX, error)
                .ok();
            std::hint::black_box(&sums);
        },
    );
    Ok(())
}
