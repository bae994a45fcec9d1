"""Sparse displacement encoding (docs/model.md section 3) against a naive loop."""
import math

import numpy as np
import torch

from scv.model import splat


def naive_splat(cost, disp, D, radius, levels):
    B, K, h, w = cost.shape
    nb = 2 * radius + 1
    out = np.zeros((B, levels * nb, h, w))
    for b in range(B):
        for y in range(h):
            for x in range(w):
                for k in range(K):
                    for lvl in range(levels):
                        r = (float(disp[b, k, y, x]) - float(D[b, 0, y, x])) / 2 ** lvl
                        b0 = math.floor(r)
                        a = r - b0
                        for bb, wt in ((b0, 1 - a), (b0 + 1, a)):
                            if abs(bb) <= radius:
                                out[b, lvl * nb + bb + radius, y, x] += wt * float(cost[b, k, y, x])
    return out


def test_splat_matches_naive_loop():
    g = torch.Generator().manual_seed(0)
    B, K, h, w = 2, 8, 3, 5
    cost = torch.randn(B, K, h, w, generator=g, dtype=torch.float64)
    disp = torch.randint(0, 48, (B, K, h, w), generator=g)
    D = torch.rand(B, 1, h, w, generator=g, dtype=torch.float64) * 50 - 1
    # exercise exact-integer offsets, duplicates and bins at the +-radius edge
    disp[0, :2, 0, 0] = 7
    D[0, 0, 0, 0] = 3.0
    D[1, 0, 1, 1] = float(disp[1, 0, 1, 1]) - 4.5
    got = splat(cost, disp, D, 4, 5).numpy()
    ref = naive_splat(cost, disp, D, 4, 5)
    assert got.shape == (B, 45, h, w)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_splat_other_radius_and_levels():
    g = torch.Generator().manual_seed(1)
    cost = torch.randn(1, 4, 2, 3, generator=g, dtype=torch.float64)
    disp = torch.randint(0, 20, (1, 4, 2, 3), generator=g)
    D = torch.rand(1, 1, 2, 3, generator=g, dtype=torch.float64) * 20
    np.testing.assert_allclose(splat(cost, disp, D, 2, 3).numpy(), naive_splat(cost, disp, D, 2, 3),
                               rtol=1e-12, atol=1e-12)


def test_splat_single_candidate_values():
    # one candidate at d=5, D=3.25 -> level 0: r=1.75 -> bins 1 (0.25c) and 2 (0.75c)
    cost = torch.tensor([2.0], dtype=torch.float64).view(1, 1, 1, 1)
    disp = torch.tensor([5]).view(1, 1, 1, 1)
    D = torch.tensor([3.25], dtype=torch.float64).view(1, 1, 1, 1)
    out = splat(cost, disp, D, 4, 5)[0, :, 0, 0]
    assert torch.isclose(out[4 + 1], torch.tensor(0.5, dtype=torch.float64))
    assert torch.isclose(out[4 + 2], torch.tensor(1.5, dtype=torch.float64))
    # level 1: r=0.875 -> bins 0 (0.125c) and 1 (0.875c)
    assert torch.isclose(out[9 + 4], torch.tensor(0.25, dtype=torch.float64))
    assert torch.isclose(out[9 + 5], torch.tensor(1.75, dtype=torch.float64))
    assert abs(float(out.sum()) - 2.0 * 5) < 1e-12  # every level keeps the full cost here


def test_splat_gradient_only_through_costs():
    cost = torch.randn(1, 8, 2, 2, dtype=torch.float64, requires_grad=True)
    disp = torch.randint(0, 10, (1, 8, 2, 2))
    D = (torch.rand(1, 1, 2, 2, dtype=torch.float64) * 5).requires_grad_(True)
    w = torch.randn(1, 45, 2, 2, dtype=torch.float64)
    (splat(cost, disp, D, 4, 5) * w).sum().backward()
    assert cost.grad is not None and cost.grad.abs().sum() > 0
    assert D.grad is None  # D is a constant in the encoding
