"""The run pipeline's own memory, without Gradio: RSS and thread count over rounds of in-process runs
(app.run.run_stream on distinct k, the demo pair), so growth per run can be told apart from the web server's.

usage: .venv/bin/python benchmarks/run_memory.py [--models sgbm] [--rounds 6] [--runs 8] [--iters 4]
           [--threads 1] [--cache-mb 1024] [--cases] [--volumes-in-memory]

--cases computes the probe's ideal / asymmetric / degraded volumes as the page does by default;
--volumes-in-memory keeps the kept runs' cost volumes in memory (as before session 10) instead of
memory-mapping them from the run folder, for a before/after in one run.

Prints one line per round: RSS (MB), threads, result-cache bytes. Flat rows after the cache has filled mean
no growth per run (Rerun recordings released, kept runs bounded).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from app_load import rss_mb  # noqa: E402  (this folder: one home for the RSS reading)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="sgbm")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--runs", type=int, default=8, help="runs per round")
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache-mb", type=int, default=1024)
    ap.add_argument("--cases", action="store_true", help="the probe's case volumes too (the page's default)")
    ap.add_argument("--volumes-in-memory", action="store_true",
                    help="kept runs hold their cost volumes in memory (the code before session 10)")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from app import loading, samples
    from app import run as app_run
    from app.session import ModelResult, RunSettings, Session, limit_malloc_arenas

    if args.volumes_in_memory:
        ModelResult.on_disk = lambda self, folder: self

    limit_malloc_arenas()  # as `ivf app` does
    pair = loading.load_sample_pair(samples.default_sample(samples.discover()))
    models = tuple(args.models.split(","))
    n = 0
    print(f"{args.rounds} rounds of {args.runs} runs of {','.join(models)} on {pair.name}, {args.threads} thread(s), "
          f"cases {'on' if args.cases else 'off'}, kept volumes {'in memory' if args.volumes_in_memory else 'mapped'}")
    print("| round | runs | RSS MB | threads | cache MB |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        session = Session(tmp, cache_bytes=args.cache_mb * 2**20)
        for r in range(args.rounds):
            for _ in range(args.runs):
                n += 1  # every run on a new k in (1, 8]: nothing is shown again or cached
                k = 1.0 + 7.0 * n / (args.rounds * args.runs + 1)
                list(app_run.run_stream(session, pair, RunSettings(models=models, factor=k, color="gray",
                                                                   iters=args.iters, probe_cases=args.cases)))
            print(f"| {r + 1} | {n} | {rss_mb():.0f} | {len(os.listdir('/proc/self/task'))} | "
                  f"{session.cache.nbytes / 2**20:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
