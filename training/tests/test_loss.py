"""Loss functions against hand computations."""
import math

import torch

from scv.loss import cost_volume_ce, sequence_loss, sequence_weights


def smooth_l1(e):
    e = abs(e)
    return 0.5 * e * e if e < 1 else e - 0.5


def test_sequence_weights():
    w = sequence_weights(3, 0.8)
    s = 0.64 + 0.8 + 1.0
    assert [round(v, 12) for v in w] == [round(0.64 / s, 12), round(0.8 / s, 12), round(1.0 / s, 12)]


def test_sequence_loss_hand_computation():
    gt = torch.tensor([[[1.0, 2.0, float("nan"), -1.0], [5.0, 200.0, 0.0, 3.0]]], dtype=torch.float64)
    p1 = torch.tensor([[[1.5, 0.0, 9.0, 9.0], [5.0, 0.0, 0.25, 7.0]]], dtype=torch.float64)
    p2 = torch.tensor([[[1.0, 2.5, 9.0, 9.0], [4.0, 0.0, 0.0, 3.0]]], dtype=torch.float64)
    valid = [(0, 0), (0, 1), (1, 0), (1, 2), (1, 3)]  # nan, negative, >= 192 are invalid
    wts = [0.8 / 1.8, 1.0 / 1.8]
    ref = 0.0
    for w, p in zip(wts, (p1, p2)):
        ref += w * sum(smooth_l1(float(p[0, y, x] - gt[0, y, x])) for y, x in valid) / len(valid)
    got = sequence_loss([p1, p2], gt, 192)
    assert math.isclose(float(got), ref, rel_tol=1e-12)


def test_sequence_loss_beta_zero_is_l1_and_beta_scales_the_quadratic_part():
    gt = torch.tensor([[[1.0, 2.0, 10.0]]], dtype=torch.float64)
    p = torch.tensor([[[1.3, 0.5, 10.05]]], dtype=torch.float64)
    errs = [0.3, 1.5, 0.05]
    l1 = sequence_loss([p], gt, 192, beta_px=0.0)
    assert math.isclose(float(l1), sum(errs) / 3, rel_tol=1e-12)
    b = 0.1
    ref = sum((0.5 * e * e / b if e < b else e - 0.5 * b) for e in errs) / 3
    assert math.isclose(float(sequence_loss([p], gt, 192, beta_px=b)), ref, rel_tol=1e-12)
    # plain L1's gradient has the same size at 0.05 px as at 1.5 px
    q = p.clone().requires_grad_(True)
    sequence_loss([q], gt, 192, beta_px=0.0).backward()
    assert torch.allclose(q.grad.abs(), torch.full_like(q.grad, 1 / 3))
    try:
        sequence_loss([p], gt, 192, beta_px=-1.0)
    except ValueError as e:
        assert "beta_px" in str(e)
    else:
        raise AssertionError("a negative beta was accepted")


def test_sequence_loss_extra_mask_and_empty():
    gt = torch.full((1, 2, 2), float("nan"), dtype=torch.float64)
    p = torch.zeros(1, 2, 2, dtype=torch.float64, requires_grad=True)
    l = sequence_loss([p], gt, 192)
    assert float(l.detach()) == 0.0
    l.backward()


def test_cost_volume_ce_hand_computation():
    # one quarter pixel row: h=1, w=4 -> full res 4x16; gt at (0, 12) -> quarter x=3
    Dq = 4
    vol = torch.tensor([0.3, -0.2, 1.0, 0.5], dtype=torch.float64).view(1, Dq, 1, 1).repeat(1, 1, 1, 4)
    gt = torch.full((1, 4, 16), float("nan"), dtype=torch.float64)
    gt[0, 0, 12] = 5.0   # quarter disparity 1.25 -> bins 1 (0.75) and 2 (0.25)
    gt[0, 0, 0] = 4.0    # quarter x=0 with d=1: match left of the image -> ignored
    logp = torch.log_softmax(vol[0, :, 0, 0], 0)
    ref = -(0.75 * logp[1] + 0.25 * logp[2])
    got = cost_volume_ce(vol, gt, 16)
    assert math.isclose(float(got), float(ref), rel_tol=1e-12)
    # a validity mask that excludes the pixel leaves nothing
    valid = torch.ones(1, 4, 16, dtype=torch.bool)
    valid[0, 0, 12] = False
    assert float(cost_volume_ce(vol, gt, 16, valid=valid)) == 0.0
