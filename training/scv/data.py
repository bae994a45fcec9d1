"""Procedural rectified stereo scenes with exact dense ground truth.

A scene is a stack of layers: a background plane plus slanted planar objects
with shaped outlines (ellipses, rotated rectangles, star polygons, thin bars).
Every layer is a plane *in disparity space*, ``d(x, y) = d0 + bx*(x - cx) +
by*(y - cy)`` in left-image coordinates, and carries its own texture attached
to the surface (texture coordinates ``(x - cx, y - cy)``).

* Left view: at each pixel centre the layer with the largest disparity among
  those covering it wins (z-buffer by disparity: larger = closer).
* Right view: the forward warp ``x_r = x - d(x, y)`` of a plane is invertible in
  closed form, ``x = (x_r + d0 - bx*cx + by*(y - cy)) / (1 - bx)``, so every right
  pixel is rendered exactly by that inverse map (no splatting holes), z-buffered
  the same way.
* Ground truth is the left view's z-buffer disparity (exact, dense, float32);
  ``nonocc`` marks left pixels whose point is visible in the right view.

Textures have natural statistics: multi-scale 1/f noise, piecewise-constant
edges, stripes/gratings, photographs that ship inside scikit-image (the
motorcycle pair, which is the real evaluation pair, is never used as a texture),
flat low-texture regions, and mixtures. The two views then get independent
photometric changes (gain per channel, gamma, offset, blur, noise) before
8-bit quantisation.

Sequences (:func:`render_sequence`) move the camera and the objects smoothly
(translation, disparity drift) with occasional scene cuts, for warm-start
training and evaluation.

Determinism: everything derives from ``numpy.random.default_rng(seed)``; the
same seed gives byte-identical output. Seeds ``>= VAL_SEED_BASE`` (10_000_000)
are the held-out validation split; :func:`train_seed` maps any index into the
training range and never produces them.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

VAL_SEED_BASE = 10_000_000
cv2.setNumThreads(1)


def train_seed(index: int) -> int:
    """Seed of the ``index``-th training sample (always ``< VAL_SEED_BASE``)."""
    return int((index * 2654435761 + 12345) % VAL_SEED_BASE)


def val_seed(index: int) -> int:
    """Seed of the ``index``-th held-out validation sample (``>= VAL_SEED_BASE``)."""
    return VAL_SEED_BASE + int(index)


# ---------------------------------------------------------------------------
# Textures
# ---------------------------------------------------------------------------

_PHOTO_NAMES = ("astronaut", "brick", "camera", "cat", "coffee", "coins", "grass", "gravel",
                "hubble_deep_field", "immunohistochemistry", "moon", "page", "retina",
                "rocket", "text", "clock", "cell", "horse")


@functools.lru_cache(maxsize=1)
def _photos() -> tuple[np.ndarray, ...]:
    """Photographs shipped inside scikit-image, as float32 RGB 0..1 (cached)."""
    import skimage.data as skd
    out = []
    for n in _PHOTO_NAMES:
        try:
            im = getattr(skd, n)()
        except Exception:  # pragma: no cover - depends on the installed wheel
            continue
        im = np.asarray(im)
        if im.dtype == bool:
            im = im.astype(np.float32)
        else:
            im = im.astype(np.float32) / (255.0 if im.max() > 1.5 else 1.0)
        if im.ndim == 2:
            im = np.repeat(im[..., None], 3, 2)
        out.append(np.ascontiguousarray(im[..., :3]))
    if not out:
        raise RuntimeError("no scikit-image sample photographs could be loaded")
    return tuple(out)


def _colour(rng) -> np.ndarray:
    return rng.uniform(0.0, 1.0, 3).astype(np.float32)


def _noise_texture(rng, h, w) -> np.ndarray:
    """Multi-scale 1/f^beta noise, coloured."""
    beta = rng.uniform(0.6, 1.6)
    acc = np.zeros((h, w, 3), np.float32)
    scale = rng.uniform(1.0, 3.0)
    s = scale
    amp_total = 0.0
    while s < max(h, w) * 1.5:
        gh, gw = max(2, int(h / s) + 2), max(2, int(w / s) + 2)
        g = rng.standard_normal((gh, gw, 3)).astype(np.float32)
        if rng.random() < 0.7:  # mostly luminance: shared channels
            g = g[..., :1].repeat(3, 2) * 0.8 + 0.2 * g
        up = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC if s > 1.5 else cv2.INTER_NEAREST)
        amp = s ** (beta - 1.0)
        acc += amp * up
        amp_total += amp
        s *= 2.0
    acc /= max(amp_total, 1e-6) * 0.6
    c0, c1 = _colour(rng), _colour(rng)
    t = 1 / (1 + np.exp(-acc * rng.uniform(1.0, 3.0)))
    return c0 + (c1 - c0) * t


def _stripes_texture(rng, h, w) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    th = rng.uniform(0, np.pi)
    period = math.exp(rng.uniform(math.log(3.0), math.log(40.0)))
    ph = rng.uniform(0, 2 * np.pi)
    s = np.sin((x * math.cos(th) + y * math.sin(th)) * 2 * np.pi / period + ph)
    if rng.random() < 0.5:
        s = np.sign(s) * np.minimum(1.0, np.abs(s) * rng.uniform(2, 10))
    t = (0.5 + 0.5 * s)[..., None]
    c0, c1 = _colour(rng), _colour(rng)
    out = c0 + (c1 - c0) * t
    out += rng.normal(0, 0.03, out.shape).astype(np.float32)
    return out


def _edges_texture(rng, h, w) -> np.ndarray:
    """Piecewise-constant rectangles, discs and lines (sharp edges)."""
    out = np.empty((h, w, 3), np.float32)
    out[:] = _colour(rng)
    n = int(rng.integers(8, 60))
    size = max(h, w)
    for _ in range(n):
        c = tuple(float(v) for v in _colour(rng))
        k = rng.integers(0, 3)
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = int(rng.integers(2, max(3, size // 6)))
        if k == 0:
            cv2.rectangle(out, (x0, y0), (x0 + int(rng.integers(2, 2 * r)), y0 + int(rng.integers(2, 2 * r))), c, -1)
        elif k == 1:
            cv2.circle(out, (x0, y0), r, c, -1)
        else:
            cv2.line(out, (x0, y0), (int(rng.integers(0, w)), int(rng.integers(0, h))), c,
                     int(rng.integers(1, 6)))
    out += rng.normal(0, 0.02, out.shape).astype(np.float32)
    return out


def _photo_texture(rng, h, w) -> np.ndarray:
    photos = _photos()
    im = photos[int(rng.integers(0, len(photos)))]
    ph, pw = im.shape[:2]
    scale = math.exp(rng.uniform(math.log(0.5), math.log(2.5)))
    ang = rng.uniform(-30, 30) if rng.random() < 0.5 else 0.0
    M = cv2.getRotationMatrix2D((pw / 2, ph / 2), ang, scale)
    M[0, 2] += w / 2 - pw / 2 + rng.uniform(-pw, pw) * scale * 0.3
    M[1, 2] += h / 2 - ph / 2 + rng.uniform(-ph, ph) * scale * 0.3
    out = cv2.warpAffine(im, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    if rng.random() < 0.5:  # recolour
        out = out @ (np.eye(3, dtype=np.float32) * 0.6 + rng.uniform(0, 0.4, (3, 3)).astype(np.float32))
    return out


def _flat_texture(rng, h, w) -> np.ndarray:
    out = np.empty((h, w, 3), np.float32)
    out[:] = _colour(rng)
    g = cv2.resize(rng.standard_normal((max(2, h // 16), max(2, w // 16), 1)).astype(np.float32),
                   (w, h), interpolation=cv2.INTER_CUBIC)
    out += (0.03 * g)[..., None] if g.ndim == 2 else 0.03 * g
    out += rng.normal(0, 0.005, out.shape).astype(np.float32)
    return out


_TEXTURES = (_noise_texture, _stripes_texture, _edges_texture, _photo_texture, _flat_texture)
_TEXTURE_P = np.array([0.32, 0.12, 0.18, 0.30, 0.08])


def make_texture(rng, h: int, w: int) -> np.ndarray:
    """A random texture ``[h, w, 3]`` float32 (roughly 0..1)."""
    k = rng.choice(len(_TEXTURES), p=_TEXTURE_P)
    t = _TEXTURES[k](rng, h, w)
    if rng.random() < 0.25:  # mixture: modulate by a second texture
        k2 = rng.choice(len(_TEXTURES), p=_TEXTURE_P)
        t2 = _TEXTURES[k2](rng, h, w)
        m = rng.uniform(0.2, 0.6)
        t = (1 - m) * t + m * t2
    return np.clip(t, 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------------
# Scene description
# ---------------------------------------------------------------------------

@dataclass
class Layer:
    d0: float                 # disparity at the layer centre (px, frame 0)
    bx: float                 # d/dx slope (|bx| < 1)
    by: float                 # d/dy slope
    cx: float                 # centre x (px, frame 0)
    cy: float                 # centre y
    shape: str                # "full", "ellipse", "rect", "star", "bar"
    params: tuple             # shape parameters (local coordinates)
    texture: np.ndarray       # [Th, Tw, 3] float32
    tex_off: tuple            # (ox, oy): local (0, 0) -> texture pixel (ox, oy)
    vx: float = 0.0           # velocity per frame (px)
    vy: float = 0.0
    vd: float = 0.0           # disparity drift per frame (px)


@dataclass
class Scene:
    height: int
    width: int
    layers: list = field(default_factory=list)   # back to front (rendering order is irrelevant)
    cam_vx: float = 0.0
    cam_vy: float = 0.0
    right_dy_px: float = 0.0  # vertical misalignment of the right view (px, rectification error)


def _shape_mask(layer: Layer, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    s, p = layer.shape, layer.params
    if s == "full":
        return np.ones(u.shape, bool)
    c, sn = math.cos(p[0]), math.sin(p[0])
    ur = c * u + sn * v
    vr = -sn * u + c * v
    if s == "ellipse":
        return (ur / p[1]) ** 2 + (vr / p[2]) ** 2 <= 1.0
    if s in ("rect", "bar"):
        return (np.abs(ur) <= p[1]) & (np.abs(vr) <= p[2])
    if s == "star":
        radii = np.asarray(p[1])
        n = len(radii)
        ang = (np.arctan2(vr, ur) % (2 * np.pi)) * (n / (2 * np.pi))
        i0 = np.floor(ang).astype(np.int64) % n
        f = ang - np.floor(ang)
        R = radii[i0] * (1 - f) + radii[(i0 + 1) % n] * f
        return ur * ur + vr * vr <= R * R
    raise ValueError(f"unknown shape {s!r}")


def random_scene(rng, height: int, width: int, max_disp: float = 191.0,
                 n_frames: int = 1, motion: float = 0.0, difficulty: float = 1.0,
                 large_disp_frac: float = 0.0, max_yjitter_px: float = 0.0) -> Scene:
    """Sample a scene. ``motion`` (px/frame) scales the velocities for sequences;
    ``difficulty`` in (0, 1] scales the disparity range and object count (curriculum).

    With ``max_yjitter_px > 0``, half of the scenes get a vertical misalignment of the right
    view drawn uniformly in ``[-max_yjitter_px, max_yjitter_px]`` (a rig's residual
    rectification error: constant over a sequence). It is drawn after everything else, and
    ``max_yjitter_px == 0`` draws nothing, so existing seeds render the same scenes.

    The scene's largest disparity is log-uniform between 6 px and the cap, so most scenes
    are shallow; with probability ``large_disp_frac`` it is instead uniform in the upper
    half of the cap (deep scenes with near objects). ``large_disp_frac == 0`` draws no
    extra random number, so existing seeds render the same scenes."""
    H, W = height, width
    cap = min(max_disp, 0.8 * W) * max(0.05, difficulty)
    if large_disp_frac > 0 and rng.random() < large_disp_frac:
        dmax = rng.uniform(0.5, 1.0) * max(cap, 6.01)
    else:
        dmax = math.exp(rng.uniform(math.log(min(6.0, cap)), math.log(max(cap, 6.01))))
    margin = int(motion * n_frames * 1.5) + 24
    sc = Scene(H, W)
    if motion > 0:
        sc.cam_vx = rng.uniform(-1, 1) * motion
        sc.cam_vy = rng.uniform(-0.3, 0.3) * motion

    def tex_for(extent_w, extent_h, bx):
        tw = int((extent_w + dmax + 2 * margin) / (1 - abs(bx))) + 8
        th = int(extent_h + 2 * margin) + 8
        return make_texture(rng, th, tw), (margin + dmax / 2 + rng.uniform(0, 4), th / 2)

    # Background: a plane (often a ground-like vertical slope) at low disparity.
    d_bg = rng.uniform(0.0, 0.35) * dmax
    by = rng.uniform(0, 1) * min(d_bg + 0.5 * dmax, dmax) / H if rng.random() < 0.5 else rng.uniform(-0.1, 0.1) * dmax / H
    bx = rng.uniform(-0.15, 0.15) * dmax / W
    # keep the background within [0, dmax] over the frame
    corners = [d_bg + bx * (x - W / 2) + by * (y - H / 2) for x in (0, W) for y in (0, H)]
    d_bg += max(0.0, -min(corners))
    tex, off = tex_for(W + 2 * margin, H, bx)
    sc.layers.append(Layer(d_bg, bx, by, W / 2, H / 2, "full", (), tex, off,
                           vd=rng.uniform(-0.1, 0.1) * motion))

    n_obj = int(rng.integers(1, 2 + int(round(7 * difficulty))))
    for _ in range(n_obj):
        size = math.exp(rng.uniform(math.log(0.04), math.log(0.45))) * min(H, W) * 1.3
        shape = rng.choice(["ellipse", "rect", "star", "bar"], p=[0.3, 0.3, 0.3, 0.1])
        ang = rng.uniform(0, np.pi)
        if shape == "ellipse" or shape == "rect":
            params = (ang, size * rng.uniform(0.3, 1.0), size * rng.uniform(0.3, 1.0))
        elif shape == "bar":
            params = (ang, size * rng.uniform(1.0, 3.0), max(1.5, size * rng.uniform(0.03, 0.12)))
        else:
            n = int(rng.integers(5, 13))
            params = (ang, tuple(size * rng.uniform(0.35, 1.0, n)))
        ext = size * (3.0 if shape == "bar" else 1.0)
        d0 = rng.uniform(0.15, 1.0) * dmax
        room = max(0.0, min(d0, max_disp - 1 - d0))
        sl = min(0.3, room / max(ext, 1.0)) if rng.random() < 0.7 else 0.0
        obx, oby = rng.uniform(-sl, sl), rng.uniform(-sl, sl)
        cx = rng.uniform(-0.1 * W, 1.1 * W)
        cy = rng.uniform(-0.1 * H, 1.1 * H)
        tex, off = tex_for(2 * ext + 2 * margin, 2 * ext, obx)
        sc.layers.append(Layer(d0, obx, oby, cx, cy, shape, params, tex, off,
                               vx=rng.uniform(-1, 1) * motion, vy=rng.uniform(-0.5, 0.5) * motion,
                               vd=rng.uniform(-0.3, 0.3) * motion))
    if max_yjitter_px > 0 and rng.random() < 0.5:
        sc.right_dy_px = float(rng.uniform(-max_yjitter_px, max_yjitter_px))
    return sc


# ---------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------

def _layer_at(layer: Layer, sc: Scene, t: float):
    cx = layer.cx + (layer.vx + sc.cam_vx) * t
    cy = layer.cy + (layer.vy + sc.cam_vy) * t
    d0 = max(0.0, layer.d0 + layer.vd * t)
    return cx, cy, d0


def _render_at(sc: Scene, t: float, view: str, Y: np.ndarray, X: np.ndarray, colour: bool = True):
    """Render ``view`` at sample positions ``(Y, X)`` (left-image pixel units, any shape);
    without ``colour`` the image stays black (only the z-buffer and layer ids are computed)."""
    img = np.zeros(Y.shape + (3,), np.float32)
    zbuf = np.full(Y.shape, -np.inf, np.float32)
    lid = np.full(Y.shape, -1, np.int16)
    if view == "right" and sc.right_dy_px != 0.0:
        Y = Y + np.float32(sc.right_dy_px)
    for i, L in enumerate(sc.layers):
        cx, cy, d0 = _layer_at(L, sc, t)
        if view == "left":
            xs = X
        elif view == "right":
            xs = (X + d0 - L.bx * cx + L.by * (Y - cy)) / (1.0 - L.bx)
        else:
            raise ValueError(f"view must be 'left' or 'right', got {view!r}")
        u = xs - cx
        v = Y - cy
        d = d0 + L.bx * u + L.by * v
        m = _shape_mask(L, u, v) & (d > zbuf)
        if not m.any():
            continue
        zbuf[m] = d[m]
        lid[m] = i
        if not colour:
            continue
        mapx = (u + L.tex_off[0]).astype(np.float32)
        mapy = (v + L.tex_off[1]).astype(np.float32)
        col = cv2.remap(L.texture, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        img[m] = col[m]
    return img, zbuf, lid


def render_view(sc: Scene, t: float, view: str, supersample: int = 1):
    """Clean render of one view at time ``t``.

    Returns ``(image [H,W,3] float32 0..1, zbuf [H,W] float32 disparity of the visible
    surface at the pixel centre, layer_id [H,W] int16)``. ``view`` is ``"left"`` or
    ``"right"``. With ``supersample = s > 1`` each pixel's colour is the mean of an ``s x s``
    grid of samples over the pixel's area (a camera's area integration: anti-aliased edges,
    the same texture filtering at every sub-pixel phase); zbuf and layer ids stay those of
    the pixel centre.
    """
    H, W = sc.height, sc.width
    Y, X = np.mgrid[0:H, 0:W].astype(np.float32)
    img, zbuf, lid = _render_at(sc, t, view, Y, X, colour=supersample <= 1)
    if supersample > 1:
        s = int(supersample)
        Ys, Xs = ((np.mgrid[0:H * s, 0:W * s].astype(np.float32) + 0.5) / s - 0.5)
        fine, _, _ = _render_at(sc, t, view, Ys, Xs)
        img = fine.reshape(H, s, W, s, 3).mean(axis=(1, 3))
    return img, zbuf, lid


def nonoccluded(gt: np.ndarray, right_zbuf: np.ndarray, tol: float = 0.5) -> np.ndarray:
    """Left pixels whose surface point is visible in the right view.

    Visible: ``x - gt`` lies inside the right image and no surface in front of it
    (right disparity ``> gt + tol``) at either neighbouring right pixel.
    """
    H, W = gt.shape
    X = np.arange(W, dtype=np.float32)[None, :]
    xr = X - gt
    inside = (xr >= 0) & (xr <= W - 1)
    x0 = np.clip(np.floor(xr), 0, W - 1).astype(np.int64)
    x1 = np.clip(x0 + 1, 0, W - 1)
    rows = np.arange(H)[:, None]
    front = np.maximum(right_zbuf[rows, x0], right_zbuf[rows, x1])
    return inside & (front <= gt + tol)


@dataclass
class Photometric:
    gain: np.ndarray
    gamma: float
    offset: float
    blur: float
    noise: float


def random_photometric(rng, strength: float = 1.0) -> Photometric:
    s = strength
    return Photometric(
        gain=(rng.uniform(1 - 0.2 * s, 1 + 0.2 * s) * rng.uniform(1 - 0.05 * s, 1 + 0.05 * s, 3)).astype(np.float32),
        gamma=float(math.exp(rng.uniform(-0.2, 0.2) * s)),
        offset=float(rng.uniform(-0.05, 0.05) * s),
        blur=float(rng.uniform(0.0, 1.0) * s) if rng.random() < 0.4 else 0.0,
        noise=float(rng.uniform(0.0, 0.02) * s),
    )


def apply_photometric(img: np.ndarray, p: Photometric, rng) -> np.ndarray:
    out = np.clip(img * p.gain + p.offset, 0, 1) ** p.gamma
    if p.blur > 0.05:
        out = cv2.GaussianBlur(out, (0, 0), p.blur)
    if p.noise > 0:
        out = out + rng.normal(0, p.noise, out.shape).astype(np.float32)
    return out


def to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def render_frame(sc: Scene, t: float, rng, photometric: bool = True,
                 max_disp: float = 192.0, clean: bool = False, supersample: int = 1) -> dict:
    """Render frame ``t`` of a scene.

    Returns ``left``, ``right`` (uint8 ``[H,W,3]`` RGB), ``disp`` (float32 ``[H,W]``, left
    GT, ``inf``-free; pixels at or beyond ``max_disp`` are set to NaN = invalid),
    ``nonocc`` (bool ``[H,W]``); with ``clean`` also ``left_clean``/``right_clean``
    (float32 0..1 before photometric changes). ``supersample``: see :func:`render_view`.
    """
    L, gt, _ = render_view(sc, t, "left", supersample)
    R, rz, _ = render_view(sc, t, "right", supersample)
    noc = nonoccluded(gt, rz)
    out = {}
    if clean:
        out["left_clean"], out["right_clean"] = L.copy(), R.copy()
    if photometric:
        shared = random_photometric(rng, 0.5)
        L = apply_photometric(L, shared, rng)
        R = apply_photometric(R, Photometric(shared.gain, shared.gamma, shared.offset, shared.blur, 0.0), rng)
        L = apply_photometric(L, random_photometric(rng, 0.5), rng)
        R = apply_photometric(R, random_photometric(rng, 0.5), rng)
    gt = gt.astype(np.float32)
    gt[~(gt < max_disp)] = np.nan
    out.update(left=to_u8(L), right=to_u8(R), disp=gt, nonocc=noc & np.isfinite(gt))
    return out


def area_downsample_sample(s: dict, height: int, width: int, max_mixed_px: float = 0.5) -> dict:
    """A rendered sample reduced to ``height x width`` by area averaging: images with
    ``INTER_AREA``, the GT as the mean disparity over each pixel's footprint times
    ``width / W`` (invalid where any of the footprint is invalid or the footprint mixes
    disparities whose standard deviation exceeds ``max_mixed_px`` output px, i.e. a depth edge),
    ``nonocc`` where all of the footprint is non-occluded."""
    H, W = s["disp"].shape
    area = lambda a: cv2.resize(a, (width, height), interpolation=cv2.INTER_AREA)
    valid = np.isfinite(s["disp"])
    d0 = np.where(valid, s["disp"], 0.0).astype(np.float64)
    cover = area(valid.astype(np.float64))
    mean = area(d0) / np.maximum(cover, 1e-9)
    var = area(d0 * d0) / np.maximum(cover, 1e-9) - mean * mean
    ratio = width / W
    ok = (cover > 0.999) & (np.sqrt(np.maximum(var, 0)) * ratio <= max_mixed_px)
    disp = np.where(ok, mean * ratio, np.nan).astype(np.float32)
    nonocc = (area(s["nonocc"].astype(np.float64)) > 0.999) & ok
    return {"left": area(s["left"]), "right": area(s["right"]), "disp": disp, "nonocc": nonocc}


def make_sample(seed: int, height: int = 128, width: int = 256, max_disp: float = 192.0,
                photometric: bool = True, difficulty: float = 1.0, clean: bool = False,
                large_disp_frac: float = 0.0, max_yjitter_px: float = 0.0,
                supersample: int = 1, render_scale: float = 1.0) -> dict:
    """One still stereo pair, fully determined by ``seed`` (and the arguments).
    ``render_scale`` > 1: the scene is drawn and rendered at that many times the size (its
    disparity range scaled alike) and area-averaged down to ``height x width``
    (:func:`area_downsample_sample`): the same kinds of scenes with textures that much finer per
    pixel, as real photographs have."""
    if render_scale > 1:
        Hr, Wr = round(height * render_scale), round(width * render_scale)
        big = make_sample(seed, Hr, Wr, max_disp=max_disp * Wr / width, photometric=photometric,
                          difficulty=difficulty, large_disp_frac=large_disp_frac,
                          max_yjitter_px=max_yjitter_px * Hr / height, supersample=supersample)
        out = area_downsample_sample(big, height, width)
        out["disp"][~(out["disp"] < max_disp)] = np.nan
        out["nonocc"] &= np.isfinite(out["disp"])
        return out
    rng = np.random.default_rng(seed)
    sc = random_scene(rng, height, width, max_disp=max_disp - 1, difficulty=difficulty,
                      large_disp_frac=large_disp_frac, max_yjitter_px=max_yjitter_px)
    return render_frame(sc, 0.0, rng, photometric=photometric, max_disp=max_disp, clean=clean,
                        supersample=supersample)


def render_sequence(seed: int, n_frames: int, height: int = 128, width: int = 256,
                    max_disp: float = 192.0, motion: float = 1.5, cut_prob: float = 0.1,
                    photometric: bool = True, difficulty: float = 1.0,
                    large_disp_frac: float = 0.0, max_yjitter_px: float = 0.0,
                    supersample: int = 1) -> list[dict]:
    """A smooth sequence of ``n_frames`` frames; each frame dict also has ``reset`` (bool):
    True on frame 0 and after a scene cut (the warm-start state must be dropped)."""
    rng = np.random.default_rng(seed)
    frames = []
    sc, t0 = None, 0
    for t in range(n_frames):
        reset = sc is None or rng.random() < cut_prob
        if reset:
            mo = motion * rng.uniform(0.3, 1.0)
            sc = random_scene(rng, height, width, max_disp=max_disp - 1, n_frames=n_frames,
                              motion=mo, difficulty=difficulty, large_disp_frac=large_disp_frac,
                              max_yjitter_px=max_yjitter_px)
            t0 = t
        fr = render_frame(sc, float(t - t0), rng, photometric=photometric, max_disp=max_disp,
                          supersample=supersample)
        fr["reset"] = bool(reset)
        frames.append(fr)
    return frames


def stack(samples: list[dict]) -> dict:
    """Stack sample dicts into numpy batches (``left``/``right`` ``[B,H,W,3]`` uint8, ...)."""
    return {k: np.stack([s[k] for s in samples]) for k in ("left", "right", "disp", "nonocc")}


# ---------------------------------------------------------------------------
# Real pair
# ---------------------------------------------------------------------------

def motorcycle() -> dict:
    """The Middlebury 2014 "Motorcycle" pair shipped with scikit-image (offline).

    ``skimage.data.stereo_motorcycle()`` gives RGB uint8 ``[500, 741, 3]`` images and
    a float32 left disparity with ``inf`` where unknown. Returns ``left``, ``right``,
    ``disp`` (NaN where unknown) and ``valid``.
    """
    import skimage.data as skd
    L, R, d = skd.stereo_motorcycle()
    d = d.astype(np.float32).copy()
    valid = np.isfinite(d)
    d[~valid] = np.nan
    return {"left": np.ascontiguousarray(L), "right": np.ascontiguousarray(R), "disp": d, "valid": valid}


REAL_DIR = Path(__file__).resolve().parents[1] / "real"


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"cannot read the image {path} (training/real/fetch.sh regenerates it)")
    return np.ascontiguousarray(img[:, :, ::-1])


def cones() -> dict:
    """Middlebury 2003 "Cones", quarter size (375x450), from the sdist of CNES's pandora 1.9.0
    (training/real/SOURCES.md). GT in 0.25 px steps, 0..55 px, with the dataset's
    non-occlusion mask. Returns ``left``, ``right``, ``disp`` (NaN where unknown), ``valid``,
    ``nonocc``."""
    d = REAL_DIR / "cones"
    q = cv2.imread(str(d / "disp.png"), cv2.IMREAD_UNCHANGED)
    if q is None or q.dtype != np.uint16:
        raise FileNotFoundError(f"cannot read the 16-bit ground truth {d / 'disp.png'}")
    disp = q.astype(np.float32) / 4.0
    valid = q > 0
    disp[~valid] = np.nan
    noc = cv2.imread(str(d / "nonocc.png"), cv2.IMREAD_GRAYSCALE)
    return {"left": _read_rgb(d / "left.png"), "right": _read_rgb(d / "right.png"), "disp": disp,
            "valid": valid, "nonocc": (noc > 0) & valid}


def aloe() -> dict:
    """Middlebury 2006 "Aloe" at half size (555x641), from OpenCV's samples in Debian's
    opencv-doc 4.6.0 (training/real/SOURCES.md). The packaged full-size pair (1282x1110, JPEG,
    GT 43..211 px as 8-bit, 0 = unknown) exceeds the network's 192 px range, so the images are
    averaged over 2x2 blocks (``INTER_AREA``) and the GT is the mean of each 2x2 block whose four
    pixels are known, halved (unknown otherwise): 21..106 px."""
    d = REAL_DIR / "aloe"
    gt = cv2.imread(str(d / "disp.png"), cv2.IMREAD_GRAYSCALE)
    if gt is None:
        raise FileNotFoundError(f"cannot read the ground truth {d / 'disp.png'}")
    H, W = gt.shape[0] // 2, gt.shape[1] // 2
    blocks = gt[:2 * H, :2 * W].astype(np.float32).reshape(H, 2, W, 2)
    valid = (blocks > 0).all(axis=(1, 3))
    disp = blocks.mean(axis=(1, 3)) / 2.0
    disp[~valid] = np.nan
    half = lambda img: cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return {"left": half(_read_rgb(d / "left.jpg")), "right": half(_read_rgb(d / "right.jpg")),
            "disp": disp.astype(np.float32), "valid": valid}
