"""Test-time input scale: which `input_scale` each model should run at, decided on held-out synthetic pairs at a
user's size by the rule of docs/results/test_scale/RULE.md (written before any score existed).

    .venv/bin/python tools/test_scale.py --root RUNS [--scales 1,1.25,0.75,0.5] [--models ivf,igev,mc,mc+a,sgbm]
    .venv/bin/python tools/test_scale.py --report            # the table and the verdicts from the committed JSONs

For every held-out set (RUNS/synthval_470x608, RUNS/synthreal_470x608: written first if missing, by
`python -m ivf.data.corpus ... --height 470 --width 608 --max-disp 192`, seeds 3,000,000.. and 4,000,000..) and
every scale S it runs `ivf eval --data SET --models M --set input_scale=S --set sgbm:input_scale=S --factors 1,2
--color gray --json docs/results/test_scale/<set>_s<S>.json` unless that JSON exists (resumable), then reports.
Per model: the mean of the four mean-EPE cells (two sets x k = 1, 2) and of their bad-2 at each S; S* = the lowest
mean; S* replaces 1 only if its mean is at least 0.05 px lower than S = 1's and its bad-2 mean not higher. The real
scenes in ../shared/data/stereo are never read here.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "docs" / "results" / "test_scale"
# set name -> (corpus style, first seed); 470x608 with the networks' 192 px range: real pairs' relative disparities
SETS = {"synthval_470x608": ("plain", 3_000_000), "synthreal_470x608": ("real", 4_000_000)}
HEIGHT, WIDTH, COUNT = 470, 608, 48
FACTORS = (1.0, 2.0)
MODELS = ("ivf", "igev", "mc", "mc+a", "sgbm")
SCALES = (1.0, 1.25, 0.75, 0.5)
MIN_GAIN = 0.05  # px of mean EPE a scale must gain over 1


def score_file(name: str, scale: float, results: Path = RESULTS) -> Path:
    return results / f"{name}_s{scale:g}.json"


def ensure_set(root: Path, name: str) -> Path:
    """The held-out set's scene folders, generated (deterministically, by seed) when missing."""
    folder = root / name
    if not folder.is_dir():
        style, seed = SETS[name]
        subprocess.run([sys.executable, "-m", "ivf.data.corpus", "--workers", "2", "--out", str(folder), "--scenes",
                        "--count", str(COUNT), "--height", str(HEIGHT), "--width", str(WIDTH), "--max-disp", "192",
                        "--style", style, "--first-seed", str(seed)], check=True, cwd=REPO)
    return folder


def run_missing(root: Path, scales, models, results: Path = RESULTS) -> None:
    for name in SETS:
        data = ensure_set(root, name)
        for scale in scales:
            out = score_file(name, scale, results)
            if out.exists():
                continue
            tmp = out.with_suffix(".json.tmp")
            cmd = [sys.executable, "-m", "ivf.cli", "eval", "--data", str(data), "--models", ",".join(models),
                   "--set", f"input_scale={scale:g}", "--set", "scale_budget_px=0",  # exactly S, no budget
                   "--set", f"sgbm:input_scale={scale:g}",
                   "--factors", ",".join(f"{f:g}" for f in FACTORS), "--color", "gray", "--threads", "2",
                   "--no-progress", "--json", str(tmp)]
            print(" ".join(cmd[1:]), flush=True)
            subprocess.run(cmd, check=True, cwd=REPO)
            tmp.replace(out)


def cells(path: Path) -> dict[str, dict[float, dict[str, float]]]:
    """{model: {factor: {"epe": .., "bad2": .., "median": ..}}} from an `ivf eval --json` summary (grey only)."""
    out: dict[str, dict[float, dict[str, float]]] = {}
    for row in json.loads(path.read_text())["summary"]:
        if row["color"] == "gray":
            out.setdefault(row["model"], {})[float(row["factor"])] = {k: row[k] for k in ("epe", "bad2", "median")}
    return out


def table(scales, models, results: Path = RESULTS) -> dict[str, dict[float, dict[str, float]]]:
    """{model: {scale: {"epe": mean of the four cells, "bad2": .., "median": ..}}} over the scales scored."""
    out: dict[str, dict[float, dict[str, float]]] = {}
    for scale in scales:
        per_set = [score_file(name, scale, results) for name in SETS]
        if not all(p.exists() for p in per_set):
            continue
        scored = [cells(p) for p in per_set]
        for model in models:
            vals = [s[model][f] for s in scored for f in FACTORS if model in s and f in s[model]]
            if len(vals) == len(SETS) * len(FACTORS):
                out.setdefault(model, {})[scale] = {k: statistics.fmean(v[k] for v in vals)
                                                    for k in ("epe", "bad2", "median")}
    return out


def verdict(by_scale: dict[float, dict[str, float]]) -> tuple[float, str]:
    """(the scale the model keeps or takes, why) by the rule; needs S = 1 among the scales."""
    if 1.0 not in by_scale:
        raise SystemExit("no scores at input_scale 1: run the evaluations first")
    base = by_scale[1.0]
    best = min(by_scale, key=lambda s: by_scale[s]["epe"])
    if best == 1.0:
        return 1.0, "s = 1 has the lowest mean EPE"
    gain = base["epe"] - by_scale[best]["epe"]
    if gain < MIN_GAIN:
        return 1.0, f"s = {best:g} is only {gain:.3f} px lower (< {MIN_GAIN})"
    if by_scale[best]["bad2"] > base["bad2"]:
        return 1.0, f"s = {best:g} is {gain:.3f} px lower but its bad-2 is higher ({by_scale[best]['bad2']:.2f} " \
                    f"against {base['bad2']:.2f} %)"
    return best, f"s = {best:g}: {gain:.3f} px lower, bad-2 {by_scale[best]['bad2']:.2f} against {base['bad2']:.2f} %"


def report(scales, models, results: Path = RESULTS) -> str:
    rows = table(scales, models, results)
    done = sorted({s for m in rows.values() for s in m})
    lines = ["mean of the four cells (2 sets x k = 1, 2; grey): EPE px / bad-2 % / median px",
             "| model | " + " | ".join(f"s = {s:g}" for s in done) + " | keeps / takes |",
             "|---|" + "---|" * (len(done) + 1)]
    for model in models:
        if model not in rows:
            continue
        by = rows[model]
        chosen, why = verdict(by)
        cells_txt = [f"{by[s]['epe']:.3f} / {by[s]['bad2']:.2f} / {by[s]['median']:.3f}" if s in by else "-"
                     for s in done]
        lines.append(f"| {model} | " + " | ".join(cells_txt) + f" | s = {chosen:g} ({why}) |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, help="RUNS: where the held-out sets are (or are written)")
    ap.add_argument("--scales", default=",".join(f"{s:g}" for s in SCALES))
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--report", action="store_true", help="only print the table and the verdicts")
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    scales = tuple(float(s) for s in args.scales.split(","))
    models = tuple(m for m in args.models.split(",") if m)
    if not args.report:
        if args.root is None:
            ap.error("--root RUNS is needed to run the evaluations (or pass --report)")
        run_missing(args.root, scales, models, args.results)
    print(report(scales, models, args.results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
