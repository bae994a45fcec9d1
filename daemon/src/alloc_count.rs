//! A counting global allocator (installed by the `scvd` binary): counts heap allocations of at least
//! [`LARGE_ALLOCATION_BYTES`] made inside transport sections (receive,
//! validate, loan, publish) of the daemon's stream threads. The count is
//! published in every `StreamStatus`, so an end-to-end test can show that no
//! frame-sized buffer is allocated per frame.
#![expect(
    unsafe_code,
    reason = "a #[global_allocator] must implement the unsafe GlobalAlloc trait"
)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

use scv_client::protocol::LARGE_ALLOCATION_BYTES;

/// The system allocator plus a counter of large allocations in transport sections. The binary
/// installs it as its `#[global_allocator]`; in a program that does not, nothing is counted.
pub struct CountingAllocator;

static LARGE_IN_TRANSPORT: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static IN_TRANSPORT: Cell<bool> = const { Cell::new(false) };
}

fn note(size: usize) {
    if size >= LARGE_ALLOCATION_BYTES && IN_TRANSPORT.try_with(Cell::get).unwrap_or(false) {
        LARGE_IN_TRANSPORT.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: every call is forwarded unchanged to the system allocator; the
// counter only reads a const-initialised thread-local (no allocation) and
// bumps an atomic.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: same contract as our caller's.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        // SAFETY: same contract as our caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Large allocations counted so far in transport sections.
pub fn large_transport_allocations() -> u64 {
    LARGE_IN_TRANSPORT.load(Ordering::Relaxed)
}

/// Marks the current thread as inside a transport section until dropped.
#[must_use = "the section ends when the guard is dropped"]
pub struct TransportSection {
    previous: bool,
}

/// Starts a transport section on this thread.
pub fn transport_section() -> TransportSection {
    let previous = IN_TRANSPORT.with(|flag| flag.replace(true));
    TransportSection { previous }
}

impl Drop for TransportSection {
    fn drop(&mut self) {
        IN_TRANSPORT.with(|flag| flag.set(self.previous));
    }
}

/// Leaves transport accounting for the engine call inside a section.
pub fn outside_transport<R>(f: impl FnOnce() -> R) -> R {
    let previous = IN_TRANSPORT.with(|flag| flag.replace(false));
    let result = f();
    IN_TRANSPORT.with(|flag| flag.set(previous));
    result
}
