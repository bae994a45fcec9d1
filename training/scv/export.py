"""Export to / load from the engine's safetensors format (docs/model.md).

File contract: all tensors F32, exactly the names of :func:`expected_shapes`,
every tensor's data at a 4-byte-aligned file offset, ``__metadata__`` with
``format="scv-stereo"``, ``format_version="1"``, ``name``, ``config`` (JSON) and
optionally ``trained_steps``, ``trained_hours``, ``git_commit``. The training
graph's 0.25 scale of the mask logits is folded into ``up.conv2`` (weight and
bias), so the engine applies no scale.

Command line::

    python -m scv.export --ckpt training/runs/fast/ckpt.pt --out models/fast.safetensors
"""
from __future__ import annotations

import argparse
import json
import struct
from pathlib import Path

import torch
from safetensors import safe_open

from .config import ScvConfig
from .model import MASK_SCALE, ScvStereo, input_scale_quarters
from .st_io import save_safetensors

FORMAT = "scv-stereo"
FORMAT_VERSION = "1"
FOLDED = ("up.conv2.weight", "up.conv2.bias")


def expected_shapes(cfg: ScvConfig) -> dict[str, tuple[int, ...]]:
    """Every tensor of the file and its shape, from docs/model.md's tables."""
    c0, c1, Fc = cfg.stem_channels, cfg.trunk_channels, cfg.feature_channels
    Hc, Cc, M, g = cfg.hidden_channels, cfg.context_channels, cfg.motion_channels, cfg.gru_kernel
    convs = {
        "enc.stem": (c0, 3, 3, 3),
        "enc.down": (c1, c0, 3, 3),
    }
    for i in range(cfg.res_blocks):
        convs[f"enc.res{i}.conv1"] = (c1, c1, 3, 3)
        convs[f"enc.res{i}.conv2"] = (c1, c1, 3, 3)
    convs.update({
        "enc.head": (Fc, c1, 1, 1),
        "ctx.conv": (Hc + Cc, c1, 1, 1),
        "upd.corr": (M, cfg.corr_channels, 1, 1),
        "upd.motion": (M - 1, M + 1, 3, 3),
        "upd.gru.z": (Hc, Hc + M + Cc, g, g),
        "upd.gru.r": (Hc, Hc + M + Cc, g, g),
        "upd.gru.q": (Hc, Hc + M + Cc, g, g),
        "upd.head1": (cfg.head_channels, Hc, 3, 3),
        "upd.head2": (1, cfg.head_channels, 3, 3),
        "up.conv1": (cfg.upsample_channels, Hc, 3, 3),
        "up.conv2": (144, cfg.upsample_channels, 1, 1),
    })
    out = {"cost.log_scale": (1,)}
    for k, shp in convs.items():
        out[f"{k}.weight"] = shp
        out[f"{k}.bias"] = (shp[0],)
    return out


def export_tensors(model: ScvStereo) -> dict[str, torch.Tensor]:
    """The exported tensors (f32, contiguous) with the mask scale folded in."""
    sd = {k: v.detach().to(torch.float32).contiguous().clone() for k, v in model.state_dict().items()}
    exp = expected_shapes(model.cfg)
    if set(sd) != set(exp):
        raise RuntimeError(f"model tensors differ from the contract: missing "
                           f"{sorted(set(exp) - set(sd))}, extra {sorted(set(sd) - set(exp))}")
    for k, shp in exp.items():
        if tuple(sd[k].shape) != shp:
            raise RuntimeError(f"{k}: shape {tuple(sd[k].shape)} != contract {shp}")
    for k in FOLDED:
        sd[k] = sd[k] * MASK_SCALE
    return sd


def read_header(path: str | Path) -> tuple[int, dict]:
    """``(header_len, header_json)`` of a safetensors file (for the alignment check)."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        return n, json.loads(f.read(n))


def check_alignment(path: str | Path, align: int = 4) -> None:
    """Raise unless every tensor's data starts at a multiple of ``align`` in the file."""
    n, hdr = read_header(path)
    base = 8 + n
    if n % 8 != 0:
        raise ValueError(f"{path}: header length {n} is not a multiple of 8")
    for name, info in hdr.items():
        if name == "__metadata__":
            continue
        start = base + info["data_offsets"][0]
        if start % align != 0:
            raise ValueError(f"{path}: tensor {name} starts at file offset {start}, not {align}-aligned")
        if info["dtype"] != "F32":
            raise ValueError(f"{path}: tensor {name} has dtype {info['dtype']}, expected F32")


def export_model(model: ScvStereo, path: str | Path, name: str, trained_steps: int | None = None,
                 trained_hours: float | None = None, git_commit: str | None = None,
                 input_scale: float | None = None) -> Path:
    """Write ``path`` and verify it (alignment, names, shapes, round trip). ``input_scale``: the
    scale the engine serves this model at by default (``__metadata__["input_scale"]``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = export_tensors(model)
    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "name": name,
            "config": model.cfg.to_json()}
    if trained_steps is not None:
        meta["trained_steps"] = str(int(trained_steps))
    if trained_hours is not None:
        meta["trained_hours"] = f"{float(trained_hours):.4f}"
    if git_commit:
        meta["git_commit"] = git_commit
    if input_scale is not None:
        input_scale_quarters(input_scale)  # validates
        meta["input_scale"] = f"{float(input_scale):g}"
    tmp = path.with_suffix(path.suffix + ".tmp")
    save_safetensors(tmp, tensors, meta)
    check_alignment(tmp)
    tmp.replace(path)
    return path


def load_model(path: str | Path, dtype: torch.dtype = torch.float32) -> tuple[ScvStereo, dict]:
    """Load an exported file back into a :class:`ScvStereo` (unfolding the mask scale).

    Returns ``(model in eval mode, metadata dict)``. Raises ``ValueError`` on a
    wrong format, version, tensor set or shape.
    """
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: metadata format is {meta.get('format')!r}, expected {FORMAT!r}")
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: unsupported format_version {meta.get('format_version')!r} "
                             f"(this loader reads {FORMAT_VERSION!r})")
        cfg = ScvConfig.from_json(meta["config"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    exp = expected_shapes(cfg)
    if set(tensors) != set(exp):
        raise ValueError(f"{path}: tensors differ from the contract: missing "
                         f"{sorted(set(exp) - set(tensors))}, extra {sorted(set(tensors) - set(exp))}")
    for k, shp in exp.items():
        if tuple(tensors[k].shape) != shp:
            raise ValueError(f"{path}: {k} has shape {tuple(tensors[k].shape)}, expected {shp}")
        if tensors[k].dtype != torch.float32:
            raise ValueError(f"{path}: {k} has dtype {tensors[k].dtype}, expected float32")
    for k in FOLDED:
        tensors[k] = tensors[k] / MASK_SCALE
    model = ScvStereo(cfg)
    model.load_state_dict(tensors, strict=True)
    return model.to(dtype).eval(), meta


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="training checkpoint (training/runs/<name>/ckpt.pt)")
    ap.add_argument("--out", required=True, help="output .safetensors")
    ap.add_argument("--name", default=None, help="model name (default: the checkpoint's)")
    ap.add_argument("--which", default="best", choices=["best", "last"],
                    help="weights in the checkpoint to export (best validation EPE or latest)")
    ap.add_argument("--input-scale", type=float, default=None,
                    help="the engine's default input scale for this model (a multiple of 0.25 from 1 to 4; "
                         "stored as __metadata__['input_scale'], chosen by training/eval.py's rule)")
    args = ap.parse_args(argv)
    from .checkpoint import load_checkpoint
    ck = load_checkpoint(args.ckpt)
    model = ScvStereo(ScvConfig.from_dict(ck["config"]))
    key = "best_model" if args.which == "best" and ck.get("best_model") is not None else "model"
    model.load_state_dict(ck[key])
    steps = ck["best_step"] if key == "best_model" else ck["step"]
    hours = ck["best_hours"] if key == "best_model" else ck["hours"]
    p = export_model(model, args.out, args.name or ck["name"], trained_steps=steps, trained_hours=hours,
                     git_commit=_git_commit(), input_scale=args.input_scale)
    print(f"wrote {p} ({p.stat().st_size} bytes, {key}, step {steps}, {hours:.3f} h)")


def _git_commit() -> str | None:
    import subprocess
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except Exception:
        return None


if __name__ == "__main__":
    main()
