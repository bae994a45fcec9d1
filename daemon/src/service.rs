//! The iceoryx2 service variant of the daemon's ports.

use iceoryx2::prelude::ipc_threadsafe;

/// The iceoryx2 service variant of the daemon: ports and samples cross threads (receiver ->
/// worker).
pub type Ipc = ipc_threadsafe::Service;
