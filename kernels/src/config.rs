//! The network configuration (`__metadata__["config"]`, docs/model.md "Configuration").

use std::path::Path;

use crate::WeightsError;

/// Sizes of one SCV-Stereo network, as read from a weights file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelConfig {
    /// `c0`, width of the 1/2-resolution stem.
    pub stem_channels: usize,
    /// `c1`, width at 1/4 resolution.
    pub trunk_channels: usize,
    /// `nr`, residual blocks at 1/4 resolution.
    pub res_blocks: usize,
    /// `F`, matching features.
    pub feature_channels: usize,
    /// `Hc`, GRU state.
    pub hidden_channels: usize,
    /// `Cc`, context.
    pub context_channels: usize,
    /// `M`, motion features.
    pub motion_channels: usize,
    /// `g`, GRU convolution size (odd).
    pub gru_kernel: usize,
    /// `Hd`, disparity-head width.
    pub head_channels: usize,
    /// `U`, mask-head width.
    pub upsample_channels: usize,
    /// `K`, candidates kept per pixel.
    pub top_k: usize,
    /// `dmax`, splat radius.
    pub radius: usize,
    /// `L`, displacement pyramid levels.
    pub levels: usize,
    /// `N_s`, default cold iterations.
    pub iters: usize,
    /// Full-resolution search range (multiple of 4).
    pub max_disparity_px: usize,
}

/// Upper bound on every channel count, so a hostile header cannot ask for huge buffers.
const MAX_CHANNELS: usize = 4096;

impl ModelConfig {
    /// The `fast` preset of docs/model.md.
    pub const FAST: Self = Self {
        stem_channels: 16,
        trunk_channels: 32,
        res_blocks: 1,
        feature_channels: 32,
        hidden_channels: 32,
        context_channels: 32,
        motion_channels: 32,
        gru_kernel: 1,
        head_channels: 16,
        upsample_channels: 32,
        top_k: 8,
        radius: 4,
        levels: 5,
        iters: 8,
        max_disparity_px: 192,
    };

    /// The `paper` preset of docs/model.md (SCV-like widths: 256-d features,
    /// 128 hidden, 3x3 GRU).
    pub const PAPER: Self = Self {
        stem_channels: 64,
        trunk_channels: 128,
        res_blocks: 2,
        feature_channels: 256,
        hidden_channels: 128,
        context_channels: 128,
        motion_channels: 128,
        gru_kernel: 3,
        head_channels: 128,
        upsample_channels: 128,
        top_k: 8,
        radius: 4,
        levels: 5,
        iters: 8,
        max_disparity_px: 192,
    };

    /// The `accurate` preset of docs/model.md.
    pub const ACCURATE: Self = Self {
        stem_channels: 24,
        trunk_channels: 48,
        res_blocks: 2,
        feature_channels: 48,
        hidden_channels: 48,
        context_channels: 48,
        motion_channels: 48,
        gru_kernel: 1,
        head_channels: 32,
        upsample_channels: 48,
        top_k: 8,
        radius: 4,
        levels: 5,
        iters: 8,
        max_disparity_px: 192,
    };

    /// `Dq = max_disparity_px / 4` candidates at quarter resolution.
    pub fn num_candidates(&self) -> usize {
        self.max_disparity_px / 4
    }

    /// `2 * dmax + 1` bins per level.
    pub fn bins(&self) -> usize {
        2 * self.radius + 1
    }

    /// `L * (2 * dmax + 1)` encoded-cost channels.
    pub fn corr_channels(&self) -> usize {
        self.levels * self.bins()
    }

    /// The JSON object written into `__metadata__["config"]` (sorted keys).
    pub fn to_json(&self) -> String {
        let mut map = serde_json::Map::new();
        for (key, value) in self.fields() {
            map.insert(key.to_owned(), serde_json::Value::from(value));
        }
        serde_json::Value::Object(map).to_string()
    }

    fn fields(&self) -> [(&'static str, usize); 15] {
        [
            ("gru_kernel", self.gru_kernel),
            ("context_channels", self.context_channels),
            ("feature_channels", self.feature_channels),
            ("head_channels", self.head_channels),
            ("hidden_channels", self.hidden_channels),
            ("iters", self.iters),
            ("levels", self.levels),
            ("max_disparity_px", self.max_disparity_px),
            ("motion_channels", self.motion_channels),
            ("radius", self.radius),
            ("res_blocks", self.res_blocks),
            ("stem_channels", self.stem_channels),
            ("top_k", self.top_k),
            ("trunk_channels", self.trunk_channels),
            ("upsample_channels", self.upsample_channels),
        ]
    }

    /// Parses and validates the metadata JSON; `path` only labels errors.
    pub fn from_json(json: &str, path: &Path) -> Result<Self, WeightsError> {
        let err = |key: &str, reason: String| WeightsError::Config {
            key: key.to_owned(),
            reason,
            path: path.to_owned(),
        };
        let value: serde_json::Value =
            serde_json::from_str(json).map_err(|e| err("(json)", e.to_string()))?;
        let serde_json::Value::Object(map) = value else {
            return Err(err("(json)", "is not a JSON object".to_owned()));
        };
        let mut cfg = Self::FAST;
        let mut seen = 0;
        for (key, value) in &map {
            let Some(n) = value.as_u64() else {
                return Err(err(
                    key,
                    format!("must be a positive integer, found {value}"),
                ));
            };
            let n = usize::try_from(n).map_err(|_| err(key, format!("{n} is too large")))?;
            let slot = match key.as_str() {
                "stem_channels" => &mut cfg.stem_channels,
                "trunk_channels" => &mut cfg.trunk_channels,
                "res_blocks" => &mut cfg.res_blocks,
                "feature_channels" => &mut cfg.feature_channels,
                "hidden_channels" => &mut cfg.hidden_channels,
                "context_channels" => &mut cfg.context_channels,
                "motion_channels" => &mut cfg.motion_channels,
                "gru_kernel" => &mut cfg.gru_kernel,
                "head_channels" => &mut cfg.head_channels,
                "upsample_channels" => &mut cfg.upsample_channels,
                "top_k" => &mut cfg.top_k,
                "radius" => &mut cfg.radius,
                "levels" => &mut cfg.levels,
                "iters" => &mut cfg.iters,
                "max_disparity_px" => &mut cfg.max_disparity_px,
                _ => return Err(err(key, "is not a known configuration key".to_owned())),
            };
            *slot = n;
            seen += 1;
        }
        if seen != 15 {
            let missing: Vec<&str> = cfg
                .fields()
                .iter()
                .map(|(k, _)| *k)
                .filter(|k| !map.contains_key(*k))
                .collect();
            return Err(err(&missing.join(", "), "is missing".to_owned()));
        }
        cfg.validate(path)?;
        Ok(cfg)
    }

    /// Checks the invariants of docs/model.md and sane upper bounds.
    pub fn validate(&self, path: &Path) -> Result<(), WeightsError> {
        let err = |key: &str, reason: String| WeightsError::Config {
            key: key.to_owned(),
            reason,
            path: path.to_owned(),
        };
        for (key, value) in self.fields() {
            if value == 0 {
                return Err(err(key, "must be positive, found 0".to_owned()));
            }
            if value > MAX_CHANNELS {
                return Err(err(
                    key,
                    format!("{value} exceeds the limit {MAX_CHANNELS}"),
                ));
            }
        }
        if self.gru_kernel % 2 != 1 {
            return Err(err(
                "gru_kernel",
                format!("must be odd, found {}", self.gru_kernel),
            ));
        }
        if self.gru_kernel > 7 {
            return Err(err(
                "gru_kernel",
                format!("{} exceeds the limit 7", self.gru_kernel),
            ));
        }
        if !self.max_disparity_px.is_multiple_of(4) {
            return Err(err(
                "max_disparity_px",
                format!("must be a multiple of 4, found {}", self.max_disparity_px),
            ));
        }
        if self.motion_channels < 2 {
            return Err(err("motion_channels", "must be at least 2".to_owned()));
        }
        if self.top_k > self.num_candidates() {
            return Err(err(
                "top_k",
                format!(
                    "{} exceeds the {} candidates",
                    self.top_k,
                    self.num_candidates()
                ),
            ));
        }
        if self.levels > 16 || self.radius > 64 || self.iters > crate::MAX_ITERS {
            return Err(err(
                "levels/radius/iters",
                format!(
                    "levels {} (max 16), radius {} (max 64), iters {} (max {})",
                    self.levels,
                    self.radius,
                    self.iters,
                    crate::MAX_ITERS
                ),
            ));
        }
        Ok(())
    }

    /// Every tensor of the network with its shape, in a fixed order (each convolution's weight,
    /// then its bias).
    pub fn tensor_shapes(&self) -> Vec<(String, Vec<usize>)> {
        crate::layers::tensor_shapes(self)
    }
}
