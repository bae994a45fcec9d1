//! The errors of the iceoryx2 plumbing.

/// Failures of the iceoryx2 plumbing. iceoryx2's own error is kept as text
/// in `details` (its error types are not `'static + Send` across variants).
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The domain name cannot be used as an iceoryx2 prefix.
    #[error("domain {domain:?} is invalid: use letters, digits, '_' and '-' only")]
    InvalidDomain {
        /// The rejected domain.
        domain: String,
    },
    /// The domain's management segment belongs to another user (or is not a plain file):
    /// using it would let that user break the domain.
    #[error(
        "domain {domain:?} belongs to another user: its management file {path} is owned by uid {owner_uid} (mode {mode:04o}); the processes of a domain must run as one user (run as uid {owner_uid} or use another --domain; a stray file is removed by its owner or root)"
    )]
    ForeignDomainFile {
        /// The domain.
        domain: String,
        /// The file.
        path: std::path::PathBuf,
        /// Its owner.
        owner_uid: u32,
        /// Its permission bits.
        mode: u32,
    },
    /// The domain's management segment could not be made owner-only.
    #[error("domain {domain:?}: cannot make {path} owner-only: {source}")]
    DomainPermissions {
        /// The domain.
        domain: String,
        /// The file.
        path: std::path::PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// An iceoryx2 node could not be created.
    #[error("cannot create the iceoryx2 node in domain {domain:?}: {details}")]
    Node {
        /// The domain.
        domain: String,
        /// iceoryx2's error.
        details: String,
    },
    /// A service name was rejected.
    #[error("service name {service:?} is invalid: {details}")]
    ServiceName {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// A service does not exist yet (no daemon serves the stream).
    #[error(
        "service {service:?} does not exist: is `scvd serve` running for this stream and domain?"
    )]
    NotServed {
        /// The service name.
        service: String,
    },
    /// A service could not be created or opened.
    #[error("cannot open service {service:?}: {details}")]
    Service {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("cannot create a {port} on {service:?}: {details}")]
    Port {
        /// The port kind.
        port: &'static str,
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// Loaning a sample failed.
    #[error("cannot loan a sample of {elements} elements on {service:?}: {details}")]
    Loan {
        /// The service name.
        service: String,
        /// Elements asked for.
        elements: usize,
        /// iceoryx2's error.
        details: String,
    },
    /// Sending a sample failed.
    #[error("cannot send on {service:?}: {details}")]
    Send {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// Receiving a sample failed.
    #[error("cannot receive on {service:?}: {details}")]
    Receive {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// Notifying or waiting on an event failed.
    #[error("event on {service:?} failed: {details}")]
    Event {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// A frame's geometry does not fit the protocol.
    #[error(
        "frame {width}x{height} with stride {row_stride_bytes} bytes cannot hold {format} pixels"
    )]
    BadFrameSpec {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Stride.
        row_stride_bytes: u32,
        /// Format name.
        format: &'static str,
    },
}
