"""`ivf export`: a network as ONNX (fixed size and iterations), checked against PyTorch with onnxruntime.

    ivf export --model ivf --onnx ivf_small.onnx [--height 384 --width 512] [--iters 8] [--checkpoint P]
               [--check-left L.png --check-right R.png]

The check runs the exported graph and the PyTorch model on the same input (a bundled real pair resized to
H×W, or the pair given) and prints the largest disparity difference. See ivf.deploy.onnx for the inputs.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ivf.commands.options import add_set_argument

DEFAULT_PAIR = Path(__file__).resolve().parents[2] / "assets" / "samples" / "tartanair_oldtown_001116"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="ivf, igev, mc or mc+a")
    parser.add_argument("--onnx", required=True, type=Path, help="output .onnx file")
    parser.add_argument("--height", type=int, default=384, help="input height in px (default 384)")
    parser.add_argument("--width", type=int, default=512, help="input width in px (default 512)")
    parser.add_argument("--iters", type=int, default=None, help="iterations (default: the model's own)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="weights (default: the shipped ones)")
    parser.add_argument("--size", default="small", choices=("small", "full"))
    add_set_argument(parser)
    parser.add_argument("--check-left", type=Path, default=None, help="left image for the check")
    parser.add_argument("--check-right", type=Path, default=None, help="right image for the check")
    parser.add_argument("--no-check", action="store_true", help="skip the onnxruntime comparison")


def check_inputs(model, left_path: Path | None, right_path: Path | None, height: int, width: int):
    """The check's tensors at H×W: the given pair, else the bundled TartanAir pair (left, right aligned, I_L')."""
    import cv2

    from ivf.degradation import infer_degradation, match_quality
    from ivf.errors import UserError
    from ivf.images import as_rgb, image_tensor
    from ivf.io import read_image

    if (left_path is None) != (right_path is None):
        raise UserError("give both --check-left and --check-right, or neither")
    left_path = left_path or DEFAULT_PAIR / "left.png"
    right_path = right_path or DEFAULT_PAIR / "right.png"
    left = as_rgb(read_image(left_path, name="left image"))
    right_raw = read_image(right_path, name="right image")
    spec = infer_degradation(left.shape[:2], right_raw)  # a smaller or grey right view, as the model infers it
    left = cv2.resize(left, (width, height), interpolation=cv2.INTER_AREA)
    right = cv2.resize(as_rgb(right_raw), (width, height), interpolation=cv2.INTER_LINEAR)
    left_degraded = match_quality(left, spec)

    views = tuple(image_tensor(a) for a in (left, right, left_degraded))  # 1,3,H,W each
    return views[:3] if getattr(model, "needs_left_degraded", False) else views[:2]


def run(args: argparse.Namespace) -> int:
    import ivf.models
    from ivf.deploy.onnx import compare_with_torch, export_onnx
    from ivf.errors import UserError

    if args.model not in ivf.models.NETWORKS:
        raise UserError(f"--model {args.model!r} cannot be exported: choose one of {', '.join(ivf.models.NETWORKS)}")
    model = ivf.models.load(args.model, checkpoint=args.checkpoint, size=args.size, settings=args.settings)
    cfg = model.config
    if cfg.scale_budget_px > 0 and not any(s.split("=")[0].strip() == "input_scale" for s in args.settings or ()):
        # the checkpoint's own test-time scale depends on each pair; a graph has one size: export the network
        print(f"note: {args.model}'s default test-time scale ({cfg.input_scale:g} within a {cfg.scale_budget_px:g} px "
              "disparity budget) is not part of the graph: it runs at the size given (input_scale 1)", file=sys.stderr)
        model = ivf.models.load(args.model, checkpoint=args.checkpoint, size=args.size,
                                settings=[*(args.settings or ()), "input_scale=1", "scale_budget_px=0"])
    iters = args.iters or model.default_iters
    report = export_onnx(model, args.onnx, args.height, args.width, iters)
    print(f"wrote {report.path} ({report.path.stat().st_size / 2**20:.1f} MiB, {args.height}x{args.width}, "
          f"{iters} iterations, {report.seconds:.0f} s); inputs: left, right (aligned to HxW)"
          f"{', left_degraded' if model.needs_left_degraded else ''}; fixed size: export again for another")
    if not args.no_check:
        inputs = check_inputs(model, args.check_left, args.check_right, args.height, args.width)
        d = compare_with_torch(model, args.onnx, inputs, iters)
        print(f"onnxruntime vs PyTorch on the check pair: disparity difference max {d['max_px']:.2e} px, mean "
              f"{d['mean_px']:.2e} px, {100 * d['share_over_0.1px']:.3f} % of pixels over 0.1 px; confidence max "
              f"{d['confidence_max']:.2e}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ivf export", description=__doc__.splitlines()[0])
    add_arguments(parser)
    from ivf.errors import UserError

    try:
        return run(parser.parse_args(argv))
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
