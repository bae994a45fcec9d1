//! How the logging threads stay out of the engine's way: their scheduling priority, yielding
//! the core between small pieces of work, and the allocator settings that let them reuse the
//! memory of each frame's buffers.

/// Nice value of the logging thread and the Rerun threads it starts, where
/// `SCHED_IDLE` is refused (see [`lower_thread_priority`]).
const LOGGER_NICE: i32 = 19;

/// Values a map loop handles between two [`pause`]s (a few tens of microseconds).
pub(super) const PAUSE_EVERY_VALUES: usize = 1 << 15;

/// Offers the core to any other runnable thread (an inference thread woken for its next
/// parallel pass) between pieces of logging work of at most about 0.1 ms.
///
/// At nice 19 (the fallback of [`lower_thread_priority`]) a running thread keeps its core for
/// the rest of its time slice (milliseconds) even when a thread of higher priority wakes up; the
/// engine's fork-join passes are shorter than that, so an inference thread waiting for the
/// logger's core stalls the whole pass.
pub(super) fn pause() {
    std::thread::yield_now();
}

/// Allocations at least this large are mapped fresh from the kernel, and freed ones returned
/// to it (glibc `M_MMAP_THRESHOLD`; its default starts at 128 KiB).
const MMAP_THRESHOLD_BYTES: i32 = 64 << 20;
/// Free memory at the top of the heap that glibc keeps instead of returning (`M_TRIM_THRESHOLD`).
const TRIM_THRESHOLD_BYTES: i32 = 256 << 20;
/// Malloc arenas (`M_ARENA_MAX`; glibc's default is eight per core).
const ARENA_MAX: i32 = 2;

/// Lets glibc reuse the memory of the buffers each logged frame allocates and frees instead of
/// mapping fresh, zeroed pages for every one.
///
/// Rerun takes ownership of each map and image buffer and copies it into its own messages once
/// or twice more; with glibc's defaults each of these large buffers is a fresh mapping, so every
/// frame pays page faults and page zeroing for several megabytes. Large buffers are served from
/// the heap and kept when freed, with few arenas (the buffers are freed on other threads than
/// the one that allocated them). Process-wide; set only when telemetry starts.
/// Elsewhere than glibc, nothing is changed.
pub(super) fn reuse_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[expect(unsafe_code, reason = "mallopt has no safe wrapper")]
    // SAFETY: mallopt takes two integers and only changes allocator parameters; glibc
    // serialises it with allocation, so calling it while other threads allocate is allowed.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES);
        libc::mallopt(libc::M_ARENA_MAX, ARENA_MAX);
    }
}

/// Lowers the calling thread's scheduling priority so that inference threads
/// get the CPU first (threads it starts inherit it); failure only costs
/// priority, so it is ignored.
///
/// Linux `SCHED_IDLE`: the thread gets a core when normal threads leave it
/// idle (and a sliver of time otherwise), and a waking inference thread
/// preempts it at once. Nice 19 is set first, for kernels that refuse
/// `SCHED_IDLE`.
pub(super) fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    #[expect(
        unsafe_code,
        reason = "setpriority and sched_setscheduler have no safe wrapper in std"
    )]
    // SAFETY: gettid and setpriority take plain integers and touch no memory of ours; on
    // Linux PRIO_PROCESS with a thread id changes only that thread's nice value.
    // sched_setscheduler(0, ..) changes only the calling thread's policy and reads the
    // local `param`, which lives across the call.
    unsafe {
        let tid = libc::gettid();
        #[expect(clippy::cast_sign_loss, reason = "thread ids are positive")]
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, LOGGER_NICE);
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_IDLE, &param);
    }
}
