"""Seconds per training step (forward + backward + AdamW) of the small models, with the full-size IGEV
step timed in the same run as the reference ratio (the host's speed drifts: compare within one run).

    python benchmarks/train_step.py [--batch 4] [--crop 192 256] [--iters 8] [--precision auto|bf16|fp32] [--rounds 3]
        [--depthwise fp32|bf16|both] [--batchnorm frozen|train|auto] [--compile off|on|both]
        [--layout contiguous|channels_last|both]
        [--models ivf:small,ivf:small:corr.backbone=convnext_atto,igev:small,mc:small,igev:full]

A model spec is NAME:SIZE[:SETTING[;SETTING]] with `--set`-style settings (ivf.models.settings).

Models are stepped round-robin so drift hits every model alike; in each round a model runs one untimed step
and then the timed one (as in training, where steps follow each other; a step right after another model's
step pays for cold caches and re-grown allocations). The median of the rounds is printed, with the median number
of minor page faults of a timed step (fresh pages the kernel had to map and zero: see --malloc).
"""
from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch

from ivf.losses import model_loss
from ivf.models import load
from ivf.nn.blocks import CPUDepthwiseConv2d
from ivf.training.components import batchnorm2d_names, freeze_batchnorm2d


def make_step(name: str, size: str, batch: int, crop: tuple[int, int], iters: int, precision: str,
              settings: tuple[str, ...] = (), depthwise_fp32: bool = True, batchnorm: str = "frozen",
              compiled: bool = False, channels_last: bool = False):
    model = load(name, size=size, random_weights=True, settings=settings)
    layout = torch.channels_last if channels_last else torch.contiguous_format
    for p in model.parameters():  # the 4-D weights (and so the 2-D convolutions' outputs) in NHWC
        if p.dim() == 4:
            p.data = p.data.contiguous(memory_format=layout)
    if not depthwise_fp32:  # back to plain Conv2d: depthwise convolutions under bf16 autocast too
        for m in model.modules():
            if type(m) is CPUDepthwiseConv2d:
                m.__class__ = torch.nn.Conv2d
    model.train()
    freeze_batchnorm2d(model, batchnorm2d_names(model, batchnorm))  # the trainer's --batchnorm policy
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=1e-5, eps=1e-8, foreach=True)
    h, w = crop
    g = torch.Generator().manual_seed(0)
    left = (torch.rand(batch, 3, h, w, generator=g) * 255).contiguous(memory_format=layout)
    right = (torch.rand(batch, 3, h, w, generator=g) * 255).contiguous(memory_format=layout)
    gt = torch.rand(batch, 1, h, w, generator=g) * 64
    dtype = torch.bfloat16 if precision == "bf16" else None
    net = torch.compile(model) if compiled else model  # inductor: the forward, and so its backward

    def step() -> float:
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=dtype, enabled=dtype is not None):
            pred = net(left, right, iters=iters, left_degraded=left)
            loss, _ = model_loss(name, pred, gt)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        return time.perf_counter() - t

    def forward() -> None:  # the step's forward alone, without autograd (to count its FLOPs by module)
        with torch.no_grad(), torch.autocast("cpu", dtype=dtype, enabled=dtype is not None):
            net(left, right, iters=iters, left_degraded=left)

    return model, step, forward


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop", type=int, nargs=2, default=(192, 256))
    ap.add_argument("--iters", type=int, default=8)
    ap.add_argument("--precision", default="auto", choices=["auto", "bf16", "fp32"],
                    help="auto (default): bf16 where the CPU does it in hardware, else fp32, as ivf train")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--depthwise", default="fp32", choices=["fp32", "bf16", "both"],
                    help="depthwise convolutions in fp32 under bf16 autocast (the library's default), in bf16 "
                         "(plain autocast), or both side by side")
    ap.add_argument("--batchnorm", default="frozen", choices=["frozen", "train", "auto"],
                    help="BatchNorm2d policy as `ivf train --batchnorm` (default frozen: the shipped recipe, "
                         "tools/train_recipe2.py)")
    ap.add_argument("--compile", default="off", choices=["off", "on", "both"],
                    help="torch.compile (inductor) the model's forward, and so its backward; both: each model "
                         "plain and compiled side by side (the warm-up step pays the compile time, printed; on "
                         "the AVX-512 bf16 host of 2026-12-24 the eager steps ran several times slower once "
                         "inductor's kernels had run in the process: there, compare separate `on` and `off` runs)")
    ap.add_argument("--layout", default="contiguous", choices=["contiguous", "channels_last", "both"],
                    help="memory format of the weights and input views: contiguous NCHW (as `ivf train`), "
                         "channels_last (NHWC), or both side by side")
    ap.add_argument("--malloc", default="keep", choices=["keep", "system"],
                    help="keep (default, as `ivf train`): glibc's malloc keeps freed blocks for reuse "
                         "(ivf.training.process.keep_freed_memory); system: glibc's defaults. Process-wide: "
                         "compare separate runs")
    ap.add_argument("--flops", action="store_true",
                    help="after the timing, count the FLOPs of one step of each model (torch.utils.flop_counter: "
                         "matmuls and convolutions, forward and backward), the rate its median step reaches, and "
                         "this host's fp32 matrix-multiply rate on the same threads for scale")
    ap.add_argument("--profile", action="store_true",
                    help="after the timing, profile one step of each model (torch.profiler) and print its costliest "
                         "convolutions by input shape")
    ap.add_argument("--models", default="ivf:small,ivf:small:corr.backbone=convnext_atto,igev:small,mc:small,"
                                        "igev:full")
    args = ap.parse_args()
    if args.precision == "auto":
        from ivf.models.base import cpu_precision

        args.precision = cpu_precision()
    torch.set_num_threads(args.threads)
    if args.malloc == "keep":
        from ivf.training.process import keep_freed_memory

        print(f"malloc: keeps freed memory ({'set' if keep_freed_memory() else 'not glibc: unchanged'})")
    specs = [(s.split(":") + [""])[:3] for s in args.models.split(",")]
    steps, forwards = {}, {}
    modes = {"fp32": [True], "bf16": [False], "both": [True, False]}[args.depthwise]
    compiles = {"off": [False], "on": [True], "both": [False, True]}[args.compile]
    layouts = {"contiguous": [False], "channels_last": [True], "both": [False, True]}[args.layout]
    for name, size, extra in specs:
        settings = tuple(x for x in extra.split(";") if x)
        for fp32 in modes:
            for compiled, nhwc in [(c, n) for c in compiles for n in layouts]:
                model, step, forward = make_step(name, size, args.batch, tuple(args.crop), args.iters, args.precision,
                                                 settings, depthwise_fp32=fp32, batchnorm=args.batchnorm,
                                                 compiled=compiled, channels_last=nhwc)
                label = size + (":" + extra if extra else "") + ("" if len(modes) == 1 else
                                                                 f" dw {'fp32' if fp32 else 'bf16'}")
                label += " compiled" if compiled else ""
                label += " channels_last" if nhwc else ""
                warm = step()  # warm-up (and the compile)
                if compiled:
                    print(f"{name}:{label}: first step (compile included) {warm:.0f} s", flush=True)
                steps[(name, label)] = (step, sum(p.numel() for p in model.parameters()))
                forwards[(name, label)] = forward
    times, faults = {k: [] for k in steps}, {k: [] for k in steps}
    for _ in range(args.rounds):
        for k, (step, _) in steps.items():
            step()  # the first step after another model's is slower (caches, allocator): training runs
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            times[k].append(step())  # steps back to back, so the timed one follows a step of the same model
            faults[k].append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    ref = next((statistics.median(ts) for (n, size), ts in times.items() if n == "igev" and size.startswith("full")),
               None)
    print(f"train step: batch {args.batch}, crop {args.crop[0]}x{args.crop[1]}, iters {args.iters}, "
          f"{args.precision}, {args.threads} threads, median of {args.rounds} rounds")
    print(f"{'model':<50}{'params':>10}{'s/step':>10}{'min':>8}{'max':>8}{'vs igev full':>14}{'page faults':>13}")
    for (name, size), ts in times.items():
        med = statistics.median(ts)
        ratio = f"{med / ref:.2f}" if ref else "-"
        print(f"{name + ':' + size:<50}{steps[(name, size)][1] / 1e6:>9.2f}M{med:>10.2f}{min(ts):>8.2f}"
              f"{max(ts):>8.2f}{ratio:>14}{statistics.median(faults[(name, size)]):>13,.0f}")
    if args.flops:
        dtype = torch.bfloat16 if args.precision == "bf16" else torch.float32  # the dtype the step's convs run in
        rate = matmul_rate(dtype=dtype)
        print(f"\n{str(dtype).removeprefix('torch.')} matrix multiply (2048x2048, {args.threads} threads): "
              f"{rate:.0f} GFLOP/s")
        for (name, size), (step, _) in steps.items():
            count_flops(f"{name}:{size}", step, statistics.median(times[(name, size)]), rate)
            flops_by_module(f"{name}:{size}", forwards[(name, size)])
    if args.profile:
        for (name, size), (step, _) in steps.items():
            profile_step(f"{name}:{size}", step)


def matmul_rate(n: int = 2048, reps: int = 10, dtype: torch.dtype = torch.float32) -> float:
    """GFLOP/s of an n x n matrix multiply in `dtype` (the step's autocast dtype): what this host's convolution
    kernels could reach at best."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n ** 3 * reps / (time.perf_counter() - t) / 1e9


def count_flops(label: str, step, seconds: float, rate: float) -> None:
    """FLOPs of one step (forward and backward) by operator; the step's rate against the matmul rate."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False, depth=1)
    with counter:
        step()
    total = counter.get_total_flops() / 1e9
    print(f"\n{label}: {total:.1f} GFLOP per step, {total / seconds:.1f} GFLOP/s at its median {seconds:.2f} s "
          f"({100 * total / seconds / rate:.0f} % of the matmul rate; at that rate the step would take "
          f"{total / rate:.2f} s)")
    ops = counter.get_flop_counts()["Global"]
    for op, n in sorted(ops.items(), key=lambda kv: -kv[1]):
        print(f"  {str(op):40s} {n / 1e9:8.1f} GFLOP ({100 * n / 1e9 / total:4.1f} %)")


def flops_by_module(label: str, forward, share: float = 0.02) -> None:
    """FLOPs of one forward by module, two levels deep (the modules over `share` of it). The backward is left out:
    the counter's module attribution is only reliable for the forward."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False, depth=3)
    with counter:
        forward()
    total = counter.get_total_flops() / 1e9
    print(f"{label}: one forward {total:.1f} GFLOP; by module (> {100 * share:.0f} %):")
    mods = {k: sum(v.values()) / 1e9 for k, v in counter.get_flop_counts().items() if k.count(".") in (1, 2)}
    for k, v in sorted(mods.items(), key=lambda kv: -kv[1]):
        if v > share * total:
            print(f"  {k:50s} {v:8.2f} GFLOP ({100 * v / total:4.1f} %)")


CONV_OPS = ("aten::convolution_backward", "aten::mkldnn_convolution")


def profile_step(label: str, step, top: int = 10) -> None:
    """One step under torch.profiler: the convolutions' share of it, its costliest operators, and its costliest
    convolution calls (forward and backward) by input shape."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        step()
    totals = prof.key_averages()
    step_ms = sum(e.self_cpu_time_total for e in totals) / 1e3
    share = {k: sum(e.self_cpu_time_total for e in totals if e.key == k) / 1e3 for k in CONV_OPS}
    print(f"\n{label}: one step {step_ms:.0f} ms self CPU; convolution backward {share[CONV_OPS[0]]:.0f} ms "
          f"({100 * share[CONV_OPS[0]] / step_ms:.0f} %), forward {share[CONV_OPS[1]]:.0f} ms "
          f"({100 * share[CONV_OPS[1]] / step_ms:.0f} %)")
    print(f"{label}: costliest operators of one step (self CPU ms, share, calls)")
    for e in sorted(totals, key=lambda e: -e.self_cpu_time_total)[:top]:
        ms = e.self_cpu_time_total / 1e3
        print(f"  {e.key:40s} {ms:8.1f} ms {100 * ms / step_ms:5.1f} %  x{e.count}")
    events = [e for e in prof.key_averages(group_by_input_shape=True) if e.key in CONV_OPS]
    print(f"{label}: costliest convolutions of one step (self CPU ms, calls, input shapes)")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:top]:
        print(f"  {e.key:28s} {e.self_cpu_time_total / 1e3:8.1f} ms  x{e.count:<3d} {str(e.input_shapes)[:90]}")


if __name__ == "__main__":
    main()
