"""Upsampling of low-resolution disparities to full resolution."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def convex_upsample(disp: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """RAFT convex upsampling: each full-res pixel is a softmax-weighted mix of its parent's 3x3 neighbours.

    disp: B,1,h,w (low-res pixel units); mask: B,9*f*f,h,w (RAFT's channel order: neighbour-major)
    -> B,1,h*f,w*f in full-resolution pixels, computed in at least fp32. Written with pixel_shuffle instead of
    RAFT's 7-D permute (same result, no large strided copies), and with its backward written out
    (`_ConvexUpsample`): the same gradients as autograd's through `convex_upsample_autograd`, in fewer passes
    over the B,9,f*f,h,w weights (every iteration of every branch calls it in training).
    """
    return _ConvexUpsample.apply(disp, mask, factor)


def convex_upsample_autograd(disp: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """`convex_upsample` left to autograd: the reference its backward is checked and timed against."""
    weights, neighbours = _convex_parts(disp, mask, factor)
    return F.pixel_shuffle((weights * neighbours).sum(1), factor)  # B,1,H,W


def _convex_parts(disp: torch.Tensor, mask: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The softmax weights B,9,f*f,h,w and the parent's scaled 3x3 neighbours B,9,1,h,w, in >= fp32."""
    b, _, h, w = disp.shape
    dtype = torch.promote_types(mask.dtype, torch.float32)
    weights = torch.softmax(mask.to(dtype).view(b, 9, factor * factor, h, w), dim=1)  # B,9,f*f,h,w
    neighbours = F.unfold(factor * disp.to(dtype), 3, padding=1).view(b, 9, 1, h, w)  # B,9,1,h,w
    return weights, neighbours


class _ConvexUpsample(torch.autograd.Function):
    """out = sum_k w_k n_k with w = softmax(m), so with g = d loss / d out:
    d/dn_k = w_k g summed over the f*f children, d/dm_k = w_k (n_k - out) g."""

    @staticmethod
    def forward(ctx, disp: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
        weights, neighbours = _convex_parts(disp, mask, factor)
        out = (weights * neighbours).sum(1)  # B,f*f,h,w
        ctx.save_for_backward(weights, neighbours, out)
        ctx.factor, ctx.dtypes = factor, (disp.dtype, mask.dtype)
        return F.pixel_shuffle(out, factor)  # B,1,H,W

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        weights, neighbours, out = ctx.saved_tensors
        b, _, ff, h, w = weights.shape
        wg = weights * F.pixel_unshuffle(grad.to(weights.dtype), ctx.factor).unsqueeze(1)  # B,9,f*f,h,w
        grad_disp = ctx.factor * F.fold(wg.sum(2).view(b, 9, h * w), (h, w), 3, padding=1)  # B,1,h,w
        grad_mask = wg.mul_(neighbours - out.unsqueeze(1)).view(b, 9 * ff, h, w)  # B,9*f*f,h,w
        return grad_disp.to(ctx.dtypes[0]), grad_mask.to(ctx.dtypes[1]), None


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
