"""Forward time and peak memory of every model, at two resolutions and two iteration counts, in one run.

    .venv/bin/python benchmarks/forward_all.py                       # everything (long on a CPU)
    .venv/bin/python benchmarks/forward_all.py --models sgbm,igev --sizes small --resolutions 256x320 --iters 16

Each (model, size, resolution, iterations) runs in a fresh subprocess. Memory (Linux): after the model and
inputs are built the kernel's peak-RSS mark is reset (/proc/self/clear_refs = 5); peak RSS = VmHWM after the
forwards (whole process: torch, model, forward); Δ = peak RSS minus VmRSS just before the first forward (the
forward's working memory). Where the reset is not allowed, `ru_maxrss` is used (then it includes the model
build). On CUDA the memory column is `torch.cuda.max_memory_allocated`.
Time = median of `--runs` timed forwards after `--warmup` untimed ones.
Ratios are to `igev` of the same size, resolution and iteration count, measured in the same run.
SGBM has no sizes or iterations: it is measured once per resolution and shown in every group.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(spec: dict) -> dict:
    """Build one model and time it (runs inside the subprocess). spec: model, size, h, w, iters, runs, ..."""
    import gc
    import resource
    import time

    import torch

    torch.set_num_threads(spec["threads"])
    import ivf.models as registry

    device = torch.device(spec["device"])
    model = registry.load(spec["model"], device=spec["device"], size=spec["size"], precision=spec["precision"])
    if hasattr(model, "eval"):
        model.eval()
    g = torch.Generator().manual_seed(0)
    left = (torch.rand(1, 3, spec["h"], spec["w"], generator=g) * 255).to(device)  # 1,3,H,W
    right = torch.roll(left, shifts=-8, dims=-1)  # 1,3,H,W: a plausible pair, disparity 8
    gc.collect()
    rss_before_mib = _proc_status_mib("VmRSS")
    reset = _reset_peak_rss()  # so that the peak below is the forwards' own, not the model build's
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    with torch.inference_mode():
        for i in range(spec["warmup"] + spec["runs"]):
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            start = time.perf_counter()
            model(left, right, iters=spec["iters"])
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if i >= spec["warmup"]:
                times.append(time.perf_counter() - start)
    peak_mib = _proc_status_mib("VmHWM") if reset else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = {"seconds": statistics.median(times), "runs": len(times), "peak_rss_mib": peak_mib,
           "forward_rss_mib": peak_mib - rss_before_mib, "peak_reset": reset}
    if device.type == "cuda":
        out["cuda_peak_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


def _proc_status_mib(field: str) -> float:
    """A memory field of /proc/self/status (VmRSS = now, VmHWM = peak) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024  # kB
    raise RuntimeError(f"{field} not in /proc/self/status")


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) of this process (Linux >= 4.0); False where not allowed."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def run_one(spec: dict, timeout_s: float) -> dict:
    """Run `worker(spec)` in a fresh interpreter; returns its result or {"error": ...}."""
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               OMP_NUM_THREADS=str(spec["threads"]))
    try:
        proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    lines = proc.stdout.strip().splitlines()
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": tail[:160]}
    return json.loads(lines[-1])


def settings(args: argparse.Namespace) -> list[dict]:
    """Every (model, size, resolution, iterations) to measure; sgbm once per resolution."""
    out = []
    for h, w in args.resolutions:
        for model in args.models:
            sizes = ["small"] if model == "sgbm" else args.sizes
            iters = [args.iters[0]] if model == "sgbm" else args.iters
            for size in sizes:
                for n in iters:
                    out.append({"model": model, "size": size, "h": h, "w": w, "iters": n, "threads": args.threads,
                                "runs": args.runs, "warmup": args.warmup, "device": args.device,
                                "precision": args.precision})
    return out


def table(results: list[dict], args: argparse.Namespace) -> str:
    """One block per (size, resolution, iterations): every model with its ratio to igev."""
    def find(model, size, h, w, n):
        for r in results:
            if r["model"] == model and r["h"] == h and r["w"] == w and (
                    model == "sgbm" or (r["size"] == size and r["iters"] == n)):
                return r
        return None

    mem_key = "cuda_peak_mib" if args.device.startswith("cuda") else "forward_rss_mib"
    mem_label = "CUDA peak MiB" if mem_key == "cuda_peak_mib" else "Δ RSS MiB"
    lines = [f"{'size':6} {'H×W':8} {'iters':>5} {'model':6} {'ms':>9} {'×igev':>6} {'peak RSS MiB':>13} "
             f"{mem_label:>13} {'×igev':>6}"]
    for size in args.sizes:
        for h, w in args.resolutions:
            for n in args.iters:
                ref = find("igev", size, h, w, n)
                for model in args.models:
                    r = find(model, size, h, w, n)
                    if r is None:
                        continue
                    head = f"{size:6} {f'{h}x{w}':8} {n if model != 'sgbm' else '-':>5} {model:6}"
                    if "error" in r:
                        lines.append(f"{head} n/a ({r['error']})")
                        continue
                    ok = ref is not None and "error" not in ref
                    t_ratio = f"{r['seconds'] / ref['seconds']:.2f}" if ok else "-"
                    m_ratio = f"{r[mem_key] / ref[mem_key]:.2f}" if ok and ref[mem_key] > 0 else "-"
                    lines.append(f"{head} {1000 * r['seconds']:9.1f} {t_ratio:>6} {r['peak_rss_mib']:13.0f} "
                                 f"{r[mem_key]:13.0f} {m_ratio:>6}")
    return "\n".join(lines)


def _resolution(text: str) -> tuple[int, int]:
    h, _, w = text.lower().partition("x")
    return int(h), int(w)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="sgbm,igev,mc,mc+a,ivf")
    parser.add_argument("--sizes", default="small,full")
    parser.add_argument("--resolutions", default="256x320,384x512", help="H×W list, e.g. 256x320,384x512")
    parser.add_argument("--iters", default="16,32")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=3, help="timed forwards per setting (median)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    parser.add_argument("--timeout", type=float, default=1800, help="seconds per setting")
    parser.add_argument("--json", default=None, help="also write the raw results here")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    args.models = [m for m in args.models.split(",") if m]
    args.sizes = [s for s in args.sizes.split(",") if s]
    args.resolutions = [_resolution(r) for r in args.resolutions.split(",") if r]
    args.iters = [int(n) for n in args.iters.split(",") if n]
    todo = settings(args)
    results = []
    for i, spec in enumerate(todo, 1):
        print(f"[{i}/{len(todo)}] {spec['model']} {spec['size']} {spec['h']}x{spec['w']} iters {spec['iters']}",
              file=sys.stderr, flush=True)
        results.append({**spec, **run_one(spec, args.timeout)})
    stamp = datetime.datetime.now().isoformat(timespec="minutes")
    print(f"# forward_all {stamp}, {platform.processor() or platform.machine()}, device {args.device}, "
          f"{args.threads} threads, {args.precision}, median of {args.runs} (after {args.warmup} warm-up)")
    print(table(results, args))
    if args.json:
        Path(args.json).write_text(json.dumps({"date": stamp, "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
