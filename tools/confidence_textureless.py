"""Is a network's confidence lower inside a textureless square than on textured background? (README "Confidence")

    .venv/bin/python tools/confidence_textureless.py [--models ivf,igev,mc] [--checkpoint NAME=PATH ...]

Run from the repository root. Builds the textured pair of tests/test_confidence.py (tests.conftest.make_pair:
background 8 px, a 16 px foreground block) and pastes a flat grey square into both views — the test's own square
(96x160 pair, 30x40 at rows 10-40, columns 100-140, in place) and five variants: 96x160 and 192x320 pairs, 30x40
to 96x160 squares near the top right, pasted in place (shift 0) or shifted 8 px in the right view. For each
model it prints the mean confidence inside the square and on the textured pixels (the left 24 columns, the
square and pixels without ground truth excluded), as the test compares them. Synthetic pairs only.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]  # tests.conftest.make_pair is the test's pair builder

# (height, width, square height, square width, shift of the square in the right view); None: the test's square
VARIANTS = [None, (96, 160, 30, 40, 0), (96, 160, 30, 40, 8), (192, 320, 64, 96, 0), (192, 320, 64, 96, 8),
            (192, 320, 96, 160, 8)]


def pair(variant):
    """left, right (H,W,3 uint8), disparity (H,W, NaN unknown), the square's slices."""
    sys.path.insert(0, str(REPO))
    from tests.conftest import make_pair

    h, w, fh, fw, shift = variant or (96, 160, 30, 40, 0)
    left, right, disp = make_pair(h=h, w=w, disp=8, fg_disp=16, seed=3)
    left, right = left.copy(), right.copy()
    y0, x0 = (10, 100) if variant is None else (h // 10, w - fw - w // 16)
    flat = (slice(y0, y0 + fh), slice(x0, x0 + fw))
    left[flat] = 128
    right[y0:y0 + fh, x0 - shift:x0 + fw - shift] = 128
    return left, right, disp, flat


def flat_and_textured(conf: np.ndarray, disp: np.ndarray, flat) -> tuple[float, float]:
    textured = np.ones_like(conf, bool)
    textured[flat] = False
    textured[:, :24] = False  # the left border, whose matches leave the right image
    textured[np.isnan(disp)] = False
    return float(conf[flat].mean()), float(conf[textured].mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="ivf,igev,mc")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                    help="weights for NAME instead of the shipped ones (repeatable)")
    args = ap.parse_args()
    import torch

    import ivf.models

    ckpts = dict(c.split("=", 1) for c in args.checkpoint)
    models = {n: ivf.models.load(n, ckpts.get(n), quiet=True) for n in args.models.split(",")}
    print("| pair | square | shift | " + " | ".join(f"{n} flat / textured" for n in models) + " |")
    print("|---|---|---|" + "---|" * len(models))
    for variant in VARIANTS:
        left, right, disp, flat = pair(variant)
        to_t = [torch.from_numpy(v.astype(np.float32)).permute(2, 0, 1)[None] for v in (left, right)]
        cells = []
        for model in models.values():
            with torch.no_grad():
                conf = model(*to_t).confidence[0, 0].numpy()
            cells.append("{:.3f} / {:.3f}".format(*flat_and_textured(conf, disp, flat)))
        h, w, fh, fw, shift = variant or (96, 160, 30, 40, 0)
        label = "the test's" if variant is None else f"{fh}x{fw}"
        print(f"| {h}x{w} | {label} | {shift} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
