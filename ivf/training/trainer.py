"""The training loop behind `ivf train`: IGEV's recipe (AdamW + OneCycle, grad clip 1.0; BatchNorm2d frozen where
pretrained, see TrainConfig.batchnorm), autocast mixed precision, atomic resumable checkpoints, a NaN guard,
a coordinated stop on signals, a CSV log and DDP. What it trains is built in ivf.training.components; the
process around it (signals, threads, provenance) is ivf.training.process.

Per step there is exactly one host sync: the loss, EPE, grad norm and stop flag are reduced over the ranks and
read together, which the NaN guard (no optimizer step on a non-finite loss), the progress bar, the log and a
coordinated stop on SIGINT/SIGTERM all need.
"""
from __future__ import annotations

import datetime
import gc
import math
import shutil
import sys
import time
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.data import DataLoader

from ivf.errors import UserError
from ivf.files import atomic_path
from ivf.training.components import (
    Components,
    TrainStep,
    batchnorm2d_names,
    build_components,
    freeze_batchnorm2d,
)
from ivf.training.config import TrainConfig
from ivf.training.distributed import (
    DistContext,
    SampleStream,
    SeededSamples,
    all_reduce_sum,
    barrier,
    broadcast_object,
    collate_samples,
    gather_objects,
    init_distributed,
    shutdown_distributed,
    worker_init,
)
from ivf.training.process import StopRequest, default_threads, git_commit, hardware_string, worker_start_method
from ivf.training.state import (
    LOG_NAME,
    CsvLog,
    capture_rng,
    has_training_state,
    load_training_state,
    restore_rng,
    save_training_state,
    state_from_checkpoint,
)

MODEL_NAME = "model.pt"
WARMUP_PCT, LR_DIV = 0.01, 25.0  # OneCycle's warm-up share of the steps and its starting lr divisor (IGEV's)


class NonFiniteLossError(UserError):
    """The loss (or the gradient norm) became NaN/inf: training stopped before the optimizer step."""


@dataclass(frozen=True)
class TrainResult:
    """step: steps done in total; interrupted: stopped early by a signal or `stop_at`; last_loss: mean recent loss."""

    step: int
    interrupted: bool
    out: Path
    last_loss: float


def make_scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig, at_step: int = 0):
    """IGEV's OneCycleLR (max_lr=lr, total steps+100, 1 % warm-up, linear anneal), advanced to `at_step`."""
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=config.lr, total_steps=config.steps + 100, pct_start=WARMUP_PCT, cycle_momentum=False,
        anneal_strategy="linear", div_factor=LR_DIV)
    with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()" is expected here
        warnings.simplefilter("ignore")
        for _ in range(at_step):
            scheduler.step()
    return scheduler


def _copy_atomic(src: Path, dst: Path) -> None:
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _under(module: str) -> str:
    """The name prefix of everything inside `module` (a name of model.named_modules())."""
    return module.rstrip(".") + "."


def restrict_training(model: nn.Module, module: str) -> None:
    """Only the parameters of `module` (a name of model.named_modules()) keep requires_grad; UserError if none."""
    prefix = _under(module)
    names = [n for n, _ in model.named_parameters() if n.startswith(prefix)]
    if not names:
        raise UserError(f"--train-only {module}: the {getattr(model, 'name', 'model')} model has no parameters "
                        "under that name (e.g. refiner, with --set refine.stride=4)")
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith(prefix))


def freeze_outside(model: nn.Module, module: str) -> None:
    """With `restrict_training`: every BatchNorm layer outside `module` in eval mode, so the frozen network stays
    frozen — its running statistics too (a train-mode forward would move them; BatchNorm3d is not covered by
    the --batchnorm policy). The model itself stays in train mode (its forward returns what the losses need)."""
    prefix = _under(module)
    for name, m in model.named_modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and not name.startswith(prefix):
            m.eval()


class Trainer:
    """One run of `config` on this process (one rank of a DDP world, or alone). Use `train()`."""

    def __init__(self, config: TrainConfig, ctx: DistContext, components: Components | None = None):
        self.config, self.ctx = config, ctx
        self.out = Path(config.out)
        self.precision = config.resolved_precision
        self.threads = config.threads or default_threads(ctx)
        torch.set_num_threads(self.threads)
        if ctx.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        prior = self._read_prior()
        torch.manual_seed(config.seed + ctx.rank)
        components = components or build_components(config, ctx.device, warm_start=prior is None)
        self.components = components
        self.model = components.model.to(ctx.device)
        if config.train_only:
            restrict_training(self.model, config.train_only)
        trained = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(trained, lr=config.lr, weight_decay=config.weight_decay,
                                           eps=config.adam_eps, foreach=True)
        self.scaler = torch.amp.GradScaler(ctx.device.type, enabled=self.precision == "fp16")
        self.step, self.samples_seen, self.wall_s = 0, 0, 0.0
        self.last_saved_step: int | None = None
        # recipe changes made on resume: [{"step": S, "changes": ["batch: 4 -> 16", ...]}], kept with the run
        self.history: list[dict[str, Any]] = []
        self.recent_losses: deque[float] = deque(maxlen=100)
        self._rng_per_rank: list[dict[str, Any]] | None = None
        # a continuation from a model file re-warms the lr: {"at": step continued from, "steps": ramp length}
        self.rewarm: dict[str, int] | None = None
        if prior is None:
            self.scheduler = make_scheduler(self.optimizer, config)
            self.frozen_bn = batchnorm2d_names(self.model, config.batchnorm)
        else:
            self._load_prior(prior)
        # --iters, else the network's own training iterations (22 at full size, 8 small: every cascade stage)
        self.iters = config.iters or getattr(getattr(self.model, "config", None), "train_iters", None) or 8
        self.step_module: nn.Module = TrainStep(self.model, components.loss_fn, self.iters, self.precision,
                                                ctx.device)
        if ctx.distributed:
            # find_unused_parameters: e.g. IVF's GRU1->GRU2 message encoders see no gradient with iters < phase2_start
            self.step_module = nn.parallel.DistributedDataParallel(
                self.step_module, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None,
                find_unused_parameters=True)

    # ----- resume -----
    def _read_prior(self) -> dict[str, Any] | None:
        """The state to resume from (None: a fresh run). Rank 0 reads it and sends it to the other ranks, so
        only rank 0 needs to see --out (multi-node runs without a shared file system)."""
        prior, problem = None, None
        if self.ctx.is_main:
            try:
                prior = self._read_prior_file()
            except UserError as exc:
                problem = str(exc)
        prior, problem = broadcast_object((prior, problem), self.ctx)
        if problem is not None:
            raise UserError(problem)
        return prior

    def _read_prior_file(self) -> dict[str, Any] | None:
        cfg = self.config
        if has_training_state(self.out) and not cfg.resume:
            raise UserError(f"{self.out} already holds a training state: pass --resume to continue it, "
                            "or choose another --out")
        prior = load_training_state(self.out) if cfg.resume else None
        if prior is not None:
            for option, given in (("--init", cfg.init), ("--continue", cfg.continue_from)):
                if given:
                    self.say(f"{option} is ignored when resuming: the weights come from the training state")
        elif cfg.continue_from:
            prior = state_from_checkpoint(cfg.continue_from, cfg)
            self.say(f"no training state in {self.out}: continuing from {cfg.continue_from} at step "
                     f"{prior['step']} (AdamW moments and random states start afresh)")
        elif cfg.resume:
            start = f"warm-starting from --init {cfg.init}" if cfg.init else "starting from scratch"
            self.say(f"no training state in {self.out}: step 0, {start}")
        return prior

    def _load_prior(self, prior: dict[str, Any]) -> None:
        old = TrainConfig.from_dict(prior["config"])
        locked, changed = self.config.differences(old)
        was = prior.get("precision_resolved")  # "auto" may resolve differently on another machine
        if was and was != self.precision and not any(c.startswith("precision:") for c in changed):
            changed.append(f"precision: {was} -> {self.precision} (what --precision {self.config.precision} "
                           "resolves to on this machine)")
        if locked:
            raise UserError(f"cannot resume {self.out} with a different {', '.join(locked)}: "
                            "start a new run (--out) and warm-start it with --init")
        if changed:
            self.say("resuming with changes (the continuation is no longer exact): " + "; ".join(changed))
        self.model.load_state_dict(prior["model"])
        # the layers frozen at step 0 stay frozen (states from before the choice froze every BatchNorm2d; a
        # continuation from a model file: its policy, "auto" of a from-scratch run having frozen none)
        frozen = prior.get("frozen_bn", batchnorm2d_names(self.model, "frozen"))
        if frozen is None:
            frozen = batchnorm2d_names(self.model, "train" if old.batchnorm == "auto" else old.batchnorm)
        self.frozen_bn = list(frozen)
        self.step, self.samples_seen = int(prior["step"]), int(prior["samples_seen"])
        self.history = list(prior.get("history", []))
        if old.steps != self.config.steps:  # an operational field, so not among `changed`, but it reshapes the lr
            changed = changed + [f"steps: {old.steps!r} -> {self.config.steps!r}"]
        if changed:
            self.history.append({"step": self.step, "changes": changed})
        self.wall_s = float(prior.get("wall_s", 0.0))
        if prior.get("last_loss") is not None:
            self.recent_losses.append(float(prior["last_loss"]))
        self.last_saved_step = self.step
        same_schedule = (old.lr, old.steps) == (self.config.lr, self.config.steps)
        self.rewarm = prior.get("rewarm")
        if prior["optimizer"] is None:  # a continuation from a model file: fresh moments, the schedule at its step
            self.scheduler = make_scheduler(self.optimizer, self.config, at_step=min(self.step, self.config.steps))
            # fresh AdamW moments at full lr would jolt the weights: ramp up again as OneCycle did at step 0
            self.rewarm = {"at": self.step, "steps": max(1, round(WARMUP_PCT * self.config.steps))}
            self.history[-1]["changes"].append(f"lr re-warmed over steps {self.step + 1}-"
                                               f"{self.step + self.rewarm['steps']} (from 1/{LR_DIV:g})")
        elif same_schedule:
            self.scheduler = make_scheduler(self.optimizer, self.config)
            self.optimizer.load_state_dict(prior["optimizer"])
            self.scheduler.load_state_dict(prior["scheduler"])
        else:
            # the new schedule, at the step it would have reached (OneCycle overwrites the groups' lr keys)
            self.say(f"learning-rate schedule rebuilt for lr {self.config.lr:g} over {self.config.steps} steps "
                     f"(was {old.lr:g} over {old.steps}), continuing at step {self.step}")
            self.optimizer.load_state_dict(prior["optimizer"])
            self.scheduler = make_scheduler(self.optimizer, self.config, at_step=min(self.step, self.config.steps))
        if self.scaler.is_enabled() and prior.get("scaler"):
            self.scaler.load_state_dict(prior["scaler"])
        rng = prior.get("rng") or []
        if len(rng) == self.ctx.world_size and int(prior.get("world_size", 1)) == self.ctx.world_size:
            self._rng_per_rank = rng
        elif rng:  # (a continuation from a model file has none and has said so)
            self.say(f"the state was written by {len(rng)} process(es), this run has {self.ctx.world_size}: "
                     "random states are reseeded (the data order continues)")
        if prior.get("dataset_len") is not None and int(prior["dataset_len"]) != len(self.components.dataset):
            self.say(f"the data set has {len(self.components.dataset)} items, the state's had "
                     f"{prior.get('dataset_len')}: the sample order differs from the original run's")

    # ----- output -----
    def say(self, message: str) -> None:
        """A notice from rank 0, on stderr (kept apart from the progress bar)."""
        if self.ctx.is_main:
            from tqdm import tqdm

            tqdm.write(f"ivf train: {message}", file=sys.stderr)

    def _loader(self) -> DataLoader:
        cfg, ctx = self.config, self.ctx
        sampler = SampleStream(len(self.components.dataset), seed=cfg.seed, start=self.samples_seen,
                               batch=cfg.batch, rank=ctx.rank, world_size=ctx.world_size)
        return DataLoader(
            SeededSamples(self.components.dataset), batch_size=cfg.batch, sampler=sampler,
            num_workers=cfg.workers, collate_fn=collate_samples, pin_memory=ctx.device.type == "cuda",
            persistent_workers=cfg.workers > 0, worker_init_fn=worker_init if cfg.workers > 0 else None,
            prefetch_factor=2 if cfg.workers > 0 else None,
            multiprocessing_context=worker_start_method() if cfg.workers > 0 else None,
            generator=torch.Generator())  # own generator: creating the iterator must not draw from the global RNG

    def _meta(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "model": cfg.model, "data": cfg.data, "steps": self.step, "batch": cfg.batch,
            "world_size": self.ctx.world_size,
            "crop": list(cfg.crop), "iters": self.iters, "lr": cfg.lr, "precision": self.precision,
            "seed": cfg.seed, "size": cfg.size, "samples_seen": self.samples_seen, "wall_s": round(self.wall_s, 3),
            "hardware": hardware_string(self.ctx, self.threads), "final_loss": self.last_loss,
            "commit": git_commit(), "init": cfg.init, "schedule_steps": cfg.steps, "history": self.history,
            "settings": list(cfg.settings), "batchnorm": cfg.batchnorm, "degrade_right": cfg.degrade_right,
            "frozen_bn_layers": len(self.frozen_bn), "train_only": cfg.train_only,
            "saved_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        }

    @property
    def last_loss(self) -> float | None:
        """Mean loss of the last (up to) 100 steps."""
        return sum(self.recent_losses) / len(self.recent_losses) if self.recent_losses else None

    def save(self) -> None:
        """Write state.pt (+ state_prev.pt) and model.pt, and a milestone copy at --keep-at steps.

        Collective under DDP: every rank contributes its RNG state; only rank 0 writes.
        """
        rng_all = gather_objects(capture_rng(self.ctx.device), self.ctx)
        if self.ctx.is_main:
            save_training_state(self.out, {
                "step": self.step, "samples_seen": self.samples_seen, "wall_s": self.wall_s,
                "last_loss": self.last_loss, "config": self.config.to_dict(),
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "scaler": self.scaler.state_dict(),
                "rng": rng_all, "world_size": self.ctx.world_size, "dataset_len": len(self.components.dataset),
                "history": self.history, "frozen_bn": self.frozen_bn, "rewarm": self.rewarm,
                "precision_resolved": self.precision,
            })
            self.components.save_model(self.out / MODEL_NAME, self.model, self._meta())
            if self.step in self.config.keep_at:
                _copy_atomic(self.out / MODEL_NAME, self.out / f"model_step{self.step:06d}.pt")
        self.last_saved_step = self.step
        barrier(self.ctx)

    # ----- the loop -----
    def _one_step(self, batch: dict[str, torch.Tensor], stop: StopRequest) -> tuple[float, float, bool]:
        """One optimizer step. Returns (loss, epe, stop flag) averaged/agreed over the ranks."""
        device = self.ctx.device
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        self.optimizer.zero_grad(set_to_none=True)
        loss, epe = self.step_module(batch)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        grad_norm = nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip, foreach=True)
        stats = torch.stack([loss.detach(), epe, grad_norm.float().to(device),
                             torch.tensor(float(stop.requested), device=device)])
        loss_v, epe_v, norm_v, stop_v = (all_reduce_sum(stats, self.ctx) / self.ctx.world_size).tolist()
        if not math.isfinite(loss_v) or (not self.scaler.is_enabled() and not math.isfinite(norm_v)):
            what = "loss" if not math.isfinite(loss_v) else "gradient norm"
            kept = (f"the last good checkpoint (step {self.last_saved_step}) in {self.out} is kept"
                    if self.last_saved_step else "no checkpoint had been written yet")
            raise NonFiniteLossError(
                f"the {what} became {loss_v if what == 'loss' else norm_v} at step {self.step + 1}: training "
                f"stopped before updating the weights; {kept}. Resume it (--resume) with a lower --lr "
                f"(now {self.config.lr:g}) or with --precision fp32 (now {self.precision}).")
        self._apply_rewarm(self.step + 1)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        return loss_v, epe_v, stop_v > 0

    def lr_factor(self, n: int) -> float:
        """The re-warm's factor on the scheduled lr of step n (1-based): 1/LR_DIV right after a continuation,
        rising linearly to 1 over the ramp; 1 for every other run and step."""
        if self.rewarm is None or n <= self.rewarm["at"]:
            return 1.0
        return min(1.0, 1 / LR_DIV + (1 - 1 / LR_DIV) * (n - self.rewarm["at"] - 1) / self.rewarm["steps"])

    def _apply_rewarm(self, n: int) -> None:
        factor = self.lr_factor(n)
        if factor < 1.0:
            for group, scheduled in zip(self.optimizer.param_groups, self.scheduler.get_last_lr()):
                group["lr"] = scheduled * factor

    def run(self, stop_at: int | None = None,
            on_step: Callable[[Trainer, dict[str, float]], None] | None = None) -> TrainResult:
        """Train until config.steps (or `stop_at`, or a signal), saving on the way and at the end."""
        cfg, ctx = self.config, self.ctx
        if self.step >= cfg.steps:
            self.say(f"{self.out} is already at step {self.step} of {cfg.steps}: nothing to do")
            return TrainResult(self.step, False, self.out, self.last_loss or float("nan"))
        from tqdm import tqdm

        log = CsvLog(self.out / LOG_NAME, resume_step=self.step) if ctx.is_main else None
        self.model.train()
        freeze_batchnorm2d(self.model, self.frozen_bn)
        if cfg.train_only:
            freeze_outside(self.model, cfg.train_only)
        loader_iter = iter(self._loader())
        if self._rng_per_rank is not None:  # after building everything, so nothing above shifts the streams
            restore_rng(self._rng_per_rank[ctx.rank], ctx.device)
        bar = tqdm(total=cfg.steps, initial=self.step, disable=not (ctx.is_main and cfg.progress),
                   dynamic_ncols=True, mininterval=1.0, desc=f"train {cfg.model}-{cfg.size}")
        sums = {"loss": 0.0, "epe": 0.0, "n": 0}
        interrupted = False
        session_start = last_log = last_tick = time.perf_counter()
        wall_at_start = self.wall_s
        try:
            with StopRequest(self.say) as stop:
                while self.step < cfg.steps:
                    loss_v, epe_v, stop_now = self._one_step(next(loader_iter), stop)
                    self.step += 1
                    self.samples_seen += cfg.batch * ctx.world_size
                    now = time.perf_counter()
                    step_s, last_tick = now - last_tick, now
                    self.wall_s = wall_at_start + (now - session_start)
                    self.recent_losses.append(loss_v)
                    sums["loss"] += loss_v
                    sums["epe"] += epe_v
                    sums["n"] += 1
                    lr = self.scheduler.get_last_lr()[0] * self.lr_factor(self.step + 1)
                    bar.set_postfix(loss=f"{loss_v:.3f}", epe=f"{epe_v:.3f}", lr=f"{lr:.2e}",
                                    s_step=f"{step_s:.2f}", refresh=False)
                    bar.update(1)
                    if log is not None and (self.step % cfg.log_every == 0 or self.step == cfg.steps):
                        n = sums["n"]
                        log.append(self.step, sums["loss"] / n, sums["epe"] / n, lr, (now - last_log) / n,
                                   self.wall_s)
                        sums, last_log = {"loss": 0.0, "epe": 0.0, "n": 0}, now
                    if on_step is not None:
                        on_step(self, {"step": self.step, "loss": loss_v, "epe": epe_v, "lr": lr})
                    # alone, a signal that came after this step's sync stops now; under DDP the ranks agree on
                    # it at the next step's reduction
                    stop_now = stop_now or (stop.requested and not ctx.distributed)
                    interrupted = stop_now or (stop_at is not None and self.step >= stop_at)
                    if (interrupted or self.step % cfg.ckpt_every == 0 or self.step in cfg.keep_at
                            or self.step == cfg.steps):
                        self.save()
                    if interrupted:
                        self.say(f"stopped at step {self.step}; continue with --resume")
                        break
        finally:
            bar.close()
        return TrainResult(self.step, interrupted, self.out, self.last_loss or float("nan"))


def train(config: TrainConfig, components: Components | None = None, *, stop_at: int | None = None,
          on_step: Callable[[Trainer, dict[str, float]], None] | None = None) -> TrainResult:
    """Run `config` (joining the torchrun process group when launched by torchrun) and return where it ended.

    components: the model/data/loss to train (default: built from the config); stop_at: stop and save after
    this step as a signal would; on_step(trainer, {"step", "loss", "epe", "lr"}) is called after every step.
    """
    ctx = init_distributed(config.device)
    trainer: Trainer | None = None
    try:
        trainer = Trainer(config, ctx, components)
        result = trainer.run(stop_at=stop_at, on_step=on_step)
    except BaseException:
        _leave(ctx, trainer, wait=False)  # no barrier: a rank that failed alone must not hang the others
        raise
    _leave(ctx, trainer, wait=True)
    return result


def _leave(ctx: DistContext, trainer: Trainer | None, wait: bool) -> None:
    """Leave the process group, first freeing the DDP wrapper (its reducer holds the group). The trainer can sit in
    a reference cycle (torch's lazy imports keep a frame of its __init__), so without this the reducer and gloo's
    threads lived on until a later collection - at interpreter exit a rank could abort ("terminate called without
    an active exception", seen once in CI)."""
    if ctx.distributed:
        if trainer is not None:
            trainer.step_module = nn.Identity()
        gc.collect()
    shutdown_distributed(ctx, wait=wait)
