"""Where do the networks lose sub-pixel precision to SGBM: at depth edges or inside smooth surfaces? Held-out
synthetic scenes only (README "The finished networks", the precision gap).

    .venv/bin/python tools/precision_by_region.py --data RUNS/synthval_235x304 [--models ivf,igev,sgbm]
        [--factors 1,4] [--band 4] [--threads 2]

Each valid ground-truth pixel is "edge" when a disparity step of more than 1 px lies within --band px of it
(|GT(x) - GT(x')| over its 4-neighbours, dilated by a (2 band + 1)² box), else "interior"; occluded pixels
(occlusion.png, where the scene has one) are counted apart; "all" is every valid pixel. Per model and k it prints
the median over scenes of
each region's median error and of its bad-1 (%) — the median over scenes, because SGBM fails grossly on a few
scenes and a mean would say only that — and each region's mean share of the pixels; then, with sgbm among the
models, in how many scenes each network's whole-image median error is lower than SGBM's, and the set's ground-truth
disparity distribution (percentiles over all valid pixels; the largest disparity as a share of the image width).
SGBM searches the full 192 px (`num_disparities=192`), as the networks do. The real scenes are never used.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from train_small_models import held_out_arguments, held_out_pairs

REGIONS = ("all", "interior", "edge", "occluded")


def regions(gt: np.ndarray, occluded: np.ndarray | None, band: int) -> dict[str, np.ndarray]:
    """Boolean H,W masks of the valid GT pixels per region."""
    import cv2

    from ivf.metrics import valid_mask

    valid = valid_mask(gt)
    g = np.where(valid, gt, 0).astype(np.float32)
    step = np.zeros(gt.shape, bool)
    # a step between two valid neighbours only (an unknown pixel is no edge)
    across = (np.abs(np.diff(g, axis=1)) > 1) & valid[:, 1:] & valid[:, :-1]
    down = (np.abs(np.diff(g, axis=0)) > 1) & valid[1:] & valid[:-1]
    step[:, 1:] |= across
    step[:, :-1] |= across
    step[1:] |= down
    step[:-1] |= down
    near = cv2.dilate(step.astype(np.uint8), np.ones((2 * band + 1, 2 * band + 1), np.uint8)) > 0
    occ = valid & (occluded if occluded is not None else np.zeros_like(valid))
    return {"interior": valid & ~near & ~occ, "edge": valid & near & ~occ, "occluded": occ}


def held_out_models(names: str) -> dict:
    """The shipped models of a comma-separated list by name, SGBM searching the full 192 px (as the networks do)."""
    import ivf.models

    return {n: ivf.models.load(n, settings=["num_disparities=192"] if n == "sgbm" else ()) for n in names.split(",")
            if n}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    held_out_arguments(ap)
    ap.add_argument("--models", default="ivf,igev,sgbm")
    ap.add_argument("--band", type=int, default=4, help="px from a disparity step that count as its edge")
    args = ap.parse_args()
    import torch

    from ivf.evaluation.evaluate import predict_disparity
    from ivf.io import read_occlusion

    torch.set_num_threads(args.threads)
    models = held_out_models(args.models)
    # (model, k) -> region -> lists of per-scene median, bad-1, share
    stats: dict[tuple[str, float], dict[str, list[tuple[float, float, float]]]] = {}
    medians: dict[tuple[str, float], dict[str, float]] = {}  # (model, k) -> scene -> whole-image median error
    gt_values, gt_reach = {}, {}  # scene -> its valid GT disparities; its largest one / image width
    for scene, k, right in held_out_pairs(ap, args):
        masks = regions(scene.disp, read_occlusion(scene.path), args.band)
        masks["all"] = masks["interior"] | masks["edge"] | masks["occluded"]
        n_valid = int(masks["all"].sum())
        gt_values[scene.name] = scene.disp[masks["all"]]
        gt_reach[scene.name] = float(gt_values[scene.name].max()) / scene.disp.shape[1] if n_valid else 0.0
        for name, model in models.items():
            disp, _, _ = predict_disparity(model, scene.left, right)
            err = np.abs(disp - scene.disp)
            cell = stats.setdefault((name, k), {r: [] for r in REGIONS})
            for r, m in masks.items():
                if m.sum() >= 100:  # a region of under 100 px says nothing about its median
                    cell[r].append((float(np.median(err[m])), float((err[m] > 1).mean()), m.sum() / n_valid))
            if n_valid:
                medians.setdefault((name, k), {})[scene.name] = float(np.median(err[masks["all"]]))
    print(f"{args.data.name}: median over scenes of each region's median error px / bad-1 % (share of pixels); "
          f"edge band {args.band} px; scenes with under 100 px in a region skip it")
    print("| model | k | " + " | ".join(REGIONS) + " |\n|---|---|" + "---|" * len(REGIONS))
    for (name, k), cell in stats.items():
        cells = []
        for r in REGIONS:
            rows = np.array(cell[r]) if cell[r] else None
            cells.append("–" if rows is None else f"{np.median(rows[:, 0]):.2f} / {100 * np.median(rows[:, 1]):.1f} "
                                                 f"({100 * rows[:, 2].mean():.0f} %, {len(rows)} scenes)")
        print(f"| {name} | {k:g} | " + " | ".join(cells) + " |", flush=True)
    for (name, k), by_scene in medians.items():
        ref = medians.get(("sgbm", k))
        if name != "sgbm" and ref:
            lower = sum(by_scene[sc] < ref[sc] for sc in ref if sc in by_scene)
            print(f"{name}, k = {k:g}: whole-image median error lower than SGBM's in {lower} of {len(ref)} scenes")
    gt = np.concatenate(list(gt_values.values()))
    p5, p50, p95 = np.percentile(gt, [5, 50, 95])
    print(f"ground-truth disparity over {len(gt_values)} scenes: 5 / 50 / 95th percentile {p5:.1f} / {p50:.1f} / "
          f"{p95:.1f} px, largest {gt.max():.1f} px; largest per scene as a share of its width: up to "
          f"{100 * max(gt_reach.values()):.0f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
