//! Termination signals for long-running processes (`scvd serve`, `scvd demo`, `scv-zenoh`),
//! from the first instruction of their `main` on.
#![expect(
    unsafe_code,
    reason = "restoring SIGCONT's default disposition needs sigaction"
)]

/// Installs iceoryx2's signal handler now, so that a SIGINT/SIGTERM during start-up is latched
/// and the process stops cleanly once it is up, and gives SIGCONT its default disposition back.
///
/// iceoryx2 0.10 records only the last signal it caught, and it catches SIGCONT too: a SIGTERM
/// followed by a SIGCONT, as `systemctl stop` and GNU `timeout` send them, would be forgotten
/// and the process would run on. SIGCONT needs no handler: the kernel continues a stopped
/// process whatever its disposition.
pub fn install() {
    let _ = iceoryx2_bb_posix::signal::SignalHandler::last_signal();
    // SAFETY: `signal` with `SIG_DFL` installs no code of ours; it only changes the disposition
    // of SIGCONT, which no other part of this process relies on (iceoryx2 only records it).
    unsafe {
        libc::signal(libc::SIGCONT, libc::SIG_DFL);
    }
}

/// Whether SIGINT or SIGTERM arrived since [`install`].
pub fn termination_requested() -> bool {
    iceoryx2_bb_posix::signal::SignalHandler::termination_requested()
}
