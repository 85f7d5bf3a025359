"""The refine stage's promotion rule (README "Recipe ablations", written before the stage's scores existed),
applied to the committed held-out synthetic scores only.

    .venv/bin/python tools/refine_promotion.py [--runs ivf,igev,mc,mc+a,igev_sym] [--step 8000] [--test-steps 3,4]
        [--runs ivf_40k --against ivf]

For each run it reads its start's scores (docs/results/recipe2/<run>_small/synthval_<set>_step<END>.json: the
weights at the end of the run's schedule, 30,000 or its own in train_recipe2.SCHEDULES, the stage started from)
and the stage's (docs/results/refine_stage/<run>_small/synthval_<set>_step<STEP>.json; ivf's stage is
recipe-ablation round 8's `ref4` run, docs/results/ablation_r8/),
prints the four EPE cells (plain / realistic set x k = 1 / 4), their mean and the precision cell (plain set, k = 1,
the mean over scenes of each scene's median EPE), and the verdict: promote if the precision cell is at least
0.03 px lower and the mean of the four cells not higher. The real scenes are never read here.

With --against RUN the same rule judges each run's stage against RUN's stage instead of its own start: a run
trained on another schedule (ivf_40k, README "A seventh run") replaces the shipped refined RUN only if its own
stage passes against that one.

With --test-steps N,M it applies the second rule of README "Recipe ablations" instead: the stage's weights run with
`--set refine.steps=N` (scores in docs/results/refine_steps/<run>_small/synthval_<set>_stepsN.json) against the
same weights with the 2 steps they were trained with (the stage's scores); a count replaces 2 by the same rule,
and of several that qualify the smallest unless a larger one's precision cell is another 0.03 px lower.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from schedules import SCHEDULES, STEPS

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results"
RUNS = ("ivf", "igev", "mc", "mc+a", "igev_sym", "ivf_40k")
SETS = ("plain", "real")
FACTORS = (1.0, 4.0)
MIN_GAIN = 0.03  # px the precision cell must drop by
# runs whose stage was scored elsewhere: set -> file (ivf's stage is round 8's ref4 run itself)
STAGE_FILES = {"ivf": {"plain": "ablation_r8/ref4_synth48.json", "real": "ablation_r8/ref4_synthreal48.json"}}


def start_step(run: str) -> int:
    """The step a run's stage starts from: the end of the run's schedule."""
    return SCHEDULES.get(run, STEPS)


def milestone_scores(run: str, name: str, step: int, results: Path = RESULTS) -> Path:
    """The committed held-out score of a long run's milestone (tools/train_recipe2.py keeps it there)."""
    return results / "recipe2" / f"{run}_small" / f"synthval_{name}_step{step:06d}.json"


def start_file(run: str, name: str, results: Path = RESULTS) -> Path:
    return milestone_scores(run, name, start_step(run), results)


def stage_file(run: str, name: str, step: int, results: Path = RESULTS) -> Path:
    if run in STAGE_FILES:
        return results / STAGE_FILES[run][name]
    return results / "refine_stage" / f"{run}_small" / f"synthval_{name}_step{step:06d}.json"


def cells(files: dict[str, Path]) -> dict:
    """{"epe": {(set, k): mean EPE}, "mean": their mean, "precision": plain k=1 median} from the summaries of
    one `ivf eval` JSON per set (grey right view, the model's single summary row per k)."""
    epe, precision = {}, None
    for name, path in files.items():
        if not path.is_file():
            raise SystemExit(f"refine_promotion: no scores at {path}: write them first (tools/refine_stage.py "
                             "for a stage; for --test-steps N the stage's `ivf eval` with --set refine.steps=N)")
        rows = {r["factor"]: r for r in json.loads(path.read_text())["summary"] if r["color"] == "gray"}
        for k in FACTORS:
            if k not in rows:
                raise SystemExit(f"refine_promotion: {path} has no k={k:g} row")
            epe[(name, k)] = float(rows[k]["epe"])
        if name == "plain":
            precision = float(rows[1.0]["median"])
    return {"epe": epe, "mean": sum(epe.values()) / len(epe), "precision": precision}


def steps_file(run: str, name: str, steps: int, results: Path = RESULTS) -> Path:
    return results / "refine_steps" / f"{run}_small" / f"synthval_{name}_steps{steps}.json"


def promote(start: dict, stage: dict) -> bool:
    """The rule: the precision cell at least MIN_GAIN px lower and the four cells' mean not higher."""
    return stage["precision"] <= start["precision"] - MIN_GAIN and stage["mean"] <= start["mean"]


def choose_steps(trained: dict, tried: dict[int, dict]) -> int | None:
    """The test-time count that replaces the trained one, or None: of the counts that pass `promote` against the
    trained count's scores, the smallest, unless a larger passing one is another MIN_GAIN px more precise."""
    chosen = None
    for n in sorted(tried):
        if promote(trained, tried[n]) and (chosen is None or
                                            tried[n]["precision"] <= tried[chosen]["precision"] - MIN_GAIN):
            chosen = n
    return chosen


def header(second: str) -> str:
    """The markdown head of a table of `line` rows whose second column is `second`."""
    return (f"| run | {second} | plain k=1 | plain k=4 | real k=1 | real k=4 | mean | precision |\n"
            "|---|---|---|---|---|---|---|---|")


def line(label: str, c: dict) -> str:
    four = " | ".join(f"{c['epe'][(s, k)]:.3f}" for s in SETS for k in FACTORS)
    return f"| {label} | {four} | {c['mean']:.3f} | {c['precision']:.3f} |"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", default=",".join(r for r in RUNS if r not in SCHEDULES),
                    help=f"comma-separated of {', '.join(RUNS)} (default: the 30,000-step runs)")
    ap.add_argument("--step", type=int, default=8000, help="the stage's last step (the end of its schedule)")
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--against", default=None, choices=RUNS,
                    help="judge each run's stage against this run's stage (its shipped refined weights)")
    ap.add_argument("--test-steps", default="",
                    help="comma-separated refiner step counts tried at test time (e.g. 3,4): the second rule")
    args = ap.parse_args()
    runs = [r for r in args.runs.split(",") if r]
    if any(r not in RUNS for r in runs):
        ap.error(f"--runs: choose from {', '.join(RUNS)}")
    if args.test_steps:
        return steps_table(runs, [int(n) for n in args.test_steps.split(",") if n], args.step, args.results)
    print("held-out synthetic EPE px, grey right view (plain / realistic set x k = 1 / 4), their mean, and the "
          "precision cell (plain k=1 mean of per-scene medians)\n")
    print(header("weights"))
    verdicts = {}
    for run in runs:
        if args.against:
            start = cells({s: stage_file(args.against, s, args.step, args.results) for s in SETS})
            print(line(f"{args.against} | refine stage (step {args.step:,}): the mark", start))
        else:
            start = cells({s: start_file(run, s, args.results) for s in SETS})
            print(line(f"{run} | start (step {start_step(run):,})", start))
        stage = cells({s: stage_file(run, s, args.step, args.results) for s in SETS})
        print(line(f"{run} | refine stage (step {args.step:,})", stage))
        verdicts[run] = promote(start, stage)
    print()
    for run, ok in verdicts.items():
        keep = f"{args.against} keeps its refined weights" if args.against else \
            f"keep its {start_step(run):,}-step weights"
        print(f"{run}: {'PROMOTE' if ok else keep}")
    return 0


def steps_table(runs: list[str], counts: list[int], step: int, results: Path) -> int:
    print("held-out synthetic EPE px of each stage's weights (step "
          f"{step:,}) by the refiner's step count at test time; columns as the promotion table\n")
    print(header("refiner steps"))
    verdicts = {}
    for run in runs:
        trained = cells({s: stage_file(run, s, step, results) for s in SETS})
        tried = {n: cells({s: steps_file(run, s, n, results) for s in SETS}) for n in counts}
        print(line(f"{run} | 2 (as trained)", trained))
        for n, c in tried.items():
            print(line(f"{run} | {n}", c))
        verdicts[run] = choose_steps(trained, tried)
    print()
    for run, n in verdicts.items():
        print(f"{run}: {f'refine.steps={n} at test time' if n else 'keeps the 2 steps it was trained with'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
