"""What the networks' error inside smooth surfaces is made of: bias, range compression, surface-scale drift,
pixel noise, or locking to the disparity grid. Held-out synthetic scenes only (issue 14, the precision gap).

    .venv/bin/python tools/interior_error.py --data RUNS/synthval_235x304 [--models ivf,igev,sgbm]
        [--factors 1] [--band 4] [--window 17] [--threads 2] [--checkpoint LABEL=MODEL:PATH ...]
        [--per-iteration]

Interior pixels are those of tools/precision_by_region.py (valid, not occluded, over --band px from a
disparity step). Per scene, on its interior pixels, with e = prediction - GT (signed, px):
  bias    median of e;
  slope   least-squares slope of the prediction against GT (1 = no compression of the disparity range);
  drift   median |s|, s = e averaged over a --window box of interior pixels (an error shared by a surface);
  noise   median |e - s| (what changes pixel to pixel);
each printed as the median over scenes (a few gross SGBM failures would rule a mean). Then, over all scenes'
interior pixels pooled, locking to a grid of q px: the histogram of frac(prediction / q) in 8 bins against that
of frac(GT / q) — their ratio per bin (1 everywhere: no locking; above 1 at the ends: predictions drawn to
multiples of q) and the total-variation distance of the two histograms. q = 8 is the small networks' 1/8
disparity grid, q = 1 SGBM's integer search with its sub-pixel fit. --models run the shipped weights; each
--checkpoint adds a network MODEL (e.g. ivf) with the weights at PATH under LABEL (e.g. a recipe ablation's
run). --per-iteration also prints, for each network, the interior drift and noise of its GRU2 / IGEV disparity
(disp_cat) after each refinement iteration: where the surface-scale error is made and whether refinement
removes it. The real scenes are never used.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from precision_by_region import held_out_models, regions
from train_small_models import held_out_arguments, held_out_pairs

BINS = 8
STATS = ("bias", "slope", "drift", "noise")
GRIDS = (8, 1)


def frac_histogram(d: np.ndarray, q: float) -> np.ndarray:
    """Share of the values d falling in each of BINS bins of frac(d / q): BINS floats summing to 1."""
    bins = np.minimum((np.mod(d / q, 1.0) * BINS).astype(int), BINS - 1)
    count = np.bincount(bins, minlength=BINS).astype(float)
    return count / max(count.sum(), 1)


def surface_mean(e: np.ndarray, mask: np.ndarray, window: int) -> np.ndarray:
    """e averaged over the window x window box of `mask` pixels around each pixel (H,W; 0 outside mask): the box
    mean of e on the mask over the box mean of the mask (ivf.nn.confidence.box_mean; their border counts cancel)."""
    import torch

    from ivf.nn.confidence import box_mean

    both = torch.from_numpy(np.stack([np.where(mask, e, 0), mask]).astype(np.float32))[None]  # 1,2,H,W
    num, den = box_mean(both, window)[0].numpy()
    return np.where(mask, num / np.maximum(den, 1e-6), 0)


def scene_stats(disp: np.ndarray, gt: np.ndarray, mask: np.ndarray, window: int) -> dict[str, float]:
    """The STATS of one scene's interior pixels (`mask`)."""
    e_map = disp - gt
    e, g, p = e_map[mask], gt[mask], disp[mask]
    s = surface_mean(e_map, mask, window)[mask]
    return {"bias": float(np.median(e)), "slope": float(np.polyfit(g, p, 1)[0]) if np.ptp(g) > 1 else float("nan"),
            "drift": float(np.median(np.abs(s))), "noise": float(np.median(np.abs(e - s)))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    held_out_arguments(ap)
    ap.set_defaults(factors="1")
    ap.add_argument("--models", default="ivf,igev,sgbm")
    ap.add_argument("--band", type=int, default=4, help="px from a disparity step that count as its edge")
    ap.add_argument("--window", type=int, default=17, help="box (px) over which an error counts as a surface's")
    ap.add_argument("--per-iteration", action="store_true", help="drift and noise after each iteration too")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="LABEL=MODEL:PATH",
                    help="also a network MODEL with the weights at PATH, labelled LABEL (repeatable)")
    args = ap.parse_args()
    if args.window < 3 or args.window % 2 == 0:
        ap.error(f"--window {args.window}: an odd size of at least 3 px")
    import torch

    import ivf.models
    from ivf.evaluation.evaluate import predict_disparity
    from ivf.io import read_occlusion

    torch.set_num_threads(args.threads)
    models = held_out_models(args.models)
    for item in args.checkpoint:
        label, _, spec = item.partition("=")
        model, _, path = spec.partition(":")
        if not (label and model and path):
            ap.error(f"--checkpoint {item!r}: give LABEL=MODEL:PATH, e.g. gru2_corr=ivf:RUN/model_step001250.pt")
        models[label] = ivf.models.load(model, checkpoint=path)
    rows: dict[tuple[str, float], list[dict]] = {}
    pooled: dict[tuple[str, float], list[np.ndarray]] = {}
    by_iter: dict[tuple[str, float], list[list[dict]]] = {}  # per scene: each iteration's drift and noise
    for scene, k, right in held_out_pairs(ap, args):
        mask = regions(scene.disp, read_occlusion(scene.path), args.band)["interior"]
        if mask.sum() < 100:  # too few interior pixels to say anything
            continue
        for name, model in models.items():
            records = []
            hook = records.append if args.per_iteration and isinstance(model, torch.nn.Module) else None
            disp, _, _ = predict_disparity(model, scene.left, right, on_iteration=hook)
            records = [r for r in records if not r.is_refiner]  # the GRU iterations only
            if records and records[0].disp_cat is not None:
                by_iter.setdefault((name, k), []).append(
                    [scene_stats(r.disp_cat[0, 0].numpy(), scene.disp, mask, args.window) for r in records])
            rows.setdefault((name, k), []).append(scene_stats(disp, scene.disp, mask, args.window))
            pooled.setdefault((name, k), []).append(np.stack([disp[mask], scene.disp[mask]]))
    print(f"{args.data.name}: interior pixels (band {args.band} px), median over scenes; e = prediction - GT px; "
          f"drift/noise split over a {args.window} px box")
    print("| model | k | scenes | " + " | ".join(STATS) + " |\n|---|---|---|" + "---|" * len(STATS))
    for (name, k), sts in rows.items():
        vals = [f"{np.nanmedian([s[c] for s in sts]):+.3f}" if c == "bias" else
                f"{np.nanmedian([s[c] for s in sts]):.3f}" for c in STATS]
        print(f"| {name} | {k:g} | {len(sts)} | " + " | ".join(vals) + " |")
    for (name, k), scenes in by_iter.items():
        for stat in ("drift", "noise"):
            per = np.nanmedian([[it[stat] for it in sc] for sc in scenes], axis=0)
            print(f"{name}, k = {k:g}, {stat} after iteration 1..{len(per)}: " + " ".join(f"{v:.3f}" for v in per))
    for q in GRIDS:
        print(f"\nlocking to a {q} px grid, interior pixels pooled: histogram of frac(prediction / {q}) over that of "
              f"frac(GT / {q}), {BINS} bins; TV = total-variation distance")
        for (name, k), pix in pooled.items():
            pred, gt = np.concatenate(pix, axis=1)
            h_pred, h_gt = frac_histogram(pred, q), frac_histogram(gt, q)
            ratio = " ".join(f"{v:.2f}" for v in h_pred / np.maximum(h_gt, 1e-12))
            print(f"{name}, k = {k:g}: {ratio}   TV {0.5 * np.abs(h_pred - h_gt).sum():.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
