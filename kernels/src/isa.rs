//! Instruction sets the kernels can run on, chosen at run time.

use std::fmt;
use std::str::FromStr;

use crate::EngineError;

/// An instruction-set tier of the SIMD kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Isa {
    /// Portable code (8-lane arrays the compiler vectorises for the baseline target).
    Scalar,
    /// x86-64 AVX2 + FMA, 8 lanes.
    Avx2Fma,
    /// x86-64 AVX-512F, 16 lanes.
    Avx512,
}

impl Isa {
    /// Every tier, lowest first.
    pub const ALL: [Self; 3] = [Self::Scalar, Self::Avx2Fma, Self::Avx512];

    /// Whether this CPU can run the tier.
    pub fn is_available(self) -> bool {
        match self {
            Self::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Self::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(not(target_arch = "x86_64"))]
            Self::Avx2Fma | Self::Avx512 => false,
        }
    }

    /// The tiers this CPU can run, lowest first.
    pub fn available() -> Vec<Self> {
        Self::ALL.into_iter().filter(|i| i.is_available()).collect()
    }

    /// The best tier this CPU has.
    pub fn best() -> Self {
        Self::ALL
            .into_iter()
            .rev()
            .find(|i| i.is_available())
            .unwrap_or(Self::Scalar)
    }

    /// `SCV_ISA` if set (and valid), else [`Isa::best`].
    pub fn from_env_or_best() -> Result<Self, EngineError> {
        match std::env::var("SCV_ISA") {
            Ok(value) if !value.is_empty() => value.parse().map_err(|_| EngineError::IsaEnv {
                value: value.clone(),
            }),
            _ => Ok(Self::best()),
        }
    }

    /// Short name as accepted by `--isa` and `SCV_ISA`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Scalar => "scalar",
            Self::Avx2Fma => "avx2",
            Self::Avx512 => "avx512",
        }
    }

    /// f32 lanes per vector.
    pub fn lanes(self) -> usize {
        match self {
            Self::Scalar | Self::Avx2Fma => 8,
            Self::Avx512 => 16,
        }
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown ISA name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown instruction set {0:?}; expected scalar, avx2 or avx512")]
pub struct ParseIsaError(pub String);

impl FromStr for Isa {
    type Err = ParseIsaError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "scalar" | "portable" | "generic" => Ok(Self::Scalar),
            "avx2" | "avx2fma" | "fma" => Ok(Self::Avx2Fma),
            "avx512" | "avx512f" => Ok(Self::Avx512),
            _ => Err(ParseIsaError(s.to_owned())),
        }
    }
}
