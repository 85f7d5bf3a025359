"""Frozen configs of the networks. Sizes: `full` = the official/paper models, `small` = CPU-trainable.

Every iteration schedule (MC's radii and peak counts, IVF's phase switch) is a config field.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

from ivf.errors import UserError
from ivf.models.input_scale import check_input_scale, check_scale_budget


@dataclass(frozen=True)
class CascadeStage:
    """One stage of MC-Stereo's cascade search: `iters` iterations (None = all remaining) with K peaks."""

    iters: int | None
    peaks: int
    radius: int


DEFAULT_CASCADE = (CascadeStage(6, 3, 12), CascadeStage(10, 3, 4), CascadeStage(None, 1, 2))


@dataclass(frozen=True)
class ConcatConfig:
    """Concatenation (group-wise) branch: MobileNetV2 U-Net + stems -> volume -> hourglass (IGEV)."""

    backbone: str = "mobilenetv2_100"
    stem_ch: tuple[int, ...] = (32, 48)  # per stem stride 2, 4 (, 8)
    groups: int = 8
    hourglass_ch: int = 8
    backbone_scale: int = 1  # the U-Net sees the view average-pooled by this factor (1 or 2); stems stay full-res


@dataclass(frozen=True)
class CorrConfig:
    """Correlation branch: ConvNeXt U-Net encoder -> plain correlation volume (MC-Stereo).

    backbone "shared" (IVF small): a projection of the concatenation branch's MobileNet U-Net features,
    run on the correlation branch's own input (I_L') — one backbone instead of two on a CPU.
    """

    backbone: str = "convnext_base"
    feat_ch: int = 256


@dataclass(frozen=True)
class RefineConfig:
    """Sub-pixel refinement after the GRUs (ivf.nn.refine): stride 0 = none, 2 or 4 = on the 1/2 or 1/4 grid."""

    stride: int = 0
    steps: int = 2
    feat_ch: int = 24
    hidden: int = 32
    radius: int = 2

    def __post_init__(self):
        if self.stride not in (0, 2, 4):
            raise UserError("refine.stride must be 0 (no refinement), 2 or 4")
        if self.stride and (self.steps < 1 or self.radius < 1):
            raise UserError("refine.steps and refine.radius must be >= 1")


@dataclass(frozen=True)
class NetworkConfig:
    """Shared fields of IGEV, MC and IVF configs.

    downsample: 2 -> volumes and GRUs at 1/4 (official); 3 -> at 1/8 (small).
    hidden: GRU hidden channels per level (1/s, 1/2s, 1/4s); len = number of GRU levels.
    """

    size: str = "full"
    max_disp: int = 192
    downsample: int = 2
    hidden: tuple[int, ...] = (128, 128, 128)
    context_widths: tuple[int, int, int] = (64, 96, 128)
    head_hidden: int = 256
    motion_ch: int = 128  # motion-encoder output channels (incl. the appended disparity channels)
    motion_mid: int = 64  # motion-encoder inner channels (cost and disparity paths)
    mask_hidden: int = 256  # hidden channels of the convex-upsampling mask heads
    train_iters: int = 22
    valid_iters: int = 32
    refine: RefineConfig = field(default_factory=RefineConfig)
    input_scale: float = 1.0  # test time: run on the pair resized by this factor (ivf.models.input_scale)
    scale_budget_px: float = 0.0  # > 0: input_scale only where it keeps the pair's coarse disparity within this
    scale_max_factor: float = 0.0  # > 0: with a budget, input_scale only where the right view is at most this
    #                                many times narrower than the left (k); above it the pair runs at its size

    def __post_init__(self):
        check_input_scale(self.input_scale)
        check_scale_budget(self.scale_budget_px)
        if not (math.isfinite(self.scale_max_factor) and self.scale_max_factor >= 0):
            raise UserError(f"scale_max_factor must be 0 (every k) or a factor k >= 1, got {self.scale_max_factor!r}")
        if self.downsample not in (2, 3):
            raise UserError("downsample must be 2 (1/4) or 3 (1/8)")
        if not 1 <= len(self.hidden) <= 3:
            raise UserError("hidden must list 1 to 3 GRU levels")
        if self.max_disp % (2 ** self.downsample * 8):
            raise UserError(f"max_disp {self.max_disp} must be a multiple of {2 ** self.downsample * 8}")

    @property
    def stride(self) -> int:
        return 2 ** self.downsample

    @property
    def levels(self) -> int:
        """Disparity levels of the volumes at 1/stride."""
        return self.max_disp // self.stride

    @property
    def pad_divisor(self) -> int:
        return max(32, self.stride * 8)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class IGEVConfig(NetworkConfig):
    concat: ConcatConfig = field(default_factory=ConcatConfig)
    corr_radius: int = 4
    corr_levels: int = 2


@dataclass(frozen=True)
class MCConfig(NetworkConfig):
    corr: CorrConfig = field(default_factory=CorrConfig)
    cascade: tuple[CascadeStage, ...] = DEFAULT_CASCADE
    context_backbone: str = "convnext_base"
    context_width: int = 128
    cost_c1: int = 32
    degrade_left: bool = False  # True = MC-Stereo+A: the correlation sees (I_L', I_R up)

    def __post_init__(self):
        super().__post_init__()
        _check_cascade(self.cascade)


@dataclass(frozen=True)
class IVFConfig(NetworkConfig):
    """IVF-AStereo (DESIGN §5.2). fusion: Table 6's scheme 1-5 (5 = both directions with two phases).

    input_mode (Table 4): which left view each branch sees — "ivf": correlation I_L', concatenation I_L;
    "plain": both I_L; "degraded": both I_L'; "swapped": correlation I_L, concatenation I_L'.
    """

    concat: ConcatConfig = field(default_factory=ConcatConfig)
    corr: CorrConfig = field(default_factory=CorrConfig)
    cascade: tuple[CascadeStage, ...] = DEFAULT_CASCADE
    gev_radius: int = 4
    gev_levels: int = 2
    # GRU2's lookup: False = the GEV only (DESIGN §5.2 ◆: the correlation is GRU1's job); True = IGEV's combined
    # lookup, the GEV plus the all-pairs correlation of the concatenation branch's features
    gru2_corr: bool = False
    message_ch: int = 64
    phase2_start: int = 7  # 1-based iteration where GRU1's cost starts feeding GRU2
    fusion: int = 5
    input_mode: str = "ivf"
    cost_c1: int = 32

    def __post_init__(self):
        super().__post_init__()
        _check_cascade(self.cascade)
        if self.fusion not in (1, 2, 3, 4, 5):
            raise UserError("fusion must be one of Table 6's schemes 1-5")
        if self.input_mode not in ("ivf", "plain", "degraded", "swapped"):
            raise UserError("input_mode must be ivf, plain, degraded or swapped")
        if self.phase2_start < 1:
            raise UserError("phase2_start is a 1-based iteration (>= 1)")

    @property
    def num_peaks(self) -> int:
        return self.cascade[0].peaks


def _check_cascade(cascade: tuple[CascadeStage, ...]) -> None:
    if not cascade or cascade[-1].iters is not None:
        raise UserError("the last cascade stage must run for the remaining iterations (iters=None)")
    for st in cascade:
        if st.peaks < 1 or st.radius < 1:
            raise UserError("cascade stages need peaks >= 1 and radius >= 1")


def with_peaks(cascade: tuple[CascadeStage, ...], k: int) -> tuple[CascadeStage, ...]:
    """The cascade with K peaks in its multi-peak stages (Table 5's ablation); single-peak stages stay."""
    first = cascade[0].peaks
    return tuple(CascadeStage(s.iters, k if s.peaks == first else s.peaks, s.radius) for s in cascade)


# small models run at the iterations they were trained with (8), so a checkpoint straight from `ivf train`
# evaluates as the shipped ones do (tools/ship_checkpoints.py writes the same into their configs)
SMALL = dict(size="small", downsample=3, hidden=(48,), context_widths=(32, 48, 64), head_hidden=48,
             motion_ch=48, motion_mid=24, mask_hidden=48, train_iters=8, valid_iters=8)
# the U-Net runs on the half-resolution view: its IGEV stride-4 layout then lands on the 1/8 grid (1/8..1/64),
# while the full-resolution stems keep the fine detail — a third of the CPU cost of a full-resolution pass
SMALL_CONCAT = ConcatConfig(backbone="mobilenetv2_050", stem_ch=(16, 24, 32), groups=8, hourglass_ch=8,
                            backbone_scale=2)
SMALL_CORR = CorrConfig(backbone="convnext_atto", feat_ch=64)
# 8 training iterations reach every stage (the single-peak stage from iteration 7), as 22 do for the full cascade
SMALL_CASCADE = (CascadeStage(3, 3, 6), CascadeStage(3, 3, 2), CascadeStage(None, 1, 1))


def make_config(name: str, size: str = "full", **overrides):
    """Config for model `name` ("igev", "mc", "mc+a", "ivf") at `size`, with field overrides."""
    if size not in ("full", "small"):
        raise UserError(f"unknown size {size!r}: choose full or small")
    base: dict = {}
    if size == "small":
        base.update(SMALL)
    if name == "igev":
        cls = IGEVConfig
        if size == "small":
            base.update(concat=SMALL_CONCAT)
    elif name in ("mc", "mc+a"):
        cls = MCConfig
        base.update(degrade_left=(name == "mc+a"))
        if size == "small":
            base.update(corr=SMALL_CORR, cascade=SMALL_CASCADE, context_backbone="convnext_atto",
                        context_width=48, cost_c1=32)
    elif name == "ivf":
        cls = IVFConfig
        if size == "small":
            base.update(concat=SMALL_CONCAT, corr=CorrConfig(backbone="shared", feat_ch=64), cascade=SMALL_CASCADE,
                        message_ch=32, phase2_start=4, gev_radius=3)
    else:
        raise UserError(f"no network config for {name!r}")
    names = {f.name for f in fields(cls)}
    unknown = set(overrides) - names
    if unknown:
        raise UserError(f"unknown option(s) for {name}: {', '.join(sorted(unknown))}")
    base.update(overrides)
    return cls(**base)


def config_from_dict(cls_name: str, data: dict):
    """Rebuild a config stored in a checkpoint (nested dataclasses from dicts)."""
    cls = {"IGEVConfig": IGEVConfig, "MCConfig": MCConfig, "IVFConfig": IVFConfig}[cls_name]
    data = dict(data)
    if "concat" in data and isinstance(data["concat"], dict):
        data["concat"] = ConcatConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data["concat"].items()})
    if "corr" in data and isinstance(data["corr"], dict):
        data["corr"] = CorrConfig(**data["corr"])
    if "refine" in data and isinstance(data["refine"], dict):
        data["refine"] = RefineConfig(**data["refine"])
    if "cascade" in data:
        data["cascade"] = tuple(CascadeStage(**s) if isinstance(s, dict) else s for s in data["cascade"])
    for key in ("hidden", "context_widths"):
        if key in data:
            data[key] = tuple(data[key])
    return cls(**data)
