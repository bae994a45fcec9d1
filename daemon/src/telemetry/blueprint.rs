//! The viewer layout: one 3x3 grid per stream (a tab per stream when there
//! are several) showing the inputs, the disparity, the derived maps, the 3D
//! view, the cost volume, timings, residuals and the log at once.

use rerun::blueprint::{
    BarChartView, Blueprint, ContainerLike, Grid, Spatial2DView, Spatial3DView, Tabs, TensorView,
    TextLogView, TimePanel, TimeSeriesView,
};

/// The layout for streams rooted at `roots` (e.g. `["/left_cam"]`).
pub(super) fn layout(roots: &[String]) -> Blueprint {
    let root: ContainerLike = match roots {
        [only] => stream_grid(only).into(),
        many => Tabs::new(many.iter().map(|r| ContainerLike::from(stream_grid(r)))).into(),
    };
    Blueprint::new(root)
        .with_auto_views(false)
        .with_time_panel(TimePanel::new().with_timeline("frame"))
}

fn stream_grid(root: &str) -> Grid {
    let name = root.trim_start_matches('/');
    let view2d = |title: &str, path: &str| {
        ContainerLike::from(Spatial2DView::new(title).with_origin(format!("{root}/{path}")))
    };
    let tensor = |title: &str, path: &str| {
        ContainerLike::from(TensorView::new(title).with_origin(format!("{root}/net/{path}")))
    };
    let maps = Tabs::new([
        view2d("confidence (top-1 probability)", "output/confidence"),
        view2d("error |d - gt| (px)", "output/error"),
        view2d("depth", "scene/camera"),
    ]);
    let cost_volume = Tabs::new([
        tensor("top-K disparity (1/4 px)", "topk_disparity"),
        tensor("top-K cost", "topk_cost"),
        tensor("encoded cost", "encoded_cost"),
        tensor("disparity per iteration (1/4 px)", "iteration_disparity"),
    ]);
    let iterations = Tabs::new([
        ContainerLike::from(
            BarChartView::new("residual per iteration")
                .with_origin(format!("{root}/net/residuals")),
        ),
        ContainerLike::from(
            TimeSeriesView::new("state and error")
                .with_origin(root)
                .with_contents([
                    format!("{root}/state/**"),
                    format!("{root}/metrics/**"),
                    format!("{root}/net/final_residual"),
                ]),
        ),
    ]);
    Grid::new([
        view2d("left", "input/left"),
        view2d("right", "input/right"),
        view2d("disparity (px)", "output/disparity"),
        maps.into(),
        Spatial3DView::new("3D")
            .with_origin(format!("{root}/scene"))
            .into(),
        cost_volume.into(),
        TimeSeriesView::new("timings (ms)")
            .with_origin(format!("{root}/timings"))
            .into(),
        iterations.into(),
        TextLogView::new("log")
            .with_origin("/")
            .with_contents([format!("{root}/log"), "/telemetry/**".to_owned()])
            .into(),
    ])
    .with_name(name)
    .with_grid_columns(3)
}
