"""Random layered scenes: what a scene holds (`SyntheticConfig`) and how one is drawn from a seed (`generate`).

A scene is a far slanted background plane plus objects (slanted planes with polygon/ellipse masks, curved
patches whose disparity is quadratic in x and y, thin bars and wires), each a `Layer` with a texture, rendered
by `ivf.data.render` (both views from one geometry, exact disparity and occlusion). `generate` then adds the
photometric and camera effects (`ivf.data.realism`) that differ between the two views.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ivf.data import realism, textures
from ivf.data.realism import Realism
from ivf.data.render import Layer, Surface, SyntheticPair, render_float
from ivf.errors import UserError
from ivf.images import as_uint8

GENERATOR_VERSION = 1  # bump when the same seed and config would render a different pair


@dataclass(frozen=True)
class SyntheticConfig:
    """What random scenes look like. Sizes in pixels of the rendered pair; disparities in those pixels.

    height, width: output size. max_disp: largest disparity anywhere (default 192 at this size).
    min_disp: smallest disparity (the background is never at infinity).
    num_objects: inclusive (min, max) number of objects in front of the background.
    thin_prob / curved_prob: probability that an object is a thin structure / a curved (quadratic) patch.
    max_slope: bound on |∂d/∂x| and |∂d/∂y| of every surface (disparity px per image px), < 1.
    scene_range_min: the nearest surface of a scene has disparity max_disp · 2^U(log2(scene_range_min), 0),
      so some scenes span a few pixels and others the full range.
    object_size: (min, max) object size as a fraction of min(height, width) (log-uniform).
    natural_texture_prob: share of textures cut from photographs (the rest are procedural).
    photo_dirs: folders of more photographs beside the bundled ones (ivf.data.textures.folder_photos); the
      same folders with the same files give the same pairs (a corpus manifest records the files' SHA-1).
    photometric: per-view differences (gain, gamma, blur, noise) on; their maxima follow.
    realism: what real pairs have and these scenes otherwise lack (ivf.data.realism; off by default,
      `realism.REAL` for `--style real`).
    """

    height: int = 192
    width: int = 256
    max_disp: float = 192.0
    min_disp: float = 0.5
    num_objects: tuple[int, int] = (6, 18)
    thin_prob: float = 0.15
    curved_prob: float = 0.3
    max_slope: float = 0.25
    scene_range_min: float = 1.0 / 16.0
    object_size: tuple[float, float] = (0.1, 0.8)
    natural_texture_prob: float = 0.55
    photo_dirs: tuple[str, ...] = ()
    photometric: bool = True
    max_gain: float = 0.04  # per-view gain in 1 ± max_gain (plus ± max_gain/3 per channel)
    max_gamma: float = 0.05  # per-view gamma in 1 ± max_gamma
    max_blur_sigma: float = 0.5  # per-view Gaussian blur sigma in U(0, max)
    max_noise_sigma: float = 1.5  # per-view Gaussian noise sigma in U(0, max), grey levels
    realism: Realism = Realism()

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise UserError(f"synthetic pair size must be at least 8×8, got {self.width}×{self.height}")
        if not (0 < self.min_disp < self.max_disp):
            raise UserError(f"need 0 < min_disp < max_disp, got {self.min_disp} and {self.max_disp}")
        lo, hi = self.num_objects
        if not (0 <= lo <= hi):
            raise UserError(f"num_objects must be (min, max) with 0 <= min <= max, got {self.num_objects}")
        for name in ("thin_prob", "curved_prob", "natural_texture_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise UserError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if isinstance(self.photo_dirs, str) or not all(isinstance(d, str) for d in self.photo_dirs):
            raise UserError(f"photo_dirs must be a tuple of folder paths, got {self.photo_dirs!r}")
        if not 0.0 <= self.max_slope < 0.9:
            raise UserError(f"max_slope must be in [0, 0.9), got {self.max_slope}")
        if not 0.0 < self.scene_range_min <= 1.0:
            raise UserError(f"scene_range_min must be in (0, 1], got {self.scene_range_min}")
        s_lo, s_hi = self.object_size
        if not 0.0 < s_lo <= s_hi:
            raise UserError(f"object_size must be (min, max) fractions with 0 < min <= max, got {self.object_size}")
        for name in ("max_gain", "max_gamma", "max_blur_sigma", "max_noise_sigma"):
            if getattr(self, name) < 0:
                raise UserError(f"{name} must be >= 0, got {getattr(self, name)}")

    @property
    def canvas_width(self) -> int:
        """Width of the left-coordinate canvas that covers everything the right view can see."""
        return self.width + int(math.ceil(self.max_disp)) + 2


# ------------------------------------------------------------------------------------------- sampling


def generate(seed: int, config: SyntheticConfig = SyntheticConfig()) -> SyntheticPair:
    """A random rectified pair, a pure function of (seed, config) and GENERATOR_VERSION.

    Returns left/right H×W×3 uint8, disp H×W float32 in [min_disp, max_disp], occlusion H×W bool.
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([int(seed), GENERATOR_VERSION])
    layers, meta = sample_scene(rng, config)
    left, right, disp, occ = render_float(layers, config.height, config.width)
    realism.add_speculars(rng, left, right, disp, config.realism)
    if config.photometric:
        left = _photometric(rng, left, config)
        right = _photometric(rng, right, config)
    left, right = realism.camera(rng, left, config.realism), realism.camera(rng, right, config.realism)
    return SyntheticPair(as_uint8(left), as_uint8(right), disp, occ, seed=int(seed), meta=meta)


def sample_scene(rng: np.random.Generator, config: SyntheticConfig) -> tuple[list[Layer], dict]:
    """Background plus objects (back to front is not required: the z-buffer orders them)."""
    top = config.max_disp * 2.0 ** rng.uniform(math.log2(config.scene_range_min), 0.0)
    top = max(top, config.min_disp * 2)
    bg_hi = config.min_disp + (top - config.min_disp) * rng.uniform(0.05, 0.4)
    layers = [_background(rng, config, bg_hi)]
    n = int(rng.integers(config.num_objects[0], config.num_objects[1] + 1))
    for _ in range(n):
        layer = _object(rng, config, lo=config.min_disp, hi=top, bg_hi=bg_hi)
        if layer is not None:
            layers.append(layer)
    return layers, {"top_disp": float(top), "background_max_disp": float(bg_hi), "objects": len(layers) - 1}


def _background(rng: np.random.Generator, config: SyntheticConfig, hi: float) -> Layer:
    h, wc = config.height, config.canvas_width
    lo = config.min_disp
    surf = Surface(c=rng.uniform(lo, hi), gx=rng.normal(0, 0.05), gy=rng.normal(0, 0.08),
                   xc=wc / 2.0, yc=h / 2.0)
    if rng.random() < 0.3:  # gently curved background
        surf = Surface(surf.c, surf.gx, surf.gy, rng.normal(0, 2e-4), rng.normal(0, 2e-4), rng.normal(0, 2e-4),
                       surf.xc, surf.yc)
    surf = _fit_surface(surf, 0, 0, h, wc, lo, hi, config.max_slope)
    tex = _texture(rng, h, wc, config)
    return Layer(surf, 0, 0, np.ones((h, wc), bool), tex, kind="background")


def _object(rng: np.random.Generator, config: SyntheticConfig, lo: float, hi: float, bg_hi: float) -> Layer | None:
    h, w, wc = config.height, config.width, config.canvas_width
    kind = "thin" if rng.random() < config.thin_prob else ("curved" if rng.random() < config.curved_prob else "plane")
    # Centre disparity: mostly in front of the background, anywhere up to the scene's nearest disparity.
    c = realism.centre_disparity(rng, max(lo, 0.5 * bg_hi), hi, config.realism.depth_sampling)
    if kind == "thin":
        mask, x0, y0 = _thin_mask(rng, config, c)
    else:
        size = min(h, w) * 2.0 ** rng.uniform(*np.log2(config.object_size))
        aspect = 2.0 ** rng.uniform(-0.8, 0.8)
        hb, wb = max(4, int(size / math.sqrt(aspect))), max(4, int(size * math.sqrt(aspect)))
        # Most objects sit in the left view; some only in the strip the right view alone sees.
        xc = rng.uniform(0, w) if rng.random() < 0.85 else rng.uniform(w, w + c)
        yc = rng.uniform(0, h)
        x0, y0 = int(xc - wb / 2), int(yc - hb / 2)
        mask = _shape_mask(rng, hb, wb)
    # Clip the box to the canvas.
    mask, x0, y0 = _clip_box(mask, x0, y0, h, wc)
    if mask is None or not mask.any():
        return None
    hb, wb = mask.shape
    slope = config.max_slope
    surf = Surface(c=c, gx=rng.uniform(-slope, slope) * rng.random(), gy=rng.uniform(-slope, slope) * rng.random(),
                   xc=x0 + wb / 2.0, yc=y0 + hb / 2.0)
    if kind == "curved":
        curv = rng.uniform(0.5, 4.0) * c / max(hb, wb) ** 2 * rng.choice([-1.0, 1.0])
        surf = Surface(surf.c, surf.gx, surf.gy, curv * rng.uniform(0.3, 1.0), curv * rng.uniform(-0.5, 0.5),
                       curv * rng.uniform(0.3, 1.0), surf.xc, surf.yc)
    surf = _fit_surface(surf, x0, y0, hb, wb, lo, hi, slope)
    if kind == "thin" and rng.random() < 0.7:
        c0 = rng.uniform(0, 255, size=3).astype(np.float32)
        tex = np.empty((hb, wb, 3), np.float32)
        tex[:] = c0
        tex += (textures.perlin(rng, hb, wb, octaves=3)[..., None] - 0.5) * rng.uniform(10, 60)
    else:
        tex = _texture(rng, hb, wb, config)
    return Layer(surf, x0, y0, mask, tex, kind=kind)


def _texture(rng: np.random.Generator, h: int, w: int, config: SyntheticConfig) -> np.ndarray:
    """A surface texture: textureless or repetitive as `config.realism` asks, else photo or procedural."""
    special = realism.scene_texture(rng, h, w, config.realism)
    if special is not None:
        return special
    return textures.sample_texture(rng, h, w, config.natural_texture_prob, config.photo_dirs)


def _fit_surface(surf: Surface, x0: int, y0: int, hb: int, wb: int, lo: float, hi: float,
                 max_slope: float) -> Surface:
    """Shrink the surface's variation so |∂d/∂x|, |∂d/∂y| <= max_slope and lo <= d <= hi over its box."""
    c = float(np.clip(surf.c, lo, hi))
    surf = Surface(c, surf.gx, surf.gy, surf.qxx, surf.qxy, surf.qyy, surf.xc, surf.yc)
    xs = np.linspace(x0, x0 + wb - 1, num=min(wb, 48), dtype=np.float32)[None, :]
    ys = np.linspace(y0, y0 + hb - 1, num=min(hb, 48), dtype=np.float32)[:, None]
    u, v = xs - np.float32(surf.xc), ys - np.float32(surf.yc)
    gx = surf.gx + 2 * surf.qxx * u + surf.qxy * v
    gy = surf.gy + 2 * surf.qyy * v + surf.qxy * u
    peak = max(float(np.abs(gx).max()), float(np.abs(gy).max()), 1e-9)
    s = min(1.0, max_slope / peak)
    var = surf.at(xs, ys) - np.float32(c)
    vmax, vmin = float(var.max()), float(var.min())
    if vmax > 0:
        s = min(s, (hi - c) / vmax)
    if vmin < 0:
        s = min(s, (c - lo) / -vmin)
    return surf.scaled(max(0.0, s) * 0.999)


def _clip_box(mask: np.ndarray, x0: int, y0: int, h: int, wc: int):
    hb, wb = mask.shape
    ca, cb = max(0, -x0), min(wb, wc - x0)
    ra, rb = max(0, -y0), min(hb, h - y0)
    if ca >= cb or ra >= rb:
        return None, x0, y0
    return np.ascontiguousarray(mask[ra:rb, ca:cb]), x0 + ca, y0 + ra


def _shape_mask(rng: np.random.Generator, hb: int, wb: int) -> np.ndarray:
    """A random filled shape in an hb×wb box: star-shaped polygon, ellipse or rotated rectangle (+ hole)."""
    m = np.zeros((hb, wb), np.uint8)
    cx, cy, rx, ry = (wb - 1) / 2.0, (hb - 1) / 2.0, wb / 2.0, hb / 2.0
    kind = rng.choice(3, p=[0.5, 0.3, 0.2])
    if kind == 0:
        n = int(rng.integers(3, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, size=n))
        rad = rng.uniform(0.35, 1.0, size=n)
        pts = np.stack([cx + rx * rad * np.cos(ang), cy + ry * rad * np.sin(ang)], axis=1)
        cv2.fillPoly(m, [np.round(pts).astype(np.int32)], 1)
    elif kind == 1:
        cv2.ellipse(m, (int(round(cx)), int(round(cy))), (max(1, int(rx)), max(1, int(ry))),
                    0.0, 0.0, 360.0, 1, thickness=-1)
    else:
        theta = rng.uniform(0, np.pi)
        half = np.array([rx, ry]) * rng.uniform(0.5, 0.7)
        box = cv2.boxPoints(((cx, cy), (2 * half[0], 2 * half[1]), math.degrees(theta)))
        cv2.fillPoly(m, [np.round(box).astype(np.int32)], 1)
    if rng.random() < 0.15 and min(hb, wb) > 12:  # a hole: the background shows through
        hx, hy = int(cx + rng.uniform(-0.2, 0.2) * wb), int(cy + rng.uniform(-0.2, 0.2) * hb)
        cv2.ellipse(m, (hx, hy), (max(1, int(rx * rng.uniform(0.1, 0.35))), max(1, int(ry * rng.uniform(0.1, 0.35)))),
                    rng.uniform(0, 180), 0.0, 360.0, 0, thickness=-1)
    return m.astype(bool)


def _thin_mask(rng: np.random.Generator, config: SyntheticConfig, c: float) -> tuple[np.ndarray, int, int]:
    """Bars and wires (1–5 parallel lines, 1–4 px wide) across a large box; returns (mask, x0, y0)."""
    h, w = config.height, config.width
    hb = int(rng.uniform(0.3, 1.0) * h) + 4
    wb = int(rng.uniform(0.3, 1.0) * w) + 4
    x0 = int(rng.uniform(-0.2 * wb, w + 0.5 * c - 0.5 * wb))
    y0 = int(rng.uniform(-0.2 * hb, h - 0.5 * hb))
    m = np.zeros((hb, wb), np.uint8)
    theta = rng.uniform(0, np.pi)
    dx, dy = math.cos(theta), math.sin(theta)
    length = math.hypot(hb, wb)
    count = int(rng.integers(1, 6))
    spacing = rng.uniform(4, 20)
    thickness = int(rng.integers(1, 5))
    cx, cy = wb / 2.0, hb / 2.0
    for i in range(count):
        off = (i - (count - 1) / 2.0) * spacing
        px, py = cx - dy * off, cy + dx * off
        p1 = (int(round(px - dx * length)), int(round(py - dy * length)))
        p2 = (int(round(px + dx * length)), int(round(py + dy * length)))
        cv2.line(m, p1, p2, 1, thickness=thickness)
    return m.astype(bool), x0, y0


def _photometric(rng: np.random.Generator, img: np.ndarray, config: SyntheticConfig) -> np.ndarray:
    """Per-view camera differences: gain (per channel) and gamma (one lookup table), slight blur, sensor
    noise. H×W×3 float 0..255 → H×W×3 float32."""
    gain = 1.0 + rng.uniform(-config.max_gain, config.max_gain) \
        + rng.uniform(-config.max_gain / 3, config.max_gain / 3, size=3)
    gamma = 1.0 + rng.uniform(-config.max_gamma, config.max_gamma)
    levels = np.arange(256, dtype=np.float64)[:, None] / 255.0
    lut = np.clip(np.rint(255.0 * levels ** gamma * gain[None, :]), 0, 255).astype(np.uint8)  # 256,3
    out = cv2.LUT(as_uint8(img), lut.reshape(256, 1, 3))  # H,W,3 uint8
    sigma = rng.uniform(0.0, config.max_blur_sigma)
    if sigma > 0.05:
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=sigma)
    noise = rng.uniform(0.0, config.max_noise_sigma)
    out = out.astype(np.float32)
    if noise > 0:
        out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(noise)
    return out
