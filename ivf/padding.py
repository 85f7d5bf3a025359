"""Pad images to a multiple of a divisor (replicate, split evenly) and undo it on outputs."""
from __future__ import annotations

import torch
import torch.nn.functional as F


class InputPadder:
    """Pads B,C,H,W tensors so H and W are multiples of `divisor` (DESIGN §3: 32 by default)."""

    def __init__(self, shape: torch.Size | tuple[int, ...], divisor: int = 32):
        if divisor < 1:
            raise ValueError("divisor must be >= 1")
        h, w = int(shape[-2]), int(shape[-1])
        pad_h = (-h) % divisor
        pad_w = (-w) % divisor
        # left, right, top, bottom (F.pad order for the last two dims)
        self.pad = (pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2)
        self.shape_hw = (h, w)

    def pad_tensor(self, *xs: torch.Tensor) -> list[torch.Tensor]:
        return [F.pad(x, self.pad, mode="replicate") for x in xs]

    def unpad(self, x: torch.Tensor) -> torch.Tensor:
        """Crop a B,C,H',W' tensor of the padded size back to the original H,W."""
        left, _, top, _ = self.pad
        h, w = self.shape_hw
        return x[..., top:top + h, left:left + w]
