"""The process a run lives in: a coordinated stop on SIGINT/SIGTERM, the thread count, the data workers' start
method, and the provenance kept with every checkpoint (hardware, source commit)."""
from __future__ import annotations

import multiprocessing
import os
import platform
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ivf.training.distributed import DistContext


class StopRequest:
    """SIGINT/SIGTERM handler: the first signal asks the loop to finish the current step, save and exit.

    A repeated signal more than 2 s later aborts at once (KeyboardInterrupt; the last checkpoint stays intact);
    repeats within 2 s are ignored, because torchrun forwards the terminal's Ctrl-C to workers that already got it.
    """

    def __init__(self, announce: Callable[[str], None]):
        self.requested = False
        self._first_at = 0.0
        self._previous: dict[int, Any] = {}
        self._announce = announce

    def _handle(self, signum: int, _frame) -> None:
        if not self.requested:
            self.requested, self._first_at = True, time.monotonic()
            self._announce(f"{signal.Signals(signum).name}: finishing this step, saving, then exiting "
                           "(signal again to abort without saving)")
        elif time.monotonic() - self._first_at > 2.0:
            self.restore()
            raise KeyboardInterrupt

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def __exit__(self, *exc) -> None:
        self.restore()


def hardware_string(ctx: DistContext, threads: int) -> str:
    """e.g. '2 x NVIDIA H100 80GB HBM3' or 'Intel(R) Xeon(R) Processor, 2 threads x 1 process'."""
    if ctx.device.type == "cuda":
        return f"{ctx.world_size} x {torch.cuda.get_device_name(ctx.device)}"
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    procs = f"{ctx.world_size} process{'es' if ctx.world_size > 1 else ''}"
    return f"{cpu}, {threads} thread{'s' if threads > 1 else ''} x {procs}"


def git_commit() -> str | None:
    """The ivf source tree's commit hash (with '+dirty' for uncommitted changes), or None without git."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")



def default_threads(ctx: DistContext) -> int:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // ctx.local_world_size)


def worker_start_method() -> str | None:
    """forkserver where the platform has it: a worker forked from a process that already ran OpenCV/OpenMP
    threads can deadlock. Elsewhere (Windows) the platform default, spawn, is already safe."""
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else None


# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's largest mmap threshold on 64-bit systems


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep and reuse freed memory instead of returning it to the kernel (glibc only; elsewhere
    a no-op returning False). A CPU training step allocates and frees hundreds of MB in blocks of a few MB (the
    convex upsampling's B,9,s²,h,w weights, every iteration of both branches); by default glibc serves blocks
    over its mmap threshold with fresh pages and unmaps them when freed, so every step page-faults and zeroes
    them again. Raising the mmap threshold to its maximum (32 MB) and the trim threshold far above a step's
    footprint keeps those blocks in the heap. The process's resident memory then stays near its peak: meant for
    training processes, set before the model is built."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(name)
        settings = ((M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX), (M_TRIM_THRESHOLD, 1 << 34), (M_TOP_PAD, 256 << 20))
        return all(libc.mallopt(param, ctypes.c_int(min(value, 2**31 - 1))) == 1 for param, value in settings)
    except (OSError, AttributeError):
        return False
