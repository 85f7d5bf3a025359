"""Where a network's error is born: the concatenation volume's initial disparity against the refined one.

    .venv/bin/python tools/init_gap.py --data RUNS/synthreal_235x304 [--models ivf,igev]
        [--checkpoint ivf=assets/checkpoints/milestones/ivf_small.pt ...] [--factors 1] [--top 5] [--json OUT]

For every held-out synthetic scene (right view grey, degraded by each k) and every model with a concatenation
volume (IGEV's GEV init; IVF's GRU2 branch), the EPE of the initial disparity D^0 — the soft-argmin of the
volume before any GRU iteration, nearest-upsampled to full resolution — and of the final disparity after the
model's own iterations. With two models, it splits the gap in mean final EPE between them into the part already
present in D^0 and the part the refinement adds, and names the scenes that carry most of the gap (issue 14: is
IVF behind IGEV because of its volume or its refinement?). Held-out synthetic scenes only.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from train_small_models import held_out_arguments, held_out_pairs


def init_disparity(pred, shape: tuple[int, int]) -> np.ndarray:
    """D^0 (H,W full-res px) of a traced Prediction: soft-argmin of its concatenation volume, nearest-upsampled
    and cut out of the volume's padded grid."""
    import torch.nn.functional as F

    from ivf.nn.upsampling import soft_argmin

    if not pred.volumes or "cat" not in pred.volumes:
        raise ValueError("the model has no concatenation volume (choose ivf or igev)")
    s = pred.volume_scale
    d0 = soft_argmin(pred.volumes["cat"]) * s  # B,1,h,w full-res px (levels are s px apart)
    d0 = F.interpolate(d0, scale_factor=s, mode="nearest")[0, 0]  # padded H',W'
    x0, y0 = pred.volume_origin
    return d0[y0:y0 + shape[0], x0:x0 + shape[1]].numpy()


def gap_split(rows: list[dict], a: str, b: str, top: int) -> dict:
    """Mean init / final EPE of models a and b over `rows` ({"scene", "k", model: {"init", "final"}}), the final
    gap a − b, the part of it already in D^0, and the `top` scenes with the largest final gap with their share."""
    init = {m: float(np.mean([r[m]["init"] for r in rows])) for m in (a, b)}
    final = {m: float(np.mean([r[m]["final"] for r in rows])) for m in (a, b)}
    per = sorted(((r[a]["final"] - r[b]["final"], r["scene"], r["k"]) for r in rows), reverse=True)
    total = sum(g for g, _, _ in per)
    worst = per[:top]
    return {"init": init, "final": final, "gap_final": final[a] - final[b], "gap_init": init[a] - init[b],
            "worst": [{"scene": s, "k": k, "gap": g} for g, s, k in worst],
            "worst_share": 100.0 * sum(g for g, _, _ in worst) / total if total > 0 else float("nan"),
            "a_better": sum(g < 0 for g, _, _ in per), "pairs": len(per)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    held_out_arguments(ap)
    ap.set_defaults(factors="1")
    ap.add_argument("--models", default="ivf,igev", help="one or two of ivf, igev (the gap is first − second)")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                    help="weights of a model (default: the shipped ones)")
    ap.add_argument("--top", type=int, default=5, help="scenes named as carrying the gap")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    names = [m for m in args.models.split(",") if m]
    if not 1 <= len(names) <= 2 or any(m not in ("ivf", "igev") for m in names):
        ap.error("--models: one or two of ivf, igev (the models with a concatenation volume)")
    ckpts = dict(c.split("=", 1) for c in args.checkpoint if "=" in c)
    if len(ckpts) != len(args.checkpoint) or set(ckpts) - set(names):
        ap.error("--checkpoint takes NAME=PATH for a model named in --models")
    import torch

    import ivf.models
    from ivf.evaluation.evaluate import model_iters
    from ivf.images import image_tensor
    from ivf.metrics import epe

    torch.set_num_threads(args.threads)
    models = {m: ivf.models.load(m, checkpoint=ckpts.get(m), quiet=True).eval() for m in names}
    rows = []
    for scene, k, right in held_out_pairs(ap, args):
        row = {"scene": scene.name, "k": k}
        for m, model in models.items():
            with torch.inference_mode():
                pred = model(image_tensor(scene.left, "cpu"), image_tensor(right, "cpu"),
                             iters=model_iters(model, None), trace=True)
            d0 = init_disparity(pred, scene.disp.shape)
            row[m] = {"init": epe(d0, scene.disp), "final": epe(pred.disparity[0, 0].numpy(), scene.disp)}
        rows.append(row)
        print(f"{scene.name} k={k:g}: " + "  ".join(f"{m} init {row[m]['init']:.2f} final {row[m]['final']:.2f}"
                                                    for m in names), flush=True)
    for m in names:
        print(f"mean EPE {m} ({models[m].weights_source}): init {np.mean([r[m]['init'] for r in rows]):.2f} px, "
              f"final {np.mean([r[m]['final'] for r in rows]):.2f} px over {len(rows)} pairs")
    out = {"models": {m: str(models[m].weights_source) for m in names}, "data": args.data.name,
           "factors": args.factors, "rows": rows}
    if len(names) == 2:
        a, b = names
        split = gap_split(rows, a, b, args.top)
        print(f"{a} - {b}: final {split['gap_final']:+.2f} px, of which in D^0 {split['gap_init']:+.2f} px; "
              f"{a} better in {split['a_better']} of {split['pairs']} pairs; the {args.top} largest gaps "
              f"({', '.join(w['scene'] for w in split['worst'])}) carry {split['worst_share']:.0f} % of the summed gap")
        out["split"] = split
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
