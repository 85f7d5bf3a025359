"""The real stereo pair with ground truth that an installed package ships: scikit-image's Middlebury 2014
"Motorcycle" (quarter size, 741×500), as a scene folder in the shared layout.

It is the one real scene with sub-pixel GT that this project can use without downloading anything, and it
is not among the evaluation scenes of ../shared/data/stereo (their six Middlebury 2014 scenes are others),
nor among the generator's textures (`ivf.data.textures` leaves it out). So it can show, next to the held-out
synthetic sets, whether a result found on synthetic scenes carries over to a real capture — one scene, so a
check, not a benchmark.

CLI: python -m ivf.data.realval DIR   (writes DIR/mb2014_motorcycle_q/; then `ivf eval --data DIR`)
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from ivf import io
from ivf.calibration import Calibration
from ivf.data.warp_check import encoding_check, gt_wins
from ivf.errors import UserError

SCENE_NAME = "mb2014_motorcycle_q"
FILES = ("motorcycle_left.png", "motorcycle_right.png", "motorcycle_disp.npz")

# scikit-image's docstring of `skimage.data.stereo_motorcycle` (Middlebury's calib.txt divided by 4).
CALIBRATION = Calibration(fx=994.978, fy=994.978, cx=311.193, cy=254.877, baseline=193.001,
                          baseline_unit="mm", doffs=31.086, width=741, height=500)


def _data_dir() -> Path:
    try:
        from skimage.data import data_dir
    except ImportError as exc:
        raise UserError("the Motorcycle pair ships with scikit-image: pip install scikit-image") from exc
    d = Path(data_dir)
    missing = [f for f in FILES if not (d / f).is_file()]
    if missing:
        raise UserError(f"this scikit-image install lacks {', '.join(missing)} in {d}; reinstall scikit-image "
                        f"(its wheel bundles them; nothing here downloads them)")
    return d


def motorcycle() -> io.Scene:
    """The pair as a Scene: left/right 500×741×3 uint8 RGB, disp float32 500×741 left-view px (x_right = x − d),
    NaN where Middlebury has no GT; calib from scikit-image's docstring (metric depth in mm)."""
    d = _data_dir()
    left = io.read_image(d / FILES[0], name="Motorcycle left image")
    right = io.read_image(d / FILES[1], name="Motorcycle right image")
    with np.load(d / FILES[2]) as z:
        disp = np.asarray(z["arr_0"], np.float32)  # H,W
    disp[~np.isfinite(disp)] = np.nan
    if disp.shape != left.shape[:2] or right.shape != left.shape:
        raise UserError(f"{d}: the Motorcycle files disagree in size ({left.shape}, {right.shape}, {disp.shape})")
    calib = CALIBRATION.fit_to(left.shape[1], left.shape[0])
    meta = {"cx_right": calib.cx + calib.doffs, "scale_applied": 0.25,
            "source_scale_note": "Middlebury 2014 full size (2964x1988) shrunk by 4 by scikit-image "
                                 "(downscale_local_mean); its docstring gives the calibration at this size."}
    return io.Scene(name=SCENE_NAME, left=left, right=right, disp=disp, calib=calib, meta=meta)


def _source_md(scene: io.Scene) -> str:
    import skimage

    grey = [cv2.cvtColor(v, cv2.COLOR_RGB2GRAY) for v in (scene.left, scene.right)]
    raw = encoding_check(*grey, scene.disp)
    norm = encoding_check(*grey, scene.disp, normalise=True)
    valid = np.isfinite(scene.disp)
    lo, med, hi = (float(v) for v in np.percentile(scene.disp[valid], [0, 50, 100]))
    fmt = ", ".join(f"{k} {v:.2f}" for k, v in raw.items() if k != "gt")
    fmt_n = ", ".join(f"{k} {v:.2f}" for k, v in norm.items() if k != "gt")
    h, w = scene.disp.shape
    return "\n".join([
        f"# {SCENE_NAME}",
        "",
        "- Dataset: Middlebury 2014 \"Motorcycle\" (real capture), default exposure, as scikit-image ships it "
        f"(`skimage.data.stereo_motorcycle`, scikit-image {skimage.__version__}: files {', '.join(FILES)}).",
        "- Citation: D. Scharstein, H. Hirschmueller, Y. Kitajima, G. Krathwohl, N. Nesic, X. Wang, and P. "
        "Westling. High-resolution stereo datasets with subpixel-accurate ground truth. GCPR 2014.",
        "- Licence / terms: Middlebury stereo datasets (vision.middlebury.edu/stereo/data): no formal open "
        "licence; the maintainers ask users to cite the paper. Redistributed inside scikit-image's wheel. "
        "Research use with attribution.",
        "- Not one of the evaluation scenes of shared/data/stereo, and not a texture of the scene generator.",
        f"- Stored: left.png/right.png {w}x{h} RGB; disp.npy float32 {h}x{w}, left-view px (x_right = x_left − d), "
        "NaN = unknown.",
        f"- Disparity range: {lo:.2f} .. {hi:.2f} px (median {med:.2f}); valid {100 * valid.mean():.1f} % of pixels.",
        f"- Photometric check (ivf.data.warp_check, grey 0-255): MAE {raw['gt']:.2f}; wrong encodings {fmt} -> "
        f"GT beats all: {gt_wins(raw)}. Exposure-normalised: MAE {norm['gt']:.2f}; {fmt_n} -> GT beats all: "
        f"{gt_wins(norm)}.",
        "",
    ])


def write(root: str | os.PathLike) -> Path:
    """Write the pair as `<root>/mb2014_motorcycle_q/` (left.png, right.png, disp.npy, calib.json, SOURCE.md).

    Raises UserError when the GT fails its photometric check (a changed file in scikit-image)."""
    scene = motorcycle()
    text = _source_md(scene)
    if "GT beats all: False" in text:
        raise UserError(f"the Motorcycle GT fails its photometric check; not written:\n{text}")
    out = io.save_scene(Path(root) / SCENE_NAME, scene)
    (out / "SOURCE.md").write_text(text, encoding="utf-8")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ivf.data.realval", description=__doc__.split("\n\n")[0])
    ap.add_argument("root", help="folder to write the scene folder into (e.g. RUNS/realval)")
    args = ap.parse_args(argv)
    try:
        out = write(args.root)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    meta = json.loads((out / "calib.json").read_text())
    print(f"wrote {out} ({meta['resolution'][0]}x{meta['resolution'][1]}); evaluate with: "
          f"ivf eval --data {Path(args.root)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
