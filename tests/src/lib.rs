//! Helpers shared by the cross-process end-to-end tests: where the workspace,
//! the built binaries and the pinned Python venv are.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root (the directory holding the root `Cargo.toml`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// The path of a workspace binary (`scvd`, `scv`) built in the same profile and
/// target directory as the running test executable.
///
/// Test executables live in `<target>/<profile>/deps/`; binaries in
/// `<target>/<profile>/`. Run `cargo build --release --workspace --bins` first
/// (the test command in the README does).
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_else(|_| PathBuf::from(name));
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    let path = profile_dir.join(name);
    assert!(
        path.exists(),
        "binary {} not found; build it with `cargo build --release --workspace --bins`",
        path.display()
    );
    path
}

/// The pinned Python venv (`training/requirements.txt`): `$SCV_VENV` when the
/// test command set it, otherwise `.ci/venv.sh` is asked (it builds the venv
/// once if it does not exist).
pub fn venv() -> PathBuf {
    if let Some(path) = std::env::var_os("SCV_VENV") {
        return PathBuf::from(path);
    }
    let out = Command::new(workspace_root().join(".ci/venv.sh"))
        .output()
        .expect(".ci/venv.sh could not be started");
    assert!(
        out.status.success(),
        ".ci/venv.sh failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    PathBuf::from(String::from_utf8_lossy(&out.stdout).trim())
}

/// The venv's Python interpreter.
pub fn python() -> PathBuf {
    venv().join("bin/python")
}

/// The pinned `rerun` CLI from the venv.
pub fn rerun_cli() -> PathBuf {
    venv().join("bin/rerun")
}

pub mod procs;
