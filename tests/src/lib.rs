//! Helpers shared by the cross-process end-to-end tests: where the workspace,
//! the built binaries and the pinned Python venv are.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The workspace root (the directory holding the root `Cargo.toml`).
///
/// Cargo sets `CARGO_MANIFEST_DIR` for the test process it runs; that wins over
/// the directory this crate was compiled in, so that a target directory shared by
/// several clones (`.ci/run` keeps one outside the clone) never points a test at
/// another clone's files.
pub fn workspace_root() -> PathBuf {
    let manifest_dir = std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from);
    manifest_dir
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// The path of a workspace binary (`scvd`, `scv`, ...) in the same profile and
/// target directory as the running test executable.
///
/// Test executables live in `<target>/<profile>/deps/`, binaries in
/// `<target>/<profile>/`. `cargo test` does not build other packages'
/// binaries, so the first call runs `cargo build --workspace --bins` in the
/// test's profile and target directory (a no-op when they are up to date).
pub fn binary(name: &str) -> PathBuf {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    let exe = std::env::current_exe().unwrap_or_else(|_| PathBuf::from(name));
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."));
    let built = BUILT.get_or_init(|| build_binaries(&profile_dir));
    if let Err(err) = built {
        panic!("building the workspace binaries failed: {err}");
    }
    let path = profile_dir.join(name);
    assert!(path.exists(), "binary {} was not built", path.display());
    path
}

fn build_binaries(profile_dir: &Path) -> Result<(), String> {
    let profile = profile_dir
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| format!("no profile in {}", profile_dir.display()))?;
    let target_dir = profile_dir
        .parent()
        .ok_or_else(|| format!("no target dir above {}", profile_dir.display()))?;
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.current_dir(workspace_root())
        .args(["build", "--workspace", "--bins", "--profile"])
        .arg(if profile == "debug" { "dev" } else { profile })
        .env("CARGO_TARGET_DIR", target_dir);
    let status = cmd
        .status()
        .map_err(|e| format!("cargo could not be started: {e}"))?;
    if status.success() {
        Ok(())
    } else {
        Err(format!("cargo build exited with {status}"))
    }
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

/// A Chromium for the Rerun web-viewer test: `chromium` on PATH, installed
/// once with `.ci/chromium.sh` (Debian's package) when it is missing.
pub fn chromium() -> PathBuf {
    static FOUND: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let found = FOUND.get_or_init(|| {
        let out = Command::new(workspace_root().join(".ci/chromium.sh"))
            .output()
            .map_err(|e| format!(".ci/chromium.sh could not be started: {e}"))?;
        if out.status.success() {
            Ok(PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
        } else {
            Err(format!(
                ".ci/chromium.sh failed: {}",
                String::from_utf8_lossy(&out.stderr)
            ))
        }
    });
    match found {
        Ok(path) => path.clone(),
        Err(err) => panic!("no Chromium for the viewer test: {err}"),
    }
}

/// The directory of OpenCV's sample images (Debian's `opencv-doc`), installed once with
/// `.ci/opencv-samples.sh` when missing.
pub fn opencv_samples() -> PathBuf {
    static FOUND: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let found = FOUND.get_or_init(|| {
        let out = Command::new(workspace_root().join(".ci/opencv-samples.sh"))
            .output()
            .map_err(|e| format!(".ci/opencv-samples.sh could not be started: {e}"))?;
        if out.status.success() {
            Ok(PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
        } else {
            Err(format!(
                ".ci/opencv-samples.sh failed: {}",
                String::from_utf8_lossy(&out.stderr)
            ))
        }
    });
    match found {
        Ok(path) => path.clone(),
        Err(err) => panic!("{err}"),
    }
}
