"""Linear sampling of volumes along one axis, the IGEV geometry lookup and MC's multi-peak pyramid lookup."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def sample_along(volume: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of `volume` along dim 2 at float positions, zero outside (grid_sample's
    zeros padding with align_corners=True).

    volume: B,C,L,h,w; pos: B,M,h,w (level units) -> B,C,M,h,w.
    """
    b, c, length, h, w = volume.shape
    padded = F.pad(volume, (0, 0, 0, 0, 1, 1))  # B,C,L+2,h,w: a zero on each side
    idx = pos + 1.0
    i0 = idx.floor()
    t = (idx - i0).unsqueeze(1).to(volume.dtype)
    i0 = i0.long()
    i1 = i0 + 1
    inside0 = ((i0 >= 0) & (i0 <= length + 1)).unsqueeze(1)
    inside1 = ((i1 >= 0) & (i1 <= length + 1)).unsqueeze(1)
    g0 = i0.clamp(0, length + 1).unsqueeze(1).expand(b, c, -1, h, w)
    g1 = i1.clamp(0, length + 1).unsqueeze(1).expand(b, c, -1, h, w)
    v0 = padded.gather(2, g0) * inside0
    v1 = padded.gather(2, g1) * inside1
    return v0 * (1 - t) + v1 * t  # B,C,M,h,w


def pool_levels(volume: torch.Tensor, num_levels: int) -> list[torch.Tensor]:
    """Pyramid by average pooling by 2 along dim 2: [B,C,L,h,w, B,C,L/2,h,w, ...]."""
    pyr = [volume]
    for _ in range(num_levels - 1):
        v = pyr[-1]
        b, c, length, h, w = v.shape
        v = F.avg_pool1d(v.permute(0, 1, 3, 4, 2).reshape(-1, 1, length), 2, 2)
        pyr.append(v.reshape(b, c, h, w, length // 2).permute(0, 1, 4, 2, 3).contiguous())
    return pyr


def offsets(radius: int, like: torch.Tensor) -> torch.Tensor:
    return torch.arange(-radius, radius + 1, device=like.device, dtype=like.dtype)  # 2r+1


class GeometryLookup:
    """IGEV's combined geometry encoding volume lookup, built once per forward.

    gev: B,G,D,h,w (geometry encoding volume); corr: B,W2,h,w (all-pairs correlation) or None for the
    GEV-only variant (IVF's GRU2). Lookup at disparity d (B,1,h,w, level units) gives per level
    [GEV taps (G*(2r+1), channel-major), corr taps (2r+1)] -> B,levels*(2r+1)*(G+1),h,w.
    """

    def __init__(self, gev: torch.Tensor, corr: torch.Tensor | None, radius: int = 4, num_levels: int = 2):
        self.radius = radius
        self.gev = pool_levels(gev, num_levels)
        self.corr = pool_levels(corr.unsqueeze(1), num_levels) if corr is not None else None

    @property
    def channels(self) -> int:
        g = self.gev[0].shape[1] + (1 if self.corr is not None else 0)
        return len(self.gev) * (2 * self.radius + 1) * g

    def __call__(self, disp: torch.Tensor) -> torch.Tensor:
        b, _, h, w = disp.shape
        dx = offsets(self.radius, disp).view(1, -1, 1, 1)  # 1,2r+1,1,1
        x = torch.arange(w, device=disp.device, dtype=disp.dtype).view(1, 1, 1, w)
        out = []
        for i, gev in enumerate(self.gev):
            scale = 2 ** i
            taps = sample_along(gev, disp / scale + dx)  # B,G,2r+1,h,w
            out.append(taps.flatten(1, 2))
            if self.corr is not None:
                pos = x / scale - disp / scale + dx  # right-image x at this level
                out.append(sample_along(self.corr[i], pos).flatten(1, 2))  # B,2r+1,h,w
        return torch.cat(out, 1)


class PeakLookup:
    """MC-Stereo's multi-peak lookup in a 2-level pyramid of a 1-channel cost volume.

    volume: B,1,D,h,w. For peaks B,K,h,w (level units) and radius r: per peak the level-0 and level-1 taps
    around it -> (corr B,K*2*(2r+1),h,w ordered [peak0 L0, peak0 L1, peak1 L0, ...],
                   local_cost B,K*(2r+1),h,w = the level-0 taps, candidates B,K*(2r+1),h,w disparities).
    """

    def __init__(self, volume: torch.Tensor, num_levels: int = 2):
        self.levels = pool_levels(volume, num_levels)

    def __call__(self, peaks: torch.Tensor, radius: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, k, h, w = peaks.shape
        dx = offsets(radius, peaks)  # 2r+1
        cand = (peaks.unsqueeze(2) + dx.view(1, 1, -1, 1, 1))  # B,K,2r+1,h,w
        per_level = []
        for i, vol in enumerate(self.levels):
            pos = (peaks.unsqueeze(2) / 2 ** i + dx.view(1, 1, -1, 1, 1)).flatten(1, 2)  # B,K*(2r+1),h,w
            per_level.append(sample_along(vol, pos)[:, 0].view(b, k, -1, h, w))  # B,K,2r+1,h,w
        corr = torch.cat(per_level, 2).flatten(1, 2)  # B,K*L*(2r+1),h,w
        local_cost = per_level[0].flatten(1, 2)  # B,K*(2r+1),h,w
        return corr, local_cost, cand.flatten(1, 2)
