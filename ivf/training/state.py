"""The resumable training state on disk: atomic writes, RNG capture, `state.pt` / `state_prev.pt`, the CSV log.

The state file holds only tensors, plain containers and primitives, so it loads with
`torch.load(..., weights_only=True)`:
    {"format": "ivf-train-state", "version": 1, "step", "samples_seen", "wall_s", "last_loss",
     "config": TrainConfig.to_dict(), "model": state_dict, "optimizer", "scheduler", "scaler",
     "rng": [one capture_rng() dict per rank], "world_size", "dataset_len"}
"""
from __future__ import annotations

import csv
import os
import random
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ivf.errors import UserError
from ivf.files import atomic_file

STATE_FORMAT = "ivf-train-state"
STATE_VERSION = 1
STATE_NAME = "state.pt"
PREV_STATE_NAME = "state_prev.pt"
LOG_NAME = "train_log.csv"
LOG_FIELDS = ("step", "loss", "epe", "lr", "seconds", "wall_time")


def atomic_save(obj: Any, path: str | Path) -> None:
    """torch.save `obj` to `path` so that `path` is either the old file or the complete new one, never a part.

    Writes a temporary file in the same directory, fsyncs it, then os.replace()s it over `path`.
    """
    with atomic_file(path) as f:
        torch.save(obj, f)


def capture_rng(device: torch.device) -> dict[str, Any]:
    """This process's python, numpy, torch (and CUDA device) RNG states as weights_only-loadable values."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state = {
        "python": random.getstate(),  # (version, tuple of 625 ints, gauss_next)
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "torch": torch.get_rng_state(),
        "cuda": None,
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def restore_rng(state: dict[str, Any], device: torch.device) -> None:
    """Inverse of `capture_rng`."""
    version, keys, gauss_next = state["python"]
    random.setstate((version, tuple(keys), gauss_next))
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and state.get("cuda") is not None:
        torch.cuda.set_rng_state(state["cuda"], device)


def save_training_state(out_dir: str | Path, state: dict[str, Any]) -> Path:
    """Write `out_dir/state.pt` atomically, keeping the previous one as `state_prev.pt`. Returns the path.

    If the process dies between the two renames only `state_prev.pt` exists; `load_training_state` falls back to it.
    """
    out_dir = Path(out_dir)
    path, prev = out_dir / STATE_NAME, out_dir / PREV_STATE_NAME
    state = {"format": STATE_FORMAT, "version": STATE_VERSION, **state}
    out_dir.mkdir(parents=True, exist_ok=True)
    # Write the new file first: a failure here leaves state.pt and state_prev.pt as they were.
    with atomic_file(path) as f:
        torch.save(state, f)
        if path.exists():
            os.replace(path, prev)
    return path


def has_training_state(out_dir: str | Path) -> bool:
    """Whether `out_dir` holds a training state (state.pt, or the state_prev.pt left by an interrupted write)."""
    out_dir = Path(out_dir)
    return (out_dir / STATE_NAME).exists() or (out_dir / PREV_STATE_NAME).exists()


def read_state_file(path: str | Path) -> dict[str, Any]:
    """Load one state file (weights_only=True) and check its format; raises UserError when unreadable."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, corrupt or foreign file
        raise UserError(f"cannot read the training state {path}: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise UserError(f"{path} is not an ivf training state (is it a model checkpoint? use --init for those)")
    if state.get("version", 0) > STATE_VERSION:
        raise UserError(f"{path} was written by a newer ivf (state version {state['version']}): update ivf")
    return state


def load_training_state(out_dir: str | Path) -> dict[str, Any] | None:
    """The newest readable state in `out_dir` (state.pt, else state_prev.pt with a warning); None when there is none."""
    out_dir = Path(out_dir)
    path, prev = out_dir / STATE_NAME, out_dir / PREV_STATE_NAME
    if path.exists():
        try:
            return read_state_file(path)
        except UserError as exc:
            if not prev.exists():
                raise
            warnings.warn(f"{exc}; resuming from the previous state {prev}", stacklevel=2)
    if prev.exists():
        if not path.exists():
            warnings.warn(f"{path} is missing; resuming from the previous state {prev}", stacklevel=2)
        return read_state_file(prev)
    return None


def state_from_checkpoint(path: str | Path, config: Any) -> dict[str, Any]:
    """A training state rebuilt from a model checkpoint that `ivf train` wrote (`model.pt`, a kept
    `model_stepNNNNNN.pt`, or the fp16 copy committed at a milestone): what `--continue CKPT` resumes when the
    run's own state is gone (its state lives outside the repo; the committed weights survive a new machine).

    The weights, step, samples seen (so the data order goes on where it stopped), wall time and recipe history
    come from the checkpoint's meta; the learning-rate schedule is rebuilt at that step. What a model file does
    not hold starts afresh and is written into the run's history: AdamW's moments, the random states, and
    (for an fp16 copy) the weights' low bits. `config` is the new run's TrainConfig; the checkpoint's locked
    fields (model, size, seed, settings) must match it, as on --resume.
    """
    from ivf.models.checkpoint import read_checkpoint

    ckpt = read_checkpoint(path)
    meta = ckpt.meta
    missing = [k for k in ("steps", "samples_seen", "seed", "size") if k not in meta]
    if ckpt.arch is None or missing:
        raise UserError(f"--continue {path}: not a checkpoint written by ivf train (no {', '.join(missing) or 'arch'} "
                        "in its meta); warm-start from it with --init instead")
    if meta.get("batchnorm") == "auto" and meta.get("init"):
        raise UserError(f"--continue {path}: its run froze the BatchNorm2d layers its --init filled, which the "
                        "checkpoint does not record; continue that run from its state (--resume) or start anew")
    old = type(config).from_dict({
        **config.to_dict(), "model": meta.get("model", ckpt.arch), "size": meta["size"], "seed": int(meta["seed"]),
        "settings": tuple(meta.get("settings") or ()), "steps": int(meta.get("schedule_steps") or config.steps),
        "batch": int(meta.get("batch", config.batch)), "crop": tuple(meta.get("crop", config.crop)),
        "iters": meta.get("iters", config.iters), "lr": float(meta.get("lr", config.lr)),
        "precision": config.precision, "batchnorm": meta.get("batchnorm", "frozen"),
        "degrade_right": bool(meta.get("degrade_right", True))})
    step = int(meta["steps"])
    weights = {k: v.float() if v.is_floating_point() else v for k, v in ckpt.state_dict.items()}
    half = any(v.dtype == torch.float16 for v in ckpt.state_dict.values())
    note = (f"continued from the model checkpoint {Path(path).name} (its data: {meta.get('data')}; trained so far "
            f"on {meta.get('hardware', 'unrecorded hardware')}): AdamW moments "
            "and random states start afresh" + (", weights from fp16" if half else ""))
    return {"format": STATE_FORMAT, "version": STATE_VERSION, "step": step,
            "samples_seen": int(meta["samples_seen"]), "wall_s": float(meta.get("wall_s", 0.0)),
            "last_loss": meta.get("final_loss"), "config": old.to_dict(), "model": weights, "optimizer": None,
            "scheduler": None, "scaler": None, "rng": [], "world_size": int(meta.get("world_size", 1)),
            "dataset_len": None, "precision_resolved": meta.get("precision"),
            "history": list(meta.get("history") or []) + [{"step": step, "changes": [note]}],
            "frozen_bn": None}


class CsvLog:
    """`train_log.csv`: one row per logged step (step, mean loss, mean EPE, lr, seconds per step, wall time in s).

    Opening it for a run that resumes at step S drops rows after S (written after the last checkpoint by a run
    that was then killed), so the log continues exactly where the state does.
    """

    def __init__(self, path: str | Path, resume_step: int = 0):
        self.path = Path(path)
        if resume_step == 0 or not self.path.exists():
            self._rewrite([])
        else:
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if r.get("step") and int(r["step"]) <= resume_step]
            self._rewrite(rows)

    def _rewrite(self, rows: list[dict[str, str]]) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=LOG_FIELDS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, self.path)

    def append(self, step: int, loss: float, epe: float, lr: float, seconds: float, wall_time: float) -> None:
        """Add one row and flush it to disk."""
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([step, f"{loss:.6g}", f"{epe:.6g}", f"{lr:.6g}", f"{seconds:.4g}",
                                    f"{wall_time:.1f}"])

    def rows(self) -> list[dict[str, str]]:
        with open(self.path, newline="") as f:
            return list(csv.DictReader(f))
