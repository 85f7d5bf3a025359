"""Test-time input scale: run a model on the pair resized by a factor s and answer at the pair's own size.

Both views are resized by the same s (the right view from its own, possibly smaller, size), the model runs there,
and every disparity map of its `Prediction` is resized back to H,W and divided by s, so callers see full-resolution
left pixels as the model contract says. s < 1 trades sub-pixel precision for context and speed (a 700 px pair
seen at a training-sized 350 px); s > 1 puts the model's grid on finer image pixels. The disparity a network can
represent grows to max_disp / s.

A disparity budget (config `scale_budget_px` T > 0) makes s conditional: a coarse pass at COARSE_SCALE estimates
the pair's disparities, and s is used only where s times their 99th percentile stays within T px — an enlarged
pair whose disparities would leave the network's range runs at its own size instead (`budget_scale`; decided on
held-out synthetic pairs, README "Test-time input scale").
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Callable

import torch
import torch.nn.functional as F

from ivf.errors import UserError
from ivf.prediction import IterationRecord, Prediction

MIN_SIDE = 32  # the smallest side a resized view may have
COARSE_SCALE = 0.5  # the budget's coarse pass runs on the pair at this scale
COARSE_QUANTILE = 0.99  # of its disparity map: the pair's "largest" disparity, robust to a few outliers


def check_input_scale(scale: float) -> None:
    """A clear error for a scale that is not a finite factor in (0, 4]."""
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and 0 < scale <= 4):
        raise UserError(f"input_scale must be a factor in (0, 4] (1 = the pair's own size), got {scale!r}")


def check_scale_budget(budget_px: float) -> None:
    """A clear error for a budget that is not 0 (off) or a positive number of pixels."""
    if not (isinstance(budget_px, (int, float)) and math.isfinite(budget_px) and budget_px >= 0):
        raise UserError(f"scale_budget_px must be 0 (off) or a positive disparity in px, got {budget_px!r}")


def coarse_disparity_px(disp: torch.Tensor) -> float:
    """B,1,H,W disparity of the coarse pass (the pair's px) -> the largest per-item 99th percentile, px."""
    flat = disp.detach().float().flatten(1)  # B,H·W
    return float(torch.quantile(flat, COARSE_QUANTILE, dim=1).max())


def budget_on(scale: float, budget_px: float) -> bool:
    """Whether a config's `input_scale` is conditional on a disparity budget (a coarse pass decides it)."""
    return scale != 1 and budget_px > 0


def budget_scale(scale: float, budget_px: float, coarse_px: float) -> float:
    """`scale` when the pair's coarse disparity (px) times it stays within the budget, else 1 (budget 0: off)."""
    if not budget_on(scale, budget_px) or scale * coarse_px <= budget_px:
        return scale
    return 1.0


def scaled_size(hw: tuple[int, int], scale: float, min_side: int = MIN_SIDE) -> tuple[int, int]:
    """(h, w) times `scale`, rounded, with a clear error below `min_side` pixels."""
    h, w = (max(1, round(n * scale)) for n in hw)
    if min(h, w) < min_side:
        raise UserError(f"input_scale {scale:g} makes the {hw[1]}x{hw[0]} view {w}x{h}: below {min_side} px; "
                        "choose a larger input_scale")
    return h, w


def resize_view(img: torch.Tensor, scale: float, min_side: int = MIN_SIDE) -> torch.Tensor:
    """B,C,h,w image -> B,C,round(h·s),round(w·s), bilinear with antialiasing (area-like when shrinking).

    min_side: the smallest side allowed (the right view, smaller by its rig's factor k, may go below the left's)."""
    size = scaled_size(tuple(img.shape[-2:]), scale, min_side)
    return F.interpolate(img.float(), size=size, mode="bilinear", align_corners=False, antialias=scale < 1)


def resize_views(left: torch.Tensor, right: torch.Tensor, left_degraded: torch.Tensor | None, scale: float
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The three views a model takes, resized by `scale`: left and I_L' at least MIN_SIDE px, the right view
    from its own (possibly k-times smaller) size without that floor."""
    return (resize_view(left, scale), resize_view(right, scale, min_side=1),
            None if left_degraded is None else resize_view(left_degraded, scale))


def disparity_back(disp: torch.Tensor | None, hw: tuple[int, int], scale: float) -> torch.Tensor | None:
    """B,1,h,w disparity at the scaled size (its px) -> B,1,H,W in the pair's own pixels."""
    if disp is None:
        return None
    out = F.interpolate(disp.float(), size=hw, mode="bilinear", align_corners=False)
    return out / scale


def map_back(values: torch.Tensor | None, hw: tuple[int, int]) -> torch.Tensor | None:
    """B,C,h,w map of a dimensionless quantity (confidence) -> B,C,H,W."""
    if values is None:
        return None
    return F.interpolate(values.float(), size=hw, mode="bilinear", align_corners=False)


def record_back(rec: IterationRecord, hw: tuple[int, int], scale: float) -> IterationRecord:
    """An iteration record at the scaled size -> the pair's size (peaks stay on their grid, in the pair's px)."""
    return replace(rec, disp_cat=disparity_back(rec.disp_cat, hw, scale),
                   disp_cor=disparity_back(rec.disp_cor, hw, scale),
                   disp_ref=disparity_back(rec.disp_ref, hw, scale),
                   peaks=None if rec.peaks is None else rec.peaks / scale)


def prediction_back(pred: Prediction, hw: tuple[int, int], scale: float) -> Prediction:
    """Every map of `pred` (made at the scaled size) at the pair's size H,W, disparities in the pair's px.

    The volumes stay on their grid: one level and one volume pixel are volume_scale / s of the pair's pixels, and
    the padding origin is divided by s likewise, so `Prediction.cost_at` keeps taking the pair's pixels."""
    pred.disparity = disparity_back(pred.disparity, hw, scale)
    pred.disp_init = disparity_back(pred.disp_init, hw, scale)
    pred.disp_cat_seq = [disparity_back(d, hw, scale) for d in pred.disp_cat_seq]
    pred.disp_cor_seq = [disparity_back(d, hw, scale) for d in pred.disp_cor_seq]
    pred.disp_refine_seq = [disparity_back(d, hw, scale) for d in pred.disp_refine_seq]
    pred.confidence = map_back(pred.confidence, hw)
    if pred.trace is not None:
        pred.trace = [record_back(r, hw, scale) for r in pred.trace]
    pred.volume_scale = pred.volume_scale / scale
    pred.volume_origin = (pred.volume_origin[0] / scale, pred.volume_origin[1] / scale)
    pred.input_scale = pred.input_scale * scale
    return pred


def run_at_scale(run: Callable[..., Prediction], scale: float, left: torch.Tensor, right: torch.Tensor, *,
                 left_degraded: torch.Tensor | None = None,
                 on_iteration: Callable[[IterationRecord], None] | None = None, **kwargs) -> Prediction:
    """`run(left, right, left_degraded=..., on_iteration=..., **kwargs)` on the views resized by `scale`.

    left: B,3,H,W; right: B,C,h,w as given; the result (and every record passed to `on_iteration`) is at H,W."""
    check_input_scale(scale)
    hw = tuple(left.shape[-2:])
    callback = None if on_iteration is None else (lambda rec: on_iteration(record_back(rec, hw, scale)))
    left_s, right_s, ld_s = resize_views(left, right, left_degraded, scale)
    pred = run(left_s, right_s, left_degraded=ld_s, on_iteration=callback, **kwargs)
    return prediction_back(pred, hw, scale)
