"""Surface textures for the synthetic scene generator: bundled photographs and procedural patterns.

Every sampler returns an h×w×3 float32 RGB array in 0..255 and draws all its randomness from the numpy
Generator it is given, so a texture is a pure function of (generator state, h, w).

Natural textures are crops of the photographs that scikit-image ships inside its wheel (read from
`skimage.data.data_dir` directly: `skimage.data.<name>()` may try to download images that are not bundled,
and nothing here may touch the network). Images that are themselves stereo data (the Middlebury motorcycle
pair) or not photographs (logos, phantoms, synthetic charts) are left out.

More photographs can come from folders (`SyntheticConfig.photo_dirs`, `python -m ivf.data.corpus --photos DIR`):
a user's own, or photo packages of the system's registry (README "Training data"). `folder_photos` reads them
in a fixed order (sorted relative paths), shrinks each to PHOTO_LONG_SIDE and drops byte-identical files and
resized copies, so the same folders give the same textures on every machine; `photo_records` is the list a
corpus manifest keeps (name, size, SHA-1) to tell whether two machines had the same photographs.
"""
from __future__ import annotations

import hashlib
import math
import os
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ivf.errors import UserError

# File names in skimage's bundled data directory. Grey photos are colourised at sampling time.
NATURAL_IMAGE_FILES: tuple[str, ...] = (
    "astronaut.png",
    "brick.png",
    "camera.png",
    "cell.png",
    "chelsea.png",
    "clock_motion.png",
    "coffee.png",
    "coins.png",
    "grass.png",
    "gravel.png",
    "hubble_deep_field.jpg",
    "ihc.png",
    "moon.png",
    "page.png",
    "rocket.jpg",
    "text.png",
)

PROCEDURAL_KINDS: tuple[str, ...] = ("perlin", "stripes", "checker", "blobs", "gradient")
PHOTO_SUFFIXES: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")
PHOTO_LONG_SIDE = 1024  # folder photos are shrunk to this (memory: about 2 MB a photo in every worker)
MIN_PHOTO_SIDE = 64


@lru_cache(maxsize=1)
def natural_images() -> tuple[np.ndarray, ...]:
    """The bundled photographs that load offline, as H×W×3 uint8 RGB arrays (cached per process).

    Files missing from this scikit-image install are skipped (never downloaded).
    """
    try:
        from skimage.data import data_dir
    except ImportError:  # scikit-image absent: procedural textures only
        return ()
    images = []
    for name in NATURAL_IMAGE_FILES:
        path = os.path.join(data_dir, name)
        if not os.path.isfile(path):
            continue
        img = cv2.imread(path, cv2.IMREAD_COLOR)  # H,W,3 BGR uint8 (grey files are tiled)
        if img is None or min(img.shape[:2]) < 64:
            continue
        images.append(np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
    return tuple(images)


def photo_files(dirs: tuple[str, ...]) -> list[tuple[Path, Path]]:
    """(folder, file) of the image files under each folder of `dirs` (recursive), in a machine-independent
    order: folder by folder as given, sorted by path relative to the folder. A missing folder or one without
    images is a UserError."""
    files: list[tuple[Path, Path]] = []
    for d in dirs:
        root = Path(d).expanduser()
        if not root.is_dir():
            raise UserError(f"photo folder {d} does not exist or is not a folder; give a folder of JPEG/PNG "
                            f"photographs (README \"Training data\" names system packages that install some)")
        found = sorted((p for p in root.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file()),
                       key=lambda p: p.relative_to(root).as_posix())
        if not found:
            raise UserError(f"photo folder {d} holds no images ({', '.join(PHOTO_SUFFIXES)})")
        files += [(root, f) for f in found]
    return files


def _thumb(img: np.ndarray) -> np.ndarray:
    """A 16×16 grey thumbnail (float32) for spotting resized copies of one photograph."""
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, (16, 16), interpolation=cv2.INTER_AREA).astype(np.float32)


@lru_cache(maxsize=4)
def folder_photos(dirs: tuple[str, ...]) -> tuple[tuple[Path, str, np.ndarray], ...]:
    """(file relative to its folder, SHA-1, H×W×3 uint8 RGB) of each distinct photograph under `dirs`, shrunk so
    that its long side is
    at most PHOTO_LONG_SIDE (cached per process). Skipped: unreadable files, images under MIN_PHOTO_SIDE,
    byte-identical files and resized copies (same aspect within 2 %, 16×16 thumbnails within 2 grey levels)."""
    out: list[tuple[Path, str, np.ndarray]] = []
    seen: set[str] = set()
    thumbs: list[tuple[float, np.ndarray]] = []
    for root, path in photo_files(dirs):
        data = path.read_bytes()
        sha = hashlib.sha1(data).hexdigest()
        if sha in seen:
            continue
        seen.add(sha)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # H,W,3 BGR uint8 or None
        if img is None or min(img.shape[:2]) < MIN_PHOTO_SIDE:
            continue
        scale = PHOTO_LONG_SIDE / max(img.shape[:2])
        if scale < 1.0:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        img = np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        aspect, thumb = img.shape[1] / img.shape[0], _thumb(img)
        if any(abs(a / aspect - 1.0) < 0.02 and float(np.abs(th - thumb).mean()) < 2.0 for a, th in thumbs):
            continue
        thumbs.append((aspect, thumb))
        out.append((path.relative_to(root), sha, img))
    return tuple(out)


def photo_records(dirs: tuple[str, ...]) -> list[dict]:
    """What a corpus manifest keeps of the folder photographs it used: relative name, size as used, SHA-1."""
    return [{"name": name.as_posix(), "size": [img.shape[1], img.shape[0]], "sha1": sha}
            for name, sha, img in folder_photos(tuple(dirs))]


@lru_cache(maxsize=4)
def texture_photos(dirs: tuple[str, ...] = ()) -> tuple[np.ndarray, ...]:
    """The photographs textures are cut from: the bundled ones, then those under `dirs` (cached per process)."""
    return natural_images() + tuple(img for _, _, img in folder_photos(dirs))


def natural_image_names() -> list[str]:
    """Names of the bundled photographs that `natural_images` actually loads here."""
    try:
        from skimage.data import data_dir
    except ImportError:
        return []
    return [n for n in NATURAL_IMAGE_FILES if os.path.isfile(os.path.join(data_dir, n))]


def sample_texture(rng: np.random.Generator, h: int, w: int, natural_prob: float = 0.55,
                   photo_dirs: tuple[str, ...] = ()) -> np.ndarray:
    """A random texture: a photograph crop with probability `natural_prob`, else a procedural pattern.

    The photographs are the bundled ones and those under `photo_dirs` (folder_photos), drawn uniformly.
    Returns h×w×3 float32 in 0..255. A faint multiplicative shading is added so that even flat
    patterns carry some low-frequency variation.
    """
    photos = texture_photos(tuple(photo_dirs))
    if photos and rng.random() < natural_prob:
        tex = natural_crop(rng, h, w, photos[int(rng.integers(len(photos)))])
    else:
        kind = PROCEDURAL_KINDS[int(rng.choice(len(PROCEDURAL_KINDS), p=[0.35, 0.17, 0.13, 0.2, 0.15]))]
        tex = procedural(rng, kind, h, w)
    if rng.random() < 0.5:  # smooth shading common to both views (it lives on the surface)
        shade = 1.0 + rng.uniform(0.1, 0.4) * (perlin(rng, h, w, octaves=2, base_cells=2) - 0.5)
        tex = tex * shade[..., None]
    return np.clip(tex, 0.0, 255.0).astype(np.float32, copy=False)


def natural_crop(rng: np.random.Generator, h: int, w: int, photo: np.ndarray) -> np.ndarray:
    """A randomly scaled (2^U(-1, 1)), rotated and recoloured h×w crop of `photo` (H×W×3 uint8).

    Returns h×w×3 float32 0..255. The crop always lies inside the photo (mirrored borders would make
    symmetric, self-similar textures): the scale is raised where the rotated box would not fit.
    """
    ph, pw = photo.shape[:2]
    angle = rng.uniform(-math.pi, math.pi) if rng.random() < 0.5 else rng.uniform(-0.3, 0.3)
    ca, sa = abs(math.cos(angle)), abs(math.sin(angle))
    fit = max((ca * w + sa * h + 2) / pw, (sa * w + ca * h + 2) / ph)  # smallest scale that fits
    scale = max(2.0 ** rng.uniform(-1.0, 1.0), fit)  # output pixels per photo pixel
    ex, ey = (ca * w + sa * h) / (2 * scale), (sa * w + ca * h) / (2 * scale)  # half extents in the photo
    cx = rng.uniform(ex, max(ex, pw - 1 - ex))
    cy = rng.uniform(ey, max(ey, ph - 1 - ey))
    cos, sin = math.cos(angle) / scale, math.sin(angle) / scale
    # Inverse map: photo = centre + R/scale · (out − out_centre)
    ox, oy = (w - 1) / 2.0, (h - 1) / 2.0
    m = np.array([[cos, -sin, cx - cos * ox + sin * oy],
                  [sin, cos, cy - sin * ox - cos * oy]], dtype=np.float64)
    interp = cv2.INTER_LINEAR if scale >= 1.0 else cv2.INTER_AREA
    if scale < 1.0:  # minification: pre-blur so the crop does not alias
        src = cv2.GaussianBlur(photo, (0, 0), sigmaX=0.5 / scale)
    else:
        src = photo
    out = cv2.warpAffine(src, m, (w, h), flags=interp | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REFLECT101).astype(np.float32)  # h,w,3
    return recolor(rng, out)


def recolor(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Random colour change of an h×w×3 float image: tint grey images, else permute/saturate channels,
    then a random contrast and brightness. Returns float32 (not clipped)."""
    is_grey = bool(np.abs(img[..., 0] - img[..., 1]).max() < 1 and np.abs(img[..., 1] - img[..., 2]).max() < 1)
    if is_grey or rng.random() < 0.2:
        luma = img.mean(axis=2, keepdims=True)
        tint = rng.uniform(0.4, 1.0, size=3).astype(np.float32)
        tint /= tint.max()
        img = luma * tint
    else:
        img = img[..., rng.permutation(3)]
        sat = rng.uniform(0.5, 1.3)
        luma = img.mean(axis=2, keepdims=True)
        img = luma + sat * (img - luma)
    contrast = rng.uniform(0.6, 1.3)
    mean = float(img.mean())
    img = (img - mean) * contrast + rng.uniform(0.7, 1.2) * mean
    return img.astype(np.float32, copy=False)


def procedural(rng: np.random.Generator, kind: str, h: int, w: int) -> np.ndarray:
    """A procedural pattern of the given kind (one of PROCEDURAL_KINDS), h×w×3 float32 0..255."""
    c0, c1 = _colour_pair(rng)
    if kind == "perlin":
        if rng.random() < 0.5:  # independent noise per channel
            chans = [perlin(rng, h, w) for _ in range(3)]
            base = np.stack(chans, axis=2) * 255.0
            return recolor(rng, base)
        t = perlin(rng, h, w)[..., None]
        return c0 + (c1 - c0) * t
    if kind == "stripes":
        period = rng.uniform(3.0, 40.0)
        u, _ = _rotated_coords(rng, h, w)
        t = 0.5 + 0.5 * np.sin(2.0 * np.pi * u / period + rng.uniform(0, 2 * np.pi))
        if rng.random() < 0.5:
            t = (t > 0.5).astype(np.float32)
        t = _soften(t)
        return c0 + (c1 - c0) * t[..., None]
    if kind == "checker":
        period = rng.uniform(4.0, 40.0)
        u, v = _rotated_coords(rng, h, w)
        t = ((np.floor(u / period) + np.floor(v / period)) % 2).astype(np.float32)
        t = _soften(t)
        return c0 + (c1 - c0) * t[..., None]
    if kind == "blobs":
        img = np.empty((h, w, 3), np.float32)
        img[:] = c0
        n = int(rng.integers(5, 40))
        r_max = max(2.0, 0.25 * min(h, w))
        for _ in range(n):
            colour = rng.uniform(0, 255, size=3)
            centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            r = int(rng.uniform(1.5, r_max))
            cv2.circle(img, centre, r, tuple(float(c) for c in colour), thickness=-1, lineType=cv2.LINE_AA)
        img += (perlin(rng, h, w, octaves=3, base_cells=8)[..., None] - 0.5) * rng.uniform(10, 60)
        return _soften(img)
    if kind == "gradient":
        u, _ = _rotated_coords(rng, h, w)
        span = max(float(u.max() - u.min()), 1.0)
        t = ((u - u.min()) / span)[..., None]
        img = c0 + (c1 - c0) * t
        img += (perlin(rng, h, w, octaves=4, base_cells=16)[..., None] - 0.5) * rng.uniform(5, 30)
        return img
    raise ValueError(f"unknown procedural texture {kind!r}; choose one of {PROCEDURAL_KINDS}")


def perlin(rng: np.random.Generator, h: int, w: int, octaves: int | None = None,
           base_cells: int | None = None) -> np.ndarray:
    """Multi-octave value noise (a cheap Perlin stand-in): h×w float32 in 0..1.

    Octave o is a (base_cells·2^o)-cell random grid upsampled bicubically, weighted by persistence^o.
    """
    octaves = int(rng.integers(2, 6)) if octaves is None else octaves
    cells = int(rng.integers(2, 9)) if base_cells is None else base_cells
    persistence = rng.uniform(0.4, 0.8)
    acc = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        gh = max(2, min(h, int(round(cells * 2 ** o * h / max(h, w))) + 1))
        gw = max(2, min(w, int(round(cells * 2 ** o * w / max(h, w))) + 1))
        grid = rng.random((gh, gw), dtype=np.float32)
        acc += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
    acc /= total
    lo, hi = float(acc.min()), float(acc.max())
    return (acc - lo) / max(hi - lo, 1e-6)


def _colour_pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    c0 = rng.uniform(0, 255, size=3).astype(np.float32)
    c1 = rng.uniform(0, 255, size=3).astype(np.float32)
    if np.abs(c1 - c0).mean() < 40:  # keep some contrast
        c1 = 255.0 - c0
    return c0, c1


def _rotated_coords(rng: np.random.Generator, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) = pixel coordinates rotated by a random angle θ: u = x cos θ + y sin θ, v = −x sin θ + y cos θ.

    Both h×w float32.
    """
    theta = rng.uniform(0, np.pi)
    c, s = np.float32(np.cos(theta)), np.float32(np.sin(theta))
    xs = np.arange(w, dtype=np.float32)[None, :]
    ys = np.arange(h, dtype=np.float32)[:, None]
    return xs * c + ys * s, ys * c - xs * s


def _soften(img: np.ndarray, sigma: float = 0.7) -> np.ndarray:
    """A slight blur so hard pattern edges do not alias when the surface is resampled."""
    return cv2.GaussianBlur(img.astype(np.float32, copy=False), (0, 0), sigmaX=sigma)
