"""Train the shipped small checkpoints by one recipe, round-robin, resumably (DESIGN §6, issue 4).

    .venv/bin/python tools/train_small_models.py --root /work/train_runs [--chunk 250] [--until 10000]

Every model (ivf, igev, mc; size small) gets the identical recipe: the pre-generated synthetic corpus
(20,000 pairs at 235x304, seeds 0..19,999, written to ROOT/corpus_235x304 first if it is missing or
incomplete — the generator is resumable), drawn in the same order for every model, IGEV's
spatial/photometric augmentation plus asymmetric degradation of the right view, batch 4, crop 192x256,
8 iterations, AdamW + OneCycle over 10,000 steps, bf16 autocast, seed 0. The corpus keeps scene generation
out of the training steps (on-the-fly generation costs about 37 ms of CPU per pair, reading a pair 6 ms).
The models advance in chunks of `--chunk` steps in turn, so at any moment their step counts differ by at
most one chunk (a fair comparison whenever the session stops). Each run directory holds the full
resumable state; rerun the same command to continue.
"""
from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

CORPUS = ["--count", "20000", "--height", "235", "--width", "304", "--first-seed", "0"]
RECIPE = ["--size", "small", "--steps", "10000", "--batch", "4", "--crop", "192", "256",
          "--iters", "8", "--seed", "0", "--ckpt-every", "250", "--keep-at", "10000", "--workers", "1",
          "--no-progress", "--log-every", "10"]


def current_step(run: Path) -> int:
    log = run / "train_log.csv"
    if not log.exists():
        return 0
    rows = list(csv.DictReader(log.open()))
    return int(rows[-1]["step"]) if rows else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, type=Path, help="folder holding <model>_small run directories")
    ap.add_argument("--models", default="ivf,igev,mc")
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--until", type=int, default=10000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--corpus", type=Path, default=None, help="corpus folder (default ROOT/corpus_235x304)")
    args = ap.parse_args()
    corpus = args.corpus or args.root / "corpus_235x304"
    # resumable: finished shards are skipped, so this is quick once the corpus is complete
    gen = [sys.executable, "-m", "ivf.data.corpus", "--out", str(corpus), "--workers", str(args.threads)] + CORPUS
    if subprocess.run(gen).returncode != 0:
        return 1
    ivf = [sys.executable, "-m", "ivf.cli", "train"]
    models = args.models.split(",")
    while True:
        steps = {m: current_step(args.root / f"{m}_small") for m in models}
        behind = [m for m in models if steps[m] < args.until]
        if not behind:
            return 0
        m = min(behind, key=lambda k: steps[k])
        target = min(args.until, (steps[m] // args.chunk + 1) * args.chunk)
        cmd = ivf + ["--model", m, "--out", str(args.root / f"{m}_small"), "--resume", "--stop-at", str(target),
                     "--threads", str(args.threads), "--data", f"corpus:{corpus}"] + RECIPE
        print(f"[train_small_models] {m}: step {steps[m]} -> {target}", flush=True)
        if subprocess.run(cmd).returncode != 0:
            return 1


if __name__ == "__main__":
    sys.exit(main())
