"""Process group (DDP through `torchrun`) and the deterministic, resumable sample order.

One training run sees one global stream of samples g = 0, 1, 2, ...: sample g is item `perm_e[g mod N]` of the
dataset (N items), where `perm_e` is a seeded permutation of epoch e = g div N. At each step the world consumes
the next `batch * world_size` stream positions; rank r takes positions r, r + W, r + 2W, ... of them (as
`DistributedSampler` interleaves). Each sample also gets its own seed derived from (seed, g), and the dataset
wrapper seeds every RNG from it before building the sample, and tells datasets with `set_epoch` (ivf.data's,
whose augmentation draws from Generator([seed, epoch, index])) the sample's epoch, so augmentation depends
neither on which worker made it nor on what that worker did before. Resuming only needs the number of samples
already consumed.
"""
from __future__ import annotations

import os
import random
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import ConcatDataset, Dataset, Sampler, get_worker_info

from ivf.errors import UserError


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: rank within world_size processes, on `device` (cuda:LOCAL_RANK under torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        """True on the one process that writes checkpoints, logs and the progress bar."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str = "cpu") -> DistContext:
    """Read torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK; env:// rendezvous) and join the process group.

    Without torchrun (no WORLD_SIZE or WORLD_SIZE=1) nothing is initialised. The backend is nccl on CUDA and gloo
    on the CPU; under torchrun each process uses GPU LOCAL_RANK.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world_size)))
    use_cuda = device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise UserError("--device cuda was asked for but torch sees no CUDA GPU: use --device cpu")
    if world_size > 1:
        torch_device = torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
        if use_cuda:
            torch.cuda.set_device(torch_device)
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
    else:
        torch_device = torch.device(device)
    return DistContext(rank=rank, world_size=world_size, local_rank=local_rank, local_world_size=local_world,
                       device=torch_device)


def shutdown_distributed(ctx: DistContext, wait: bool = True) -> None:
    """Leave the process group (after a barrier when `wait`, so no rank exits while another still writes)."""
    if ctx.distributed and dist.is_initialized():
        if wait:
            dist.barrier()
        dist.destroy_process_group()


def all_reduce_sum(values: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """Sum a small tensor over all ranks (identity on one process). values: any shape, on ctx.device."""
    if ctx.distributed:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def gather_objects(obj: Any, ctx: DistContext) -> list[Any]:
    """Every rank's `obj` (picklable), in rank order, on every rank."""
    if not ctx.distributed:
        return [obj]
    out: list[Any] = [None] * ctx.world_size
    dist.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, ctx: DistContext) -> Any:
    """Rank 0's `obj` (picklable) on every rank."""
    if not ctx.distributed:
        return obj
    box = [obj if ctx.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def sample_seed(seed: int, position: int) -> int:
    """The RNG seed of global stream position `position` (a 32-bit int, well mixed by SeedSequence)."""
    return int(np.random.SeedSequence([seed, position]).generate_state(1, np.uint32)[0])


def epoch_permutation(num_items: int, seed: int, epoch: int) -> torch.Tensor:
    """The dataset order of one epoch: a permutation of range(num_items) fixed by (seed, epoch)."""
    gen = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(num_items, generator=gen)


class SampleStream(Sampler):
    """Infinite sampler over the global stream from `start`, yielding (item index, sample seed, epoch) for one rank.

    Consecutive `batch` yields form one step's batch on this rank. The stream does not depend on the batch size
    or the number of ranks, only on (num_items, seed).
    """

    def __init__(self, num_items: int, *, seed: int, start: int, batch: int, rank: int = 0, world_size: int = 1):
        if num_items < 1:
            raise UserError("the training data set is empty: check --data")
        self.num_items, self.seed, self.start = num_items, seed, start
        self.batch, self.rank, self.world_size = batch, rank, world_size

    def positions(self) -> Iterator[int]:
        """Global stream positions this rank consumes, in order."""
        step_base = self.start
        while True:
            for k in range(self.batch):
                yield step_base + self.rank + k * self.world_size
            step_base += self.batch * self.world_size

    def __iter__(self) -> Iterator[tuple[int, int, int]]:
        cached_epoch, perm = -1, None
        for g in self.positions():
            epoch = g // self.num_items
            if epoch != cached_epoch:
                cached_epoch, perm = epoch, epoch_permutation(self.num_items, self.seed, epoch)
            yield int(perm[g % self.num_items]), sample_seed(self.seed, g), epoch


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def set_dataset_epoch(dataset: Dataset, epoch: int) -> None:
    """Call `set_epoch(epoch)` on the dataset, or on every part of a ConcatDataset, where it exists."""
    if isinstance(dataset, ConcatDataset):
        for part in dataset.datasets:
            set_dataset_epoch(part, epoch)
    elif hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)


class SeededSamples(Dataset):
    """Wraps a map-style dataset so that item (index, seed, epoch) is built in that epoch (`set_epoch`) with the
    python, numpy and torch RNGs seeded by `seed`.

    In a worker process the global RNGs are simply reseeded; in the main process (workers=0) their states are
    saved and restored around the call, so the model's RNG stream is not disturbed by data loading.
    """

    def __init__(self, dataset: Dataset):
        self.dataset = dataset
        self._epoch: int | None = None

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int, int]) -> dict[str, Any]:
        index, seed, epoch = key
        if epoch != self._epoch:  # per process: each worker holds its own copy of the dataset
            set_dataset_epoch(self.dataset, epoch)
            self._epoch = epoch
        if get_worker_info() is not None:
            _seed_all(seed)
            return self.dataset[index]
        saved = (random.getstate(), np.random.get_state(), torch.get_rng_state())
        try:
            _seed_all(seed)
            return self.dataset[index]
        finally:
            random.setstate(saved[0])
            np.random.set_state(saved[1])
            torch.set_rng_state(saved[2])


BATCH_KEYS = ("left", "right", "left_degraded", "disp", "valid")


def collate_samples(samples: Sequence[dict[str, Any]]) -> dict[str, torch.Tensor]:
    """Stack the keys training uses (left, right, left_degraded when present, disp, valid) into batch tensors.

    Other keys of the sample dicts (names, metadata) are dropped, so datasets may carry anything extra.
    left/right/left_degraded: B,3,H,W float32 0..255; disp: B,1,H,W float32 (NaN invalid); valid: B,1,H,W bool.
    """
    out = {}
    for key in BATCH_KEYS:
        if key not in samples[0] or samples[0][key] is None:
            if key == "left_degraded":
                continue
            raise UserError(f"training samples need the key {key!r}; the data set gave {sorted(samples[0])}")
        out[key] = torch.stack([torch.as_tensor(s[key]) for s in samples])
    return out


def worker_init(_worker_id: int) -> None:
    """DataLoader worker set-up: one thread each (the cores belong to the training step), Ctrl-C left to the main
    process, which finishes the step and saves before exiting."""
    import signal

    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
