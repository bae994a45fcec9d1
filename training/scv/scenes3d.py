"""3D stereo scenes rendered by an exact z-buffer rasteriser, with a real camera's defects.

A scene is a set of triangle meshes in the left camera's frame (x right, y down, z forward):
superquadrics, revolved and extruded solids, boxes, free planes (fronto-parallel to grazing),
random smooth height fields (walls and ground), thin poles and wires; FlyingThings-style
clutter in front of a background. Each mesh carries a texture cut from the photographic
library (:mod:`scv.textures`) or, for a fraction, a procedural one (:func:`scv.data.make_texture`).

Rendering is exact for the meshes: a vertex at depth ``Z`` projects to the left view at
``(f X / Z + cx, f Y / Z + cy)`` and to the right view ``f B / Z`` px to the left; on a planar
triangle the disparity ``f B / Z`` is an affine function of the image position, so the
rasteriser interpolates it linearly and the ground truth is the exact disparity of the surface
seen at each pixel centre (z-buffer: the largest disparity wins). Texture coordinates and
normals are interpolated perspective-correctly. Colour is rendered on a grid ``supersample``
times finer and area-averaged (a sensor's area integration); the ground truth and the
occlusion test use the pixel centres. ``nonocc`` marks left pixels whose surface point is the
one the right view sees there (:func:`scv.data.nonoccluded`).

Shading: albedo x (ambient + Lambert) from a point light, the same in both views, plus a
Phong highlight computed from each camera's own centre, so highlights move between views as on
real glossy surfaces (the ground truth stays geometric).

Camera (per view, on top of shared settings): exposure, white balance, gamma, vignetting,
defocus and motion blur, Poisson-Gaussian noise in linear intensity, JPEG compression, and a
vertical misalignment of the right view of up to ``max_yjitter_px`` (a rectification error).

Determinism: everything derives from ``numpy.random.default_rng(seed)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from scv import data as sdata
from scv import textures as stex


# ---------------------------------------------------------------------------
# Rasteriser
# ---------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _raster(px, py, pd, H, W, zbuf, tri, b0, b1):
    """Rasterises triangles with screen vertices ``(px, py)`` (pixel centres at integers) and
    vertex disparities ``pd`` (``[T, 3]`` each) into ``zbuf`` (largest disparity wins), the
    triangle index ``tri`` and the first two barycentric weights ``b0``, ``b1`` (of the
    screen-space, i.e. disparity-linear, interpolation). Pixels on an edge count as inside, so
    meshes have no cracks."""
    T = px.shape[0]
    for t in range(T):
        x0, y0, x1, y1, x2, y2 = px[t, 0], py[t, 0], px[t, 1], py[t, 1], px[t, 2], py[t, 2]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        inv = 1.0 / area
        xmin = max(int(math.ceil(min(x0, min(x1, x2)))), 0)
        xmax = min(int(math.floor(max(x0, max(x1, x2)))), W - 1)
        ymin = max(int(math.ceil(min(y0, min(y1, y2)))), 0)
        ymax = min(int(math.floor(max(y0, max(y1, y2)))), H - 1)
        if xmin > xmax or ymin > ymax:
            continue
        d0, d1, d2 = pd[t, 0], pd[t, 1], pd[t, 2]
        for y in range(ymin, ymax + 1):
            for x in range(xmin, xmax + 1):
                w0 = ((x1 - x) * (y2 - y) - (x2 - x) * (y1 - y)) * inv
                w1 = ((x2 - x) * (y0 - y) - (x0 - x) * (y2 - y)) * inv
                w2 = 1.0 - w0 - w1
                if w0 < -1e-9 or w1 < -1e-9 or w2 < -1e-9:
                    continue
                d = w0 * d0 + w1 * d1 + w2 * d2
                if d > zbuf[y, x]:
                    zbuf[y, x] = d
                    tri[y, x] = t
                    b0[y, x] = w0
                    b1[y, x] = w1


@dataclass
class Camera:
    f_px: float
    cx: float
    cy: float
    baseline: float
    height: int
    width: int

    def scaled(self, s: float) -> "Camera":
        """The same camera sampled on a grid ``s`` times finer (pixel centres stay centres)."""
        return Camera(self.f_px * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5,
                      self.baseline, round(self.height * s), round(self.width * s))


@dataclass
class Mesh:
    verts: np.ndarray     # [N, 3] float64, camera frame
    faces: np.ndarray     # [M, 3] int64
    uv: np.ndarray        # [N, 2] texture px
    normals: np.ndarray   # [N, 3]
    texture: np.ndarray   # [Th, Tw, 3] float32 0..1
    shininess: float = 20.0
    specular: float = 0.0


def _project(meshes, cam: Camera, view: str, dy_px: float = 0.0):
    """Screen positions and disparities of every triangle of every mesh."""
    xs, ys, ds = [], [], []
    for m in meshes:
        V = m.verts
        Z = V[:, 2]
        d = cam.f_px * cam.baseline / Z
        x = cam.f_px * V[:, 0] / Z + cam.cx
        y = cam.f_px * V[:, 1] / Z + cam.cy
        if view == "right":
            x = x - d
            y = y + dy_px
        F = m.faces
        xs.append(x[F]), ys.append(y[F]), ds.append(d[F])
    return np.concatenate(xs), np.concatenate(ys), np.concatenate(ds)


def rasterise(meshes, cam: Camera, view: str, dy_px: float = 0.0):
    """``(zbuf, tri, b0, b1)`` of one view: disparity of the visible surface at each pixel
    centre (``-inf`` where none), its global triangle index (``-1``), barycentrics."""
    px, py, pd = _project(meshes, cam, view, dy_px)
    H, W = cam.height, cam.width
    zbuf = np.full((H, W), -np.inf)
    tri = np.full((H, W), -1, np.int64)
    b0 = np.zeros((H, W))
    b1 = np.zeros((H, W))
    _raster(px, py, pd, H, W, zbuf, tri, b0, b1)
    return zbuf, tri, b0, b1


def _sample(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookups at ``uv`` [N, 2] (mirrored repeat), ``[N, 3]``."""
    n = len(uv)
    cols = 4096
    rows = -(-n // cols)
    maps = np.zeros((rows * cols, 2), np.float32)
    maps[:n] = uv
    maps = maps.reshape(rows, cols, 2)
    out = cv2.remap(texture, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REFLECT_101)
    return out.reshape(-1, 3)[:n]


def shade(meshes, cam: Camera, view: str, light: np.ndarray, ambient: float,
          dy_px: float = 0.0, background: np.ndarray | None = None) -> np.ndarray:
    """Colour image (float32 0..1 linear) of one view."""
    zbuf, tri, b0, b1 = rasterise(meshes, cam, view, dy_px)
    H, W = zbuf.shape
    img = np.zeros((H, W, 3), np.float32)
    if background is not None:
        img[:] = background
    starts = np.cumsum([0] + [len(m.faces) for m in meshes])
    hit = tri >= 0
    yy, xx = np.nonzero(hit)
    t = tri[hit]
    w0, w1 = b0[hit], b1[hit]
    w2 = 1.0 - w0 - w1
    d = zbuf[hit]
    Z = cam.f_px * cam.baseline / d
    X = ((xx if view == "left" else xx + d) - cam.cx) * Z / cam.f_px
    Y = ((yy - (dy_px if view == "right" else 0.0)) - cam.cy) * Z / cam.f_px
    P = np.stack([X, Y, Z], 1)
    eye = np.array([0.0 if view == "left" else cam.baseline, 0.0, 0.0])
    mesh_of = np.searchsorted(starts, t, side="right") - 1
    out = np.zeros((len(t), 3), np.float32)
    for mi, m in enumerate(meshes):
        sel = mesh_of == mi
        if not sel.any():
            continue
        F = m.faces[t[sel] - starts[mi]]
        # perspective-correct: weights proportional to barycentric / Z = barycentric * d
        dv = 1.0 / m.verts[:, 2]
        a0, a1, a2 = w0[sel] * dv[F[:, 0]], w1[sel] * dv[F[:, 1]], w2[sel] * dv[F[:, 2]]
        s = a0 + a1 + a2
        a0, a1, a2 = a0 / s, a1 / s, a2 / s
        uv = a0[:, None] * m.uv[F[:, 0]] + a1[:, None] * m.uv[F[:, 1]] + a2[:, None] * m.uv[F[:, 2]]
        n = a0[:, None] * m.normals[F[:, 0]] + a1[:, None] * m.normals[F[:, 1]] + a2[:, None] * m.normals[F[:, 2]]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        p = P[sel]
        vdir = eye - p
        vdir /= np.linalg.norm(vdir, axis=1, keepdims=True)
        n = np.where((n * vdir).sum(1, keepdims=True) < 0, -n, n)   # two-sided surfaces
        ldir = light - p
        ldir /= np.linalg.norm(ldir, axis=1, keepdims=True)
        lam = np.clip((n * ldir).sum(1), 0.0, 1.0)
        alb = _sample(m.texture, uv)
        col = alb * (ambient + (1.0 - ambient) * lam)[:, None]
        if m.specular > 0:
            r = 2.0 * (n * ldir).sum(1, keepdims=True) * n - ldir
            spec = np.clip((r * vdir).sum(1), 0.0, 1.0) ** m.shininess * m.specular
            col = col + spec[:, None]
        out[sel] = col
    img[yy, xx] = out
    return img


# ---------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------

def _grid_faces(nu: int, nv: int, wrap_u: bool = False) -> np.ndarray:
    """Two triangles per cell of an ``nv x nu`` vertex grid (row-major, u fastest)."""
    cu = nu if wrap_u else nu - 1
    i, j = np.meshgrid(np.arange(nv - 1), np.arange(cu), indexing="ij")
    a = i * nu + j
    b = i * nu + (j + 1) % nu
    c = (i + 1) * nu + j
    d = (i + 1) * nu + (j + 1) % nu
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([b, d, c], -1).reshape(-1, 3)])


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n = np.zeros_like(V)
    for k in range(3):
        np.add.at(n, F[:, k], fn)
    bad = np.linalg.norm(n, axis=1) < 1e-12
    n[bad] = (0.0, 0.0, -1.0)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _spow(x, e):
    return np.sign(x) * np.abs(x) ** e


def _rotation(rng) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    a, b, c, d = q
    return np.array([[a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
                     [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
                     [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d]])


def superquadric(rng, n: int = 28):
    e1, e2 = rng.uniform(0.25, 2.5, 2)
    sx, sy, sz = rng.uniform(0.4, 1.0, 3)
    eta = np.linspace(-np.pi / 2, np.pi / 2, n)
    om = np.linspace(-np.pi, np.pi, 2 * n, endpoint=False)
    E, O = np.meshgrid(eta, om, indexing="ij")
    V = np.stack([sx * _spow(np.cos(E), e1) * _spow(np.cos(O), e2),
                  sy * _spow(np.cos(E), e1) * _spow(np.sin(O), e2),
                  sz * _spow(np.sin(E), e1)], -1).reshape(-1, 3)
    uv = np.stack([(O + np.pi) / (2 * np.pi) * 2.0, (E + np.pi / 2) / np.pi], -1).reshape(-1, 2)
    return V, _grid_faces(2 * n, n, wrap_u=True), uv, True


def revolved(rng, n: int = 40):
    h = np.linspace(0.0, 1.0, n)
    k = int(rng.integers(1, 5))
    r = 0.35 + sum(rng.uniform(-0.15, 0.15) * np.cos(np.pi * (i + 1) * h + rng.uniform(0, 6.28))
                   for i in range(k))
    r = np.clip(r, 0.05, None) * np.sin(np.pi * np.clip(h * rng.uniform(0.5, 1.0) + 0.02, 0.02, 0.98)) ** 0.3
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    Hh, T = np.meshgrid(h, th, indexing="ij")
    R = np.repeat(r[:, None], n, 1)
    V = np.stack([R * np.cos(T), (Hh - 0.5) * 2.0, R * np.sin(T)], -1).reshape(-1, 3)
    uv = np.stack([T / (2 * np.pi) * 2.0, Hh * 2.0], -1).reshape(-1, 2)
    return V, _grid_faces(n, n, wrap_u=True), uv, True


def extruded(rng):
    k = int(rng.integers(3, 12))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k)) if rng.random() < 0.5 else np.linspace(0, 2 * np.pi, k, endpoint=False)
    rad = rng.uniform(0.3, 1.0, k)
    pts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    depth = rng.uniform(0.1, 1.2)
    verts, faces, uvs = [], [], []
    # side walls: one quad per edge, own vertices (sharp edges)
    per = np.cumsum([0] + [float(np.linalg.norm(pts[(i + 1) % k] - pts[i])) for i in range(k)])
    for i in range(k):
        p, q = pts[i], pts[(i + 1) % k]
        base = len(verts)
        for (x, y), z, u in ((p, 0, per[i]), (q, 0, per[i + 1]), (p, depth, per[i]), (q, depth, per[i + 1])):
            verts.append((x, y, z))
            uvs.append((u, z))
        faces += [(base, base + 1, base + 2), (base + 1, base + 3, base + 2)]
    for z in (0.0, depth):   # caps: fans from the centroid (star-shaped outlines)
        base = len(verts)
        verts.append((0.0, 0.0, z))
        uvs.append((0.5, 0.5))
        for i in range(k):
            verts.append((pts[i, 0], pts[i, 1], z))
            uvs.append((pts[i, 0] * 0.5 + 0.5, pts[i, 1] * 0.5 + 0.5))
        faces += [(base, base + 1 + i, base + 1 + (i + 1) % k) for i in range(k)]
    return np.array(verts), np.array(faces), np.array(uvs), False


def box(rng):
    s = rng.uniform(0.2, 1.0, 3)
    verts, faces, uvs = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a, b = [i for i in range(3) if i != axis]
            base = len(verts)
            for u, v in ((0, 0), (1, 0), (0, 1), (1, 1)):
                p = np.zeros(3)
                p[axis] = sign * s[axis]
                p[a] = (2 * u - 1) * s[a]
                p[b] = (2 * v - 1) * s[b]
                verts.append(p)
                uvs.append((u * s[a] * 2, v * s[b] * 2))
            faces += [(base, base + 1, base + 2), (base + 1, base + 3, base + 2)]
    return np.array(verts), np.array(faces), np.array(uvs), False


def tube(rng, path: np.ndarray, radius: float, n: int = 8):
    """A tube of ``radius`` along a polyline ``path`` [K, 3] (poles, wires)."""
    K = len(path)
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tang[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n1 = np.cross(tang, ref)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tang, n1)
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.cos(th)[None, :, None] * n1[:, None] + np.sin(th)[None, :, None] * n2[:, None]
    V = (path[:, None] + radius * ring).reshape(-1, 3)
    seg = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    T, S = np.meshgrid(th, seg, indexing="xy")
    uv = np.stack([T / (2 * np.pi) * radius * 6, S], -1).reshape(-1, 2)
    return V, _grid_faces(n, K, wrap_u=True), uv


def height_field(rng, x0, x1, y0, y1, n, z_of):
    """A grid over ``[x0, x1] x [y0, y1]`` with ``z = z_of(X, Y)`` (walls) — returns verts."""
    X, Y = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n), indexing="xy")
    Z = z_of(X, Y)
    V = np.stack([X, Y, Z], -1).reshape(-1, 3)
    return V, _grid_faces(n, n)


def smooth_field(rng, X, Y, amp, scale):
    """A random smooth field (sum of a few random sinusoids)."""
    out = np.zeros_like(X)
    for _ in range(int(rng.integers(2, 6))):
        k = rng.standard_normal(2) / scale * rng.uniform(0.5, 2.0)
        out += rng.uniform(0.2, 1.0) * np.sin(k[0] * X + k[1] * Y + rng.uniform(0, 6.28))
    return out * amp / 2.0


# ---------------------------------------------------------------------------
# Textures
# ---------------------------------------------------------------------------

_SRGB_TO_LINEAR = ((np.arange(256, dtype=np.float32) / 255.0) ** 2.2).astype(np.float32)


# Fraction of the textures cut from the photographic library (the rest procedural).
PHOTO_FRAC = 0.8


def photo_texture(rng, size_px: int, photo_frac: float | None = None) -> np.ndarray:
    """A texture ``[size, size, 3]`` float32 0..1: a random crop of a library photograph
    (rescaled, rotated, sometimes recoloured) or a procedural one."""
    if rng.random() >= (PHOTO_FRAC if photo_frac is None else photo_frac):
        return sdata.make_texture(rng, size_px, size_px)
    lib = stex.library()
    im = lib[int(rng.integers(0, len(lib)))]
    h, w = im.shape[:2]
    scale = math.exp(rng.uniform(math.log(0.35), math.log(1.5)))
    scale = max(scale, size_px / (0.9 * min(h, w)) * 0.5)
    M = cv2.getRotationMatrix2D((w / 2, h / 2), rng.uniform(-180, 180) if rng.random() < 0.3 else 0.0, scale)
    M[0, 2] += size_px / 2 - (w / 2) + rng.uniform(-0.3, 0.3) * w * scale
    M[1, 2] += size_px / 2 - (h / 2) + rng.uniform(-0.3, 0.3) * h * scale
    out = cv2.warpAffine(im, M, (size_px, size_px), flags=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT_101)
    out = cv2.LUT(out, _SRGB_TO_LINEAR)    # 8-bit photograph -> linear albedo
    if rng.random() < 0.3:
        out = out @ (np.eye(3, dtype=np.float32) * 0.6 + rng.uniform(0, 0.4, (3, 3)).astype(np.float32))
    if rng.random() < 0.1:   # low-texture surfaces (walls, paint)
        m = out.mean((0, 1), keepdims=True)
        out = m + (out - m) * rng.uniform(0.05, 0.3)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------

@dataclass
class Scene3D:
    camera: Camera
    meshes: list
    light: np.ndarray
    ambient: float
    right_dy_px: float
    max_disp_px: float


def _finish(rng, V, F, uv, smooth, texels_per_unit, tex_px, specular_p=0.35):
    uv = uv * texels_per_unit + rng.uniform(0, tex_px, 2)
    if smooth:
        normals = _vertex_normals(V, F)
    else:   # flat faces: per-face normals on the face's own vertices
        normals = np.zeros_like(V)
        fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
        for k in range(3):
            normals[F[:, k]] = fn
    spec = rng.uniform(0.1, 0.8) if rng.random() < specular_p else 0.0
    return Mesh(V, F, uv, normals, photo_texture(rng, tex_px), float(math.exp(rng.uniform(1.5, 4.5))), spec)


def random_scene3d(rng, height: int, width: int, max_disp: float = 191.0,
                   max_yjitter_px: float = 0.5) -> Scene3D:
    """Samples a scene whose disparities lie in ``(0, max_disp)`` at ``height x width``."""
    H, W = height, width
    f = W * math.exp(rng.uniform(math.log(0.55), math.log(1.6)))
    cam = Camera(f, (W - 1) / 2 + rng.uniform(-0.05, 0.05) * W, (H - 1) / 2 + rng.uniform(-0.05, 0.05) * H,
                 1.0, H, W)
    cap = min(max_disp, 0.8 * W)
    dmax = math.exp(rng.uniform(math.log(min(8.0, cap)), math.log(cap)))
    z_near = f / dmax                      # disparity dmax at z_near (baseline 1)
    d_far = rng.uniform(0.0, 0.3) * dmax if rng.random() < 0.8 else rng.uniform(0.3, 0.6) * dmax
    z_far = f / max(d_far, 0.25)
    meshes = []

    def tex_scale(z, tex_px):
        # texels per world unit so that one texel covers 0.3..3 px on screen at depth z
        px_per_unit = f / z
        return px_per_unit / math.exp(rng.uniform(math.log(0.3), math.log(3.0)))

    # Background: a wall (smooth height field, sometimes strongly slanted) and often a ground.
    half_w = (W / f) * z_far * 0.8 + 1.5
    half_h = (H / f) * z_far * 0.8
    slope_x = rng.uniform(-0.6, 0.6) if rng.random() < 0.5 else 0.0
    amp = z_far * rng.uniform(0.0, 0.15)

    def wall_z(X, Y):
        z = z_far + slope_x * X + smooth_field(rng, X, Y, amp, z_far * 0.3)
        return np.clip(z, z_far * 0.5, z_far * 3.0)

    V, F = height_field(rng, -half_w - 2, half_w + 2, -half_h * 1.3, half_h * 1.3, 48, wall_z)
    uv = V[:, :2].copy()
    meshes.append(_finish(rng, V, F, uv, True, tex_scale(z_far, 768), 768))
    if rng.random() < 0.6:   # ground plane: y = const below the camera, from near to far
        y_g = rng.uniform(0.3, 1.0) * (H / f) * z_far * 0.5 + rng.uniform(0.2, 1.0)
        gamp = rng.uniform(0.0, 0.3)
        zs = np.geomspace(max(z_near, 0.5 * f / cap), z_far * 1.2, 48)
        X, Zg = np.meshgrid(np.linspace(-half_w - 2, half_w + 2, 48), zs, indexing="xy")
        Yg = y_g + smooth_field(rng, X, Zg, gamp, 2.0)
        V = np.stack([X, Yg, Zg], -1).reshape(-1, 3)
        F = _grid_faces(48, 48)
        uv = np.stack([X.ravel(), Zg.ravel()], 1)
        meshes.append(_finish(rng, V, F, uv, True, tex_scale(0.5 * (z_near + z_far), 768), 768))

    n_obj = int(rng.integers(2, 16))
    kinds = ("superquadric", "revolved", "extruded", "box", "plane", "pole", "wire")
    p = np.array([0.22, 0.14, 0.14, 0.14, 0.14, 0.12, 0.10])
    for _ in range(n_obj):
        kind = kinds[rng.choice(len(kinds), p=p)]
        z = math.exp(rng.uniform(math.log(z_near * 1.05), math.log(max(z_far * 0.9, z_near * 1.2))))
        # on-screen size 4..60% of the image's smaller side
        size = math.exp(rng.uniform(math.log(0.04), math.log(0.6))) * min(H, W) * z / f
        cx = (rng.uniform(-0.1, 1.1) * W - cam.cx) * z / f
        cy = (rng.uniform(-0.1, 1.1) * H - cam.cy) * z / f
        c = np.array([cx, cy, z])
        tex_px = 384
        if kind in ("pole", "wire"):
            r_px = math.exp(rng.uniform(math.log(0.6), math.log(6.0)))
            radius = r_px * z / f
            if kind == "pole":
                d = _rotation(rng)[:, 0]
                d[2] *= 0.3
                d /= np.linalg.norm(d)
                L = size * rng.uniform(2, 6)
                path = c + np.linspace(-0.5, 0.5, 12)[:, None] * L * d
            else:
                a = c + rng.uniform(-1, 1, 3) * size * np.array([2, 0.5, 0.3])
                b = c + rng.uniform(-1, 1, 3) * size * np.array([2, 0.5, 0.3])
                s = np.linspace(0, 1, 24)[:, None]
                sag = rng.uniform(0, 0.4) * size
                path = a + (b - a) * s + np.array([0, 1, 0]) * sag * 4 * s * (1 - s)
            path[:, 2] = np.clip(path[:, 2], z_near * 1.02, None)
            V, F, uv = tube(rng, path, radius)
            meshes.append(_finish(rng, V, F, uv, True, tex_scale(z, tex_px), tex_px))
            continue
        if kind == "plane":
            R = _rotation(rng) if rng.random() < 0.6 else np.eye(3)
            a, b = rng.uniform(0.3, 1.0, 2) * size
            Vl = np.array([[-a, -b, 0], [a, -b, 0], [-a, b, 0], [a, b, 0]], float)
            V = Vl @ R.T + c
            F = np.array([[0, 1, 2], [1, 3, 2]])
            uv = Vl[:, :2] - Vl[:, :2].min(0)
            smooth = False
        else:
            gen = {"superquadric": superquadric, "revolved": revolved, "extruded": extruded, "box": box}[kind]
            Vl, F, uv, smooth = gen(rng)
            Vl = Vl - Vl.mean(0)
            V = (Vl * size) @ _rotation(rng).T + c
            uv = uv * size
        if V[:, 2].min() < z_near:   # keep every vertex within the searched range
            V[:, 2] += z_near * 1.02 - V[:, 2].min()
        meshes.append(_finish(rng, V, F, uv, smooth, tex_scale(z, tex_px), tex_px))
    light = np.array([rng.uniform(-1, 1), rng.uniform(-1.5, 0.3), rng.uniform(-0.5, 0.5)]) * z_far
    ambient = rng.uniform(0.25, 0.7)
    dy = float(rng.uniform(-max_yjitter_px, max_yjitter_px)) if max_yjitter_px > 0 and rng.random() < 0.5 else 0.0
    return Scene3D(cam, meshes, light, ambient, dy, dmax)


# ---------------------------------------------------------------------------
# Camera pipeline
# ---------------------------------------------------------------------------

def _motion_kernel(length: float, angle: float) -> np.ndarray:
    n = int(math.ceil(length)) * 2 + 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    dx, dy = math.cos(angle), math.sin(angle)
    for t in np.linspace(-length / 2, length / 2, 4 * n):
        k[int(round(c + t * dy)), int(round(c + t * dx))] += 1
    return k / k.sum()


@dataclass
class CameraModel:
    """One stereo rig's imaging settings; each view varies slightly around them."""
    exposure: float
    wb: np.ndarray
    gamma: float
    defocus: float
    motion: tuple | None
    noise_a: float
    noise_b: float
    jpeg_q: int | None
    views: tuple      # per view: (exposure factor, wb factors [3], defocus factor, motion factor, vignetting)


def random_camera(rng, motion_blur: bool = True) -> CameraModel:
    exposure = math.exp(rng.uniform(-0.7, 0.5))
    wb = rng.uniform(0.8, 1.2, 3)
    gamma = rng.uniform(1.8, 2.6)
    defocus = rng.uniform(0.0, 1.2) if rng.random() < 0.5 else 0.0
    motion = (rng.uniform(0.5, 3.0), rng.uniform(0, np.pi)) if motion_blur and rng.random() < 0.2 else None
    noise_a = math.exp(rng.uniform(math.log(1e-4), math.log(8e-3)))   # Poisson (shot) part
    noise_b = math.exp(rng.uniform(math.log(1e-6), math.log(2e-4)))   # Gaussian (read) variance
    jpeg_q = int(rng.integers(35, 96)) if rng.random() < 0.35 else None
    views = tuple((math.exp(rng.uniform(-0.08, 0.08)), rng.uniform(0.97, 1.03, 3), rng.uniform(0.8, 1.25),
                   rng.uniform(0.9, 1.1), rng.uniform(0.0, 0.4) if rng.random() < 0.6 else 0.0)
                  for _ in range(2))
    return CameraModel(exposure, wb, gamma, defocus, motion, noise_a, noise_b, jpeg_q, views)


def camera_pipeline(rng, left: np.ndarray, right: np.ndarray, cam: CameraModel | None = None,
                    exposure_scale: float = 1.0):
    """Linear 0..1 renders -> 8-bit RGB as two real cameras would record them (a new
    :func:`random_camera` unless ``cam`` is given; the sensor noise is new on every call)."""
    if cam is None:
        cam = random_camera(rng)
    outs = []
    for img, (e_f, wb_f, defocus_f, motion_f, vignette) in zip((left, right), cam.views):
        H, W = img.shape[:2]
        e = cam.exposure * e_f * exposure_scale
        w = cam.wb * wb_f
        x = img * np.float32(e)
        sig = cam.defocus * defocus_f
        if sig > 0.15:
            x = cv2.GaussianBlur(x, (0, 0), sig)
        if cam.motion is not None:
            x = cv2.filter2D(x, -1, _motion_kernel(cam.motion[0] * motion_f, cam.motion[1]))
        if vignette > 0:
            yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
            r2 = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (0.25 * (W * W + H * H))
            x = x * (1.0 - vignette * r2)[..., None]
        x = np.clip(x, 0.0, None)
        x = x + rng.standard_normal(x.shape).astype(np.float32) * np.sqrt(cam.noise_a * x + cam.noise_b).astype(np.float32)
        x = np.clip(x * w.astype(np.float32), 0.0, 1.0) ** np.float32(1.0 / cam.gamma)
        u8 = sdata.to_u8(x)
        if cam.jpeg_q is not None:
            ok, buf = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, cam.jpeg_q])
            u8 = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        outs.append(u8)
    return outs


# ---------------------------------------------------------------------------
# Samples
# ---------------------------------------------------------------------------

def render_scene(sc: Scene3D, rng, supersample: int = 2, camera: bool | CameraModel = True,
                 max_disp: float = 192.0, exposure_scale: float = 1.0, background: float | None = None):
    cam = sc.camera
    gt, _, _, _ = rasterise(sc.meshes, cam, "left")
    rz, _, _, _ = rasterise(sc.meshes, cam, "right", sc.right_dy_px)
    fine = cam.scaled(supersample)
    bg = np.float32(rng.uniform(0, 0.3) if background is None else background)
    imgs = []
    for view, dy in (("left", 0.0), ("right", sc.right_dy_px * supersample)):
        im = shade(sc.meshes, fine, view, sc.light, sc.ambient, dy, background=bg)
        imgs.append(cv2.resize(im, (cam.width, cam.height), interpolation=cv2.INTER_AREA))
    if isinstance(camera, CameraModel):
        left, right = camera_pipeline(rng, imgs[0], imgs[1], camera, exposure_scale)
    elif camera:
        left, right = camera_pipeline(rng, imgs[0], imgs[1])
    else:
        left, right = (sdata.to_u8(np.clip(i, 0, 1) ** (1 / 2.2)) for i in imgs)
    noc = sdata.nonoccluded(gt.astype(np.float32), rz.astype(np.float32))
    disp = gt.astype(np.float32)
    disp[~(np.isfinite(disp) & (disp < max_disp) & (disp > 0))] = np.nan
    return {"left": left, "right": right, "disp": disp, "nonocc": noc & np.isfinite(disp)}


def make_sample3d(seed: int, height: int = 128, width: int = 256, max_disp: float = 192.0,
                  supersample: int = 2, max_yjitter_px: float = 0.5, camera: bool = True) -> dict:
    """One still stereo pair of a 3D scene, fully determined by ``seed`` and the arguments."""
    rng = np.random.default_rng(seed ^ 0x3D3D3D)
    sc = random_scene3d(rng, height, width, max_disp=max_disp - 1, max_yjitter_px=max_yjitter_px)
    return render_scene(sc, rng, supersample=supersample, camera=camera, max_disp=max_disp)


# ---------------------------------------------------------------------------
# Long sequences (warm-start evaluation)
# ---------------------------------------------------------------------------

SEQUENCE_KINDS = ("static", "slow-pan", "fast-pan", "moving-objects", "lighting")


def _moved(sc: Scene3D, R: np.ndarray, t: np.ndarray, movers: dict, frame: int) -> Scene3D:
    """The scene seen by a camera rotated by ``R`` and shifted by ``t`` (world -> camera:
    ``R (X - t)``), with the meshes in ``movers`` translated by ``velocity * frame`` first."""
    meshes = []
    for i, m in enumerate(sc.meshes):
        V = m.verts + movers.get(i, np.zeros(3)) * frame
        Vc = (V - t) @ R.T
        Nc = m.normals @ R.T
        meshes.append(Mesh(Vc, m.faces, m.uv, Nc, m.texture, m.shininess, m.specular))
    return Scene3D(sc.camera, meshes, (sc.light - t) @ R.T, sc.ambient, sc.right_dy_px, sc.max_disp_px)


def _ry(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def render_long_sequence(seed: int, kind: str, n_frames: int, height: int = 128, width: int = 256,
                         max_disp: float = 192.0, supersample: int = 2):
    """Yields ``n_frames`` frames of one held-out camera sequence of ``kind``:

    * ``static``: a camera on a tripod (only the sensor noise changes);
    * ``slow-pan`` / ``fast-pan``: the camera turns about its vertical axis, back and forth,
      at up to about 0.3 / 2 px of image motion per frame;
    * ``moving-objects``: a static camera, a third of the objects moving 0.3-1.5 px per frame;
    * ``lighting``: a static camera under a light that moves and an exposure that swings by up
      to 2x over the sequence.

    Each frame dict has ``left``, ``right`` (uint8 RGB), ``disp`` (NaN where invalid), ``nonocc``.
    The geometry stays inside the searched range (frames are rendered as they come)."""
    if kind not in SEQUENCE_KINDS:
        raise ValueError(f"unknown sequence kind {kind!r}: one of {', '.join(SEQUENCE_KINDS)}")
    rng = np.random.default_rng(seed ^ 0x5E0)
    sc = random_scene3d(rng, height, width, max_disp=max_disp - 1)
    cam = random_camera(rng, motion_blur=False)
    bg = float(rng.uniform(0, 0.3))
    f = sc.camera.f_px
    pan_px = {"slow-pan": 0.3, "fast-pan": 2.0}.get(kind, 0.0)
    period = max(60, n_frames // 2)
    movers = {}
    if kind == "moving-objects":
        for i in range(2 if len(sc.meshes) > 2 else 1, len(sc.meshes)):
            if rng.random() < 0.34:
                z = float(np.median(sc.meshes[i].verts[:, 2]))
                v = rng.standard_normal(3)
                v[2] *= 0.1
                v *= rng.uniform(0.3, 1.5) * z / f / max(np.linalg.norm(v[:2]), 1e-6)
                movers[i] = v
    light0 = sc.light.copy()
    for i in range(n_frames):
        # pan: angle oscillates with amplitude so that the speed at the centre is pan_px px/frame
        amp = pan_px * period / (2 * math.pi) / f
        angle = amp * math.sin(2 * math.pi * i / period)
        R, t = _ry(angle), np.zeros(3)
        s_i = _moved(sc, R, t, movers, i)
        exposure = 1.0
        if kind == "lighting":
            ph = 2 * math.pi * i / period
            s_i.light = light0 + np.array([math.cos(ph), 0.5 * math.sin(ph), 0.0]) * np.linalg.norm(light0)
            exposure = 2.0 ** math.sin(ph)
        yield render_scene(s_i, rng, supersample=supersample, camera=cam, max_disp=max_disp,
                           exposure_scale=exposure, background=bg)
