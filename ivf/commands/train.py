"""`ivf train`: train ivf / igev / mc (small or full) on generated and/or downloaded data, resumably.

Single process:  ivf train --model ivf --data synthetic --steps 10000 --out runs/ivf_small
Several GPUs:    torchrun --nproc_per_node 4 -m ivf.commands.train --model ivf --size full --device cuda ...
(torchrun's env:// variables select the rank and GPU; only rank 0 writes checkpoints, logs and the bar.)
"""
from __future__ import annotations

import argparse
import os
import sys

from ivf.commands.options import add_set_argument
from ivf.errors import UserError


def _steps_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated step numbers, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `ivf train` (defaults as in ivf.training.config.TrainConfig)."""
    parser.add_argument("--model", required=True, choices=("ivf", "igev", "mc", "mc+a"),
                        help="network to train (mc+a: MC-Stereo on its own inputs I_L', I_R up)")
    parser.add_argument("--size", default="small", choices=("small", "full"), help="network size (default small)")
    parser.add_argument("--data", required=True,
                        help="data spec: synthetic[,sceneflow:ROOT,...] (see ivf.data.datasets.build_dataset)")
    parser.add_argument("--steps", type=int, required=True, help="total optimizer steps of the run")
    parser.add_argument("--out", required=True, help="run directory: state.pt, model.pt, train_log.csv")
    parser.add_argument("--batch", type=int, default=4, help="samples per step and process (default 4)")
    parser.add_argument("--crop", type=int, nargs=2, default=(192, 256), metavar=("H", "W"),
                        help="training crop, multiples of 32 (default 192 256)")
    parser.add_argument("--iters", type=int, default=None,
                        help="refinement iterations in training (default: the network's train_iters, 8 small / 22 "
                             "full, which reach every cascade stage)")
    parser.add_argument("--lr", type=float, default=2e-4, help="peak learning rate of OneCycle (default 2e-4)")
    parser.add_argument("--init-weight", type=float, default=1.0, metavar="W",
                        help="weight of the smooth-L1 loss on the initial disparity D^0 of ivf and igev (default 1, "
                             "the papers' loss)")
    parser.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16", "fp16"),
                        help="autocast dtype (default auto: bf16 on a CPU with bf16 hardware, fp32 on other CPUs, "
                             "fp16 + loss scaling on CUDA)")
    parser.add_argument("--ckpt-every", type=int, default=500, help="checkpoint every N steps (default 500)")
    parser.add_argument("--keep-at", type=_steps_list, default=(), metavar="S1,S2",
                        help="also keep model_stepNNNNNN.pt at these steps, e.g. 10000,20000")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out (starts from scratch when it holds no state)")
    parser.add_argument("--init", default=None, metavar="CKPT", help="warm-start weights (ours or official)")
    parser.add_argument("--continue", dest="continue_from", default=None, metavar="CKPT",
                        help="when --out holds no training state, continue the run a model checkpoint of ivf train "
                             "came from (e.g. a committed fp16 milestone): its weights, step and data order; "
                             "AdamW moments and random states start afresh")
    parser.add_argument("--workers", type=int, default=0, help="data-loader worker processes (default 0)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: all cores, split among local processes)")
    parser.add_argument("--seed", type=int, default=666, help="seed of weights init, data order, augmentation")
    parser.add_argument("--log-every", type=int, default=10, help="CSV log row every N steps (default 10)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (under torchrun: cuda)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_set_argument(parser)
    parser.add_argument("--batchnorm", default="auto", choices=("auto", "train", "frozen"),
                        help="BatchNorm2d in training: auto (default) freezes only what --init filled, "
                             "train trains all, frozen freezes all (IGEV's freeze_bn)")
    parser.add_argument("--symmetric", action="store_true",
                        help="never degrade the right view in augmentation (symmetric training, as the paper's "
                             "IGEV and MC baselines most likely were)")
    parser.add_argument("--train-only", default=None, metavar="MODULE",
                        help="train only this module's parameters (e.g. refiner, with --set refine.stride=4 and "
                             "--init weights), every other one frozen")
    parser.add_argument("--stop-at", type=int, default=None, metavar="STEP",
                        help="save and stop at this step (the schedule still spans --steps); resume later")


def config_from_args(args: argparse.Namespace):
    """The TrainConfig the options describe (validated: bad values raise UserError)."""
    from ivf.training.config import TrainConfig

    return TrainConfig(
        model=args.model, size=args.size, data=args.data, steps=args.steps, out=args.out, batch=args.batch,
        crop=tuple(args.crop), iters=args.iters, lr=args.lr, init_weight=args.init_weight, precision=args.precision,
        ckpt_every=args.ckpt_every,
        keep_at=tuple(args.keep_at), resume=args.resume, init=args.init, workers=args.workers,
        continue_from=args.continue_from, threads=args.threads, seed=args.seed, log_every=args.log_every,
        device=args.device, progress=not args.no_progress, settings=tuple(args.settings), batchnorm=args.batchnorm,
        degrade_right=not args.symmetric, train_only=args.train_only)


def run(args: argparse.Namespace) -> int:
    """Train; returns 0 when the run reached --steps or stopped cleanly on a signal (resume with --resume)."""
    from ivf.training import train
    from ivf.training.process import keep_freed_memory

    config = config_from_args(args)
    keep_freed_memory()  # this process only trains: reuse freed blocks rather than page-fault fresh ones each step
    result = train(config, stop_at=args.stop_at)
    if os.environ.get("RANK", "0") == "0":
        state = "stopped" if result.interrupted else "finished"
        print(f"{state} at step {result.step}: {result.out}/model.pt (mean recent loss {result.last_loss:.4g})",
              file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point for `python -m ivf.commands.train` / `torchrun -m ivf.commands.train`."""
    parser = argparse.ArgumentParser(prog="ivf train", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except UserError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
