"""Scene-by-scene comparison of two rows of `ivf eval` JSONs (the per-scene `results`, grey right view).

    .venv/bin/python tools/per_scene.py A.json:MODEL B.json:MODEL [--factors 1,2,4] [--metric epe]

For each k: in how many scenes A's metric is lower than B's, and the median over scenes of A minus B. The two may
be models of one JSON (e.g. ivf against sgbm) or of two (e.g. two ablation rounds' scores of the same set).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path


def per_scene(spec: str, metric: str) -> dict[tuple[str, float], float]:
    """{(scene, k): metric} of MODEL's grey rows in an `ivf eval` JSON given as PATH:MODEL."""
    path, _, model = spec.rpartition(":")
    if not path or not model:
        raise SystemExit(f"per_scene: {spec!r}: give PATH:MODEL (e.g. docs/results/final/real_scenes.json:ivf)")
    rows = [r for r in json.loads(Path(path).read_text())["results"] if r["model"] == model and r["color"] == "gray"]
    if not rows:
        raise SystemExit(f"per_scene: {path} has no grey rows of {model}")
    return {(r["scene"], float(r["factor"])): float(r[metric]) for r in rows}


def compare(a: dict, b: dict, factor: float) -> tuple[int, int, float]:
    """(scenes where a < b, scenes both have, median of a - b) at one k."""
    keys = sorted(k for k in a if k[1] == factor and k in b)
    if not keys:
        raise SystemExit(f"per_scene: no scene has both at k={factor:g}")
    diffs = [a[k] - b[k] for k in keys]
    return sum(d < 0 for d in diffs), len(keys), statistics.median(diffs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--factors", default="1,2,4")
    ap.add_argument("--metric", default="epe", help="a per-scene field of the JSON: epe, median, bad2, ...")
    args = ap.parse_args()
    a, b = per_scene(args.a, args.metric), per_scene(args.b, args.metric)
    for k in (float(f) for f in args.factors.split(",") if f):
        lower, n, med = compare(a, b, k)
        print(f"k={k:g}: {args.metric} of A lower in {lower} of {n} scenes; median A - B {med:+.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
