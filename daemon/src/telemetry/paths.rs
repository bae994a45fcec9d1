//! Rerun entity paths: the process-wide ones under `/telemetry`, and per stream those under its
//! root `/<stream>` (the stream's name made entity-path-safe by [`stream_root`]). The logger, the
//! blueprint and the tests name every path through this module; docs/rerun.md's table lists
//! them.

use std::sync::Arc;

/// The daemon's own log (start-up, CPU limit, backlog) when no stream is named.
pub const TELEMETRY_LOG: &str = "/telemetry/log";
/// Frames the logger dropped (total), a time series.
pub const DROPPED_FRAMES: &str = "/telemetry/dropped_frames";
/// Frames logged with only their disparity over the CPU limit (total), a time series.
pub const THINNED_FRAMES: &str = "/telemetry/thinned_frames";
/// Everything under `/telemetry`, for the log view.
pub const TELEMETRY_ALL: &str = "/telemetry/**";

/// The entity root of stream `stream`: `/` and its name with every character outside
/// `[A-Za-z0-9_-]` replaced by `_` (`/stream` for an empty name).
pub fn stream_root(stream: &str) -> String {
    let name: String = stream
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if name.is_empty() {
        "/stream".to_owned()
    } else {
        format!("/{name}")
    }
}

macro_rules! stream_paths {
    ($($(#[$doc:meta])* $field:ident = $relative:literal;)*) => {
        /// The entity paths of one stream, made once when the stream is first seen.
        #[derive(Debug, Clone, PartialEq, Eq)]
        pub struct StreamPaths {
            /// `/<stream>`.
            pub root: String,
            $($(#[$doc])* pub $field: String,)*
            /// `timings/<stage>` per stage of `StageTimings::named`, in its order.
            pub timings: Vec<String>,
        }

        impl StreamPaths {
            /// The paths under `root` (from [`stream_root`]).
            pub fn new(root: String) -> Arc<Self> {
                let timings = super::record::StageTimings::default()
                    .named()
                    .iter()
                    .map(|(name, _)| format!("{root}/{TIMINGS}/{name}"))
                    .collect();
                Arc::new(Self {
                    $($field: format!("{root}/{}", $relative),)*
                    timings,
                    root,
                })
            }
        }

        /// Every per-stream path but the timings, relative to the stream's root.
        #[cfg(test)]
        pub const STREAM_PATHS: &[&str] = &[$($relative),*];
    };
}

/// The stream's timing series, one per stage, under `/<stream>/timings/`.
pub const TIMINGS: &str = "timings";

stream_paths! {
    /// The stream's text log (cold starts, encoding failures).
    log = "log";
    /// The left input image (JPEG or raw).
    input_left = "input/left";
    /// The right input image.
    input_right = "input/right";
    /// The disparity, a depth image in 1/256 px.
    disparity = "output/disparity";
    /// `|d - gt|` where ground truth exists.
    error = "output/error";
    /// The confidence of the answer (quarter grid).
    confidence = "output/confidence";
    /// The 3D scene (view coordinates RDF).
    scene = "scene";
    /// The rectified left camera's pinhole.
    camera = "scene/camera";
    /// Depth in millimetres, back-projected by the viewer through `camera`.
    depth = "scene/camera/depth";
    /// The coloured point cloud.
    points = "scene/points";
    /// The sparse cost volume's costs `[k, h, w]`.
    topk_cost = "net/topk_cost";
    /// Its disparities (1/4 px).
    topk_disparity = "net/topk_disparity";
    /// The displacement encoder's output of one iteration.
    encoded_cost = "net/encoded_cost";
    /// Which iteration `encoded_cost` is of.
    encoded_cost_iteration = "net/encoded_cost_iteration";
    /// The disparity after each iteration (1/4 px).
    iteration_disparity = "net/iteration_disparity";
    /// Mean |ΔD| per iteration, a bar chart.
    residuals = "net/residuals";
    /// The last iteration's mean |ΔD|.
    final_residual = "net/final_residual";
    /// Iterations run.
    iterations = "state/iterations";
    /// Warm (1) or cold (0) start.
    warm = "state/warm";
    /// End-point error against ground truth (px).
    epe = "metrics/epe_px";
    /// Pixels with an error above 2 px (%).
    bad2 = "metrics/bad2_percent";
    /// Everything under `state/`, for the time-series view.
    state_all = "state/**";
    /// Everything under `metrics/`.
    metrics_all = "metrics/**";
    /// The timing series' parent.
    timings_root = "timings";
}
