//! The scv-stereo daemon as a library: the services and streams of `scvd serve`, the warm-start
//! policy, the calibrated outputs, Rerun telemetry and the offline commands. The binary
//! (`main.rs`) only parses the command line and dispatches to [`infer`], [`rectify`],
//! [`serve`] and [`demo`]; benchmarks link the same modules (for example [`telemetry`]).
//!
//! Modules, bottom up: `args` (flags shared by the commands), `calibration` (stereo
//! calibration files and rectification maps), `outputs` (depth, points, confidence and the
//! rectified left image as services), `warm` (the warm/cold policy), `stream` (one stream's
//! receiver and worker threads), `service` (the iceoryx2 service variant), `pair` (image pairs
//! from files), [`telemetry`] (Rerun), [`alloc_count`] (the counting
//! allocator the binary installs). docs/architecture.md has the map.

pub mod alloc_count;
mod args;
mod calibration;
pub mod demo;
pub mod infer;
mod outputs;
mod pair;
pub mod rectify;
pub mod serve;
mod service;
mod stream;
pub mod telemetry;
mod warm;
