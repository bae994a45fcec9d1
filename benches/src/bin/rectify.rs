//! What rectification and reprojection add to a frame: the fixed-point remap of both raw images
//! (every ISA this CPU has), depth (f32 and u16 millimetres), the organised point cloud and the
//! confidence of the answer, on a rayon pool of `--threads`, beside the shipped model's warm
//! (2 iterations) and cold frame on the same pool; prints medians in milliseconds and each
//! stage's share of the warm frame, as one JSON line. `--maps-out DIR` writes the maps and the disparity it reprojects as `.npy`, so
//! that benches/rectify_vs_opencv.py can time `cv2.remap` / `cv2.reprojectImageTo3D` on the
//! same data, interleaved with this binary.
//!
//! The rig is KITTI-like: 1242x375, f = 721 px, baseline 0.54 m, plumb-bob distortion and a
//! small rectifying rotation per camera.
//!
//! `cargo run --release -p scv-bench --bin rectify [-- --threads 2 --reps 21]`

use std::path::PathBuf;
use std::sync::Arc;

use scv_bench::median_time;
use scv_kernels::rectify::{CameraModel, Distortion, RectifyMap, RemapPlan};
use scv_kernels::reproject::Reprojection;
use scv_kernels::testing::{Rng, synthetic_pair};
use scv_kernels::*;

#[derive(Debug, clap::Parser)]
struct Args {
    #[arg(long, default_value = "1242x375", value_parser = scv_bench::parse_size)]
    size: (usize, usize),
    /// Threads of the pool every stage runs on.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Timed runs per cell (the median is printed).
    #[arg(long, default_value_t = 21)]
    reps: usize,
    /// Weights file (default: the shipped fast model); `none` skips the network.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Write map_x/map_y of both cameras, the Q matrix and the disparity here as .npy.
    #[arg(long)]
    maps_out: Option<PathBuf>,
}

fn rot_y(a: f64) -> [[f64; 3]; 3] {
    [
        [a.cos(), 0.0, a.sin()],
        [0.0, 1.0, 0.0],
        [-a.sin(), 0.0, a.cos()],
    ]
}

fn npy(path: &std::path::Path, values: &[f32], shape: &[usize]) -> anyhow::Result<()> {
    let out = scv_client::npy::encode_f32(values, shape);
    std::fs::write(path, out)?;
    Ok(())
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() -> anyhow::Result<()> {
    let args = <Args as clap::Parser>::parse();
    let (w, h) = args.size;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .thread_name(|i| format!("scv-bench-{i}"))
        .build()?;
    let (f, b) = (721.5, 0.54);
    let camera = |fx: f64, cx: f64, k1: f64| CameraModel {
        fx_px: fx,
        fy_px: fx * 1.002,
        cx_px: cx,
        cy_px: h as f64 / 2.0 + 3.0,
        distortion: Distortion::RadialTangential([k1, 0.2, 0.001, -0.0007, -0.05, 0.0, 0.0, 0.0]),
    };
    let p = [
        [f, 0.0, w as f64 / 2.0],
        [0.0, f, h as f64 / 2.0],
        [0.0, 0.0, 1.0],
    ];
    let maps = [
        RectifyMap::new(
            &camera(740.0, w as f64 / 2.0 + 7.0, -0.37),
            &rot_y(0.004),
            &p,
            (w, h),
            (w, h),
        )?,
        RectifyMap::new(
            &camera(738.0, w as f64 / 2.0 - 5.0, -0.36),
            &rot_y(-0.004),
            &p,
            (w, h),
            (w, h),
        )?,
    ];
    let reprojection = Reprojection::from_rig(f, p[0][2], p[1][2], p[0][2], b)?;
    let (left, right) = synthetic_pair(w, h, 40, 5);
    // A disparity to reproject: 40 px with noise, some invalid values.
    let mut rng = Rng::new(5);
    let truth: Vec<f32> = (0..w * h)
        .map(|i| {
            if i % 97 == 0 {
                f32::NAN
            } else {
                40.0 + rng.uniform(-30.0, 30.0)
            }
        })
        .collect();
    let li = ImageRef::new(&left, w, h, 3 * w, PixelFormat::Rgb8)?;
    let ri = ImageRef::new(&right, w, h, 3 * w, PixelFormat::Rgb8)?;
    let plans = [
        RemapPlan::new(&maps[0], PixelFormat::Rgb8, 3 * w)?,
        RemapPlan::new(&maps[1], PixelFormat::Rgb8, 3 * w)?,
    ];
    let (mut lo, mut ro) = (vec![0u8; 3 * w * h], vec![0u8; 3 * w * h]);
    let mut fields = vec![
        format!("\"cpu\": {:?}", scv_bench::cpu_model()),
        format!("\"best_isa\": \"{}\"", Isa::best()),
        format!("\"size\": \"{w}x{h}\""),
        format!("\"threads\": {}", args.threads),
    ];
    let mut remap_best = f64::INFINITY;
    for isa in Isa::ALL {
        if !isa.is_available() {
            eprintln!("SKIPPED: ISA {isa} is not available on this CPU");
            continue;
        }
        let t = ms(median_time(args.reps, || {
            pool.install(|| {
                plans[0].remap(isa, &li, &mut lo).expect("remap");
                plans[1].remap(isa, &ri, &mut ro).expect("remap");
            })
        }));
        remap_best = remap_best.min(t);
        fields.push(format!("\"remap_pair_ms_{isa}\": {t:.3}"));
    }
    let plan_ms = ms(median_time(3, || {
        std::hint::black_box(RemapPlan::new(&maps[0], PixelFormat::Rgb8, 3 * w).expect("plan"));
    }));
    fields.push(format!("\"plan_one_camera_ms\": {plan_ms:.2}"));
    // Reprojection of a disparity (the synthetic truth) in row bands over the pool.
    let disparity = truth;
    let (mut depth, mut depth_mm, mut points) =
        (vec![0f32; w * h], vec![0u16; w * h], vec![0f32; 3 * w * h]);
    let band = 16;
    let stage = |name: &str, f: &mut dyn FnMut()| -> f64 {
        let t = ms(median_time(args.reps, f));
        eprintln!("{name}: {t:.3} ms");
        t
    };
    use rayon::prelude::*;
    let depth_ms = stage("depth", &mut || {
        pool.install(|| {
            depth
                .par_chunks_mut(w * band)
                .zip(disparity.par_chunks(w * band))
                .enumerate()
                .for_each(|(i, (o, d))| reprojection.depth(d, w, i * band, o).expect("depth"))
        })
    });
    let depth_mm_ms = stage("depth_mm", &mut || {
        pool.install(|| {
            depth_mm
                .par_chunks_mut(w * band)
                .zip(disparity.par_chunks(w * band))
                .enumerate()
                .for_each(|(i, (o, d))| {
                    reprojection
                        .depth_u16(d, w, i * band, 1000.0, o)
                        .expect("depth")
                })
        })
    });
    let points_ms = stage("points", &mut || {
        pool.install(|| {
            points
                .par_chunks_mut(3 * w * band)
                .zip(disparity.par_chunks(w * band))
                .enumerate()
                .for_each(|(i, (o, d))| reprojection.points(d, w, i * band, o).expect("points"))
        })
    });
    std::hint::black_box((&lo, &ro, &depth, &depth_mm, &points));
    fields.push(format!("\"depth_f32_ms\": {depth_ms:.3}"));
    fields.push(format!("\"depth_u16_ms\": {depth_mm_ms:.3}"));
    fields.push(format!("\"points_ms\": {points_ms:.3}"));
    let added = remap_best + depth_ms + depth_mm_ms + points_ms;
    fields.push(format!("\"added_ms\": {added:.3}"));
    let model_path = args.model.unwrap_or_else(scv_bench::shipped_fast_model);
    if model_path.as_os_str() != "none" {
        let model = Arc::new(Model::load(&model_path)?);
        let mut engine = Engine::new(
            model,
            EngineOptions {
                threads: args.threads,
                ..Default::default()
            },
        )?;
        let mut out = vec![0f32; w * h];
        let mut run = |iters: usize, warm: bool| {
            let request = InferRequest {
                iters,
                warm: if warm {
                    WarmStart::Previous
                } else {
                    WarmStart::Cold
                },
                capture: Capture::None,
                encoded_cost_iteration: 1,
            };
            engine.infer(li, ri, &request, &mut out).expect("infer");
        };
        let cold = ms(median_time(3.min(args.reps), || run(8, false)));
        let warm = ms(median_time(args.reps.min(9), || run(2, true)));
        // The confidence of the last frame's answer (its sparse cost volume is still in the
        // engine).
        let mut confidence = vec![0f32; w * h];
        let confidence_ms = stage("confidence", &mut || {
            engine
                .confidence(&out, w, h, &mut confidence)
                .expect("confidence")
        });
        std::hint::black_box(&confidence);
        let added = added + confidence_ms;
        fields.push(format!("\"confidence_ms\": {confidence_ms:.3}"));
        fields.push(format!("\"added_with_confidence_ms\": {added:.3}"));
        fields.push(format!("\"frame_cold8_ms\": {cold:.2}"));
        fields.push(format!("\"frame_warm2_ms\": {warm:.2}"));
        fields.push(format!("\"added_share_of_warm2\": {:.4}", added / warm));
        fields.push(format!("\"added_share_of_cold8\": {:.4}", added / cold));
    }
    if let Some(dir) = &args.maps_out {
        std::fs::create_dir_all(dir)?;
        for (side, m) in ["left", "right"].iter().zip(&maps) {
            npy(&dir.join(format!("{side}_map_x.npy")), m.map_x(), &[h, w])?;
            npy(&dir.join(format!("{side}_map_y.npy")), m.map_y(), &[h, w])?;
        }
        let q: Vec<f32> = reprojection
            .q()
            .iter()
            .flatten()
            .map(|&v| v as f32)
            .collect();
        npy(&dir.join("q.npy"), &q, &[4, 4])?;
        npy(&dir.join("disparity.npy"), &disparity, &[h, w])?;
        npy(&dir.join("points.npy"), &points, &[h, w, 3])?;
        image::RgbImage::from_raw(w as u32, h as u32, left.clone())
            .expect("size")
            .save(dir.join("left.png"))?;
        image::RgbImage::from_raw(w as u32, h as u32, lo.clone())
            .expect("size")
            .save(dir.join("left_rect.png"))?;
    }
    println!("{{{}}}", fields.join(", "));
    Ok(())
}
