//! benches

use std::path::PathBuf;
use std::time::{Duration, Instant};

/// `WIDTHxHEIGHT` (e.g. `640x480`) as `(width, height)`; the error names what is wrong
/// (a clap `value_parser` for the benches' `--size`).
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("size {s:?} is not WIDTHxHEIGHT"))?;
    Ok((
        w.parse().map_err(|e| format!("width {w:?}: {e}"))?,
        h.parse().map_err(|e| format!("height {h:?}: {e}"))?,
    ))
}

/// Median wall time of `reps` (at least 1) timed calls of `f`, after one untimed warm-up call.
pub fn median_time(reps: usize, mut f: impl FnMut()) -> Duration {
    f();
    let mut times: Vec<Duration> = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .collect();
    times.sort();
    times[times.len() / 2]
}

/// `models/fast.safetensors` of the source tree `cargo run` runs a bench from
/// (`CARGO_MANIFEST_DIR` of this run), else of the tree it was compiled in: a
/// target directory shared by several clones may hold a binary built in another.
pub fn shipped_fast_model() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("../models/fast.safetensors")
}

/// The CPU's model name from /proc/cpuinfo (`"unknown"` where it is not there).
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown".to_owned())
}
