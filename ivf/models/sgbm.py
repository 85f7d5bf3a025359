"""Classical baseline: OpenCV semi-global block matching behind the model interface (DESIGN §5.3).

SGBM matches the aligned pair (I_L, I_R↑): a smaller right view is upsampled to the left's size first,
grey views are matched as they are. No weights, no iterations, no cost volume. Confidence: SGBM's left-right
consistency (the right view's disparity from the mirrored pair), see `left_right_confidence`.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import cv2
import numpy as np
import torch
from torch import nn

from ivf.degradation import align_tensor
from ivf.errors import UserError
from ivf.models.input_scale import check_input_scale, run_at_scale
from ivf.prediction import IterationRecord, Prediction

MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
         "hh": cv2.STEREO_SGBM_MODE_HH}


@dataclass(frozen=True)
class SGBMConfig:
    """StereoSGBM parameters (OpenCV's recommended defaults, not tuned on any evaluation scene).

    num_disparities: search range in px, a multiple of 16; None = scaled to the image: W/4 rounded up to 16,
      at least 16, at most max_disparity.
    max_disparity: cap of the automatic range (192, the networks' range).
    block_size: odd matching window size in px.
    p1_factor, p2_factor: smoothness penalties P1 = p1_factor·channels·block², P2 = p2_factor·channels·block².
    uniqueness_ratio, speckle_window, speckle_range, disp12_max_diff, pre_filter_cap: as in OpenCV.
    mode: "sgbm_3way" (fast), "sgbm" (5 directions) or "hh" (full 8 directions, more memory).
    fill_invalid: fill pixels SGBM leaves invalid (occlusions, left border, textureless) along each row with
      the smaller of the nearest valid disparities to the left and to the right (occluded pixels belong to
      the background), so every pixel has a value and EPE is over all pixels. False leaves them NaN.
    """

    num_disparities: int | None = None
    max_disparity: int = 192
    block_size: int = 5
    p1_factor: int = 8
    p2_factor: int = 32
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    mode: str = "sgbm_3way"
    fill_invalid: bool = True
    input_scale: float = 1.0  # run on the pair resized by this factor (ivf.models.input_scale)

    def __post_init__(self) -> None:
        check_input_scale(self.input_scale)
        if self.num_disparities is not None and (self.num_disparities <= 0 or self.num_disparities % 16):
            raise UserError(f"num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.max_disparity < 16:
            raise UserError(f"max_disparity must be >= 16, got {self.max_disparity}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise UserError(f"block_size must be odd and >= 1, got {self.block_size}")
        if not 0 < self.p1_factor < self.p2_factor:
            raise UserError("SGBM needs 0 < p1_factor < p2_factor")
        if self.mode not in MODES:
            raise UserError(f"unknown SGBM mode {self.mode!r}: choose one of {', '.join(MODES)}")

    def disparities_for(self, width: int) -> int:
        """Search range for an image `width` px wide (a multiple of 16)."""
        if self.num_disparities is not None:
            return self.num_disparities
        cap = int(math.ceil(self.max_disparity / 16) * 16)
        return int(min(cap, max(16, math.ceil(width / 4 / 16) * 16)))


class SGBMModel(nn.Module):
    """OpenCV StereoSGBM as a parameter-free module returning a `Prediction`."""

    name = "sgbm"
    default_iters = None  # not iterative

    def __init__(self, config: SGBMConfig | None = None) -> None:
        super().__init__()
        self.config = config or SGBMConfig()

    def forward(self, left: torch.Tensor, right: torch.Tensor, *, iters: int | None = None,
                trace: bool = False, left_degraded: torch.Tensor | None = None,
                on_iteration: Callable[[IterationRecord], None] | None = None) -> Prediction:
        """left: B,3,H,W float 0..255; right: B,3,h,w (or B,1,h,w) float 0..255, the right view as given.

        Returns Prediction(disparity B,1,H,W float32 px, on left's device); trace=True gives trace=[] and
        no volumes (SGBM has no iterations or cost volume to show). The network contract's iters,
        left_degraded and on_iteration are accepted and unused (SGBM has no iterations: never called back).
        """
        if left.ndim != 4 or left.shape[1] != 3:
            raise UserError(f"left must be B,3,H,W, got {tuple(left.shape)}")
        if right.ndim != 4 or right.shape[1] not in (1, 3) or right.shape[0] != left.shape[0]:
            raise UserError(f"right must be B,3,h,w with the left's batch size, got {tuple(right.shape)}")
        if self.config.input_scale != 1:  # at the resized pair; the automatic range follows its width
            return run_at_scale(self._match, self.config.input_scale, left, right, trace=trace)
        return self._match(left, right, trace=trace)

    def _match(self, left: torch.Tensor, right: torch.Tensor, *, trace: bool, left_degraded=None,
               on_iteration=None) -> Prediction:
        """forward at the views' own size."""
        _, _, h, w = left.shape
        right_up = align_tensor(right.float().expand(-1, 3, -1, -1), (h, w))  # B,3,H,W
        num_disparities = self.config.disparities_for(w)
        matcher = self._matcher(num_disparities)
        disps, confs = [], []
        for l_img, r_img in zip(left, right_up):
            l8, r8 = _to_uint8(l_img), _to_uint8(r_img)
            raw_left = self._raw(matcher, l8, r8, num_disparities)  # H,W px, NaN = invalid
            # the right view's disparity: the same matcher on the mirrored pair (right becomes the reference)
            raw_right = self._raw(matcher, r8[:, ::-1].copy(), l8[:, ::-1].copy(), num_disparities)[:, ::-1]
            confs.append(left_right_confidence(raw_left, raw_right))
            disps.append(fill_invalid_rows(raw_left) if self.config.fill_invalid else raw_left)
        disparity = torch.from_numpy(np.stack(disps))[:, None].to(left.device)  # B,1,H,W
        confidence = torch.from_numpy(np.stack(confs))[:, None].to(left.device)  # B,1,H,W
        return Prediction(disparity=disparity, trace=[] if trace else None, volumes=None, confidence=confidence)

    def cost_volumes(self, left, right, left_degraded=None, *, scale=None) -> dict[str, torch.Tensor]:
        """{}: SGBM aggregates its costs inside OpenCV, so it has no volume to probe (the contract holds:
        callers get an empty dict, not an exception)."""
        return {}

    def _matcher(self, num_disparities: int):
        c = self.config
        channels, area = 3, c.block_size * c.block_size
        return cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=num_disparities, blockSize=c.block_size,
            P1=c.p1_factor * channels * area, P2=c.p2_factor * channels * area,
            disp12MaxDiff=c.disp12_max_diff, preFilterCap=c.pre_filter_cap,
            uniquenessRatio=c.uniqueness_ratio, speckleWindowSize=c.speckle_window,
            speckleRange=c.speckle_range, mode=MODES[c.mode])

    def _raw(self, matcher, left: np.ndarray, right: np.ndarray, num_disparities: int) -> np.ndarray:
        """SGBM's disparity of `left` against `right` (H,W float32 px, NaN where SGBM gives none)."""
        # OpenCV leaves the first num_disparities columns invalid; padding both views on the left (replicated
        # edge: no texture there to match) lets it search every column of the real image.
        pad = num_disparities
        left_p = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)  # H,pad+W,3
        right_p = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)  # H,pad+W,3
        raw = matcher.compute(left_p, right_p)[:, pad:]  # H,W int16, disparity × 16, negative = invalid
        disp = raw.astype(np.float32) / 16.0
        disp[raw < 0] = np.nan
        return disp


def left_right_confidence(disp_left: np.ndarray, disp_right: np.ndarray, scale_px: float = 1.0) -> np.ndarray:
    """SGBM's confidence: exp(-|d_L(x) - d_R(x - d_L(x))| / scale_px), 0 where either map has no value or the
    match leaves the image (H,W float32 in [0, 1]). SGBM's uniqueness test already voids ambiguous pixels
    (NaN here); the left-right check adds occlusions and mismatches."""
    h, w = disp_left.shape
    xs = np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(disp_left, nan=-1e6)  # H,W right-view x
    inside = np.isfinite(disp_left) & (xs >= 0) & (xs <= w - 1)
    xi = np.clip(np.rint(xs), 0, w - 1).astype(np.int64)
    back = disp_right[np.arange(h)[:, None], xi]  # H,W d_R at the matched position
    diff = np.abs(disp_left - back)
    conf = np.where(inside & np.isfinite(back), np.exp(-diff / scale_px), 0.0)
    return conf.astype(np.float32)


def fill_invalid_rows(disp: np.ndarray) -> np.ndarray:
    """Fill NaN pixels of an H×W map with min(nearest valid to the left, nearest valid to the right) in
    the same row; rows with no valid pixel get the map's median (0 when nothing is valid)."""
    h, w = disp.shape
    valid = np.isfinite(disp)
    if valid.all():
        return disp
    if not valid.any():
        return np.zeros_like(disp)
    cols = np.arange(w)
    last_left = np.maximum.accumulate(np.where(valid, cols, -1), axis=1)  # H,W index of nearest valid ≤ x
    first_right = np.minimum.accumulate(np.where(valid, cols, w)[:, ::-1], axis=1)[:, ::-1]  # ≥ x
    rows = np.arange(h)[:, None]
    from_left = np.where(last_left >= 0, disp[rows, np.clip(last_left, 0, w - 1)], np.inf)
    from_right = np.where(first_right < w, disp[rows, np.clip(first_right, 0, w - 1)], np.inf)
    filled = np.where(valid, disp, np.minimum(from_left, from_right))
    filled[~np.isfinite(filled)] = float(np.median(disp[valid]))
    return filled.astype(np.float32)


def build_sgbm(settings: Sequence[str] = (), **overrides) -> SGBMModel:
    """The SGBM baseline; keyword overrides set SGBMConfig fields (e.g. block_size=7, mode="hh"), then `settings`
    ('NAME=VALUE' strings as `--set sgbm:NAME=VALUE` gives them, e.g. 'num_disparities=192')."""
    from ivf.models.settings import apply_settings

    known = {f.name for f in fields(SGBMConfig)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise UserError(f"unknown SGBM option(s) {', '.join(unknown)}: known are {', '.join(sorted(known))}")
    return SGBMModel(apply_settings(SGBMConfig(**overrides), settings))


def _to_uint8(img: torch.Tensor) -> np.ndarray:
    """3,H,W float 0..255 tensor → H,W,3 uint8 numpy."""
    return img.detach().float().clamp(0, 255).round().to(torch.uint8).permute(1, 2, 0).contiguous().cpu().numpy()
