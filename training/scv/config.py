"""Network configuration: every size of docs/model.md, with the three presets.

The JSON form of :class:`ScvConfig` (``to_json``) is what goes into the
``config`` entry of an exported model's ``__metadata__``; its keys are exactly
the keys of the configuration table in docs/model.md.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass


@dataclass(frozen=True)
class ScvConfig:
    """Sizes of one SCV-Stereo network (see docs/model.md, "Configuration")."""

    stem_channels: int = 16       # c0, 1/2-resolution stem width
    trunk_channels: int = 32      # c1, 1/4-resolution trunk width
    res_blocks: int = 1           # nr, residual blocks at 1/4 resolution
    feature_channels: int = 32    # F, matching features
    hidden_channels: int = 32     # Hc, GRU state
    context_channels: int = 32    # Cc, context
    motion_channels: int = 32     # M, motion features
    gru_kernel: int = 1           # g, GRU convolution size (odd)
    head_channels: int = 16       # Hd, disparity-head width
    upsample_channels: int = 32   # U, mask-head width
    top_k: int = 8                # K, candidates kept per pixel
    radius: int = 4               # dmax, splat radius (2*dmax+1 bins)
    levels: int = 5               # L, displacement pyramid levels
    iters: int = 8                # N_s, default cold iterations
    max_disparity_px: int = 192   # full-resolution search range

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ValueError(f"config.{f.name} must be a positive int, got {v!r}")
        if self.gru_kernel % 2 != 1:
            raise ValueError(f"config.gru_kernel must be odd, got {self.gru_kernel}")
        if self.max_disparity_px % 4 != 0:
            raise ValueError(
                f"config.max_disparity_px must be a multiple of 4, got {self.max_disparity_px}")
        if self.motion_channels < 2:
            raise ValueError("config.motion_channels must be >= 2 (upd.motion has M-1 outputs)")
        if self.top_k > self.max_disparity_px // 4:
            raise ValueError(
                f"config.top_k={self.top_k} exceeds the {self.max_disparity_px // 4} candidates")

    # Derived sizes -----------------------------------------------------
    @property
    def num_candidates(self) -> int:
        """Dq = max_disparity_px / 4 candidates at quarter resolution."""
        return self.max_disparity_px // 4

    @property
    def bins(self) -> int:
        """2*dmax+1 bins per pyramid level."""
        return 2 * self.radius + 1

    @property
    def corr_channels(self) -> int:
        """L*(2*dmax+1) channels of the encoded sparse costs (45 by default)."""
        return self.levels * self.bins

    # Serialisation -----------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        """Compact, key-sorted JSON (the metadata ``config`` string)."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict) -> "ScvConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        missing = known - set(d)
        if missing:
            raise ValueError(f"missing config keys: {sorted(missing)}")
        return cls(**{k: int(v) for k, v in d.items()})

    @classmethod
    def from_json(cls, s: str) -> "ScvConfig":
        return cls.from_dict(json.loads(s))

    def replace(self, **kw) -> "ScvConfig":
        return dataclasses.replace(self, **kw)


PRESETS: dict[str, ScvConfig] = {
    "fast": ScvConfig(),
    "accurate": ScvConfig(
        stem_channels=24, trunk_channels=48, res_blocks=2, feature_channels=48,
        hidden_channels=48, context_channels=48, motion_channels=48, gru_kernel=1,
        head_channels=32, upsample_channels=48),
    "paper": ScvConfig(
        stem_channels=64, trunk_channels=128, res_blocks=2, feature_channels=256,
        hidden_channels=128, context_channels=128, motion_channels=128, gru_kernel=3,
        head_channels=128, upsample_channels=128),
}


def preset(name: str) -> ScvConfig:
    """Return the named preset (``fast``, ``accurate`` or ``paper``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
