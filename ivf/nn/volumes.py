"""Cost volumes over D disparity levels at the feature resolution (entries with x < d are zero)."""
from __future__ import annotations

import torch


def groupwise_correlation_volume(left: torch.Tensor, right: torch.Tensor, levels: int, groups: int) -> torch.Tensor:
    """IGEV's group-wise correlation: per group the mean of channel products.

    left, right: B,C,h,w (C divisible by groups) -> B,G,D,h,w with D = levels.
    """
    b, c, h, w = left.shape
    if c % groups:
        raise ValueError(f"{c} channels cannot be split into {groups} groups")
    vol = left.new_zeros(b, groups, levels, h, w)
    lg = left.view(b, groups, c // groups, h, w)
    rg = right.view(b, groups, c // groups, h, w)
    for d in range(min(levels, w)):
        if d == 0:
            vol[:, :, 0] = (lg * rg).mean(2)
        else:
            vol[:, :, d, :, d:] = (lg[..., d:] * rg[..., :-d]).mean(2)
    return vol  # B,G,D,h,w


def correlation_volume(left: torch.Tensor, right: torch.Tensor, levels: int) -> torch.Tensor:
    """Plain correlation (mean over channels of the products): B,C,h,w x2 -> B,1,D,h,w (MC-Stereo's)."""
    return groupwise_correlation_volume(left, right, levels, groups=1)


def all_pairs_correlation(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Row-wise all-pairs correlation (IGEV's, not scaled): B,C,h,w x2 -> B,W2,h,w indexed by right-image x."""
    return torch.einsum("bchw,bchv->bvhw", left, right)  # B,w(right),h,w(left)
