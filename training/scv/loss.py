"""Training losses (docs/model.md section 7).

* :func:`sequence_loss` — eq. (4) of the paper: ``sum_i w_i * mean_valid smoothL1(d_i - gt)``
  with ``w_i = alpha^(N-i) / sum_j alpha^(N-j)``, ``alpha = 0.8``; valid pixels have finite
  ``0 <= gt < max_disparity_px``. The mean is over all valid pixels of the batch. The paper's
  smooth-L1 has ``beta = 1`` px (quadratic below 1 px, so its gradient fades with sub-pixel
  errors); ``beta = 0`` is plain L1, whose gradient keeps its size down to 0 px.
* :func:`cost_volume_ce` — cross-entropy between ``softmax_d C(p, .)`` over all ``Dq``
  candidates and a two-bin linear target at ``gt/4`` at quarter resolution.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def valid_mask(gt: torch.Tensor, max_disparity_px: float) -> torch.Tensor:
    return torch.isfinite(gt) & (gt >= 0) & (gt < max_disparity_px)


def sequence_weights(n: int, alpha: float = 0.8) -> list[float]:
    raw = [alpha ** (n - i) for i in range(1, n + 1)]
    s = sum(raw)
    return [r / s for r in raw]


def sequence_loss(preds: list[torch.Tensor], gt: torch.Tensor, max_disparity_px: float,
                  alpha: float = 0.8, valid: torch.Tensor | None = None,
                  beta_px: float = 1.0) -> torch.Tensor:
    """Eq. (4). ``preds``: list of ``[B,H,W]`` (iteration 1..N); ``gt``: ``[B,H,W]``.

    ``beta_px`` is the smooth-L1 threshold in pixels (1: the paper; 0: plain L1).

    ``valid`` (optional, bool ``[B,H,W]``) is and-ed with the GT validity rule.
    Returns 0 (with gradient) when no pixel is valid.
    """
    if not beta_px >= 0:
        raise ValueError(f"beta_px must be >= 0, got {beta_px}")
    v = valid_mask(gt, max_disparity_px)
    if valid is not None:
        v = v & valid
    n_valid = v.sum()
    gt0 = torch.where(v, gt, torch.zeros_like(gt))
    total = preds[-1].new_zeros(())
    for w, p in zip(sequence_weights(len(preds), alpha), preds):
        if p.shape != gt.shape:
            raise ValueError(f"prediction {tuple(p.shape)} and ground truth {tuple(gt.shape)} differ")
        if beta_px == 0:
            e = (p - gt0).abs()
        else:
            e = F.smooth_l1_loss(p, gt0, reduction="none", beta=beta_px)
        total = total + w * (e * v).sum() / n_valid.clamp(min=1)
    return total


def quarter_gt(gt: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Quarter-resolution GT in quarter pixels: ``gt(4y, 4x) / 4`` (NaN outside the image).

    Quarter pixel ``(y, x)`` is centred on full-resolution pixel ``(4y, 4x)`` (two
    stride-2, pad-1, 3x3 convolutions), so that is where its match is measured.
    """
    B, H, W = gt.shape
    g = torch.full((B, 4 * h, 4 * w), float("nan"), dtype=gt.dtype, device=gt.device)
    g[:, :H, :W] = gt
    return g[:, ::4, ::4][:, :h, :w] / 4.0


def cost_volume_ce(volume: torch.Tensor, gt: torch.Tensor, max_disparity_px: float,
                   valid: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy of the dense costs against a two-bin target at ``gt/4``.

    ``volume [B,Dq,h,w]`` (with gradient), ``gt [B,H,W]`` full resolution, ``valid``
    optional full-resolution bool mask (e.g. non-occluded). Pixels whose target bins
    fall outside ``0..Dq-1`` or whose match lies left of the image are ignored.
    Mean over the used quarter pixels; 0 when there are none.
    """
    B, Dq, h, w = volume.shape
    t = quarter_gt(gt, h, w)
    ok = torch.isfinite(t) & (t >= 0) & (t * 4 < max_disparity_px) & (t <= Dq - 1)
    if valid is not None:
        vq = torch.zeros((B, 4 * h, 4 * w), dtype=torch.bool, device=gt.device)
        vq[:, : gt.shape[1], : gt.shape[2]] = valid
        ok = ok & vq[:, ::4, ::4][:, :h, :w]
    xs = torch.arange(w, device=gt.device, dtype=gt.dtype).view(1, 1, w)
    t0 = torch.where(ok, t, torch.zeros_like(t))
    b0 = torch.floor(t0)
    ok = ok & (xs - torch.ceil(t0) >= 0)
    a = t0 - b0
    target = volume.new_zeros(B, Dq + 1, h, w)
    b0l = b0.long().clamp(0, Dq - 1).unsqueeze(1)
    target.scatter_add_(1, b0l, (1 - a).unsqueeze(1).to(volume.dtype))
    target.scatter_add_(1, b0l + 1, a.unsqueeze(1).to(volume.dtype))
    target = target[:, :Dq]
    logp = F.log_softmax(volume, dim=1)
    ce = -(target * logp).sum(1)
    n = ok.sum()
    return (ce * ok).sum() / n.clamp(min=1)
