"""Synthetic data throughput on one core: pairs/s of the scene generator, and of a full training sample.

    .venv/bin/python benchmarks/generator_throughput.py                 # 192×256 and 320×640
    .venv/bin/python benchmarks/generator_throughput.py --sizes 192x256 --pairs 50 --json OUT

Measured, in one run and one process with OpenCV on one thread:
  generate   ivf.data.synthetic.generate(seed) (scene sampling, textures, rendering both views, occlusion)
  +augment   the same plus the training augmentation (IGEV spatial/photometric + asymmetric degradation)
             at the generated size — what an on-the-fly data-loader worker does per sample
  corpus     reading one pair from an on-disk corpus shard (memory-mapped) plus the augmentation — what a
             worker does when training from the pre-generated corpus (a small corpus is written to a
             temporary folder first; first reads come from the page cache, as in training)
The photographs are loaded once before timing (per process, as in a worker). Seeds 0..N-1.
Each figure is given per wall-clock second and per CPU second of this process: on a shared machine the
second is what one dedicated core delivers. The augmentation crop is 16 px smaller than the pair in each dimension.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def rate(fn, n: int) -> tuple[float, float]:
    """(items per wall-clock second, items per CPU second of this process) of fn(i) for i in range(n).

    The CPU-time rate is what one dedicated core would deliver; the wall-clock rate drops when other
    processes share the cores.
    """
    wall = cpu = 0.0
    for i in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(i)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
    return n / wall, n / max(cpu, 1e-9)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="192x256,320x640", help="HxW list")
    parser.add_argument("--pairs", type=int, default=60, help="pairs per measurement")
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)

    import cv2
    import numpy as np

    cv2.setNumThreads(1)
    from ivf.data import textures
    from ivf.data.augment import AugmentConfig, Augmentor
    from ivf.data.corpus import write_corpus
    from ivf.data.datasets import CorpusDataset
    from ivf.data.synthetic import SyntheticConfig, generate

    textures.natural_images()  # load the photographs once, outside the timing
    rows = []
    for size in args.sizes.split(","):
        h, w = (int(v) for v in size.lower().split("x"))
        cfg = SyntheticConfig(height=h, width=w)
        crop = (max(16, h - 16), max(16, w - 16))
        aug = Augmentor(AugmentConfig(crop=crop))
        generate(10_000, cfg)  # warm-up

        gen_rate, gen_cpu = rate(lambda i: generate(i, cfg), args.pairs)

        def full_sample(i):
            p = generate(i, cfg)
            aug({"left": p.left, "right": p.right, "disp": p.disp}, np.random.default_rng(i))

        aug_rate, aug_cpu = rate(full_sample, args.pairs)
        with tempfile.TemporaryDirectory() as tmp:
            n_corpus = min(args.pairs, 32)
            write_corpus(tmp, n_corpus, cfg, shard_size=16, progress=False)
            ds = CorpusDataset(tmp, augment=aug)
            ds[0]
            corpus_rate, corpus_cpu = rate(lambda i: ds[i % n_corpus], args.pairs)
        rows.append({"size": f"{h}x{w}", "augment_crop": f"{crop[0]}x{crop[1]}",
                     "generate_per_s": gen_rate, "generate_per_cpu_s": gen_cpu,
                     "generate_augment_per_s": aug_rate, "generate_augment_per_cpu_s": aug_cpu,
                     "corpus_augment_per_s": corpus_rate, "corpus_augment_per_cpu_s": corpus_cpu})

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"synthetic data throughput, one process, OpenCV 1 thread ({platform.machine()}, {os.cpu_count()} CPUs, "
          f"load average {load:.1f}), {args.pairs} pairs each; pairs/s wall clock (per CPU second)")
    print(f"{'size':>9} | {'generate':>18} | {'generate+augment':>18} | {'corpus read+augment':>20}")
    for r in rows:
        print(f"{r['size']:>9} | {r['generate_per_s']:7.1f} ({r['generate_per_cpu_s']:6.1f})   "
              f"| {r['generate_augment_per_s']:7.1f} ({r['generate_augment_per_cpu_s']:6.1f})   "
              f"| {r['corpus_augment_per_s']:7.1f} ({r['corpus_augment_per_cpu_s']:6.1f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"results": rows, "pairs": args.pairs, "load_average": load,
                                               "machine": platform.platform()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
