//! With `Capture::All`, the internals buffers are allocated on the first frames of a
//! size and then reused: the same addresses and capacities frame after frame.

use std::sync::Arc;

use scv_kernels::testing::{synthetic_model_bytes, synthetic_pair};
use scv_kernels::*;

/// Address and capacity of every internals buffer (iteration buffers as a sorted set).
fn buffers(int: &Internals) -> Vec<(usize, usize)> {
    let mut iters: Vec<(usize, usize)> = int
        .disp_iters
        .iter()
        .map(|v| (v.as_ptr() as usize, v.capacity()))
        .collect();
    iters.sort_unstable();
    int.tensors()
        .iter()
        .map(|(_, v)| (v.as_ptr() as usize, v.capacity()))
        .chain(iters)
        .collect()
}

#[test]
fn internals_are_reused_across_frames() {
    let cfg = ModelConfig::FAST;
    let model = Arc::new(Model::from_bytes(&synthetic_model_bytes(&cfg, 42), "synthetic").unwrap());
    let (w, h) = (64, 40);
    let (l, r) = synthetic_pair(w, h, 3, 5);
    let left = ImageRef::new(&l, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let right = ImageRef::new(&r, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let mut out = vec![0.0; w * h];
    let mut engine = Engine::new(
        model,
        EngineOptions {
            threads: 1,
            isa: None,
            thread_name: "scv-reuse".into(),
            ..Default::default()
        },
    )
    .unwrap();
    // Cold 8 / warm 2 alternate, as a stream with periodic cold restarts does.
    let mut frame = |engine: &mut Engine, iters: usize, warm: WarmStart<'_>| {
        let req = InferRequest {
            iters,
            warm,
            capture: Capture::All,
            encoded_cost_iteration: 1,
        };
        engine.infer(left, right, &req, &mut out).unwrap();
        buffers(engine.internals().unwrap())
    };
    frame(&mut engine, 8, WarmStart::Cold);
    frame(&mut engine, 2, WarmStart::Previous);
    let cold = frame(&mut engine, 8, WarmStart::Cold);
    for round in 0..3 {
        // A warm frame reuses two of the cold frame's iteration buffers (any two).
        let warm = frame(&mut engine, 2, WarmStart::Previous);
        assert_eq!(warm[..8], cold[..8], "warm frame {round}");
        assert!(
            warm[8..].iter().all(|b| cold[8..].contains(b)),
            "warm frame {round}: a new iteration buffer"
        );
        assert_eq!(
            frame(&mut engine, 8, WarmStart::Cold),
            cold,
            "cold frame {round}"
        );
    }
}
