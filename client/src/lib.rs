//! scv-client: the scv-stereo wire protocol and the library camera and
//! subscriber processes link.
//!
//! Brief overview:
//! - [`protocol`]: protocol v1 — service names ([`protocol::StreamName`]),
//!   the `#[repr(C)]` headers ([`protocol::FrameHeader`],
//!   [`protocol::DisparityHeader`], [`protocol::StreamStatus`]) and frame
//!   validation ([`protocol::validate_frame`]). `docs/protocol.md` is the
//!   normative text.
//! - [`ipc`]: iceoryx2 domains, the services of a stream with their QoS, a
//!   [`ipc::Camera`] that writes pixels straight into loaned shared memory,
//!   and a [`ipc::StreamSubscriber`] that reads disparity in place.
//! - [`domain`]: who may touch a domain's files (owner-only, checked at every node).
//! - [`mapped`]: where the memory mapped after an address ends (the bound a received
//!   sample's claimed length is checked against).
//! - [`synthetic`]: a deterministic moving stereo scene with exact ground truth.
//! - [`pfm`], [`images`]: file formats for `scv send` and `scv stream`.
//! - [`signals`]: SIGINT/SIGTERM for long-running processes.
//! - [`clock`]: the protocol clock (`CLOCK_MONOTONIC` nanoseconds).
//! - [`wait`]: sleeping on an event with a bounded spin around the predicted
//!   arrival of a periodic stream.

pub mod clock;
pub mod domain;
pub mod images;
pub mod ipc;
pub mod mapped;
pub mod npy;
pub mod pfm;
pub mod protocol;
pub mod session;
pub mod shm;
pub mod signals;
pub mod stats;
pub mod synthetic;
pub mod wait;
