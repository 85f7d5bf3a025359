"""The app's result cache: an LRU of model results bounded by count and by bytes (traces and cost volumes are
large), so a long-running server does not grow with every distinct run; and `mapped`, which moves a kept run's
cost volumes out of memory into a memory-mapped file of its run folder."""
from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ivf.files import atomic_path

if TYPE_CHECKING:  # app.session imports this module
    from app.session import ModelResult


def mapped(tensor, path: Path):
    """`tensor` (CPU, any dtype) written once to `path` (.npy of its raw bytes) and read back memory-mapped
    (copy-on-write): the same values, but only the pages a reader touches count in the process's RSS, and the
    kernel may drop them again under pressure. A probe click reads one pixel's column of a volume."""
    import torch

    t = tensor.detach().cpu().contiguous()
    raw = t.view(-1).view(torch.uint8).numpy()  # bfloat16 has no numpy dtype: keep the bytes
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, raw)
    back = torch.from_numpy(np.load(path, mmap_mode="c"))
    return back.view(t.dtype).view(t.shape)


def nbytes(obj: Any, depth: int = 0, seen: set | None = None) -> int:
    """Bytes of the numpy arrays / torch tensors inside obj (lists, dicts, dataclasses), each buffer counted once
    (a result's records and its Prediction's trace hold the same tensors; a view shares its base's memory)."""
    seen = set() if seen is None else seen
    if depth > 6 or obj is None:
        return 0
    if isinstance(obj, np.ndarray):
        base = obj if obj.base is None else obj.base
        key, size = ("np", id(base)), getattr(base, "nbytes", obj.nbytes)
    elif hasattr(obj, "untyped_storage"):  # a torch tensor
        storage = obj.untyped_storage()
        key, size = ("torch", storage.data_ptr()), storage.nbytes()
    else:
        if isinstance(obj, dict):
            items = obj.values()
        elif isinstance(obj, (list, tuple)):
            items = obj
        elif hasattr(obj, "__dataclass_fields__"):
            items = [getattr(obj, f) for f in obj.__dataclass_fields__]
        else:
            return 0
        return sum(nbytes(v, depth + 1, seen) for v in items)
    if key in seen:
        return 0
    seen.add(key)
    return int(size)


class ResultCache:
    """LRU of ModelResults keyed by a hashable tuple, bounded by `max_entries` and by `max_bytes` (traces and
    cost volumes are large: a 640k-pixel IVF run holds about 100 MB); the newest entry is always kept."""

    def __init__(self, max_entries: int = 24, max_bytes: int = 1 << 30) -> None:
        if max_entries < 1 or max_bytes < 1:
            raise ValueError("max_entries and max_bytes must be >= 1")
        self.max_entries, self.max_bytes = max_entries, max_bytes
        self._items: OrderedDict[tuple, ModelResult] = OrderedDict()
        self._sizes: dict[tuple, int] = {}
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    @property
    def nbytes(self) -> int:
        """Bytes held now (as counted when each result was stored or last grew)."""
        return sum(self._sizes.values())

    def get(self, key: tuple) -> ModelResult | None:
        with self._lock:
            item = self._items.get(key)
            if item is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return item

    def put(self, key: tuple, value: ModelResult) -> None:
        """Store (or re-store, after its case volumes were added) a result; evict the oldest beyond the bounds."""
        with self._lock:
            self._items[key] = value
            self._sizes[key] = value.nbytes
            self._items.move_to_end(key)
            while len(self._items) > 1 and (len(self._items) > self.max_entries or self.nbytes > self.max_bytes):
                old, _ = self._items.popitem(last=False)
                self._sizes.pop(old, None)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._sizes.clear()

    def __len__(self) -> int:
        return len(self._items)
