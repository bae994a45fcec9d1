use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use scv_kernels::{Capture, ImageRef, PixelFormat};

use super::record::StageTimings;
use super::*;

/// The tests' settings: `mode`, a calibration, and no CPU limit (tests count every frame's rows;
/// the limit has tests of its own).
fn args(mode: RerunMode) -> RerunArgs {
    RerunArgs {
        rerun: mode,
        rerun_cpu_limit: CpuLimit(None),
        rerun_calibration: Some(Calibration {
            focal_length_px: 100.0,
            principal_point_px: [16.0, 8.0],
            baseline_meters: 0.1,
            disparity_offset_px: 0.0,
        }),
        ..RerunArgs::default()
    }
}

/// A path `name` in this test process's temporary directory; the file (and the directory,
/// once no test has a file in it) is removed when the guard is dropped, so that test runs
/// leave nothing behind.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        std::fs::remove_file(&self.0).ok();
        if let Some(dir) = self.0.parent() {
            std::fs::remove_dir(dir).ok();
        }
    }
}

fn temp_path(name: &str) -> TempFile {
    let dir = std::env::temp_dir().join(format!("scv-telemetry-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    TempFile(dir.join(name))
}

/// Fills a record as the inference side would, for a 32x16 frame.
fn fill(record: &mut FrameRecord, sequence: u64, internals: bool) {
    let (w, h) = (32, 16);
    let (qw, qh, k, iters) = (8, 4, 8, 3);
    record.set_stream("cam0");
    record.sequence = sequence;
    record.capture_time_nanos = 5_000_000_000 + 33_000_000 * sequence;
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    record
        .left
        .set(&rgb, w, h, w * 3, PixelFormat::Rgb8)
        .unwrap();
    record
        .right
        .set(&rgb, w, h, w * 3, PixelFormat::Bgr8)
        .unwrap();
    let disparity: Vec<f32> = (0..w * h).map(|i| 1.0 + (i % w) as f32 * 0.5).collect();
    record.disparity.set(1, h, w, &disparity).unwrap();
    let gt: Vec<f32> = disparity.iter().map(|d| d + 0.25).collect();
    record.ground_truth.set(1, h, w, &gt).unwrap();
    record.max_disparity_px = 64.0;
    if internals {
        let costs: Vec<f32> = (0..k * qh * qw)
            .map(|i| -((i / (qh * qw)) as f32))
            .collect();
        let disp: Vec<f32> = (0..k * qh * qw).map(|i| (i % 16) as f32).collect();
        record.internals.topk_cost.set(k, qh, qw, &costs).unwrap();
        record
            .internals
            .topk_disparity
            .set(k, qh, qw, &disp)
            .unwrap();
        record
            .internals
            .encoded_cost
            .set(45, qh, qw, &vec![0.5; 45 * qh * qw])
            .unwrap();
        record.internals.encoded_cost_levels = 5;
        record.internals.encoded_cost_iteration = 1;
        record
            .internals
            .iteration_disparity
            .set(iters, qh, qw, &vec![2.0; iters * qh * qw])
            .unwrap();
    }
    record.set_residuals(&[1.0, 0.5, 0.25]);
    record.timings = StageTimings {
        encoder: Some(Duration::from_millis(3)),
        cost_volume: Some(Duration::from_millis(2)),
        iterations: Some(Duration::from_millis(5)),
        upsampling: Some(Duration::from_millis(1)),
        refinement: Some(Duration::from_millis(1)),
        transport: None,
        total: Some(Duration::from_millis(11)),
    };
    record.warm = sequence > 0;
    record.reset_reason = (sequence == 0).then_some("first frame");
}

/// The chunks of the recording store (not the blueprint) in an .rrd file, as written (read
/// without compaction).
fn recording_chunks(path: &Path) -> Vec<std::sync::Arc<rerun::log::Chunk>> {
    let mut file = std::fs::File::open(path).unwrap();
    let config = rerun::ChunkStoreConfig::COMPACTION_DISABLED;
    let stores = rerun::ChunkStore::from_rrd_reader(&config, &mut file).unwrap();
    stores
        .iter()
        .filter(|(id, _)| id.kind() == rerun::StoreKind::Recording)
        .flat_map(|(_, store)| store.iter_physical_chunks().cloned().collect::<Vec<_>>())
        .collect()
}

/// Rows holding each component (e.g. `DepthImage:buffer`), per entity path, over non-static
/// chunks; an entity seen only in static chunks has no components.
type ComponentRows = BTreeMap<String, BTreeMap<String, usize>>;

/// Adds `chunk`'s rows to `counts`.
fn count_component_rows(counts: &mut ComponentRows, chunk: &rerun::log::Chunk) {
    let entity = counts.entry(chunk.entity_path().to_string()).or_default();
    if chunk.is_static() {
        return;
    }
    for column in chunk.components().values() {
        use rerun::external::arrow::array::Array as _;
        let list = &column.list_array;
        let valid = list.len() - list.null_count();
        *entity
            .entry(column.descriptor.component.to_string())
            .or_insert(0) += valid;
    }
}

/// Rows per entity: those of its most often written component (an image's buffer and its
/// small components travel in different chunks, at the same frames). Panics when an image's
/// buffer and format were not written equally often: a frame would lack one of them.
fn entity_rows(counts: &ComponentRows) -> BTreeMap<String, usize> {
    counts
        .iter()
        .map(|(entity, components)| {
            let buffers = components.iter().find(|(c, _)| c.ends_with(":buffer"));
            let formats = components.iter().find(|(c, _)| c.ends_with(":format"));
            if let (Some((_, b)), Some((_, f))) = (buffers, formats) {
                assert_eq!(b, f, "{entity}: {b} buffers but {f} formats");
            }
            (
                entity.clone(),
                components.values().copied().max().unwrap_or(0),
            )
        })
        .collect()
}

/// Rows per entity path ([`entity_rows`]) and the timelines seen, of the
/// recording store in an .rrd file.
fn read_rrd(path: &Path) -> (BTreeMap<String, usize>, Vec<String>) {
    let mut counts = ComponentRows::new();
    let mut timelines = std::collections::BTreeSet::new();
    for chunk in recording_chunks(path) {
        count_component_rows(&mut counts, &chunk);
        if !chunk.is_static() {
            timelines.extend(chunk.timelines().keys().map(|t| t.as_str().to_owned()));
        }
    }
    (entity_rows(&counts), timelines.into_iter().collect())
}

#[test]
fn modes_parse() {
    assert_eq!("off".parse(), Ok(RerunMode::Off));
    assert_eq!("spawn".parse(), Ok(RerunMode::Spawn));
    assert_eq!(
        "connect".parse(),
        Ok(RerunMode::Connect(DEFAULT_CONNECT_URL.to_owned()))
    );
    assert_eq!(
        "connect=10.0.0.2:9000".parse(),
        Ok(RerunMode::Connect(
            "rerun+http://10.0.0.2:9000/proxy".to_owned()
        ))
    );
    assert_eq!(
        "connect=rerun+http://h:1/proxy".parse(),
        Ok(RerunMode::Connect("rerun+http://h:1/proxy".to_owned()))
    );
    assert_eq!(
        "serve".parse(),
        Ok(RerunMode::Serve {
            bind_ip: "127.0.0.1".to_owned(),
            port: DEFAULT_PORT
        })
    );
    assert_eq!(
        "serve=9000".parse(),
        Ok(RerunMode::Serve {
            bind_ip: "127.0.0.1".to_owned(),
            port: 9000
        })
    );
    assert_eq!(
        "serve=0.0.0.0:9001".parse(),
        Ok(RerunMode::Serve {
            bind_ip: "0.0.0.0".to_owned(),
            port: 9001
        })
    );
    assert_eq!(
        "save=/tmp/a=b.rrd".parse(),
        Ok(RerunMode::Save("/tmp/a=b.rrd".into()))
    );
    assert_eq!(
        "save".parse::<RerunMode>(),
        Err(RerunModeError::MissingFile)
    );
    assert!(matches!(
        "serve=x".parse::<RerunMode>(),
        Err(RerunModeError::InvalidPort(_))
    ));
    assert!(matches!(
        "spawn=1".parse::<RerunMode>(),
        Err(RerunModeError::UnexpectedValue { .. })
    ));
    assert!(matches!(
        "bogus".parse::<RerunMode>(),
        Err(RerunModeError::Unknown(_))
    ));
    for mode in [
        "off",
        "spawn",
        "connect=rerun+http://h:1/proxy",
        "serve=1.2.3.4:5",
        "save=x.rrd",
    ] {
        let parsed: RerunMode = mode.parse().unwrap();
        assert_eq!(parsed.to_string(), mode);
    }
}

#[test]
fn clap_flags_parse() {
    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        rerun: RerunArgs,
    }
    use clap::Parser as _;
    let cli = Cli::try_parse_from([
        "scvd",
        "--rerun",
        "save=out.rrd",
        "--rerun-internals-every",
        "5",
        "--rerun-calibration",
        "700,620.5,187,0.54",
        "--rerun-depth-stride",
        "1",
        "--rerun-flush-ms",
        "50",
        "--rerun-file-compression",
        "lz4",
        "--rerun-file-footer",
        "false",
    ])
    .unwrap();
    assert!(!cli.rerun.rerun_file_footer);
    assert_eq!(cli.rerun.rerun_flush_ms, Some(50));
    assert_eq!(cli.rerun.rerun_compression, Compression::Lz4);
    assert_eq!(cli.rerun.rerun, RerunMode::Save("out.rrd".into()));
    assert_eq!(cli.rerun.rerun_internals_every, 5);
    assert_eq!(cli.rerun.rerun_images_every, 1);
    assert_eq!(cli.rerun.rerun_depth_stride, 1);
    assert_eq!(
        cli.rerun.rerun_calibration,
        Some(Calibration {
            focal_length_px: 700.0,
            principal_point_px: [620.5, 187.0],
            baseline_meters: 0.54,
            disparity_offset_px: 0.0,
        })
    );
    let defaults = Cli::try_parse_from(["scvd"]).unwrap();
    assert_eq!(defaults.rerun.rerun, RerunMode::Off);
    assert_eq!(defaults.rerun.rerun_internals_every, 10);
    assert_eq!(defaults.rerun.rerun_depth_stride, 2);
    assert_eq!(defaults.rerun.rerun_encoded_cost_iteration, 1);
    assert_eq!(
        RerunArgs::default().rerun_encoded_cost_iteration,
        defaults.rerun.rerun_encoded_cost_iteration
    );
    for (value, iteration) in [("3", 3), ("last", usize::MAX), ("LAST", usize::MAX)] {
        let cli = Cli::try_parse_from(["scvd", "--rerun-encoded-cost-iteration", value]).unwrap();
        assert_eq!(cli.rerun.rerun_encoded_cost_iteration, iteration, "{value}");
    }
    for bad in ["0", "-1", "first"] {
        let flag = format!("--rerun-encoded-cost-iteration={bad}");
        let err = Cli::try_parse_from(["scvd", flag.as_str()])
            .expect_err(bad)
            .to_string();
        assert!(err.contains("must be a number from 1"), "{bad}: {err}");
    }
    assert!(Cli::try_parse_from(["scvd", "--rerun-depth-stride", "0"]).is_err());
    assert!(Cli::try_parse_from(["scvd", "--rerun", "save"]).is_err());
    assert!(Cli::try_parse_from(["scvd", "--rerun-images-every", "0"]).is_err());
    assert!(Cli::try_parse_from(["scvd", "--rerun-calibration", "1,2,3"]).is_err());
    assert!(Cli::try_parse_from(["scvd", "--rerun-flush-ms", "0"]).is_err());
    assert_eq!(defaults.rerun.rerun_flush_ms, None);
    assert_eq!(defaults.rerun.rerun_compression, Compression::Off);
    assert!(defaults.rerun.rerun_file_footer);
    assert_eq!(
        RerunArgs::default().rerun_file_footer,
        defaults.rerun.rerun_file_footer
    );
    // The CPU limit: a percentage of all cores, or none.
    assert_eq!(
        defaults.rerun.rerun_cpu_limit,
        CpuLimit(Some(DEFAULT_CPU_LIMIT_PERCENT))
    );
    assert_eq!(
        RerunArgs::default().rerun_cpu_limit,
        defaults.rerun.rerun_cpu_limit
    );
    let limit = |value: &str| {
        Cli::try_parse_from(["scvd", "--rerun-cpu-limit", value])
            .map(|cli| cli.rerun.rerun_cpu_limit)
    };
    assert_eq!(limit("none").unwrap(), CpuLimit(None));
    assert_eq!(limit("2.5").unwrap(), CpuLimit(Some(2.5)));
    assert_eq!(limit("10%").unwrap(), CpuLimit(Some(10.0)));
    for bad in ["0", "150", "lots", ""] {
        let err = limit(bad).unwrap_err().to_string();
        assert!(err.contains("percentage of all cores"), "{bad:?}: {err}");
    }
    assert_eq!(CpuLimit(None).to_string(), "none");
}

#[test]
fn off_builds_nothing() {
    assert!(
        Telemetry::start(&RerunArgs::default(), "scvd test")
            .unwrap()
            .is_none()
    );
}

#[test]
fn cadence() {
    let file = temp_path("cadence.rrd");
    let path = file.0.clone();
    let telemetry = Telemetry::start(
        &RerunArgs {
            rerun_internals_every: 4,
            rerun_images_every: 2,
            ..args(RerunMode::Save(path))
        },
        "scvd test",
    )
    .unwrap()
    .unwrap();
    let internals: Vec<u64> = (0..10).filter(|&s| telemetry.wants_internals(s)).collect();
    let images: Vec<u64> = (0..6).filter(|&s| telemetry.wants_images(s)).collect();
    assert_eq!(internals, [0, 4, 8]);
    assert_eq!(images, [0, 2, 4]);
    telemetry.shutdown(Duration::from_secs(10));
}

#[test]
fn save_writes_entities_and_timelines() {
    save_writes_entities_and_timelines_with(Compression::Off, true);
}

#[test]
fn save_with_lz4_writes_the_same_entities() {
    save_writes_entities_and_timelines_with(Compression::Lz4, true);
}

#[test]
fn save_without_a_footer_leaves_the_chunk_manifest_out() {
    save_writes_entities_and_timelines_with(Compression::Off, false);
    save_writes_entities_and_timelines_with(Compression::Lz4, false);
}

/// The recording's manifest in the footer of the `.rrd` file at `path`, if it has a footer.
fn recording_manifest(path: &Path) -> Option<rerun::external::re_log_encoding::RawRrdManifest> {
    let file = std::fs::File::open(path).unwrap();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let footer = runtime
        .block_on(rerun::external::re_log_encoding::read_rrd_footer(&file))
        .unwrap()?;
    footer
        .manifests
        .into_iter()
        .find(|(id, _)| id.kind() == rerun::StoreKind::Recording)
        .map(|(_, manifest)| manifest)
}

/// Frames logged by the recording tests: internals on frames 0 and 10.
const FRAMES: u64 = 12;

/// Submits [`FRAMES`] frames and a warning, retrying until each is queued.
fn log_every_frame(telemetry: &Telemetry) {
    let frames = FRAMES;
    for sequence in 0..frames {
        // Retry until queued: this test wants every frame in the file.
        loop {
            if let Some(mut record) = telemetry.record() {
                fill(&mut record, sequence, telemetry.wants_internals(sequence));
                if telemetry.submit(record) {
                    break;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    while !telemetry.log_text(Some("cam0"), "WARN", "a warning") {
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn save_writes_entities_and_timelines_with(compression: Compression, footer: bool) {
    let file = temp_path(&format!("save-{compression:?}-{footer}.rrd"));
    let path = file.0.clone();
    let telemetry = Telemetry::start(
        &RerunArgs {
            rerun_compression: compression,
            rerun_file_footer: footer,
            ..args(RerunMode::Save(path.clone()))
        },
        "scvd test",
    )
    .unwrap()
    .unwrap();
    log_every_frame(&telemetry);
    let stats = telemetry.shutdown(Duration::from_secs(30));
    assert_eq!(stats.submitted, FRAMES);
    assert_eq!(stats.logged, FRAMES);
    assert_eq!(stats.log_errors, 0);

    let (rows, timelines) = read_rrd(&path);
    // Once per logged frame, and once more at shutdown.
    check_recording(&rows, &timelines, FRAMES + 1);
    check_frame_times(&path);
    let manifest = recording_manifest(&path);
    assert_eq!(
        manifest.is_some(),
        footer,
        "{compression:?}: footer asked for: {footer}"
    );
}

/// Rows of each non-static chunk of `entity` in the recording at `path`, as written.
fn chunk_rows_of(path: &Path, entity: &str) -> Vec<usize> {
    recording_chunks(path)
        .iter()
        .filter(|chunk| !chunk.is_static() && chunk.entity_path().to_string() == entity)
        .map(|chunk| chunk.num_rows())
        .collect()
}

#[test]
fn every_entity_is_sent_on_each_batch_while_large_images_fill_the_batcher() {
    // 1024x1024 raw grey images (1 MiB each; the maps and JPEGs have batches of their own):
    // every sixteen reach the batcher's byte limit (`BATCH_MAX_BYTES`), which makes Rerun skip
    // its next timed flush; at one frame per 10 ms that happens before every 250 ms tick, so
    // only the logger's own flushes send the scalar series on. The 512x512 disparity (0.5 MiB
    // as u16) fills a map batch every 32 frames, sent at once.
    let file = temp_path("large-images.rrd");
    let path = file.0.clone();
    let telemetry = Telemetry::start(
        &RerunArgs {
            rerun_flush_ms: Some(250),
            rerun_image_codec: ImageCodec::Raw,
            ..args(RerunMode::Save(path.clone()))
        },
        "scvd test",
    )
    .unwrap()
    .unwrap();
    let (w, h) = (1024, 1024);
    let (dw, dh) = (512, 512);
    let limit = usize::try_from(BATCH_MAX_BYTES).unwrap();
    assert!(16 * w * h >= limit && 32 * dw * dh * 2 >= limit);
    let disparity: Vec<f32> = (0..dw * dh).map(|i| 2.0 + (i % dw) as f32 * 0.1).collect();
    let grey: Vec<u8> = (0..w * h).map(|i| (i % 251) as u8).collect();
    let frames = 60;
    for sequence in 0..frames {
        loop {
            if let Some(mut record) = telemetry.record() {
                record.set_stream("cam0");
                record.sequence = sequence;
                record.capture_time_nanos = 1 + 10_000_000 * sequence;
                record.disparity.set(1, dh, dw, &disparity).unwrap();
                record.left.set(&grey, w, h, w, PixelFormat::Gray8).unwrap();
                record.max_disparity_px = 64.0;
                record.timings = StageTimings {
                    total: Some(Duration::from_millis(10)),
                    ..StageTimings::default()
                };
                if telemetry.submit(record) {
                    break;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let stats = telemetry.shutdown(Duration::from_secs(30));
    assert_eq!(stats.logged, frames);
    assert_eq!(stats.log_errors, 0);
    let images = chunk_rows_of(&path, "/cam0/input/left");
    assert_eq!(images.iter().sum::<usize>(), 60);
    let maps = chunk_rows_of(&path, "/cam0/output/disparity");
    assert_eq!(maps.iter().sum::<usize>(), 60);
    assert!(maps.iter().all(|&r| r <= 32), "map chunks of {maps:?} rows");
    let rows = chunk_rows_of(&path, "/cam0/timings/total");
    assert_eq!(rows.iter().sum::<usize>(), 60, "chunks: {rows:?}");
    // Over 0.6 s or more at a 250 ms batch: several chunks, none holding most of the rows.
    assert!(
        rows.len() >= 2 && rows.iter().all(|&r| r <= 40),
        "the timings left in {} chunk(s) of {rows:?} rows",
        rows.len()
    );
}

/// Every row of every temporal chunk in the recording at `path` is on the `frame` and
/// `capture_time` timelines at the time [`fill`] gave its frame (whether it went through
/// Rerun's batcher or was logged as a chunk of its own).
fn check_frame_times(path: &Path) {
    let mut checked = 0;
    for chunk in recording_chunks(path) {
        let entity = chunk.entity_path().to_string();
        if chunk.is_static() || entity.starts_with("/telemetry") {
            continue;
        }
        let timelines = chunk.timelines();
        let frame = timelines
            .get(&rerun::TimelineName::from("frame"))
            .unwrap_or_else(|| panic!("{entity}: no frame timeline"));
        let capture = timelines
            .get(&rerun::TimelineName::from("capture_time"))
            .unwrap_or_else(|| panic!("{entity}: no capture_time timeline"));
        for (&sequence, &nanos) in frame.times_raw().iter().zip(capture.times_raw()) {
            assert_eq!(nanos, 5_000_000_000 + 33_000_000 * sequence, "{entity}");
            checked += 1;
        }
    }
    assert!(checked > 0);
}

/// The entities, timelines and row counts [`log_every_frame`] gives; `dropped_rows` is how
/// often `/telemetry/dropped_frames` was written.
fn check_recording(rows: &BTreeMap<String, usize>, timelines: &[String], dropped_rows: u64) {
    let problems = recording_problems(rows, timelines, dropped_rows);
    assert!(problems.is_empty(), "{problems:#?}\nrows: {rows:#?}");
}

/// What [`check_recording`] finds wrong, one line each.
fn recording_problems(
    rows: &BTreeMap<String, usize>,
    timelines: &[String],
    dropped_rows: u64,
) -> Vec<String> {
    let frames = FRAMES as usize;
    let mut problems = Vec::new();
    for timeline in ["frame", "capture_time"] {
        if !timelines.iter().any(|t| t == timeline) {
            problems.push(format!("no timeline {timeline} in {timelines:?}"));
        }
    }
    let mut expect = |entity: &str, expected: usize| {
        let actual = rows.get(entity).copied();
        if actual != Some(expected) {
            problems.push(format!("{entity}: {actual:?} rows, not {expected}"));
        }
    };
    for entity in [
        "/cam0/input/left",
        "/cam0/input/right",
        "/cam0/output/disparity",
        "/cam0/output/error",
        "/cam0/scene/camera/depth",
        "/cam0/timings/encoder",
        "/cam0/timings/total",
        "/cam0/net/residuals",
        "/cam0/state/warm",
        "/cam0/metrics/epe_px",
    ] {
        expect(entity, frames);
    }
    // Internals every 10th frame: frames 0 and 10.
    for entity in [
        "/cam0/output/confidence",
        "/cam0/net/topk_cost",
        "/cam0/net/topk_disparity",
        "/cam0/net/encoded_cost",
        "/cam0/net/iteration_disparity",
        "/cam0/scene/points",
    ] {
        expect(entity, 2);
    }
    // The pinhole is static.
    expect("/cam0/scene/camera", 0);
    // One cold-start entry and the warning.
    expect("/cam0/log", 2);
    // Not measured here: only the static series name.
    expect("/cam0/timings/transport", 0);
    expect("/telemetry/dropped_frames", dropped_rows as usize);
    problems
}

/// A port nothing listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Rows per entity path and the timelines of the recording `application_id` that a viewer
/// connecting to the gRPC server on `port` receives, read until `done(rows)` or `timeout`.
fn read_grpc(
    port: u16,
    application_id: &str,
    timeout: Duration,
    done: impl Fn(&BTreeMap<String, usize>, &[String]) -> bool,
) -> (BTreeMap<String, usize>, Vec<String>) {
    use re_log_channel::{DataSourceMessage, SmartMessagePayload};
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    let handle = re_async::AsyncRuntimeHandle::new_native(runtime.handle().clone());
    let uri = grpc_sink::proxy_uri(&format!("rerun+http://127.0.0.1:{port}/proxy")).unwrap();
    let receiver = rerun::external::re_grpc_client::stream(&handle, uri);
    let mut counts = ComponentRows::new();
    let mut rows = BTreeMap::new();
    let mut timelines = Vec::new();
    let deadline = std::time::Instant::now() + timeout;
    while !done(&rows, &timelines) {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        let Ok(message) = receiver.recv_timeout(left) else {
            break;
        };
        let SmartMessagePayload::Msg(DataSourceMessage::LogMsg(rerun::log::LogMsg::ArrowMsg(
            store,
            msg,
        ))) = message.payload
        else {
            continue;
        };
        if store.kind() != rerun::StoreKind::Recording
            || store.application_id().as_str() != application_id
        {
            continue;
        }
        let chunk = rerun::log::Chunk::from_arrow_msg(&msg).unwrap();
        count_component_rows(&mut counts, &chunk);
        rows = entity_rows(&counts);
        if !chunk.is_static() {
            for timeline in chunk.timelines().keys() {
                if !timelines.iter().any(|t: &String| t == timeline.as_str()) {
                    timelines.push(timeline.as_str().to_owned());
                }
            }
        }
    }
    (rows, timelines)
}

/// Whether a recording read so far is complete (its last chunks arrive in any order).
fn complete(rows: &BTreeMap<String, usize>, timelines: &[String]) -> bool {
    recording_problems(rows, timelines, FRAMES).is_empty()
}

#[test]
fn serve_gives_a_late_viewer_every_entity() {
    serve_gives_a_late_viewer_every_entity_with(Compression::Off);
}

#[test]
fn serve_with_lz4_gives_a_late_viewer_the_same() {
    serve_gives_a_late_viewer_every_entity_with(Compression::Lz4);
}

fn serve_gives_a_late_viewer_every_entity_with(compression: Compression) {
    let port = free_port();
    let mode = RerunMode::Serve {
        bind_ip: "127.0.0.1".to_owned(),
        port,
    };
    let telemetry = Telemetry::start(
        &RerunArgs {
            rerun_compression: compression,
            ..args(mode)
        },
        "scvd test",
    )
    .unwrap()
    .unwrap();
    assert_eq!(
        telemetry.viewer_url(),
        Some(format!("rerun+http://127.0.0.1:{port}/proxy").as_str())
    );
    log_every_frame(&telemetry);
    // The viewer connects after the frames: the server's history holds them.
    let (rows, timelines) = read_grpc(port, "scvd test", Duration::from_secs(30), complete);
    let stats = telemetry.shutdown(Duration::from_secs(30));
    assert_eq!((stats.logged, stats.log_errors), (FRAMES, 0));
    check_recording(&rows, &timelines, FRAMES);
}

#[test]
fn connect_streams_every_entity_uncompressed() {
    // A server of the daemon's own kind, fed by nothing but this test's recording.
    let port = free_port();
    let addr = grpc_sink::listen_addr("127.0.0.1", port).unwrap();
    // Started from a SCHED_IDLE thread, as the daemon starts it, so that the policy test,
    // running beside this one, sees only idle `scv-rerun-grpc` threads.
    let server = std::thread::spawn(move || {
        priority::lower_thread_priority();
        grpc_sink::UncompressedServer::start(addr, rerun::ServerOptions::default())
    })
    .join()
    .unwrap()
    .unwrap();
    let telemetry = Telemetry::start(
        &args(RerunMode::Connect(format!(
            "rerun+http://127.0.0.1:{port}/proxy"
        ))),
        "scvd test connect",
    )
    .unwrap()
    .unwrap();
    log_every_frame(&telemetry);
    let (rows, timelines) = read_grpc(port, "scvd test connect", Duration::from_secs(30), complete);
    telemetry.shutdown(Duration::from_secs(30));
    drop(server);
    check_recording(&rows, &timelines, FRAMES);
}

#[test]
fn serving_on_a_port_in_use_names_the_address() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let mode = RerunMode::Serve {
        bind_ip: "127.0.0.1".to_owned(),
        port,
    };
    let Err(err) = Telemetry::start(&args(mode), "scvd test") else {
        panic!("the port is taken");
    };
    let message = err.to_string();
    assert!(message.contains(&format!("127.0.0.1:{port}")), "{message}");
}

#[test]
fn save_to_a_path_that_cannot_be_created_names_it() {
    let dir = temp_path("no-such-dir");
    let path = dir.0.join("x.rrd");
    let Err(err) = Telemetry::start(&args(RerunMode::Save(path.clone())), "scvd test") else {
        panic!("a file in a missing directory cannot be created");
    };
    let text = format!(
        "{err}: {}",
        std::error::Error::source(&err).map_or(String::new(), ToString::to_string)
    );
    assert!(text.contains("x.rrd"), "{text}");
}

#[cfg(target_os = "linux")]
#[test]
fn a_full_disk_is_reported_and_logging_goes_on() {
    // Every write to /dev/full fails with ENOSPC: the sink says so (naming the file), drops
    // what follows, and the daemon side neither blocks nor fails.
    let sink = rrd_file::UncompressedFileSink::create(Path::new("/dev/full"), false).unwrap();
    let err = rerun::sink::LogSink::flush_blocking(&sink, Duration::from_secs(10)).unwrap_err();
    assert!(err.to_string().contains("/dev/full"), "{err}");
    drop(sink);

    let telemetry = Telemetry::start(&args(RerunMode::Save("/dev/full".into())), "scvd test")
        .unwrap()
        .unwrap();
    let mut submitted = 0;
    for sequence in 0..5 {
        if let Some(mut record) = telemetry.record() {
            fill(&mut record, sequence, true);
            submitted += u64::from(telemetry.submit(record));
        }
    }
    let stats = telemetry.shutdown(Duration::from_secs(30));
    assert_eq!(stats.submitted, submitted);
    // Every accepted frame went through the logger; the sink discarded its bytes.
    assert_eq!(stats.logged, submitted);
}

/// Scheduling policy (field 41 of /proc/self/task/TID/stat) of this process's threads named
/// `name`.
#[cfg(target_os = "linux")]
fn thread_policies(name: &str) -> Vec<u32> {
    let mut policies = Vec::new();
    for task in std::fs::read_dir("/proc/self/task").unwrap().flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if comm.trim_end() != name {
            continue;
        }
        let stat = std::fs::read_to_string(task.path().join("stat")).unwrap_or_default();
        // Fields after the parenthesised command name start at field 3.
        let Some((_, rest)) = stat.rsplit_once(')') else {
            continue;
        };
        if let Some(policy) = rest.split_whitespace().nth(41 - 3) {
            policies.push(policy.parse().unwrap());
        }
    }
    policies
}

#[cfg(target_os = "linux")]
#[test]
fn logging_threads_run_under_sched_idle() {
    let file = temp_path("policy.rrd");
    let path = file.0.clone();
    let telemetry = Telemetry::start(&args(RerunMode::Save(path)), "scvd test")
        .unwrap()
        .unwrap();
    let serve = RerunMode::Serve {
        bind_ip: "127.0.0.1".to_owned(),
        port: free_port(),
    };
    let served = Telemetry::start(&args(serve), "scvd test")
        .unwrap()
        .unwrap();
    // SCHED_IDLE is policy 5; the file writer, the gRPC server and Rerun's gRPC client (whose
    // name the kernel cuts to 15 bytes) are started from the logging thread and inherit it.
    for name in [
        "scv-rerun",
        "scv-rrd-writer",
        "scv-rerun-grpc",
        "message_proxy_c",
    ] {
        let policies = thread_policies(name);
        assert!(!policies.is_empty(), "no thread named {name}");
        assert!(
            policies.iter().all(|&p| p == 5),
            "{name}: policies {policies:?}"
        );
    }
    served.shutdown(Duration::from_secs(10));
    // The calling (inference-side) thread keeps the normal policy.
    let own = std::fs::read_to_string("/proc/thread-self/stat").unwrap();
    let own_policy = own
        .rsplit_once(')')
        .unwrap()
        .1
        .split_whitespace()
        .nth(41 - 3);
    assert_eq!(own_policy, Some("0"));
    telemetry.shutdown(Duration::from_secs(10));
}

#[test]
fn never_blocks_without_a_viewer() {
    // Nothing listens on this port: the gRPC client never connects, Rerun's
    // queues fill, and its log calls would block. Submitting must still
    // return every time, with each frame either queued or dropped.
    let telemetry = Telemetry::start(
        &args(RerunMode::Connect(
            "rerun+http://127.0.0.1:9/proxy".to_owned(),
        )),
        "scvd test",
    )
    .unwrap()
    .unwrap();
    let attempts = 300u64;
    let mut queued = 0;
    for sequence in 0..attempts {
        if let Some(mut record) = telemetry.record() {
            fill(&mut record, sequence, true);
            queued += u64::from(telemetry.submit(record));
        }
    }
    let stats = telemetry.stats();
    assert_eq!(stats.submitted, queued);
    assert_eq!(stats.submitted + stats.dropped, attempts);
    telemetry.shutdown(Duration::from_millis(200));
}

#[test]
fn serve_without_viewer_accepts_frames() {
    let telemetry = Telemetry::start(
        &args(RerunMode::Serve {
            bind_ip: "127.0.0.1".to_owned(),
            port: 0,
        }),
        "scvd test",
    )
    .unwrap()
    .unwrap();
    // Port 0 became a real, announced port.
    telemetry.announce();
    let url = telemetry.viewer_url().unwrap().to_owned();
    assert!(url.starts_with("rerun+http://127.0.0.1:"), "{url}");
    assert!(!url.contains(":0/"), "{url}");
    for sequence in 0..20 {
        if let Some(mut record) = telemetry.record() {
            fill(&mut record, sequence, sequence % 10 == 0);
            telemetry.submit(record);
        }
    }
    let stats = telemetry.shutdown(Duration::from_secs(10));
    assert_eq!(stats.submitted + stats.dropped, 20);
    assert_eq!(stats.logged, stats.submitted);
    assert_eq!(stats.log_errors, 0);
}

#[test]
fn derived_maps() {
    // Two pixels, K = 2 ([K, pixels]): candidates 3 and 20 with equal costs at pixel 0, the
    // answer at 3: half the mass is near it; at pixel 1 the near candidate (5) dominates.
    let costs = [0.0, 10.0, 0.0, -10.0];
    let disparities = [3.0, 5.0, 20.0, 30.0];
    let p = maps::answer_confidence(2, 2, &costs, &disparities, &[3.0, 5.2]);
    assert!((p[0] - 0.5).abs() < 1e-6, "{p:?}");
    assert!(p[1] > 0.999, "{p:?}");
    // an answer far from both candidates: no confidence
    assert_eq!(
        maps::answer_confidence(2, 2, &costs, &disparities, &[10.0, 15.0]),
        [0.0, 0.0]
    );

    let maps = scv_kernels::maps::MapKernels::new();
    let (error, stats) = maps::error_map(&maps, &[1.0, 5.0, 3.0], &[1.5, 1.0, f32::NAN]);
    // 0.5 px, 4 px and unknown, in 1/16 px.
    assert_eq!(error, [8, 64, 0]);
    // Saturates at 255/16 px.
    assert_eq!(maps::error_map(&maps, &[100.0], &[0.0]).0, [255]);
    let (epe, bad) = stats.unwrap();
    assert!((epe - 2.25).abs() < 1e-9);
    assert!((bad - 0.5).abs() < 1e-9);
    // Many pieces, and a ground truth longer than the disparity: the values both have.
    let long: Vec<f32> = (0..100_000).map(|i| (i % 1000) as f32 / 8.0).collect();
    let truth: Vec<f32> = (0..100_007).map(|i| (i % 997) as f32 / 8.0).collect();
    let mut whole = vec![0u8; long.len()];
    maps.error_u8(&long, &truth[..long.len()], 16.0, 2.0, &mut whole)
        .unwrap();
    assert_eq!(maps::error_map(&maps, &long, &truth).0, whole);

    // The disparity in 1/256 px: non-finite and negative values are 0, large ones saturate.
    let quantize = |values: &[f32]| maps::frame_maps(&maps, values, values.len(), true, None, None);
    let q = quantize(&[1.5, -1.0, f32::INFINITY, 1000.0]);
    assert_eq!(q.disparity, [384, 0, 0, 65535]);
    assert!(q.error.is_none() && q.depth.is_none());
    // Rounds to nearest: 0.3/256 px -> 0, 0.7/256 px -> 1.
    assert_eq!(quantize(&[0.3 / 256.0, 0.7 / 256.0]).disparity, [0, 1]);

    // Every 2nd pixel of a 3x3 map: (0,0), (2,0), (0,2), (2,2); f·B = 10 m·px.
    let disparity = [10.0, 0.0, 20.0, 0.0, 0.0, 0.0, -1.0, 0.0, f32::NAN];
    let depth = maps::depth_image(&maps, &disparity, 3, 2, 10.0, 0.0);
    assert_eq!(depth, [1000, 500, 0, 0]); // mm; unknown x2
    assert_eq!(
        maps::depth_image(&maps, &disparity, 3, 1, 10.0, 0.0).len(),
        9
    );
    // Many pieces of rows, an odd row count and stride 3: the same as one pass.
    let (w, h) = (640, 161);
    let tall: Vec<f32> = (0..w * h).map(|i| 1.0 + (i % 97) as f32).collect();
    let depth = maps::depth_image(&maps, &tall, w, 3, 10.0, 0.0);
    let mut one_pass = vec![0u16; w.div_ceil(3) * h.div_ceil(3)];
    maps.depth_u16(&tall, w, 3, 10.0, 0.0, 1000.0, &mut one_pass)
        .unwrap();
    assert_eq!(depth, one_pass);
}

#[test]
fn frame_maps_in_pieces_match_whole_map_kernels() {
    let maps = scv_kernels::maps::MapKernels::new();
    // Many pieces of rows, odd sizes, strides 1-4, NaN / negative / unknown pixels.
    for (w, h) in [(640, 161), (333, 250), (7, 5)] {
        let n = w * h;
        let disparity: Vec<f32> = (0..n)
            .map(|i| match i % 211 {
                0 => f32::NAN,
                1 => -3.0,
                k => k as f32 / 3.0,
            })
            .collect();
        let truth: Vec<f32> = (0..n)
            .map(|i| {
                if i % 17 == 0 {
                    f32::INFINITY
                } else {
                    (i % 199) as f32 / 3.1
                }
            })
            .collect();
        let mut quantized = vec![0u16; n];
        maps.quantize_u16(&disparity, 256.0, &mut quantized)
            .unwrap();
        let mut error = vec![0u8; n];
        let sums = maps
            .error_u8(&disparity, &truth, 16.0, 2.0, &mut error)
            .unwrap();
        for stride in 1..=4 {
            let request = maps::DepthRequest {
                stride,
                focal_baseline: 12.5,
                disparity_offset_px: 0.0,
            };
            let got = maps::frame_maps(&maps, &disparity, w, true, Some(&truth), Some(request));
            assert_eq!(got.disparity, quantized, "{w}x{h} stride {stride}");
            let (got_error, stats) = got.error.unwrap();
            assert_eq!(got_error, error, "{w}x{h} stride {stride}");
            let (epe, bad) = stats.unwrap();
            let (want_epe, want_bad) = sums.mean_and_bad_fraction().unwrap();
            // Pieces sum in a different order: f32 partial sums agree to rounding.
            assert!(
                (epe - want_epe).abs() < 1e-5 * want_epe,
                "{epe} vs {want_epe}"
            );
            assert!((bad - want_bad).abs() < 1e-12);
            let mut depth = vec![0u16; w.div_ceil(stride) * h.div_ceil(stride)];
            maps.depth_u16(&disparity, w, stride, 12.5, 0.0, 1000.0, &mut depth)
                .unwrap();
            assert_eq!(got.depth.unwrap(), depth, "{w}x{h} stride {stride}");
        }
    }
}

#[test]
fn point_cloud_back_projects_the_kept_pixels() {
    // 6x5 frame, every 4th pixel kept: (0,0), (4,0), (0,4), (4,4); f = 100 px, c = (16, 8),
    // f·B = 10 m·px. Disparity 10 px is 1 m, 20 px 0.5 m; (4,4) has none.
    let calibration = Calibration {
        focal_length_px: 100.0,
        principal_point_px: [16.0, 8.0],
        baseline_meters: 0.1,
        disparity_offset_px: 0.0,
    };
    let (w, h) = (6, 5);
    let mut disparity = vec![10.0f32; w * h];
    disparity[4] = 20.0;
    disparity[4 * w + 4] = 0.0;
    let maps = scv_kernels::maps::MapKernels::new();
    let depth = maps::depth_image(&maps, &disparity, w, 4, 10.0, 0.0);
    assert_eq!(depth, [1000, 500, 1000, 0]);
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| i as u8).collect();
    let (points, colours) = maps::point_cloud(&depth, w, &calibration, &rgb, PixelFormat::Rgb8);
    let expected = [
        [-0.16, -0.08, 1.0],
        [(4.0 - 16.0) * 0.5 / 100.0, -0.04, 0.5],
        [-0.16, (4.0 - 8.0) / 100.0, 1.0],
    ];
    assert_eq!(points.len(), expected.len());
    for (p, e) in points.iter().zip(expected) {
        for (a, b) in p.iter().zip(e) {
            assert!((a - b).abs() < 1e-6, "{p:?} vs {e:?}");
        }
    }
    // Colours of pixels 0, 4 and 24 (row 4, column 0).
    let c = |i: usize| rerun::Color::from_rgb((3 * i) as u8, (3 * i + 1) as u8, (3 * i + 2) as u8);
    assert_eq!(colours, [c(0), c(4), c(24)]);
}

/// The 3D view's cloud is the published one (`scv/S/points`, `Reprojection::points` with the
/// rig's Q) at the kept pixels, for a rig whose rectified principal points differ (a disparity
/// offset), to the depth image's millimetre steps.
#[test]
fn the_logged_cloud_is_the_published_points_service_even_with_a_disparity_offset() {
    let (f, cx, cy, right_cx, baseline) = (700.0f64, 310.0, 120.0, 296.5, 0.12);
    let calibration = Calibration {
        focal_length_px: f as f32,
        principal_point_px: [cx as f32, cy as f32],
        baseline_meters: baseline as f32,
        disparity_offset_px: (cx - right_cx) as f32,
    };
    let (w, h) = (64, 24);
    let disparity: Vec<f32> = (0..w * h)
        .map(|i| 20.0 + (i % 37) as f32 * 1.7 + (i / w) as f32 * 0.3)
        .collect();
    let maps = scv_kernels::maps::MapKernels::new();
    let stride = 4;
    let depth = maps::depth_image(
        &maps,
        &disparity,
        w,
        stride,
        calibration.focal_length_px * calibration.baseline_meters,
        calibration.disparity_offset_px,
    );
    let rgb = vec![100u8; w * h * 3];
    let (points, _) = maps::point_cloud(&depth, w, &calibration, &rgb, PixelFormat::Rgb8);
    let q = scv_kernels::reproject::Reprojection::from_rig(f, cx, cy, right_cx, baseline).unwrap();
    let mut published = vec![0f32; 3 * w * h];
    q.points(&disparity, w, 0, &mut published).unwrap();
    let kept: Vec<usize> = (0..h)
        .step_by(stride)
        .flat_map(|y| (0..w).step_by(stride).map(move |x| y * w + x))
        .collect();
    assert_eq!(points.len(), kept.len());
    for (p, &i) in points.iter().zip(&kept) {
        let want = &published[3 * i..3 * i + 3];
        for (a, b) in p.iter().zip(want) {
            // Depth is logged in whole millimetres: half a step, scaled for x and y.
            assert!(
                (a - b).abs() <= 6e-4,
                "pixel {i}: logged {p:?}, published {want:?}"
            );
        }
    }
}

#[test]
fn jpeg_of_each_format_decodes() {
    let (w, h) = (37usize, 21usize);
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    let grey: Vec<u8> = (0..w * h).map(|i| (i * 3 % 256) as u8).collect();
    for (data, format, color) in [
        (&rgb, PixelFormat::Rgb8, image::ColorType::Rgb8),
        (&rgb, PixelFormat::Bgr8, image::ColorType::Rgb8),
        (&grey, PixelFormat::Gray8, image::ColorType::L8),
    ] {
        let mut encoder = scv_kernels::jpeg::JpegEncoder::with_clamped_quality(80);
        // Appended after what the buffer holds.
        let mut jpeg = vec![7u8; 3];
        maps::encode_jpeg(&mut encoder, data, w, h, format, &mut jpeg).unwrap();
        assert_eq!(jpeg[..3], [7, 7, 7]);
        let jpeg = &jpeg[3..];
        let decoded = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
            .unwrap_or_else(|e| panic!("{format:?}: {e}"));
        assert_eq!(
            (decoded.width(), decoded.height(), decoded.color()),
            (37, 21, color),
            "{format:?}"
        );
    }
    let mut encoder = scv_kernels::jpeg::JpegEncoder::with_clamped_quality(80);
    assert!(matches!(
        maps::encode_jpeg(
            &mut encoder,
            &[0; 70_000],
            70_000,
            1,
            PixelFormat::Gray8,
            &mut Vec::new()
        ),
        Err(maps::JpegError::Encode(
            scv_kernels::jpeg::JpegError::TooLarge { .. }
        ))
    ));
    // A buffer shorter than the size says is refused, not read past.
    assert!(matches!(
        maps::encode_jpeg(
            &mut encoder,
            &[0; 10],
            4,
            4,
            PixelFormat::Rgb8,
            &mut Vec::new()
        ),
        Err(maps::JpegError::Image(_))
    ));
}

/// A lossless `save` to `name` for the ground-truth pairing tests, and a 32x16 ground truth.
fn truth_recording(name: &str) -> (Telemetry, TempFile, Vec<f32>) {
    let file = temp_path(name);
    let path = file.0.clone();
    let telemetry = Telemetry::start(
        &RerunArgs {
            rerun_lossless: true,
            ..args(RerunMode::Save(path.clone()))
        },
        "scvd test",
    )
    .unwrap()
    .unwrap();
    (telemetry, file, vec![3.0f32; 32 * 16])
}

/// Submits frame `sequence` of `cam0` without ground truth in its record.
fn submit_without_truth(telemetry: &Telemetry, sequence: u64) {
    let mut record = telemetry.record().unwrap();
    fill(&mut record, sequence, false);
    record.ground_truth.clear();
    assert!(telemetry.submit(record));
}

#[test]
fn ground_truth_pairs_with_its_frame_in_either_order() {
    let (telemetry, file, gt) = truth_recording("truth.rrd");
    let path = &file.0;
    let frame = |sequence| submit_without_truth(&telemetry, sequence);
    // Truth first, then the frame; then a frame, then its truth; frame 2 never gets one.
    assert!(telemetry.submit_ground_truth("cam0", 0, 32, 16, &gt));
    frame(0);
    frame(1);
    assert!(telemetry.submit_ground_truth("cam0", 1, 32, 16, &gt));
    frame(2);
    let stats = telemetry.shutdown(Duration::from_secs(30));
    assert_eq!((stats.logged, stats.dropped), (3, 0));
    let (rows, _) = read_rrd(path);
    assert_eq!(rows.get("/cam0/output/error").copied(), Some(2), "{rows:?}");
    assert_eq!(
        rows.get("/cam0/metrics/epe_px").copied(),
        Some(2),
        "{rows:?}"
    );
    assert_eq!(
        rows.get("/cam0/output/disparity").copied(),
        Some(3),
        "{rows:?}"
    );
}

#[test]
fn a_stream_without_ground_truth_stops_keeping_disparities_until_some_arrives() {
    let (telemetry, file, gt) = truth_recording("no-truth.rrd");
    let path = &file.0;
    let truth = |sequence| {
        // The queue may be full for a moment: retry until queued.
        while !telemetry.submit_ground_truth("cam0", sequence, 32, 16, &gt) {
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    let frame = |sequence| submit_without_truth(&telemetry, sequence);
    // Frame 12's truth comes two frames late and pairs (its disparity was kept).
    for sequence in 0..14 {
        frame(sequence);
    }
    truth(12);
    // Then 27 frames without truth: after 16 the stream stops keeping disparities (and frees
    // those it kept), so frame 40's truth, right after its frame, finds nothing; its arrival
    // resumes keeping, and frame 41 pairs with the truth that follows it.
    for sequence in 14..41 {
        frame(sequence);
    }
    truth(40);
    frame(41);
    truth(41);
    let stats = telemetry.shutdown(Duration::from_secs(30));
    // (A retried ground truth counts as dropped; every frame is logged.)
    assert_eq!(stats.logged, 42);
    let (rows, _) = read_rrd(path);
    assert_eq!(rows.get("/cam0/output/error").copied(), Some(2), "{rows:?}");
    assert_eq!(
        rows.get("/cam0/output/disparity").copied(),
        Some(42),
        "{rows:?}"
    );
}

/// Component identifiers logged under `entity` (e.g. `Image:buffer`).
/// Every text of the `TextLog` rows of `entity`.
fn texts_of(path: &Path, entity: &str) -> Vec<String> {
    let mut out = Vec::new();
    for chunk in recording_chunks(path) {
        if chunk.entity_path().to_string() != entity {
            continue;
        }
        let texts: Vec<_> = chunk
            .components_identifiers()
            .filter(|c| c.to_string().ends_with(":text"))
            .collect();
        for component in texts {
            for row in chunk.iter_slices::<String>(component) {
                out.extend(row.iter().map(|text| text.to_string()));
            }
        }
    }
    out
}

fn components_of(path: &Path, entity: &str) -> std::collections::BTreeSet<String> {
    recording_chunks(path)
        .iter()
        .filter(|chunk| chunk.entity_path().to_string() == entity)
        .flat_map(|chunk| chunk.components_identifiers().map(|c| c.to_string()))
        .collect()
}

#[test]
fn input_images_are_jpeg_by_default_and_exact_pixels_with_the_raw_codec() {
    for (codec, name) in [(ImageCodec::Jpeg, "jpeg.rrd"), (ImageCodec::Raw, "raw.rrd")] {
        let file = temp_path(name);
        let path = file.0.clone();
        let telemetry = Telemetry::start(
            &RerunArgs {
                rerun_image_codec: codec,
                rerun_lossless: true,
                ..args(RerunMode::Save(path.clone()))
            },
            "scvd test",
        )
        .unwrap()
        .unwrap();
        let mut record = telemetry.record().unwrap();
        fill(&mut record, 0, false);
        assert!(telemetry.submit(record));
        let stats = telemetry.shutdown(Duration::from_secs(30));
        assert_eq!((stats.logged, stats.log_errors), (1, 0));
        let components = components_of(&path, "/cam0/input/left");
        let (want, not) = match codec {
            ImageCodec::Jpeg => ("EncodedImage:blob", "Image:buffer"),
            ImageCodec::Raw => ("Image:buffer", "EncodedImage:blob"),
        };
        assert!(components.contains(want), "{codec:?}: {components:?}");
        assert!(!components.contains(not), "{codec:?}: {components:?}");
    }
}

#[test]
fn records_copy_strided_images_and_follow_size_changes() {
    let mut image = super::record::Image8::default();
    // 5x3 RGB rows of 15 bytes in a stride of 19; then a smaller and a larger packed image.
    let strided: Vec<u8> = (0..19 * 2 + 15).map(|i| i as u8).collect();
    image.set(&strided, 5, 3, 19, PixelFormat::Rgb8).unwrap();
    let (data, w, h, format) = image.get().unwrap();
    assert_eq!((w, h, format), (5, 3, PixelFormat::Rgb8));
    let expected: Vec<u8> = (0..3)
        .flat_map(|r| (r * 19..r * 19 + 15).map(|i| i as u8))
        .collect();
    assert_eq!(data, expected.as_slice());
    for (w, h) in [(2, 2), (640, 480), (3, 1)] {
        let packed: Vec<u8> = (0..w * h).map(|i| (i * 7) as u8).collect();
        image.set(&packed, w, h, w, PixelFormat::Gray8).unwrap();
        assert_eq!(image.get().unwrap().0, packed.as_slice(), "{w}x{h}");
    }
    // A stride shorter than a row, or too few bytes, is refused and names the problem.
    assert!(image.set(&strided, 5, 3, 14, PixelFormat::Rgb8).is_err());
    assert!(
        image
            .set(&strided[..40], 5, 3, 19, PixelFormat::Rgb8)
            .is_err()
    );

    let mut planes = super::record::Planes::default();
    for (p, h, w) in [(1, 4, 5), (2, 3, 3), (1, 480, 640), (1, 4, 5)] {
        let values: Vec<f32> = (0..p * h * w).map(|i| i as f32 * 0.5 - 3.0).collect();
        planes.set(p, h, w, &values).unwrap();
        let (dims, got) = planes.get().unwrap();
        assert_eq!(dims, [p, h, w]);
        assert_eq!(got, values.as_slice());
    }
    assert!(planes.set(2, 2, 2, &[0.0; 7]).is_err());
}

/// The shipped `fast` engine on one thread, for tests that need real reports.
fn test_engine() -> scv_kernels::Engine {
    // The shipped model (this module is also compiled into the benches, one level below the
    // workspace root like the daemon).
    let model = scv_kernels::Model::load(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../models/fast.safetensors"
    ))
    .unwrap();
    scv_kernels::Engine::new(
        std::sync::Arc::new(model),
        scv_kernels::EngineOptions {
            threads: 1,
            isa: None,
            thread_name: "scv-kernel-test".to_owned(),
            direct_convolutions: false,
            input_scale: scv_kernels::InputScale::ONE,
            refine_iters: scv_kernels::refine::DEFAULT_ITERS,
        },
    )
    .unwrap()
}

/// One real report of a 64x32 frame.
fn test_report() -> scv_kernels::InferReport {
    let pixels = vec![100u8; 64 * 32 * 3];
    let image = ImageRef::new(&pixels, 64, 32, 3 * 64, PixelFormat::Rgb8).unwrap();
    let request = scv_kernels::InferRequest {
        iters: 1,
        warm: scv_kernels::WarmStart::Cold,
        capture: Capture::None,
        encoded_cost_iteration: 1,
    };
    test_engine()
        .infer(image, image, &request, &mut vec![0f32; 64 * 32])
        .unwrap()
}

/// Frame `sequence` of `cam0`: `image` as both views, no ground truth, internals or
/// calibration.
fn cam0_frame<'a>(
    sequence: u64,
    image: ImageRef<'a>,
    disparity: &'a [f32],
    report: &'a scv_kernels::InferReport,
) -> FrameView<'a> {
    FrameView {
        stream: "cam0",
        sequence,
        capture_time_nanos: sequence * 1_000_000,
        left: image,
        right: image,
        disparity,
        ground_truth: None,
        report,
        internals: None,
        levels: 5,
        max_disparity_px: 64.0,
        warm: false,
        reset_reason: None,
        transport: None,
        total: None,
        calibration: None,
    }
}

/// Submits `frames` 640x480 frames of `cam0` back to back, far faster than they can be logged;
/// returns the stats, the recording's rows per entity and its `/telemetry/log` texts.
fn flood(
    cpu_limit: CpuLimit,
    name: &str,
    frames: u64,
) -> (TelemetryStats, BTreeMap<String, usize>, Vec<String>) {
    let file = temp_path(name);
    let telemetry = Telemetry::start(
        &RerunArgs {
            rerun_cpu_limit: cpu_limit,
            ..args(RerunMode::Save(file.0.clone()))
        },
        "scvd test",
    )
    .unwrap()
    .unwrap();
    let report = test_report();
    let (w, h) = (640, 480);
    let pixels: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    let image = ImageRef::new(&pixels, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let disparity = vec![12.5f32; w * h];
    let handle = telemetry.handle();
    for sequence in 0..frames {
        handle.submit_frame(&cam0_frame(sequence, image, &disparity, &report));
    }
    let stats = telemetry.shutdown(Duration::from_secs(30));
    let (rows, _) = read_rrd(&file.0);
    let texts = texts_of(&file.0, "/telemetry/log");
    (stats, rows, texts)
}

/// Under a CPU limit the logging thread, once two frames behind, gets frames with only their
/// disparity until it catches up, so a flood loses the images of some frames before it loses
/// whole frames; with `none` the backlog only drops.
#[test]
fn a_logging_thread_behind_thins_frames_before_it_drops_them() {
    // A limit the logging cannot reach: only the backlog thins.
    let (stats, rows, texts) = flood(CpuLimit(Some(100.0)), "flood-limited.rrd", 40);
    assert!(stats.thinned >= 2, "{stats:?}");
    assert_eq!(stats.logged + stats.dropped, 40, "{stats:?}");
    let count = |entity: &str| rows.get(entity).copied().unwrap_or(0) as u64;
    assert_eq!(count("/cam0/output/disparity"), stats.logged, "{rows:?}");
    // The recording says why, once (the limit here is out of reach: the backlog thinned).
    let behind = |texts: &[String]| {
        texts
            .iter()
            .filter(|t| t.contains("frames waiting for it"))
            .count()
    };
    assert_eq!(behind(&texts), 1, "{texts:?}");
    assert_eq!(
        count("/cam0/input/left"),
        stats.logged - stats.thinned,
        "{stats:?} {rows:?}"
    );
    let (stats, rows, texts) = flood(CpuLimit(None), "flood-unlimited.rrd", 40);
    assert_eq!(stats.thinned, 0, "{stats:?}");
    assert_eq!(behind(&texts), 0, "{texts:?}");
    assert_eq!(stats.logged + stats.dropped, 40, "{stats:?}");
    assert_eq!(
        rows.get("/cam0/input/left").copied().unwrap_or(0) as u64,
        stats.logged,
        "{rows:?}"
    );
}

/// A stream that waits for its frames leaves the engine's cores to the logging: under a limit
/// that back to back thins every frame (`scvd infer --rerun-cpu-limit 0.0001`,
/// tests/tests/rerun.rs), camera-paced frames keep their images once a reading has seen the
/// waits.
#[test]
fn a_camera_paced_stream_keeps_its_images_under_a_tiny_cpu_limit() {
    use scv_kernels::{InferRequest, WarmStart};
    let mut engine = test_engine();
    let file = temp_path("paced.rrd");
    let telemetry = Telemetry::start(
        &RerunArgs {
            rerun_cpu_limit: CpuLimit(Some(0.0001)),
            ..args(RerunMode::Save(file.0.clone()))
        },
        "scvd test",
    )
    .unwrap()
    .unwrap();
    let handle = telemetry.handle();
    let (w, h) = (64, 32);
    let pixels: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    let image = ImageRef::new(&pixels, w, h, 3 * w, PixelFormat::Rgb8).unwrap();
    let mut disparity = vec![0f32; w * h];
    let (mut thinned_after_warm_up, mut queued_after_warm_up) = (0, 0u64);
    for sequence in 0..40u64 {
        std::thread::sleep(Duration::from_millis(40));
        let request = InferRequest {
            iters: 2,
            warm: WarmStart::Cold,
            capture: Capture::None,
            encoded_cost_iteration: 1,
        };
        let report = engine
            .infer(image, image, &request, &mut disparity)
            .unwrap();
        let queued = handle.submit_frame(&cam0_frame(sequence, image, &disparity, &report));
        // The first frames may be thinned: opening the recording took more than the limit,
        // and the first gap only starts the count.
        if sequence == 19 {
            thinned_after_warm_up = handle.stats().thinned;
        } else if sequence > 19 {
            queued_after_warm_up += u64::from(queued);
        }
    }
    let stats = telemetry.shutdown(Duration::from_secs(30));
    // A logging thread starved of CPU (it runs at the lowest priority) drops frames instead;
    // there must be frames to judge.
    assert!(
        queued_after_warm_up >= 10,
        "only {queued_after_warm_up} of the last 20 frames were queued: {stats:?}"
    );
    // Without the idle time every one of them is thinned. With it, a few may still be where
    // the cores are busy with other work: the meter counts every logging thread of the
    // process (other tests' too), and a logging thread short of CPU falls behind, which thins.
    let thinned_paced = stats.thinned - thinned_after_warm_up;
    assert!(
        2 * thinned_paced < queued_after_warm_up,
        "{thinned_paced} of the {queued_after_warm_up} camera-paced frames queued after the \
         warm-up were thinned: {stats:?}"
    );
}

/// Every entity path the logger writes is in docs/rerun.md's table, and a stream's paths are
/// built under its sanitised root.
#[test]
fn every_entity_path_is_documented() {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/rerun.md"))
        .expect("docs/rerun.md");
    let relative = paths::STREAM_PATHS
        .iter()
        .filter(|p| !p.ends_with("**") && **p != paths::TIMINGS);
    for path in relative {
        assert!(
            doc.contains(&format!("`/S/{path}`")),
            "docs/rerun.md lacks /S/{path}"
        );
    }
    for path in [
        paths::TELEMETRY_LOG,
        paths::DROPPED_FRAMES,
        paths::THINNED_FRAMES,
    ] {
        assert!(
            doc.contains(&format!("`{path}`")),
            "docs/rerun.md lacks {path}"
        );
    }
    let p = paths::StreamPaths::new(paths::stream_root("left cam/0"));
    assert_eq!(p.root, "/left_cam_0");
    assert_eq!(p.depth, "/left_cam_0/scene/camera/depth");
    assert_eq!(
        p.timings.first().map(String::as_str),
        Some("/left_cam_0/timings/encoder")
    );
    assert_eq!(paths::stream_root(""), "/stream");
}
