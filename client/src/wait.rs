//! Waiting for the next sample of a periodic stream.
//!
//! A process that sleeps on an event pays the host's wake-up latency on
//! every sample, whatever the sample's size (docs/performance.md has the figures). Cameras and
//! the daemon are
//! periodic, so the next arrival can be predicted: a [`Waiter`] sleeps on the
//! event's file descriptor until shortly before the predicted arrival, then
//! spins on a cheap readiness check for a bounded time, and falls back to
//! sleeping on the event when the sample is late. The spin costs CPU only
//! around predicted arrivals of a stream that has shown a steady period; a
//! stream that stops or turns irregular is waited for by sleeping alone, so
//! an idle process stays idle.
//!
//! [`SpinPolicy::OFF`] makes a [`Waiter`] a plain event sleep.
#![expect(
    unsafe_code,
    reason = "ppoll (a sleep on a file descriptor with a nanosecond timeout) and prctl (timer slack) are libc calls"
)]

use std::cell::Cell;
use std::os::fd::{AsRawFd, BorrowedFd};
use std::time::Duration;

use iceoryx2::prelude::FileDescriptorBased;

use crate::clock::monotonic_nanos;

/// How long a [`Waiter`] may spin for one predicted arrival (default: never).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SpinPolicy {
    /// The most time spun for one arrival; 0 never spins.
    pub max_spin_nanos: u64,
}

impl SpinPolicy {
    /// Never spin: sleep on the event only.
    pub const OFF: Self = Self { max_spin_nanos: 0 };

    /// Spin up to `micros` microseconds per predicted arrival (0: off).
    pub fn from_micros(micros: u64) -> Self {
        Self {
            max_spin_nanos: micros.saturating_mul(1000),
        }
    }

    /// Whether this policy ever spins.
    pub fn spins(self) -> bool {
        self.max_spin_nanos > 0
    }
}

/// Time the sleep before a spin window ends ahead of the window: the
/// timer's own wake-up latency, above the 99th percentile of a sleeping thread's wake-up on the
/// machines measured (docs/performance.md).
const WAKE_LEAD_NANOS: u64 = 100_000;
/// Smallest margin around a predicted arrival.
const MIN_MARGIN_NANOS: u64 = 30_000;
/// Intervals seen before a period is trusted.
const MIN_INTERVALS: u32 = 4;

/// Predicts a periodic stream's next arrival from the previous ones.
///
/// The period is an exponential average of the intervals between arrivals
/// (weight 1/8) and the jitter the average absolute deviation from it
/// (weight 1/4). An interval of more than 1.5 periods (a skipped frame, a
/// pause) does not move the period, three in a row start the estimate over
/// (a slower stream), as does one of less than half a period (a faster
/// stream); a stream whose jitter exceeds a quarter of its period is not
/// predicted.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ArrivalPredictor {
    last_arrival_nanos: u64,
    period_nanos: f64,
    jitter_nanos: f64,
    intervals: u32,
    long_intervals: u32,
}

impl ArrivalPredictor {
    fn seed(&mut self, interval: f64) {
        self.period_nanos = interval;
        self.jitter_nanos = interval / 8.0;
        self.intervals = 1;
        self.long_intervals = 0;
    }

    /// Records an arrival at `arrival_nanos` (protocol clock). Arrivals
    /// older than the newest one seen are ignored.
    pub fn observe(&mut self, arrival_nanos: u64) {
        if arrival_nanos <= self.last_arrival_nanos {
            return;
        }
        if self.last_arrival_nanos != 0 {
            let interval = (arrival_nanos - self.last_arrival_nanos) as f64;
            if self.intervals == 0 || interval < 0.5 * self.period_nanos {
                // The first interval, or a stream that sped up: start over.
                self.seed(interval);
            } else if interval > 1.5 * self.period_nanos {
                // A skipped frame or a pause; several in a row: a slower stream.
                self.long_intervals += 1;
                if self.long_intervals >= 3 {
                    self.seed(interval);
                }
            } else {
                let error = interval - self.period_nanos;
                self.period_nanos += error / 8.0;
                self.jitter_nanos += (error.abs() - self.jitter_nanos) / 4.0;
                self.intervals = self.intervals.saturating_add(1);
                self.long_intervals = 0;
            }
        }
        self.last_arrival_nanos = arrival_nanos;
    }

    /// The estimated period in nanoseconds, once trusted.
    pub fn period_nanos(&self) -> Option<u64> {
        self.is_steady().then_some(self.period_nanos as u64)
    }

    fn is_steady(&self) -> bool {
        self.intervals >= MIN_INTERVALS && self.jitter_nanos <= self.period_nanos / 4.0
    }

    /// The window `(start, end)` (protocol clock) in which to spin for the
    /// next arrival seen from `now_nanos`, or `None` when the stream is not
    /// steady, the policy does not spin, or the window has passed. It opens
    /// a margin (three jitters, at least 30 us) before the predicted arrival
    /// and lasts the policy's budget: senders wake late more often than
    /// early, so most of the budget lies after the prediction.
    pub fn spin_window(&self, now_nanos: u64, policy: SpinPolicy) -> Option<(u64, u64)> {
        if !policy.spins() || !self.is_steady() {
            return None;
        }
        let predicted = self.last_arrival_nanos + self.period_nanos as u64;
        let margin = ((3.0 * self.jitter_nanos) as u64)
            .max(MIN_MARGIN_NANOS)
            .min(policy.max_spin_nanos / 2);
        let start = predicted.saturating_sub(margin);
        let end = start + policy.max_spin_nanos;
        (now_nanos < end).then_some((start, end))
    }
}

/// Why a [`Waiter::wait`] returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wake {
    /// The event's file descriptor became readable.
    Event,
    /// The readiness check succeeded while spinning.
    Spun,
    /// The timeout passed.
    Timeout,
}

/// Counters of a [`Waiter`]'s spinning.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SpinStats {
    /// Waits that planned a spin window but were woken by the sample's event
    /// while sleeping towards it (the sample came early).
    pub early: u64,
    /// Waits that spun.
    pub windows: u64,
    /// Waits whose sample arrived while spinning.
    pub hits: u64,
    /// Total time spent spinning, in nanoseconds.
    pub spun_nanos: u64,
}

/// Sleeps on an event until shortly before a periodic stream's predicted
/// arrival, then spins on a readiness check (see the module docs).
#[derive(Clone, Copy, Debug, Default)]
pub struct Waiter {
    policy: SpinPolicy,
    predictor: ArrivalPredictor,
    stats: SpinStats,
}

impl Waiter {
    /// A waiter with `policy`.
    pub fn new(policy: SpinPolicy) -> Self {
        Self {
            policy,
            ..Self::default()
        }
    }

    /// Changes the spin policy; what was learnt about the stream stays.
    pub fn set_policy(&mut self, policy: SpinPolicy) {
        self.policy = policy;
    }

    /// The spin policy.
    pub fn policy(&self) -> SpinPolicy {
        self.policy
    }

    /// Records a sample's arrival (its sender's send time when the header
    /// carries one, else the time it was received).
    pub fn observe(&mut self, arrival_nanos: u64) {
        self.predictor.observe(arrival_nanos);
    }

    /// The predictor.
    pub fn predictor(&self) -> &ArrivalPredictor {
        &self.predictor
    }

    /// Counters of the spinning so far.
    pub fn stats(&self) -> SpinStats {
        self.stats
    }

    /// Waits until `event_fd` is readable, `ready()` returns true during a
    /// spin window, or `timeout` passes. `spin` false sleeps only (e.g. while
    /// the consumer could not use an early sample anyway). An event that
    /// wakes the sleep before a spin window while `ready()` is false is a
    /// notification already served by spinning: `consume()` takes it and the
    /// sleep goes on. Otherwise the event is not consumed: the caller drains
    /// its listener after an `Event` wake. `ready()` must also report
    /// whatever else the event signals (a stop request).
    pub fn wait(
        &mut self,
        event_fd: BorrowedFd<'_>,
        timeout: Duration,
        spin: bool,
        mut ready: impl FnMut() -> bool,
        mut consume: impl FnMut(),
    ) -> std::io::Result<Wake> {
        let now = monotonic_nanos();
        let deadline = now.saturating_add(u64::try_from(timeout.as_nanos()).unwrap_or(u64::MAX));
        let window = if spin {
            self.predictor.spin_window(now, self.policy())
        } else {
            None
        };
        if let Some((start, end)) = window {
            let sleep_until = start.saturating_sub(WAKE_LEAD_NANOS).min(deadline);
            precise_timer_slack();
            loop {
                let now = monotonic_nanos();
                if now >= sleep_until {
                    break;
                }
                if !poll_readable(event_fd, sleep_until - now)? {
                    continue;
                }
                if ready() {
                    self.stats.early += 1;
                    return Ok(Wake::Event);
                }
                consume();
            }
            let spin_start = monotonic_nanos();
            let spin_end = end.min(deadline);
            self.stats.windows += 1;
            let mut t = spin_start;
            let mut hit = false;
            while t < spin_end {
                if ready() {
                    hit = true;
                    break;
                }
                std::hint::spin_loop();
                t = monotonic_nanos();
            }
            self.stats.spun_nanos += monotonic_nanos().saturating_sub(spin_start);
            // A thread preempted across the window's end may find the sample ready now: take it
            // rather than sleep until the next notification.
            if hit || ready() {
                self.stats.hits += 1;
                return Ok(Wake::Spun);
            }
        }
        let now = monotonic_nanos();
        if now >= deadline {
            return Ok(Wake::Timeout);
        }
        if poll_readable(event_fd, deadline - now)? {
            Ok(Wake::Event)
        } else {
            Ok(Wake::Timeout)
        }
    }
}

thread_local! {
    static PRECISE_SLACK: Cell<bool> = const { Cell::new(false) };
}

/// Sets this thread's timer slack to 1 us (default 50 us), once per thread:
/// the sleep before a spin window must end when asked.
fn precise_timer_slack() {
    PRECISE_SLACK.with(|done| {
        if !done.get() {
            // SAFETY: PR_SET_TIMERSLACK takes an unsigned long and affects
            // only the calling thread; a failure leaves the default slack.
            unsafe {
                libc::prctl(libc::PR_SET_TIMERSLACK, 1000 as libc::c_ulong);
            }
            done.set(true);
        }
    });
}

/// The file descriptor an iceoryx2 port (a listener) sleeps on, borrowed
/// for as long as the port.
pub fn port_fd<P: FileDescriptorBased>(port: &P) -> BorrowedFd<'_> {
    // SAFETY: iceoryx2 keeps a port's descriptor open and unchanged for the
    // port's lifetime, which the returned borrow cannot outlive; the raw
    // value is only wrapped, never closed here.
    unsafe { BorrowedFd::borrow_raw(port.file_descriptor().native_handle()) }
}

/// Sleeps until `fd` is readable (true) or `timeout_nanos` pass (false).
fn poll_readable(fd: BorrowedFd<'_>, timeout_nanos: u64) -> std::io::Result<bool> {
    let mut pfd = libc::pollfd {
        fd: fd.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let timeout = libc::timespec {
        tv_sec: (timeout_nanos / 1_000_000_000).min(i64::MAX as u64) as libc::time_t,
        tv_nsec: (timeout_nanos % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: `pfd` is one valid pollfd and the count says 1; `timeout` is
    // a valid timespec; no signal mask is passed.
    let rc = unsafe { libc::ppoll(&mut pfd, 1, &timeout, std::ptr::null()) };
    if rc >= 0 {
        return Ok(rc > 0 && pfd.revents != 0);
    }
    let err = std::io::Error::last_os_error();
    if err.kind() == std::io::ErrorKind::Interrupted {
        // EINTR (SIGSTOP/SIGCONT, a profiler): not readable; the caller
        // re-checks its state and waits again.
        return Ok(false);
    }
    Err(err)
}

#[cfg(test)]
mod tests {
    use std::os::fd::AsFd;
    use std::os::unix::net::UnixDatagram;

    use super::*;

    fn steady(period: u64, n: u64) -> ArrivalPredictor {
        let mut p = ArrivalPredictor::default();
        for i in 1..=n {
            p.observe(1_000_000_000 + i * period);
        }
        p
    }

    #[test]
    fn a_steady_stream_is_predicted_after_a_few_intervals() {
        let mut p = ArrivalPredictor::default();
        assert_eq!(p.period_nanos(), None);
        for i in 1..=4 {
            p.observe(1_000_000_000 + i * 2_000_000);
        }
        assert_eq!(p.period_nanos(), None, "3 intervals are not trusted yet");
        p.observe(1_000_000_000 + 5 * 2_000_000);
        assert_eq!(p.period_nanos(), Some(2_000_000));
        let last = 1_000_000_000 + 5 * 2_000_000;
        let policy = SpinPolicy::from_micros(500);
        let (start, end) = p.spin_window(last + 1, policy).expect("steady");
        let predicted = last + 2_000_000;
        assert!(
            start < predicted && predicted < end,
            "{start} {predicted} {end}"
        );
        assert_eq!(end - start, 500_000);
        // Past the window: no spin; policy off: no spin.
        assert_eq!(p.spin_window(end, policy), None);
        assert_eq!(p.spin_window(last + 1, SpinPolicy::OFF), None);
    }

    #[test]
    fn an_irregular_stream_is_not_predicted() {
        let mut p = ArrivalPredictor::default();
        let mut t = 1_000_000_000;
        for i in 0..40 {
            t += [500_000, 1_400_000, 800_000, 1_300_000][i % 4];
            p.observe(t);
        }
        assert_eq!(p.period_nanos(), None);
    }

    #[test]
    fn skipped_frames_and_old_arrivals_do_not_move_the_period() {
        let mut p = steady(10_000_000, 10);
        let last = 1_000_000_000 + 10 * 10_000_000;
        p.observe(last + 30_000_000); // two frames skipped
        p.observe(last); // stale
        p.observe(last + 40_000_000);
        assert_eq!(p.period_nanos(), Some(10_000_000));
    }

    #[test]
    fn a_pause_before_a_steady_stream_and_rate_changes_are_followed() {
        let mut p = ArrivalPredictor::default();
        let mut t = 1_000_000_000;
        p.observe(t);
        t += 50_000_000; // a pause, then 2 ms frames
        for _ in 0..6 {
            p.observe(t);
            t += 2_000_000;
        }
        assert_eq!(p.period_nanos(), Some(2_000_000));
        for _ in 0..8 {
            p.observe(t);
            t += 5_000_000; // slower
        }
        assert_eq!(p.period_nanos(), Some(5_000_000));
        for _ in 0..8 {
            p.observe(t);
            t += 1_000_000; // faster
        }
        assert_eq!(p.period_nanos(), Some(1_000_000));
    }

    #[test]
    fn a_spin_is_capped_by_the_policy() {
        let mut p = ArrivalPredictor::default();
        let mut t = 1_000_000_000;
        for i in 0..20 {
            t += 10_000_000 + if i % 2 == 0 { 1_000_000 } else { 0 };
            p.observe(t);
        }
        let (start, end) = p
            .spin_window(t, SpinPolicy::from_micros(200))
            .expect("steady enough");
        assert_eq!(end - start, 200_000);
        // The margin before the prediction is at most half the budget.
        assert!(t + p.period_nanos().expect("steady") - start <= 100_000);
    }

    #[test]
    fn a_wait_without_a_window_sleeps_until_the_timeout() {
        // A socket nobody writes to: the wait times out, never spins.
        let (rx, tx) = UnixDatagram::pair().expect("socket pair");
        let mut waiter = Waiter::new(SpinPolicy::from_micros(200));
        let wake = waiter
            .wait(rx.as_fd(), Duration::from_millis(2), true, || true, || {})
            .expect("poll");
        assert_eq!(wake, Wake::Timeout);
        assert_eq!(waiter.stats(), SpinStats::default());
        // Written: readable at once.
        tx.send(&[1]).expect("send");
        let wake = waiter
            .wait(rx.as_fd(), Duration::from_secs(1), true, || false, || {})
            .expect("poll");
        assert_eq!(wake, Wake::Event);
    }

    /// A waiter that saw 8 arrivals `period_nanos` apart, the last one now;
    /// returns it and now.
    fn steady_waiter(period_nanos: u64) -> (Waiter, u64) {
        let mut waiter = Waiter::new(SpinPolicy::from_micros(2000));
        let now = monotonic_nanos();
        for i in (0..8).rev() {
            waiter.observe(now - i * period_nanos);
        }
        (waiter, now)
    }

    #[test]
    fn a_steady_stream_spins_and_hits() {
        let (rx, _tx) = UnixDatagram::pair().expect("socket pair");
        // The next arrival is predicted in 1 ms.
        let (mut waiter, now) = steady_waiter(1_000_000);
        let ready_at = now + 1_000_000;
        let wake = waiter
            .wait(
                rx.as_fd(),
                Duration::from_secs(1),
                true,
                || monotonic_nanos() >= ready_at,
                || {},
            )
            .expect("poll");
        assert_eq!(wake, Wake::Spun);
        let stats = waiter.stats();
        assert_eq!((stats.early, stats.windows, stats.hits), (0, 1, 1));
        // The spin ends at the window's end, far before the 1 s timeout (wall time: preemption
        // on a loaded host may lengthen it, so only the order of magnitude is checked).
        assert!(stats.spun_nanos < 500_000_000, "{stats:?}");
    }

    #[test]
    fn a_served_notification_is_consumed_and_the_sleep_goes_on() {
        let (rx, tx) = UnixDatagram::pair().expect("socket pair");
        rx.set_nonblocking(true).expect("nonblocking");
        let (mut waiter, now) = steady_waiter(3_000_000);
        // The notification of the sample already taken by spinning.
        tx.send(&[1]).expect("send");
        let ready_at = now + 3_000_000;
        let mut consumed = 0;
        let wake = waiter
            .wait(
                rx.as_fd(),
                Duration::from_secs(1),
                true,
                || monotonic_nanos() >= ready_at,
                || {
                    let mut buf = [0u8; 8];
                    while rx.recv(&mut buf).is_ok() {
                        consumed += 1;
                    }
                },
            )
            .expect("poll");
        assert_eq!(wake, Wake::Spun);
        assert_eq!(consumed, 1);
        assert_eq!(waiter.stats().early, 0);
    }
}
