"""`TrainConfig`: everything that defines a training run (what `ivf train` builds from its options).

On `--resume` the fields fall in three groups: *locked* ones define the parameters and optimiser (model, size,
weight decay, eps, seed) and must not change; *operational* ones (workers, threads, logging and checkpoint
cadence, device, progress bar, steps) may change freely; the rest of the recipe (data, batch, crop, iters, lr,
precision, loss settings) may change too - e.g. a GPU session that resumes a CPU run at a larger batch, or a
lower lr after a divergence - but the trainer then says that the continuation is no longer exact.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, fields
from typing import Any

from ivf.errors import UserError
from ivf.metrics import MAX_DISP

MODELS = ("ivf", "igev", "mc", "mc+a")
BATCHNORM = ("auto", "train", "frozen")
SIZES = ("small", "full")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")

LOCKED_FIELDS = frozenset({"model", "size", "weight_decay", "adam_eps", "seed", "settings", "train_only"})
# `steps` and `lr` may change on resume: the schedule is then rebuilt for them (see trainer.make_scheduler).
OPERATIONAL_FIELDS = frozenset({
    "out", "steps", "resume", "init", "continue_from", "workers", "threads", "log_every", "ckpt_every",
    "keep_at", "device", "progress",
})


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Crop is (height, width) in pixels; lr is AdamW's peak (OneCycle max_lr).

    precision "auto" resolves to fp16 autocast + GradScaler on CUDA, bf16 autocast on a CPU with bf16
    hardware and fp32 on other CPUs (see `resolved_precision`).

    settings: `--set NAME=VALUE` network-config overrides (ivf.models.settings), e.g. ("fusion=4",).
    batchnorm: what BatchNorm2d layers do in training. "frozen": IGEV's freeze_bn (running statistics fixed,
    affine parameters train) for every layer — right for an ImageNet-pretrained backbone; "train": ordinary
    training-mode BatchNorm; "auto": frozen exactly where --init supplied the running statistics, trained
    elsewhere (so a from-scratch run trains them all). Decided at step 0 and kept with the run.
    train_only: the name of one module of the model (`refiner`): only its parameters get gradients and AdamW, the
    rest of the network (typically --init weights) stays as it is.
    """

    model: str
    data: str
    steps: int
    out: str
    size: str = "small"
    batch: int = 4
    crop: tuple[int, int] = (192, 256)
    iters: int | None = None  # None: the network config's train_iters
    lr: float = 2e-4
    weight_decay: float = 1e-5
    adam_eps: float = 1e-8
    grad_clip: float = 1.0
    max_disp: float = MAX_DISP
    gamma: float = 0.9
    init_weight: float = 1.0  # weight of the smooth-L1 loss on D^0 (ivf, igev); 1 is the papers' loss
    precision: str = "auto"
    seed: int = 666
    ckpt_every: int = 500
    keep_at: tuple[int, ...] = ()
    log_every: int = 10
    resume: bool = False
    init: str | None = None
    continue_from: str | None = None  # --continue CKPT: resume from a model checkpoint when --out has no state
    workers: int = 0
    threads: int | None = None
    device: str = "cpu"
    progress: bool = True
    settings: tuple[str, ...] = ()
    batchnorm: str = "auto"
    degrade_right: bool = True  # False: symmetric training, the right view never degraded (the paper's baselines)
    train_only: str | None = None  # a module name (e.g. "refiner"): only its parameters train, all others frozen

    def __post_init__(self) -> None:
        for option, value, choices in (("model", self.model, MODELS), ("size", self.size, SIZES),
                                       ("precision", self.precision, PRECISIONS),
                                       ("batchnorm", self.batchnorm, BATCHNORM)):
            if value not in choices:
                raise UserError(f"--{option} {value!r} is unknown here: choose one of {', '.join(choices)}")
        self._check_numbers()
        if not self.data.strip():
            raise UserError("--data is empty: give a spec such as 'synthetic' or 'synthetic,sceneflow:/path'")
        if not str(self.out).strip():
            raise UserError("--out is empty: give the directory for checkpoints and logs")
        if self.precision == "fp16" and not self.device.startswith("cuda"):
            raise UserError("--precision fp16 needs --device cuda (loss scaling); on the CPU use bf16 or fp32")
        if not re.fullmatch(r"cpu|cuda(:\d+)?", self.device):
            raise UserError(f"--device {self.device!r} is unknown: use cpu, cuda or cuda:N")
        keep = list(self.keep_at)
        if any(not isinstance(s, int) or s < 1 for s in keep) or keep != sorted(set(keep)):
            raise UserError(f"--keep-at must be increasing positive step numbers, got {self.keep_at}")

    def _check_numbers(self) -> None:
        for name in ("steps", "batch", "iters", "ckpt_every", "log_every"):
            value = getattr(self, name)
            if name == "iters" and value is None:
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise UserError(f"--{name.replace('_', '-')} must be a positive integer, got {value!r}")
        if len(self.crop) != 2 or any(not isinstance(c, int) or c < 32 or c % 32 for c in self.crop):
            raise UserError(f"--crop must be two multiples of 32 (height width), e.g. 192 256; got {self.crop}")
        for name in ("lr", "grad_clip", "max_disp", "adam_eps", "init_weight"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise UserError(f"--{name.replace('_', '-')} must be a positive finite number, got {value!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise UserError(f"weight decay must be >= 0, got {self.weight_decay!r}")
        if not 0 < self.gamma <= 1:
            raise UserError(f"gamma (sequence-loss decay) must be in (0, 1], got {self.gamma!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise UserError(f"--seed must be a non-negative integer, got {self.seed!r}")
        if self.workers < 0:
            raise UserError(f"--workers must be >= 0, got {self.workers}")
        if self.threads is not None and self.threads < 1:
            raise UserError(f"--threads must be >= 1, got {self.threads}")

    @property
    def resolved_precision(self) -> str:
        """fp32, bf16 or fp16: "auto" becomes fp16 on CUDA, bf16 on a CPU with bf16 hardware (AVX512-BF16 or
        AMX), fp32 on any other CPU (where bf16 is emulated and many times slower)."""
        if self.precision != "auto":
            return self.precision
        if self.device.startswith("cuda"):
            return "fp16"
        from ivf.models.base import cpu_precision

        return cpu_precision()

    def to_dict(self) -> dict[str, Any]:
        """Plain-container form stored in the training state (loadable with weights_only=True)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        """Inverse of `to_dict`; unknown keys (from a newer version) are ignored."""
        known = {f.name for f in fields(cls)}
        kwargs = {k: v for k, v in values.items() if k in known}
        kwargs["crop"] = tuple(kwargs.get("crop", (192, 256)))
        kwargs["keep_at"] = tuple(kwargs.get("keep_at", ()))
        kwargs["settings"] = tuple(kwargs.get("settings", ()))
        # runs written before the choice existed froze every BatchNorm2d
        kwargs.setdefault("batchnorm", "frozen")
        return cls(**kwargs)

    def differences(self, old: TrainConfig) -> tuple[list[str], list[str]]:
        """(locked, recipe) fields that differ from `old`, as 'name: old -> new' strings (operational ones left out)."""
        locked, recipe = [], []
        for f in fields(self):
            a, b = getattr(old, f.name), getattr(self, f.name)
            if f.name in OPERATIONAL_FIELDS or a == b:
                continue
            (locked if f.name in LOCKED_FIELDS else recipe).append(f"{f.name}: {a!r} -> {b!r}")
        return locked, recipe
