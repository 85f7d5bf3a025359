"""Upsampling of low-resolution disparities to full resolution."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def convex_upsample(disp: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """RAFT convex upsampling: each full-res pixel is a softmax-weighted mix of its parent's 3x3 neighbours.

    disp: B,1,h,w (low-res pixel units); mask: B,9*f*f,h,w (RAFT's channel order: neighbour-major)
    -> B,1,h*f,w*f in full-resolution pixels. Written with pixel_shuffle instead of RAFT's 7-D permute
    (same result, no large strided copies).
    """
    b, _, h, w = disp.shape
    weights = torch.softmax(mask.float().view(b, 9, factor * factor, h, w), dim=1)  # B,9,f*f,h,w
    neighbours = F.unfold(factor * disp.float(), 3, padding=1).view(b, 9, 1, h, w)  # B,9,1,h,w
    return F.pixel_shuffle((weights * neighbours).sum(1), factor)  # B,1,H,W


def context_upsample(disp: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """IGEV's context upsampling. disp: B,1,h,w already scaled to full-res pixels; weights: B,9,H,W
    softmax-normalised superpixel weights -> B,1,H,W (3x3 neighbourhood of the nearest parent)."""
    b, _, h, w = disp.shape
    big_h, big_w = weights.shape[-2:]
    unf = F.unfold(disp.float(), 3, padding=1).view(b, 9, h, w)
    unf = F.interpolate(unf, (big_h, big_w), mode="nearest")
    return (unf * weights.float()).sum(1, keepdim=True)


def soft_argmin(logits: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """Expected level under softmax(logits) along `dim` (levels 0..D-1): B,D,h,w -> B,1,h,w."""
    prob = torch.softmax(logits.float(), dim=dim)
    levels = torch.arange(logits.shape[dim], device=logits.device, dtype=prob.dtype)
    shape = [1] * logits.dim()
    shape[dim] = -1
    return (prob * levels.view(shape)).sum(dim, keepdim=True)
