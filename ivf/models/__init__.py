"""Model registry: `load(name, ...)` returns a module whose forward gives a `Prediction` (DESIGN §5)."""
from __future__ import annotations

from pathlib import Path

from ivf.errors import UserError

NAMES = ("ivf", "igev", "mc", "mc+a", "sgbm")
CHECKPOINT_DIR = Path(__file__).resolve().parents[2] / "assets" / "checkpoints"


def default_checkpoint(name: str, size: str = "small") -> Path | None:
    """The shipped checkpoint for a model name, or None when there is none (weights are then random)."""
    stem = {"mc+a": "mc"}.get(name, name)
    for ext in (".pt", ".pth"):
        path = CHECKPOINT_DIR / f"{stem}_{size}{ext}"
        if path.exists():
            return path
    return None


def load(name: str, checkpoint: str | Path | None = None, device: str = "cpu", size: str = "small",
         precision: str = "fp32", **overrides):
    """Build model `name` (one of NAMES) on `device`, optionally loading `checkpoint` (ours or official)."""
    if name not in NAMES:
        raise UserError(f"unknown model {name!r}: choose one of {', '.join(NAMES)}")
    if name == "sgbm":
        from ivf.models.sgbm import build_sgbm

        return build_sgbm(**overrides)
    from ivf.models.networks import build_network

    return build_network(name, checkpoint=checkpoint, device=device, size=size, precision=precision, **overrides)
