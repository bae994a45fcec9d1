//! The logging threads' share of the machine, and the limit that keeps it small
//! (`--rerun-cpu-limit`).
//!
//! The logging threads run at the lowest priority, but on a machine whose cores the engine keeps
//! busy they still take CPU from it: the engine's idle workers yield their core to them and wait
//! for it until the scheduler's next tick (docs/rerun.md, "Overhead"). There the frames/s lost
//! is about the logging threads' CPU over the engine's. [`CpuBudget`] keeps that CPU within a
//! share of all cores: a token bucket filled at the limit's rate, holding at most one second
//! of it, emptied by the CPU the logging threads used ([`LoggingCpuMeter`]). While it
//! is empty, frames are logged without their input images, error map, depth and internals
//! (their disparity, timings, residuals and state still are), and counted.

use std::collections::HashMap;
use std::time::Duration;

/// How often the logging threads' CPU is read (each read opens a few files in `/proc`).
pub const SAMPLE_EVERY: Duration = Duration::from_millis(100);

/// Names (prefixes of `/proc/self/task/*/comm`, at most 15 bytes) of the threads that log:
/// ours, and those Rerun's SDK starts for a recording and its sinks.
const LOGGING_THREAD_PREFIXES: [&str; 6] = [
    "scv-rerun",
    "scv-rrd-writer",
    "ChunkBatcher",
    "RecordingStream",
    "message_proxy",
    "re_grpc",
];

/// A token bucket of CPU time: filled at `share` of all cores, holding at most
/// [`CpuBudget::BURST`] of that rate, drained by what the logging threads used.
#[derive(Debug, Clone)]
pub struct CpuBudget {
    /// CPU nanoseconds allowed per wall nanosecond (limit percent / 100 x cores).
    rate: f64,
    /// Tokens in CPU nanoseconds; below zero: over the limit.
    tokens: f64,
    /// The last reading, `(wall, cpu)` nanoseconds; the count starts at `(0, 0)`.
    last: (u64, u64),
}

impl CpuBudget {
    /// Wall time whose allowance the bucket can hold: how much a burst may take beyond the
    /// limit. One second: the logging's work comes in bursts of about that period (the
    /// `.rrd` writer and the gRPC client take each batch, sent every `--rerun-flush-ms`, 1000 ms
    /// for `save` and `serve`, in one go), and a shorter bucket would leave frames without
    /// images after every batch even where the logging's average is well within the limit.
    pub const BURST: Duration = Duration::from_secs(1);

    /// A budget of `percent` of `cores` cores; starts full, at wall time 0 with no CPU used.
    pub fn new(percent: f64, cores: usize) -> Self {
        #[expect(clippy::cast_precision_loss, reason = "core counts are small")]
        let rate = percent / 100.0 * cores.max(1) as f64;
        Self {
            rate,
            tokens: rate * Self::burst_nanos(),
            last: (0, 0),
        }
    }

    fn burst_nanos() -> f64 {
        #[expect(clippy::cast_precision_loss, reason = "one second in nanoseconds")]
        let nanos = Self::BURST.as_nanos() as f64;
        nanos
    }

    /// Takes a reading: `wall_nanos` (on the clock the budget started at 0) and `cpu_nanos`, the
    /// logging threads' CPU so far (it may fall, when a logging thread ends: that reading only
    /// restarts the count). Returns whether the logging is over its limit.
    pub fn update(&mut self, wall_nanos: u64, cpu_nanos: u64) -> bool {
        let (last_wall, last_cpu) = self.last;
        #[expect(clippy::cast_precision_loss, reason = "differences of a few seconds")]
        let (wall, cpu) = (
            wall_nanos.saturating_sub(last_wall) as f64,
            cpu_nanos.saturating_sub(last_cpu) as f64,
        );
        let full = self.rate * Self::burst_nanos();
        self.tokens = (self.tokens + self.rate * wall).min(full) - cpu;
        self.last = (wall_nanos, cpu_nanos);
        self.is_over()
    }

    /// Whether the last reading found the logging over its limit.
    pub fn is_over(&self) -> bool {
        self.tokens < 0.0
    }
}

/// Reads the CPU time of this process's logging threads from `/proc/self/task` (Linux; elsewhere
/// it reads nothing and the limit never applies).
#[derive(Debug)]
pub struct LoggingCpuMeter {
    /// Name prefixes of the threads counted.
    prefixes: &'static [&'static str],
    /// Thread id -> whether its name is a logging thread's (a thread's name is read once).
    known: HashMap<u32, bool>,
}

impl Default for LoggingCpuMeter {
    fn default() -> Self {
        Self::with_prefixes(&LOGGING_THREAD_PREFIXES)
    }
}

impl LoggingCpuMeter {
    /// A meter of the threads whose names start with one of `prefixes`.
    pub fn with_prefixes(prefixes: &'static [&'static str]) -> Self {
        Self {
            prefixes,
            known: HashMap::new(),
        }
    }

    /// The summed CPU time of the logging threads alive now, in nanoseconds; `None` when
    /// `/proc/self/task` cannot be read.
    pub fn logging_cpu_nanos(&mut self) -> Option<u64> {
        let tasks = std::fs::read_dir("/proc/self/task").ok()?;
        let mut total = 0u64;
        let mut alive = Vec::new();
        for task in tasks.filter_map(Result::ok) {
            let Some(tid) = task
                .file_name()
                .to_str()
                .and_then(|s| s.parse::<u32>().ok())
            else {
                continue;
            };
            alive.push(tid);
            let prefixes = self.prefixes;
            let logging = *self.known.entry(tid).or_insert_with(|| {
                std::fs::read_to_string(task.path().join("comm"))
                    .is_ok_and(|name| has_prefix(prefixes, name.trim_end()))
            });
            if logging
                && let Some(nanos) = std::fs::read_to_string(task.path().join("schedstat"))
                    .ok()
                    .and_then(|stat| parse_schedstat_cpu_nanos(&stat))
            {
                total = total.saturating_add(nanos);
            }
        }
        self.known.retain(|tid, _| alive.contains(tid));
        Some(total)
    }
}

/// Whether `name` starts with one of `prefixes`.
fn has_prefix(prefixes: &[&str], name: &str) -> bool {
    prefixes.iter().any(|prefix| name.starts_with(prefix))
}

/// The first field of `/proc/.../schedstat`: time spent on a CPU, in nanoseconds.
fn parse_schedstat_cpu_nanos(stat: &str) -> Option<u64> {
    stat.split_whitespace().next()?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_budget_starts_full_and_allows_one_burst() {
        // 5% of 2 cores: 100 ms of CPU per second, a bucket of 100 ms.
        let mut budget = CpuBudget::new(5.0, 2);
        assert!(!budget.update(0, 0));
        // 90 ms of logging CPU within 10 ms: the burst covers it.
        assert!(!budget.update(10 * MS, 90 * MS));
        // 20 ms more at once: 100 + 1 - 110 < 0.
        assert!(budget.update(20 * MS, 110 * MS));
        assert!(budget.is_over());
    }

    #[test]
    fn logging_at_the_limit_stays_within_it_and_above_it_goes_over() {
        let mut budget = CpuBudget::new(5.0, 2);
        budget.update(0, 0);
        // 10 ms of CPU every 100 ms is exactly 5% of two cores: never over.
        for step in 1..=100 {
            assert!(
                !budget.update(step * 100 * MS, step * 10 * MS),
                "step {step}"
            );
        }
        // 15 ms every 100 ms drains 5 ms a step from the 90 ms left after the last step: over
        // at the 19th step.
        let (wall, cpu) = (100 * 100 * MS, 100 * 10 * MS);
        let over_at = (1..=40)
            .find(|&step| budget.update(wall + step * 100 * MS, cpu + step * 15 * MS))
            .unwrap();
        assert_eq!(over_at, 19);
        // Idle again: the bucket refills, the limit lifts at the next reading.
        assert!(!budget.update(wall + 41 * 100 * MS, cpu + 19 * 15 * MS));
    }

    #[test]
    fn the_bucket_holds_at_most_one_burst() {
        let mut budget = CpuBudget::new(10.0, 1);
        budget.update(0, 0);
        // A long idle stretch does not bank more than a second's allowance (100 ms).
        budget.update(60_000 * MS, 0);
        assert!(!budget.update(60_001 * MS, 100 * MS));
        assert!(budget.update(60_002 * MS, 102 * MS));
    }

    #[test]
    fn cpu_used_before_the_first_reading_counts() {
        // 5% of 2 cores: a bucket of 100 ms.
        assert!(!CpuBudget::new(5.0, 2).update(0, 100 * MS));
        assert!(CpuBudget::new(5.0, 2).update(0, 101 * MS));
    }

    #[test]
    fn a_falling_cpu_reading_restarts_the_count() {
        let mut budget = CpuBudget::new(50.0, 2);
        budget.update(0, 500 * MS);
        // A logging thread ended: the sum fell; nothing is charged.
        assert!(!budget.update(100 * MS, 100 * MS));
        assert!(!budget.update(200 * MS, 110 * MS));
    }

    #[test]
    fn logging_threads_are_told_by_name() {
        for name in [
            "scv-rerun",
            "scv-rerun-grpc",
            "scv-rrd-writer",
            "ChunkBatcher::c",
            "RecordingStream",
            "message_proxy_c",
        ] {
            assert!(has_prefix(&LOGGING_THREAD_PREFIXES, name), "{name}");
        }
        for name in ["scvd", "scv-kernel-cam0", "scv-stream-cam0", "scv-rx-cam0"] {
            assert!(!has_prefix(&LOGGING_THREAD_PREFIXES, name), "{name}");
        }
        assert_eq!(
            parse_schedstat_cpu_nanos("82581785 1234 56\n"),
            Some(82_581_785)
        );
        assert_eq!(parse_schedstat_cpu_nanos(""), None);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn the_meter_counts_a_named_logging_thread_and_not_others() {
        // Spins until this thread has used `millis` of CPU (not of wall time: the test may
        // share its cores).
        let spin = |millis: u64| {
            let own = || {
                std::fs::read_to_string("/proc/thread-self/schedstat")
                    .ok()
                    .and_then(|stat| parse_schedstat_cpu_nanos(&stat))
                    .unwrap()
            };
            let start = own();
            while own() - start < millis * MS {
                std::hint::spin_loop();
            }
        };
        let mut meter = LoggingCpuMeter::with_prefixes(&["scv-budget-test"]);
        let before = meter.logging_cpu_nanos().unwrap();
        // Burning CPU on this test thread is not counted...
        spin(30);
        let (go_tx, go_rx) = std::sync::mpsc::channel::<()>();
        let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("scv-budget-test".to_owned())
            .spawn(move || {
                go_rx.recv().ok();
                spin(50);
                done_tx.send(()).ok();
                // Stay alive until the reading is taken.
                go_rx.recv().ok();
            })
            .unwrap();
        go_tx.send(()).unwrap();
        done_rx.recv().unwrap();
        let after = meter.logging_cpu_nanos().unwrap();
        go_tx.send(()).unwrap();
        thread.join().unwrap();
        // ... the named thread's 50 ms are.
        let counted = after.saturating_sub(before);
        assert!(
            (50 * MS..80 * MS).contains(&counted),
            "counted {counted} ns"
        );
    }
}
