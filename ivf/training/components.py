"""What a run trains: the model (with `--init` warm starts), its data and loss (`Components`), which BatchNorm2d
layers stay frozen, and the forward + loss step that DDP wraps (`TrainStep`)."""
from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import Dataset

from ivf.errors import UserError
from ivf.training.config import TrainConfig

LossFn = Callable[..., tuple[torch.Tensor, dict[str, Any]]]
SaveModelFn = Callable[[Path, nn.Module, dict[str, Any]], None]


@dataclass
class Components:
    """What a run trains, on what, with which loss, and how it saves weights (the CLI builds the real ones;
    tests pass small stand-ins).

    loss_fn(model_name, prediction, gt B,1,H,W, valid B,1,H,W bool) -> (scalar loss, metrics with "epe").
    save_model(path, model, meta) writes the model checkpoint atomically.
    """

    model: nn.Module
    dataset: Dataset
    loss_fn: LossFn
    save_model: SaveModelFn



def build_components(config: TrainConfig, device: torch.device, *, warm_start: bool) -> Components:
    """The real model (ivf.models.load, `--init` weights when warm_start), augmented data set and loss of a config."""
    import ivf.losses
    import ivf.models
    from ivf.data.augment import AugmentConfig, Augmentor
    from ivf.data.datasets import build_dataset
    from ivf.models.checkpoint import save_checkpoint

    # fp32 weights; the trainer's autocast supplies the mixed precision
    model = init_model(config, device, warm_start)
    augment = Augmentor(AugmentConfig(crop=config.crop, max_disp=config.max_disp, degrade=config.degrade_right))
    dataset = build_dataset(config.data, augment=augment, seed=config.seed, max_disp=config.max_disp)
    loss_fn = functools.partial(ivf.losses.model_loss, max_disp=config.max_disp, gamma=config.gamma,
                                init_weight=config.init_weight)
    return Components(model=model, dataset=dataset, loss_fn=loss_fn, save_model=save_checkpoint)


def init_model(config: TrainConfig, device: torch.device, warm_start: bool) -> nn.Module:
    """The model of `config`; with --init, its weights: one checkpoint of the same architecture (strict), or
    for ivf a comma-separated list of checkpoints (e.g. official IGEV and MC-Stereo) copied by name and shape —
    by name and shape too for a model whose settings change its tensors against the checkpoint's: a refiner
    (`--set refine.stride=4`) on weights without one, or another grid (`--set downsample=2` on 1/8 weights)."""
    import ivf.models
    from ivf.models.checkpoint import read_checkpoint
    from ivf.models.checkpoint import warm_start as copy_matching

    paths = [p for p in (config.init or "").split(",") if p] if warm_start else []
    if len(paths) <= 1 and not (paths and (config.model == "ivf" or reshaped(config, paths[0]))):
        return ivf.models.load(config.model, checkpoint=paths[0] if paths else None, device=str(device),
                               size=config.size, precision="fp32", random_weights=not paths,
                               settings=config.settings)
    model = ivf.models.load(config.model, device=str(device), size=config.size, precision="fp32",
                            random_weights=True, settings=config.settings)
    from ivf.models.ivf_astereo import add_gru2_corr

    # ivf with gru2_corr from ivf weights without it: GRU2's first conv widened, the same function at step 0
    report = copy_matching(model, *[add_gru2_corr(read_checkpoint(p).state_dict, model.config) for p in paths])
    total = len(model.state_dict())
    print(f"ivf train: warm start copied {len(set(report['loaded']))} of {total} tensors from {', '.join(paths)} "
          f"({len(report['skipped'])} source tensors did not fit)", file=sys.stderr)
    if not report["loaded"]:
        raise UserError(f"--init {config.init}: no tensor fits the {config.model} {config.size} model")
    return model


def reshaped(config: TrainConfig, path: str) -> bool:
    """Whether the model `config` builds (its size and settings) has a tensor that checkpoint `path` lacks or holds
    in another shape (it is then warm-started by name and shape instead of strictly)."""
    import ivf.models
    from ivf.models.checkpoint import read_checkpoint

    own = ivf.models.load(config.model, size=config.size, random_weights=True, settings=config.settings).state_dict()
    theirs = read_checkpoint(path).state_dict
    return any(k not in theirs or tuple(theirs[k].shape) != tuple(v.shape) for k, v in own.items())


def batchnorm2d_names(model: nn.Module, policy: str) -> list[str]:
    """The nn.BatchNorm2d layers to freeze under `policy` (TrainConfig.batchnorm), decided on the model as it
    is at step 0: "frozen" all, "train" none, "auto" those whose running statistics are not a fresh layer's
    (mean 0, var 1, never updated) — i.e. the ones a warm start (--init) filled."""
    out = []
    for name, module in model.named_modules():
        if not isinstance(module, nn.BatchNorm2d) or policy == "train":
            continue
        fresh = (module.running_mean is None or (
            not torch.count_nonzero(module.running_mean) and torch.all(module.running_var == 1)))
        if policy == "frozen" or not fresh:
            out.append(name)
    return out


def freeze_batchnorm2d(model: nn.Module, names: list[str] | None = None) -> None:
    """IGEV's freeze_bn: nn.BatchNorm2d layers (all, or those named) in eval mode — running statistics fixed,
    their affine parameters still train; BatchNorm3d in the hourglass keeps training."""
    wanted = None if names is None else set(names)
    for name, module in model.named_modules():
        if isinstance(module, nn.BatchNorm2d) and (wanted is None or name in wanted):
            module.eval()


class TrainStep(nn.Module):
    """Forward + loss under autocast, as one module so DDP sees a plain (loss, epe) output.

    batch: left/right/left_degraded B,3,H,W 0..255, disp B,1,H,W (NaN invalid), valid B,1,H,W bool.
    Returns the scalar loss (float32) and the EPE as a 0-dim tensor (no host sync).
    """

    def __init__(self, model: nn.Module, loss_fn: LossFn, iters: int, precision: str, device: torch.device):
        super().__init__()
        self.model = model
        self.loss_fn = loss_fn
        self.iters = iters
        self.device_type = device.type
        self.amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        disp = batch["disp"]
        valid = batch["valid"].bool() & torch.isfinite(disp)  # B,1,H,W
        gt = torch.nan_to_num(disp, nan=0.0)  # B,1,H,W; NaN would poison masked means
        with torch.autocast(self.device_type, dtype=self.amp_dtype or torch.float32,
                            enabled=self.amp_dtype is not None):
            pred = self.model(batch["left"], batch["right"], iters=self.iters,
                              left_degraded=batch.get("left_degraded"))
            loss, metrics = self.loss_fn(self.model.name, pred, gt, valid)
        epe = metrics.get("epe", float("nan"))
        epe = epe.detach().float() if torch.is_tensor(epe) else torch.tensor(float(epe), device=loss.device)
        return loss.float(), epe
