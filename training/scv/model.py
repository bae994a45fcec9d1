"""Reference SCV-Stereo network, exactly as specified in docs/model.md.

Module and parameter names equal the exported tensor names (``enc.stem.weight``,
``upd.gru.z.bias``, ...); the only difference between ``state_dict()`` and the
exported file is the 0.25 mask-logit scale, which the training graph applies
explicitly (:data:`MASK_SCALE`) and the exporter folds into ``up.conv2``.

Input convention of :meth:`ScvStereo.forward`: ``left``/``right`` are tensors
``[B, H, W, 3]`` in **RGB** order, either ``uint8`` or floating point holding
values in 0..255 (the golden fixtures store them as f32 integer values). Any
``H, W`` works: images are padded by replication at the bottom/right to a
multiple of 8 and every full-resolution output is cropped back to ``H x W``.
Quarter-resolution tensors (``D``, hidden state, internals) stay at the padded
quarter size ``h = H_pad/4, w = W_pad/4``.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import ScvConfig

MASK_SCALE = 0.25  # training-graph scale of the convex-upsampling mask logits


# ---------------------------------------------------------------------------
# Functional pieces (also used directly by the tests and the fixture script)
# ---------------------------------------------------------------------------

def pad_to_multiple(x: torch.Tensor, multiple: int = 8) -> torch.Tensor:
    """Replicate-pad ``[B, C, H, W]`` at the bottom and right to a multiple of ``multiple``."""
    H, W = x.shape[-2:]
    ph = (-H) % multiple
    pw = (-W) % multiple
    if ph == 0 and pw == 0:
        return x
    return F.pad(x, (0, pw, 0, ph), mode="replicate")


def normalise_input(img: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``[B, H, W, 3]`` RGB 0..255 (uint8 or float) -> ``[B, 3, H, W]`` ``dtype``, ``2*(v/255)-1``."""
    if img.dim() != 4 or img.shape[-1] != 3:
        raise ValueError(f"expected an image tensor [B, H, W, 3] (RGB), got shape {tuple(img.shape)}")
    if img.dtype == torch.uint8 or img.is_floating_point():
        x = img.to(dtype)
    else:
        raise TypeError(f"image dtype must be uint8 or floating point 0..255, got {img.dtype}")
    return (2.0 * (x / 255.0) - 1.0).permute(0, 3, 1, 2).contiguous()


def cost_volume(fl: torch.Tensor, fr: torch.Tensor, num_candidates: int,
                scale: torch.Tensor) -> torch.Tensor:
    """Dense costs ``C[B, Dq, h, w]``: ``scale * <fl(x,y), fr(x-d,y)>``, 0 where ``x-d < 0``."""
    B, _, h, w = fl.shape
    cols = []
    for d in range(num_candidates):
        if d >= w:
            cols.append(fl.new_zeros(B, h, w))
            continue
        c = (fl[..., d:] * fr[..., : w - d]).sum(1)
        cols.append(F.pad(c, (d, 0)))
    vol = torch.stack(cols, 1)
    return vol * scale


def topk_select(vol: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` largest costs along dim 1, sorted descending, ties to the lower index.

    Returns ``(cost [B,k,h,w], disp [B,k,h,w] int64)``. No gradient flows through
    the selection (call under ``no_grad`` or on a detached volume).
    """
    # A stable descending sort keeps equal values in index order: ties -> lower d.
    vals, idx = torch.sort(vol, dim=1, descending=True, stable=True)
    return vals[:, :k], idx[:, :k]


def gather_costs(fl: torch.Tensor, fr: torch.Tensor, disp: torch.Tensor,
                 scale: torch.Tensor) -> torch.Tensor:
    """Recompute, with autograd, the costs at integer candidates ``disp [B,K,h,w]``.

    ``C = scale * <fl(x,y), fr(x-d,y)>`` and exactly 0 (no gradient) where ``x-d < 0``.
    """
    B, Fc, h, w = fl.shape
    K = disp.shape[1]
    xs = torch.arange(w, device=fl.device).view(1, 1, 1, w)
    xr = xs - disp
    valid = xr >= 0
    idx = xr.clamp(min=0).unsqueeze(1).expand(B, Fc, K, h, w)
    frg = torch.gather(fr.unsqueeze(2).expand(B, Fc, K, h, w), 4, idx)
    dots = (fl.unsqueeze(2) * frg).sum(1)
    return torch.where(valid, dots * scale, torch.zeros_like(dots))


def splat(cost: torch.Tensor, disp: torch.Tensor, D: torch.Tensor, radius: int,
          levels: int) -> torch.Tensor:
    """Sparse displacement encoding (docs/model.md section 3).

    ``cost, disp: [B,K,h,w]``; ``D: [B,1,h,w]`` current quarter disparity, used as a
    constant (detached). For level ``l``: ``r = (disp - D)/2^l``, ``b0 = floor(r)``,
    ``a = r - b0``; bin ``b0`` gets ``(1-a)*cost``, bin ``b0+1`` gets ``a*cost``; bins with
    ``|b| > radius`` are dropped; channel ``l*(2r+1) + b + radius``. Sums duplicates,
    zero elsewhere. Returns ``[B, levels*(2*radius+1), h, w]``; differentiable in ``cost``.
    """
    D = D.detach()
    nb = 2 * radius + 1
    B, K, h, w = cost.shape
    inv = cost.new_tensor([1.0 / 2 ** lvl for lvl in range(levels)]).view(1, levels, 1, 1, 1)
    r = (disp.to(cost.dtype) - D).unsqueeze(1) * inv          # [B,L,K,h,w]
    b0 = torch.floor(r)
    a = r - b0
    # Each level owns nb+2 slots; the first and last collect dropped bins.
    base = (torch.arange(levels, device=cost.device) * (nb + 2) + radius + 1).view(1, levels, 1, 1, 1)
    c = cost.unsqueeze(1)
    keep0 = b0.abs() <= radius
    keep1 = (b0 + 1).abs() <= radius
    drop = torch.zeros_like(b0)
    slot0 = (torch.where(keep0, b0, drop).long() + base).masked_fill(~keep0, 0)
    slot1 = (torch.where(keep1, b0 + 1, drop).long() + base).masked_fill(~keep1, 0)
    val0 = torch.where(keep0, (1 - a) * c, torch.zeros_like(a))
    val1 = torch.where(keep1, a * c, torch.zeros_like(a))
    slots = torch.cat([slot0, slot1], 2).view(B, -1, h, w)
    vals = torch.cat([val0, val1], 2).view(B, -1, h, w)
    buf = cost.new_zeros(B, levels * (nb + 2), h, w).scatter_add(1, slots, vals)
    return buf.view(B, levels, nb + 2, h, w)[:, :, 1: nb + 1].reshape(B, levels * nb, h, w)


def convex_upsample(D: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Convex 4x upsampling with replicate borders (docs/model.md section 5).

    ``D [B,1,h,w]`` quarter disparity, ``mask [B,144,h,w]`` logits (already scaled).
    Channel ``n*16 + i*4 + j``; neighbour ``n = (dy+1)*3 + (dx+1)``. Returns
    ``[B, 4h, 4w]`` full-resolution disparity ``sum_n softmax_n * 4*D(clamped nb)``.
    """
    B, _, h, w = D.shape
    m = mask.view(B, 9, 4, 4, h, w).softmax(1)
    Dp = F.pad(4.0 * D, (1, 1, 1, 1), mode="replicate")
    nbrs = torch.stack([Dp[:, 0, dy: dy + h, dx: dx + w] for dy in range(3) for dx in range(3)], 1)
    up = (m * nbrs.view(B, 9, 1, 1, h, w)).sum(1)          # [B,4,4,h,w] (i, j, y, x)
    return up.permute(0, 3, 1, 4, 2).reshape(B, 4 * h, 4 * w)


# ---------------------------------------------------------------------------
# Modules
# ---------------------------------------------------------------------------

def _conv(cin: int, cout: int, k: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=True)


class ResBlock(nn.Module):
    """``t = relu(t_in + conv2(relu(conv1(t_in))))``."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1 = _conv(c, c, 3)
        self.conv2 = _conv(c, c, 3)

    def forward(self, t):
        return F.relu(t + self.conv2(F.relu(self.conv1(t))))


class Encoder(nn.Module):
    """Shared encoder: stem (s2) -> down (s2) -> res blocks -> 1x1 head."""

    def __init__(self, cfg: ScvConfig):
        super().__init__()
        self.stem = _conv(3, cfg.stem_channels, 3, stride=2)
        self.down = _conv(cfg.stem_channels, cfg.trunk_channels, 3, stride=2)
        self.nr = cfg.res_blocks
        for i in range(cfg.res_blocks):
            setattr(self, f"res{i}", ResBlock(cfg.trunk_channels))
        self.head = _conv(cfg.trunk_channels, cfg.feature_channels, 1)

    def forward(self, x):
        """Returns ``(normalised features [B,F,h,w], trunk [B,c1,h,w])``."""
        t = F.relu(self.stem(x))
        t = F.relu(self.down(t))
        for i in range(self.nr):
            t = getattr(self, f"res{i}")(t)
        f = self.head(t)
        f = f / f.norm(dim=1, keepdim=True).clamp(min=1e-6)
        return f, t


class Context(nn.Module):
    def __init__(self, cfg: ScvConfig):
        super().__init__()
        self.conv = _conv(cfg.trunk_channels, cfg.hidden_channels + cfg.context_channels, 1)
        self.hc = cfg.hidden_channels

    def forward(self, trunk):
        y = self.conv(trunk)
        return torch.tanh(y[:, : self.hc]), F.relu(y[:, self.hc:])


class Cost(nn.Module):
    def __init__(self):
        super().__init__()
        # s = exp(log_scale); cosine similarities need a temperature ~10 to be peaky.
        self.log_scale = nn.Parameter(torch.tensor([math.log(10.0)]))


class Gru(nn.Module):
    def __init__(self, cfg: ScvConfig):
        super().__init__()
        cin = cfg.hidden_channels + cfg.motion_channels + cfg.context_channels
        g = cfg.gru_kernel
        self.z = _conv(cin, cfg.hidden_channels, g)
        self.r = _conv(cin, cfg.hidden_channels, g)
        self.q = _conv(cin, cfg.hidden_channels, g)

    def forward(self, h, x):
        hx = torch.cat([h, x], 1)
        z = torch.sigmoid(self.z(hx))
        r = torch.sigmoid(self.r(hx))
        q = torch.tanh(self.q(torch.cat([r * h, x], 1)))
        return (1 - z) * h + z * q


class Update(nn.Module):
    def __init__(self, cfg: ScvConfig):
        super().__init__()
        M = cfg.motion_channels
        self.corr = _conv(cfg.corr_channels, M, 1)
        self.motion = _conv(M + 1, M - 1, 3)
        self.gru = Gru(cfg)
        self.head1 = _conv(cfg.hidden_channels, cfg.head_channels, 3)
        self.head2 = _conv(cfg.head_channels, 1, 3)

    def forward(self, h, ctx, corr, D):
        """One iteration: returns ``(h_new, delta_D)``."""
        c = F.relu(self.corr(corr))
        m = F.relu(self.motion(torch.cat([c, D], 1)))
        x = torch.cat([m, D, ctx], 1)
        h = self.gru(h, x)
        dD = self.head2(F.relu(self.head1(h)))
        return h, dD


class Upsampler(nn.Module):
    def __init__(self, cfg: ScvConfig):
        super().__init__()
        self.conv1 = _conv(cfg.hidden_channels, cfg.upsample_channels, 3)
        self.conv2 = _conv(cfg.upsample_channels, 144, 1)

    def forward(self, h):
        """Mask logits ``[B,144,h,w]`` including the 0.25 training scale."""
        return MASK_SCALE * self.conv2(F.relu(self.conv1(h)))


class ScvStereo(nn.Module):
    """The SCV-Stereo reference network (docs/model.md)."""

    def __init__(self, cfg: ScvConfig):
        super().__init__()
        self.cfg = cfg
        self.enc = Encoder(cfg)
        self.ctx = Context(cfg)
        self.cost = Cost()
        self.upd = Update(cfg)
        self.up = Upsampler(cfg)

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int | None = None,
                init_disp: torch.Tensor | None = None, init_hidden: torch.Tensor | None = None,
                return_internals: bool = False, upsample_all: bool | None = None,
                return_volume: bool = False):
        """Run ``iters`` update iterations.

        Args:
            left, right: ``[B, H, W, 3]`` RGB, uint8 or float in 0..255.
            iters: number of iterations ``N`` (default ``cfg.iters``), ``>= 1``.
            init_disp: optional warm-start quarter disparity ``[B,1,h,w]`` (padded size).
            init_hidden: optional warm-start hidden state ``[B,Hc,h,w]``. Both or neither.
            return_internals: also return the fixture tensors (batched, with a leading B).
            upsample_all: upsample after every iteration (default: ``self.training``);
                otherwise only after the last, as an engine does.
            return_volume: also return the dense cost volume ``[B,Dq,h,w]`` **with**
                gradient (for the cost-volume cross-entropy loss).

        Returns a dict with ``disp_full`` (list of ``[B,H,W]``, one per upsampled
        iteration, last = final), ``disp`` (final quarter ``D [B,1,h,w]``), ``hidden``
        (final ``[B,Hc,h,w]``), ``residuals`` (list of ``mean|dD|`` floats), and
        optionally ``internals`` / ``volume``.
        """
        cfg = self.cfg
        N = cfg.iters if iters is None else int(iters)
        if N < 1:
            raise ValueError(f"iters must be >= 1, got {N}")
        if left.shape != right.shape:
            raise ValueError(f"left {tuple(left.shape)} and right {tuple(right.shape)} differ")
        if (init_disp is None) != (init_hidden is None):
            raise ValueError("a warm start needs both init_disp and init_hidden")
        if upsample_all is None:
            upsample_all = self.training
        B, H, W, _ = left.shape
        dtype = self.cost.log_scale.dtype
        xl = pad_to_multiple(normalise_input(left, dtype))
        xr = pad_to_multiple(normalise_input(right, dtype))
        h_q, w_q = xl.shape[2] // 4, xl.shape[3] // 4

        feats, trunk = self.enc(torch.cat([xl, xr], 0))
        fl, fr = feats[:B], feats[B:]
        h0, ctx = self.ctx(trunk[:B])
        scale = self.cost.log_scale.exp()

        Dq = cfg.num_candidates
        volume = None
        if return_volume:
            volume = cost_volume(fl, fr, Dq, scale)
            sel_vol = volume.detach()
        else:
            with torch.no_grad():
                sel_vol = cost_volume(fl, fr, Dq, scale)
        with torch.no_grad():
            _, tk_disp = topk_select(sel_vol, cfg.top_k)
        tk_cost = gather_costs(fl, fr, tk_disp, scale)

        if init_disp is not None:
            exp_shape = (B, 1, h_q, w_q)
            if tuple(init_disp.shape) != exp_shape:
                raise ValueError(f"init_disp must be {exp_shape}, got {tuple(init_disp.shape)}")
            if tuple(init_hidden.shape) != (B, cfg.hidden_channels, h_q, w_q):
                raise ValueError(f"init_hidden must be {(B, cfg.hidden_channels, h_q, w_q)}, "
                                 f"got {tuple(init_hidden.shape)}")
            # a warm start begins inside the searched range 0..Dq (quarter px), as in the engine
            D = torch.nan_to_num(init_disp.to(dtype), nan=0.0).clamp(0.0, float(Dq))
            hid = init_hidden.to(dtype)
        else:
            D = torch.zeros(B, 1, h_q, w_q, dtype=dtype, device=fl.device)
            hid = h0

        internals = {}
        if return_internals:
            internals.update({
                "features.left": fl, "features.right": fr, "context": ctx,
                "hidden.init": hid, "topk.cost": tk_cost, "topk.disp": tk_disp.to(dtype),
            })
        preds, residuals = [], []
        for i in range(1, N + 1):
            D = D.detach()  # RAFT-style: no gradient through the recurrence of D
            corr = splat(tk_cost, tk_disp, D, cfg.radius, cfg.levels)
            if return_internals and i == 1:
                internals["corr.iter1"] = corr
            hid, dD = self.upd(hid, ctx, corr, D)
            D = D + dD
            residuals.append(float(dD.detach().abs().mean()))
            if return_internals:
                internals[f"disp.iter{i}"] = D
            if upsample_all or i == N:
                preds.append(convex_upsample(D, self.up(hid))[:, :H, :W])
        out = {"disp_full": preds, "disp": D, "hidden": hid, "residuals": residuals}
        if return_internals:
            internals["hidden.final"] = hid
            internals["disp.full"] = preds[-1]
            out["internals"] = internals
        if return_volume:
            out["volume"] = volume
        return out


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def input_scale_quarters(scale: float) -> int:
    """The engine's input scale (``--input-scale``) in quarters: a multiple of 0.25 in [1, 4]."""
    q = scale * 4
    if not (math.isfinite(q) and q == int(q) and 4 <= q <= 16):
        raise ValueError(f"input scale {scale!r} is not a multiple of 0.25 from 1 to 4")
    return int(q)


def scaled_len(n: int, scale: float) -> int:
    """A length in input pixels on the network's grid at ``scale``: ``n * scale`` rounded half
    up (``InputScale::scaled_len`` in kernels/src/engine.rs)."""
    return (n * input_scale_quarters(scale) + 2) // 4


def _bilinear_axis(n: int, m: int):
    """``(lo, hi, frac)`` of one axis resized from ``n`` to ``m`` pixels on OpenCV's
    INTER_LINEAR grid, ``frac`` in 1/2048 (kernels/src/image.rs, ``BilinearAxis``)."""
    x = np.arange(m, dtype=np.int64)
    num = (2 * x + 1) * n - m
    pos = np.maximum(num, 0)
    lo = pos // (2 * m)
    frac = np.where(num > 0, ((pos % (2 * m)) * 2048 + m) // (2 * m), 0)
    carry = frac == 2048
    lo, frac = lo + carry, np.where(carry, 0, frac)
    clamp = lo + 1 >= n
    lo = np.where(clamp, n - 1, lo)
    hi = np.where(clamp, n - 1, np.minimum(lo + 1, n - 1))
    return lo, hi, np.where(clamp, 0, frac)


def resize_u8(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """``[H, W, C]`` uint8 resized bilinearly to ``[height, width, C]`` as the Rust engine does
    at an input scale above 1 (kernels/src/image.rs, ``resize_horizontal_rows`` and
    ``resize_vertical_rows``): output pixel ``(X, Y)`` samples the input at ``((X + 1/2) W / width - 1/2, (Y + 1/2) H / height - 1/2)`` clamped to
    the image, each axis' weight rounded to 11 bits, the value rounded half up (OpenCV's
    ``INTER_LINEAR`` for 8-bit images). At 2x the weights are 9/16, 3/16, 3/16, 1/16."""
    if img.dtype != np.uint8 or img.ndim != 3:
        raise ValueError(f"expected an [H, W, C] uint8 image, got {img.dtype} {img.shape}")
    a = img.astype(np.int64)
    H, W, _ = a.shape
    xlo, xhi, fx = _bilinear_axis(W, width)
    ylo, yhi, fy = _bilinear_axis(H, height)
    fx, fy = fx[None, :, None], fy[:, None, None]
    top = (2048 - fx) * a[ylo][:, xlo] + fx * a[ylo][:, xhi]
    bottom = (2048 - fx) * a[yhi][:, xlo] + fx * a[yhi][:, xhi]
    return (((2048 - fy) * top + fy * bottom + (1 << 21)) >> 22).astype(np.uint8)


def _area_matrix(n: int, m: int) -> np.ndarray:
    """``[m, n]`` weights: output ``x`` is the mean over ``[x, x + 1) * n / m`` of the source."""
    a = np.arange(m)[:, None] * n
    j = np.arange(n)[None, :] * m
    overlap = np.clip(np.minimum(a + n, j + m) - np.maximum(a, j), 0, None)
    return overlap / n


def area_downsample_disparity(disp: np.ndarray, height: int, width: int) -> np.ndarray:
    """Disparity on the network's grid ``[h, w]`` -> ``[height, width]`` in input pixels: the
    mean over each output pixel's footprint (overlap-weighted), times ``width / w`` (the
    engine's output at an input scale above 1)."""
    h, w = disp.shape
    out = _area_matrix(h, height) @ disp.astype(np.float64) @ _area_matrix(w, width).T
    return (out * (width / w)).astype(np.float32)

