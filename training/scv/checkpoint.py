"""Training checkpoints (small: weights, optimiser state, counters, best weights).

A checkpoint is a ``torch.save`` dict with keys ``name``, ``config`` (dict),
``model`` and ``best_model`` (f32 state dicts), ``optimizer``, ``step``, ``hours``
(training wall-clock hours so far), ``best_step``, ``best_hours``, ``best_epe``
and ``args``. It is written atomically (temp file + rename).
"""
from __future__ import annotations

from pathlib import Path

import torch


def save_checkpoint(path: str | Path, state: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    for k in ("name", "config", "model", "step", "hours"):
        if k not in ck:
            raise ValueError(f"{path}: not an scv-stereo training checkpoint (missing {k!r})")
    return ck
