"""Cost volume, top-K selection (tie rule) and where gradients flow."""
import numpy as np
import torch
import torch.nn.functional as F

from scv.model import cost_volume, gather_costs, topk_select


def naive_volume(fl, fr, Dq, s):
    B, C, h, w = fl.shape
    v = np.zeros((B, Dq, h, w))
    for b in range(B):
        for y in range(h):
            for x in range(w):
                for d in range(Dq):
                    if x - d >= 0:
                        v[b, d, y, x] = s * float((fl[b, :, y, x] * fr[b, :, y, x - d]).sum())
    return v


def feats(seed, B=1, C=6, h=3, w=11):
    g = torch.Generator().manual_seed(seed)
    fl = F.normalize(torch.randn(B, C, h, w, generator=g, dtype=torch.float64), dim=1)
    fr = F.normalize(torch.randn(B, C, h, w, generator=g, dtype=torch.float64), dim=1)
    return fl, fr


def test_cost_volume_matches_naive_and_zero_left_of_image():
    fl, fr = feats(0)
    s = torch.tensor([3.0], dtype=torch.float64)
    vol = cost_volume(fl, fr, 14, s)  # Dq > w: candidates beyond the row are all 0
    np.testing.assert_allclose(vol.numpy(), naive_volume(fl, fr, 14, 3.0), rtol=1e-12, atol=1e-12)
    assert torch.all(vol[:, 11:] == 0)


def test_topk_sorted_descending_ties_to_lower_d():
    vol = torch.tensor([0.0, 2.0, 0.5, 2.0, -1.0, 0.5, 0.0, 3.0], dtype=torch.float64).view(1, 8, 1, 1)
    cost, disp = topk_select(vol, 5)
    assert cost[0, :, 0, 0].tolist() == [3.0, 2.0, 2.0, 0.5, 0.5]
    assert disp[0, :, 0, 0].tolist() == [7, 1, 3, 2, 5]
    # many exact zeros (x - d < 0 region): lower d first
    vol = torch.zeros(1, 10, 1, 1, dtype=torch.float64)
    vol[0, 0] = -0.3
    _, disp = topk_select(vol, 4)
    assert disp[0, :, 0, 0].tolist() == [1, 2, 3, 4]


def test_topk_matches_bruteforce_on_random_volume():
    fl, fr = feats(2, B=2, h=4, w=20)
    vol = cost_volume(fl, fr, 16, torch.tensor([5.0], dtype=torch.float64))
    cost, disp = topk_select(vol, 8)
    v = vol.numpy()
    for b in range(2):
        for y in range(4):
            for x in range(20):
                order = sorted(range(16), key=lambda d: (-v[b, d, y, x], d))[:8]
                assert disp[b, :, y, x].tolist() == order
    assert torch.all(cost[:, :-1] >= cost[:, 1:])


def test_gather_recomputes_selected_costs():
    fl, fr = feats(3, w=15)
    s = torch.tensor([4.0], dtype=torch.float64)
    vol = cost_volume(fl, fr, 12, s)
    cost, disp = topk_select(vol, 8)
    np.testing.assert_allclose(gather_costs(fl, fr, disp, s).numpy(), cost.numpy(), rtol=1e-12, atol=1e-12)


def test_gradients_flow_only_through_the_k_selected_costs():
    fl, fr = feats(4, C=5, h=2, w=13)
    fl.requires_grad_(True)
    fr.requires_grad_(True)
    s = torch.tensor([2.0], dtype=torch.float64)
    with torch.no_grad():
        _, disp = topk_select(cost_volume(fl, fr, 10, s), 4)
    assert not disp.requires_grad
    tk = gather_costs(fl, fr, disp, s)
    wts = torch.randn(tk.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    (tk * wts).sum().backward()
    # analytic gradient: only the selected (x, d) pairs with x - d >= 0 contribute
    gl = np.zeros(fl.shape)
    gr = np.zeros(fr.shape)
    fln, frn = fl.detach().numpy(), fr.detach().numpy()
    for y in range(2):
        for x in range(13):
            for k in range(4):
                d = int(disp[0, k, y, x])
                if x - d < 0:
                    continue
                wk = float(wts[0, k, y, x]) * 2.0
                gl[0, :, y, x] += wk * frn[0, :, y, x - d]
                gr[0, :, y, x - d] += wk * fln[0, :, y, x]
    np.testing.assert_allclose(fl.grad.numpy(), gl, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fr.grad.numpy(), gr, rtol=1e-10, atol=1e-12)
    # and this differs from the gradient through the dense volume (non-selected costs matter there)
    fl2, fr2 = fl.detach().clone().requires_grad_(True), fr.detach().clone().requires_grad_(True)
    cost_volume(fl2, fr2, 10, s).sum().backward()
    assert not np.allclose(fr2.grad.numpy(), gr)


def test_model_selection_ignores_non_selected_right_features():
    """In the model, right features reach the sequence loss only via the K kept costs."""
    from scv.config import ScvConfig
    from scv.model import ScvStereo
    torch.manual_seed(0)
    m = ScvStereo(ScvConfig(top_k=2, max_disparity_px=32)).double()
    l = torch.randint(0, 256, (1, 16, 32, 3), dtype=torch.uint8)
    r = torch.randint(0, 256, (1, 16, 32, 3), dtype=torch.uint8)
    grads = {}
    orig = m.enc.head.forward

    def hooked(x):
        y = orig(x)
        y.register_hook(lambda g: grads.setdefault("head", g))
        return y
    m.enc.head.forward = hooked
    out = m(l, r, iters=2, return_internals=True)
    out["disp_full"][-1].sum().backward()
    g_right = grads["head"][1]  # [F, h, w] gradient at the right image's features (pre-norm)
    disp = out["internals"]["topk.disp"][0].long()
    used = torch.zeros(disp.shape[1:], dtype=torch.bool)  # right columns referenced by a kept cost
    xs = torch.arange(disp.shape[2]).view(1, 1, -1)
    xr = xs - disp
    for k in range(disp.shape[0]):
        ok = xr[k] >= 0
        yy, xx = torch.nonzero(ok, as_tuple=True)
        used[yy, xr[k][ok]] = True
    assert g_right[:, ~used].abs().max() == 0
    assert g_right[:, used].abs().max() > 0
