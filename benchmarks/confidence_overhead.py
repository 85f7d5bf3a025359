"""What `Prediction.confidence` costs: each network's eval forward with and without its confidence step,
interleaved in one run (issue 16: "cheap enough to be always on").

usage: .venv/bin/python benchmarks/confidence_overhead.py [--models ivf,igev,mc] [--size small]
           [--resolution 384x512] [--rounds 5] [--threads 2]

"off" replaces the confidence function the model module calls (`support_confidence`) with one returning None,
so the forward is otherwise identical (the left view's texture support, applied only to a confidence, is skipped
with it). Prints median seconds of
each and the overhead in per cent.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# the module of each network and the confidence function it calls (ivf.nn.confidence)
MODULES = {"ivf": ("ivf.models.ivf_astereo", "support_confidence"), "igev": ("ivf.models.igev", "support_confidence"),
           "mc": ("ivf.models.mc", "support_confidence"), "mc+a": ("ivf.models.mc", "support_confidence")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="ivf,igev,mc")
    ap.add_argument("--size", default="small")
    ap.add_argument("--resolution", default="384x512")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    import importlib

    import torch

    import ivf.models

    torch.set_num_threads(args.threads)
    h, w = (int(v) for v in args.resolution.split("x"))
    g = torch.Generator().manual_seed(0)
    left, right = torch.rand(1, 3, h, w, generator=g) * 255, torch.rand(1, 3, h // 4, w // 4, generator=g) * 255
    print(f"confidence overhead, {args.size} models, {h}x{w} (right view 1/4), {args.threads} threads, "
          f"{args.rounds} interleaved rounds, default iterations")
    print("| model | forward s, confidence on | off | overhead |\n|---|---|---|---|")
    for name in args.models.split(","):
        path, fn = MODULES[name]
        module = importlib.import_module(path)
        model = ivf.models.load(name, size=args.size, random_weights=args.size != "small", quiet=True).eval()
        real = getattr(module, fn)
        times = {"on": [], "off": []}
        with torch.inference_mode():
            model(left, right)  # warm-up
            for _ in range(args.rounds):
                for mode in ("on", "off"):
                    setattr(module, fn, real if mode == "on" else (lambda *a, **k: None))
                    t = time.perf_counter()
                    model(left, right)
                    times[mode].append(time.perf_counter() - t)
        setattr(module, fn, real)
        on, off = statistics.median(times["on"]), statistics.median(times["off"])
        print(f"| {name} | {on:.3f} | {off:.3f} | {100 * (on - off) / off:+.1f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
