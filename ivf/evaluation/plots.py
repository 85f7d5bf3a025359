"""PNG plots for eval / analyze / sweep: matplotlib when it is installed, else drawn with OpenCV.

Images returned by this module are BGR uint8 (OpenCV's order), ready for `cv2.imwrite`.
"""
from __future__ import annotations

import importlib.util
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

Panel = tuple[str, Mapping[str, Sequence[float | None]]]  # (y label, {series label: y per x})

# Tableau-like colours, RGB 0..1 (matplotlib) and BGR 0..255 (OpenCV) from one list.
_COLORS_RGB = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
               (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]


def have_matplotlib() -> bool:
    """True when matplotlib can be imported (it is an optional dependency)."""
    return importlib.util.find_spec("matplotlib") is not None


def line_plot(path: str | Path, x: Sequence[float], panels: Sequence[Panel], *, xlabel: str,
              title: str | None = None, hline: float | None = None, backend: str = "auto") -> Path:
    """Write side-by-side line panels (one line per series, a marker per x) to a PNG.

    Missing values (None) break a line. `hline` draws a dashed reference (e.g. 50 %). backend: "auto",
    "matplotlib" or "opencv".
    """
    if backend not in ("auto", "matplotlib", "opencv"):
        raise ValueError(f"unknown backend {backend!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if backend == "matplotlib" or (backend == "auto" and have_matplotlib()):
        _line_plot_matplotlib(path, x, panels, xlabel, title, hline)
    else:
        canvas = np.hstack([_line_panel_cv2(x, ylabel, series, xlabel, title, hline) for ylabel, series in panels])
        if not cv2.imwrite(str(path), canvas):
            raise OSError(f"could not write {path}")
    return path


def _line_plot_matplotlib(path: Path, x, panels, xlabel, title, hline) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), squeeze=False)
    for ax, (ylabel, series) in zip(axes[0], panels):
        for i, (label, ys) in enumerate(series.items()):
            values = [np.nan if y is None else y for y in ys]
            ax.plot(x, values, marker="o", ms=4, label=label, color=_COLORS_RGB[i % len(_COLORS_RGB)])
        if hline is not None:
            ax.axhline(hline, color="grey", ls="--", lw=1)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_xticks(list(x))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _line_panel_cv2(x, ylabel, series, xlabel, title, hline, size=(640, 480)) -> np.ndarray:
    """One panel drawn with OpenCV: axes, ticks, lines, legend."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 40, 60
    values = [y for ys in series.values() for y in ys if y is not None] + ([hline] if hline is not None else [])
    y_lo, y_hi = (min(values), max(values)) if values else (0.0, 1.0)
    y_lo = min(y_lo, 0.0)
    y_hi = y_hi + 0.05 * (y_hi - y_lo) if y_hi > y_lo else y_lo + 1.0
    x_lo, x_hi = (min(x), max(x)) if len(x) > 1 else (x[0] - 1, x[0] + 1)

    def to_px(xv: float, yv: float) -> tuple[int, int]:
        u = left + (xv - x_lo) / (x_hi - x_lo) * (w - left - right)
        v = h - bottom - (yv - y_lo) / (y_hi - y_lo) * (h - top - bottom)
        return int(round(u)), int(round(v))

    font, black, grid = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (225, 225, 225)
    for i in range(6):  # y grid and ticks
        yv = y_lo + i * (y_hi - y_lo) / 5
        u, v = to_px(x_lo, yv)
        cv2.line(img, (left, v), (w - right, v), grid, 1)
        cv2.putText(img, f"{yv:.3g}", (5, v + 4), font, 0.4, black, 1, cv2.LINE_AA)
    for xv in x:  # x ticks
        u, v = to_px(xv, y_lo)
        cv2.line(img, (u, v), (u, v + 5), black, 1)
        text = f"{xv:g}"  # centred under its tick, kept inside the panel
        tw = cv2.getTextSize(text, font, 0.4, 1)[0][0]
        cv2.putText(img, text, (min(u - tw // 2, w - tw - 2), v + 20), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), black, 1)
    if hline is not None:
        _, v = to_px(x_lo, hline)
        for u in range(left, w - right, 12):
            cv2.line(img, (u, v), (min(u + 6, w - right), v), (128, 128, 128), 1)
    colors = [tuple(int(255 * c) for c in reversed(_COLORS_RGB[i % len(_COLORS_RGB)])) for i in range(len(series))]
    drawn = []  # every point and segment drawn, in pixels, for the legend to avoid
    for color, ys in zip(colors, series.values()):
        points = [to_px(xv, yv) if yv is not None else None for xv, yv in zip(x, ys)]
        for a, b in zip(points, points[1:]):
            if a is not None and b is not None:
                cv2.line(img, a, b, color, 2, cv2.LINE_AA)
                drawn += [(a[0] + t * (b[0] - a[0]) / 8, a[1] + t * (b[1] - a[1]) / 8) for t in range(9)]
        for p in points:
            if p is not None:
                cv2.circle(img, p, 4, color, -1, cv2.LINE_AA)
                drawn.append(p)
    if series:
        lw = 52 + max(cv2.getTextSize(str(label), font, 0.45, 1)[0][0] for label in series)
        lh = 18 * len(series) + 8  # one 18-px row per series
        lx, ly = legend_corner((left, top, w - right, h - bottom), (lw, lh), drawn)
        cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh), (255, 255, 255), -1)
        cv2.rectangle(img, (lx, ly), (lx + lw, ly + lh), grid, 1)
        for i, (color, label) in enumerate(zip(colors, series)):
            cv2.line(img, (lx + 10, ly + 13 + 18 * i), (lx + 35, ly + 13 + 18 * i), color, 2)
            cv2.putText(img, str(label), (lx + 42, ly + 17 + 18 * i), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (w // 2 - 4 * len(xlabel), h - 15), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (5, 25), font, 0.5, black, 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (left + 150, 25), font, 0.5, black, 1, cv2.LINE_AA)
    return img


def legend_corner(area: tuple[int, int, int, int], size: tuple[int, int],
                  points: Sequence[tuple[float, float]], margin: int = 6) -> tuple[int, int]:
    """Top-left pixel of a legend box of `size` (w, h) in the corner of `area` (x0, y0, x1, y1) that covers the
    fewest of `points`; ties go to top-left, top-right, bottom-left, bottom-right in that order."""
    (x0, y0, x1, y1), (bw, bh) = area, size
    corners = [(x0 + margin, y0 + margin), (x1 - margin - bw, y0 + margin),
               (x0 + margin, y1 - margin - bh), (x1 - margin - bw, y1 - margin - bh)]

    def covered(corner: tuple[int, int]) -> int:
        cx, cy = corner
        return sum(cx - 4 <= px <= cx + bw + 4 and cy - 4 <= py <= cy + bh + 4 for px, py in points)

    return min(corners, key=covered)  # min keeps the first of equal counts


def colorize(values: np.ndarray, vmax: float | None = None, *, log: bool = True,
             valid: np.ndarray | None = None) -> np.ndarray:
    """h,w non-negative values -> h,w,3 BGR uint8 (inferno colour map; log1p scale by default).

    vmax: the value shown brightest (default the 99th percentile of the valid values); invalid pixels are grey.
    """
    values = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=0.0, posinf=0.0)
    valid = np.ones(values.shape, bool) if valid is None else np.asarray(valid, bool)
    if vmax is None:
        vmax = float(np.percentile(values[valid], 99)) if valid.any() else 1.0
    scale = (np.log1p if log else (lambda a: a))
    norm = np.clip(scale(np.clip(values, 0, None)) / max(scale(np.float64(vmax)), 1e-12), 0, 1)
    image = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)  # h,w,3
    image[~valid] = 128
    return image


def dd_panel(dd_asym: np.ndarray, dd_degraded: np.ndarray, valid: np.ndarray, *, title: str = "",
             min_width: int = 320) -> np.ndarray:
    """Three maps side by side, upscaled (nearest) to at least `min_width` each: DD of (b), DD of (c) on one
    colour scale, and where (c) < (b) (green) or not (red); invalid pixels grey. Returns BGR uint8."""
    valid = np.asarray(valid, bool)
    both = np.concatenate([dd_asym[valid], dd_degraded[valid]]) if valid.any() else np.zeros(1)
    vmax = max(float(np.percentile(both, 99)), 1e-6)
    better = np.where((dd_degraded < dd_asym)[..., None], (60, 180, 60), (60, 60, 200)).astype(np.uint8)
    better[~valid] = 128
    tiles = [colorize(dd_asym, vmax, valid=valid), colorize(dd_degraded, vmax, valid=valid), better]
    labels = ["DD (b) asymmetric", "DD (c) degraded-symmetric", "(c) < (b): green"]
    scale = max(1, int(np.ceil(min_width / dd_asym.shape[1])))
    out = []
    for tile, label in zip(tiles, labels):
        tile = cv2.resize(tile, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        bar = np.full((22, tile.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(np.vstack([bar, tile]))
    panel = np.hstack(out)
    head = np.full((22, panel.shape[1], 3), 255, np.uint8)
    cv2.putText(head, f"{title}  (colour scale 0..{vmax:.3g} nats, log)", (4, 16), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([head, panel])
