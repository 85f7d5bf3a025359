"""Where a network's errors lie along the true disparity: a gain error, or gross failures on some surfaces?

    .venv/bin/python tools/error_by_disparity.py --data RUNS/synthval_235x304 [--model igev] [--checkpoint P]
        [--factors 1] [--bin 24] [--limit N] [--json OUT]

Pools every valid pixel of the held-out synthetic scenes (right view grey, degraded by each k) and reports, per
bin of ground-truth disparity, the share of pixels, the median and mean signed error (d − gt, px) and the share of
gross errors (> 3 px), and — where a scene has the generator's occlusion.png — the share of pixels whose match
lies outside the right view (x < d) and the gross-error share of the visible ones; then the disparity slope
(ivf.metrics) of all pixels against that of the pixels within 3 px. A slope below 1 over all pixels with a slope
of 1 within 3 px means the range is not squeezed uniformly: some surfaces fail grossly, and their failures fall
towards the middle of the range (issue 14). Held-out synthetic scenes only: the real ones are for evaluation.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from train_small_models import held_out_arguments, held_out_pairs

GROSS_PX = 3.0


def disparity_bins(disp: np.ndarray, gt: np.ndarray, width: float, out_of_view: np.ndarray | None = None,
                   occluded: np.ndarray | None = None) -> list[dict]:
    """Per GT bin [lo, lo + width): pixels, share %, median / mean signed error (px), gross-error share %; with the
    masks also the out-of-view share % and the gross-error share % of the visible (not occluded) pixels.

    disp, gt, out_of_view, occluded: 1-D arrays over the valid pixels (full-resolution px; bool masks)."""
    err = disp - gt
    rows = []
    for lo in np.arange(0.0, float(gt.max()) + width, width) if gt.size else ():
        inside = (gt >= lo) & (gt < lo + width)
        n = int(inside.sum())
        if n == 0:
            continue
        e = err[inside]
        row = {"gt_from": float(lo), "gt_to": float(lo + width), "pixels": n, "share": 100.0 * n / gt.size,
               "median_error": float(np.median(e)), "mean_error": float(e.mean()),
               "gross": 100.0 * float((np.abs(e) > GROSS_PX).mean())}
        if out_of_view is not None and occluded is not None:
            seen = ~occluded[inside]
            row["out_of_view"] = 100.0 * float(out_of_view[inside].mean())
            row["gross_visible"] = 100.0 * float((np.abs(e[seen]) > GROSS_PX).mean()) if seen.any() else None
        rows.append(row)
    return rows


def scene_masks(scene, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(out of the right view: x − gt < 0, occluded: the generator's occlusion.png) at the valid pixels, or None
    when the scene has no occlusion.png."""
    from ivf.io import read_occlusion

    occluded = read_occlusion(scene.path)  # H,W
    if occluded is None:
        return None
    x = np.broadcast_to(np.arange(scene.disp.shape[1], dtype=np.float32), scene.disp.shape)  # H,W
    return (x - scene.disp < 0)[valid], occluded[valid]


def slopes(disp: np.ndarray, gt: np.ndarray) -> dict:
    """The disparity slope of all pixels and of those within GROSS_PX, and the share of the latter (%)."""
    from ivf.metrics import disparity_slope

    close = np.abs(disp - gt) <= GROSS_PX
    return {"slope_all": disparity_slope(disp, gt), "slope_within_3px": disparity_slope(disp[close], gt[close]),
            "within_3px": 100.0 * float(close.mean()) if close.size else float("nan")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    held_out_arguments(ap)
    ap.set_defaults(factors="1")
    ap.add_argument("--model", default="igev")
    ap.add_argument("--checkpoint", type=Path, default=None, help="weights (default: the shipped ones)")
    ap.add_argument("--bin", type=float, default=24.0, help="bin width in px of ground-truth disparity")
    ap.add_argument("--limit", type=int, default=None, help="only the first N scenes")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if args.bin <= 0:
        ap.error("--bin must be > 0")
    import torch

    import ivf.models
    from ivf.evaluation.evaluate import predict_disparity
    from ivf.metrics import valid_mask

    torch.set_num_threads(args.threads)
    model = ivf.models.load(args.model, checkpoint=args.checkpoint)
    disp_all, gt_all, oov_all, occ_all, seen = [], [], [], [], set()
    for scene, _, right in held_out_pairs(ap, args):
        if args.limit is not None and scene.name not in seen and len(seen) == args.limit:
            break
        seen.add(scene.name)
        disp, _, _ = predict_disparity(model, scene.left, right)
        valid = valid_mask(scene.disp)
        disp_all.append(np.nan_to_num(disp[valid], nan=0.0))  # as ivf.metrics: a non-finite estimate counts as 0
        gt_all.append(scene.disp[valid])
        masks = scene_masks(scene, valid)
        if masks is not None:
            oov_all.append(masks[0])
            occ_all.append(masks[1])
    disp, gt = np.concatenate(disp_all), np.concatenate(gt_all)
    full = len(oov_all) == len(gt_all)  # every scene has its occlusion mask
    oov, occ = (np.concatenate(oov_all), np.concatenate(occ_all)) if full else (None, None)
    rows, summary = disparity_bins(disp, gt, args.bin, oov, occ), slopes(disp, gt)
    label = f"{args.model} ({args.checkpoint or 'shipped weights'})"
    print(f"{label}: {len(seen)} scenes × k = {args.factors}, {gt.size} valid pixels")
    extra = f" {'out of view %':>14} {'> 3 px visible %':>17}" if full else ""
    print(f"{'gt px':>11} {'share %':>8} {'median d-gt':>12} {'mean d-gt':>10} {'> 3 px %':>9}{extra}")
    for r in rows:
        cells = "" if not full else f" {r['out_of_view']:14.1f} " + (
            f"{r['gross_visible']:17.1f}" if r["gross_visible"] is not None else f"{'-':>17}")
        print(f"{r['gt_from']:5.0f}-{r['gt_to']:<5.0f} {r['share']:8.1f} {r['median_error']:+12.2f} "
              f"{r['mean_error']:+10.2f} {r['gross']:9.1f}{cells}")
    print(f"slope of all pixels {summary['slope_all']:.3f}; of the {summary['within_3px']:.0f} % within 3 px "
          f"{summary['slope_within_3px']:.3f}")
    if args.json:
        args.json.write_text(json.dumps({"model": args.model, "checkpoint": str(args.checkpoint or "shipped"),
                                         "data": args.data.name, "factors": args.factors, "bins": rows,
                                         **summary}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
