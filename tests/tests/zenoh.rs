//! scv-zenoh against real parts (tests/zenoh/ros2_check.py): a real Zenoh router and client
//! (eclipse-zenoh), ROS 2 messages decoded by rosbags' independent CDR implementation and ROS 2
//! Jazzy definitions, type hashes against rosbags' RIHS01, the liveliness tokens parsed, every
//! field against the daemon's own answer over iceoryx2; then the router killed and restarted,
//! the daemon restarted under the bridge, and the bridge killed while the daemon serves on.

use std::process::Command;

#[test]
fn ros2_topics_and_plain_keys_reach_a_real_zenoh_client_through_a_router() {
    let root = scv_e2e::workspace_root();
    let bin_dir = scv_e2e::binary("scv-zenoh")
        .parent()
        .expect("the binaries' directory")
        .to_path_buf();
    let work = std::env::temp_dir().join(format!("scv-zenoh-check-{}", std::process::id()));
    let out = Command::new(scv_e2e::python())
        .current_dir(&root)
        .arg("tests/zenoh/ros2_check.py")
        .arg("--bin-dir")
        .arg(&bin_dir)
        .arg("--work")
        .arg(&work)
        .arg("--model")
        .arg(scv_e2e::procs::test_model())
        .output()
        .expect("the venv's python could not be started");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    let log =
        |name: &str| std::fs::read_to_string(work.join(format!("{name}.log"))).unwrap_or_default();
    assert!(
        out.status.success(),
        "the Zenoh check failed ({}):\n{stdout}\n{}\nbridge log:\n{}\ndaemon log:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr),
        log("bridge"),
        log("scvd"),
    );
    let _ = std::fs::remove_dir_all(&work);
}
