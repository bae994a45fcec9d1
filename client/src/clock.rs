//! The protocol's clock: `CLOCK_MONOTONIC` nanoseconds, shared by every
//! process of the host (Python: `time.monotonic_ns()`).
#![expect(
    unsafe_code,
    reason = "clock_gettime is a libc call; std::time::Instant does not expose its nanoseconds"
)]

/// Now, in `CLOCK_MONOTONIC` nanoseconds.
pub fn monotonic_nanos() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC is always
    // supported on Linux, so the call cannot fail.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

#[cfg(test)]
mod tests {
    #[test]
    fn monotonic_never_goes_back() {
        let a = super::monotonic_nanos();
        let b = super::monotonic_nanos();
        assert!(a > 0 && b >= a);
    }
}
