//! The Python side of the suite, so `cargo test` runs everything: the
//! PyTorch reference, data, export and fixture tests under `training/tests`,
//! in the pinned venv (built on first use by `.ci/venv.sh`).

use std::process::Command;

#[test]
fn training_pytest_suite_passes() {
    let root = scv_e2e::workspace_root();
    let out = Command::new(scv_e2e::python())
        .current_dir(&root)
        .args([
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "training/tests",
        ])
        .output()
        .expect("the venv's python could not be started");
    assert!(
        out.status.success(),
        "pytest training/tests failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
