"""The photometric check of a ground-truth disparity: the right view sampled at x − d reproduces the left view.

The shared scenes' MANIFEST.md describes this check; the generator's, the augmenter's and the realism tests
run it on synthetic pairs, and `ivf.data.realval` writes its result into a scene's SOURCE.md. A GT that is
read with the wrong sign, scale or row order loses to itself encoded wrongly (`encoding_check`).
"""
from __future__ import annotations

import cv2
import numpy as np

# The wrong encodings a reader of disparity files gets by mistake (MANIFEST.md's list).
WRONG_ENCODINGS = ("x0.5", "x0.9", "x1.1", "x2", "+2px", "flipud", "negated", "zero")


def warp_right(right: np.ndarray, disp_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The right view sampled at (x − d, y) with bilinear interpolation, and where that lies in the image.

    right: H×W or H×W×C (any dtype); disp_px: H×W float, NaN = unknown. Returns (warped float32 of right's
    shape, inside: H×W bool, False where d is NaN or x − d falls outside [0, W − 1]).
    """
    d = np.asarray(disp_px, np.float32)
    if d.ndim != 2 or tuple(right.shape[:2]) != d.shape:
        raise ValueError(f"disparity {d.shape} does not match the right view {tuple(right.shape[:2])}")
    h, w = d.shape
    map_x = np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(d)  # H,W
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)  # H,W
    warped = cv2.remap(np.asarray(right, np.float32), map_x, map_y, cv2.INTER_LINEAR)
    inside = np.isfinite(d) & (map_x >= 0) & (map_x <= w - 1)
    return warped, inside


def _grey(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img, np.float32)
    return img if img.ndim == 2 else img.mean(axis=2)


def warp_mae(left: np.ndarray, right: np.ndarray, disp_px: np.ndarray, mask: np.ndarray | None = None, *,
             normalise: bool = False) -> float:
    """Mean |left − right(x − d)| in grey levels (channel mean) over `mask` ∩ the valid, in-bounds pixels.

    normalise: match the warped right view's mean and std to the left's first, per channel, over those
    pixels (cameras that differ in exposure or gain). NaN when no pixel is left.
    """
    warped, inside = warp_right(right, disp_px)
    ok = inside if mask is None else inside & np.asarray(mask, bool)
    if not ok.any():
        return float("nan")
    lf = np.asarray(left, np.float32)
    if normalise:
        w3, l3 = (warped[..., None], lf[..., None]) if warped.ndim == 2 else (warped, lf)
        for c in range(w3.shape[2]):
            a, b = w3[..., c][ok], l3[..., c][ok]
            w3[..., c] = (w3[..., c] - a.mean()) / max(float(a.std()), 1e-3) * b.std() + b.mean()
        warped = w3[..., 0] if warped.ndim == 2 else w3
    return float(np.abs(_grey(warped) - _grey(lf))[ok].mean())


def wrongly_encoded(disp_px: np.ndarray, name: str) -> np.ndarray:
    """`disp_px` encoded as one of WRONG_ENCODINGS (for the check below)."""
    d = np.asarray(disp_px, np.float32)
    table = {"x0.5": lambda: d * 0.5, "x0.9": lambda: d * 0.9, "x1.1": lambda: d * 1.1, "x2": lambda: d * 2,
             "+2px": lambda: d + 2, "flipud": lambda: np.flipud(d), "negated": lambda: -d,
             "zero": lambda: np.where(np.isfinite(d), 0.0, np.nan).astype(np.float32)}
    if name not in table:
        raise ValueError(f"unknown encoding {name!r}; one of {', '.join(WRONG_ENCODINGS)}")
    return table[name]()


def encoding_check(left: np.ndarray, right: np.ndarray, disp_px: np.ndarray, *,
                   normalise: bool = False) -> dict[str, float]:
    """warp_mae of the GT ("gt") and of each wrong encoding, each over its own valid, in-bounds pixels.

    The GT is read right when "gt" has the lowest value (`gt_wins`).
    """
    out = {"gt": warp_mae(left, right, disp_px, normalise=normalise)}
    for name in WRONG_ENCODINGS:
        out[name] = warp_mae(left, right, wrongly_encoded(disp_px, name), normalise=normalise)
    return out


def gt_wins(maes: dict[str, float]) -> bool:
    """True when the GT's warp error is below every wrong encoding's (NaN entries ignored)."""
    others = [v for k, v in maes.items() if k != "gt" and np.isfinite(v)]
    return bool(np.isfinite(maes["gt"]) and all(maes["gt"] < v for v in others))
