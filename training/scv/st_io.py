"""Deterministic safetensors writer.

The ``safetensors`` package serialises ``__metadata__`` from a hash map whose
order changes from process to process, so two saves of the same content can
differ byte-wise. This writer emits a canonical file instead: header JSON with
``__metadata__`` first and tensors sorted by name (compact separators), padded
with spaces so the header length is a multiple of 8, and tensor data laid out
contiguously in the same order. Only F32 tensors are written, so every tensor
starts at a 4-byte-aligned file offset. Files are readable by any safetensors
reader.
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import torch


def save_safetensors(path: str | Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
    """Write ``tensors`` (all converted to contiguous little-endian f32) and ``metadata``."""
    header: dict = {"__metadata__": {str(k): str(v) for k, v in sorted(metadata.items())}}
    blobs = []
    off = 0
    for name in sorted(tensors):
        t = tensors[name]
        if not torch.is_tensor(t) or not t.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor")
        a = np.ascontiguousarray(t.detach().to(torch.float32).cpu().numpy()).astype("<f4", copy=False)
        b = a.tobytes()
        header[name] = {"dtype": "F32", "shape": list(a.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header, separators=(",", ":"), ensure_ascii=True).encode()
    h += b" " * ((-len(h)) % 8)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for b in blobs:
            f.write(b)
    os.chmod(tmp, 0o644)
    tmp.replace(path)
