"""Builds the networks by name and loads checkpoints (ours or the official bare state dicts)."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ivf.errors import UserError
from ivf.models.configs import make_config
from ivf.models.settings import apply_settings


def build_network(name: str, checkpoint: str | Path | None = None, device: str = "cpu", size: str = "small",
                  precision: str = "fp32", settings: Sequence[str] = (), **overrides):
    """A network ("igev", "mc", "mc+a", "ivf") in eval mode on `device`.

    With a checkpoint of ours, its stored config wins over `size` (overrides, then the `--set` strings of
    `settings`, still apply on top: see ivf.models.settings).
    """
    from ivf.models import arch_family
    from ivf.models.checkpoint import load_into, read_checkpoint
    from ivf.nn.blocks import depthwise_fp32_on_cpu

    state, cfg = None, None
    if checkpoint is not None:
        ckpt = read_checkpoint(checkpoint)
        if ckpt.arch is not None and arch_family(ckpt.arch) != arch_family(name):
            raise UserError(f"checkpoint {checkpoint} does not fit model {name!r}: it holds a {ckpt.arch!r} "
                            f"model (first key {next(iter(ckpt.state_dict), '?')!r}); use --model {ckpt.arch}")
        if ckpt.config is not None:
            cfg = stored_config(name, ckpt.config, overrides)
        state = ckpt
    cfg = cfg if cfg is not None else make_config(name, size, **overrides)
    model = model_from_config(name, apply_settings(cfg, settings))
    depthwise_fp32_on_cpu(model)  # faster bf16 CPU training; no change in fp32 or on CUDA
    if state is not None:
        load_into(model, state)
        model.weights_source = str(checkpoint)
    return model.to(device).eval().set_precision(precision)


def stored_config(name: str, stored: dict, overrides: dict):
    """The config saved in one of our checkpoints, with `overrides` on top (mc / mc+a share weights)."""
    from ivf.models import arch_family
    from ivf.models.configs import IGEVConfig, IVFConfig, MCConfig, config_from_dict

    cls = {"igev": IGEVConfig, "mc": MCConfig, "mc+a": MCConfig, "ivf": IVFConfig}[name]
    values = {**stored, **overrides}
    if arch_family(name) == "mc":
        values["degrade_left"] = name == "mc+a"
    unknown = set(values) - set(cls.__dataclass_fields__)
    if unknown:
        raise UserError(f"unknown option(s) for {name}: {', '.join(sorted(unknown))}")
    return config_from_dict(cls.__name__, values)


def model_from_config(name: str, cfg):
    if name == "igev":
        from ivf.models.igev import IGEVStereo

        return IGEVStereo(cfg)
    if name in ("mc", "mc+a"):
        from ivf.models.mc import MCStereo

        return MCStereo(cfg)
    if name == "ivf":
        from ivf.models.ivf_astereo import IVFAStereo

        return IVFAStereo(cfg)
    raise UserError(f"unknown network {name!r}")
