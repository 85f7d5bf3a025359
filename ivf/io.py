"""File formats: images, PFM, KITTI disparity PNG and the shared scene layout (calibration files: ivf.calibration).

Conventions: images are RGB, H×W×3 (H×W×1 when asked to keep grey); disparity maps are float32 H×W in
pixels, top row first, NaN = invalid. The shared scene layout (DESIGN §6) is
`<scene>/left.png, right.png, disp.npy (float32, NaN = unknown), calib.json`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ivf.calibration import Calibration
from ivf.errors import UserError
from ivf.files import existing_file

# -------------------------------------------------------------------------------------------- images


def read_image(path: str | Path, *, keep_gray: bool = False, name: str = "image") -> np.ndarray:
    """Read an image file as RGB.

    Returns H×W×3 (or H×W×1 for a grey file when keep_gray=True). 8-bit files give uint8; 16-bit files
    give float32 in 0..255 (value / 257) so no precision is lost. Alpha is dropped (RGBA → RGB), grey is
    tiled to 3 channels, JPEG EXIF orientation is applied. `name` ("left image", ...) is used in errors.
    Raises UserError for a missing, empty or undecodable file.
    """
    p = existing_file(path, name)
    # ANYCOLOR|ANYDEPTH: keep 1-channel and 16-bit data as they are; unlike IMREAD_UNCHANGED it drops alpha
    # and honours the EXIF orientation.
    img = cv2.imread(str(p), cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH)
    if img is None:
        raise UserError(f"{name} {p} is not an image OpenCV can read (use PNG or JPEG)")
    if img.size == 0:
        raise UserError(f"{name} {p} has no pixels")
    if img.ndim == 2:
        img = img[..., None]
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.dtype == np.uint16:
        img = img.astype(np.float32) / 257.0
    elif img.dtype != np.uint8:
        img = img.astype(np.float32)
    if img.shape[2] == 1 and not keep_gray:
        img = np.repeat(img, 3, axis=2)
    return img


def write_image(path: str | Path, img: np.ndarray) -> Path:
    """Write an RGB (H×W×3) or grey (H×W / H×W×1) image; float input is taken as 0..255 and rounded."""
    arr = np.asarray(img)
    if arr.dtype != np.uint8:
        arr = np.clip(np.rint(arr.astype(np.float32)), 0, 255).astype(np.uint8)
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    return _imwrite(path, arr)


def _imwrite(path: str | Path, arr: np.ndarray) -> Path:
    """cv2.imwrite into a folder made if missing (arr in OpenCV's channel order); a failure is a UserError."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    try:
        written = cv2.imwrite(str(p), arr)
    except cv2.error as exc:  # e.g. no writer for the extension
        raise UserError(f"could not write {p}: {exc.err or exc}; use .png (or another image extension)") from exc
    if not written:
        raise UserError(f"could not write {p}: check that its folder is writable")
    return p



# ----------------------------------------------------------------------------------------------- PFM


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file → float32 H×W (header "Pf") or H×W×3 ("PF"), top row first.

    PFM stores rows bottom-up; a negative scale means little-endian data. Infinities are kept as they are
    (the datasets use inf for unknown disparity; callers map it to NaN).
    """
    p = existing_file(path, "PFM file")
    with open(p, "rb") as f:
        header = f.readline().strip()
        if header not in (b"PF", b"Pf"):
            raise UserError(f"{p} is not a PFM file (header {header[:8]!r})")
        dims = f.readline()
        while dims.startswith(b"#"):
            dims = f.readline()
        try:
            width, height = (int(v) for v in dims.split())
            scale = float(f.readline().strip())
        except ValueError as exc:
            raise UserError(f"{p} has a malformed PFM header") from exc
        channels = 3 if header == b"PF" else 1
        dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
        data = np.fromfile(f, dtype=dtype, count=width * height * channels)
    if data.size != width * height * channels:
        raise UserError(f"{p} is truncated: expected {width}x{height}x{channels} floats, found {data.size}")
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path: str | Path, array: np.ndarray) -> Path:
    """Write float32 H×W or H×W×3 as PFM (little-endian, scale -1, rows bottom-up). NaN/inf are kept."""
    arr = np.asarray(array, dtype=np.float32)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)):
        raise UserError(f"PFM holds H×W or H×W×3 arrays, got shape {arr.shape}")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    header = b"PF\n" if arr.ndim == 3 else b"Pf\n"
    with open(p, "wb") as f:
        f.write(header)
        f.write(f"{arr.shape[1]} {arr.shape[0]}\n".encode())
        f.write(b"-1\n")
        f.write(np.ascontiguousarray(np.flipud(arr)).astype("<f4").tobytes())
    return p


# ------------------------------------------------------------------------------------ KITTI disparity


def read_kitti_disparity(path: str | Path) -> np.ndarray:
    """Read a KITTI 16-bit disparity PNG → float32 H×W pixels (value / 256), 0 → NaN."""
    p = existing_file(path, "disparity PNG")
    raw = cv2.imread(str(p), cv2.IMREAD_ANYDEPTH)
    if raw is None or raw.ndim != 2:
        raise UserError(f"{p} is not a 1-channel disparity PNG")
    disp = raw.astype(np.float32) / 256.0
    disp[raw == 0] = np.nan
    return disp


def write_kitti_disparity(path: str | Path, disp: np.ndarray) -> Path:
    """Write float H×W disparity (pixels) as a KITTI uint16 PNG: round(d·256), NaN/inf/≤0 → 0 (invalid).

    Valid values are clipped to 1..65535 (d in (0, 256)) so a tiny positive disparity stays valid.
    Values that are multiples of 1/256 round-trip exactly.
    """
    d = np.asarray(disp, dtype=np.float64)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise UserError(f"a disparity map is H×W, got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    raw = np.zeros(d.shape, np.uint16)
    raw[valid] = np.clip(np.rint(d[valid] * 256.0), 1, 65535).astype(np.uint16)
    return _imwrite(path, raw)


def read_disparity(path: str | Path) -> np.ndarray:
    """Read a disparity map by extension: .npy (NaN = invalid), .pfm (inf → NaN) or KITTI .png → float32 H×W."""
    p = existing_file(path, "disparity file")
    ext = p.suffix.lower()
    if ext == ".npy":
        try:
            disp = np.load(p, allow_pickle=False)
        except ValueError as exc:
            raise UserError(f"{p} is not a readable .npy array") from exc
        disp = np.asarray(disp, dtype=np.float32)
    elif ext == ".pfm":
        disp = read_pfm(p)
    elif ext == ".png":
        disp = read_kitti_disparity(p)
    else:
        raise UserError(f"unknown disparity format {ext!r} for {p}: use .npy, .pfm or a KITTI 16-bit .png")
    disp = np.squeeze(disp) if disp.ndim == 3 and disp.shape[-1] == 1 else disp
    if disp.ndim != 2:
        raise UserError(f"disparity {p} must be H×W, got shape {disp.shape}")
    disp = disp.copy()
    disp[~np.isfinite(disp)] = np.nan
    return disp


# --------------------------------------------------------------------------------------------- scenes


@dataclass
class Scene:
    """One stereo pair in the shared layout. left/right: H×W×3 uint8 RGB (grey tiled unless kept);
    disp: float32 H×W left-view disparity in px, NaN = unknown (None when absent); calib: None when the
    scene has no usable calibration; meta: the raw calib.json dict ({} when absent)."""

    name: str
    left: np.ndarray
    right: np.ndarray
    disp: np.ndarray | None = None
    calib: Calibration | None = None
    path: Path | None = None
    meta: dict = field(default_factory=dict)


def load_scene(directory: str | Path, *, keep_gray: bool = False) -> Scene:
    """Load `<dir>/left.png, right.png` and, when present, `disp.npy` and `calib.json`."""
    d = Path(directory)
    if not d.is_dir():
        raise UserError(f"scene folder not found: {d}")
    left = read_image(d / "left.png", keep_gray=keep_gray, name="left image")
    right = read_image(d / "right.png", keep_gray=keep_gray, name="right image")
    disp = read_disparity(d / "disp.npy") if (d / "disp.npy").exists() else None
    meta, calib = {}, None
    if (d / "calib.json").exists():
        meta = json.loads((d / "calib.json").read_text())
        calib = Calibration.from_json(meta)
        if calib is not None:
            calib = calib.fit_to(left.shape[1], left.shape[0])
    if disp is not None and disp.shape != left.shape[:2]:
        raise UserError(f"{d}: disp.npy is {disp.shape[1]}x{disp.shape[0]} but left.png is "
                        f"{left.shape[1]}x{left.shape[0]}")
    return Scene(name=d.name, left=left, right=right, disp=disp, calib=calib, path=d, meta=meta)


def read_occlusion(directory: str | Path | None) -> np.ndarray | None:
    """H×W bool of a scene folder's occlusion.png (True: the left pixel is hidden in the right view; written by
    ivf.data.corpus), or None when the folder has none."""
    path = None if directory is None else Path(directory) / "occlusion.png"
    if path is None or not path.is_file():
        return None
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0


def save_scene(directory: str | Path, scene: Scene) -> Path:
    """Write a Scene in the shared layout (grey images, i.e. 1-channel arrays, stay 1-channel)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    write_image(d / "left.png", scene.left)
    write_image(d / "right.png", scene.right)
    if scene.disp is not None:
        np.save(d / "disp.npy", np.asarray(scene.disp, dtype=np.float32))
    if scene.calib is not None or scene.meta:
        data = dict(scene.meta)
        if scene.calib is not None:
            data.update(scene.calib.to_json())
        (d / "calib.json").write_text(json.dumps(data, indent=2))
    return d


def find_scenes(root: str | Path) -> list[Path]:
    """Sorted scene folders (those holding left.png and right.png) directly under `root`."""
    r = Path(root)
    if not r.is_dir():
        return []
    return sorted(p for p in r.iterdir() if (p / "left.png").is_file() and (p / "right.png").is_file())

