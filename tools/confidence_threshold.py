"""The viser tab's default minimum confidence, chosen on held-out synthetic scenes only (issue 16).

    .venv/bin/python tools/confidence_threshold.py --data RUNS/synthval_235x304 [--model ivf] [--factors 1,4]

For each threshold t it reports, over all scenes and factors (right view grey), the share of "good" pixels
(|d - gt| <= 1 px) a cloud filtered at t keeps and the share of "bad" ones (|d - gt| > 3 px: the flying points
of a back-projected disparity and other gross errors) it drops. Rule, fixed before running: the default is
the largest t that keeps at least 90 % of the good pixels.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from train_small_models import held_out_arguments, held_out_pairs

THRESHOLDS = tuple(round(0.05 * i, 2) for i in range(1, 20))
KEEP_GOOD = 0.90


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    held_out_arguments(ap)
    ap.add_argument("--model", default="ivf")
    args = ap.parse_args()
    import torch

    import ivf.models
    from ivf.evaluation.evaluate import predict_disparity

    torch.set_num_threads(args.threads)
    model = ivf.models.load(args.model)
    conf_all, err_all = [], []
    for scene, _, right in held_out_pairs(ap, args):
        disp, _, conf = predict_disparity(model, scene.left, right)
        valid = np.isfinite(scene.disp) & (scene.disp > 0)
        conf_all.append(conf[valid])
        err_all.append(np.abs(disp - scene.disp)[valid])
    conf, err = np.concatenate(conf_all), np.concatenate(err_all)
    good, bad = err <= 1.0, err > 3.0
    print(f"{args.model} on {args.data.name}: {len(err):,} px, good (<= 1 px) {good.mean():.1%}, bad (> 3 px) "
          f"{bad.mean():.1%}")
    print("| min confidence | good kept | bad dropped | all kept |\n|---|---|---|---|")
    chosen = None
    for t in THRESHOLDS:
        keep = conf >= t
        kept_good = keep[good].mean()
        print(f"| {t:.2f} | {kept_good:.1%} | {1 - keep[bad].mean():.1%} | {keep.mean():.1%} |")
        if kept_good >= KEEP_GOOD:
            chosen = t
    print(f"rule (keep >= {KEEP_GOOD:.0%} of the good pixels): default min confidence = {chosen}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
