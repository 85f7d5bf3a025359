"""Model registry: `load(name, ...)` returns a module whose forward gives a `Prediction` (DESIGN §5).

`load(name)` gives the shipped weights (assets/checkpoints/<name>_<size>.pt) when they exist; ask for an
untrained network with `random_weights=True`. A network that runs inference on random weights warns once.
"""
from __future__ import annotations

import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from ivf.errors import UserError

NAMES = ("ivf", "igev", "mc", "mc+a", "sgbm")
NETWORKS = ("ivf", "igev", "mc", "mc+a")
CHECKPOINT_DIR = Path(__file__).resolve().parents[2] / "assets" / "checkpoints"
# models that share one architecture (and so one checkpoint format): MC-Stereo+A is MC-Stereo fed (I_L', I_R up)
ARCH_FAMILY = {"mc+a": "mc"}


def arch_family(name: str) -> str:
    """The architecture a model name is built from ("mc+a" -> "mc"; others are their own)."""
    return ARCH_FAMILY.get(name, name)


def checkpoint_stem(name: str) -> str:
    """File stem of a model's own shipped weights ("mc+a" -> "mca": no '+' in file names)."""
    return name.replace("+", "")


def default_checkpoint(name: str, size: str = "small") -> Path | None:
    """The shipped checkpoint for a model name, or None when there is none (weights are then random).

    mc+a uses its own weights (trained on its inputs) when shipped, else MC-Stereo's.
    """
    for stem in dict.fromkeys((checkpoint_stem(name), arch_family(name))):
        for ext in (".pt", ".pth"):
            path = CHECKPOINT_DIR / f"{stem}_{size}{ext}"
            if path.exists():
                return path
    return None


def checkpoint_has_refiner(path: str | Path) -> bool:
    """Whether the network in one of our checkpoint files runs a sub-pixel refiner after its GRUs (its stored
    config has `refine.stride` > 0), read without building it; False for official bare state dicts. A file that
    cannot be read raises UserError."""
    from ivf.models.checkpoint import read_checkpoint

    config = read_checkpoint(path).config or {}
    return bool((config.get("refine") or {}).get("stride"))


def load(name: str, checkpoint: str | Path | None = None, device: str = "cpu", size: str = "small",
         precision: str = "fp32", *, random_weights: bool = False, quiet: bool = False,
         settings: Sequence[str] = (), **overrides):
    """Build model `name` (one of NAMES) on `device` with weights from `checkpoint` (ours or official).

    Without a checkpoint the shipped weights of that name and size are loaded (and named on stderr unless
    `quiet`); where none are shipped, or with `random_weights=True`, the weights are random — the former warns.
    The model's `weights_source` says which ("random" or the checkpoint path). `settings`: 'NAME=VALUE'
    config overrides as `--set` takes them (ivf.models.settings), applied on top of a checkpoint's config.
    """
    if name not in NAMES:
        raise UserError(f"unknown model {name!r}: choose one of {', '.join(NAMES)}")
    if name == "sgbm":
        from ivf.models.sgbm import build_sgbm

        return build_sgbm(settings, **overrides)
    if random_weights and checkpoint is not None:
        raise UserError("give either a checkpoint or random_weights=True, not both")
    from ivf.models.networks import build_network

    if checkpoint is not None or random_weights:
        return build_network(name, checkpoint=checkpoint, device=device, size=size, precision=precision,
                             settings=settings, **overrides)
    shipped = default_checkpoint(name, size)
    if shipped is None:
        warnings.warn(f"no shipped weights for {name!r} at size {size!r}: the network has random weights "
                      "(pass checkpoint=PATH, or random_weights=True to ask for them)", stacklevel=2)
        return build_network(name, device=device, size=size, precision=precision, settings=settings,
                             **overrides)
    try:
        model = build_network(name, checkpoint=shipped, device=device, size=size, precision=precision,
                              settings=settings, **overrides)
    except UserError as exc:
        raise UserError(f"the shipped {name} weights ({shipped.name}) do not fit the options "
                        f"{', '.join(sorted(overrides) + list(settings)) or '(none)'}: {exc} — pass "
                        "random_weights=True for an "
                        "untrained network of that shape, or a checkpoint that fits") from None
    if not quiet:
        print(f"ivf.models.load: {name} uses the shipped weights {shipped}", file=sys.stderr)
    return model
