//! The logging threads' share of the machine, and the limit that keeps it small
//! (`--rerun-cpu-limit`).
//!
//! The logging threads run at the lowest priority, but on a machine whose cores the engine keeps
//! busy they still take CPU from it: the engine's idle workers yield their core to them and wait
//! for it until the scheduler's next tick (docs/rerun.md, "Overhead"). There the frames/s lost
//! is about the logging threads' CPU over the engine's. [`CpuBudget`] keeps that CPU within a
//! share of all cores plus the time the engine leaves them idle: a token bucket filled at the
//! limit's rate and by every core for as long as the engine waits for its next frame
//! ([`EngineIdle`]), holding at most one second of either, emptied by the CPU the logging
//! threads used ([`LoggingCpuMeter`]). A camera-paced engine leaves the logging all it needs;
//! one that runs back to back leaves it the limit. While the bucket is empty, frames are
//! logged without their input images, error map, depth and internals (their disparity,
//! timings, residuals and state still are), and counted.

use std::collections::HashMap;
use std::time::{Duration, Instant};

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

/// How recently a stream must have ended a frame to count in [`EngineIdle`].
pub const ACTIVE_WITHIN: Duration = Duration::from_secs(1);

/// A token bucket of CPU time: filled at `share` of all cores and by all cores while the engine
/// is idle, holding at most [`CpuBudget::BURST`] of the share's rate or of the idle time's
/// recent rate, whichever is more, drained by what the logging threads used.
#[derive(Debug, Clone)]
pub struct CpuBudget {
    /// CPU nanoseconds allowed per wall nanosecond (limit percent / 100 x cores).
    rate: f64,
    /// The cores, each of them free while the engine is idle.
    cores: f64,
    /// Tokens in CPU nanoseconds; below zero: over the limit.
    tokens: f64,
    /// CPU nanoseconds per wall nanosecond the engine's idle time has been adding lately (a
    /// moving average over about [`CpuBudget::BURST`]).
    idle_rate: f64,
    /// The last reading, `(wall, cpu, engine idle)` nanoseconds; the count starts at `(0, 0, 0)`.
    last: (u64, u64, u64),
}

impl CpuBudget {
    /// Wall time whose allowance the bucket can hold: how much a burst may take beyond the
    /// limit. One second: the logging's work comes in bursts (the `.rrd` writer and the gRPC
    /// client take each batch, sent every `--rerun-flush-ms`, 250 ms for `save` and `serve` and
    /// up to 10 s if asked, in one go), and a bucket shorter than a batch would leave frames
    /// without images after every batch even where the logging's average is well within the
    /// limit.
    pub const BURST: Duration = Duration::from_secs(1);

    /// A budget of `percent` of `cores` cores; starts full, at wall time 0 with no CPU used.
    pub fn new(percent: f64, cores: usize) -> Self {
        #[expect(clippy::cast_precision_loss, reason = "core counts are small")]
        let cores = cores.max(1) as f64;
        let rate = percent / 100.0 * cores;
        Self {
            rate,
            cores,
            tokens: rate * Self::burst_nanos(),
            idle_rate: 0.0,
            last: (0, 0, 0),
        }
    }

    fn burst_nanos() -> f64 {
        #[expect(clippy::cast_precision_loss, reason = "one second in nanoseconds")]
        let nanos = Self::BURST.as_nanos() as f64;
        nanos
    }

    /// Takes a reading, all three so far, in nanoseconds: `wall_nanos` (on the clock the budget
    /// started at 0), `cpu_nanos`, the logging threads' CPU (it may fall, when a logging thread
    /// ends: that reading only restarts the count), and `engine_idle_nanos`, the wall time the
    /// engine spent waiting for frames ([`EngineIdle`]). Returns whether the logging is over
    /// its limit.
    pub fn update(&mut self, wall_nanos: u64, cpu_nanos: u64, engine_idle_nanos: u64) -> bool {
        let (last_wall, last_cpu, last_idle) = self.last;
        #[expect(clippy::cast_precision_loss, reason = "differences of a few seconds")]
        let (wall, cpu, idle) = (
            wall_nanos.saturating_sub(last_wall) as f64,
            cpu_nanos.saturating_sub(last_cpu) as f64,
            engine_idle_nanos.saturating_sub(last_idle) as f64,
        );
        let credit = self.cores * idle;
        if wall > 0.0 {
            let weight = (wall / Self::burst_nanos()).min(1.0);
            self.idle_rate += weight * (credit / wall - self.idle_rate);
        }
        // One second of what fills the bucket: the limit, or lately the engine's idle time.
        let full = self.rate.max(self.idle_rate) * Self::burst_nanos();
        self.tokens = (self.tokens + self.rate * wall + credit).min(full) - cpu;
        self.last = (wall_nanos, cpu_nanos, engine_idle_nanos);
        self.is_over()
    }

    /// Whether the last reading found the logging over its limit.
    pub fn is_over(&self) -> bool {
        self.tokens < 0.0
    }
}

/// The wall time the streams' inference threads spend waiting for their next frame.
///
/// A stream's idle time before a frame is the time from the end of its previous frame (as
/// [`EngineIdle::frame_done`] was told it: after the hand-off to logging) to this frame's end,
/// less the time this frame kept the stream's thread busy (the engine and the hand-off). It is
/// counted when the frame ends, so it never runs ahead of what happened. With several streams, whose engines share the cores, the engine as a whole
/// is idle for what their idle times leave after each covers the others' busy time: their sum
/// less `streams - 1` times the wall time, at least zero.
#[derive(Debug)]
pub struct EngineIdle {
    /// Per stream: when its last frame ended, and its idle time since the last
    /// [`EngineIdle::take`].
    streams: HashMap<String, (Instant, Duration)>,
    /// When [`EngineIdle::take`] was last called.
    last_take: Instant,
}

impl EngineIdle {
    /// Starts counting at `now`.
    pub fn new(now: Instant) -> Self {
        Self {
            streams: HashMap::new(),
            last_take: now,
        }
    }

    /// A frame of `stream` that kept its thread busy for `busy` (the engine and the hand-off to
    /// logging) ended at `now`. The first frame of a stream only starts its count.
    pub fn frame_done(&mut self, stream: &str, busy: Duration, now: Instant) {
        if let Some((last_end, idle)) = self.streams.get_mut(stream) {
            *idle += now
                .saturating_duration_since(*last_end)
                .saturating_sub(busy);
            *last_end = now;
        } else {
            self.streams
                .insert(stream.to_owned(), (now, Duration::ZERO));
        }
    }

    /// The engine's idle time since the last call, up to `now`: of the streams that ended a
    /// frame within [`ACTIVE_WITHIN`] of `now` (a stream that stopped sending is left out, and
    /// forgotten after a minute).
    pub fn take(&mut self, now: Instant) -> Duration {
        let wall = now.saturating_duration_since(self.last_take);
        self.last_take = now;
        let (mut sum, mut active) = (Duration::ZERO, 0u32);
        for (last_end, idle) in self.streams.values_mut() {
            if now.saturating_duration_since(*last_end) <= ACTIVE_WITHIN {
                sum += *idle;
                active += 1;
            }
            *idle = Duration::ZERO;
        }
        self.streams.retain(|_, (last_end, _)| {
            now.saturating_duration_since(*last_end) < 60 * ACTIVE_WITHIN
        });
        sum.saturating_sub(wall * active.saturating_sub(1))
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
        assert!(!budget.update(0, 0, 0));
        // 90 ms of logging CPU within 10 ms: the burst covers it.
        assert!(!budget.update(10 * MS, 90 * MS, 0));
        // 20 ms more at once: 100 + 1 - 110 < 0.
        assert!(budget.update(20 * MS, 110 * MS, 0));
        assert!(budget.is_over());
    }

    #[test]
    fn logging_at_the_limit_stays_within_it_and_above_it_goes_over() {
        let mut budget = CpuBudget::new(5.0, 2);
        budget.update(0, 0, 0);
        // 10 ms of CPU every 100 ms is exactly 5% of two cores: never over.
        for step in 1..=100 {
            assert!(
                !budget.update(step * 100 * MS, step * 10 * MS, 0),
                "step {step}"
            );
        }
        // 15 ms every 100 ms drains 5 ms a step from the 90 ms left after the last step: over
        // at the 19th step.
        let (wall, cpu) = (100 * 100 * MS, 100 * 10 * MS);
        let over_at = (1..=40)
            .find(|&step| budget.update(wall + step * 100 * MS, cpu + step * 15 * MS, 0))
            .unwrap();
        assert_eq!(over_at, 19);
        // Idle again: the bucket refills, the limit lifts at the next reading.
        assert!(!budget.update(wall + 41 * 100 * MS, cpu + 19 * 15 * MS, 0));
    }

    #[test]
    fn the_bucket_holds_at_most_one_burst() {
        let mut budget = CpuBudget::new(10.0, 1);
        budget.update(0, 0, 0);
        // A long idle stretch does not bank more than a second's allowance (100 ms).
        budget.update(60_000 * MS, 0, 0);
        assert!(!budget.update(60_001 * MS, 100 * MS, 0));
        assert!(budget.update(60_002 * MS, 102 * MS, 0));
    }

    #[test]
    fn cpu_used_before_the_first_reading_counts() {
        // 5% of 2 cores: a bucket of 100 ms.
        assert!(!CpuBudget::new(5.0, 2).update(0, 100 * MS, 0));
        assert!(CpuBudget::new(5.0, 2).update(0, 101 * MS, 0));
    }

    #[test]
    fn the_engine_idle_time_is_every_core_free_for_logging() {
        // 5% of 2 cores is 10 ms per 100 ms; an engine idle 20 ms of every 100 ms adds 2 x 20.
        let mut budget = CpuBudget::new(5.0, 2);
        for step in 1..=100 {
            assert!(
                !budget.update(step * 100 * MS, step * 50 * MS, step * 20 * MS),
                "step {step}"
            );
        }
        // Back to back (no idle time) the same logging drains what is left after each step (50
        // of the 100 ms the bucket holds) by 40 ms a step: over at the second.
        let (wall, cpu, idle) = (100 * 100 * MS, 100 * 50 * MS, 100 * 20 * MS);
        let over_at = (1..=10)
            .find(|&step| budget.update(wall + step * 100 * MS, cpu + step * 50 * MS, idle))
            .unwrap();
        assert_eq!(over_at, 2);
    }

    #[test]
    fn the_bucket_holds_a_second_of_the_engines_recent_idle_time() {
        // 5% of 2 cores holds 100 ms; an engine idle half the time adds a core, 1 s a second.
        let mut budget = CpuBudget::new(5.0, 2);
        for step in 1..=50 {
            budget.update(step * 100 * MS, 0, step * 50 * MS);
        }
        // A burst of 300 ms of logging fits in what the idle time filled...
        assert!(!budget.update(51 * 100 * MS, 300 * MS, 51 * 50 * MS));
        // ... and would not with the limit alone.
        let mut limit_only = CpuBudget::new(5.0, 2);
        for step in 1..=50 {
            limit_only.update(step * 100 * MS, 0, 0);
        }
        assert!(limit_only.update(51 * 100 * MS, 300 * MS, 0));
    }

    #[test]
    fn a_streams_idle_time_is_its_gaps_less_its_engine_time() {
        let start = Instant::now();
        let at = |ms: u64| start + Duration::from_millis(ms);
        let mut idle = EngineIdle::new(start);
        // Camera-paced: a frame every 50 ms, 30 of them in the engine. The first frame only
        // starts the count.
        for frame in 0..10 {
            idle.frame_done("cam0", Duration::from_millis(30), at(50 * frame));
        }
        assert_eq!(idle.take(at(460)), Duration::from_millis(9 * 20));
        // Back to back: the gaps are the engine times.
        for frame in 1..=10 {
            idle.frame_done("cam0", Duration::from_millis(40), at(450 + 40 * frame));
        }
        assert_eq!(idle.take(at(860)), Duration::ZERO);
        // A stream that stopped sending over a second ago (cam0) no longer counts.
        idle.frame_done("cam1", Duration::from_millis(10), at(2_000));
        idle.frame_done("cam1", Duration::from_millis(10), at(2_100));
        assert_eq!(idle.take(at(2_100)), Duration::from_millis(90));
        assert_eq!(idle.take(at(3_500)), Duration::ZERO);
    }

    #[test]
    fn several_streams_are_idle_together_only_for_what_their_idle_times_share() {
        let start = Instant::now();
        let at = |ms: u64| start + Duration::from_millis(ms);
        // Counting from when both streams have sent their first frame.
        let mut idle = EngineIdle::new(at(50));
        // Two streams, each 40 ms in the engine of every 100: 60 ms idle each, 1.2 s between
        // them in a second, of which at least 0.2 s both were idle.
        for frame in 0..=10 {
            idle.frame_done("a", Duration::from_millis(40), at(100 * frame));
            idle.frame_done("b", Duration::from_millis(40), at(100 * frame + 50));
        }
        assert_eq!(idle.take(at(1_050)), Duration::from_millis(200));
        // Each busy 80 ms of every 100: their idle times need not overlap at all.
        for frame in 11..=20 {
            idle.frame_done("a", Duration::from_millis(80), at(100 * frame));
            idle.frame_done("b", Duration::from_millis(80), at(100 * frame + 50));
        }
        assert_eq!(idle.take(at(2_050)), Duration::ZERO);
    }

    #[test]
    fn a_falling_cpu_reading_restarts_the_count() {
        let mut budget = CpuBudget::new(50.0, 2);
        budget.update(0, 500 * MS, 0);
        // A logging thread ended: the sum fell; nothing is charged.
        assert!(!budget.update(100 * MS, 100 * MS, 0));
        assert!(!budget.update(200 * MS, 110 * MS, 0));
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
