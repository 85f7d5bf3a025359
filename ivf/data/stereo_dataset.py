"""The base of every stereo dataset: the sample format, augmentation draws, `name*N` repeats.

Every dataset returns a dict sample:
  left, right: 3×H×W float32 in 0..255 (RGB; grey tiled); disp: 1×H×W float32 left-view disparity px, NaN
  where unknown; valid: 1×H×W bool (finite, > 0, < max_disp, and the dataset's own mask); name: str.
With an `Augmentor`, samples are crops of its size, `right` is the degraded right view aligned to H×W
(I_R↑), and `left_degraded` (I_L', 3×H×W), `factor` (float) and `color` (str) are added.

Randomness of augmentation: sample i of epoch e uses numpy Generator([seed, e, i]); call `set_epoch(e)` from
the training loop (with non-persistent DataLoader workers) for fresh draws each epoch.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from ivf.data.augment import Augmentor
from ivf.errors import UserError
from ivf.metrics import MAX_DISP


def to_tensor_sample(raw: dict) -> dict:
    """Numpy raw sample (H×W×3 images, H×W disp/valid) → the tensor sample described in the module doc."""
    out = {}
    for key in ("left", "right", "left_degraded"):
        if key in raw:
            img = np.asarray(raw[key], np.float32)
            out[key] = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))  # 3,H,W
    out["disp"] = torch.from_numpy(np.ascontiguousarray(raw["disp"], np.float32)[None])  # 1,H,W
    out["valid"] = torch.from_numpy(np.ascontiguousarray(raw["valid"], bool)[None])  # 1,H,W
    out["name"] = str(raw.get("name", ""))
    for key in ("factor", "color"):
        if key in raw:
            out[key] = raw[key]
    return out


class StereoDataset(Dataset):
    """Base class: subclasses implement `__len__` and `load(index) -> raw numpy sample`.

    raw sample: left/right H×W×3 (uint8 or float 0..255), disp H×W float32 (NaN unknown), valid H×W bool,
    name str, sparse bool (GT with holes: KITTI-style augmentation).
    """

    sparse = False

    def __init__(self, augment: Augmentor | None = None, seed: int = 0, max_disp: float = MAX_DISP):
        self.augment = augment
        self.seed = int(seed)
        self.max_disp = float(max_disp)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Use fresh augmentation draws (and, for synthetic data, fresh scenes) for this epoch."""
        self.epoch = int(epoch)

    def load(self, index: int) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def raw(self, index: int) -> dict:
        """The numpy sample before augmentation (valid already includes finite, > 0, < max_disp)."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {type(self).__name__} of length {len(self)}")
        sample = self.load(index)
        sample.setdefault("sparse", self.sparse)
        disp = sample["disp"]
        valid = np.isfinite(disp) & (disp > 0) & (disp < self.max_disp)
        if sample.get("valid") is not None:
            valid &= sample["valid"]
        sample["valid"] = valid
        return sample

    def __getitem__(self, index: int) -> dict:
        return self.sample(index)

    def sample(self, index: int, draw: int = 0) -> dict:
        """Augmented tensor sample; `draw` > 0 gives another augmentation of the same pair (repeated entries)."""
        _one_opencv_thread_in_workers()
        sample = self.raw(index)
        if self.augment is not None:
            key = [self.seed, self.epoch, int(index)] + ([int(draw)] if draw else [])
            sample = self.augment(sample, np.random.default_rng(key))
        return to_tensor_sample(sample)


class Repeated(Dataset):
    """A dataset listed `times` times (`name*N` weighting): copy c of pair i is its own augmentation draw,
    so the copies are not identical samples."""

    def __init__(self, dataset: StereoDataset, times: int):
        self.dataset, self.times = dataset, int(times)

    def __len__(self) -> int:
        return len(self.dataset) * self.times

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for a repeated dataset of length {len(self)}")
        draw, i = divmod(int(index), len(self.dataset))
        return self.dataset.sample(i, draw)


_CV2_CONFIGURED_PID = None


def _one_opencv_thread_in_workers() -> None:
    """In a DataLoader worker, let OpenCV use one thread: the workers already use the cores in parallel."""
    global _CV2_CONFIGURED_PID
    if _CV2_CONFIGURED_PID != os.getpid() and torch.utils.data.get_worker_info() is not None:
        import cv2

        cv2.setNumThreads(1)
        _CV2_CONFIGURED_PID = os.getpid()


def check_root(root: str | Path, what: str) -> Path:
    """`root` as a Path; a UserError naming `what` when it is missing or not a folder."""
    r = Path(root).expanduser()
    if not r.exists():
        raise UserError(f"{what} root not found: {r}")
    if not r.is_dir():
        raise UserError(f"{what} root {r} is a file, not a folder")
    return r
