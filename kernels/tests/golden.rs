//! The engine against the PyTorch golden fixtures (tests/fixtures/golden.safetensors, made by
//! tests/fixtures/make_fixtures.py from models/fast.safetensors in float64).
//!
//! Tolerances: quarter-resolution tensors 1e-3 absolute (plus 1e-3 relative on costs);
//! top-K disparities equal except where the reference costs tie within 1e-4; `disp.full`
//! within 0.01 px. Cold frame `a` (8 iterations) and warm frame `b` (2 iterations from `a`).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

use scv_kernels::reference;
use scv_kernels::testing::{Tolerance, assert_close, max_abs_diff};
use scv_kernels::*;

mod common;
use common::per_isa;

/// The workspace root: cargo's `CARGO_MANIFEST_DIR` of this run (a target directory
/// shared by several clones may hold a binary compiled in another one), else the
/// compile-time one.
fn root() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("..")
}

struct Fixture {
    tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    metadata: BTreeMap<String, String>,
}

impl Fixture {
    fn load() -> Self {
        let path = root().join("tests/fixtures/golden.safetensors");
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let header = parse_header(&bytes, &path).unwrap();
        let data = &bytes[header.data_start as usize..];
        let tensors = header
            .tensors
            .iter()
            .map(|t| {
                assert_eq!(t.dtype, "F32");
                let vals = data[t.begin as usize..t.end as usize]
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect();
                (t.name.clone(), (t.shape.clone(), vals))
            })
            .collect();
        Self {
            tensors,
            metadata: header.metadata,
        }
    }

    /// Residuals recorded by the fixture script (`residuals_a` / `residuals_b`, JSON lists).
    fn residuals(&self, key: &str) -> Vec<f32> {
        let text = self
            .metadata
            .get(key)
            .unwrap_or_else(|| panic!("fixture lacks {key}"));
        text.trim_matches(|c| c == '[' || c == ']')
            .split(',')
            .map(|v| v.trim().parse::<f32>().unwrap())
            .collect()
    }

    fn get(&self, name: &str) -> &[f32] {
        &self
            .tensors
            .get(name)
            .unwrap_or_else(|| panic!("fixture lacks {name}"))
            .1
    }

    fn shape(&self, name: &str) -> &[usize] {
        &self.tensors[name].0
    }

    /// `[H, W, 3]` f32 0..255 as packed RGB bytes.
    fn image(&self, name: &str) -> (Vec<u8>, usize, usize) {
        let s = self.shape(name);
        let bytes = self.get(name).iter().map(|&v| v as u8).collect();
        (bytes, s[1], s[0])
    }
}

fn model() -> Arc<Model> {
    Arc::new(Model::load(root().join("models/fast.safetensors")).unwrap())
}

const QUARTER: Tolerance = Tolerance::Custom {
    abs: 1e-3,
    rel: 0.0,
};
const COSTS: Tolerance = Tolerance::Custom {
    abs: 1e-3,
    rel: 1e-3,
};
const FULL: Tolerance = Tolerance::Custom {
    abs: 0.01,
    rel: 0.0,
};

fn check_frame(what: &str, fx: &Fixture, p: &str, int: &Internals, out: &[f32]) {
    let f = |n: &str| fx.get(&format!("{p}.{n}"));
    assert_close(
        &format!("{what} features.left"),
        &int.features_left,
        f("features.left"),
        QUARTER,
    );
    assert_close(
        &format!("{what} features.right"),
        &int.features_right,
        f("features.right"),
        QUARTER,
    );
    assert_close(
        &format!("{what} context"),
        &int.context,
        f("context"),
        QUARTER,
    );
    assert_close(
        &format!("{what} hidden.init"),
        &int.hidden_init,
        f("hidden.init"),
        QUARTER,
    );
    assert_close(
        &format!("{what} topk.cost"),
        &int.topk_cost,
        f("topk.cost"),
        COSTS,
    );
    let (rc, rd) = (f("topk.cost"), f("topk.disp"));
    let k = fx.shape(&format!("{p}.topk.cost"))[0];
    let n = rc.len() / k;
    for (i, (&a, &b)) in int.topk_disp.iter().zip(rd).enumerate() {
        if a != b {
            // Position i = slot * n + pixel; allowed only where the reference has a near-tie.
            let px = i % n;
            let tied = (0..k)
                .filter(|&s| (rc[s * n + px] - rc[i]).abs() < 1e-4)
                .count()
                > 1;
            assert!(
                tied,
                "{what} topk.disp[{i}] = {a}, reference {b} (no near-tie)"
            );
        }
    }
    assert_close(
        &format!("{what} corr.iter1"),
        &int.encoded_cost,
        f("corr.iter1"),
        QUARTER,
    );
    for (i, d) in int.disp_iters.iter().enumerate() {
        assert_close(
            &format!("{what} disp.iter{}", i + 1),
            d,
            f(&format!("disp.iter{}", i + 1)),
            QUARTER,
        );
    }
    assert_close(
        &format!("{what} hidden.final"),
        &int.hidden_final,
        f("hidden.final"),
        QUARTER,
    );
    assert_close(&format!("{what} disp.full"), out, f("disp.full"), FULL);
    let (err, _) = max_abs_diff(out, f("disp.full"));
    eprintln!("{what}: max |disp.full - golden| = {err:.2e} px");
}

per_isa!(engine_matches_golden_fixtures_cold_and_warm);
fn engine_matches_golden_fixtures_cold_and_warm(isa: Isa) {
    let fx = Fixture::load();
    let model = model();
    let (la, w, h) = fx.image("a.left");
    let leak = |v: Vec<u8>| -> &'static [u8] { Vec::leak(v) };
    let la = leak(la);
    let ra = leak(fx.image("a.right").0);
    let lb = leak(fx.image("b.left").0);
    let rb = leak(fx.image("b.right").0);
    let img = |b: &'static [u8]| ImageRef::new(b, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    // The engine's Winograd 3x3 convolutions, and the direct ones as well.
    for (threads, direct_convolutions) in [(1, false), (2, false), (2, true)] {
        let conv = if direct_convolutions { " direct" } else { "" };
        let mut e = Engine::new(
            model.clone(),
            EngineOptions {
                threads,
                isa: Some(isa),
                direct_convolutions,
                // The network's answer: the refinement after it has its own fixture.
                refine_iters: 0,
                ..Default::default()
            },
        )
        .unwrap();
        let mut out = vec![0.0; w * h];
        let rep = e
            .infer(img(la), img(ra), &req(8, WarmStart::Cold), &mut out)
            .unwrap();
        check_frame(
            &format!("{isa}/{threads}t{conv} a (cold)"),
            &fx,
            "a",
            e.internals().unwrap(),
            &out,
        );
        check_confidence(
            &format!("{isa}/{threads}t{conv} a"),
            &fx,
            &mut e,
            &out,
            w,
            h,
        );
        let expected = fx.residuals("residuals_a");
        assert_close(
            "residuals a",
            rep.residuals(),
            &expected,
            Tolerance::Custom {
                abs: 1e-4,
                rel: 1e-3,
            },
        );
        let rep = e
            .infer(img(lb), img(rb), &req(2, WarmStart::Previous), &mut out)
            .unwrap();
        check_frame(
            &format!("{isa}/{threads}t{conv} b (warm, previous)"),
            &fx,
            "b",
            e.internals().unwrap(),
            &out,
        );
        assert_close(
            "residuals b",
            rep.residuals(),
            &fx.residuals("residuals_b"),
            Tolerance::Custom {
                abs: 1e-4,
                rel: 1e-3,
            },
        );
        // Warm start from the fixture's own state, passed explicitly to a fresh engine.
        let state = WarmState::from_chw(
            w,
            h,
            fx.get("a.disp.iter8").to_vec(),
            fx.get("a.hidden.final"),
            32,
        );
        let mut fresh = Engine::new(
            model.clone(),
            EngineOptions {
                threads,
                isa: Some(isa),
                direct_convolutions,
                // The network's answer: the refinement after it has its own fixture.
                refine_iters: 0,
                ..Default::default()
            },
        )
        .unwrap();
        let mut out2 = vec![0.0; w * h];
        fresh
            .infer(
                img(lb),
                img(rb),
                &req(2, WarmStart::Explicit(&state)),
                &mut out2,
            )
            .unwrap();
        check_frame(
            &format!("{isa}/{threads}t{conv} b (warm, explicit)"),
            &fx,
            "b",
            fresh.internals().unwrap(),
            &out2,
        );
    }
}

#[test]
fn reference_oracle_matches_golden_fixtures() {
    let fx = Fixture::load();
    let model = model();
    let (la, w, h) = fx.image("a.left");
    let (ra, _, _) = fx.image("a.right");
    let left = ImageRef::new(&la, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&ra, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let t = reference::forward(&model, &left, &right, 8, None);
    assert_close(
        "ref features.left",
        &t.features_left.data,
        fx.get("a.features.left"),
        QUARTER,
    );
    assert_eq!(t.topk_disp.data, fx.get("a.topk.disp"));
    assert_close(
        "ref disp.iter8",
        &t.disp_iters[7].data,
        fx.get("a.disp.iter8"),
        QUARTER,
    );
    assert_close("ref disp.full", &t.disp_full, fx.get("a.disp.full"), FULL);
}

/// `Engine::confidence` of frame a's answer against `a.confidence` (scv/confidence.py on the
/// reference's answer). A quarter pixel whose answer lies within 0.01 px of a candidate's
/// `±1.5` quarter-pixel boundary may count that candidate on one side only, so a few values
/// may differ by that candidate's probability; all others agree to 1e-4.
fn check_confidence(what: &str, fx: &Fixture, e: &mut Engine, out: &[f32], w: usize, h: usize) {
    let mut conf = vec![0.0; w * h];
    e.confidence(out, w, h, &mut conf).unwrap();
    let reference = fx.get("a.confidence");
    assert!(
        conf.iter().all(|c| (0.0..=1.0).contains(c)),
        "{what}: confidence outside [0, 1]"
    );
    let off = conf
        .iter()
        .zip(reference)
        .filter(|(a, b)| (**a - **b).abs() > 1e-4)
        .count();
    assert!(
        off * 200 <= conf.len(),
        "{what}: {off} of {} confidences differ from the reference by more than 1e-4 (max, index: {:?})",
        conf.len(),
        max_abs_diff(&conf, reference)
    );
    // A wrong size is refused, not read past.
    let mut small = vec![0.0; 4];
    assert!(e.confidence(&out[..4], 2, 2, &mut small).is_err());
}

fn req(iters: usize, warm: WarmStart<'_>) -> InferRequest<'_> {
    InferRequest {
        iters,
        warm,
        capture: Capture::All,
        encoded_cost_iteration: 1,
    }
}
