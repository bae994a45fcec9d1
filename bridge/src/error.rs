//! The bridge's error type.

use scv_client::ipc;
use thiserror::Error;

use crate::rmw;

/// What stops the bridge.
#[derive(Debug, Error)]
pub enum BridgeError {
    /// A ROS name or topic is not valid.
    #[error(transparent)]
    Name(#[from] rmw::NameError),
    /// Zenoh refused something.
    #[error("zenoh could not {what}: {details}")]
    Zenoh {
        /// What was attempted.
        what: String,
        /// Zenoh's error.
        details: String,
    },
    /// The daemon's shared memory could not be read.
    #[error(transparent)]
    Ipc(#[from] ipc::IpcError),
}

/// Maps a Zenoh error of the attempt `what` into [`BridgeError::Zenoh`].
pub(crate) fn zerr(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> BridgeError {
    let what = what.into();
    move |e| BridgeError::Zenoh {
        what,
        details: e.to_string(),
    }
}
