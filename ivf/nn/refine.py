"""Sub-pixel refinement of a full-resolution disparity on a finer grid than the GRUs' (issue 14).

The small networks iterate on the 1/8 grid, where one volume level is 8 px and the context features are coarse;
their median error on clean pairs stays about twice SGBM's. The refiner works at 1/s (s = 2 or 4) with its own
light features of both views: around the current disparity it reads the right view's features at 2r+1 offsets
(one level = s px), and a dilated residual head turns that local matching profile, the left view's features and
the disparity into a residual at 1/s, convex-upsampled to full resolution (edge-aware, RAFT's masks) and added to
the disparity. `steps` rounds share the weights, each starting from the last one's output. The residual conv
starts at zero, so a refiner added to finished weights (a warm start) begins as the identity.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ivf.nn.upsampling import convex_upsample


def _conv(in_ch: int, out_ch: int, stride: int = 1, dilation: int = 1) -> nn.Conv2d:
    return nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=dilation, dilation=dilation)


class _Residual(nn.Module):
    def __init__(self, ch: int, dilation: int):
        super().__init__()
        self.conv1, self.conv2 = _conv(ch, ch, dilation=dilation), _conv(ch, ch, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(x + self.conv2(F.leaky_relu(self.conv1(x), 0.2)), 0.2)


def warp_correlation(fl: torch.Tensor, fr: torch.Tensor, disp: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean feature product of left and right at x - (disp + o), o = -radius..radius (grid units; bilinear,
    zero outside the right view). fl, fr: B,C,h,w; disp: B,1,h,w -> B,2r+1,h,w."""
    b, c, h, w = fl.shape
    taps = 2 * radius + 1
    offsets = torch.arange(-radius, radius + 1, device=fl.device, dtype=disp.dtype).view(1, taps, 1, 1)
    xs = torch.arange(w, device=fl.device, dtype=disp.dtype).view(1, 1, 1, w) - (disp + offsets)  # B,T,h,w
    ys = torch.arange(h, device=fl.device, dtype=disp.dtype).view(1, 1, h, 1).expand_as(xs)
    grid = torch.stack((2 * xs / max(w - 1, 1) - 1, 2 * ys / max(h - 1, 1) - 1), -1)  # B,T,h,w,2
    warped = F.grid_sample(fr.repeat_interleave(taps, 0), grid.view(b * taps, h, w, 2), align_corners=True)
    return (fl.repeat_interleave(taps, 0) * warped).mean(1).view(b, taps, h, w)  # B,T,h,w


class DisparityRefiner(nn.Module):
    """stride s (2 or 4), steps, feat_ch, hidden, radius: ivf.models.configs.RefineConfig."""

    def __init__(self, stride: int, steps: int, feat_ch: int, hidden: int, radius: int, max_disp: int):
        super().__init__()
        if stride not in (2, 4):
            raise ValueError(f"refine stride must be 2 or 4, got {stride}")
        self.stride, self.steps, self.radius, self.max_disp = stride, steps, radius, max_disp
        mid = max(feat_ch // 2, 8)
        layers = [_conv(3, mid if stride == 4 else feat_ch, stride=2)]
        if stride == 4:
            layers += [nn.InstanceNorm2d(mid), nn.LeakyReLU(0.2), _conv(mid, feat_ch, stride=2)]
        layers += [nn.InstanceNorm2d(feat_ch), nn.LeakyReLU(0.2), _conv(feat_ch, feat_ch), nn.InstanceNorm2d(feat_ch)]
        self.features = nn.Sequential(*layers)
        taps = 2 * radius + 1
        self.head = nn.Sequential(_conv(taps + feat_ch + 1, hidden), nn.LeakyReLU(0.2),
                                  *[_Residual(hidden, d) for d in (1, 2, 4, 1)])
        self.delta = _conv(hidden, 1)
        nn.init.zeros_(self.delta.weight)
        nn.init.zeros_(self.delta.bias)
        self.mask = nn.Conv2d(hidden, 9 * stride * stride, 1)

    def forward(self, left: torch.Tensor, right: torch.Tensor, disp: torch.Tensor) -> list[torch.Tensor]:
        """left, right: B,3,H,W normalised (the right view aligned to the left's size); disp: B,1,H,W full-res px
        (H, W multiples of the stride) -> the refined B,1,H,W after each step."""
        s = self.stride
        fl, fr = self.features(torch.cat((left, right), 0)).float().chunk(2)  # B,C,H/s,W/s each
        out = []
        for _ in range(self.steps):
            disp = disp.detach()
            low = F.avg_pool2d(disp.float(), s) / s  # B,1,H/s,W/s (grid units)
            with torch.autocast(device_type=left.device.type, enabled=False):
                corr = warp_correlation(fl, fr, low, self.radius)  # B,2r+1,H/s,W/s
            x = self.head(torch.cat((corr, fl, low * (s / self.max_disp)), 1))  # B,hidden,H/s,W/s
            delta, mask = self.delta(x).float(), self.mask(x).float()  # B,1 / B,9*s*s,H/s,W/s
            disp = disp + convex_upsample(delta, mask, s)  # B,1,H,W
            out.append(disp)
        return out
