"""`ivf infer`: disparity, point cloud and metrics for one stereo pair.

Writes into --out: disparity.pfm (float px), disparity.png (colour), disparity_16bit.png (KITTI encoding),
confidence.png (0..255 = confidence 0..1), cloud.ply when a calibration is known (a `confidence` vertex
property; --min-confidence drops the points below it), and metrics.json + error.png when --gt is given.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ivf.commands.options import add_set_argument, fmt_number

MODEL_NAMES = "sgbm, ivf, igev, mc, mc+a"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `ivf infer` (no heavy imports here: `ivf infer --help` stays fast)."""
    io = parser.add_argument_group("input and output")
    io.add_argument("--left", required=True, type=Path, help="left (reference, full-quality) image")
    io.add_argument("--right", required=True, type=Path,
                    help="right image; may be smaller (factor inferred from the sizes) or grey")
    io.add_argument("--out", required=True, type=Path, help="output folder (created)")
    io.add_argument("--calib", type=Path, help="calibration: calib.json (shared layout) or Middlebury calib.txt; "
                    "default: calib.json / calib.txt next to the left image, if any")
    io.add_argument("--gt", type=Path, help="ground-truth disparity (.npy NaN = invalid, .pfm, KITTI .png)")
    io.add_argument("--max-depth", type=float, default=None, help="drop cloud points farther than this (m)")
    io.add_argument("--min-confidence", type=float, default=None, metavar="C",
                    help="drop cloud points whose confidence is below C (0..1; confidence.png shows it)")

    deg = parser.add_argument_group("simulated degradation of the right view (any option switches it on)")
    deg.add_argument("--factor", type=float, help="downsampling factor k >= 1")
    deg.add_argument("--color", help="colour mode: rgb, gray, desaturate, bayer")
    deg.add_argument("--blur", type=float, help="Gaussian blur sigma (px of the small image)")
    deg.add_argument("--noise", type=float, help="Gaussian noise sigma (grey levels)")
    deg.add_argument("--jpeg", type=int, help="JPEG quality 1..100")
    deg.add_argument("--resize", choices=("bilinear", "area"), help="downsampling filter (default bilinear)")
    deg.add_argument("--seed", type=int, default=0, help="noise seed")

    model = parser.add_argument_group("model")
    model.add_argument("--model", default="sgbm", help=f"one of {MODEL_NAMES} (default sgbm)")
    model.add_argument("--checkpoint", type=Path, help="weights (default: the shipped checkpoint, if any)")
    model.add_argument("--size", default="small", help="network size: small or full")
    model.add_argument("--iters", type=int, help="refinement iterations (default: the model's)")
    model.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    add_set_argument(model)
    model.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")


def run(args: argparse.Namespace) -> int:
    """Run one pair through the model and write the outputs; returns 0."""
    import json

    import numpy as np

    from ivf import degradation as deg
    from ivf import geometry, io, metrics
    from ivf.errors import UserError
    from ivf.images import image_tensor

    left = io.read_image(args.left, name="left image")
    right = io.read_image(args.right, name="right image")
    right, spec, simulated = _degradation(args, left, right, deg)
    gt = io.read_disparity(args.gt) if args.gt is not None else None  # read before the model runs: fail fast
    print(f"right view: {right.shape[1]}x{right.shape[0]} for a {left.shape[1]}x{left.shape[0]} left view; "
          f"{'simulated' if simulated else 'inferred'} degradation: {spec.describe()}")
    from ivf.diagnostics import pair_warnings

    for warning in pair_warnings(left, deg.align(right, left.shape[:2])):  # swapped / unrectified views
        print(f"warning: {warning}")

    import torch  # after the inputs are checked: bad input fails fast

    model = _load_model(args)
    left_t = image_tensor(left, args.device)  # 1,3,H,W
    right_t = image_tensor(right, args.device)  # 1,3,h,w
    # The exact I_L' is known only when we degraded the right view ourselves; otherwise models infer it.
    left_degraded = deg.match_quality_tensor(left_t, spec) if simulated and args.model != "sgbm" else None
    iters = args.iters if args.iters is not None else getattr(model, "default_iters", None)
    with torch.no_grad():
        prediction = model(left_t, right_t, iters=iters, trace=False, left_degraded=left_degraded)
    disp = prediction.disparity[0, 0].float().cpu().numpy()  # H,W px

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    written = [io.write_pfm(out / "disparity.pfm", disp),
               io.write_image(out / "disparity.png", geometry.colorize_disparity(disp)),
               io.write_kitti_disparity(out / "disparity_16bit.png", disp)]

    conf = None if prediction.confidence is None else prediction.confidence[0, 0].float().cpu().numpy()  # H,W
    if conf is not None:
        written.append(io.write_image(out / "confidence.png", np.rint(255 * conf).astype(np.uint8)))
    calib = _calibration(args)
    if calib is not None:
        calib = calib.fit_to(left.shape[1], left.shape[0])
        keep = None
        if args.min_confidence is not None:
            if conf is None:
                raise UserError(f"--min-confidence: model {args.model!r} gives no confidence")
            keep = geometry.confidence_mask(conf, args.min_confidence)
        points, colors = geometry.backproject(disp, left, calib, max_depth_m=args.max_depth, mask=keep)
        scalars = None if conf is None else {
            "confidence": conf[geometry.cloud_mask(disp, calib, args.max_depth, keep)]}
        written.append(geometry.write_ply(out / "cloud.ply", points, colors, scalars=scalars))
        dropped = "" if keep is None else f" ({int((~keep).sum())} pixels below confidence {args.min_confidence})"
        print(f"point cloud: {len(points)} points{dropped}")
    else:
        print("no calibration given or found next to the left image: no point cloud written")

    if gt is not None:
        if gt.shape != disp.shape:
            raise UserError(f"ground truth {args.gt} is {gt.shape[1]}x{gt.shape[0]} but the left image is "
                            f"{disp.shape[1]}x{disp.shape[0]}")
        from ivf.evaluation.evaluate import score  # ivf.metrics as JSON-ready numbers (None, not NaN)

        result = score(disp, gt)
        result.update(model=args.model, factor=spec.factor, color=spec.color)
        (out / "metrics.json").write_text(json.dumps(result, indent=2))
        written += [out / "metrics.json",
                    io.write_image(out / "error.png", geometry.colorize_error(metrics.error_map(disp, gt)))]
        print("  ".join(f"{label} {fmt_number(result[key], digits)}{unit}" for label, key, digits, unit in (
            ("EPE", "epe", 3, " px"), ("median", "median", 3, " px"), ("D1", "d1", 2, " %"), ("bad1", "bad1", 2, " %"),
            ("bad2", "bad2", 2, " %"), ("bad3", "bad3", 2, " %"), ("slope", "slope", 3, ""))) +
              f"  ({result['valid_px']} valid px)")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _degradation(args, left, right, deg):
    """(right, spec, simulated): the right view degraded when any degradation option is given (else as it is,
    with the inferred spec)."""
    from ivf.errors import UserError

    options = {"factor": args.factor, "color": args.color, "blur_sigma": args.blur, "noise_sigma": args.noise,
               "jpeg_quality": args.jpeg, "resize": args.resize}
    given = {k: v for k, v in options.items() if v is not None}
    if not given:
        return right, deg.infer_degradation(left.shape[:2], right), False
    if right.shape[:2] != left.shape[:2]:
        raise UserError(f"the right image is already {right.shape[1]}x{right.shape[0]} (left "
                        f"{left.shape[1]}x{left.shape[0]}): --factor/--color/... simulate a degradation of a "
                        f"full-size right view; drop them to use the right view as it is")
    spec = deg.Degradation(seed=args.seed, **given)
    return deg.degrade(right, spec), spec, True


def _load_model(args):
    from ivf import models
    from ivf.errors import UserError

    name = args.model
    if name not in models.NAMES:
        raise UserError(f"unknown model {name!r}: choose one of {', '.join(models.NAMES)}")
    checkpoint = args.checkpoint
    if name == "sgbm":
        return models.load(name, settings=args.settings)  # SGBMConfig fields, e.g. num_disparities=192
    if checkpoint is None:
        checkpoint = models.default_checkpoint(name, size=args.size)
        if checkpoint is None:
            print(f"note: no shipped checkpoint for {name!r} ({args.size}): using random weights, "
                  f"the disparity is meaningless; pass --checkpoint")
    try:
        return models.load(name, checkpoint=checkpoint, device=args.device, size=args.size,
                           precision=args.precision, random_weights=checkpoint is None, settings=args.settings)
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("ivf."):
            raise UserError(f"model {name!r} is not available in this version (missing {exc.name}); "
                            f"use --model sgbm") from exc
        raise


def _calibration(args):
    from ivf.calibration import load_calibration
    from ivf.errors import UserError

    if args.calib is not None:
        return load_calibration(args.calib)
    for candidate in ("calib.json", "calib.txt"):
        path = args.left.parent / candidate
        if path.is_file():
            try:
                calib = load_calibration(path)
            except UserError as exc:  # a stray file next to the image must not stop the run
                print(f"note: ignoring {path}: {exc}")
                continue
            print(f"using calibration {path}")
            return calib
    return None
