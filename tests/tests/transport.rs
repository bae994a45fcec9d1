//! End-to-end tests of the shared-memory transport against real processes:
//! `scvd serve`, `scv`, `scvd demo` and the Python examples.
//!
//! Run after `cargo build --release --workspace --bins`. Each test uses its
//! own iceoryx2 domain and kills what it starts; every wait has a deadline.

use std::collections::BTreeMap;
use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::prelude::ipc;
use scv_client::clock::monotonic_nanos;
use scv_client::ipc::{Camera, FrameSpec, Sent, StreamQos, StreamSubscriber, read_status};
use scv_client::protocol::{
    AnswerStatus, DisparityHeader, FLAG_RESET_WARM_START, FrameHeader, PixelFormat, ResetReason,
    StartKind, StreamName, StreamStatus,
};
use scv_client::synthetic::SyntheticScene;
use scv_e2e::procs::{Domain, Proc, test_model, wait_for};

const LONG: Duration = Duration::from_secs(120);

fn stream(name: &str) -> StreamName {
    StreamName::new(name).expect("valid stream name")
}

/// Starts `scvd serve` for `streams` with small, fast settings plus `extra`.
fn daemon(domain: &Domain, streams: &[&str], extra: &[&str]) -> Proc {
    let model = test_model();
    let mut args = vec![
        "serve".to_owned(),
        "--model".to_owned(),
        model.display().to_string(),
    ];
    // Small, fast defaults unless the test gives its own.
    for (flag, value) in [
        ("--threads", "1"),
        ("--cold-iters", "2"),
        ("--warm-iters", "1"),
        ("--status-period-ms", "20"),
        ("--initial-size", "128x96"),
    ] {
        if !extra.contains(&flag) {
            args.push(flag.to_owned());
            args.push(value.to_owned());
        }
    }
    for s in streams {
        args.push("--stream".to_owned());
        args.push((*s).to_owned());
    }
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    Proc::spawn(domain, "scvd", &scv_e2e::binary("scvd"), &refs)
}

/// Starts `scv stream --synthetic` on stream `name` at `size` and `rate` frames/s, plus `extra`.
fn synthetic_camera(domain: &Domain, name: &str, size: &str, rate: &str, extra: &[&str]) -> Proc {
    let mut args = vec![
        "stream",
        "--stream",
        name,
        "--synthetic",
        "--size",
        size,
        "--rate",
        rate,
        "--quiet",
    ];
    args.extend_from_slice(extra);
    Proc::spawn(domain, "camera", &scv_e2e::binary("scv"), &args)
}

struct Client {
    camera: Camera<ipc::Service>,
    subscriber: StreamSubscriber<ipc::Service>,
    scene: SyntheticScene,
    spec: FrameSpec,
    /// One rendered pair, copied by [`Client::send_cached`].
    cached_pair: Vec<u8>,
}

impl Client {
    fn connect(node: &Node<ipc::Service>, name: &str, width: u32, height: u32) -> Self {
        let s = stream(name);
        let subscriber = StreamSubscriber::connect(node, &s, true, Some(LONG)).expect("subscriber");
        let spec = FrameSpec::packed(width, height, PixelFormat::Rgb8);
        let camera = Camera::connect(node, &s, spec.pair_bytes(), Some(LONG)).expect("camera");
        // The daemon creates the services before it subscribes: a frame sent in between
        // reaches nobody (and a test waiting for its answer would wait in vain).
        assert!(
            camera.wait_for_daemon(LONG),
            "no daemon subscribed to {name}"
        );
        Self {
            camera,
            subscriber,
            scene: SyntheticScene::new(width, height),
            spec,
            cached_pair: Vec::new(),
        }
    }

    /// Sends frame 0's pair again with sequence `sequence`: a copy instead of a render, so
    /// that a burst of frames costs the camera far less CPU than the daemon's engine needs
    /// per frame on any machine, however loaded.
    fn send_cached(&mut self, sequence: u64) -> u64 {
        let pair_bytes = self.spec.pair_bytes();
        if self.cached_pair.len() != pair_bytes {
            self.cached_pair = vec![0; pair_bytes];
            let stride = self.spec.row_stride_bytes as usize;
            let (left, right) = self.cached_pair.split_at_mut(self.spec.image_bytes());
            self.scene.render(0, PixelFormat::Rgb8, stride, left, right);
        }
        self.camera.set_next_sequence(sequence);
        let mut frame = self.camera.loan(&self.spec).expect("loan");
        frame.payload_mut().copy_from_slice(&self.cached_pair);
        self.camera
            .send(frame, monotonic_nanos())
            .expect("send")
            .sequence
    }

    /// Sends synthetic frame `index` with sequence `sequence`; `edit` may change the header.
    fn send_with(&mut self, sequence: u64, edit: impl FnOnce(&mut FrameHeader)) -> u64 {
        self.send_tracked(sequence, edit).sequence
    }

    /// As [`Client::send_with`], returning what the camera sent.
    fn send_tracked(&mut self, sequence: u64, edit: impl FnOnce(&mut FrameHeader)) -> Sent {
        self.camera.set_next_sequence(sequence);
        let mut frame = self.camera.loan(&self.spec).expect("loan");
        {
            let (left, right) = frame.images_mut();
            self.scene.render(
                sequence,
                PixelFormat::Rgb8,
                self.spec.row_stride_bytes as usize,
                left,
                right,
            );
        }
        let capture = monotonic_nanos();
        edit(frame.header_mut());
        let capture = if frame.header().capture_time_nanos != 0 {
            frame.header().capture_time_nanos
        } else {
            capture
        };
        self.camera.send(frame, capture).expect("send")
    }

    /// Sends synthetic frame `sequence` with the left and right images exchanged.
    fn send_swapped(&mut self, sequence: u64) -> u64 {
        self.camera.set_next_sequence(sequence);
        let mut frame = self.camera.loan(&self.spec).expect("loan");
        {
            let (left, right) = frame.images_mut();
            self.scene.render(
                sequence,
                PixelFormat::Rgb8,
                self.spec.row_stride_bytes as usize,
                right,
                left,
            );
        }
        self.camera
            .send(frame, monotonic_nanos())
            .expect("send")
            .sequence
    }

    fn set_size(&mut self, width: u32, height: u32) {
        self.spec = FrameSpec::packed(width, height, PixelFormat::Rgb8);
        self.scene = SyntheticScene::new(width, height);
    }

    fn send(&mut self, sequence: u64) -> u64 {
        self.send_with(sequence, |_| {})
    }

    /// Sends a raw payload of `len` bytes with `header`.
    fn send_raw(&mut self, header: FrameHeader, len: usize) {
        let mut frame = self.camera.loan_raw(len).expect("raw loan");
        *frame.header_mut() = header;
        let capture = monotonic_nanos();
        self.camera.send(frame, capture).expect("send raw");
    }

    /// Collects answers until `done` holds for the map of answers by sequence.
    fn answers_until(
        &self,
        answers: &mut BTreeMap<u64, Vec<DisparityHeader>>,
        mut done: impl FnMut(&BTreeMap<u64, Vec<DisparityHeader>>) -> bool,
    ) {
        let held = wait_for(LONG, || {
            self.subscriber
                .wait(Duration::from_millis(50))
                .expect("wait");
            while let Some(h) = self.subscriber.receive_answer().expect("answer") {
                answers.entry(h.sequence).or_default().push(h);
            }
            while self
                .subscriber
                .receive_disparity()
                .expect("disparity")
                .is_some()
            {}
            done(answers)
        });
        assert!(held, "answers did not arrive in time: {answers:?}");
    }

    /// Sends frame `sequence` and waits for its answer.
    fn round_trip(
        &mut self,
        sequence: u64,
        edit: impl FnOnce(&mut FrameHeader),
    ) -> DisparityHeader {
        self.send_with(sequence, edit);
        self.answer_of(sequence)
    }

    /// Round trip of frame `sequence` that must be answered `ok`.
    fn round_trip_ok(&mut self, sequence: u64) -> DisparityHeader {
        let answer = self.round_trip(sequence, |_| {});
        assert_eq!(
            answer.answer_status(),
            Some(AnswerStatus::Ok),
            "frame {sequence}: {}",
            answer.message_text()
        );
        answer
    }

    fn answer_of(&self, sequence: u64) -> DisparityHeader {
        let mut answers = BTreeMap::new();
        self.answers_until(&mut answers, |a| a.contains_key(&sequence));
        answers[&sequence][0]
    }
}

fn status_of(node: &Node<ipc::Service>, name: &str) -> Option<StreamStatus> {
    read_status(node, &stream(name), Duration::from_millis(500))
        .ok()
        .flatten()
}

fn status_until(
    node: &Node<ipc::Service>,
    name: &str,
    mut f: impl FnMut(&StreamStatus) -> bool,
) -> StreamStatus {
    let mut last = None;
    let held = wait_for(LONG, || {
        last = status_of(node, name);
        last.as_ref().is_some_and(&mut f)
    });
    assert!(held, "status never satisfied the condition; last {last:?}");
    last.expect("status")
}

#[test]
fn every_frame_gets_one_answer_newest_wins_and_transport_allocates_nothing() {
    let domain = Domain::new("answers");
    let _daemon = daemon(&domain, &["s"], &["--frame-queue", "4"]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 128, 96);

    let mut answers = BTreeMap::new();
    let burst = |client: &mut Client,
                 first: u64,
                 last: u64,
                 answers: &mut BTreeMap<u64, Vec<DisparityHeader>>| {
        // Faster than the engine: the daemon must drop stale frames.
        for seq in first..=last {
            client.send(seq);
            std::thread::sleep(Duration::from_millis(1));
        }
        // The newest frame of the burst is never replaced.
        client.answers_until(answers, |a| a.contains_key(&last));
    };
    let accounted = |s: &StreamStatus| s.frames_ok + s.frames_dropped + s.frames_overwritten;
    // The daemon counts a frame overwritten in its queue from the sequence step to the next
    // frame it takes from that camera; frames overwritten before it took any have no such
    // step (the camera's session counts them as unanswered). Frame 0 goes alone.
    client.send(0);
    client.answers_until(&mut answers, |a| a.contains_key(&0));
    burst(&mut client, 1, 29, &mut answers);
    let after_first = status_until(&node, "s", |s| accounted(s) >= 30);
    burst(&mut client, 30, 59, &mut answers);
    let after_second = status_until(&node, "s", |s| accounted(s) >= 60);
    client.answers_until(&mut answers, |a| {
        a.len() as u64 + after_second.frames_overwritten >= 60
    });

    for (seq, got) in &answers {
        assert_eq!(got.len(), 1, "frame {seq} answered {} times", got.len());
        let status = got[0].answer_status();
        assert!(
            matches!(status, Some(AnswerStatus::Ok | AnswerStatus::Dropped)),
            "frame {seq}: {status:?} {}",
            got[0].message_text()
        );
    }
    // Every frame is accounted for: answered, or (only when the receiver
    // thread could not run for several frames) counted as overwritten in the
    // frames queue before the daemon could take it.
    assert_eq!(answers.len() as u64 + after_second.frames_overwritten, 60);
    assert_eq!(after_second.frames_taken, answers.len() as u64);
    assert_eq!(answers[&29][0].answer_status(), Some(AnswerStatus::Ok));
    assert_eq!(answers[&59][0].answer_status(), Some(AnswerStatus::Ok));
    let ok = answers
        .values()
        .filter(|a| a[0].answer_status() == Some(AnswerStatus::Ok))
        .count() as u64;
    assert_eq!(after_second.frames_ok, ok);
    // No frame-sized heap buffer in the transport path once running.
    assert_eq!(
        after_first.transport_large_allocations, after_second.transport_large_allocations,
        "the transport allocated frame-sized buffers per frame"
    );
}

#[test]
fn disparity_is_read_in_place_at_full_resolution() {
    let domain = Domain::new("inplace");
    let _daemon = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    let seq = client.send(0);
    let mut found = None;
    assert!(wait_for(LONG, || {
        client
            .subscriber
            .wait(Duration::from_millis(50))
            .expect("wait");
        while let Some(sample) = client.subscriber.receive_disparity().expect("receive") {
            if sample.user_header().sequence == seq {
                let payload = sample.payload();
                // The slice points into the shared-memory sample, right after
                // the header area iceoryx2 manages (not a heap copy).
                let header_addr = sample.user_header() as *const DisparityHeader as usize;
                let payload_addr = payload.as_ptr() as usize;
                found = Some((
                    payload.len(),
                    payload_addr.abs_diff(header_addr) < 4096,
                    payload.iter().all(|v| v.is_finite()),
                    *sample.user_header(),
                ));
            }
        }
        found.is_some()
    }));
    let (len, adjacent, finite, map_header) = found.expect("disparity");
    assert_eq!(len, 96 * 64);
    assert!(adjacent, "payload is not next to its header in the sample");
    assert!(finite);
    // The answers service carries the same header, publish time included.
    let answer = client.answer_of(seq);
    assert_eq!(answer, map_header);
}

#[test]
fn malformed_frames_are_answered_with_the_problem_and_serving_continues() {
    let domain = Domain::new("malformed");
    let _daemon = daemon(
        &domain,
        &["s"],
        &["--max-width", "256", "--max-height", "256"],
    );
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 64, 32);
    let good = FrameHeader {
        pixel_format: PixelFormat::Rgb8.to_wire(),
        width: 64,
        height: 32,
        row_stride_bytes: 192,
        right_offset_bytes: 192 * 32,
        ..FrameHeader::default()
    };
    let image = 192 * 32;
    let cases: Vec<(&str, FrameHeader, usize, u32, &str)> = vec![
        (
            "zero",
            FrameHeader { width: 0, ..good },
            2 * image,
            2,
            "zero",
        ),
        (
            "oversized",
            FrameHeader {
                width: 300,
                row_stride_bytes: 900,
                right_offset_bytes: 900 * 32,
                ..good
            },
            2 * 900 * 32,
            3,
            "exceeds",
        ),
        (
            "format",
            FrameHeader {
                pixel_format: 9,
                ..good
            },
            2 * image,
            4,
            "unknown",
        ),
        (
            "stride",
            FrameHeader {
                row_stride_bytes: 100,
                right_offset_bytes: 100 * 32,
                ..good
            },
            2 * 100 * 32,
            5,
            "stride",
        ),
        ("left/right", good, 2 * image - 10, 6, "right image"),
        (
            "length",
            FrameHeader {
                right_offset_bytes: (image - 192) as u64,
                ..good
            },
            2 * (image - 192),
            7,
            "payload",
        ),
        (
            "version",
            FrameHeader {
                protocol_version: 3,
                ..good
            },
            2 * image,
            1,
            "version",
        ),
    ];
    for (i, (what, mut header, len, code, word)) in cases.into_iter().enumerate() {
        header.sequence = i as u64;
        client.send_raw(header, len);
        let answer = client.answer_of(i as u64);
        assert_eq!(
            answer.answer_status(),
            Some(AnswerStatus::InvalidFrame),
            "{what}"
        );
        assert_eq!(answer.error_code, code, "{what}: {}", answer.message_text());
        assert!(
            answer.message_text().contains(word),
            "{what}: {}",
            answer.message_text()
        );
    }
    // A good frame, then one whose sequence goes backwards.
    client.round_trip_ok(20);
    let backwards = client.round_trip(15, |_| {});
    assert_eq!(backwards.answer_status(), Some(AnswerStatus::InvalidFrame));
    assert_eq!(backwards.error_code, 10, "{}", backwards.message_text());
    assert!(backwards.message_text().contains("backwards"));
    // Still serving.
    client.round_trip_ok(21);
}

#[test]
fn warm_start_resets_and_the_header_says_why() {
    let domain = Domain::new("warm");
    let _daemon = daemon(
        &domain,
        &["s"],
        &[
            "--warm-max-gap",
            "3",
            "--warm-max-pause-ms",
            "60000",
            "--divergence-factor",
            "1e9",
        ],
    );
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    let check = |h: DisparityHeader, start: StartKind, reason: ResetReason, iters: u32| {
        assert_eq!(
            h.answer_status(),
            Some(AnswerStatus::Ok),
            "{}",
            h.message_text()
        );
        assert_eq!(
            (h.start_kind(), h.reset()),
            (Some(start), Some(reason)),
            "frame {}",
            h.sequence
        );
        assert_eq!(h.iterations, iters, "frame {}", h.sequence);
    };
    check(
        client.round_trip(0, |_| {}),
        StartKind::Cold,
        ResetReason::FirstFrame,
        2,
    );
    check(
        client.round_trip(1, |_| {}),
        StartKind::Warm,
        ResetReason::None,
        1,
    );
    check(
        client.round_trip(2, |h| h.flags |= FLAG_RESET_WARM_START),
        StartKind::Cold,
        ResetReason::ResetFlag,
        2,
    );
    check(
        client.round_trip(3, |_| {}),
        StartKind::Warm,
        ResetReason::None,
        1,
    );
    check(
        client.round_trip(10, |_| {}),
        StartKind::Cold,
        ResetReason::SequenceGap,
        2,
    );
    let capture = monotonic_nanos() + 120_000_000_000;
    check(
        client.round_trip(11, |h| h.capture_time_nanos = capture),
        StartKind::Cold,
        ResetReason::LongPause,
        2,
    );
    // A size change on the same camera, then back.
    client.set_size(64, 48);
    check(
        client.round_trip(12, |_| {}),
        StartKind::Cold,
        ResetReason::SizeChanged,
        2,
    );
    check(
        client.round_trip(13, |_| {}),
        StartKind::Warm,
        ResetReason::None,
        1,
    );
    client.set_size(96, 64);
    check(
        client.round_trip(14, |_| {}),
        StartKind::Cold,
        ResetReason::SizeChanged,
        2,
    );
    // A second camera on the stream starts cold.
    let mut other = Client::connect(&node, "s", 96, 64);
    check(
        other.round_trip(0, |_| {}),
        StartKind::Cold,
        ResetReason::FirstFrame,
        2,
    );
}

#[test]
fn keyframes_bound_the_age_of_a_warm_state() {
    let domain = Domain::new("keyframes");
    let _daemon = daemon(
        &domain,
        &["s"],
        &[
            "--warm-keyframe-min",
            "4",
            "--warm-keyframe-max",
            "4",
            "--warm-max-pause-ms",
            "60000",
            "--divergence-factor",
            "1e9",
        ],
    );
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    let answers: Vec<DisparityHeader> = (0..10).map(|i| client.round_trip(i, |_| {})).collect();
    let reasons: Vec<_> = answers.iter().map(|h| h.reset()).collect();
    use ResetReason::{FirstFrame, Keyframe, None as Warm};
    assert_eq!(
        reasons,
        [
            FirstFrame, Warm, Warm, Warm, Keyframe, Warm, Warm, Warm, Keyframe, Warm
        ]
        .map(Some)
        .to_vec()
    );
    for h in answers.iter().filter(|h| h.reset() == Some(Keyframe)) {
        // Either run's result may be published; `start` and `iterations` say which.
        match h.start_kind() {
            Some(StartKind::Cold) => assert_eq!(h.iterations, 2),
            Some(StartKind::Warm) => assert_eq!(h.iterations, 1),
            other => panic!("keyframe {} started {other:?}", h.sequence),
        }
    }
}

#[test]
fn each_camera_of_a_stream_keeps_its_own_warm_state() {
    let domain = Domain::new("cameras");
    let _daemon = daemon(
        &domain,
        &["s"],
        &["--warm-max-pause-ms", "60000", "--no-keyframes"],
    );
    let node = domain.node("test");
    // Two sizes: one shared state would be reset by every switch (size changed).
    let mut a = Client::connect(&node, "s", 96, 64);
    let mut b = Client::connect(&node, "s", 64, 48);
    // Sequences of their own: `answers` carries every camera's answers.
    for i in 0..4 {
        let (ha, hb) = (a.round_trip(i, |_| {}), b.round_trip(1000 + i, |_| {}));
        assert_eq!((ha.width, hb.width), (96, 64));
        let want = if i == 0 {
            (StartKind::Cold, ResetReason::FirstFrame)
        } else {
            (StartKind::Warm, ResetReason::None)
        };
        for h in [ha, hb] {
            assert_eq!(
                (h.start_kind(), h.reset()),
                (Some(want.0), Some(want.1)),
                "frame {i} of the {}x{} camera: {}",
                h.width,
                h.height,
                h.message_text()
            );
        }
    }
}

#[test]
fn exchanged_views_are_answered_with_a_warning_and_serving_goes_on() {
    let domain = Domain::new("swapped");
    let _daemon = daemon(&domain, &["s"], &["--cold-iters", "4"]);
    let node = domain.node("test");
    // Wide enough that the background's disparity (width / 80) lies outside the check's guard.
    let mut client = Client::connect(&node, "s", 640, 160);
    let ok = client.round_trip(0, |_| {});
    assert_eq!(ok.answer_status(), Some(AnswerStatus::Ok));
    assert_eq!(ok.error_code, 0, "{}", ok.message_text());
    // The camera's cables swapped: a new camera (cold) sending right as left.
    let mut swapped = Client::connect(&node, "s", 640, 160);
    for i in 0..3 {
        swapped.send_swapped(i);
        let h = swapped.answer_of(i);
        assert_eq!(h.answer_status(), Some(AnswerStatus::Ok));
        assert_eq!(
            h.error_code,
            scv_client::protocol::WARNING_VIEWS_SWAPPED,
            "frame {i}: {}",
            h.message_text()
        );
        assert!(
            h.message_text().contains("exchanged"),
            "{}",
            h.message_text()
        );
    }
    // The status counts the warned answers and names the last one's code.
    let status = status_until(&node, "s", |s| s.frames_warned >= 3);
    assert_eq!(
        status.last_warning_code,
        scv_client::protocol::WARNING_VIEWS_SWAPPED
    );
    // The other camera is unaffected (a sequence of its own: answers carry every camera's).
    let h = client.round_trip(10, |_| {});
    assert_eq!(
        (h.answer_status(), h.error_code),
        (Some(AnswerStatus::Ok), 0)
    );
    let status = status_until(&node, "s", |s| s.frames_ok >= 5 && s.last_warning_code == 0);
    assert_eq!(status.frames_warned, 3, "{status:?}");
}

#[test]
fn an_invalid_frame_echoes_its_size_counts_as_invalid_and_leaves_the_warm_start_alone() {
    let domain = Domain::new("invalid-echo");
    let _daemon = daemon(
        &domain,
        &["s"],
        &["--warm-max-pause-ms", "60000", "--divergence-factor", "1e9"],
    );
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    assert_eq!(
        client.round_trip(0, |_| {}).start_kind(),
        Some(StartKind::Cold)
    );
    // An unknown flag bit (code 8): answered invalid with the frame's own width and height.
    let bad = client.round_trip(1, |h| h.flags |= 1 << 7);
    assert_eq!(bad.answer_status(), Some(AnswerStatus::InvalidFrame));
    assert_eq!((bad.error_code, bad.width, bad.height), (8, 96, 64));
    // A raw frame on a stream served without a calibration (code 12), named as such.
    let raw = client.round_trip(2, |h| h.flags |= scv_client::protocol::FLAG_RAW);
    assert_eq!(
        (raw.answer_status(), raw.error_code),
        (Some(AnswerStatus::InvalidFrame), 12)
    );
    assert!(
        raw.message_text().contains("without a calibration"),
        "{}",
        raw.message_text()
    );
    // Neither reached the engine: the next frame is warm, not "previous failed".
    let next = client.round_trip(3, |_| {});
    assert_eq!(
        (next.start_kind(), next.reset()),
        (Some(StartKind::Warm), Some(ResetReason::None))
    );
    let status = status_until(&node, "s", |s| s.frames_taken >= 4);
    assert_eq!(
        (
            status.frames_invalid,
            status.frames_failed,
            status.frames_ok
        ),
        (2, 0, 2)
    );
    assert_eq!(status.last_sequence, 3);
    // Latencies cover one status period: with no frames they read 0.
    let idle = status_until(&node, "s", |s| s.latency_p50_nanos == 0);
    assert_eq!((idle.compute_p50_nanos, idle.handoff_p50_nanos), (0, 0));
}

#[test]
fn a_camera_needs_a_slice_length_for_its_pairs() {
    // docs/protocol.md, "Sending a frame": iceoryx2's default maximum slice length is one
    // element, so a publisher that sets neither it nor a growing strategy cannot loan a pair.
    let domain = Domain::new("slice-len");
    let _daemon = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let _client = Client::connect(&node, "s", 96, 64);
    let service =
        scv_client::ipc::frames_service(&node, &stream("s"), scv_client::ipc::Open::Existing)
            .expect("frames service");
    let publisher = service.publisher_builder().create().expect("publisher");
    let err = publisher
        .loan_slice_uninit(2 * 96 * 64 * 3)
        .err()
        .expect("a default publisher cannot loan a pair");
    assert!(format!("{err:?}").contains("ExceedsMaxLoanSize"), "{err:?}");
}

/// Sends, from a raw publisher of its own, a 64x48 RGB frame whose header claims
/// `row_stride_bytes` per row, in a loan of the real 64x48 pair, with iceoryx2's element count
/// (the sample length a receiver sees) overwritten to match the claimed stride, as a hostile
/// camera can.
fn send_forged_length(
    publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, [u8], FrameHeader>,
    notifier: &iceoryx2::port::notifier::Notifier<ipc::Service>,
    sequence: u64,
    row_stride_bytes: u32,
) {
    let (width, height) = (64u32, 48u32);
    let loaned = 2 * (width * height * 3) as usize;
    let mut sample = publisher
        .loan_slice_uninit(loaned)
        .expect("loan")
        .write_from_fn(|i| (i % 251) as u8);
    *sample.user_header_mut() = FrameHeader {
        protocol_version: scv_client::protocol::PROTOCOL_VERSION,
        sequence,
        width,
        height,
        pixel_format: PixelFormat::Rgb8.to_wire(),
        row_stride_bytes,
        right_offset_bytes: u64::from(height) * u64::from(row_stride_bytes),
        send_time_nanos: monotonic_nanos(),
        ..FrameHeader::default()
    };
    let claimed = 2 * u64::from(height) * u64::from(row_stride_bytes);
    let header = std::ptr::from_ref(sample.header()).cast::<u64>().cast_mut();
    let words = std::mem::size_of_val(sample.header()) / 8;
    #[expect(
        unsafe_code,
        reason = "the test plays a hostile camera forging iceoryx2's header"
    )]
    // SAFETY: `header` points to the sample's iceoryx2 header, `words` whole u64 words long and
    // 8-byte aligned, in shared memory this publisher owns and nobody reads before `send` (the
    // pixels were written before, within the loan). The
    // element count is the one word equal to the loaned length (the node and port ids are
    // random 128-bit values, never that small).
    let forged = unsafe {
        let count = (0..words).find(|&i| header.add(i).read() == loaned as u64);
        count.map(|i| header.add(i).write(claimed)).is_some()
    };
    assert!(forged, "no element count of {loaned} in iceoryx2's header");
    assert_eq!(sample.payload().len() as u64, claimed);
    sample.send().expect("send");
    notifier
        .notify_with_custom_event_id(iceoryx2::prelude::EventId::new(
            scv_client::protocol::EVENT_FRAME_READY,
        ))
        .expect("notify");
}

#[test]
fn a_forged_sample_length_is_refused_not_read() {
    // docs/protocol.md, validation code 11: a sample's length is the sender's word; the daemon
    // checks it against the memory mapped for the sample before reading any of it.
    let domain = Domain::new("forged");
    let _daemon = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 64, 48);
    let s = stream("s");
    let service = scv_client::ipc::frames_service(&node, &s, scv_client::ipc::Open::Existing)
        .expect("frames service");
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(2 * 64 * 48 * 3)
        .max_loaned_samples(1)
        .create()
        .expect("publisher");
    let event = scv_client::ipc::frames_event(&node, &s, scv_client::ipc::Open::Existing)
        .expect("frames event");
    let notifier = event.notifier_builder().create().expect("notifier");
    // 1 MiB rows: 96 MiB claimed in an 18 KiB loan; 2 GiB rows: 192 GiB, far past any mapping.
    for (sequence, stride) in [(100, 1u32 << 20), (101, 1u32 << 31)] {
        send_forged_length(&publisher, &notifier, sequence, stride);
        let answer = client.answer_of(sequence);
        assert_eq!(answer.answer_status(), Some(AnswerStatus::InvalidFrame));
        assert_eq!(answer.error_code, 11, "{}", answer.message_text());
        assert!(
            answer.message_text().contains("mapped"),
            "{}",
            answer.message_text()
        );
    }
    // The daemon lives and serves on.
    client.round_trip_ok(0);
    let status = status_until(&node, "s", |s| s.frames_ok >= 1);
    assert_eq!(status.frames_invalid, 2);
}

#[test]
fn shared_memory_matches_the_documented_footprint() {
    // docs/protocol.md, the footprint table: a 640x480 RGB stream with one camera maps a
    // frames segment of 8.8 MiB, a disparity segment of 10.5 MiB, 19.3 MiB in all.
    let domain = Domain::new("footprint");
    let _daemon = daemon(&domain, &["s"], &["--initial-size", "640x480"]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 640, 480);
    client.round_trip_ok(0);
    let prefix = format!("{}_", domain.name);
    let mut sizes: Vec<u64> = std::fs::read_dir("/dev/shm")
        .expect("/dev/shm")
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .filter_map(|e| e.metadata().ok().map(|m| m.len()))
        .collect();
    sizes.sort_unstable();
    let mib = |bytes: u64| bytes as f64 / (1024.0 * 1024.0);
    let total = mib(sizes.iter().sum());
    let largest: Vec<f64> = sizes.iter().rev().take(2).map(|&b| mib(b)).collect();
    let near = |found: f64, documented: f64| (found - documented).abs() <= 0.05 * documented;
    assert!(
        near(largest[0], 10.5) && near(largest[1], 8.8) && near(total, 19.3),
        "segments {largest:?} MiB, {total:.1} MiB in all; docs/protocol.md says 10.5, 8.8, 19.3"
    );
}

/// Runs `program args` as user `nobody` (uid 65534) with `setpriv`; `None` when this test
/// process cannot switch users (not root, or no setpriv), and the caller skips.
fn as_nobody(
    domain: &Domain,
    program: &std::path::Path,
    args: &[&str],
) -> Option<std::process::Output> {
    let root =
        std::fs::metadata("/proc/self").map(|m| std::os::unix::fs::MetadataExt::uid(&m) == 0);
    if !root.unwrap_or(false) {
        return None;
    }
    std::process::Command::new("setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", "--"])
        .arg(program)
        .args(args)
        .env("SCV_DOMAIN", &domain.name)
        .stdin(std::process::Stdio::null())
        .output()
        .ok()
}

fn management_file_of(domain: &Domain) -> std::path::PathBuf {
    let files = scv_client::domain::management_files(&domain.name);
    assert_eq!(
        files.len(),
        1,
        "management files of {}: {files:?}",
        domain.name
    );
    files[0].clone()
}

#[test]
fn another_user_can_neither_break_nor_use_a_domain() {
    use std::os::unix::fs::PermissionsExt;
    let domain = Domain::new("perm");
    let _daemon = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    let file = management_file_of(&domain);
    let mode = std::fs::metadata(&file).expect("stat").permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "{}", file.display());
    // Another user can write nothing into the domain ...
    let script = format!("printf 0123456789abcdef > {}", file.display());
    let Some(write) = as_nobody(&domain, std::path::Path::new("sh"), &["-c", &script]) else {
        eprintln!("SKIPPED: switching to uid 65534 needs root and setpriv");
        return;
    };
    assert!(
        !write.status.success(),
        "uid 65534 wrote {}",
        file.display()
    );
    // ... and a client of theirs is told why it cannot join.
    let status = as_nobody(
        &domain,
        &scv_e2e::binary("scv"),
        &["status", "--stream", "s", "--timeout", "1"],
    )
    .expect("setpriv");
    let err = String::from_utf8_lossy(&status.stderr);
    assert!(!status.status.success());
    assert!(
        err.contains("belongs to another user") && err.contains("owned by uid 0"),
        "{err}"
    );
    // The owner's processes serve on, and a new node of theirs joins.
    client.round_trip_ok(0);
    let _late = domain.node("late");
}

#[test]
fn a_management_file_planted_by_another_user_is_refused_by_name() {
    let domain = Domain::new("planted");
    // Before any process of the domain runs, another user plants the file iceoryx2 would open.
    let path = format!(
        "{}/{}_9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.global_mgmt",
        scv_client::domain::SHM_DIR,
        domain.name
    );
    let script = format!("umask 0; printf 0123456789abcdef > {path}");
    let Some(plant) = as_nobody(&domain, std::path::Path::new("sh"), &["-c", &script]) else {
        eprintln!("SKIPPED: switching to uid 65534 needs root and setpriv");
        return;
    };
    assert!(plant.status.success(), "{plant:?}");
    assert_eq!(management_file_of(&domain).display().to_string(), path);
    let mut daemon = daemon(&domain, &["s"], &[]);
    let exit = daemon.wait_exit(LONG).expect("the daemon exits");
    assert!(!exit.success());
    let err = daemon.stderr();
    assert!(err.contains(&path) && err.contains("uid 65534"), "{err}");
}

#[test]
fn a_second_daemon_on_a_served_stream_names_the_first() {
    let domain = Domain::new("second");
    let first = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    client.round_trip_ok(0);
    status_until(&node, "s", |s| s.daemon_pid == first.pid());
    let mut second = daemon(&domain, &["s"], &[]);
    let exit = second.wait_exit(LONG).expect("the second daemon exits");
    assert!(!exit.success());
    let err = second.stderr();
    assert!(
        err.contains(&format!(
            "stream s is already served by scvd pid {}",
            first.pid()
        )),
        "{err}"
    );
    // The first one serves on.
    client.round_trip_ok(1);
}

#[test]
fn a_diverged_warm_start_is_recomputed_cold() {
    let domain = Domain::new("diverge");
    // Factor 0: every warm result counts as diverged.
    let _daemon = daemon(&domain, &["s"], &["--divergence-factor", "0"]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    assert_eq!(
        client.round_trip(0, |_| {}).reset(),
        Some(ResetReason::FirstFrame)
    );
    let h = client.round_trip(1, |_| {});
    assert_eq!(
        (h.start_kind(), h.reset()),
        (Some(StartKind::Cold), Some(ResetReason::Diverged))
    );
    assert_eq!(h.iterations, 2);
}

#[test]
fn killed_camera_and_subscriber_do_not_stall_the_daemon() {
    let domain = Domain::new("killcli");
    let daemon = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let scv = scv_e2e::binary("scv");
    let mut camera = synthetic_camera(&domain, "s", "128x96", "50", &[]);
    let mut watcher = Proc::spawn(&domain, "watch", &scv, &["watch", "--stream", "s"]);
    status_until(&node, "s", |s| s.frames_ok >= 5);
    assert!(
        wait_for(LONG, || watcher.stdout().lines().count() >= 3),
        "watcher saw nothing"
    );
    camera.kill9();
    watcher.kill9();
    // A new camera and subscriber are served as before.
    let mut client = Client::connect(&node, "s", 128, 96);
    for seq in 0..5 {
        let h = client.round_trip(seq, |_| {});
        assert_eq!(
            h.answer_status(),
            Some(AnswerStatus::Ok),
            "{}",
            h.message_text()
        );
    }
    drop(daemon);
}

/// Copies the complete service configurations of domain `from` into domain `to`'s names, marked
/// as still being written (`0600`) and ten seconds old: what a daemon of `to` SIGKILLed in the
/// middle of creating its services leaves behind.
fn plant_half_written_service_files(from: &Domain, to: &Domain) -> Vec<std::path::PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    let services = std::path::Path::new(scv_client::domain::ROOT_DIR).join("services");
    let mut planted = Vec::new();
    for entry in std::fs::read_dir(&services)
        .expect("services directory")
        .flatten()
    {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(hash) = name.strip_prefix(&format!("{}_", from.name)) else {
            continue;
        };
        let dest = services.join(format!("{}_{hash}", to.name));
        std::fs::copy(entry.path(), &dest).expect("copy");
        std::fs::set_permissions(&dest, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        let file = std::fs::File::options()
            .write(true)
            .open(&dest)
            .expect("open");
        file.set_modified(std::time::SystemTime::now() - Duration::from_secs(10))
            .expect("mtime");
        planted.push(dest);
    }
    assert!(
        !planted.is_empty(),
        "domain {} has no service files",
        from.name
    );
    planted
}

/// A daemon SIGKILLed while it creates its services (within milliseconds of its start) leaves
/// half-written service files: a static configuration still owner read-write (iceoryx2 makes it
/// read-only when complete), or a dynamic one still write-only. Every later daemon then failed
/// with `HangsInCreation` (or waited forever inside iceoryx2). Made here deterministically
/// ([`plant_half_written_service_files`]): a client (`scv status`) removes them when it creates
/// its node and answers at once; a daemon removes them and serves and answers.
#[test]
fn half_written_service_files_of_a_killed_daemon_do_not_brick_the_domain() {
    let source = Domain::new("creation-source");
    let mut first = daemon(&source, &["s"], &[]);
    assert!(
        wait_for(LONG, || first.stderr().contains("serving s")),
        "{}",
        first.stderr()
    );
    let client_domain = Domain::new("creation-client");
    let planted = plant_half_written_service_files(&source, &client_domain);
    let started = std::time::Instant::now();
    let mut status = Proc::spawn(
        &client_domain,
        "scv-status",
        &scv_e2e::binary("scv"),
        &["status", "--stream", "s", "--timeout", "1"],
    );
    status.wait_exit(LONG).expect("scv status hung");
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "scv status took {:?}",
        started.elapsed()
    );
    assert!(
        planted.iter().all(|p| !p.exists()),
        "scv status left the half-written files: {}",
        status.stderr()
    );

    let target = Domain::new("creation-target");
    let planted = plant_half_written_service_files(&source, &target);
    first.signal("INT");
    first
        .wait_exit(LONG)
        .expect("the first daemon ignored SIGINT");
    let mut next = daemon(&target, &["s"], &[]);
    assert!(
        wait_for(LONG, || next.stderr().contains("serving s")),
        "a daemon on a domain with half-written service files does not serve: {}",
        next.stderr()
    );
    assert!(planted.iter().all(|p| !p.exists()
        || p.metadata().is_ok_and(|m| {
            use std::os::unix::fs::PermissionsExt;
            m.permissions().mode() & 0o777 != 0o600
        })));
    let node = target.node("test");
    Client::connect(&node, "s", 96, 64).round_trip_ok(0);
    next.signal("INT");
    let exit = next.wait_exit(LONG).expect("the daemon ignored SIGINT");
    assert!(exit.success(), "{}", next.stderr());
}

#[test]
fn daemon_killed_and_restarted_clients_resume_by_themselves() {
    let domain = Domain::new("restart");
    let mut first = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    client.round_trip_ok(0);
    let first_pid = first.pid();
    first.kill9();
    let _second = daemon(&domain, &["s"], &[]);
    // The same camera and subscriber keep going; nothing reconnects by hand.
    let mut seq = 1;
    let mut answers = BTreeMap::new();
    let resumed = wait_for(LONG, || {
        client.send(seq);
        seq += 1;
        client
            .subscriber
            .wait(Duration::from_millis(200))
            .expect("wait");
        while let Some(h) = client.subscriber.receive_answer().expect("answer") {
            answers.insert(h.sequence, h);
        }
        while client
            .subscriber
            .receive_disparity()
            .expect("disparity")
            .is_some()
        {}
        answers
            .values()
            .any(|h| h.answer_status() == Some(AnswerStatus::Ok))
    });
    assert!(resumed, "no answer after the restart");
    for _ in 0..3 {
        let h = client.round_trip(seq, |_| {});
        seq += 1;
        assert_eq!(
            h.answer_status(),
            Some(AnswerStatus::Ok),
            "{}",
            h.message_text()
        );
    }
    let status = status_until(&node, "s", |s| s.daemon_pid != first_pid);
    assert!(status.frames_ok >= 4);
}

#[test]
fn frames_sent_to_a_killed_daemon_reach_nobody() {
    let domain = Domain::new("deadport");
    let mut first = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    client.round_trip_ok(0);
    first.kill9();
    first.wait_exit(LONG);
    // Within the camera's dead-node check period (50 ms) sends report no receiver.
    let killed = std::time::Instant::now();
    let mut seq = 1;
    let zero_after = loop {
        let sent = client.send_tracked(seq, |_| {});
        seq += 1;
        if sent.receivers == 0 {
            break killed.elapsed();
        }
        assert!(
            killed.elapsed() < Duration::from_secs(2),
            "still {} receivers",
            sent.receivers
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    assert!(zero_after < Duration::from_millis(500), "{zero_after:?}");
    // A new daemon receives and answers them again.
    let _second = daemon(&domain, &["s"], &[]);
    assert!(client.camera.wait_for_daemon(LONG));
    client.round_trip_ok(1000);
}

#[test]
fn a_signal_during_start_up_stops_the_daemon_cleanly() {
    // Mid start-up (the first line printed: the model is loaded, no stream yet) and right
    // after the "serving" line (before the daemon's first wait).
    for (delay_ms, after) in [(0, "network input scale"), (0, "serving"), (2, "serving")] {
        let domain = Domain::new("early");
        let mut daemon = daemon(&domain, &["s"], &[]);
        assert!(
            wait_for(LONG, || daemon.stderr().contains(after)),
            "no {after:?} line: {}",
            daemon.stderr()
        );
        std::thread::sleep(Duration::from_millis(delay_ms));
        daemon.signal("TERM");
        let exit = daemon.wait_exit(LONG).expect("daemon did not exit");
        // Killed by the signal before its handler existed, it would have no exit code.
        assert!(
            exit.success(),
            "after {after:?}: {exit:?}: {}",
            daemon.stderr()
        );
        let left: Vec<String> = std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    // (the domain's global management segment outlives every node)
                    .filter(|n| n.contains(&domain.name) && !n.ends_with("global_mgmt"))
                    .collect()
            })
            .unwrap_or_default();
        assert!(
            left.is_empty(),
            "after {after:?}: left in /dev/shm: {left:?}"
        );
    }
}

#[test]
fn sigterm_finishes_the_frame_in_flight_and_exits_zero() {
    for signal in ["TERM", "INT"] {
        let domain = Domain::new("sigterm");
        // Many cold iterations on a larger frame: the frame is in the engine
        // when the signal arrives.
        let mut daemon = daemon(&domain, &["s"], &["--cold-iters", "32"]);
        let node = domain.node("test");
        let mut client = Client::connect(&node, "s", 640, 480);
        let seq = client.send(0);
        let status = status_until(&node, "s", |s| s.frames_taken == 1);
        daemon.signal(signal);
        let h = client.answer_of(seq);
        assert_eq!(
            h.answer_status(),
            Some(AnswerStatus::Ok),
            "{signal}: {}",
            h.message_text()
        );
        let exit = daemon.wait_exit(LONG).expect("daemon did not exit");
        assert!(
            exit.success(),
            "{signal}: exit {exit:?}: {}",
            daemon.stderr()
        );
        let _ = status;
    }
}

#[test]
fn sigterm_then_sigcont_as_systemd_sends_them_stops_the_daemon() {
    // `systemctl stop` and GNU `timeout` follow SIGTERM with SIGCONT (for a stopped process).
    let domain = Domain::new("termcont");
    let mut daemon = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    client.round_trip_ok(0);
    let pid = daemon.pid().to_string();
    let sent = std::process::Command::new("sh")
        .args(["-c", "kill -TERM $0 && kill -CONT $0", &pid])
        .status()
        .expect("kill(1)");
    assert!(sent.success());
    let exit = daemon
        .wait_exit(Duration::from_secs(20))
        .expect("the daemon serves on after SIGTERM + SIGCONT");
    assert!(exit.success(), "exit {exit:?}: {}", daemon.stderr());
}

#[test]
fn one_daemon_serves_several_streams_independently() {
    let domain = Domain::new("multi");
    let _daemon = daemon(&domain, &["a", "b"], &[]);
    let node = domain.node("test");
    let mut a = Client::connect(&node, "a", 96, 64);
    let mut b = Client::connect(&node, "b", 64, 48);
    for seq in 0..4 {
        let ha = a.round_trip(seq, |_| {});
        let hb = b.round_trip(seq, |_| {});
        assert_eq!((ha.stream_name().as_str(), ha.width), ("a", 96));
        assert_eq!((hb.stream_name().as_str(), hb.width), ("b", 64));
        // Each stream has its own warm state.
        let expected = if seq == 0 {
            StartKind::Cold
        } else {
            StartKind::Warm
        };
        assert_eq!(ha.start_kind(), Some(expected));
        assert_eq!(hb.start_kind(), Some(expected));
    }
}

#[test]
fn scv_send_status_and_demo_work_end_to_end() {
    let domain = Domain::new("cli");
    let _daemon = daemon(&domain, &["cam0"], &[]);
    let scv = scv_e2e::binary("scv");
    let scene = SyntheticScene::new(96, 64);
    let (mut left, mut right) = (vec![0u8; 96 * 64 * 3], vec![0u8; 96 * 64 * 3]);
    scene.render(0, PixelFormat::Rgb8, 96 * 3, &mut left, &mut right);
    let (lp, rp, out) = (
        domain.dir.join("l.png"),
        domain.dir.join("r.png"),
        domain.dir.join("d.pfm"),
    );
    image::save_buffer(&lp, &left, 96, 64, image::ExtendedColorType::Rgb8).expect("png");
    image::save_buffer(&rp, &right, 96, 64, image::ExtendedColorType::Rgb8).expect("png");
    let args = [
        "send",
        "--left",
        lp.to_str().unwrap_or(""),
        "--right",
        rp.to_str().unwrap_or(""),
        "--output",
        out.to_str().unwrap_or(""),
    ];
    let mut send = Proc::spawn(&domain, "send", &scv, &args);
    let exit = send.wait_exit(LONG).expect("scv send hung");
    assert!(exit.success(), "{}{}", send.stdout(), send.stderr());
    let (w, h, d) = scv_client::pfm::read_pfm(&out).expect("pfm");
    assert_eq!((w, h, d.len()), (96, 64, 96 * 64));

    let mut status = Proc::spawn(&domain, "status", &scv, &["status"]);
    assert!(
        status.wait_exit(LONG).expect("scv status hung").success(),
        "{}",
        status.stderr()
    );
    assert!(
        status.stdout().contains("cam0: daemon pid"),
        "{}",
        status.stdout()
    );
    assert!(status.stdout().contains("ok 1"), "{}", status.stdout());

    // The demo, on its own domain: N frames, then exit 0; and Ctrl-C.
    let demo_domain = Domain::new("demo");
    let model = test_model();
    let model = model.to_str().unwrap_or("");
    let scvd = scv_e2e::binary("scvd");
    let mut demo = Proc::spawn(
        &demo_domain,
        "demo",
        &scvd,
        &[
            "demo",
            "--model",
            model,
            "--frames",
            "4",
            "--size",
            "96x64",
            "--rate",
            "20",
            "--cold-iters",
            "2",
            "--warm-iters",
            "1",
        ],
    );
    let exit = demo.wait_exit(LONG).expect("demo hung");
    assert!(exit.success(), "{}{}", demo.stdout(), demo.stderr());
    assert!(demo.stdout().contains("EPE"), "{}", demo.stdout());
    assert!(demo.stdout().contains("answered ok 4"), "{}", demo.stdout());
    let mut demo = Proc::spawn(
        &demo_domain,
        "demo-int",
        &scvd,
        &[
            "demo",
            "--model",
            model,
            "--seconds",
            "600",
            "--size",
            "96x64",
            "--rate",
            "20",
            "--cold-iters",
            "2",
            "--warm-iters",
            "1",
        ],
    );
    assert!(
        wait_for(LONG, || demo.stdout().contains("frame     2")),
        "{}",
        demo.stderr()
    );
    demo.signal("INT");
    let exit = demo.wait_exit(LONG).expect("demo ignored SIGINT");
    assert!(exit.success(), "{}{}", demo.stdout(), demo.stderr());
    assert!(demo.stdout().contains("unanswered 0"), "{}", demo.stdout());
}

/// The path of the client example `name` (client/python).
fn script(name: &str) -> String {
    scv_e2e::workspace_root()
        .join("client/python")
        .join(name)
        .display()
        .to_string()
}

#[test]
fn python_examples_publish_a_pair_and_subscribe_to_disparity() {
    let domain = Domain::new("python");
    let _daemon = daemon(&domain, &["cam0"], &[]);
    let node = domain.node("test");
    // Wait until the daemon serves the stream.
    drop(StreamSubscriber::connect(&node, &stream("cam0"), false, Some(LONG)).expect("served"));
    let python = scv_e2e::python();
    let sub_script = script("subscribe_disparity.py");
    let pub_script = script("publish_pair.py");
    let mut subscriber = Proc::spawn(
        &domain,
        "py-sub",
        &python,
        &[&sub_script, "--count", "2", "--timeout", "100"],
    );
    assert!(
        wait_for(LONG, || subscriber.stdout().contains("subscribed")),
        "{}",
        subscriber.stderr()
    );
    let mut publisher = Proc::spawn(&domain, "py-pub", &python, &[&pub_script, "--count", "2"]);
    let exit = publisher.wait_exit(LONG).expect("publisher hung");
    assert!(
        exit.success(),
        "{}{}",
        publisher.stdout(),
        publisher.stderr()
    );
    assert!(
        publisher.stdout().contains("to 1 daemon(s)"),
        "{}",
        publisher.stdout()
    );
    let exit = subscriber.wait_exit(LONG).expect("subscriber hung");
    assert!(
        exit.success(),
        "{}{}",
        subscriber.stdout(),
        subscriber.stderr()
    );
    let out = subscriber.stdout();
    assert!(out.contains("sequence 0 ok 128x96 cold"), "{out}");
    assert!(out.contains("sequence 1 ok 128x96 warm"), "{out}");
}

/// Short-lived cameras, one after another (more of them than the stream has camera slots,
/// `--max-cameras`): each sends one frame and exits, and every frame is answered. A camera
/// that dropped its publisher right after `send` lost its frame whenever the daemon had not
/// yet mapped its segment (3 of 5 before client/python/publish_pair.py waited for answers).
#[test]
fn short_lived_python_cameras_one_after_another_are_all_answered() {
    let domain = Domain::new("pyseq");
    let _daemon = daemon(&domain, &["cam0"], &[]);
    let node = domain.node("test");
    drop(StreamSubscriber::connect(&node, &stream("cam0"), false, Some(LONG)).expect("served"));
    let python = scv_e2e::python();
    let cameras = 2 * StreamQos::default().max_cameras + 1;
    let count = cameras.to_string();
    let subscriber = Proc::spawn(
        &domain,
        "py-sub",
        &python,
        &[
            &script("subscribe_disparity.py"),
            "--count",
            &count,
            "--timeout",
            "200",
        ],
    );
    assert!(
        wait_for(LONG, || subscriber.stdout().contains("subscribed")),
        "{}",
        subscriber.stderr()
    );
    for i in 0..cameras {
        let first = i.to_string();
        let mut camera = Proc::spawn(
            &domain,
            &format!("py-cam{i}"),
            &python,
            &[
                &script("publish_pair.py"),
                "--count",
                "1",
                "--first-sequence",
                &first,
            ],
        );
        let exit = camera.wait_exit(LONG).expect("camera hung");
        assert!(exit.success(), "{}{}", camera.stdout(), camera.stderr());
        let answered = format!("sequence {i} ok");
        assert!(
            wait_for(LONG, || subscriber.stdout().contains(&answered)),
            "camera {i} of {cameras} (one after another, {} slots) was not answered: {}\n{}",
            StreamQos::default().max_cameras,
            subscriber.stdout(),
            camera.stdout()
        );
    }
}

/// Whether every thread of process `pid` is stopped (SIGSTOP has taken
/// effect: `kill` returns before the threads actually stop).
fn all_threads_stopped(pid: u32) -> bool {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return false;
    };
    let mut any = false;
    for task in tasks.flatten() {
        let stat = std::fs::read_to_string(task.path().join("stat")).unwrap_or_default();
        // The state follows the command name, which is in parentheses.
        let state = stat
            .rsplit_once(')')
            .and_then(|(_, rest)| rest.split_whitespace().next());
        if !matches!(state, Some("T" | "t")) {
            return false;
        }
        any = true;
    }
    any
}

/// Stops `daemon` with SIGSTOP and waits until all its threads are stopped.
fn stop_daemon(daemon: &Proc) {
    daemon.signal("STOP");
    assert!(
        wait_for(LONG, || all_threads_stopped(daemon.pid())),
        "the daemon did not stop"
    );
}

#[test]
fn frames_overwritten_while_the_daemon_is_stopped_are_named_by_the_next_answer() {
    let domain = Domain::new("sigstop");
    // The default frames queue (`--frame-queue` not given).
    let daemon = daemon(&domain, &["s"], &[]);
    let queue = StreamQos::default().frame_queue as u64;
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 96, 64);
    let mut sent = BTreeMap::new();
    let mut answers = BTreeMap::new();

    // Frame 0 taken and answered: the daemon is idle and its queue empty.
    sent.insert(0, client.send_tracked(0, |_| {}));
    client.answers_until(&mut answers, |a| a.contains_key(&0));

    // While the daemon cannot run, the camera's queue keeps only the newest
    // `queue` frames; the older ones are overwritten (safe overflow).
    const SENT_WHILE_STOPPED: u64 = 6;
    stop_daemon(&daemon);
    for seq in 1..=SENT_WHILE_STOPPED {
        let s = client.send_tracked(seq, |_| {});
        assert_eq!(s.receivers, 1, "frame {seq} reached no daemon");
        sent.insert(seq, s);
    }
    daemon.signal("CONT");
    // The frames left in the queue are taken and answered (ok, or the older
    // one dropped: newest wins) before the next frame is sent, so the count
    // below does not depend on how fast the daemon resumes.
    let kept = SENT_WHILE_STOPPED - queue + 1..=SENT_WHILE_STOPPED;
    client.answers_until(&mut answers, |a| kept.clone().all(|s| a.contains_key(&s)));
    let last = SENT_WHILE_STOPPED + 1;
    sent.insert(last, client.send_tracked(last, |_| {}));
    client.answers_until(&mut answers, |a| a.contains_key(&last));

    // Every frame has exactly one outcome: one answer, or named overwritten
    // by the answer to the next frame the daemon took from this camera.
    let mut overwritten = Vec::new();
    for (seq, got) in &answers {
        assert_eq!(got.len(), 1, "frame {seq} answered {} times", got.len());
        let answer = &got[0];
        let mine = &sent[seq];
        assert!(
            mine.is_answered_by(answer),
            "frame {seq}: not this camera's answer"
        );
        assert!(
            matches!(
                answer.answer_status(),
                Some(AnswerStatus::Ok | AnswerStatus::Dropped)
            ),
            "frame {seq}: {:?} {}",
            answer.answer_status(),
            answer.message_text()
        );
        overwritten.extend(mine.overwritten_sequences(answer));
    }
    let expected_overwritten: Vec<u64> = (1..=SENT_WHILE_STOPPED - queue).collect();
    assert_eq!(overwritten, expected_overwritten);
    let answered: Vec<u64> = answers.keys().copied().collect();
    let mut expected_answered = vec![0];
    expected_answered.extend(kept.clone());
    expected_answered.push(last);
    assert_eq!(answered, expected_answered);
    assert_eq!(
        (answered.len() + overwritten.len()) as u64,
        sent.len() as u64,
        "a frame has no outcome"
    );
    // The deltas themselves: first frame 0, then the gap, then consecutive.
    let delta = |seq: u64| answers[&seq][0].taken_sequence_delta;
    assert_eq!(delta(0), 0);
    assert_eq!(
        u64::from(delta(*kept.start())),
        SENT_WHILE_STOPPED - queue + 1
    );
    for seq in kept.clone().skip(1).chain([last]) {
        assert_eq!(delta(seq), 1, "frame {seq}");
    }
    assert_eq!(answers[&last][0].answer_status(), Some(AnswerStatus::Ok));

    // The daemon's own count agrees.
    let status = status_until(&node, "s", |s| s.frames_taken == answered.len() as u64);
    assert_eq!(status.frames_overwritten, overwritten.len() as u64);
    assert_eq!(
        status.frames_ok + status.frames_dropped,
        answered.len() as u64
    );
    // SIGSTOP + SIGCONT is no termination request (epoll_wait's EINTR).
    assert!(
        !daemon.stderr().contains("signal received"),
        "{}",
        daemon.stderr()
    );
}

#[test]
fn an_overloaded_stream_stays_warm_when_the_daemon_drops_frames_itself() {
    // Frames arrive many times faster than the engine computes them: the daemon takes
    // every one and drops all but the newest (newest wins). Those drops are the daemon's own,
    // not a jump in the camera's sequence, so the next computed frame starts warm; only a real
    // jump between two frames the daemon took (a frame overwritten in the queue) resets it.
    const MAX_GAP: u64 = 2;
    let domain = Domain::new("overload");
    let _daemon = daemon(
        &domain,
        &["s"],
        &[
            "--cold-iters",
            "24",
            "--warm-iters",
            "24",
            "--initial-size",
            "640x480",
            "--warm-max-gap",
            "2",
            "--warm-max-pause-ms",
            "60000",
            "--divergence-factor",
            "1e9",
            "--no-keyframes",
        ],
    );
    let node = domain.node("test");
    let mut client = Client::connect(&node, "s", 640, 480);
    let mut answers = BTreeMap::new();
    client.send(0);
    client.answers_until(&mut answers, |a| a.contains_key(&0));
    // Bursts of copied frames 1 ms apart (the engine needs some 100 times longer per frame,
    // and a copy is some 1000 times cheaper than a frame's compute), until one computed
    // frame followed more than MAX_GAP of the daemon's own drops. Sequence steps above MAX_GAP
    // (frames overwritten in the queue, if the receiver was starved) are allowed and checked.
    let mut sent = 0;
    let mut warm_after_own_drops = 0;
    for _burst in 0..10 {
        for _ in 0..20 {
            sent += 1;
            client.send_cached(sent);
            std::thread::sleep(Duration::from_millis(1));
        }
        // Every frame is answered or named overwritten by a later answer's delta (the last
        // frame sent is the newest, never overwritten).
        client.answers_until(&mut answers, |a| {
            let overwritten: u64 = a
                .values()
                .map(|h| u64::from(h[0].taken_sequence_delta.saturating_sub(1)))
                .sum();
            a.len() as u64 + overwritten == sent + 1
        });
        warm_after_own_drops = 0;
        let mut previous_ok: Option<u64> = None;
        for (&seq, got) in &answers {
            assert_eq!(got.len(), 1, "frame {seq} answered {} times", got.len());
            let h = &got[0];
            if h.answer_status() != Some(AnswerStatus::Ok) {
                assert_eq!(
                    h.answer_status(),
                    Some(AnswerStatus::Dropped),
                    "frame {seq}"
                );
                continue;
            }
            if let Some(prev) = previous_ok {
                // The largest step of the camera's sequence between frames the daemon took
                // since the engine's last frame decides.
                let step = answers
                    .range(prev + 1..=seq)
                    .map(|(_, h)| u64::from(h[0].taken_sequence_delta))
                    .max()
                    .unwrap_or(0);
                let expected = if step > MAX_GAP {
                    (Some(StartKind::Cold), Some(ResetReason::SequenceGap))
                } else {
                    (Some(StartKind::Warm), Some(ResetReason::None))
                };
                assert_eq!(
                    (h.start_kind(), h.reset()),
                    expected,
                    "frame {seq} (previous computed {prev}, largest step {step})"
                );
                if step <= MAX_GAP && seq - prev > MAX_GAP {
                    warm_after_own_drops += 1;
                }
            }
            previous_ok = Some(seq);
        }
        if warm_after_own_drops > 0 {
            break;
        }
    }
    assert!(
        warm_after_own_drops > 0,
        "no computed frame followed more than {MAX_GAP} frames the daemon dropped itself: {:?}",
        answers
            .iter()
            .map(|(s, h)| (*s, h[0].answer_status(), h[0].taken_sequence_delta))
            .collect::<Vec<_>>()
    );
}

/// The number after `key` in `text` (`key 12`), if any.
fn number_after(text: &str, key: &str) -> Option<u64> {
    let rest = &text[text.find(key)? + key.len()..];
    let digits: String = rest
        .trim_start()
        .chars()
        .take_while(char::is_ascii_digit)
        .collect();
    digits.parse().ok()
}

#[test]
fn scv_stream_accounts_for_frames_overwritten_while_the_daemon_is_stopped() {
    let domain = Domain::new("stopcli");
    let daemon = daemon(&domain, &["s"], &[]);
    let node = domain.node("test");
    drop(StreamSubscriber::connect(&node, &stream("s"), false, Some(LONG)).expect("served"));
    let mut camera = synthetic_camera(
        &domain,
        "s",
        "96x64",
        "30",
        &["--frames", "45", "--wait", "120"],
    );
    status_until(&node, "s", |s| s.frames_ok >= 2);
    // Stopped for a while (shorter than the session's 10 s answer timeout),
    // the camera keeps sending into its queue of 2.
    stop_daemon(&daemon);
    std::thread::sleep(Duration::from_secs(3));
    daemon.signal("CONT");
    let exit = camera.wait_exit(LONG).expect("scv stream hung");
    let out = camera.stdout();
    assert!(exit.success(), "{out}{}", camera.stderr());
    let field =
        |key: &str| number_after(&out, key).unwrap_or_else(|| panic!("no {key:?} in {out}"));
    let sent = field("frames sent");
    let accounted = field("(to no daemon:")
        + field("answered ok")
        + field("dropped")
        + field("invalid")
        + field("failed")
        + field("overwritten in the queue")
        + field("unanswered");
    assert_eq!(sent, 45, "{out}");
    assert_eq!(accounted, sent, "{out}");
    assert_eq!(field("unanswered"), 0, "{out}");
    assert_eq!(field("(to no daemon:"), 0, "{out}");
    let status = status_until(&node, "s", |s| {
        s.frames_taken == sent - field("overwritten in the queue")
    });
    assert_eq!(
        status.frames_overwritten,
        field("overwritten in the queue"),
        "{out}"
    );
    assert!(
        status.frames_overwritten > 0,
        "the camera sent fewer than 3 frames in the 3 s the daemon was stopped: {out}"
    );
    assert!(
        !daemon.stderr().contains("signal received"),
        "{}",
        daemon.stderr()
    );
}

/// CPU time of the thread of process `pid` named `name`, in nanoseconds
/// (`/proc/PID/task/TID/schedstat`).
fn thread_cpu_nanos(pid: u32, name: &str) -> Option<u64> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).ok()?;
    for task in tasks.flatten() {
        let comm = std::fs::read_to_string(task.path().join("comm")).unwrap_or_default();
        if comm.trim() == name {
            let stat = std::fs::read_to_string(task.path().join("schedstat")).ok()?;
            return stat.split_whitespace().next()?.parse().ok();
        }
    }
    None
}

/// CPU time of every thread of process `pid`, in nanoseconds.
fn process_cpu_nanos(pid: u32) -> u64 {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return 0;
    };
    tasks
        .flatten()
        .filter_map(|task| {
            let stat = std::fs::read_to_string(task.path().join("schedstat")).ok()?;
            stat.split_whitespace().next()?.parse::<u64>().ok()
        })
        .sum()
}

#[test]
fn the_receiver_spins_only_around_a_steady_cameras_frames_and_an_idle_daemon_sleeps() {
    let domain = Domain::new("spin");
    // The default --spin-us (250 us per predicted frame); slow status ticks.
    let daemon = daemon(&domain, &["s"], &["--status-period-ms", "1000"]);
    let node = domain.node("test");
    let frames = 40;
    let before = {
        assert!(
            wait_for(LONG, || thread_cpu_nanos(daemon.pid(), "scv-rx-s")
                .is_some()),
            "no receiver thread"
        );
        thread_cpu_nanos(daemon.pid(), "scv-rx-s").unwrap_or(0)
    };
    let frames_arg = frames.to_string();
    let mut camera = synthetic_camera(&domain, "s", "128x96", "40", &["--frames", &frames_arg]);
    let exit = camera.wait_exit(LONG).expect("camera hung");
    assert!(exit.success(), "{}{}", camera.stdout(), camera.stderr());
    status_until(&node, "s", |s| s.frames_taken >= frames);
    let streaming = thread_cpu_nanos(daemon.pid(), "scv-rx-s").unwrap_or(0) - before;
    eprintln!(
        "receiver CPU: {} us per frame while streaming",
        streaming / frames / 1000
    );
    // A steady 40 fps camera: the receiver may spin up to 250 us per frame
    // (plus taking and checking the frame); a spin that never ended would
    // take the whole second.
    assert!(
        streaming < frames * 1_500_000,
        "the receiver used {} ms of CPU for {frames} frames",
        streaming / 1_000_000
    );
    // The camera stopped: nothing is predicted any more, the daemon sleeps.
    std::thread::sleep(Duration::from_millis(200));
    let idle_start = process_cpu_nanos(daemon.pid());
    std::thread::sleep(Duration::from_millis(1500));
    let idle = process_cpu_nanos(daemon.pid()) - idle_start;
    eprintln!("idle daemon CPU: {} us in 1.5 s", idle / 1000);
    assert!(
        idle < 30_000_000,
        "the idle daemon used {} ms of CPU in 1.5 s",
        idle / 1_000_000
    );
    drop(daemon);
}
