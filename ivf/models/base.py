"""The common forward of every network: input checks, alignment of the right view, I_L', padding,
precision, and the `Prediction` (with its optional trace) in train and eval mode alike."""
from __future__ import annotations

import warnings
from contextlib import nullcontext
from typing import Callable

import torch
import torch.nn as nn

from ivf.degradation import low_res_size
from ivf.errors import UserError
from ivf.models.branches import normalize
from ivf.models.input_scale import (
    COARSE_SCALE,
    budget_on,
    budget_scale,
    coarse_disparity_px,
    resize_views,
    run_at_scale,
)
from ivf.nn.confidence import with_texture
from ivf.nn.refine import DisparityRefiner
from ivf.padding import InputPadder
from ivf.prediction import IterationRecord, Prediction

PRECISIONS = ("fp32", "bf16", "fp16")


def cpu_has_native_bf16() -> bool:
    """Whether this CPU does bf16 arithmetic in hardware (AVX512-BF16 or AMX). Without it, bf16 autocast on the
    CPU is emulated and far slower than fp32 (an igev small training step: 23 s against 1.4 s in fp32 on an
    AVX2-only AMD EPYC, 1 thread)."""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # torch without these probes: read the CPU flags
        try:
            with open("/proc/cpuinfo") as f:
                flags = next((line for line in f if line.startswith("flags")), "").split()
        except OSError:
            return False
        return "avx512_bf16" in flags or "amx_bf16" in flags


def cpu_precision() -> str:
    """What `--precision auto` means on this CPU: bf16 with bf16 hardware, else fp32."""
    return "bf16" if cpu_has_native_bf16() else "fp32"


class Recorder:
    """Collects IterationRecords (unpadded, CPU, float32) and streams each one to a callback."""

    def __init__(self, padder: InputPadder, stride: int, enabled: bool,
                 callback: Callable[[IterationRecord], None] | None):
        self.padder, self.stride = padder, stride
        self.enabled = enabled or callback is not None
        self.callback = callback
        self.records: list[IterationRecord] = []

    def _img(self, x: torch.Tensor | None) -> torch.Tensor | None:
        return None if x is None else self.padder.unpad(x).detach().float().cpu()

    def add(self, iteration: int, phase: int, disp_cat=None, disp_cor=None, peaks=None, weights=None,
            radius=None, disp_ref=None) -> None:
        rec = IterationRecord(
            iteration=iteration, phase=phase, disp_cat=self._img(disp_cat), disp_cor=self._img(disp_cor),
            peaks=None if peaks is None else (peaks.detach().float() * self.stride).cpu(),
            peak_weights=None if weights is None else weights.detach().float().cpu(), radius=radius,
            disp_ref=self._img(disp_ref))
        self.records.append(rec)
        if self.callback is not None:
            self.callback(rec)


class StereoNetwork(nn.Module):
    """Subclasses set `name`, `needs_left_degraded` and implement `_forward` on padded, normalised inputs."""

    name = "network"
    needs_left_degraded = False

    def __init__(self, config):
        super().__init__()
        self.config = config
        self.precision = "fp32"
        self.weights_source = "random"  # or the checkpoint the weights came from (set by the loader)
        self._warned_random = False
        rc = config.refine
        self.refiner = DisparityRefiner(rc.stride, rc.steps, rc.feat_ch, rc.hidden, rc.radius,
                                        config.max_disp) if rc.stride else None

    @property
    def default_iters(self) -> int:
        return self.config.valid_iters

    @property
    def volume_scale(self) -> float:
        """Pixels of the pair per volume level and per volume pixel: the stride, over the input scale (the one a run
        uses where a disparity budget may keep the pair at its size: `Prediction.volume_scale`)."""
        return self.config.stride / self.config.input_scale

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        self.weights_source = "state dict"  # weights given by the caller: no random-weights warning
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def set_precision(self, precision: str) -> "StereoNetwork":
        if precision not in PRECISIONS:
            raise UserError(f"unknown precision {precision!r}: choose one of {', '.join(PRECISIONS)}")
        self.precision = precision
        return self

    def _autocast(self, device: torch.device):
        if self.precision == "fp32":
            return nullcontext()
        dtype = torch.bfloat16 if self.precision == "bf16" else torch.float16
        return torch.autocast(device_type=device.type, dtype=dtype)

    def _prepare(self, left: torch.Tensor, right: torch.Tensor, left_degraded: torch.Tensor | None):
        from ivf.degradation import align_tensor, matched_left_tensor

        if left.ndim != 4 or left.shape[1] != 3:
            raise UserError(f"left must be B,3,H,W, got {tuple(left.shape)}")
        if right.ndim != 4 or right.shape[1] not in (1, 3) or right.shape[0] != left.shape[0]:
            raise UserError(f"right must be B,3,h,w with the left's batch size, got {tuple(right.shape)}")
        if right.shape[1] == 1:
            right = right.expand(-1, 3, -1, -1)
        h, w = left.shape[-2:]
        if self.needs_left_degraded and left_degraded is None:
            left_degraded = matched_left_tensor(left, right)  # per item: a batch may mix grey and colour
        right_up = align_tensor(right, (h, w))  # B,3,H,W: I_R up
        padder = InputPadder(left.shape, self.config.pad_divisor)
        views = [left, right_up] + ([left_degraded] if left_degraded is not None else [])
        views = [normalize(v.float()) for v in padder.pad_tensor(*views)]
        ld = views[2] if len(views) > 2 else None
        return views[0], views[1], ld, padder

    def forward(self, left: torch.Tensor, right: torch.Tensor, *, iters: int | None = None, trace: bool = False,
                left_degraded: torch.Tensor | None = None,
                on_iteration: Callable[[IterationRecord], None] | None = None) -> Prediction:
        """left: B,3,H,W float 0..255; right: B,3,h,w as given (smaller/grey allowed) -> Prediction at H,W.

        With config `input_scale` s != 1 the network runs on both views resized by s and answers at H,W in the
        pair's pixels (ivf.models.input_scale); with `scale_budget_px` too, only where `run_scale` allows it
        (`Prediction.input_scale` says which)."""
        iters = self.default_iters if iters is None else int(iters)
        if iters < 1:
            raise UserError("iters must be >= 1")
        if not self.training and self.weights_source == "random" and not self._warned_random:
            self._warned_random = True
            warnings.warn(f"{self.name} runs with random weights: its disparity is meaningless "
                          "(load a checkpoint, or the shipped weights with ivf.models.load)", stacklevel=2)
        scale = self.run_scale(left, right, left_degraded, iters=iters)
        if scale == 1:
            return self._predict(left, right, iters=iters, trace=trace, left_degraded=left_degraded,
                                 on_iteration=on_iteration)
        return run_at_scale(self._predict, scale, left, right, left_degraded=left_degraded,
                            on_iteration=on_iteration, iters=iters, trace=trace)

    @torch.no_grad()
    def run_scale(self, left: torch.Tensor, right: torch.Tensor, left_degraded: torch.Tensor | None = None, *,
                  iters: int | None = None) -> float:
        """The factor this pair runs at: config `input_scale` s, or 1 where `scale_budget_px` T > 0 and either the
        right view is more than `scale_max_factor` times narrower than the left (when that is set) or a coarse
        pass (the network at COARSE_SCALE, `iters` iterations) finds s times the pair's 99th-percentile disparity
        above T px (for a batch: its largest item's)."""
        scale, budget, max_k = self.config.input_scale, self.config.scale_budget_px, self.config.scale_max_factor
        if not budget_on(scale, budget):
            return scale
        if max_k > 0 and right.shape[-1] < low_res_size(tuple(left.shape[-2:]), max_k)[1]:  # narrower than k = K
            return 1.0  # (sizes rounded as ivf.degradation rounds them: an odd W at k = K is still K)
        iters = self.default_iters if iters is None else int(iters)
        coarse = run_at_scale(self._predict, COARSE_SCALE, left, right, left_degraded=left_degraded,
                              iters=iters, trace=False)
        return budget_scale(scale, budget, coarse_disparity_px(coarse.disparity))

    def _predict(self, left: torch.Tensor, right: torch.Tensor, *, iters: int, trace: bool,
                 left_degraded: torch.Tensor | None,
                 on_iteration: Callable[[IterationRecord], None] | None) -> Prediction:
        """forward at the views' own size."""
        l, r, ld, padder = self._prepare(left, right, left_degraded)
        rec = Recorder(padder, self.config.stride, trace, on_iteration)
        with self._autocast(l.device):
            pred = self._forward(l, r, ld, iters=iters, rec=rec, trace=trace)
            if self.refiner is not None:  # sub-pixel refinement of the final disparity on a finer grid
                steps = self.refiner(self._refiner_left(l, ld), r, pred.disparity)  # B,1,H,W each
                pred.disparity = steps[-1]
                pred.disp_refine_seq = steps if self.training else steps[-1:]
                if rec.enabled:  # its steps go on the GRUs' iteration count
                    for j, d in enumerate(steps):
                        rec.add(iters + j + 1, 0, disp_ref=d)
        unpad = padder.unpad
        pred.disparity = unpad(pred.disparity).float()
        pred.disp_init = None if pred.disp_init is None else unpad(pred.disp_init).float()
        pred.disp_cat_seq = [unpad(d).float() for d in pred.disp_cat_seq]
        pred.disp_cor_seq = [unpad(d).float() for d in pred.disp_cor_seq]
        pred.disp_refine_seq = [unpad(d).float() for d in pred.disp_refine_seq]
        if pred.confidence is not None:  # the volume's support times the left view's texture support
            pred.confidence = with_texture(unpad(pred.confidence).float(), left)
        if trace:
            pred.trace = rec.records
            pred.volume_scale = self.config.stride
            pred.volume_origin = (padder.pad[0], padder.pad[2])
        else:
            pred.volumes = None
        return pred

    @torch.no_grad()
    def cost_volumes(self, left: torch.Tensor, right: torch.Tensor, left_degraded: torch.Tensor | None = None, *,
                     scale: float | None = None) -> dict[str, torch.Tensor]:
        """Raw matching-cost logits {"cor"/"cat": B,D,h,w} on the padded 1/stride grid (no GRU iterations) of the
        views resized by `scale` (default: `run_scale` of this pair, as forward resizes it; give a run's
        `Prediction.input_scale` to build its grid for other views of the same pair)."""
        scale = self.run_scale(left, right, left_degraded) if scale is None else float(scale)
        if scale != 1:
            left, right, left_degraded = resize_views(left, right, left_degraded, scale)
        l, r, ld, _ = self._prepare(left, right, left_degraded)
        with self._autocast(l.device):
            vols = self._volumes(l, r, ld)
        return {k: v.float() for k, v in vols.items()}

    def _refiner_left(self, l: torch.Tensor, ld: torch.Tensor | None) -> torch.Tensor:
        """The left view the refiner matches against the right one (MC-Stereo+A: its I_L')."""
        return l

    def _need_upsample(self, itr: int, iters: int, rec: Recorder) -> bool:
        return self.training or rec.enabled or itr == iters - 1

    def _forward(self, l, r, ld, *, iters: int, rec: Recorder, trace: bool) -> Prediction:
        raise NotImplementedError

    def _volumes(self, l, r, ld) -> dict[str, torch.Tensor]:
        raise NotImplementedError
