"""Convolution blocks with the official IGEV/RAFT parameter names (`conv`, `bn`, `norm1`, ...)."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class CPUSafeConvTranspose3d(nn.ConvTranspose3d):
    """A ConvTranspose3d that leaves CPU autocast for an input with a spatial size of 1 (the hourglass's coarsest
    volume under small crops): there torch 2.14's oneDNN bf16 kernel, on a CPU with bf16 hardware (AVX512-BF16),
    gives NaN weight gradients at batch 1 and hangs at batch 2. Such inputs are tiny; the rest stays bf16."""

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu") and min(x.shape[2:]) == 1:
            with torch.autocast("cpu", enabled=False):
                return super().forward(x.float(), output_size)
        return super().forward(x, output_size)


def _conv(in_ch: int, out_ch: int, *, deconv: bool, is_3d: bool, **kw) -> nn.Module:
    if is_3d:
        return (CPUSafeConvTranspose3d if deconv else nn.Conv3d)(in_ch, out_ch, bias=False, **kw)
    return (nn.ConvTranspose2d if deconv else nn.Conv2d)(in_ch, out_ch, bias=False, **kw)


class BasicConv(nn.Module):
    """conv (no bias) -> norm -> LeakyReLU(0.01).

    norm="bn": BatchNorm, created even when `bn=False` (the official checkpoints hold it, unused);
    norm="in": InstanceNorm without affine parameters (IGEV's BasicConv_IN).
    """

    def __init__(self, in_ch: int, out_ch: int, deconv: bool = False, is_3d: bool = False, bn: bool = True,
                 relu: bool = True, norm: str = "bn", **kw):
        super().__init__()
        self.use_norm = bn
        self.relu = relu
        self.conv = _conv(in_ch, out_ch, deconv=deconv, is_3d=is_3d, **kw)
        if norm == "bn":
            self.bn = (nn.BatchNorm3d if is_3d else nn.BatchNorm2d)(out_ch)
        elif norm == "in":
            self.IN = (nn.InstanceNorm3d if is_3d else nn.InstanceNorm2d)(out_ch)
        else:
            raise ValueError(f"unknown norm {norm!r}")
        self.norm_kind = norm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        if self.use_norm:
            x = self.bn(x) if self.norm_kind == "bn" else self.IN(x)
        if self.relu:
            x = F.leaky_relu(x, 0.01)
        return x


class Conv2x(nn.Module):
    """Stride-2 conv (or 4x4 transposed conv) to `out_ch`, concat with a skip, then a 3x3 conv (IGEV Conv2x)."""

    def __init__(self, in_ch: int, out_ch: int, deconv: bool = False, is_3d: bool = False, norm: str = "bn"):
        super().__init__()
        kernel = 4 if deconv else 3
        self.conv1 = BasicConv(in_ch, out_ch, deconv, is_3d, norm=norm, kernel_size=kernel, stride=2, padding=1)
        self.conv2 = BasicConv(out_ch * 2, out_ch * 2, False, is_3d, norm=norm, kernel_size=3, stride=1, padding=1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        if x.shape[-2:] != skip.shape[-2:]:
            x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
        return self.conv2(torch.cat((x, skip), 1))


def norm_layer(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "instance":
        return nn.InstanceNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(num_groups=max(1, channels // 8), num_channels=channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}")


class ResidualBlock(nn.Module):
    """RAFT's residual block; `norm3` is the downsample branch's norm, registered under both names."""

    def __init__(self, in_ch: int, out_ch: int, norm: str = "batch", stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1)
        self.norm1 = norm_layer(norm, out_ch)
        self.norm2 = norm_layer(norm, out_ch)
        self.downsample = None
        if stride != 1 or in_ch != out_ch:
            self.norm3 = norm_layer(norm, out_ch)
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride), self.norm3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        y = F.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu(x + y)


class FeatureAtt(nn.Module):
    """Image-guided gating of a cost volume: cv * sigmoid(conv(feat)), broadcast over disparity."""

    def __init__(self, cv_ch: int, feat_ch: int):
        super().__init__()
        self.feat_att = nn.Sequential(
            BasicConv(feat_ch, feat_ch // 2, kernel_size=1, stride=1, padding=0),
            nn.Conv2d(feat_ch // 2, cv_ch, 1),
        )

    def forward(self, cv: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        att = self.feat_att(feat).unsqueeze(2)  # B,C,1,H,W
        return torch.sigmoid(att) * cv


def _conv3d(in_ch: int, out_ch: int, stride: int = 1, kernel: int = 3) -> BasicConv:
    return BasicConv(in_ch, out_ch, is_3d=True, kernel_size=kernel, stride=stride, padding=kernel // 2)


class Hourglass(nn.Module):
    """IGEV's 3D hourglass with feature attention at each scale; output has `out_ch` channels, no residual.

    `guide_ch` = channels of the image features at 1/(2s), 1/(4s), 1/(8s) (s = volume stride).
    """

    def __init__(self, c: int, guide_ch: tuple[int, int, int], out_ch: int = 8):
        super().__init__()
        g8, g16, g32 = guide_ch
        self.conv1 = nn.Sequential(_conv3d(c, 2 * c, 2), _conv3d(2 * c, 2 * c))
        self.conv2 = nn.Sequential(_conv3d(2 * c, 4 * c, 2), _conv3d(4 * c, 4 * c))
        self.conv3 = nn.Sequential(_conv3d(4 * c, 6 * c, 2), _conv3d(6 * c, 6 * c))
        up = dict(deconv=True, is_3d=True, kernel_size=4, stride=2, padding=1)
        self.conv3_up = BasicConv(6 * c, 4 * c, **up)
        self.conv2_up = BasicConv(4 * c, 2 * c, **up)
        self.conv1_up = BasicConv(2 * c, out_ch, bn=False, relu=False, **up)
        self.agg_0 = nn.Sequential(_conv3d(8 * c, 4 * c, kernel=1), _conv3d(4 * c, 4 * c), _conv3d(4 * c, 4 * c))
        self.agg_1 = nn.Sequential(_conv3d(4 * c, 2 * c, kernel=1), _conv3d(2 * c, 2 * c), _conv3d(2 * c, 2 * c))
        self.feature_att_8 = FeatureAtt(2 * c, g8)
        self.feature_att_16 = FeatureAtt(4 * c, g16)
        self.feature_att_32 = FeatureAtt(6 * c, g32)
        self.feature_att_up_16 = FeatureAtt(4 * c, g16)
        self.feature_att_up_8 = FeatureAtt(2 * c, g8)

    def forward(self, x: torch.Tensor, guides: list[torch.Tensor]) -> torch.Tensor:
        """x: B,c,D,h,w; guides: [B,g8,h/2,w/2, B,g16,h/4,w/4, B,g32,h/8,w/8] -> B,out,D,h,w."""
        f8, f16, f32 = guides
        conv1 = self.feature_att_8(self.conv1(x), f8)  # B,2c,D/2,h/2,w/2
        conv2 = self.feature_att_16(self.conv2(conv1), f16)  # B,4c,D/4,h/4,w/4
        conv3 = self.feature_att_32(self.conv3(conv2), f32)  # B,6c,D/8,h/8,w/8
        conv2 = self.agg_0(torch.cat((self.conv3_up(conv3), conv2), 1))
        conv2 = self.feature_att_up_16(conv2, f16)
        conv1 = self.agg_1(torch.cat((self.conv2_up(conv2), conv1), 1))
        conv1 = self.feature_att_up_8(conv1, f8)
        return self.conv1_up(conv1)  # B,out,D,h,w


class CPUDepthwiseConv2d(nn.Conv2d):
    """A large-kernel depthwise Conv2d that runs in fp32 under CPU autocast, elsewhere as it is.

    oneDNN's bf16 backward of ConvNeXt's 7x7 depthwise convolutions is slower than its fp32 one (first stage:
    98.6 ms bf16 vs 33.6 ms fp32 per training step of ivf small, 1 thread: benchmarks/train_step.py
    --depthwise both --profile), so a bf16 CPU training step is faster with these in fp32; MobileNet's 3x3
    ones are not."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            with torch.autocast("cpu", enabled=False):
                return super().forward(x.float())
        return super().forward(x)


def depthwise_fp32_on_cpu(model: nn.Module, min_kernel: int = 5) -> int:
    """Turn every depthwise nn.Conv2d of `model` (timm's included) with a kernel of at least `min_kernel` into a
    CPUDepthwiseConv2d in place: same parameters and state-dict keys; returns how many."""
    n = 0
    for m in model.modules():
        if (type(m) is nn.Conv2d and m.groups > 1 and m.groups == m.in_channels
                and min(m.kernel_size) >= min_kernel):
            m.__class__ = CPUDepthwiseConv2d
            n += 1
    return n
