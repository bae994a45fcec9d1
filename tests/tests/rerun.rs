//! Rerun end to end: `scvd` records to an `.rrd` file, the pinned `rerun`
//! CLI and Python SDK check what is in it, and the web viewer in headless
//! Chromium renders it (the screenshot must not be blank).
//!
//! The venv (`.ci/venv.sh`) and Chromium (`.ci/chromium.sh`) are built or
//! installed on first use. Every child runs under a watchdog.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use scv_client::protocol::PixelFormat;
use scv_client::synthetic::SyntheticScene;

/// Watchdog for every child process (not a timing assertion).
const WATCHDOG: Duration = Duration::from_secs(300);
const FRAMES: u64 = 12;
const INTERNALS_EVERY: u64 = 5;

struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("scv-rerun-e2e-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.0).ok();
    }
}

/// Runs `cmd` to completion, killing it if it outlives the watchdog.
fn run(mut cmd: Command) -> Output {
    let what = format!("{cmd:?}");
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
    let start = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if start.elapsed() > WATCHDOG => {
                child.kill().ok();
                let out = child.wait_with_output().expect("wait");
                panic!(
                    "{what} hung; stderr:\n{}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => panic!("{what}: {e}"),
        }
    }
    child.wait_with_output().expect("wait")
}

fn ok(cmd: Command) -> String {
    let what = format!("{cmd:?}");
    let out = run(cmd);
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A command that finds the venv's `rerun` on PATH.
fn with_venv_path(program: impl AsRef<std::ffi::OsStr>) -> Command {
    let mut cmd = Command::new(program);
    let path = std::env::var_os("PATH").unwrap_or_default();
    let mut paths = vec![scv_e2e::venv().join("bin")];
    paths.extend(std::env::split_paths(&path));
    cmd.env("PATH", std::env::join_paths(paths).expect("PATH"));
    cmd
}

/// `scvd infer --repeat FRAMES --rerun save=…` on a synthetic pair, every frame logged: with
/// `--rerun-lossless`, which also lifts a CPU limit that would otherwise thin every frame.
fn record_infer(dir: &Path) -> PathBuf {
    record_infer_with(dir, &["--rerun-lossless", "--rerun-cpu-limit", "0.0001"]).0
}

/// `scvd infer --repeat FRAMES --rerun save=…` with `extra` flags; the file and stderr.
fn record_infer_with(dir: &Path, extra: &[&str]) -> (PathBuf, String) {
    let (w, h) = (160u32, 96u32);
    let scene = SyntheticScene::new(w, h);
    let stride = w as usize * 3;
    let (mut left, mut right) = (
        vec![0u8; stride * h as usize],
        vec![0u8; stride * h as usize],
    );
    scene.render(0, PixelFormat::Rgb8, stride, &mut left, &mut right);
    let (lp, rp) = (dir.join("left.png"), dir.join("right.png"));
    image::save_buffer(&lp, &left, w, h, image::ExtendedColorType::Rgb8).expect("png");
    image::save_buffer(&rp, &right, w, h, image::ExtendedColorType::Rgb8).expect("png");
    let rrd = dir.join("infer.rrd");
    let mut cmd = Command::new(scv_e2e::binary("scvd"));
    cmd.arg("infer")
        .arg("--left")
        .arg(&lp)
        .arg("--right")
        .arg(&rp)
        .arg("--output")
        .arg(dir.join("d.pfm"))
        .args(["--repeat", &FRAMES.to_string(), "--warm-iters", "3"])
        .arg(format!("--rerun=save={}", rrd.display()))
        .args(["--rerun-internals-every", &INTERNALS_EVERY.to_string()])
        .args(["--rerun-calibration", "160,80,48,0.1"])
        .args(extra);
    let what = format!("{cmd:?}");
    let out = run(cmd);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{stderr}",
        out.status
    );
    (rrd, stderr)
}

/// The `"key": value` number after `"entity":` in check_rrd.py's JSON.
fn rows(json: &str, entity: &str) -> Option<u64> {
    let key = format!("\"{entity}\": ");
    let rest = &json[json.find(&key)? + key.len()..];
    rest.split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

fn number(json: &str, key: &str) -> f64 {
    let key = format!("\"{key}\": ");
    let start = json
        .find(&key)
        .map(|i| i + key.len())
        .unwrap_or_else(|| panic!("{key} in {json}"));
    json[start..]
        .split([',', '}'])
        .next()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("{key} in {json}"))
}

#[test]
fn infer_recording_has_the_entities_timelines_and_counts() {
    let dir = TempDir::new("rrd");
    let rrd = record_infer(&dir.0);

    let mut verify = Command::new(scv_e2e::rerun_cli());
    verify.args(["rrd", "verify"]).arg(&rrd);
    ok(verify);

    let mut stats = Command::new(scv_e2e::rerun_cli());
    stats.args(["rrd", "stats"]).arg(&rrd);
    let stats = ok(stats);
    assert!(stats.contains("/infer/output/disparity"), "{stats}");

    let mut check = Command::new(scv_e2e::python());
    check
        .arg(scv_e2e::workspace_root().join("tests/rerun/check_rrd.py"))
        .arg(&rrd);
    let json = ok(check);
    assert!(json.contains("\"recordings\": 1"), "{json}");
    assert!(json.contains("\"blueprints\": 1"), "{json}");
    assert!(json.contains("\"frame\""), "timelines: {json}");

    let every_frame = [
        "/infer/input/left",
        "/infer/input/right",
        "/infer/output/disparity",
        "/infer/scene/camera/depth",
        "/infer/net/residuals",
        "/infer/state/warm",
        "/infer/state/iterations",
        "/infer/timings/encoder",
        "/infer/timings/cost_volume",
        "/infer/timings/iterations",
        "/infer/timings/upsampling",
        "/infer/timings/total",
    ];
    for entity in every_frame {
        assert_eq!(rows(&json, entity), Some(FRAMES), "{entity}: {json}");
    }
    let internals_frames = FRAMES.div_ceil(INTERNALS_EVERY);
    for entity in [
        "/infer/output/confidence",
        "/infer/net/topk_disparity",
        "/infer/net/topk_cost",
        "/infer/net/encoded_cost",
        "/infer/net/iteration_disparity",
        "/infer/scene/points",
    ] {
        assert_eq!(
            rows(&json, entity),
            Some(internals_frames),
            "{entity}: {json}"
        );
    }
    assert!(json.contains("\"/infer/scene/camera\""), "pinhole: {json}");
}

/// `--rerun-encoded-cost-iteration` picks which iteration's encoded costs an internals frame
/// logs; a warm frame with fewer iterations logs its last, and the recording says which.
#[test]
fn encoded_costs_come_from_the_chosen_iteration() {
    let dir = TempDir::new("encoded-cost-iteration");
    let (rrd, _) = record_infer_with(
        &dir.0,
        &["--rerun-lossless", "--rerun-encoded-cost-iteration", "5"],
    );
    let mut check = Command::new(scv_e2e::python());
    check
        .arg(scv_e2e::workspace_root().join("tests/rerun/check_rrd.py"))
        .arg(&rrd)
        .arg("/infer/net/encoded_cost_iteration");
    let json = ok(check);
    // Frame 0 is cold (the model's 8 iterations), the others warm with 3.
    let expected: Vec<String> = (0..FRAMES)
        .step_by(INTERNALS_EVERY as usize)
        .map(|frame| format!("[{frame}, {}]", if frame == 0 { "5.0" } else { "3.0" }))
        .collect();
    let expected = format!(
        "\"/infer/net/encoded_cost_iteration\": [{}]",
        expected.join(", ")
    );
    assert!(json.contains(&expected), "{expected} in {json}");
}

/// Over `--rerun-cpu-limit`, frames keep their disparity, timings and state but lose their
/// input images, depth and internals, and the recording says so and counts them.
#[test]
fn over_the_cpu_limit_frames_keep_only_their_disparity() {
    let dir = TempDir::new("cpu-limit");
    // 0.0001% of the cores: over as soon as the first reading is taken.
    let (rrd, stderr) = record_infer_with(&dir.0, &["--rerun-cpu-limit", "0.0001"]);
    let thinned: u64 = stderr
        .split("frames logged, ")
        .nth(1)
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no thinned count in stderr:\n{stderr}"));
    assert!(thinned > 0, "{stderr}");

    let mut check = Command::new(scv_e2e::python());
    check
        .arg(scv_e2e::workspace_root().join("tests/rerun/check_rrd.py"))
        .arg(&rrd);
    let json = ok(check);
    let logged = rows(&json, "/infer/timings/total").unwrap_or(0);
    let with_images = rows(&json, "/infer/input/left").unwrap_or(0);
    assert!(logged > 0, "{json}");
    assert_eq!(
        with_images + thinned,
        logged,
        "every logged frame has its input images unless it was thinned: {json}\n{stderr}"
    );
    // The disparity stays on every frame; the depth (and error map) only on full ones.
    assert_eq!(
        rows(&json, "/infer/output/disparity"),
        Some(logged),
        "{json}"
    );
    assert_eq!(
        rows(&json, "/infer/scene/camera/depth").unwrap_or(0),
        with_images,
        "{json}"
    );
    assert!(
        rows(&json, "/telemetry/thinned_frames").is_some_and(|n| n > 0),
        "{json}"
    );
}

#[test]
fn web_viewer_renders_a_recording() {
    let dir = TempDir::new("viewer");
    let rrd = record_infer(&dir.0);
    let shot = dir.0.join("shot.png");
    // The viewer loads its wasm and the recording in real time, which on a
    // busy machine often outlasts Chromium's virtual-time budget (a failed
    // try shows a blank or welcome page after about 10 s): retry, with
    // longer budgets, for up to five minutes of real time before judging.
    let mut json = String::new();
    let started = std::time::Instant::now();
    for budget_ms in ["60000", "120000", "240000"].iter().cycle() {
        let mut render =
            with_venv_path(scv_e2e::workspace_root().join("tests/rerun/screenshot.sh"));
        render
            .env("CHROMIUM", scv_e2e::chromium())
            .arg(&rrd)
            .arg(&shot)
            .args(["1600x1000", budget_ms]);
        ok(render);
        let mut check = Command::new(scv_e2e::python());
        check
            .arg(scv_e2e::workspace_root().join("tests/rerun/check_screenshot.py"))
            .arg(&shot);
        json = ok(check);
        if number(&json, "non_background_fraction") > 0.1
            || started.elapsed() > std::time::Duration::from_secs(300)
        {
            break;
        }
    }
    // A blank or still-loading page is one flat colour; the viewer with the
    // recording's grid of views has images, plots and text.
    assert!(number(&json, "non_background_fraction") > 0.1, "{json}");
    assert!(number(&json, "distinct_colours") > 100.0, "{json}");
    assert!(number(&json, "luminance_stddev") > 20.0, "{json}");
}
