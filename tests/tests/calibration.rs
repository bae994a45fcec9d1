//! OpenCV as the oracle of calibration, rectification and reprojection: a real stereo camera
//! calibrated from OpenCV's sample chessboards (tests/opencv/rectify_oracle.py), its raw pairs
//! rectified by `scvd rectify` from OpenCV YAML, XML and ROS camera_info files and compared with
//! `cv2.remap`, the chessboard rows checked, and `scvd infer --raw --points` compared with
//! `cv2.reprojectImageTo3D`; then `scvd serve --calibration` fed the raw pair over shared memory
//! by the Python client, its depth, depth_mm, points and rectified_left services read by Python
//! subscribers and checked the same way, with the raw/rectified switch, a wrong size, a raw frame
//! without calibration and a bad calibration file.

use std::process::Command;

#[test]
fn scvd_rectifies_and_reprojects_a_real_calibration_as_opencv_does() {
    let root = scv_e2e::workspace_root();
    let work = std::env::temp_dir().join(format!("scv-rectify-oracle-{}", std::process::id()));
    let out = Command::new(scv_e2e::python())
        .current_dir(&root)
        .arg("tests/opencv/rectify_oracle.py")
        .arg("--scvd")
        .arg(scv_e2e::binary("scvd"))
        .arg("--work")
        .arg(&work)
        .arg("--data")
        .arg(scv_e2e::opencv_samples())
        .arg("--serve")
        .output()
        .expect("the venv's python could not be started");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    let daemon_log = std::fs::read_to_string(work.join("daemon.log")).unwrap_or_default();
    assert!(
        out.status.success(),
        "the OpenCV oracle failed ({}):\n{stdout}\n{}\nthe daemon's log ({}):\n{daemon_log}",
        out.status,
        String::from_utf8_lossy(&out.stderr),
        work.display()
    );
    let _ = std::fs::remove_dir_all(&work);
}
