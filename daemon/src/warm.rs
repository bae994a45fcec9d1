//! The warm-start policy of a stream, per camera: whether a frame starts warm, cold (and why),
//! or as a keyframe, and what the daemon learns from each computed frame.
//!
//! A keyframe bounds the age of a warm state: the frame is computed warm and cold, the result
//! the frame's features support better is published (and its state kept), and the mean
//! difference between the two (full-resolution pixels) is the drift the warm start accumulated. The keyframe interval adapts to it: it halves (down to
//! [`WarmConfig::keyframe_min_frames`]) when the drift exceeds [`WarmConfig::drift_limit_px`]
//! and doubles (up to [`WarmConfig::keyframe_max_frames`]) when it is at most half of it.
//!
//! Every camera of a stream has its own [`CameraWarm`]: its own tracker, keyframe interval,
//! divergence reference, match verdict and (while another camera uses the engine) its own saved
//! engine state.

use std::time::Duration;

use scv_client::protocol::ResetReason;
use scv_kernels::match_check::{MatchCheck, texture_px};
use scv_kernels::{Engine, ImageRef, WarmState};

/// How a stream warm-starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarmConfig {
    /// Whether warm starts are used at all.
    pub enabled: bool,
    /// Reset when the camera's sequence jumped by more than this between two frames the daemon
    /// took since the state's frame.
    pub max_sequence_gap: u64,
    /// Reset when capture times are further apart than this.
    pub max_pause: Duration,
    /// A warm frame whose final residual exceeds this factor times the camera's typical cold
    /// final residual is recomputed cold.
    pub divergence_factor: f32,
    /// The first keyframe interval (warm frames between two cold ones) and the shortest.
    pub keyframe_min_frames: u32,
    /// The longest keyframe interval; 0 turns keyframes off.
    pub keyframe_max_frames: u32,
    /// Mean |warm - cold| of a keyframe (full-resolution px) above which the interval halves.
    pub drift_limit_px: f32,
}

impl Default for WarmConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            max_sequence_gap: 4,
            max_pause: Duration::from_millis(1000),
            divergence_factor: 4.0,
            keyframe_min_frames: 16,
            keyframe_max_frames: 128,
            drift_limit_px: 0.1,
        }
    }
}

/// The keyframe flags of `scvd serve` and `scvd infer`.
#[derive(Debug, Clone, clap::Args)]
pub struct KeyframeArgs {
    /// Frames between two keyframes at first and at least: a keyframe is computed warm and
    /// cold, publishes the result the frame's features support better and measures the warm
    /// start's drift (mean |warm - cold|).
    #[arg(long, value_name = "FRAMES", default_value_t = 16)]
    pub warm_keyframe_min: u32,
    /// Frames between two keyframes at most: the interval doubles while the drift stays
    /// within half of `--warm-drift-limit-px` and halves when it exceeds it.
    #[arg(long, value_name = "FRAMES", default_value_t = 128)]
    pub warm_keyframe_max: u32,
    /// Keyframe drift (mean |warm - cold|, full-resolution px) above which keyframes come
    /// twice as often.
    #[arg(long, value_name = "PX", default_value_t = 0.1)]
    pub warm_drift_limit_px: f32,
    /// No keyframes: a warm state lives until a reset reason ends it.
    #[arg(long)]
    pub no_keyframes: bool,
}

impl KeyframeArgs {
    /// The keyframe part of a [`WarmConfig`] (the rest at its defaults).
    pub fn config(&self) -> WarmConfig {
        let min = self.warm_keyframe_min.max(1);
        WarmConfig {
            keyframe_min_frames: min,
            keyframe_max_frames: if self.no_keyframes {
                0
            } else {
                self.warm_keyframe_max.max(min)
            },
            drift_limit_px: self.warm_drift_limit_px,
            ..WarmConfig::default()
        }
    }
}

/// The facts about a frame the policy looks at.
#[derive(Debug, Clone, Copy)]
pub struct FrameFacts {
    pub sequence: u64,
    /// The largest sequence step between two frames the daemon took from the camera since the
    /// state's frame.
    pub max_sequence_step: u64,
    pub width: u32,
    pub height: u32,
    pub capture_time_nanos: u64,
    pub reset_flag: bool,
    pub new_camera: bool,
}

/// What to run for a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Plan {
    /// From the camera's previous state.
    Warm,
    /// Warm and cold both; the better supported result is published (the cold one with
    /// [`ResetReason::Keyframe`]).
    Keyframe,
    /// Cold, for this reason.
    Cold(ResetReason),
}

/// A set-up fault the matches point at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatchWarning {
    /// Most textured pixels match better at negative disparities: left and right exchanged.
    ViewsSwapped,
    /// Nearly every pixel's candidates correlate alike: a view without texture.
    NoTexture,
}

/// Of the textured sampled pixels, the fraction matching better at negative disparities above
/// which the views count as exchanged (a rectified pair gives about 0.1 or less).
pub const SWAPPED_NEGATIVE_FRACTION: f32 = 0.5;
/// The less textured view's texture over the other's below which one view counts as showing
/// nothing (a rectified pair's views show about the same texture: 0.8-1).
pub const NO_TEXTURE_RATIO: f32 = 0.3;
/// Fewest sampled pixels a verdict needs.
pub const MIN_SAMPLED_PIXELS: usize = 64;

impl MatchWarning {
    /// The verdict on a frame's [`MatchCheck`], if any.
    pub fn from_check(check: &MatchCheck) -> Option<Self> {
        if check.sampled_pixels < MIN_SAMPLED_PIXELS {
            return None;
        }
        if check.texture_ratio < NO_TEXTURE_RATIO {
            Some(Self::NoTexture)
        } else if check.negative_fraction > SWAPPED_NEGATIVE_FRACTION {
            Some(Self::ViewsSwapped)
        } else {
            None
        }
    }

    /// The warning code an `ok` answer carries in `error_code` (docs/protocol.md).
    pub fn code(self) -> u32 {
        match self {
            Self::ViewsSwapped => scv_client::protocol::WARNING_VIEWS_SWAPPED,
            Self::NoTexture => scv_client::protocol::WARNING_NO_TEXTURE,
        }
    }

    /// What the answer's message and the log say (within the header's 128 bytes).
    pub fn message(self, check: &MatchCheck) -> String {
        match self {
            Self::ViewsSwapped => format!(
                "no consistent match: left and right look exchanged ({:.0}% of textured pixels \
                 match at negative disparities)",
                100.0 * check.negative_fraction
            ),
            Self::NoTexture => format!(
                "no consistent match: one view shows {:.0}% of the other's texture (a covered \
                 lens or a dead camera?)",
                100.0 * check.texture_ratio
            ),
        }
    }
}

/// What the policy remembers of one camera.
#[derive(Debug, Clone, Default)]
pub struct CameraWarm {
    /// `(sequence, width, height, capture_time_nanos)` of the frame whose state is held.
    last: Option<(u64, u32, u32, u64)>,
    previous_failed: bool,
    /// Warm frames since the last cold frame or keyframe.
    warm_frames: u32,
    /// Current keyframe interval (0 before the first frame).
    interval: u32,
    /// Running mean of the final residual of cold frames.
    cold_residual_reference: Option<f32>,
    /// The engine state of this camera while another camera's frames use the engine.
    pub saved_state: Option<WarmState>,
    /// The verdict of the last match check, with the message it gave.
    pub match_warning: Option<(MatchWarning, String)>,
    /// The last keyframe's drift (mean |warm - cold|, px).
    pub last_drift_px: Option<f32>,
}

/// The outcome of a computed frame, for [`CameraWarm::computed`].
#[derive(Debug, Clone, Copy)]
pub struct Outcome {
    /// Whether the published result was computed cold (a recomputed divergence, or a keyframe
    /// whose cold run the features supported better).
    pub cold: bool,
    /// Final residual of the published result.
    pub final_residual: f32,
    /// A keyframe's mean |warm - cold|, px (`Some` for every keyframe: it restarts the age).
    pub keyframe_drift_px: Option<f32>,
}

impl CameraWarm {
    /// The plan for `frame`. Reasons are checked in this order (the first that applies wins):
    /// warm start disabled, first frame of the camera, reset flag, previous frame failed, size
    /// changed, sequence gap, long pause, keyframe due.
    pub fn plan(&self, frame: &FrameFacts, config: &WarmConfig) -> Plan {
        if !config.enabled {
            return Plan::Cold(ResetReason::WarmDisabled);
        }
        let Some((_, width, height, capture)) = self.last else {
            return Plan::Cold(ResetReason::FirstFrame);
        };
        if frame.new_camera {
            return Plan::Cold(ResetReason::FirstFrame);
        }
        if frame.reset_flag {
            return Plan::Cold(ResetReason::ResetFlag);
        }
        if self.previous_failed {
            return Plan::Cold(ResetReason::PreviousFailed);
        }
        if (frame.width, frame.height) != (width, height) {
            return Plan::Cold(ResetReason::SizeChanged);
        }
        if frame.max_sequence_step > config.max_sequence_gap {
            return Plan::Cold(ResetReason::SequenceGap);
        }
        let pause = frame.capture_time_nanos.abs_diff(capture);
        if u128::from(pause) > config.max_pause.as_nanos() {
            return Plan::Cold(ResetReason::LongPause);
        }
        if config.keyframe_max_frames > 0 && self.warm_frames + 1 >= self.interval.max(1) {
            return Plan::Keyframe;
        }
        Plan::Warm
    }

    /// Whether a warm result with this final residual looks diverged.
    pub fn diverged(&self, warm_final_residual: f32, config: &WarmConfig) -> bool {
        !warm_final_residual.is_finite()
            || self
                .cold_residual_reference
                .is_some_and(|cold| warm_final_residual > config.divergence_factor * cold.max(1e-3))
    }

    /// Records a computed frame.
    pub fn computed(&mut self, frame: &FrameFacts, outcome: Outcome, config: &WarmConfig) {
        self.previous_failed = false;
        self.last = Some((
            frame.sequence,
            frame.width,
            frame.height,
            frame.capture_time_nanos,
        ));
        let min = config.keyframe_min_frames.max(1);
        let max = config.keyframe_max_frames.max(min);
        if self.interval == 0 {
            self.interval = min;
        }
        if let Some(drift) = outcome.keyframe_drift_px {
            self.last_drift_px = Some(drift);
            self.interval = if drift.is_nan() || drift > config.drift_limit_px {
                (self.interval / 2).max(min)
            } else if drift <= 0.5 * config.drift_limit_px {
                self.interval.saturating_mul(2).min(max)
            } else {
                self.interval
            };
        }
        if outcome.cold || outcome.keyframe_drift_px.is_some() {
            self.warm_frames = 0;
        } else {
            self.warm_frames += 1;
        }
        if outcome.cold && outcome.final_residual.is_finite() {
            self.cold_residual_reference = Some(match self.cold_residual_reference {
                Some(mean) => 0.8 * mean + 0.2 * outcome.final_residual,
                None => outcome.final_residual,
            });
        }
    }

    /// Records that the engine failed on a frame of this camera.
    pub fn failed(&mut self) {
        self.previous_failed = true;
    }

    /// Current keyframe interval (frames between two cold ones).
    pub fn keyframe_interval(&self) -> u32 {
        self.interval
    }
}

/// The [`MatchCheck`] of the engine's last frame with the texture of its two views, sampling
/// about 1,500 quarter-grid pixels whatever the size; `None` before a frame.
pub fn check_views(engine: &Engine, left: ImageRef<'_>, right: ImageRef<'_>) -> Option<MatchCheck> {
    let state = engine.state();
    let pixels = state.quarter_width * state.quarter_height;
    let step = ((pixels as f64 / 1500.0).sqrt().floor() as usize).max(1);
    let mut check = engine.match_check(step)?;
    let (l, r) = (texture_px(left, 4 * step), texture_px(right, 4 * step));
    check.texture_ratio = if l.max(r) > 0.0 {
        l.min(r) / l.max(r)
    } else {
        1.0
    };
    Some(check)
}

/// Mean |a - b| over the finite pairs (0 for none).
pub fn mean_abs_difference(a: &[f32], b: &[f32]) -> f32 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (x, y) in a.iter().zip(b) {
        let d = f64::from(x - y).abs();
        if d.is_finite() {
            sum += d;
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { (sum / n as f64) as f32 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(sequence: u64) -> FrameFacts {
        FrameFacts {
            sequence,
            max_sequence_step: 1,
            width: 64,
            height: 32,
            capture_time_nanos: sequence * 33_000_000,
            reset_flag: false,
            new_camera: false,
        }
    }

    fn config() -> WarmConfig {
        WarmConfig {
            max_pause: Duration::from_millis(500),
            keyframe_min_frames: 4,
            keyframe_max_frames: 16,
            ..WarmConfig::default()
        }
    }

    const WARM: Outcome = Outcome {
        cold: false,
        final_residual: 0.01,
        keyframe_drift_px: None,
    };

    fn cold(drift: Option<f32>) -> Outcome {
        Outcome {
            cold: true,
            final_residual: 0.02,
            keyframe_drift_px: drift,
        }
    }

    #[test]
    fn warm_start_resets_for_each_reason_in_order() {
        let cfg = config();
        let mut cam = CameraWarm::default();
        assert_eq!(
            cam.plan(&facts(0), &cfg),
            Plan::Cold(ResetReason::FirstFrame)
        );
        cam.computed(&facts(10), cold(None), &cfg);
        assert_eq!(cam.plan(&facts(11), &cfg), Plan::Warm);
        let step = |max_sequence_step| FrameFacts {
            max_sequence_step,
            ..facts(15)
        };
        assert_eq!(cam.plan(&step(4), &cfg), Plan::Warm);
        assert_eq!(
            cam.plan(&step(5), &cfg),
            Plan::Cold(ResetReason::SequenceGap)
        );
        let resized = FrameFacts {
            width: 32,
            ..facts(11)
        };
        assert_eq!(
            cam.plan(&resized, &cfg),
            Plan::Cold(ResetReason::SizeChanged)
        );
        let paused = FrameFacts {
            capture_time_nanos: 10 * 33_000_000 + 600_000_000,
            ..facts(11)
        };
        assert_eq!(cam.plan(&paused, &cfg), Plan::Cold(ResetReason::LongPause));
        // Precedence: new camera before the reset flag before a failure before a size change.
        let all = FrameFacts {
            new_camera: true,
            reset_flag: true,
            width: 32,
            ..facts(11)
        };
        cam.failed();
        assert_eq!(cam.plan(&all, &cfg), Plan::Cold(ResetReason::FirstFrame));
        let flagged = FrameFacts {
            new_camera: false,
            ..all
        };
        assert_eq!(cam.plan(&flagged, &cfg), Plan::Cold(ResetReason::ResetFlag));
        let failed = FrameFacts {
            reset_flag: false,
            ..flagged
        };
        assert_eq!(
            cam.plan(&failed, &cfg),
            Plan::Cold(ResetReason::PreviousFailed)
        );
        let disabled = WarmConfig {
            enabled: false,
            ..cfg
        };
        assert_eq!(
            cam.plan(&all, &disabled),
            Plan::Cold(ResetReason::WarmDisabled)
        );
    }

    /// Runs `frames` frames through the policy, every keyframe measuring `drift`; returns the
    /// plans.
    fn run(
        cam: &mut CameraWarm,
        cfg: &WarmConfig,
        first: u64,
        frames: u64,
        drift: f32,
    ) -> Vec<Plan> {
        (first..first + frames)
            .map(|s| {
                let plan = cam.plan(&facts(s), cfg);
                let outcome = match plan {
                    Plan::Warm => WARM,
                    Plan::Keyframe => cold(Some(drift)),
                    Plan::Cold(_) => cold(None),
                };
                cam.computed(&facts(s), outcome, cfg);
                plan
            })
            .collect()
    }

    fn keyframes(plans: &[Plan]) -> Vec<usize> {
        plans
            .iter()
            .enumerate()
            .filter(|(_, p)| **p == Plan::Keyframe)
            .map(|(i, _)| i)
            .collect()
    }

    #[test]
    fn keyframes_bound_the_age_and_their_interval_follows_the_drift() {
        let cfg = config();
        let mut cam = CameraWarm::default();
        // Small drift: the interval doubles from 4 to the longest, 16.
        let plans = run(&mut cam, &cfg, 0, 60, 0.01);
        assert_eq!(plans[0], Plan::Cold(ResetReason::FirstFrame));
        assert_eq!(keyframes(&plans), vec![4, 12, 28, 44]);
        assert_eq!(cam.keyframe_interval(), 16);
        // Large drift: it halves back to the shortest.
        let plans = run(&mut cam, &cfg, 60, 40, 0.5);
        let k = keyframes(&plans);
        let gaps: Vec<usize> = k.windows(2).map(|w| w[1] - w[0]).collect();
        assert_eq!(gaps, vec![8, 4, 4, 4, 4, 4, 4, 4], "{k:?}");
        assert_eq!(cam.keyframe_interval(), 4);
        // A NaN drift counts as large.
        let mut cam2 = cam.clone();
        run(&mut cam2, &cfg, 100, 30, f32::NAN);
        assert_eq!(cam2.keyframe_interval(), 4);
        // No keyframes when turned off.
        let off = WarmConfig {
            keyframe_max_frames: 0,
            ..cfg
        };
        let mut cam3 = CameraWarm::default();
        assert!(keyframes(&run(&mut cam3, &off, 0, 100, 0.0)).is_empty());
    }

    #[test]
    fn divergence_compares_with_the_cold_reference() {
        let cfg = config();
        let mut cam = CameraWarm::default();
        assert!(!cam.diverged(1.0, &cfg));
        assert!(cam.diverged(f32::NAN, &cfg));
        cam.computed(&facts(0), cold(None), &cfg);
        assert!(!cam.diverged(0.07, &cfg));
        assert!(cam.diverged(0.09, &cfg));
    }

    #[test]
    fn match_verdicts() {
        let check = |negative_fraction, texture_ratio| MatchCheck {
            sampled_pixels: 500,
            negative_fraction,
            flat_fraction: 0.0,
            texture_ratio,
        };
        assert_eq!(MatchWarning::from_check(&check(0.08, 0.9)), None);
        assert_eq!(
            MatchWarning::from_check(&check(0.8, 0.9)),
            Some(MatchWarning::ViewsSwapped)
        );
        assert_eq!(
            MatchWarning::from_check(&check(0.0, 0.1)),
            Some(MatchWarning::NoTexture)
        );
        let few = MatchCheck {
            sampled_pixels: 10,
            ..check(0.9, 0.0)
        };
        assert_eq!(MatchWarning::from_check(&few), None);
    }

    #[test]
    fn warning_messages_fit_the_answer_header() {
        let check = MatchCheck {
            sampled_pixels: 500,
            negative_fraction: 1.0,
            flat_fraction: 0.0,
            texture_ratio: 0.0,
        };
        for w in [MatchWarning::ViewsSwapped, MatchWarning::NoTexture] {
            let m = w.message(&check);
            assert!(
                m.len() <= scv_client::protocol::MESSAGE_CAPACITY,
                "{} bytes: {m}",
                m.len()
            );
        }
    }

    #[test]
    fn mean_abs_difference_skips_non_finite_pairs() {
        assert_eq!(
            mean_abs_difference(&[1.0, 2.0, f32::NAN], &[1.5, 1.0, 0.0]),
            0.75
        );
        assert_eq!(mean_abs_difference(&[], &[]), 0.0);
    }
}
