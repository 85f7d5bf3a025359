"""Checkpoint files: ours `{"arch", "config", "config_class", "state_dict", "meta"}` and the official bare
state dicts (keys prefixed `module.` by nn.DataParallel). Always read with weights_only=True, written
atomically (temporary file in the same folder, fsync, rename)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from ivf.errors import UserError
from ivf.files import atomic_file


@dataclass
class Checkpoint:
    state_dict: dict[str, torch.Tensor]
    arch: str | None = None
    config: dict | None = None
    config_class: str | None = None
    meta: dict = field(default_factory=dict)


def atomic_torch_save(obj, path: str | Path) -> None:
    """torch.save to `path` so that a reader never sees a half-written file."""
    with atomic_file(path) as f:
        torch.save(obj, f)


def save_checkpoint(path: str | Path, model: torch.nn.Module, meta: dict | None = None,
                    half: bool = False) -> None:
    """Write model weights + config + meta (data, steps, hardware, time, commit). `half` stores fp16 weights."""
    sd = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu().clone()
          for k, v in model.state_dict().items()}
    obj = {"arch": model.name, "config_class": type(model.config).__name__, "config": asdict(model.config),
           "state_dict": sd, "meta": dict(meta or {})}
    atomic_torch_save(obj, path)


def read_checkpoint(path: str | Path) -> Checkpoint:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint {path} does not exist: give the path of a .pt/.pth file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad file for the user
        raise UserError(f"cannot read checkpoint {path}: {str(exc).splitlines()[0]} "
                        "(is it a PyTorch state dict saved with torch.save?)") from None
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        return Checkpoint(state_dict=_strip(obj["state_dict"]), arch=obj.get("arch"), config=obj.get("config"),
                          config_class=obj.get("config_class"), meta=obj.get("meta") or {})
    if isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return Checkpoint(state_dict=_strip(obj))  # official bare state dict
    raise UserError(f"{path} is not a model checkpoint (expected a state dict)")


def _strip(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k[len("module."):] if k.startswith("module.") else k: v for k, v in sd.items()}


def check_compatible(model: torch.nn.Module, sd: dict[str, torch.Tensor]) -> None:
    """Raise a UserError naming the first key that is missing, unexpected or of another shape."""
    own = model.state_dict()
    for k, v in own.items():
        if k not in sd:
            raise UserError(f"checkpoint does not fit model {model.name!r}: missing key {k!r} "
                            "(is it a checkpoint of another architecture or size?)")
        if tuple(sd[k].shape) != tuple(v.shape):
            raise UserError(f"checkpoint does not fit model {model.name!r}: {k!r} has shape "
                            f"{tuple(sd[k].shape)}, the model expects {tuple(v.shape)}")
    for k in sd:
        if k not in own:
            raise UserError(f"checkpoint does not fit model {model.name!r}: unexpected key {k!r}")


def load_into(model: torch.nn.Module, ckpt: Checkpoint) -> None:
    """Strict load (never a silent partial load); fp16-stored weights are cast to the model's dtype."""
    check_compatible(model, ckpt.state_dict)
    own = model.state_dict()
    sd = {k: v.to(own[k].dtype) for k, v in ckpt.state_dict.items()}
    model.load_state_dict(sd, strict=True)


def warm_start(model: torch.nn.Module, *state_dicts: dict[str, torch.Tensor]) -> dict[str, list[str]]:
    """Copy every tensor whose name and shape match (e.g. official IGEV and MC weights into IVF).

    Returns {"loaded": [...], "skipped": [...]} (skipped = present in a source but not fitting).
    """
    own = model.state_dict()
    loaded, skipped = [], []
    new = {}
    for sd in state_dicts:
        for k, v in _strip(sd).items():
            if k in own and tuple(own[k].shape) == tuple(v.shape):
                new[k] = v.to(own[k].dtype)
                loaded.append(k)
            else:
                skipped.append(k)
    model.load_state_dict(new, strict=False)
    return {"loaded": loaded, "skipped": skipped}


# config fields that change no weight
TEST_TIME_FIELDS = ("input_scale", "scale_budget_px", "scale_max_factor", "valid_iters")


def set_test_time(path: str | Path, out: str | Path | None = None, *, reason: str, **fields) -> dict:
    """Write checkpoint `path` (to `out`, default in place, atomically) with test-time config fields changed.

    Only TEST_TIME_FIELDS may change — the state dict is copied unchanged, tensor for tensor. `reason` (the rule
    or command that chose them) and the fields go into meta["test_time"]. Returns the new config dict.
    """
    bad = sorted(set(fields) - set(TEST_TIME_FIELDS))
    if bad:
        raise UserError(f"{', '.join(bad)}: not a test-time setting (only {', '.join(TEST_TIME_FIELDS)} change no "
                        "weight)")
    obj = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not (isinstance(obj, dict) and isinstance(obj.get("config"), dict)):
        raise UserError(f"{path} is not one of our checkpoints (no stored config): nothing to set")
    obj["config"] = {**obj["config"], **fields}
    obj["meta"] = {**(obj.get("meta") or {}), "test_time": {**fields, "reason": reason}}
    atomic_torch_save(obj, out if out is not None else path)
    return obj["config"]
