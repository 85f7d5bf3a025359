"""Learning curves of the like-for-like runs (issue 14): held-out synthetic EPE against training steps.

    .venv/bin/python tools/learning_curve.py [--results docs/results/recipe2] [--root RUNS]
        [--out tools/screenshots/learning_curve.png] [--reference plain=JSON --reference real=JSON]
        [--gap ivf-igev]

Reads every milestone evaluation the training driver kept (docs/results/recipe2/<run>_small/
synthval_<set>_stepNNNNNN.json in the repo, tools/train_recipe2.py; with --root also RUNS/recipe2/<run>_small/)
and plots mean EPE at k = 1 and k = 4 (right view grey) per run, one panel per (held-out set, k); prints the
same numbers as a markdown table. Only held-out synthetic scenes: the real ones are measured once, at the
end, for the report. --reference SET=JSON adds the old-recipe `ivf_small` (20,000 steps, shipped until 2026-12-24; an
`ivf eval` JSON on that held-out set) as a flat line: the mark a new run had to pass (default: the committed
docs/results/shipped_ref/synthval.json and synthreal.json, where present). --gap A-B also prints A's EPE minus
B's at the steps both have scored (like for like: same data, order and step; positive = A behind).
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from train_small_models import RESULTS  # same folder (tools/)

STEP = re.compile(r"synthval_(?P<set>[a-z]+)_step(?P<step>\d{6})\.json$")


def curves(*folders: Path) -> dict[tuple[str, str], dict[str, dict[int, float]]]:
    """{(set, k): {run: {step: EPE}}} from the <run>_small folders under each of `folders`."""
    out: dict[tuple[str, str], dict[str, dict[int, float]]] = {}
    for run in sorted(r for folder in folders for r in folder.glob("*_small")):
        for path in run.glob("synthval_*_step*.json"):
            m = STEP.search(path.name)
            if not m:
                continue
            for row in json.loads(path.read_text())["summary"]:
                if row["color"] == "gray" and row.get("epe") is not None:
                    key = (m["set"], f"{float(row['factor']):g}")
                    out.setdefault(key, {}).setdefault(run.name.removesuffix("_small"), {})[int(m["step"])] = row["epe"]
    return out


def reference(specs: list[str], model: str = "ivf") -> dict[tuple[str, str], float]:
    """{(set, k): EPE} of `model` from `ivf eval` JSONs given as SET=PATH."""
    out = {}
    for spec in specs:
        name, _, path = spec.partition("=")
        for row in json.loads(Path(path).read_text())["summary"]:
            if row["model"] == model and row["color"] == "gray" and row.get("epe") is not None:
                out[(name, f"{float(row['factor']):g}")] = row["epe"]
    return out


def gap(data: dict[tuple[str, str], dict[str, dict[int, float]]], a: str, b: str) -> list[str]:
    """Markdown rows: EPE of run `a` minus run `b` per (set, k) at every step both have scored."""
    steps = sorted({s for by_run in data.values() for s in set(by_run.get(a, {})) & set(by_run.get(b, {}))})
    if not steps:
        return []
    rows = [f"{a} − {b}, mean EPE px at the same step (positive: {a} behind)", "",
            "| set | k | " + " | ".join(f"{s:,}" for s in steps) + " |", "|---|---|" + "---|" * len(steps)]
    for (set_name, k), by_run in sorted(data.items()):
        pa, pb = by_run.get(a, {}), by_run.get(b, {})
        cells = " | ".join(f"{pa[s] - pb[s]:+.2f}" if s in pa and s in pb else "–" for s in steps)
        rows.append(f"| {set_name} | {k} | {cells} |")
    return rows


REFERENCE = "old-recipe ivf_small (20k)"  # the flat line's label


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=RESULTS / "recipe2", help="the committed milestone scores")
    ap.add_argument("--root", type=Path, default=None, help="RUNS: also read RUNS/recipe2/<run>_small/")
    ap.add_argument("--out", type=Path, default=Path("tools/screenshots/learning_curve.png"))
    ap.add_argument("--reference", action="append", default=[], metavar="SET=JSON",
                    help="the old-recipe ivf_small's `ivf eval` JSON on held-out set SET (plain, real): a flat line")
    ap.add_argument("--gap", default=None, metavar="A-B",
                    help="also print run A's EPE minus run B's at the steps both scored, e.g. ivf-igev")
    args = ap.parse_args()
    from ivf.evaluation.plots import line_plot

    data = curves(args.results, *([args.root / "recipe2"] if args.root else []))
    shipped = {"plain": RESULTS / "shipped_ref" / "synthval.json", "real": RESULTS / "shipped_ref" / "synthreal.json"}
    ref = reference(args.reference or [f"{k}={p}" for k, p in shipped.items() if p.exists()])
    if not data:
        print(f"no milestone evaluations under {args.results} yet")
        return 1
    steps = sorted({s for by_run in data.values() for pts in by_run.values() for s in pts})
    panels = []
    print("| set | k | run | " + " | ".join(f"{s:,}" for s in steps) + " |")
    print("|---|---|---|" + "---|" * len(steps))
    for (set_name, k), by_run in sorted(data.items()):
        if (set_name, k) in ref:
            by_run = {**by_run, REFERENCE: {s: ref[(set_name, k)] for s in steps}}
        panels.append((f"EPE px, {set_name} k={k}", {r: [pts.get(s) for s in steps] for r, pts in by_run.items()}))
        for r, pts in by_run.items():
            cells = " | ".join("–" if pts.get(s) is None else f"{pts[s]:.2f}" for s in steps)
            print(f"| {set_name} | {k} | {r} | {cells} |")
    if args.gap:
        a, sep, b = args.gap.partition("-")
        runs = {r for by_run in data.values() for r in by_run}
        if not sep or a not in runs or b not in runs:
            print(f"--gap {args.gap!r}: give two scored runs as A-B, from {sorted(runs)}", file=sys.stderr)
            return 2
        print("\n".join(["", *(gap(data, a, b) or [f"{a} and {b} share no scored step"])]))
    line_plot(args.out, steps, panels, xlabel="training steps", title="held-out synthetic EPE (grey right view)")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
