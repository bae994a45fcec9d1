import math

import numpy as np
import torch

from scv import confidence as C


def test_candidate_confidence_is_the_softmax_mass_near_the_answer():
    cost = torch.tensor([3.0, 2.5, -1.0, 0.0, 2.9, 1.0, -4.0, 0.5], dtype=torch.float64).view(1, 8, 1, 1)
    disp = torch.tensor([10.0, 11.0, 30.0, 2.0, 9.0, 40.0, 12.0, 13.0], dtype=torch.float64).view(1, 8, 1, 1)
    for d in (10.0, 10.4, 11.6, 30.0, 45.0):
        e = np.exp(cost.flatten().numpy())
        near = np.abs(disp.flatten().numpy() - d) <= 1.5
        want = e[near].sum() / e.sum()
        got = float(C.candidate_confidence(cost, disp, torch.tensor(d).view(1, 1, 1, 1))[0, 0, 0])
        assert math.isclose(got, want, rel_tol=1e-12, abs_tol=1e-15)
    nan = C.candidate_confidence(cost, disp, torch.tensor(float("nan")).view(1, 1, 1, 1))
    assert float(nan) == 0.0


def test_quarter_answer_and_upsampling_follow_the_engines_grid():
    # the numbers of kernels/src/confidence.rs's unit tests
    q = np.array([[0.0, 0.4, 0.8], [1.0, 0.6, 0.2]])
    up = C.upsample_quarter(q, 8, 12)
    assert up[0, 0] == 0.0 and abs(up[0, 4] - 0.4) < 1e-6 and abs(up[0, 2] - 0.2) < 1e-6
    assert abs(up[2, 0] - 0.5) < 1e-6 and abs(up[7, 11] - 0.2) < 1e-6
    ans = np.full((6, 10), 40.0)
    ans[4, 8] = 8.0
    D = C.quarter_answer(ans, 2, 3)
    assert D[1, 2] == 2.0 and D[0, 0] == 10.0
    assert C.quarter_answer(np.full((6, 10), 4.0), 2, 3, factor=2.0)[1, 2] == 2.0


def test_sparsification_oracle_and_ause():
    err = np.array([5.0, 1.0, 0.0, 2.0])
    perfect = -err  # most confident = smallest error
    f = np.array([0.0, 0.25, 0.5, 0.75])
    curve = C.sparsification(err, perfect, f)
    assert np.allclose(curve, [2.0, 1.0, 0.5, 0.0])
    assert np.allclose(C.oracle(err, f), curve)
    assert C.ause(curve, C.oracle(err, f), f) == 0.0
    worst = C.sparsification(err, err, f)  # most confident = largest error
    assert C.ause(worst, C.oracle(err, f), f) > 0
    assert C.kept_error_at_density(err, perfect, 0.5) == 0.5
