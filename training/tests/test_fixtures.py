"""Golden fixtures: present, named as in docs/model.md, consistent, reproducible."""
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "fixtures" / "golden.safetensors"
MODEL = ROOT / "models" / "fast.safetensors"

pytestmark = pytest.mark.skipif(not GOLDEN.exists() or not MODEL.exists(),
                                reason="fixtures or models/fast.safetensors not generated yet")


def load():
    with safe_open(str(GOLDEN), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def test_names_and_shapes():
    from scv.export import load_model
    t, meta = load()
    model, _ = load_model(MODEL)
    cfg = model.cfg
    H, W = int(meta["height"]), int(meta["width"])
    h, w = H // 4, W // 4
    for p, n in (("a", 8), ("b", 2)):
        exp = {"left": (H, W, 3), "right": (H, W, 3), "features.left": (cfg.feature_channels, h, w),
               "features.right": (cfg.feature_channels, h, w), "context": (cfg.context_channels, h, w),
               "hidden.init": (cfg.hidden_channels, h, w), "topk.cost": (cfg.top_k, h, w),
               "topk.disp": (cfg.top_k, h, w), "corr.iter1": (cfg.corr_channels, h, w),
               "hidden.final": (cfg.hidden_channels, h, w), "disp.full": (H, W)}
        exp.update({f"disp.iter{i}": (1, h, w) for i in range(1, n + 1)})
        for k, shp in exp.items():
            assert tuple(t[f"{p}.{k}"].shape) == shp, k
            assert t[f"{p}.{k}"].dtype == torch.float32
    assert tuple(t["a.confidence"].shape) == (H, W)
    c = t["a.confidence"]
    assert float(c.min()) >= 0.0 and float(c.max()) <= 1.0
    assert len(t) == 2 * 11 + 8 + 2 + 1
    assert torch.equal(t["b.hidden.init"], t["a.hidden.final"])


def test_fixture_matches_the_f32_model():
    """The shipped f32 model (what an engine computes) agrees with the f64 fixture."""
    from scv.export import load_model
    import hashlib
    t, meta = load()
    assert meta["model_sha256"] == hashlib.sha256(MODEL.read_bytes()).hexdigest(), \
        "fixtures are stale: rerun tests/fixtures/make_fixtures.py"
    model, _ = load_model(MODEL)
    with torch.no_grad():
        a = model(t["a.left"][None], t["a.right"][None], iters=8)
        b = model(t["b.left"][None], t["b.right"][None], iters=2, init_disp=a["disp"], init_hidden=a["hidden"])
    assert (a["disp_full"][-1][0] - t["a.disp.full"]).abs().max() < 0.01
    assert (b["disp_full"][-1][0] - t["b.disp.full"]).abs().max() < 0.01
    assert (a["disp"][0] - t["a.disp.iter8"]).abs().max() < 1e-3


def test_regeneration_is_bit_exact(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "tests" / "fixtures" / "make_fixtures.py"),
                        "--model", str(MODEL), "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "golden.safetensors").read_bytes() == GOLDEN.read_bytes()
