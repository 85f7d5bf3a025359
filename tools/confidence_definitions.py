"""Which confidence definition orders a network's errors best? AUSE on held-out synthetic scenes (issue 16).

    .venv/bin/python tools/confidence_definitions.py --data RUNS/synthval_235x304 [--models ivf,igev,mc]

Every candidate is computed from the same traced forward pass (the final disparity and the volumes of
`Prediction.volumes`, log-probabilities at 1/s): the mass of the correlation volume (C_cor; IGEV: its
all-pairs correlation) or of the concatenation volume (C_cat; IGEV's geometry-encoding classifier) within
r = 1 or 2 levels of the estimate, the volume's top-1 probability, and the product of both volumes' masses.
Mean AUSE (px) over scenes at k = 1 and 4, right view grey; lower is better. The real scenes are never used.

Texture support (2026-12-24, for the textureless-square defect of the 30,000-step weights, README "Confidence"):
the shipped definition times `ivf.nn.confidence.texture` of the left view for each (window, sigma) in TEXTURE.
Round 1's rule, fixed before its run: adopt the candidate with the lowest mean AUSE over ivf, igev and mc on both
held-out sets (plain RUNS/synthval_235x304 and `--style real` RUNS/synthreal_235x304) if that mean is at most 5 %
above the shipped definition's, and only if it makes tests/test_confidence.py's textureless check pass; else keep
the shipped definition. Round 1 (the shipped definition times the texture support) failed it: +8.5 % at best. Round
2, its rule fixed before its run: one family for all networks, a volume's support within r levels (C_cat for ivf
and igev, C_cor for mc, the only volume it has) times the texture support; choose r, window and sigma by the lowest
mean AUSE over the same six network x set cells, among those that pass the textureless check for all three networks;
adopt it if that mean is below the shipped definition's.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from train_small_models import held_out_arguments, held_out_pairs

# (window px, sigma grey levels) of the texture-support candidates (ivf.nn.confidence.texture); sigma stays at or
# above 2 grey levels, about the sensor noise of an 8-bit capture, so a noisy plain wall counts as textureless.
# Round 1 had windows 9 and 17 with sigma 2, 4, 8 on the shipped definition only.
TEXTURE = [(17, 2.0), (17, 4.0), (33, 2.0)]
# the definitions the texture support multiplies (those a network has)
TEXTURE_BASES = ("shipped", "cat mass r=1", "cat mass r=2", "cor mass r=1", "cor mass r=2", "cor top-1")


def candidates(pred, stride: int) -> dict:
    import torch

    from ivf.nn.confidence import to_full_resolution, window_mass

    out = {}
    size = tuple(pred.disparity.shape[-2:])
    ox, oy = pred.volume_origin
    for vol, logp in (pred.volumes or {}).items():
        prob = logp.float().exp()  # 1,D,h,w over the padded grid
        h, w = prob.shape[-2:]
        pad = torch.nn.functional.pad(pred.disparity.float(), (ox, w * stride - size[1] - ox, oy,
                                                               h * stride - size[0] - oy), mode="replicate")
        levels = torch.nn.functional.interpolate(pad, size=(h, w), mode="area") / stride  # 1,1,h,w
        for r in (1.0, 2.0):
            full = to_full_resolution(window_mass(prob, levels, r), (h * stride, w * stride))
            out[f"{vol} mass r={r:g}"] = full[..., oy:oy + size[0], ox:ox + size[1]]
        top = to_full_resolution(prob.max(1, keepdim=True).values, (h * stride, w * stride))
        out[f"{vol} top-1"] = top[..., oy:oy + size[0], ox:ox + size[1]]
    if "cat mass r=1" in out and "cor mass r=1" in out:  # both failure modes: regularised and raw support
        out["cat x cor mass r=1"] = out["cat mass r=1"] * out["cor mass r=1"]
        out["sqrt(cat x cor) r=1"] = out["cat x cor mass r=1"].sqrt()
    return out


def definitions(pred, left) -> dict:
    """Every candidate confidence (B,1,H,W) of a traced prediction; left: the left view, B,3,H,W 0..255."""
    from ivf.nn.confidence import texture

    defs = {"shipped (Prediction.confidence)": pred.confidence, **candidates(pred, pred.volume_scale)}
    for window, sigma in TEXTURE:  # a volume's support times the left view's texture support
        t = texture(left, window, sigma)
        for base in TEXTURE_BASES:
            conf = pred.confidence if base == "shipped" else defs.get(base)
            if conf is not None:
                defs[f"{base} x texture w={window} s={sigma:g}"] = conf * t
    return defs


def textureless_check(model) -> dict[str, tuple[float, float]]:
    """(mean inside the flat square, mean on the textured pixels) of every candidate on the pair of
    tests/test_confidence.py (built by tools/confidence_textureless.py); the check passes where the first is lower."""
    import torch
    from confidence_textureless import flat_and_textured, pair

    left, right, disp, flat = pair(None)
    views = [torch.from_numpy(v.astype(np.float32)).permute(2, 0, 1)[None] for v in (left, right)]
    with torch.inference_mode():
        pred = model(*views, trace=True)
    return {k: flat_and_textured(c[0, 0].numpy(), disp, flat) for k, c in definitions(pred, views[0]).items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    held_out_arguments(ap)
    ap.add_argument("--models", default="ivf,igev,mc")
    args = ap.parse_args()
    import torch

    import ivf.models
    from ivf.images import image_tensor
    from ivf.metrics import ause

    torch.set_num_threads(args.threads)
    for name in args.models.split(","):
        model = ivf.models.load(name)
        scores: dict[str, list[float]] = {}
        for scene, _, right in held_out_pairs(ap, args):
            with torch.inference_mode():
                pred = model(image_tensor(scene.left), image_tensor(right), trace=True)
            disp = pred.disparity[0, 0].numpy()
            for label, conf in definitions(pred, image_tensor(scene.left)).items():
                a = ause(disp, scene.disp, conf[0, 0].numpy())["ause"]
                if a is not None:
                    scores.setdefault(label, []).append(a)
        check = textureless_check(model)
        print(f"\n{name}: mean AUSE (px) over {len(next(iter(scores.values())))} scene x k (lower is better); the "
              "textureless check of tests/test_confidence.py (mean inside the flat square / on textured pixels)")
        print("| definition | AUSE | flat / textured | check |\n|---|---|---|---|")
        for label, vals in sorted(scores.items(), key=lambda kv: np.mean(kv[1])):
            f, t = check[label]
            print(f"| {label} | {np.mean(vals):.3f} | {f:.3f} / {t:.3f} | {'pass' if f < t else 'FAIL'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
