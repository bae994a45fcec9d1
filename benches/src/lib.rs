//! benches

use std::path::PathBuf;

/// `models/fast.safetensors` of the source tree `cargo run` runs a bench from
/// (`CARGO_MANIFEST_DIR` of this run), else of the tree it was compiled in: a
/// target directory shared by several clones may hold a binary built in another.
pub fn shipped_fast_model() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("../models/fast.safetensors")
}
