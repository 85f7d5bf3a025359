"""The paper's training losses (DESIGN §2): IGEV's (smooth-L1 on the initial disparity + L1 sequence on
GRU2), MC-Stereo's (L1 sequence on the multi-peak soft-argmax) and IVF's (the sum of both)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ivf.prediction import Prediction


def valid_mask(gt: torch.Tensor, valid: torch.Tensor | None, max_disp: float = 192) -> torch.Tensor:
    """B,1,H,W bool: finite GT with 0 <= gt < max_disp, and the dataset's own validity."""
    mask = torch.isfinite(gt) & (gt >= 0) & (gt < max_disp)
    if valid is not None:
        mask = mask & valid.bool()
    return mask


def sequence_loss(preds: list[torch.Tensor], gt: torch.Tensor, mask: torch.Tensor, gamma: float = 0.9) -> torch.Tensor:
    """Sum_i w_i mean|d_i - gt| with w_i = gamma'^(N-1-i), gamma' = gamma^(15/(N-1)) (RAFT/IGEV)."""
    n = len(preds)
    if n == 0:
        raise ValueError("no predictions: run the model in training mode")
    g = gamma ** (15 / (n - 1)) if n > 1 else 1.0
    gt0 = torch.where(mask, gt, torch.zeros_like(gt))
    total = gt.new_zeros(())
    denom = mask.sum().clamp_min(1)
    for i, d in enumerate(preds):
        err = (d.float() - gt0).abs() * mask
        total = total + g ** (n - 1 - i) * err.sum() / denom
    return total


def init_loss(init: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    gt0 = torch.where(mask, gt, torch.zeros_like(gt))
    err = F.smooth_l1_loss(init.float(), gt0, reduction="none") * mask
    return err.sum() / mask.sum().clamp_min(1)


def model_loss(model_name: str, pred: Prediction, gt: torch.Tensor, valid: torch.Tensor | None = None,
               max_disp: float = 192, gamma: float = 0.9, init_weight: float = 1.0
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """Loss of `pred` for model `model_name` ("ivf", "igev", "mc", "mc+a") and detached metrics.

    init_weight scales the smooth-L1 term on the initial disparity D^0 (ivf, igev; 1 is the papers' loss). A model
    with a refiner (config `refine`) adds the L1 sequence loss of the refiner's steps."""
    mask = valid_mask(gt, valid, max_disp)
    if model_name == "igev":
        loss = init_weight * init_loss(pred.disp_init, gt, mask) + sequence_loss(pred.disp_cat_seq, gt, mask, gamma)
    elif model_name in ("mc", "mc+a"):
        loss = sequence_loss(pred.disp_cor_seq, gt, mask, gamma)
    elif model_name == "ivf":
        loss = (sequence_loss(pred.disp_cor_seq, gt, mask, gamma) + init_weight * init_loss(pred.disp_init, gt, mask)
                + sequence_loss(pred.disp_cat_seq, gt, mask, gamma))
    else:
        raise ValueError(f"no loss for model {model_name!r}")
    if pred.disp_refine_seq:  # the refiner's steps (config `refine`), weighted as a sequence of their own
        loss = loss + sequence_loss(pred.disp_refine_seq, gt, mask, gamma)
    with torch.no_grad():
        err = (pred.disparity.float() - torch.where(mask, gt, torch.zeros_like(gt))).abs()[mask]
        n = max(err.numel(), 1)
        metrics = {"loss": float(loss.detach()), "epe": float(err.sum() / n),
                   "1px": float((err > 1).sum() / n), "3px": float((err > 3).sum() / n)}
    return loss, metrics
