"""Per-pixel confidence of a disparity estimate, from the distributions the networks already compute and the
texture of the left view.

Networks: the probability mass a matching distribution (softmax over the disparity levels) puts within one level
of the final estimate ("support"), times the left view's texture support (`texture`: local grey-level standard
deviation over 17 x 17 px, divided by 2 grey levels, clamped to 1). IGEV and IVF use their regularised
concatenation volume (the GEV classifier, C_cat), MC-Stereo(+A) its correlation volume, the only one it has.
Chosen on the 48 + 48 held-out synthetic scenes (plain and `--style real`; tools/confidence_definitions.py, k = 1
and 4 grey, mean AUSE px, the 30,000-step weights; rule fixed before the run): this family at r = 1, window 17,
sigma 2 had the lowest mean AUSE over ivf, igev and mc on both sets among the definitions that are lower inside a
textureless square (tests/test_confidence.py), 1.704 against 1.733 for the definition shipped before (the
geometric mean of the C_cat and C_cor supports, which with these weights is not lower there). The volumes alone
cannot see a textureless surface: the networks fill it in, confidently. A repetitive surface has several peaks
(mass split); a depth edge a split regularised volume.
SGBM: a left-right consistency check (ivf.models.sgbm).

All confidences are B,1,H,W in [0, 1] at the full resolution of the left image, computed once after the last
iteration (no gradient).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def window_mass(prob: torch.Tensor, disp_levels: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """Mass of `prob` (B,D,h,w over levels 0..D-1, sums to 1) within `radius` levels of `disp_levels` (B,1,h,w),
    with a linear ramp at the window's edges so the mass varies smoothly with the estimate -> B,1,h,w."""
    levels = torch.arange(prob.shape[1], device=prob.device, dtype=prob.dtype).view(1, -1, 1, 1)  # 1,D,1,1
    weight = (radius + 1.0 - (levels - disp_levels).abs()).clamp(0.0, 1.0)  # B,D,h,w
    return (prob * weight).sum(1, keepdim=True).clamp(0.0, 1.0)


def to_full_resolution(conf: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """B,1,h,w -> B,1,H,W (bilinear), clamped to [0, 1]."""
    if tuple(conf.shape[-2:]) != tuple(size):
        conf = F.interpolate(conf, size=size, mode="bilinear", align_corners=False)
    return conf.clamp(0.0, 1.0)


@torch.no_grad()
def support_confidence(logits: torch.Tensor, disp_px: torch.Tensor, stride: int, radius: float = 1.0
                       ) -> torch.Tensor:
    """Confidence of a full-resolution estimate disp_px (B,1,H,W, px) from matching logits (B,D,h,w over
    levels of `stride` px on the padded 1/stride grid of the same padded image) -> B,1,H,W in [0, 1]."""
    prob = torch.softmax(logits.float(), dim=1)  # B,D,h,w
    h, w = prob.shape[-2:]
    disp_levels = F.interpolate(disp_px.float(), size=(h, w), mode="area") / stride  # B,1,h,w
    return to_full_resolution(window_mass(prob, disp_levels, radius), tuple(disp_px.shape[-2:]))


def box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    """Mean over the window x window box around each pixel, borders averaging only the pixels inside: B,C,H,W ->
    B,C,H,W. Separable (a column pass, then a row pass): the same means as one 2-D pool at 2k instead of k^2 reads."""
    k = window // 2
    x = F.avg_pool2d(x, (window, 1), stride=1, padding=(k, 0), count_include_pad=False)
    return F.avg_pool2d(x, (1, window), stride=1, padding=(0, k), count_include_pad=False)


TEXTURE_WINDOW, TEXTURE_SIGMA = 17, 2.0  # px, grey levels (chosen as the module docstring says)


def texture(left: torch.Tensor, window: int = TEXTURE_WINDOW, sigma: float = TEXTURE_SIGMA) -> torch.Tensor:
    """Texture support of the left view: its local grey-level standard deviation over a window x window box
    (0..255 scale), divided by `sigma` and clamped to [0, 1]. left: B,3,H,W 0..255 -> B,1,H,W. A surface without
    texture above `sigma` (the level of sensor noise on a plain wall) cannot be matched whatever a volume says."""
    grey = left.float().mean(1, keepdim=True)  # B,1,H,W
    mean, mean_sq = box_mean(torch.cat((grey, grey * grey), 1), window).split(1, 1)  # B,1,H,W each
    var = (mean_sq - mean * mean).clamp_min(0.0)
    return (var.sqrt() / sigma).clamp(0.0, 1.0)


@torch.no_grad()
def with_texture(support: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
    """A network's support confidence (B,1,H,W) times the texture support of its left view (B,3,H,W 0..255)."""
    return support * texture(left)
