"""The longer-schedule rule (README "Recipe ablations", "A seventh run"; written before ivf_40k started), applied
to the committed held-out synthetic scores only.

    .venv/bin/python tools/schedule_verdict.py [--run ivf_40k] [--results docs/results]

Reads every milestone the run has scored (docs/results/recipe2/<run>_small/synthval_<set>_stepNNNNNN.json) and
prints, per milestone, the four EPE cells (plain / realistic set x k = 1 / 4), their mean and the precision cell
(plain, k = 1, mean over scenes of each scene's median EPE), beside ivf at the same step where ivf scored it and
ivf's end of schedule (step 30,000), the mark. The verdict is given only at the end of the run's own schedule
(train_recipe2.SCHEDULES): the longer schedule joins the recipe if its mean of the four is at least MARGIN px lower
than ivf's at 30,000 and its precision cell not higher. Earlier milestones are a reading, not the verdict. The
real scenes are never read here.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from refine_promotion import RESULTS, SETS, cells, header, line, milestone_scores
from schedules import SCHEDULES, STEPS

BASE = "ivf"      # the run the longer schedule continues (its step-20,000 weights) and is judged against
MARGIN = 0.05     # px the mean of the four cells must drop by (ivf's last three milestones moved it 0.04-0.10)
STEP = re.compile(r"synthval_plain_step(\d{6})\.json$")


def score_files(run: str, step: int, results: Path = RESULTS) -> dict[str, Path]:
    return {s: milestone_scores(run, s, step, results) for s in SETS}


def scored_steps(run: str, results: Path = RESULTS) -> list[int]:
    """The milestones with scores on both held-out sets, ascending."""
    folder = results / "recipe2" / f"{run}_small"
    plain = sorted(int(m.group(1)) for p in folder.glob("synthval_plain_step*.json") if (m := STEP.search(p.name)))
    return [s for s in plain if all(p.is_file() for p in score_files(run, s, results).values())]


def joins(mark: dict, end: dict) -> bool:
    """The rule: the four cells' mean at least MARGIN px below the mark's and the precision cell not higher."""
    return end["mean"] <= mark["mean"] - MARGIN and end["precision"] <= mark["precision"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", default="ivf_40k", choices=sorted(SCHEDULES))
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args()
    end_step = SCHEDULES[args.run]
    steps = scored_steps(args.run, args.results)
    if not steps:
        raise SystemExit(f"schedule_verdict: no milestone of {args.run} scored under {args.results / 'recipe2'}")
    mark = cells(score_files(BASE, STEPS, args.results))
    print("held-out synthetic EPE px, grey right view (plain / realistic set x k = 1 / 4), their mean, and the "
          "precision cell (plain k=1 mean of per-scene medians)\n")
    print(header("step"))
    print(line(f"{BASE} | {STEPS:,} (its end: the mark)", mark))
    for step in steps:
        print(line(f"{args.run} | {step:,}", cells(score_files(args.run, step, args.results))))
        base = score_files(BASE, step, args.results)
        if step < STEPS and all(p.is_file() for p in base.values()):
            print(line(f"{BASE} | {step:,}", cells(base)))
    need = f"mean <= {mark['mean'] - MARGIN:.3f} and precision <= {mark['precision']:.3f}"
    print()
    if steps[-1] < end_step:
        print(f"{args.run}: at {steps[-1]:,} of {end_step:,}: a reading, not the verdict ({need} at {end_step:,})")
        return 0
    end = cells(score_files(args.run, end_step, args.results))
    verdict = "JOINS the recipe" if joins(mark, end) else f"does not join: more steps of this recipe ({BASE}'s) " \
                                                          "do not close the gap"
    print(f"{args.run}: at {end_step:,} ({need}): {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
