//! Processes and isolated iceoryx2 domains for the transport tests.
//!
//! Every test gets its own domain (iceoryx2 prefix), so tests running in
//! parallel never meet; every process a test starts is killed when its
//! [`Proc`] is dropped, and every wait has a deadline, so nothing hangs.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc;
use scv_client::ipc::create_node;

/// A unique iceoryx2 domain; its shared-memory and service files are
/// removed when dropped.
#[derive(Debug)]
pub struct Domain {
    /// The domain name (`--domain`).
    pub name: String,
    /// A scratch directory for logs and files.
    pub dir: PathBuf,
}

static NEXT: AtomicU32 = AtomicU32::new(0);

impl Domain {
    /// A fresh domain for test `tag`.
    pub fn new(tag: &str) -> Self {
        let n = NEXT.fetch_add(1, Ordering::SeqCst);
        let name = format!("e2e{}x{n}{}", std::process::id(), &tag[..tag.len().min(8)]);
        let dir = std::env::temp_dir().join(format!("scv-e2e-{name}"));
        std::fs::create_dir_all(&dir).expect("scratch directory");
        Self { name, dir }
    }

    /// An iceoryx2 node (single-threaded ports) in this domain.
    pub fn node(&self, name: &str) -> iceoryx2::node::Node<ipc::Service> {
        create_node::<ipc::Service>(&self.name, name).expect("iceoryx2 node")
    }
}

fn remove_prefixed(dir: &Path, prefix: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(prefix) {
            if path.is_dir() {
                std::fs::remove_dir_all(&path).ok();
            } else {
                std::fs::remove_file(&path).ok();
            }
        } else if path.is_dir() {
            remove_prefixed(&path, prefix);
        }
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        let prefix = format!("{}_", self.name);
        remove_prefixed(Path::new("/dev/shm"), &prefix);
        remove_prefixed(Path::new("/tmp/iceoryx2"), &prefix);
        if !std::thread::panicking() {
            std::fs::remove_dir_all(&self.dir).ok();
        }
    }
}

/// A child process killed (SIGKILL) when dropped; stdout and stderr go to
/// files in the domain's directory.
#[derive(Debug)]
pub struct Proc {
    child: Option<Child>,
    /// What it is, for messages.
    pub label: String,
    stdout: PathBuf,
    stderr: PathBuf,
}

impl Proc {
    /// Starts `binary args...` in `domain`.
    pub fn spawn(domain: &Domain, label: &str, binary: &Path, args: &[&str]) -> Self {
        let n = NEXT.fetch_add(1, Ordering::SeqCst);
        let stdout = domain.dir.join(format!("{label}-{n}.out"));
        let stderr = domain.dir.join(format!("{label}-{n}.err"));
        let child = Command::new(binary)
            .args(args)
            .env("SCV_DOMAIN", &domain.name)
            .env("IOX2_LOG_LEVEL", "Warn")
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout).expect("stdout file"))
            .stderr(std::fs::File::create(&stderr).expect("stderr file"))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", binary.display()));
        Self {
            child: Some(child),
            label: label.to_owned(),
            stdout,
            stderr,
        }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// Sends a signal by name (`TERM`, `INT`) with kill(1).
    pub fn signal(&self, signal: &str) {
        let status = Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(self.pid().to_string())
            .status()
            .expect("kill(1)");
        assert!(status.success(), "kill -{signal} {} failed", self.pid());
    }

    /// SIGKILL, and reap it (so it does not linger as a zombie, which
    /// iceoryx2 would still count as alive).
    pub fn kill9(&mut self) {
        if let Some(mut child) = self.child.take() {
            child.kill().ok();
            child.wait().ok();
        }
    }

    /// Waits for the exit; `None` if it is still running after `timeout`
    /// (then it is killed).
    pub fn wait_exit(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let child = self.child.as_mut()?;
        let start = Instant::now();
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                self.child = None;
                return Some(status);
            }
            if start.elapsed() > timeout {
                self.kill9();
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// What it printed on stdout so far.
    pub fn stdout(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    /// What it printed on stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// Polls `f` until it holds or `timeout` passes; returns whether it held.
pub fn wait_for(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    loop {
        if f() {
            return true;
        }
        if start.elapsed() > timeout {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A model for transport tests: the shipped one when present, else
/// synthetic `fast` weights written once per test process (the numbers do
/// not matter for transport; the engine code that runs is the real one).
pub fn test_model() -> PathBuf {
    let shipped = crate::workspace_root().join("models/fast.safetensors");
    if shipped.exists() {
        return shipped;
    }
    let path =
        std::env::temp_dir().join(format!("scv-e2e-model-{}.safetensors", std::process::id()));
    if !path.exists() {
        let bytes = scv_kernels::testing::synthetic_model_bytes(&scv_kernels::ModelConfig::FAST, 7);
        let tmp = path.with_extension("partial");
        std::fs::write(&tmp, bytes).expect("write the test model");
        std::fs::rename(&tmp, &path).expect("publish the test model");
    }
    path
}
