//! The viewer layout: one 3x3 grid per stream (a tab per stream when there
//! are several) showing the inputs, the disparity, the derived maps, the 3D
//! view, the cost volume, timings, residuals and the log at once.

use std::sync::Arc;

use rerun::blueprint::{
    BarChartView, Blueprint, ContainerLike, Grid, Spatial2DView, Spatial3DView, Tabs, TensorView,
    TextLogView, TimePanel, TimeSeriesView,
};

use super::paths::{StreamPaths, TELEMETRY_ALL};

/// The layout for the streams at `streams`.
pub(super) fn layout(streams: &[Arc<StreamPaths>]) -> Blueprint {
    let root: ContainerLike = match streams {
        [only] => stream_grid(only).into(),
        many => Tabs::new(many.iter().map(|p| ContainerLike::from(stream_grid(p)))).into(),
    };
    Blueprint::new(root)
        .with_auto_views(false)
        .with_time_panel(TimePanel::new().with_timeline("frame"))
}

fn stream_grid(paths: &StreamPaths) -> Grid {
    let root = paths.root.as_str();
    let name = root.trim_start_matches('/');
    let view2d = |title: &str, path: &str| {
        ContainerLike::from(Spatial2DView::new(title).with_origin(path.to_owned()))
    };
    let tensor = |title: &str, path: &str| {
        ContainerLike::from(TensorView::new(title).with_origin(path.to_owned()))
    };
    let maps = Tabs::new([
        view2d("confidence (top-1 probability)", &paths.confidence),
        view2d("error |d - gt| (px)", &paths.error),
        view2d("depth", &paths.camera),
    ]);
    let cost_volume = Tabs::new([
        tensor("top-K disparity (1/4 px)", &paths.topk_disparity),
        tensor("top-K cost", &paths.topk_cost),
        tensor("encoded cost", &paths.encoded_cost),
        tensor(
            "disparity per iteration (1/4 px)",
            &paths.iteration_disparity,
        ),
    ]);
    let iterations = Tabs::new([
        ContainerLike::from(
            BarChartView::new("residual per iteration").with_origin(paths.residuals.clone()),
        ),
        ContainerLike::from(
            TimeSeriesView::new("state and error")
                .with_origin(root)
                .with_contents([
                    paths.state_all.clone(),
                    paths.metrics_all.clone(),
                    paths.final_residual.clone(),
                ]),
        ),
    ]);
    Grid::new([
        view2d("left", &paths.input_left),
        view2d("right", &paths.input_right),
        view2d("disparity (px)", &paths.disparity),
        maps.into(),
        Spatial3DView::new("3D")
            .with_origin(paths.scene.clone())
            .into(),
        cost_volume.into(),
        TimeSeriesView::new("timings (ms)")
            .with_origin(paths.timings_root.clone())
            .into(),
        iterations.into(),
        TextLogView::new("log")
            .with_origin("/")
            .with_contents([paths.log.clone(), TELEMETRY_ALL.to_owned()])
            .into(),
    ])
    .with_name(name)
    .with_grid_columns(3)
}
