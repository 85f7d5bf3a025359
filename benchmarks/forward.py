"""Forward time and peak memory of the full-size networks at 384x512, iterations 16 and 32, 2 threads,
with ratios to `igev` (the models issue's benchmark). A preset of forward_all.py:

    .venv/bin/python benchmarks/forward.py [--precision bf16] [--sizes full,small] [extra forward_all options]

Reference on this machine (official code, fp32, quiet window): IGEV 12.65 s (16 iters) / 20.6 s (32),
MC-Stereo 11.1 s / 23.1 s, peak RSS about 1.3 GB.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import forward_all  # noqa: E402

DEFAULTS = ["--models", "igev,mc,mc+a,ivf", "--sizes", "full", "--resolutions", "384x512", "--iters", "16,32",
            "--threads", "2"]

if __name__ == "__main__":
    sys.exit(forward_all.main(DEFAULTS + sys.argv[1:]))
