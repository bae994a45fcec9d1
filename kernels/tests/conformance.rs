//! Every kernel against the naive oracles of `reference`, one test per ISA tier (`::portable`,
//! `::avx2`, `::avx512`); a tier the machine lacks prints that it was skipped.

use scv_kernels::Isa;
use scv_kernels::kernels::{self, Activation, Conv2d};
use scv_kernels::reference::{self, Map};
use scv_kernels::testing::{Rng, Tolerance, assert_close};

mod common;
use common::per_isa;

struct Case {
    name: &'static str,
    cis: Vec<usize>,
    co: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    act: Activation,
    addend: bool,
}

fn cases() -> Vec<Case> {
    use Activation::*;
    let c = |name, cis: &[usize], co, h, w, k, stride, act, addend| Case {
        name,
        cis: cis.to_vec(),
        co,
        h,
        w,
        k,
        stride,
        act,
        addend,
    };
    vec![
        c("1x1_gemm", &[32], 32, 5, 37, 1, 1, None, false),
        c("1x1_odd_channels", &[45], 31, 3, 19, 1, 1, Relu, false),
        c("3x3_relu", &[16], 32, 7, 29, 3, 1, Relu, false),
        c("3x3_stride2", &[16], 32, 9, 30, 3, 2, Relu, false),
        c("3x3_stride2_odd", &[3], 16, 11, 17, 3, 2, Relu, false),
        c("3x3_single_output", &[16], 1, 6, 25, 3, 1, None, false),
        c(
            "3x3_single_output_relu_addend",
            &[32],
            1,
            5,
            19,
            3,
            1,
            Relu,
            true,
        ),
        c("5x5_single_output_tanh", &[8], 1, 7, 14, 5, 1, Tanh, false),
        c(
            "3x3_three_segments",
            &[32, 31, 1],
            64,
            4,
            21,
            3,
            1,
            Sigmoid,
            true,
        ),
        c(
            "1x1_segments_tanh_addend",
            &[32, 31, 1],
            32,
            4,
            40,
            1,
            1,
            Tanh,
            true,
        ),
        c("1x1_144_outputs", &[32], 144, 3, 23, 1, 1, None, false),
        c("3x3_residual", &[32], 32, 5, 26, 3, 1, Relu, true),
        c("tiny_1x1_image", &[8], 20, 1, 1, 3, 1, Relu, false),
        c(
            "single_output_segments",
            &[19, 1],
            1,
            5,
            14,
            3,
            1,
            Relu,
            true,
        ),
        c("single_output_stride2", &[16], 1, 8, 12, 3, 2, None, false),
        c("5x5", &[7], 18, 6, 13, 5, 1, Tanh, false),
        // Winograd F(4, 3) edges: several groups of 24 tiles, a ragged last tile, a
        // one-channel segment, fewer columns than a tile, a reduction too large for it.
        c("3x3_motion_like", &[32, 1], 31, 5, 107, 3, 1, Relu, false),
        c("3x3_head_like", &[32], 16, 4, 50, 3, 1, Relu, false),
        c("3x3_narrow", &[16], 32, 6, 3, 3, 1, None, true),
        c("3x3_one_row", &[8, 3], 24, 1, 9, 3, 1, Tanh, false),
        c(
            "3x3_beyond_winograd_limit",
            &[80],
            16,
            3,
            11,
            3,
            1,
            Relu,
            false,
        ),
    ]
}

per_isa!(conv2d_matches_reference);
fn conv2d_matches_reference(isa: Isa) {
    let mut rng = Rng::new(7);
    let mut winograd_cases = 0;
    for case in cases() {
        let ci: usize = case.cis.iter().sum();
        let inputs: Vec<Vec<f32>> = case
            .cis
            .iter()
            .map(|&c| rng.vec(c * case.h * case.w, 1.0))
            .collect();
        let weight = rng.vec(case.co * ci * case.k * case.k, 0.5);
        let bias = rng.vec(case.co, 0.5);
        let p0 = Conv2d {
            inputs: inputs
                .iter()
                .zip(&case.cis)
                .map(|(d, &c)| (d.as_slice(), c))
                .collect(),
            in_h: case.h,
            in_w: case.w,
            weight: &weight,
            bias: &bias,
            co: case.co,
            k: case.k,
            stride: case.stride,
            act: case.act,
            addend: None,
        };
        let (oh, ow) = p0.out_size();
        let addend = rng.vec(oh * ow * case.co, 1.0);
        let p = Conv2d {
            addend: case.addend.then_some(addend.as_slice()),
            ..p0
        };
        // Oracle: channels-first concat, naive conv, addend, activation.
        let maps: Vec<Map> = inputs
            .iter()
            .zip(&case.cis)
            .map(|(d, &c)| Map::from_hwc(c, case.h, case.w, d))
            .collect();
        let x = Map::cat(&maps.iter().collect::<Vec<_>>());
        let mut y = reference::conv2d(&x, &weight, &bias, case.co, case.k, case.stride);
        if case.addend {
            let a = Map::from_hwc(case.co, oh, ow, &addend);
            for (v, av) in y.data.iter_mut().zip(&a.data) {
                *v += av;
            }
        }
        let y = y.map(|v| match case.act {
            Activation::None => v,
            Activation::Relu => v.max(0.0),
            Activation::Sigmoid => reference::sigmoid(v),
            Activation::Tanh => v.tanh(),
        });
        let expected = y.to_hwc();
        let packed = kernels::pack(&p);
        let expect_wino = case.k == 3 && case.stride == 1 && case.co > 1 && 3 * ci <= 192;
        assert_eq!(packed.is_winograd(), expect_wino, "{}", case.name);
        winograd_cases += usize::from(expect_wino);
        let direct = kernels::pack_direct(&p);
        assert!(!direct.is_winograd());
        for (path, pw) in [("engine packing", &packed), ("direct", &direct)] {
            let mut out = vec![f32::NAN; oh * ow * case.co];
            kernels::conv2d(isa, &p, pw, &mut out).unwrap();
            assert_close(
                &format!("{} ({path}) on {isa}", case.name),
                &out,
                &expected,
                Tolerance::F32Accum,
            );
        }
    }
    assert!(winograd_cases >= 8, "{winograd_cases} Winograd cases");
}

#[test]
fn conv2d_fails_on_wrong_weights() {
    // A deliberately wrong oracle input must be caught (the test can fail).
    let mut rng = Rng::new(3);
    let x = rng.vec(16 * 5 * 9, 1.0);
    let w = rng.vec(16 * 16 * 9, 0.5);
    let b = vec![0.0; 16];
    let p = Conv2d {
        inputs: vec![(&x, 16)],
        in_h: 5,
        in_w: 9,
        weight: &w,
        bias: &b,
        co: 16,
        k: 3,
        stride: 1,
        act: Activation::None,
        addend: None,
    };
    let mut w2 = w.clone();
    w2[100] += 0.1;
    let expected = reference::conv2d(&Map::from_hwc(16, 5, 9, &x), &w2, &b, 16, 3, 1).to_hwc();
    let mut out = vec![0.0; expected.len()];
    kernels::conv2d(Isa::Scalar, &p, &kernels::pack(&p), &mut out).unwrap();
    let r = std::panic::catch_unwind(|| assert_close("x", &out, &expected, Tolerance::F32Accum));
    assert!(r.is_err());
}

fn normalised(rng: &mut Rng, n: usize, f: usize) -> Vec<f32> {
    let mut v = rng.vec(n * f, 1.0);
    for px in v.chunks_mut(f) {
        let norm = px.iter().map(|x| x * x).sum::<f32>().sqrt();
        px.iter_mut().for_each(|x| *x /= norm);
    }
    v
}

per_isa!(cost_topk_matches_reference);
fn cost_topk_matches_reference(isa: Isa) {
    let mut rng = Rng::new(11);
    for &(h, w, f, dq, k) in &[
        (3, 70, 32, 48, 8),
        (2, 20, 16, 24, 5),
        (4, 9, 8, 17, 3),
        (1, 130, 64, 48, 8),
        // More than 64 candidates: the store-and-reload selection path.
        (2, 100, 16, 80, 6),
    ] {
        let fl = normalised(&mut rng, h * w, f);
        let mut fr = normalised(&mut rng, h * w, f);
        // Exact duplicates of a right column create exact ties that must go to the lower d.
        for y in 0..h {
            for c in 0..f {
                fr[(y * w + 5) * f + c] = fr[(y * w + 2) * f + c];
            }
        }
        let scale = 10.0;
        let (rc, rd) = reference::cost_topk(
            &Map::from_hwc(f, h, w, &fl),
            &Map::from_hwc(f, h, w, &fr),
            dq,
            k,
            scale,
        );
        let (rc, rd) = (rc.to_hwc(), rd.to_hwc());
        let mut tc = vec![0.0; h * w * k];
        let mut td = vec![0.0; h * w * k];
        kernels::cost_topk(isa, &fl, &fr, h, w, f, dq, k, scale, &mut tc, &mut td).unwrap();
        assert_close(&format!("topk cost {isa}"), &tc, &rc, Tolerance::F32Accum);
        for i in 0..td.len() {
            if td[i] != rd[i] {
                // Allowed only where the two costs are a near-tie.
                let near = (tc[i] - rc[i]).abs() < 1e-4
                    && rc
                        .iter()
                        .skip(i - i % k)
                        .take(k)
                        .filter(|&&c| (c - rc[i]).abs() < 1e-4)
                        .count()
                        > 1;
                assert!(
                    near,
                    "{isa}: disparity at {i}: {} vs {} (cost {} vs {})",
                    td[i], rd[i], tc[i], rc[i]
                );
            }
        }
    }
}

per_isa!(convex_upsample_matches_reference);
fn convex_upsample_matches_reference(isa: Isa) {
    let mut rng = Rng::new(5);
    for &(h, w, height, width) in &[(4, 6, 16, 24), (3, 5, 10, 17), (1, 1, 3, 2)] {
        let mask = rng.vec(h * w * 144, 4.0);
        let disp = rng.vec(h * w, 20.0);
        let expected = reference::convex_upsample(
            &Map::from_hwc(144, h, w, &mask),
            &Map {
                c: 1,
                h,
                w,
                data: disp.clone(),
            },
            height,
            width,
        );
        let mut out = vec![f32::NAN; height * width];
        kernels::convex_upsample(isa, &mask, &disp, h, w, height, width, &mut out).unwrap();
        assert_close(
            &format!("upsample {isa}"),
            &out,
            &expected,
            Tolerance::Custom {
                abs: 1e-4,
                rel: 1e-5,
            },
        );
    }
}

per_isa!(exp_matches_std);
fn exp_matches_std(isa: Isa) {
    let values: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.0437).collect();
    let expected: Vec<f32> = values.iter().map(|v| v.max(-87.3).exp()).collect();
    let mut v = values.clone();
    kernels::exp(isa, &mut v).unwrap();
    assert_close(
        &format!("exp {isa}"),
        &v,
        &expected,
        Tolerance::Custom {
            abs: 1e-30,
            rel: 3e-7,
        },
    );
}

per_isa!(fused_gru_epilogues_match_reference_and_unfused);
fn fused_gru_epilogues_match_reference_and_unfused(isa: Isa) {
    let mut rng = Rng::new(23);
    // (hidden channels, motion channels, h, w, k): the fast GRU shape, a 3x3 GRU (paper), plus
    // channel counts that put the r/z split inside a vector.
    for &(hc, m, h, w, k) in &[
        (32, 31, 4, 23, 1),
        (64, 63, 3, 11, 3),
        (12, 7, 3, 9, 1),
        (20, 5, 2, 7, 3),
    ] {
        let n = h * w;
        let hid = rng.vec(n * hc, 1.0);
        let mot = rng.vec(n * m, 1.0);
        let ci = hc + m;
        let wzr = rng.vec(2 * hc * ci * k * k, 0.3);
        let bzr = rng.vec(2 * hc, 0.3);
        let ctx_zr = rng.vec(n * 2 * hc, 1.0);
        let pzr = Conv2d {
            inputs: vec![(&hid, hc), (&mot, m)],
            in_h: h,
            in_w: w,
            weight: &wzr,
            bias: &bzr,
            co: 2 * hc,
            k,
            stride: 1,
            act: Activation::Sigmoid,
            addend: Some(&ctx_zr),
        };
        // Oracle: naive conv, addend, sigmoid, then r * h.
        let x = Map::cat(&[
            &Map::from_hwc(hc, h, w, &hid),
            &Map::from_hwc(m, h, w, &mot),
        ]);
        let mut zr_ref = reference::conv2d(&x, &wzr, &bzr, 2 * hc, k, 1).to_hwc();
        for (i, v) in zr_ref.iter_mut().enumerate() {
            let (p, c) = (i / (2 * hc), i % (2 * hc));
            *v = reference::sigmoid(*v + ctx_zr[i]);
            if c >= hc {
                *v *= hid[p * hc + c - hc];
            }
        }
        // A fused GRU epilogue always runs the direct convolution: compare it with the
        // unfused direct one bit for bit.
        let packed_zr = kernels::pack_direct(&pzr);
        let wq = rng.vec(hc * ci * k * k, 0.3);
        let bq = rng.vec(hc, 0.3);
        let ctx_q = rng.vec(n * hc, 1.0);
        let mut zr = vec![f32::NAN; n * 2 * hc];
        let epi = kernels::GruEpilogue::MulUpper { h: &hid, split: hc };
        kernels::conv2d_gru(isa, &pzr, &packed_zr, Some(epi), &mut zr).unwrap();
        let what = format!("zr {hc}x{k} on {isa}");
        assert_close(&what, &zr, &zr_ref, Tolerance::F32Accum);
        // Bit-equal to the unfused kernel followed by the f32 product.
        let mut plain = vec![f32::NAN; n * 2 * hc];
        kernels::conv2d(isa, &pzr, &packed_zr, &mut plain).unwrap();
        for p in 0..n {
            for c in hc..2 * hc {
                plain[p * 2 * hc + c] *= hid[p * hc + c - hc];
            }
        }
        assert_eq!(zr, plain, "{what}: fused differs from unfused");

        // q over [r * h (strided view of zr), m], tanh, then the in-place blend.
        let rh: Vec<f32> = (0..n * hc)
            .map(|i| zr[(i / hc) * 2 * hc + hc + i % hc])
            .collect();
        let pq = Conv2d {
            inputs: vec![(&rh, hc), (&mot, m)],
            in_h: h,
            in_w: w,
            weight: &wq,
            bias: &bq,
            co: hc,
            k,
            stride: 1,
            act: Activation::Tanh,
            addend: Some(&ctx_q),
        };
        let packed_q = kernels::pack_direct(&pq);
        let xq = Map::cat(&[&Map::from_hwc(hc, h, w, &rh), &Map::from_hwc(m, h, w, &mot)]);
        let q_ref = reference::conv2d(&xq, &wq, &bq, hc, k, 1).to_hwc();
        let blend_ref: Vec<f32> = (0..n * hc)
            .map(|i| {
                let z = zr[(i / hc) * 2 * hc + i % hc];
                let q = (q_ref[i] + ctx_q[i]).tanh();
                (1.0 - z) * hid[i] + z * q
            })
            .collect();
        let mut state = hid.clone();
        let epi = kernels::GruEpilogue::Blend {
            z: &zr,
            z_stride: 2 * hc,
        };
        kernels::conv2d_gru(isa, &pq, &packed_q, Some(epi), &mut state).unwrap();
        let what = format!("q blend {hc}x{k} on {isa}");
        assert_close(&what, &state, &blend_ref, Tolerance::F32Accum);
        let mut q = vec![f32::NAN; n * hc];
        kernels::conv2d(isa, &pq, &packed_q, &mut q).unwrap();
        let unfused: Vec<f32> = (0..n * hc)
            .map(|i| {
                let z = zr[(i / hc) * 2 * hc + i % hc];
                (1.0 - z) * hid[i] + z * q[i]
            })
            .collect();
        assert_eq!(state, unfused, "{what}: fused differs from unfused");
    }
}

per_isa!(splat_matches_reference_exactly);
fn splat_matches_reference_exactly(isa: Isa) {
    let mut rng = Rng::new(29);
    for &(h, w, k, levels, radius) in &[(3, 17, 8, 5, 4), (2, 9, 5, 3, 2), (1, 13, 19, 4, 6)] {
        let n = h * w;
        let cost: Vec<f32> = rng.vec(n * k, 10.0);
        let disp: Vec<f32> = (0..n).map(|_| rng.uniform(-5.0, 60.0)).collect();
        // Candidates near the disparity, far away, and exact integer offsets (a == 0).
        let cand: Vec<f32> = (0..n * k)
            .map(|i| {
                let d0 = disp[i / k];
                match i % 4 {
                    0 => d0 + rng.uniform(-3.0, 3.0),
                    1 => (rng.uniform(0.0, 47.0)).floor(),
                    2 => d0 + (rng.uniform(-40.0, 40.0)).floor(),
                    _ => d0 + rng.uniform(-20.0, 20.0),
                }
            })
            .collect();
        let expected = reference::splat(
            &Map::from_hwc(k, h, w, &cost),
            &Map::from_hwc(k, h, w, &cand),
            &Map::from_hwc(1, h, w, &disp),
            radius,
            levels,
        )
        .data; // channel-major, as the kernel writes it
        let mut out = vec![f32::NAN; n * levels * (2 * radius + 1)];
        kernels::splat(isa, &cost, &cand, &disp, k, levels, radius, &mut out).unwrap();
        assert_close(
            &format!("splat k{k} l{levels} r{radius} on {isa}"),
            &out,
            &expected,
            Tolerance::Exact,
        );
    }
}
