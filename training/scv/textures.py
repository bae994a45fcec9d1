"""The photographic texture library: real photographs and photo-derived material textures
from Debian packages, for the 3D training scenes (:mod:`scv.scenes3d`).

The library is built once into a cache directory (``$SCV_CACHE_DIR/textures``, default
``~/.cache/scv-stereo/textures``) by::

    $VENV/bin/python -m scv.textures build          # from training/

which downloads the pinned ``.deb`` files below with ``apt-get download`` (no root), checks
their sha256, extracts the listed images, drops near-flat and duplicate images and every image
that matches an evaluation image (Cones, Aloe, Motorcycle: by the sha256 of the file, the
sha256 of the decoded pixels and a near-duplicate test on 32x32 thumbnails), scales each to at
most ``MAX_SIDE_PX`` on its long side and writes them as PNG with ``manifest.tsv``. The
committed ``training/textures/MANIFEST.tsv`` is that manifest: package, member, licence and
both hashes of every image, so a test can prove that no evaluation image is among them
without downloading anything.
"""
from __future__ import annotations

import functools
import hashlib
import io
import os
import re
import struct
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

MAX_SIDE_PX = 1024
MIN_SIDE_PX = 96
MANIFEST = Path(__file__).resolve().parents[1] / "textures" / "MANIFEST.tsv"
MANIFEST_COLUMNS = ("file", "package", "version", "member", "licence", "width", "height",
                    "source_sha256", "pixels_sha256")


@dataclass(frozen=True)
class Package:
    name: str
    version: str
    deb_sha256: str
    members: str          # regex over the member path
    licence: str          # as the package's debian/copyright states it for these files
    pk3: str | None = None  # a zip inside the package whose members are matched instead


PACKAGES = (
    Package("plasma-workspace-wallpapers", "4:5.27.5-2",
            "32cd18b71c8c938a18b3b351f217c02ac590e323caa3cf322fbb875ce8892f8b",
            r"usr/share/wallpapers/[^/]+/contents/images/[^/]+\.(jpg|jpeg|png)$", "GPL-2+"),
    Package("mate-backgrounds", "1.26.0-1",
            "7bf4c2209f34b4f61ba6d24c8b58c28b361e82e4b943aae6d42c030169af9e04",
            r"usr/share/backgrounds/mate/(nature|abstract|desktop)/[^/]+\.(jpg|jpeg|png)$",
            "GPL-2+ / CC-BY-SA-4.0 (debian/copyright)"),
    Package("ukui-wallpapers", "20.04.3-1.1",
            "6d49be70152e6d603163458e177e501deb0be8f2916389ccbfcf59b0d7fc0262",
            r"usr/share/backgrounds/[^/]+\.(jpg|jpeg|png)$", "CC-BY-SA-3.0"),
    Package("lomiri-wallpapers", "20.04.0-2",
            "6b75961132a2035f9c4db79f725a7290092619c5c8f672071c84cb5b10898e07",
            r"usr/share/backgrounds/[^/]+\.(jpg|jpeg|png)$", "CC-BY-4.0 / CC-BY-SA / CC0 (debian/copyright)"),
    Package("lomiri-wallpapers-16.04", "20.04.0-2",
            "a99ff6a3bfe451e4cc0682ecb3cc82e71740626d59e4845ae34a0a0e45421eab",
            r"usr/share/backgrounds/[^/]+\.(jpg|jpeg|png)$", "CC-BY-SA (debian/copyright of lomiri-wallpapers)"),
    Package("gnome-backgrounds", "43.1-1",
            "a670dea21572652127d6e55f9cdb3a226d0037854fdbfd037003c7d00ee0dc4e",
            r"usr/share/backgrounds/gnome/[^/]+\.(jpg|jpeg|png|webp)$", "CC-BY-SA-3.0 (debian/copyright)"),
    Package("gimp-data", "2.10.34-1+deb12u10",
            "89007a69d4ef2b0440e5419e75d4112cfd1c49e97db38220d210b9f86322be7c",
            r"usr/share/gimp/2\.0/patterns/(Animal|Fabric|Food|Paper|Plant|Sky|Stone|Water|Wood)/[^/]+\.pat$",
            "GPL-3+ (debian/copyright)"),
    Package("ufoai-textures", "2.5-2",
            "51c9c6a778249a3fa432c81c8c30ac5675ae5a1e675a33b0ce04545753d3218c",
            r"textures/tex_(buildings|nature|material|streets|mattn|furniture|base|terrain|dirt|misc)/[^/]+\.(jpg|png)$",
            "GPL-2+ / CC-BY-3.0 / CC-BY-SA-3.0 per file (debian/copyright)",
            pk3="usr/share/games/ufoai/base/0textures.pk3"),
)


def cache_dir() -> Path:
    base = Path(os.environ.get("SCV_CACHE_DIR") or Path.home() / ".cache" / "scv-stereo")
    return base / "textures"


def pixels_sha256(rgb: np.ndarray) -> str:
    """sha256 over the shape and the bytes of a decoded ``uint8`` image."""
    a = np.ascontiguousarray(rgb, dtype=np.uint8)
    return hashlib.sha256(repr(a.shape).encode() + a.tobytes()).hexdigest()


def thumbnail(rgb: np.ndarray) -> np.ndarray:
    """32x32 grey, zero-mean, unit-norm: a near-duplicate signature (robust to re-encoding and
    rescaling, not to crops)."""
    g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32)
    t = cv2.resize(g, (32, 32), interpolation=cv2.INTER_AREA).ravel()
    t -= t.mean()
    return t / max(float(np.linalg.norm(t)), 1e-6)


def evaluation_images() -> dict[str, np.ndarray]:
    """Every image of the evaluation pairs (RGB uint8), by name."""
    from scv import data as sdata
    out = {}
    for name, fn in (("cones", sdata.cones), ("motorcycle", sdata.motorcycle)):
        s = fn()
        out[f"{name}/left"], out[f"{name}/right"] = s["left"], s["right"]
    aloe_dir = sdata.REAL_DIR / "aloe"
    for side in ("left", "right"):
        out[f"aloe/{side}"] = sdata._read_rgb(aloe_dir / f"{side}.jpg")
    return out


def evaluation_hashes() -> set[str]:
    """sha256 of the evaluation files (as stored) and of their decoded pixels."""
    from scv import data as sdata
    hs = {pixels_sha256(im) for im in evaluation_images().values()}
    for p in sorted(sdata.REAL_DIR.glob("*/*")):
        if p.suffix.lower() in (".png", ".jpg", ".jpeg"):
            hs.add(hashlib.sha256(p.read_bytes()).hexdigest())
    return hs


def _decode_pat(raw: bytes) -> np.ndarray | None:
    """A GIMP pattern (.pat, version 1): big-endian header size, version, width, height, bytes
    per pixel, magic ``GPAT``, name; then the pixels."""
    if len(raw) < 24 or raw[20:24] != b"GPAT":
        return None
    hsize, _ver, w, h, bpp = struct.unpack(">5I", raw[:20])
    data = np.frombuffer(raw, np.uint8, count=w * h * bpp, offset=hsize)
    img = data.reshape(h, w, bpp)
    if bpp == 1:
        img = np.repeat(img, 3, 2)
    elif bpp == 2:
        img = np.repeat(img[..., :1], 3, 2)
    return np.ascontiguousarray(img[..., :3])


def _decode(member: str, raw: bytes) -> np.ndarray | None:
    if member.endswith(".pat"):
        return _decode_pat(raw)
    im = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
    if im is None:
        return None
    if im.dtype != np.uint8:
        im = (im / 257).astype(np.uint8) if im.dtype == np.uint16 else None
        if im is None:
            return None
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, 2)
    if im.shape[2] == 4:
        if (im[..., 3] < 250).mean() > 0.02:   # cut-outs (sprites, decals): not a surface
            return None
        im = im[..., :3]
    return np.ascontiguousarray(im[..., ::-1])  # BGR -> RGB


def _members(pkg: Package, deb: Path):
    """(member, bytes) of the images the package entry names."""
    pat = re.compile(pkg.members)
    tar_bytes = subprocess.run(["dpkg-deb", "--fsys-tarfile", str(deb)], check=True,
                               capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar_bytes)) as tf:
        if pkg.pk3 is None:
            for m in tf.getmembers():
                name = m.name.lstrip("./")
                if m.isfile() and pat.search(name):
                    yield name, tf.extractfile(m).read()
            return
        pk3 = tf.extractfile("./" + pkg.pk3).read()
    with zipfile.ZipFile(io.BytesIO(pk3)) as z:
        for name in sorted(z.namelist()):
            if pat.search(name):
                yield f"{pkg.pk3}:{name}", z.read(name)


def _keep_largest_plasma(items):
    """Plasma ships each wallpaper at several sizes: keep the largest of each."""
    best = {}
    for member, raw in items:
        m = re.match(r"(usr/share/wallpapers/[^/]+)/contents/images/(\d+)x(\d+)", member)
        key = m.group(1) if m else member
        area = int(m.group(2)) * int(m.group(3)) if m else 0
        if key not in best or area > best[key][0]:
            best[key] = (area, member, raw)
    for _, member, raw in best.values():
        yield member, raw


def build(out: Path | None = None, debs: Path | None = None) -> Path:
    """Builds the library into ``out`` (default :func:`cache_dir`) and returns it."""
    out = out or cache_dir()
    out.mkdir(parents=True, exist_ok=True)
    evals = evaluation_images()
    eval_hashes = evaluation_hashes()
    eval_thumbs = {k: thumbnail(v) for k, v in evals.items()}
    rows, seen, refused = [], set(), []
    with tempfile.TemporaryDirectory() as tmp:
        for pkg in PACKAGES:
            deb = None
            if debs is not None:
                cands = sorted(debs.glob(f"{pkg.name}_*.deb"))
                deb = cands[0] if cands else None
            if deb is None:
                subprocess.run(["apt-get", "download", f"{pkg.name}={pkg.version}"], cwd=tmp,
                               check=True, capture_output=True)
                deb = next(Path(tmp).glob(f"{pkg.name}_*.deb"))
            digest = hashlib.sha256(deb.read_bytes()).hexdigest()
            if digest != pkg.deb_sha256:
                raise SystemExit(f"{deb.name}: sha256 {digest} is not the pinned {pkg.deb_sha256}")
            items = _members(pkg, deb)
            if pkg.name == "plasma-workspace-wallpapers":
                items = _keep_largest_plasma(items)
            n_pkg = 0
            for member, raw in items:
                img = _decode(member, raw)
                if img is None or min(img.shape[:2]) < MIN_SIDE_PX:
                    continue
                grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
                if float(grey.std()) < 6.0:      # flat: no texture to match
                    continue
                src_h = hashlib.sha256(raw).hexdigest()
                pix_h = pixels_sha256(img)
                if src_h in eval_hashes or pix_h in eval_hashes:
                    refused.append((member, "checksum of an evaluation image"))
                    continue
                th = thumbnail(img)
                near = [k for k, t in eval_thumbs.items() if float(th @ t) > 0.95]
                if near:
                    refused.append((member, f"near-duplicate of {near[0]}"))
                    continue
                if pix_h in seen:
                    continue
                seen.add(pix_h)
                s = MAX_SIDE_PX / max(img.shape[:2])
                if s < 1:
                    img = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)),
                                     interpolation=cv2.INTER_AREA)
                fname = f"{len(rows):04d}.png"
                cv2.imwrite(str(out / fname), img[..., ::-1])
                rows.append((fname, pkg.name, pkg.version, member, pkg.licence, img.shape[1],
                             img.shape[0], src_h, pix_h))
                n_pkg += 1
            print(f"{pkg.name}: {n_pkg} images", file=sys.stderr)
    text = "\t".join(MANIFEST_COLUMNS) + "\n" + "".join(
        "\t".join(str(v) for v in r) + "\n" for r in rows)
    (out / "manifest.tsv").write_text(text)
    for member, why in refused:
        print(f"refused {member}: {why}", file=sys.stderr)
    print(f"{len(rows)} images in {out}", file=sys.stderr)
    return out


def read_manifest(path: Path = MANIFEST) -> list[dict]:
    lines = path.read_text().splitlines()
    head = lines[0].split("\t")
    return [dict(zip(head, line.split("\t"))) for line in lines[1:] if line]


@functools.lru_cache(maxsize=1)
def library() -> tuple[np.ndarray, ...]:
    """The built library's images (RGB uint8), in manifest order. Raises a clear error when the
    library has not been built."""
    d = cache_dir()
    man = d / "manifest.tsv"
    if not man.exists():
        raise FileNotFoundError(
            f"the texture library is not built ({man} is missing): run "
            "`$VENV/bin/python -m scv.textures build` from training/")
    out = []
    for row in read_manifest(man):
        im = cv2.imread(str(d / row["file"]), cv2.IMREAD_COLOR)
        if im is None:
            raise FileNotFoundError(f"texture {d / row['file']} of {man} cannot be read")
        out.append(np.ascontiguousarray(im[..., ::-1]))
    return tuple(out)


def main(argv=None):
    import argparse
    ap = argparse.ArgumentParser(description="build the photographic texture library")
    ap.add_argument("cmd", choices=["build"])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--debs", type=Path, default=None, help="a folder already holding the .deb files")
    ap.add_argument("--manifest", type=Path, default=MANIFEST, help="where to copy manifest.tsv")
    a = ap.parse_args(argv)
    out = build(a.out, a.debs)
    a.manifest.parent.mkdir(parents=True, exist_ok=True)
    a.manifest.write_text((out / "manifest.tsv").read_text())


if __name__ == "__main__":
    main()
