"""The one return type of every model (DESIGN §5.4, contract).

Disparities are positive, left-view, in pixels of the left image's full resolution (x_right = x_left - d).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class IterationRecord:
    """One refinement iteration (1-based). Tensors are detached, on the CPU, float32.

    A GRU iteration carries disp_cat and/or disp_cor; a step of the sub-pixel refiner (config `refine`, after the
    last GRU iteration) carries only disp_ref, its iteration numbers going on from the GRUs' (iters + 1, …) with
    phase 0.
    disp_cat: B,1,H,W  GRU2 / IGEV disparity after this iteration (None for MC-Stereo)
    disp_cor: B,1,H,W  GRU1 / MC-Stereo soft-argmax disparity (None for IGEV)
    disp_ref: B,1,H,W  the refiner's disparity after this step (None for GRU iterations)
    peaks: B,K,H/s,W/s  multi-peak centres used by GRU1 in this iteration, full-resolution pixels
    peak_weights: B,K,H/s,W/s  softmax mass of each peak's window after the update
    radius: search radius of the lookup, in volume (1/s) levels
    phase: 1 or 2 for IVF (phase 2 = GRU1's cost feeds GRU2); 0 for models without phases
    """

    iteration: int
    phase: int
    disp_cat: torch.Tensor | None = None
    disp_cor: torch.Tensor | None = None
    peaks: torch.Tensor | None = None
    peak_weights: torch.Tensor | None = None
    radius: int | None = None
    disp_ref: torch.Tensor | None = None

    @property
    def is_refiner(self) -> bool:
        """Whether this record is a step of the sub-pixel refiner rather than a GRU iteration."""
        return self.disp_ref is not None


@dataclass
class CostCurve:
    """A matching-cost distribution at one pixel: probabilities over candidate disparities (full-res px)."""

    disparities: np.ndarray  # D
    probabilities: np.ndarray  # D, sums to 1


@dataclass
class Prediction:
    """disparity: B,1,H,W final disparity (GRU2's for IVF).

    disp_init: B,1,H,W initial disparity from the concatenation volume (IGEV, IVF; training loss) or None.
    disp_cat_seq / disp_cor_seq: full-resolution per-iteration predictions used by the losses; filled in
      training mode (every iteration) and holds only the last one in eval mode.
    disp_refine_seq: the refiner's output after each of its steps (config `refine`; empty without it), the
      last one being `disparity`; every step in training mode, the last one in eval mode.
    trace: per-iteration records when forward(..., trace=True), else None.
    volumes: when traced, 1/s-resolution log-probabilities {"cor": B,D,h,w, "cat": B,D,h,w} for cost_at.
    volume_scale: pixels of the full-resolution image per volume level and per volume pixel (4 or 8; the stride
      over config `input_scale` when the model ran on a resized pair).
    volume_origin: padding offset (full-res px) of the image inside the volumes' padded grid.
    input_scale: the factor the pair was resized by for this run (1 = as given; config `input_scale`, or 1 where
      its disparity budget kept the pair at its size): pass it to `cost_volumes(..., scale=)` for the same grid.
    confidence: B,1,H,W in [0, 1] — how far the estimate can be trusted (ivf.nn.confidence: the matching
      distribution's mass within one level of the estimate for the networks, left-right consistency for
      SGBM); computed in eval mode, None in training mode.
    """

    disparity: torch.Tensor
    disp_init: torch.Tensor | None = None
    disp_cat_seq: list[torch.Tensor] = field(default_factory=list)
    disp_cor_seq: list[torch.Tensor] = field(default_factory=list)
    disp_refine_seq: list[torch.Tensor] = field(default_factory=list)
    trace: list[IterationRecord] | None = None
    volumes: dict[str, torch.Tensor] | None = None
    volume_scale: float = 4
    volume_origin: tuple[float, float] = (0, 0)  # (x, y) of the image's pixel 0 inside the padded volume grid
    confidence: torch.Tensor | None = None
    input_scale: float = 1.0

    def cost_at(self, x: int, y: int, batch: int = 0) -> dict[str, CostCurve]:
        """Cost distributions of each traced volume at full-resolution pixel (x, y), without re-running.

        Returns {"cor": CostCurve, "cat": CostCurve} (the volumes the model has). Candidate disparities are
        in full-resolution pixels (level index times the volume scale).
        """
        if not self.volumes:
            raise ValueError("this prediction has no volumes: run forward(..., trace=True)")
        h_full, w_full = self.disparity.shape[-2:]
        if not (0 <= x < w_full and 0 <= y < h_full):
            raise ValueError(f"pixel ({x}, {y}) is outside the {w_full}x{h_full} image")
        return {name: curve_at(logp, x, y, self.volume_scale, self.volume_origin, batch)
                for name, logp in self.volumes.items()}


def volume_cell(x: int, y: int, scale: float, origin: tuple[float, float], hw: tuple[int, int]) -> tuple[int, int]:
    """Full-resolution pixel (x, y) -> (column, row) of its cell in a padded 1/scale volume grid of size hw."""
    ox, oy = origin
    return min(int((x + ox) // scale), hw[1] - 1), min(int((y + oy) // scale), hw[0] - 1)


def curve_at(logits: torch.Tensor, x: int, y: int, scale: float, origin: tuple[float, float] = (0, 0),
             batch: int = 0) -> CostCurve:
    """The distribution of a B,D,h,w volume (logits or log-probabilities) at full-resolution pixel (x, y).

    Candidate disparities are in full-resolution pixels (level index times `scale`)."""
    _, d, h, w = logits.shape
    xs, ys = volume_cell(x, y, scale, origin, (h, w))
    p = torch.softmax(logits[batch, :, ys, xs].double(), dim=0)  # D, sums to 1
    return CostCurve(disparities=np.arange(d, dtype=np.float32) * scale, probabilities=p.numpy().astype(np.float32))
