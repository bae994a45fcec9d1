"""eval.py helpers: KITTI-style hole filling and the GFLOP counter."""
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import eval as ev  # noqa: E402
from scv.config import preset  # noqa: E402
from scv.model import ScvStereo  # noqa: E402


def test_fill_scanline_like_kitti_devkit():
    d = np.array([[0, 5, 0, 0, 3, 0],
                  [0, 0, 0, 0, 0, 0],
                  [7, 0, 2, 2, 0, 0]], np.float32)
    inv = d == 0
    out = ev.fill_scanline(d, inv)
    assert out[0].tolist() == [5, 5, 3, 3, 3, 3]   # holes take min(left, right); ends the nearest
    assert out[1].tolist() == [0] * 6               # an all-invalid row stays 0
    assert out[2].tolist() == [7, 2, 2, 2, 2, 2]


def test_gflops_matches_torch_flop_counter_for_the_convolutions():
    from torch.utils.flop_counter import FlopCounterMode
    for name in ("fast", "accurate"):
        cfg = preset(name)
        m = ScvStereo(cfg).eval()
        H, W, N = 64, 128, 3
        l = torch.zeros(1, H, W, 3, dtype=torch.uint8)
        with FlopCounterMode(display=False) as fc, torch.no_grad():
            m(l, l, iters=N)
        counted = fc.get_total_flops()
        g = ev.gflops(cfg, H=H, W=W, iters=N)
        conv_only = (g["total"] - g["cost"]) * 1e9 - 2.0 * H * W * 9
        assert abs(conv_only - counted) / counted < 1e-9, (name, conv_only, counted)


def test_sgbm_runs_and_is_dense():
    from scv import data as sd
    s = sd.make_sample(sd.val_seed(5), 64, 128)
    d, dt = ev.sgbm(s["left"], s["right"], 64)
    assert d.shape == (64, 128) and np.all(d >= 0) and dt >= 0


def test_errors_by_range_bins_by_ground_truth():
    from scv.metrics import errors_by_range
    gt = np.array([[1.0, 5.0, np.nan, 15.0]])
    pred = np.array([[2.0, 2.0, 0.0, 14.0]])
    bins = errors_by_range([(pred, gt)], [0, 10, 20, 30])
    assert [b["n"] for b in bins] == [2, 1, 0]
    assert bins[0]["epe"] == 2.0 and bins[0]["bias"] == -1.0 and bins[0]["bad2"] == 50.0
    assert bins[1]["epe"] == 1.0 and bins[1]["bias"] == -1.0 and bins[1]["bad2"] == 0.0
    assert np.isnan(bins[2]["epe"])


def test_serving_scale_rule_takes_the_best_motorcycle_epe_within_budget_and_synthetic_bound():
    """The rule of training/runs/RULE-2026-12-14.txt as eval.choose_scale applies it."""
    m = lambda e, b3: {"epe": e, "bad3": b3}
    scaled = {"sgbm": m(8.0, 20.0)}
    motor = {}
    # x1 fine, x1.25 best motorcycle in budget, x1.5 better but over the warm budget, x1.75
    # within budget but synthetic only 1.9x better, x2 has no Rust time.
    for sc, syn, mc in ((1.0, m(2.0, 8.0), 1.6), (1.25, m(3.0, 9.0), 1.5), (1.5, m(3.0, 9.0), 1.3),
                        (1.75, m(4.2, 9.0), 1.2), (2.0, m(3.0, 9.0), 1.1)):
        scaled[ev.skey("f", sc)] = syn
        motor[ev.skey("f", sc)] = {"epe": mc}
    times = {("fast", 1.0): (70, 40), ("fast", 1.25): (140, 90), ("fast", 1.5): (200, 120),
             ("fast", 1.75): (90, 60)}
    pick, excluded = ev.choose_scale("f", "fast", scaled, {"motorcycle": motor}, times)
    assert pick == 1.25
    assert set(excluded) == {1.5, 1.75, 2.0}
    assert "warm 120 ms > 100 ms" in excluded[1.5] and "synthetic" in excluded[1.75]
    # The accurate budget is on cold frames: 200 ms fits 1 s.
    pick, _ = ev.choose_scale("f", "accurate", scaled, {"motorcycle": motor},
                              {("accurate", sc): t for (_, sc), t in times.items()})
    assert pick == 1.5
    assert ev.preset_of(ev.PRESETS["fast"]) == "fast"


def test_long_sequence_policy_keyframes_as_the_daemon_does():
    # daemon/src/warm.rs keyframes_bound_the_age_and_their_interval_follows_the_drift
    import long_sequences as ls
    pol = ls.Policy(kmin=4, kmax=16, limit=0.1)
    pol.record(True)   # the first (cold) frame
    keyframes = []
    for i in range(1, 60):
        if pol.keyframe_due():
            keyframes.append(i)
            pol.record(True, 0.01)
        else:
            pol.record(False)
    assert keyframes == [4, 12, 28, 44]
    for _ in range(40):
        if pol.keyframe_due():
            pol.record(True, 0.5)
        else:
            pol.record(False)
    assert pol.interval == 4
