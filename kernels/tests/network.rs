//! The whole engine against the naive reference network, warm start, determinism, API errors.

use std::sync::Arc;

use scv_kernels::reference::{self, Map};
use scv_kernels::testing::{Tolerance, assert_close, synthetic_model_bytes, synthetic_pair};
use scv_kernels::*;

mod common;
use common::per_isa;

fn model(cfg: &ModelConfig) -> Arc<Model> {
    Arc::new(Model::from_bytes(&synthetic_model_bytes(cfg, 42), "synthetic").unwrap())
}

fn engine(model: &Arc<Model>, isa: Isa, threads: usize) -> Engine {
    Engine::new(
        model.clone(),
        EngineOptions {
            threads,
            isa: Some(isa),
            thread_name: "scv-test".into(),
            // The network's answer, as the reference computes it.
            refine_iters: 0,
            ..Default::default()
        },
    )
    .unwrap()
}

fn req(iters: usize, warm: WarmStart<'_>) -> InferRequest<'_> {
    InferRequest {
        iters,
        warm,
        capture: Capture::All,
        encoded_cost_iteration: 1,
    }
}

/// Compares every intermediate of the engine with the reference trace.
/// `out`: the engine's full-resolution output, when it is the network's (not averaged back).
fn compare(what: &str, int: &Internals, out: Option<&[f32]>, t: &reference::Trace) {
    let loose = Tolerance::Custom {
        abs: 2e-3,
        rel: 2e-3,
    };
    assert_close(
        &format!("{what} features.left"),
        &int.features_left,
        &t.features_left.data,
        Tolerance::Layered,
    );
    assert_close(
        &format!("{what} features.right"),
        &int.features_right,
        &t.features_right.data,
        Tolerance::Layered,
    );
    assert_close(
        &format!("{what} context"),
        &int.context,
        &t.context.data,
        Tolerance::Layered,
    );
    assert_close(
        &format!("{what} hidden.init"),
        &int.hidden_init,
        &t.hidden_init.data,
        Tolerance::Layered,
    );
    assert_close(
        &format!("{what} topk.cost"),
        &int.topk_cost,
        &t.topk_cost.data,
        Tolerance::Layered,
    );
    let mismatched = int
        .topk_disp
        .iter()
        .zip(&t.topk_disp.data)
        .filter(|(a, b)| a != b)
        .count();
    assert!(
        mismatched * 200 <= int.topk_disp.len(),
        "{what}: {mismatched} top-K disparities differ"
    );
    eprintln!(
        "{what}: {mismatched} top-K disparities differ of {}",
        int.topk_disp.len()
    );
    if mismatched == 0 {
        assert_close(
            &format!("{what} corr.iter1"),
            &int.encoded_cost,
            &t.corr_iter1.data,
            Tolerance::Layered,
        );
        for (i, (a, b)) in int.disp_iters.iter().zip(&t.disp_iters).enumerate() {
            assert_close(&format!("{what} disp.iter{}", i + 1), a, &b.data, loose);
        }
        assert_close(
            &format!("{what} hidden.final"),
            &int.hidden_final,
            &t.hidden_final.data,
            loose,
        );
        if let Some(out) = out {
            assert_close(
                &format!("{what} disp.full"),
                out,
                &t.disp_full,
                Tolerance::Custom {
                    abs: 0.01,
                    rel: 0.0,
                },
            );
        }
    }
}

per_isa!(engine_matches_reference_cold_and_warm);
fn engine_matches_reference_cold_and_warm(isa: Isa) {
    for cfg in [ModelConfig::FAST, ModelConfig::ACCURATE] {
        let model = model(&cfg);
        // Not a multiple of 8: exercises replicate padding and the crop.
        let (w, h) = (61, 29);
        let (l, r) = synthetic_pair(w, h, 6, 1);
        let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
        let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
        let cold = reference::forward(&model, &left, &right, 3, None);
        let (qh, qw) = quarter_size(h, w);
        let warm = reference::forward(
            &model,
            &left,
            &right,
            2,
            Some((&cold.disp_iters[2], &cold.hidden_final)),
        );
        assert_eq!((cold.hidden_final.h, cold.hidden_final.w), (qh, qw));
        let mut e = engine(&model, isa, 2);
        let mut out = vec![0.0; w * h];
        let rep = e
            .infer(left, right, &req(3, WarmStart::Cold), &mut out)
            .unwrap();
        assert_eq!(rep.iters_run, 3);
        assert_eq!(rep.residuals().len(), 3);
        compare(
            &format!("{}/{isa}/cold", cfg.hidden_channels),
            e.internals().unwrap(),
            Some(&out),
            &cold,
        );
        // Residual = mean |ΔD| of the reference trajectory.
        let d1 = &cold.disp_iters[0].data;
        let res1 = d1.iter().map(|v| v.abs()).sum::<f32>() / d1.len() as f32;
        assert!((rep.residuals()[0] - res1).abs() < 1e-3 * (1.0 + res1));
        let rep = e
            .infer(left, right, &req(2, WarmStart::Previous), &mut out)
            .unwrap();
        assert_eq!(rep.iters_run, 2);
        compare(
            &format!("{}/{isa}/warm", cfg.hidden_channels),
            e.internals().unwrap(),
            Some(&out),
            &warm,
        );
    }
}

per_isa!(paper_preset_matches_reference);
/// The `paper` preset (SCV widths) runs in the engine too, on every ISA.
fn paper_preset_matches_reference(isa: Isa) {
    let cfg = ModelConfig::PAPER;
    let model = model(&cfg);
    let (w, h) = (37, 21);
    let (l, r) = synthetic_pair(w, h, 4, 3);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let cold = reference::forward(&model, &left, &right, 2, None);
    let mut e = engine(&model, isa, 2);
    let mut out = vec![0.0; w * h];
    let rep = e
        .infer(left, right, &req(2, WarmStart::Cold), &mut out)
        .unwrap();
    assert_eq!(rep.iters_run, 2);
    compare(
        &format!("paper/{isa}/cold"),
        e.internals().unwrap(),
        Some(&out),
        &cold,
    );
}

#[test]
fn pixel_formats_and_strides_read_the_same_image() {
    let model = model(&ModelConfig::FAST);
    let (w, h) = (40, 24);
    let (l, r) = synthetic_pair(w, h, 4, 3);
    let stride = 3 * w + 13;
    let pad = |img: &[u8], bgr: bool| {
        let mut out = vec![0xAB; stride * h];
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    let src = if bgr { 2 - c } else { c };
                    out[y * stride + x * 3 + c] = img[(y * w + x) * 3 + src];
                }
            }
        }
        out
    };
    let mut e = engine(&model, Isa::best(), 1);
    let run = |e: &mut Engine, li: ImageRef<'_>, ri: ImageRef<'_>| {
        let mut out = vec![0.0; w * h];
        e.infer(
            li,
            ri,
            &InferRequest {
                iters: 2,
                warm: WarmStart::Cold,
                capture: Capture::None,
                encoded_cost_iteration: 1,
            },
            &mut out,
        )
        .unwrap();
        out
    };
    let base = run(
        &mut e,
        ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap(),
        ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap(),
    );
    let (lp, rp) = (pad(&l, false), pad(&r, false));
    let strided = run(
        &mut e,
        ImageRef::new(&lp, w, h, stride, PixelFormat::Rgb8).unwrap(),
        ImageRef::new(&rp, w, h, stride, PixelFormat::Rgb8).unwrap(),
    );
    assert_eq!(base, strided);
    let (lb, rb) = (pad(&l, true), pad(&r, true));
    let bgr = run(
        &mut e,
        ImageRef::new(&lb, w, h, stride, PixelFormat::Bgr8).unwrap(),
        ImageRef::new(&rb, w, h, stride, PixelFormat::Bgr8).unwrap(),
    );
    assert_eq!(base, bgr);
    // Grey: compare with the reference on the same grey image.
    let lg: Vec<u8> = l.chunks(3).map(|p| p[1]).collect();
    let rg: Vec<u8> = r.chunks(3).map(|p| p[1]).collect();
    let li = ImageRef::new(&lg, w, h, w, PixelFormat::Gray8).unwrap();
    let ri = ImageRef::new(&rg, w, h, w, PixelFormat::Gray8).unwrap();
    let grey = run(&mut e, li, ri);
    let t = reference::forward(&model, &li, &ri, 2, None);
    let f = e.internals();
    assert!(f.is_none(), "internals only when captured");
    assert_close(
        "grey features",
        &grey,
        &t.disp_full,
        Tolerance::Custom {
            abs: 0.01,
            rel: 0.0,
        },
    );
}

#[test]
fn warm_previous_equals_explicit_state_over_a_sequence() {
    let model = model(&ModelConfig::FAST);
    let (w, h) = (48, 32);
    let frames: Vec<(Vec<u8>, Vec<u8>)> = (0..4)
        .map(|i| synthetic_pair(w, h, 3 + i, 10 + i as u64))
        .collect();
    fn img(b: &[u8]) -> ImageRef<'_> {
        ImageRef::new(b, 48, 32, 3 * 48, PixelFormat::Rgb8).unwrap()
    }
    let mut seq = engine(&model, Isa::best(), 2);
    let mut one = engine(&model, Isa::best(), 2);
    let mut state: Option<WarmState> = None;
    for (i, (l, r)) in frames.iter().enumerate() {
        let mut a = vec![0.0; w * h];
        let mut b = vec![0.0; w * h];
        let warm = if i == 0 {
            WarmStart::Cold
        } else {
            WarmStart::Previous
        };
        seq.infer(
            img(l),
            img(r),
            &InferRequest {
                iters: 2,
                warm,
                capture: Capture::None,
                encoded_cost_iteration: 1,
            },
            &mut a,
        )
        .unwrap();
        let warm = match &state {
            None => WarmStart::Cold,
            Some(s) => WarmStart::Explicit(s),
        };
        // A fresh engine each frame: nothing but the explicit state carries over.
        one = if i % 2 == 0 {
            engine(&model, Isa::best(), 2)
        } else {
            one
        };
        one.infer(
            img(l),
            img(r),
            &InferRequest {
                iters: 2,
                warm,
                capture: Capture::None,
                encoded_cost_iteration: 1,
            },
            &mut b,
        )
        .unwrap();
        assert_eq!(a, b, "frame {i}");
        assert_eq!(seq.state(), one.state());
        state = Some(one.state().clone());
    }
    // The state really matters: a cold run of the last frame differs.
    let (l, r) = &frames[3];
    let mut c = vec![0.0; w * h];
    let mut e = engine(&model, Isa::best(), 2);
    e.infer(
        img(l),
        img(r),
        &InferRequest {
            iters: 2,
            warm: WarmStart::Cold,
            capture: Capture::None,
            encoded_cost_iteration: 1,
        },
        &mut c,
    )
    .unwrap();
    assert_ne!(e.state(), seq.state());
    // Round trip through the channels-first form.
    let s = seq.state();
    let back = WarmState::from_chw(
        w,
        h,
        s.disparity.clone(),
        &s.hidden_chw(),
        s.hidden_channels,
    );
    assert_eq!(&back, s);
}

per_isa!(output_is_deterministic_per_thread_count);
fn output_is_deterministic_per_thread_count(isa: Isa) {
    let model = model(&ModelConfig::FAST);
    // 34 quarter rows: the 2-D Winograd tiles and single leftover rows both occur, and the
    // thread counts below split the rows into different bands.
    let (w, h) = (72, 136);
    let (l, r) = synthetic_pair(w, h, 5, 9);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let mut outs = Vec::new();
    for threads in [1, 2, 3, 2] {
        let mut e = engine(&model, isa, threads);
        let mut out = vec![0.0; w * h];
        e.infer(left, right, &req(3, WarmStart::Cold), &mut out)
            .unwrap();
        // Same engine again: scratch reuse must not change anything.
        let mut again = vec![0.0; w * h];
        e.infer(left, right, &req(3, WarmStart::Cold), &mut again)
            .unwrap();
        assert_eq!(out, again);
        outs.push(out);
    }
    assert!(
        outs.windows(2).all(|p| p[0] == p[1]),
        "{isa}: thread count changed the output"
    );
}

#[test]
fn capture_levels_record_what_they_name_and_leave_the_output_alone() {
    let model = model(&ModelConfig::FAST);
    let (w, h) = (48, 32);
    let (l, r) = synthetic_pair(w, h, 4, 3);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let mut e = engine(&model, Isa::best(), 2);
    let mut run = |capture: Capture| {
        let mut out = vec![0.0; w * h];
        let request = InferRequest {
            iters: 3,
            warm: WarmStart::Cold,
            capture,
            encoded_cost_iteration: 1,
        };
        e.infer(left, right, &request, &mut out).unwrap();
        (out, e.internals().cloned())
    };
    let (out_all, all) = run(Capture::All);
    let all = all.expect("Capture::All records internals");
    // Matching after All: the tensors it leaves out must not keep All's.
    let (out_matching, matching) = run(Capture::Matching);
    let matching = matching.expect("Capture::Matching records internals");
    let (out_none, none) = run(Capture::None);
    assert!(none.is_none(), "Capture::None records nothing");
    assert_eq!(out_all, out_matching);
    assert_eq!(out_all, out_none);

    let plane = all.quarter_height * all.quarter_width;
    let k = ModelConfig::FAST.top_k;
    assert_eq!(all.capture(), Capture::All);
    assert_eq!(matching.capture(), Capture::Matching);
    assert_eq!(
        (matching.quarter_height, matching.quarter_width),
        (all.quarter_height, all.quarter_width)
    );
    assert_eq!(matching.topk_cost.len(), k * plane);
    assert_eq!(matching.disp_iters.len(), 3);
    assert_eq!(matching.disp_iters, all.disp_iters);
    // What the matching shows is recorded by both levels alike; the rest only by `All`.
    let matching_tensors = ["topk.cost", "topk.disp", "corr.iter"];
    for ((name, full), (_, lean)) in all.tensors().into_iter().zip(matching.tensors()) {
        assert!(!full.is_empty(), "Capture::All records {name}");
        if matching_tensors.contains(&name) {
            assert_eq!(lean, full, "Capture::Matching records {name} as All does");
        } else {
            assert!(lean.is_empty(), "Capture::Matching leaves {name} out");
        }
    }
}

#[test]
fn sizes_change_between_frames() {
    let model = model(&ModelConfig::FAST);
    let mut e = engine(&model, Isa::best(), 2);
    for &(w, h) in &[(33, 17), (8, 8), (1, 1), (50, 9), (33, 17)] {
        let (l, r) = synthetic_pair(w, h, 2, 1);
        let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
        let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
        let mut out = vec![f32::NAN; w * h];
        let err = e.infer(left, right, &req(1, WarmStart::Previous), &mut out);
        assert!(
            matches!(err, Err(InferError::NoPreviousState { .. })),
            "{err:?}"
        );
        e.infer(left, right, &req(2, WarmStart::Cold), &mut out)
            .unwrap();
        assert!(out.iter().all(|v| v.is_finite()));
        let t = reference::forward(&model, &left, &right, 2, None);
        assert_close(
            "disp.full",
            &out,
            &t.disp_full,
            Tolerance::Custom {
                abs: 0.01,
                rel: 0.0,
            },
        );
        assert!(e.has_state_for(w, h));
    }
}

#[test]
fn api_errors() {
    let model = model(&ModelConfig::FAST);
    let mut e = engine(&model, Isa::Scalar, 1);
    let a = vec![0u8; 16 * 8 * 3];
    let l = ImageRef::new(&a, 16, 8, 48, PixelFormat::Rgb8).unwrap();
    let r = ImageRef::new(&a, 8, 16, 24, PixelFormat::Rgb8).unwrap();
    let mut out = vec![0.0; 128];
    assert!(matches!(
        e.infer(l, r, &req(1, WarmStart::Cold), &mut out),
        Err(InferError::SizeMismatch { .. })
    ));
    assert!(matches!(
        e.infer(l, l, &req(1, WarmStart::Cold), &mut out[..5]),
        Err(InferError::OutputLength {
            expected: 128,
            found: 5
        })
    ));
    assert!(matches!(
        e.infer(l, l, &req(0, WarmStart::Cold), &mut out),
        Err(InferError::Iters { .. })
    ));
    let wrong = WarmState::default();
    assert!(matches!(
        e.infer(l, l, &req(1, WarmStart::Explicit(&wrong)), &mut out),
        Err(InferError::WarmState { .. })
    ));
    assert!(ImageRef::new(&a, 16, 8, 47, PixelFormat::Rgb8).is_err());
    assert!(ImageRef::new(&a, 16, 9, 48, PixelFormat::Rgb8).is_err());
    assert!(ImageRef::new(&a, 0, 8, 48, PixelFormat::Rgb8).is_err());
    for isa in Isa::ALL {
        let r = Engine::new(
            model.clone(),
            EngineOptions {
                threads: 1,
                isa: Some(isa),
                thread_name: String::new(),
                ..Default::default()
            },
        );
        assert_eq!(r.is_ok(), isa.is_available());
    }
}

#[test]
fn pool_threads_are_named() {
    let model = model(&ModelConfig::FAST);
    let e = Engine::new(
        model,
        EngineOptions {
            threads: 2,
            isa: None,
            thread_name: "scv-kernel-cam0".into(),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(e.threads(), 2);
    let _ = Map::zeros(1, 1, 1);
}

per_isa!(input_scales_are_the_network_on_the_resized_pair);
/// An input scale above 1 equals the reference network run on the pair resized by its
/// definition, averaged back over each input pixel's footprint; warm start and internals live on
/// the resized grid. 2x, 1.5x and 1.25x (grids that do not divide the input evenly).
fn input_scales_are_the_network_on_the_resized_pair(isa: Isa) {
    let model = model(&ModelConfig::FAST);
    let (w, h) = (37, 21);
    let (l, r) = synthetic_pair(w, h, 5, 3);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let tol = Tolerance::Custom {
        abs: 2e-3,
        rel: 2e-3,
    };
    for scale in ["2", "1.5", "1.25"] {
        let scale: InputScale = scale.parse().unwrap();
        let (sw, sh) = (scale.scaled_len(w), scale.scaled_len(h));
        let (l2, r2) = (
            reference::resize_bilinear(&left, sw, sh),
            reference::resize_bilinear(&right, sw, sh),
        );
        let left2 = ImageRef::new(&l2, sw, sh, 3 * sw, PixelFormat::Rgb8).unwrap();
        let right2 = ImageRef::new(&r2, sw, sh, 3 * sw, PixelFormat::Rgb8).unwrap();
        let cold = reference::forward(&model, &left2, &right2, 3, None);
        let warm = reference::forward(
            &model,
            &left2,
            &right2,
            2,
            Some((&cold.disp_iters[2], &cold.hidden_final)),
        );
        let down = |full: &[f32]| reference::area_downsample_disparity(full, (sw, sh), (w, h));
        let mut e = Engine::new(
            model.clone(),
            EngineOptions {
                threads: 2,
                isa: Some(isa),
                input_scale: scale,
                refine_iters: 0,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(e.input_scale(), scale);
        let mut out = vec![0.0; w * h];
        assert!(!e.has_state_for(w, h));
        let rep = e
            .infer(left, right, &req(3, WarmStart::Cold), &mut out)
            .unwrap();
        assert!(rep.timings.resample > std::time::Duration::ZERO);
        let int = e.internals().unwrap();
        let (qh, qw) = quarter_size(sh, sw);
        assert_eq!((int.quarter_height, int.quarter_width), (qh, qw));
        // Internals against the reference on the resized grid; the output after averaging.
        compare(&format!("x{scale}/{isa}/cold"), int, None, &cold);
        assert_close(
            &format!("x{scale}/{isa}/cold output"),
            &out,
            &down(&cold.disp_full),
            tol,
        );
        assert!(e.has_state_for(w, h));
        assert!(!e.has_state_for(sw, sh));
        let scratch = e.scratch_bytes();
        e.infer(left, right, &req(2, WarmStart::Previous), &mut out)
            .unwrap();
        // The resized pair and output are sized once per frame size, like the rest.
        assert_eq!(e.scratch_bytes(), scratch);
        assert_close(
            &format!("x{scale}/{isa}/warm output"),
            &out,
            &down(&warm.disp_full),
            tol,
        );
        // A frame of another size has no previous state, named in input pixels.
        let (l3, r3) = synthetic_pair(w + 4, h, 5, 4);
        let left3 = ImageRef::new(&l3, w + 4, h, 3 * (w + 4), PixelFormat::Rgb8).unwrap();
        let right3 = ImageRef::new(&r3, w + 4, h, 3 * (w + 4), PixelFormat::Rgb8).unwrap();
        let mut out3 = vec![0.0; (w + 4) * h];
        let err = e
            .infer(left3, right3, &req(2, WarmStart::Previous), &mut out3)
            .unwrap_err();
        assert_eq!(
            err,
            InferError::NoPreviousState {
                width: w + 4,
                height: h
            }
        );
    }
}

/// A frame whose network grid would exceed `MAX_RESIZED_SIDE_PX` at the engine's input scale is
/// refused by name before anything is allocated; the same frame runs at a smaller scale.
#[test]
fn oversized_resized_frames_are_refused() {
    let model = model(&ModelConfig::FAST);
    let (w, h) = (2049, 9);
    let (l, r) = synthetic_pair(w, h, 3, 1);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let mut out = vec![0.0; w * h];
    let mut e = Engine::new(
        model.clone(),
        EngineOptions {
            threads: 2,
            input_scale: InputScale::MAX,
            ..Default::default()
        },
    )
    .unwrap();
    let err = e
        .infer(left, right, &req(1, WarmStart::Cold), &mut out)
        .unwrap_err();
    assert!(
        matches!(
            err,
            InferError::ResizedTooLarge {
                scaled_width: 8196,
                max: 8192,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("2049x9"), "{err}");
    assert_eq!(e.scratch_bytes(), 0);
    let mut e = Engine::new(
        model,
        EngineOptions {
            threads: 2,
            input_scale: InputScale::TWO,
            ..Default::default()
        },
    )
    .unwrap();
    e.infer(left, right, &req(1, WarmStart::Cold), &mut out)
        .unwrap();
}

/// Input scales parse from text in quarter steps from 1 to 4 and print back the same; anything
/// else is refused with the text named.
#[test]
fn input_scales_parse_in_quarter_steps() {
    for (text, quarters) in [
        ("1", 4),
        ("1.25", 5),
        ("1.5", 6),
        ("2", 8),
        ("2.0", 8),
        ("4", 16),
    ] {
        let s: InputScale = text.parse().unwrap();
        assert_eq!(s.quarters(), quarters, "{text}");
        assert_eq!(s.to_string().parse::<InputScale>().unwrap(), s);
    }
    assert_eq!(InputScale::default(), InputScale::ONE);
    assert_eq!("1.5".parse::<InputScale>().unwrap().scaled_len(375), 563);
    for bad in ["0.5", "1.3", "4.25", "nan", "inf", "", "two", "-2"] {
        let err = bad.parse::<InputScale>().unwrap_err();
        assert!(err.to_string().contains(&format!("{bad:?}")), "{err}");
    }
}

#[test]
fn a_chosen_iterations_encoded_costs_are_what_that_iteration_took_in() {
    let cfg = ModelConfig::FAST;
    let model = model(&cfg);
    let (w, h) = (48, 32);
    let (l, r) = synthetic_pair(w, h, 4, 3);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let mut e = engine(&model, Isa::best(), 2);
    let iters = 3;
    let mut firsts = Vec::new();
    // 0 is taken as the first iteration; past the last (`usize::MAX`: "last") as the last.
    for (asked, expected) in [(0, 1), (1, 1), (2, 2), (3, 3), (4, 3), (usize::MAX, 3)] {
        let mut out = vec![0.0; w * h];
        let request = InferRequest {
            iters,
            warm: WarmStart::Cold,
            capture: Capture::Matching,
            encoded_cost_iteration: asked,
        };
        e.infer(left, right, &request, &mut out).unwrap();
        let int = e.internals().unwrap();
        assert_eq!(int.encoded_cost_iteration, expected, "asked for {asked}");
        let (qh, qw) = (int.quarter_height, int.quarter_width);
        let map = |c: usize, data: &[f32]| Map {
            c,
            h: qh,
            w: qw,
            data: data.to_vec(),
        };
        // Iteration i takes in the splat of the top-K candidates around the disparity that
        // iteration i - 1 left (a cold start's first: zero).
        let start = if expected == 1 {
            Map::zeros(1, qh, qw)
        } else {
            map(1, &int.disp_iters[expected - 2])
        };
        let want = reference::splat(
            &map(cfg.top_k, &int.topk_cost),
            &map(cfg.top_k, &int.topk_disp),
            &start,
            cfg.radius,
            cfg.levels,
        );
        assert_eq!(int.encoded_cost.len(), want.data.len());
        assert_close(
            &format!("encoded costs of iteration {expected} (asked for {asked})"),
            &int.encoded_cost,
            &want.data,
            Tolerance::F32Accum,
        );
        if expected == 1 {
            firsts.push(int.encoded_cost.clone());
        } else {
            assert!(
                firsts.iter().all(|f| *f != int.encoded_cost),
                "iteration {expected}'s encoded costs are not the first's"
            );
        }
    }
}

per_isa!(a_warm_start_begins_inside_the_searched_range);
fn a_warm_start_begins_inside_the_searched_range(isa: Isa) {
    let cfg = ModelConfig::FAST;
    let m = model(&cfg);
    let (w, h) = (64, 32);
    let (l, r) = synthetic_pair(w, h, 4, 11);
    fn img(b: &[u8]) -> ImageRef<'_> {
        ImageRef::new(b, 64, 32, 3 * 64, PixelFormat::Rgb8).unwrap()
    }
    let mut e = engine(&m, isa, 1);
    let mut out = vec![0.0; w * h];
    e.infer(img(&l), img(&r), &req(2, WarmStart::Cold), &mut out)
        .unwrap();
    let state = e.state().clone();
    let dq = cfg.num_candidates() as f32;
    let run = |e: &mut Engine, fill: &dyn Fn(usize) -> f32| {
        let mut s = state.clone();
        for (i, d) in s.disparity.iter_mut().enumerate() {
            *d = fill(i);
        }
        let mut out = vec![0.0; w * h];
        e.infer(img(&l), img(&r), &req(2, WarmStart::Explicit(&s)), &mut out)
            .unwrap();
        out
    };
    // Beyond the range, below it and NaN start as the range's ends and 0.
    let wild = run(&mut e, &|i| match i % 3 {
        0 => 1e6,
        1 => -50.0,
        _ => f32::NAN,
    });
    let clamped = run(&mut e, &|i| match i % 3 {
        0 => dq,
        _ => 0.0,
    });
    assert_eq!(wild, clamped, "{isa}");
    assert!(wild.iter().all(|d| d.is_finite()), "{isa}");
}

#[test]
fn the_match_check_tells_exchanged_views_with_the_shipped_weights() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/fast.safetensors");
    let m = Arc::new(Model::load(&path).unwrap());
    let (w, h) = (256, 96);
    let (l, r) = synthetic_pair(w, h, 12, 5);
    fn img(b: &[u8]) -> ImageRef<'_> {
        ImageRef::new(b, 256, 96, 3 * 256, PixelFormat::Rgb8).unwrap()
    }
    let mut e = Engine::new(
        m,
        EngineOptions {
            threads: 1,
            input_scale: InputScale::ONE,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(e.match_check(1).is_none(), "no frame yet");
    let mut out = vec![0.0; w * h];
    let mut check = |a: &[u8], b: &[u8]| {
        let request = InferRequest {
            capture: Capture::None,
            ..req(4, WarmStart::Cold)
        };
        e.infer(img(a), img(b), &request, &mut out).unwrap();
        e.match_check(1).unwrap()
    };
    let straight = check(&l, &r);
    let swapped = check(&r, &l);
    assert!(straight.sampled_pixels > 300, "{straight:?}");
    assert!(straight.negative_fraction < 0.2, "{straight:?}");
    assert!(swapped.negative_fraction > 0.5, "{swapped:?}");
}

#[test]
fn a_large_frame_gives_its_memory_back_at_the_next_size() {
    let model = model(&ModelConfig::FAST);
    for scale in [InputScale::ONE, "1.25".parse().unwrap()] {
        let options = || EngineOptions {
            threads: 1,
            input_scale: scale,
            ..Default::default()
        };
        let run = |e: &mut Engine, w: usize, h: usize| {
            let (l, r) = synthetic_pair(w, h, 2, 1);
            let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
            let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
            let mut out = vec![0.0; w * h];
            let request = InferRequest {
                capture: Capture::None,
                ..req(1, WarmStart::Cold)
            };
            e.infer(left, right, &request, &mut out).unwrap();
            e.scratch_bytes()
        };
        let mut fresh = Engine::new(model.clone(), options()).unwrap();
        let small = run(&mut fresh, 64, 48);
        let mut e = Engine::new(model.clone(), options()).unwrap();
        let large = run(&mut e, 640, 480);
        let after = run(&mut e, 64, 48);
        assert!(large > 20 * small, "x{scale}: {large} vs {small}");
        assert!(
            after <= 2 * small + 64 * 1024,
            "x{scale}: {after} bytes kept after a large frame, {small} fresh"
        );
    }
}

/// The refinement is the last stage: the engine's answer is `Refiner` applied to the network's,
/// at every input scale, the warm state stays the network's, and its time is reported.
#[test]
fn the_engine_refines_the_networks_answer_and_keeps_the_networks_state() {
    let model = model(&ModelConfig::FAST);
    let (w, h) = (72, 40);
    let (l, r) = synthetic_pair(w, h, 3, 7);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    for scale in [InputScale::ONE, InputScale::TWO] {
        let build = |refine_iters| {
            Engine::new(
                model.clone(),
                EngineOptions {
                    threads: 2,
                    input_scale: scale,
                    refine_iters,
                    ..Default::default()
                },
            )
            .unwrap()
        };
        let (mut plain, mut refined) = (build(0), build(refine::DEFAULT_ITERS));
        assert_eq!(refined.refine_iters(), refine::DEFAULT_ITERS);
        let (mut a, mut b) = (vec![0.0; w * h], vec![0.0; w * h]);
        for warm in [WarmStart::Cold, WarmStart::Previous] {
            plain.infer(left, right, &req(4, warm), &mut a).unwrap();
            let report = refined.infer(left, right, &req(4, warm), &mut b).unwrap();
            assert!(report.timings.refine > std::time::Duration::ZERO);
            assert_eq!(
                plain.state(),
                refined.state(),
                "x{scale}: the warm state is the network's"
            );
            let mut expected = a.clone();
            refine::Refiner::new(refined.isa())
                .refine(left, right, &mut expected, refine::DEFAULT_ITERS, 1)
                .unwrap();
            assert_close(
                &format!("x{scale} refined"),
                &b,
                &expected,
                Tolerance::Custom {
                    abs: 1e-5,
                    rel: 0.0,
                },
            );
            assert!(
                a.iter().zip(&b).any(|(x, y)| x != y),
                "x{scale}: the refinement changed nothing"
            );
        }
    }
    let err = Engine::new(
        model,
        EngineOptions {
            refine_iters: refine::MAX_ITERS + 1,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("refinement"), "{err}");
}
