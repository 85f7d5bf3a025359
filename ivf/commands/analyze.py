"""`ivf analyze`: the distribution-distortion study (paper Sec. 3.1, Fig. 2(d)) on IGEV's cost volumes.

Writes <out>/distortion.json (per-scene rows and the pooled summary), <out>/fig2d.png (% of valid pixels where
the degraded-symmetric input distorts less than the asymmetric one, per volume against k) and per-pixel DD
maps in <out>/maps/. The paper used a SceneFlow-trained IGEV; this uses the checkpoint given (or shipped).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# = ivf.evaluation.evaluate.FORMATS, literal so that building the parser imports no torch
FORMATS = ("shared", "kitti2012", "kitti2015", "middlebury", "sceneflow", "eth3d")
VOLUME_LABELS = {"cor": "correlation (cor)", "cat": "concatenation / GEV (cat)"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `ivf analyze`."""
    parser.add_argument("--data", required=True, help="folder of scenes (shared layout) or a dataset root")
    parser.add_argument("--format", default="shared", choices=FORMATS, help="layout of --data (default shared)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--factors", default="2,4,8", help="downsampling factors k (default 2,4,8)")
    parser.add_argument("--color", default="gray", choices=("gray", "rgb"), help="right-view colour")
    parser.add_argument("--model", default="igev", help="model whose volumes are studied (default igev)")
    parser.add_argument("--checkpoint", default=None, help="weights (default: shipped, else random)")
    parser.add_argument("--size", default="small", choices=("small", "full"), help="network size")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N scenes")
    parser.add_argument("--no-maps", action="store_true", help="skip the per-pixel DD map images")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run the study, write JSON + plot + maps, print the Fig. 2(d) table. Returns 0."""
    from ivf.errors import UserError
    from ivf.evaluation.distortion import run_analysis, summarize_distortion
    from ivf.evaluation.evaluate import build_models, list_scenes
    from ivf.evaluation.plots import line_plot
    from ivf.evaluation.sweep import parse_factors

    factors = parse_factors(args.factors)
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        raise UserError(f"--checkpoint {args.checkpoint}: no such file")
    scenes = list_scenes(args.data, args.format, args.limit)
    models, notes = build_models([args.model], {args.model: args.checkpoint} if args.checkpoint else None,
                                 device=args.device, size=args.size)
    notes.append("the paper's Fig. 2(d) uses IGEV trained on SceneFlow; this run uses the weights noted above")
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = list(run_analysis(models[args.model], scenes, factors, args.color,
                             map_dir=None if args.no_maps else out / "maps", progress=not args.no_progress))
    summary = summarize_distortion(rows)
    doc = {"model": args.model, "checkpoint": str(args.checkpoint) if args.checkpoint else None,
           "size": args.size, "color": args.color, "factors": list(factors), "notes": notes,
           "rows": rows, "summary": summary}
    (out / "distortion.json").write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n")
    volumes = list(dict.fromkeys(s["volume"] for s in summary))
    series = {VOLUME_LABELS.get(v, v): [next((s["lower_pct"] for s in summary
                                              if s["volume"] == v and s["factor"] == f), None) for f in factors]
              for v in volumes}
    line_plot(out / "fig2d.png", list(factors), [("% pixels: DD(c) < DD(b)", series)],
              xlabel="downsampling factor k", title=f"{args.model}: degraded-symmetric vs asymmetric",
              hline=50.0)
    print(f"% of valid pixels where degraded-symmetric (c) has lower DD than asymmetric (b) — {args.color}")
    print("volume".ljust(28) + "".join(f"k={f:g}".rjust(9) for f in factors))
    for label, values in series.items():
        print(label.ljust(28) + "".join(("-" if v is None else f"{v:.1f}").rjust(9) for v in values))
    print(f"wrote {out / 'distortion.json'}, {out / 'fig2d.png'}" + ("" if args.no_maps else f", {out / 'maps'}/"))
    return 0
