//! A camera-and-subscriber session: sends frames from a [`FrameSource`] at
//! a rate, receives every answer, and summarises latency, drops and EPE.
//! Used by `scv stream`, `scv send` and `scvd demo`.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

use crate::clock::monotonic_nanos;
use crate::images::ImagePair;
use crate::ipc::{Camera, FrameSpec, IpcError, Sent, StreamSubscriber};
use crate::protocol::{AnswerStatus, DisparityHeader, PixelFormat, StreamName};
use crate::stats::percentile;
use crate::synthetic::{SyntheticScene, end_point_error};

/// Where frames come from.
#[derive(Debug, Clone)]
pub enum FrameSource {
    /// The built-in moving scene (frame index = sequence number).
    Synthetic {
        /// The scene.
        scene: SyntheticScene,
        /// Pixel format sent.
        format: PixelFormat,
    },
    /// Decoded pairs, replayed in order and looped.
    Pairs(Vec<ImagePair>),
}

impl FrameSource {
    /// The frame size of frame `index`.
    pub fn spec(&self, index: u64) -> Option<FrameSpec> {
        match self {
            Self::Synthetic { scene, format } => {
                Some(FrameSpec::packed(scene.width(), scene.height(), *format))
            }
            Self::Pairs(pairs) => {
                let pair = pairs.get((index as usize).checked_rem(pairs.len())?)?;
                Some(FrameSpec::packed(
                    pair.width,
                    pair.height,
                    pair.pixel_format,
                ))
            }
        }
    }

    /// Writes frame `index` into the loaned images.
    fn fill(&self, index: u64, spec: &FrameSpec, left: &mut [u8], right: &mut [u8]) {
        match self {
            Self::Synthetic { scene, format } => {
                scene.render(index, *format, spec.row_stride_bytes as usize, left, right);
            }
            Self::Pairs(pairs) => {
                if let Some(pair) = pairs.get(index as usize % pairs.len().max(1)) {
                    left.copy_from_slice(&pair.left);
                    right.copy_from_slice(&pair.right);
                }
            }
        }
    }

    /// Writes the ground truth of frame `index` into `out`; false if unknown.
    fn ground_truth(&self, index: u64, out: &mut Vec<f32>) -> bool {
        match self {
            Self::Synthetic { scene, .. } => {
                out.resize(scene.width() as usize * scene.height() as usize, 0.0);
                scene.ground_truth(index, out);
                true
            }
            Self::Pairs(pairs) => match pairs
                .get(index as usize % pairs.len().max(1))
                .and_then(|p| p.ground_truth.as_ref())
            {
                Some(gt) => {
                    out.clear();
                    out.extend_from_slice(gt);
                    true
                }
                None => false,
            },
        }
    }
}

/// How a session runs.
#[derive(Debug, Clone)]
pub struct SessionOptions {
    /// Frames per second (0: send the next frame as soon as the previous is answered).
    pub rate_hz: f64,
    /// Stop after this many frames (None: until `duration` or the stop flag).
    pub frames: Option<u64>,
    /// Stop sending after this long.
    pub duration: Option<Duration>,
    /// How long to wait for the daemon to serve the stream.
    pub wait_for_daemon: Duration,
    /// After the last frame, how long to wait for its answers.
    pub answer_timeout: Duration,
    /// Set the reset flag on the first frame.
    pub reset_first: bool,
}

/// One answered frame, as the session saw it.
#[derive(Debug, Clone, Copy)]
pub struct FrameReport {
    /// The answer header.
    pub header: DisparityHeader,
    /// Capture -> answer received here, nanoseconds.
    pub end_to_end_nanos: u64,
    /// EPE against ground truth, when known and the disparity was received.
    pub epe_px: Option<f64>,
}

/// Totals of a session.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// Frames sent.
    pub sent: u64,
    /// Frames sent while no daemon subscribed (lost by definition).
    pub sent_unreceived: u64,
    /// Answers by status.
    pub ok: u64,
    /// Dropped answers (newest wins).
    pub dropped: u64,
    /// Invalid-frame answers.
    pub invalid: u64,
    /// Engine-error answers.
    pub failed: u64,
    /// Frames overwritten in the daemon's frames queue before it took them
    /// (newest wins), identified by a later answer's
    /// `taken_sequence_delta`; they get no answer of their own.
    pub overwritten: u64,
    /// Frames a daemon received that got no outcome before the timeout
    /// (0 while the daemon is alive).
    pub unanswered: u64,
    /// End-to-end latency of ok frames (capture -> answer here), ns.
    pub end_to_end_nanos: Vec<u64>,
    /// Engine compute of ok frames, ns.
    pub compute_nanos: Vec<u64>,
    /// End-to-end minus compute of ok frames, ns.
    pub overhead_nanos: Vec<u64>,
    /// EPE of frames with ground truth, px.
    pub epe_px: Vec<f64>,
    /// Warm ok frames.
    pub warm: u64,
    /// Ok frames whose answer carried a warning (`error_code` 201, 202: the views look
    /// exchanged, one view shows no texture), and the last warning's message.
    pub warned: u64,
    /// The last warning's message.
    pub last_warning: Option<String>,
}

impl Summary {
    /// Frames with a known outcome or loss: `ok + dropped + invalid +
    /// failed + overwritten + sent_unreceived + unanswered`. Equals
    /// [`Summary::sent`] after [`run_session`] returns (every frame sent is
    /// counted exactly once).
    pub fn accounted(&self) -> u64 {
        self.ok
            + self.dropped
            + self.invalid
            + self.failed
            + self.overwritten
            + self.sent_unreceived
            + self.unanswered
    }

    /// A multi-line human summary.
    pub fn render(&self) -> String {
        let p = |v: &[u64], q: f64| {
            let mut v = v.to_vec();
            percentile(&mut v, q).map_or("-".to_owned(), |n| format!("{:.2} ms", n as f64 / 1e6))
        };
        let pu = |v: &[u64], q: f64| {
            let mut v = v.to_vec();
            percentile(&mut v, q).map_or("-".to_owned(), |n| format!("{:.1} us", n as f64 / 1e3))
        };
        let epe = if self.epe_px.is_empty() {
            "n/a (no ground truth)".to_owned()
        } else {
            format!(
                "{:.3} px mean over {} frames",
                self.epe_px.iter().sum::<f64>() / self.epe_px.len() as f64,
                self.epe_px.len()
            )
        };
        let warnings = match &self.last_warning {
            Some(message) => format!(
                "\n{} ok answers carried a warning, the last: {message}",
                self.warned
            ),
            None => String::new(),
        };
        format!(
            "frames sent {} (to no daemon: {}), answered ok {} (warm {}), dropped {}, invalid {}, failed {}, overwritten in the queue {}, unanswered {}\n\
             latency capture->disparity p50 {} p99 {}; compute p50 {}; latency minus compute p50 {} p99 {}\n\
             EPE {}{}",
            self.sent,
            self.sent_unreceived,
            self.ok,
            self.warm,
            self.dropped,
            self.invalid,
            self.failed,
            self.overwritten,
            self.unanswered,
            p(&self.end_to_end_nanos, 50.0),
            p(&self.end_to_end_nanos, 99.0),
            p(&self.compute_nanos, 50.0),
            pu(&self.overhead_nanos, 50.0),
            pu(&self.overhead_nanos, 99.0),
            epe,
            warnings
        )
    }
}

/// Session failures.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    /// iceoryx2 failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The source has no frames.
    #[error("the frame source is empty")]
    EmptySource,
}

/// Runs a session on `stream`; `on_answer` sees every answer as it arrives.
/// Returns when the frames are sent and answered, the duration passed, or
/// `stop` is set.
pub fn run_session<S: Service>(
    node: &Node<S>,
    stream: &StreamName,
    source: &FrameSource,
    options: &SessionOptions,
    stop: &AtomicBool,
    mut on_answer: impl FnMut(&FrameReport),
) -> Result<Summary, SessionError> {
    let first = source.spec(0).ok_or(SessionError::EmptySource)?;
    let subscriber = StreamSubscriber::connect(node, stream, true, Some(options.wait_for_daemon))?;
    let mut camera = Camera::connect(
        node,
        stream,
        first.pair_bytes(),
        Some(options.wait_for_daemon),
    )?;
    // Frames sent before the daemon subscribes would reach nobody.
    camera.wait_for_daemon(options.wait_for_daemon);
    let mut summary = Summary::default();
    // Frames a daemon received and that await their outcome.
    let mut outstanding = Ledger::default();
    let mut ground_truth = Vec::new();
    let period = (options.rate_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / options.rate_hz));
    let started = Instant::now();
    let mut next_send = Instant::now();
    let mut index: u64 = 0;
    let mut last_answer = Instant::now();
    loop {
        let sending = !stop.load(Ordering::SeqCst)
            && options.frames.is_none_or(|n| index < n)
            && options.duration.is_none_or(|d| started.elapsed() < d);
        if !sending && (outstanding.is_empty() || last_answer.elapsed() > options.answer_timeout) {
            break;
        }
        let now = Instant::now();
        let may_send = sending && now >= next_send && (period.is_some() || outstanding.is_empty());
        if may_send {
            let spec = source.spec(index).ok_or(SessionError::EmptySource)?;
            let mut frame = camera.loan(&spec)?;
            if index == 0 && options.reset_first {
                frame.header_mut().flags |= crate::protocol::FLAG_RESET_WARM_START;
            }
            {
                let (left, right) = frame.images_mut();
                source.fill(index, &spec, left, right);
            }
            let sent = camera.send(frame, monotonic_nanos())?;
            summary.sent += 1;
            if sent.receivers == 0 {
                summary.sent_unreceived += 1;
            } else {
                outstanding.insert(sent);
            }
            if outstanding.len() == 1 {
                last_answer = Instant::now();
            }
            index += 1;
            next_send = match period {
                Some(p) => (next_send + p).max(now),
                None => now,
            };
        } else {
            let wait = if sending && period.is_some() {
                next_send.saturating_duration_since(now)
            } else {
                Duration::from_millis(50)
            };
            subscriber.wait(wait.max(Duration::from_micros(50)))?;
        }
        // Answers are taken after every send and every wake-up, so a camera
        // that cannot keep its rate still sees its answers when they come.
        // Answers first (every frame), then the newest disparity (for EPE).
        let mut answered = Vec::new();
        while let Some(header) = subscriber.receive_answer()? {
            let received = monotonic_nanos();
            let Some(overwritten) = outstanding.settle(&header) else {
                continue; // not ours (another camera) or already answered
            };
            summary.overwritten += overwritten;
            last_answer = Instant::now();
            let report = FrameReport {
                header,
                end_to_end_nanos: received.saturating_sub(header.capture_time_nanos),
                epe_px: None,
            };
            match header.answer_status() {
                Some(AnswerStatus::Ok) => {
                    summary.ok += 1;
                    summary.end_to_end_nanos.push(report.end_to_end_nanos);
                    summary.compute_nanos.push(header.compute_nanos);
                    summary
                        .overhead_nanos
                        .push(report.end_to_end_nanos.saturating_sub(header.compute_nanos));
                    if header.start == crate::protocol::StartKind::Warm as u32 {
                        summary.warm += 1;
                    }
                    if header.error_code != 0 {
                        summary.warned += 1;
                        summary.last_warning = Some(header.message_text());
                    }
                }
                Some(AnswerStatus::Dropped) => summary.dropped += 1,
                Some(AnswerStatus::InvalidFrame) => summary.invalid += 1,
                Some(AnswerStatus::EngineError) | None => summary.failed += 1,
            }
            answered.push(report);
        }
        let mut epe_by_sequence = BTreeMap::new();
        while let Some(sample) = subscriber.receive_disparity()? {
            let header = *sample.user_header();
            // The frame index of a sequence is only known while outstanding
            // or just answered; this session sends index == sequence offset.
            let index = header
                .sequence
                .wrapping_sub(camera_first_sequence(&camera, summary.sent));
            if source.ground_truth(index, &mut ground_truth)
                && let Some(epe) =
                    end_point_error(sample.payload(), &ground_truth, header.width as usize)
            {
                epe_by_sequence.insert(header.sequence, epe);
            }
        }
        for mut report in answered {
            report.epe_px = epe_by_sequence.get(&report.header.sequence).copied();
            if let Some(epe) = report.epe_px {
                summary.epe_px.push(epe);
            }
            on_answer(&report);
        }
    }
    summary.unanswered = outstanding.len() as u64;
    Ok(summary)
}

/// The frames of a session that a daemon received and that await their
/// outcome, by sequence.
#[derive(Debug, Default)]
struct Ledger {
    frames: BTreeMap<u64, Sent>,
}

impl Ledger {
    fn insert(&mut self, sent: Sent) {
        self.frames.insert(sent.sequence, sent);
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Settles the frame `answer` answers, and every waiting frame it
    /// reports as overwritten in the frames queue. Returns `None` when the
    /// answer is not to a waiting frame of this session (another camera's,
    /// or a repeat), else the number of frames settled as overwritten.
    fn settle(&mut self, answer: &DisparityHeader) -> Option<u64> {
        let sent = self.frames.get(&answer.sequence)?;
        if !sent.is_answered_by(answer) {
            return None;
        }
        let overwritten = sent.overwritten_sequences(answer);
        self.frames.remove(&answer.sequence);
        let mut count = 0;
        while let Some(sequence) = self
            .frames
            .range(overwritten.clone())
            .next()
            .map(|(s, _)| *s)
        {
            self.frames.remove(&sequence);
            count += 1;
        }
        Some(count)
    }
}

/// Sequence number of the session's first frame (sequences are assigned
/// consecutively from the camera's start).
fn camera_first_sequence<S: Service>(camera: &Camera<S>, sent: u64) -> u64 {
    camera.next_sequence().wrapping_sub(sent)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_summary_counts_and_shows_warnings() {
        let quiet = Summary::default().render();
        assert!(!quiet.contains("warning"), "{quiet}");
        let s = Summary {
            ok: 3,
            warned: 2,
            last_warning: Some("no consistent match: left and right look exchanged".into()),
            ..Summary::default()
        };
        let text = s.render();
        assert!(
            text.contains("2 ok answers carried a warning, the last: no consistent match"),
            "{text}"
        );
    }

    fn sent(sequence: u64) -> Sent {
        Sent {
            sequence,
            receivers: 1,
            send_time_nanos: 1_000 + sequence,
        }
    }

    fn answer(sequence: u64, taken_sequence_delta: u32) -> DisparityHeader {
        DisparityHeader {
            sequence,
            frame_send_time_nanos: 1_000 + sequence,
            taken_sequence_delta,
            ..DisparityHeader::default()
        }
    }

    #[test]
    fn an_answer_settles_its_frame_and_the_overwritten_ones_below_it() {
        let mut ledger = Ledger::default();
        for sequence in 0..8 {
            ledger.insert(sent(sequence));
        }
        assert_eq!(ledger.settle(&answer(0, 0)), Some(0));
        // 1..=4 overwritten in the queue, 5 taken.
        assert_eq!(ledger.settle(&answer(5, 5)), Some(4));
        assert_eq!(ledger.settle(&answer(6, 1)), Some(0));
        // A repeat, and an answer to another camera's frame 7 (another send
        // time) with a large delta, settle nothing.
        assert_eq!(ledger.settle(&answer(6, 1)), None);
        let other = DisparityHeader {
            frame_send_time_nanos: 1,
            ..answer(7, 7)
        };
        assert_eq!(ledger.settle(&other), None);
        assert_eq!(ledger.len(), 1);
        assert_eq!(ledger.settle(&answer(7, 1)), Some(0));
        assert!(ledger.is_empty());
    }

    #[test]
    fn frames_answered_out_of_order_are_not_counted_twice() {
        let mut ledger = Ledger::default();
        for sequence in [10, 11, 12, 13] {
            ledger.insert(sent(sequence));
        }
        // 12 dropped (answered) before 11 is published; 13 reports 12 and
        // 11 as taken (delta 1), 10 too.
        assert_eq!(ledger.settle(&answer(10, 0)), Some(0));
        assert_eq!(ledger.settle(&answer(12, 1)), Some(0));
        assert_eq!(ledger.settle(&answer(11, 1)), Some(0));
        assert_eq!(ledger.settle(&answer(13, 1)), Some(0));
        assert!(ledger.is_empty());
    }
}
