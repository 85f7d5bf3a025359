"""Data-switch trial (issue 14): would a data change help the long runs if it entered them midway?

    .venv/bin/python tools/data_switch_trial.py --root RUNS --run igev --at 6000 --steps 2000 --variant near_data
    .venv/bin/python tools/data_switch_trial.py --root RUNS --run igev --at 6000 --steps 2000 --variant near_data \
        --report
    .venv/bin/python tools/data_switch_trial.py --root RUNS --run igev --at 8000 --variant photo_data   # after
        bash tools/photo_packages.sh (the variant's corpus reads the photographs it installs); tried 2026-12-21:
        mean 3.65 px against 3.57 unchanged at 10,000, so it did not join (README "Where the errors lie")

A recipe ablation (tools/recipe_ablation.py) trains every variant from scratch; a data change found by it could
then only enter the five like-for-like runs of tools/train_recipe2.py by restarting them. This trial asks the
question the long runs face instead: one long run's state at step --at is copied to
RUNS/switch/<variant>/<run>_small and trained --steps further on the variant's data (its `--data` in
recipe_ablation.VARIANTS, every other option the long run's own: same schedule, seed and recipe), while the long
run itself goes on over the same steps on the unchanged data (its own driver). Both are then scored on the two
held-out synthetic sets (plain and `--style real`; k = 1 and 4, grey, 8 iterations) and --report prints them
side by side with the mean of the four EPE cells. On a machine where the long run holds no state at --at but its
committed milestone is at --at (a new machine: the driver continues it from those fp16 weights, AdamW afresh),
the branch continues from the same milestone the same way, so both arms start alike.

A switch may also change a training option instead of the data (OPTION_SWITCHES, e.g. the loss weights):

    .venv/bin/python tools/data_switch_trial.py --root RUNS --run ivf --at 8606 --steps 1394 --variant init_weight2
    .venv/bin/python tools/data_switch_trial.py --root RUNS --run igev --at 18000 --steps 2000 --variant fp32  # on bf16

Rule, fixed before any score is seen: the variant joins the long runs from step --at (a data change all five, an
option switch the runs it was tried on) if its mean of the four held-out EPE cells at step --at + --steps is lower
than the long run's own. The real scenes in ../shared/data/stereo are never read here.
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from recipe_ablation import EXTRA_CORPORA, VARIANTS, variant_data
from train_recipe2 import MILESTONE, MILESTONES, RUNS, data_at, milestone_file, recipe
from train_small_models import RESULTS, checkpoint_step, current_step, train_round_robin

from ivf.training.state import PREV_STATE_NAME, STATE_NAME, read_state_file

SCHEDULE = 30000  # the long runs' OneCycle length (tools/train_recipe2.py --steps)
CELLS = [("plain", 1), ("plain", 4), ("real", 1), ("real", 4)]
# switches that change a training option, not the data: name -> (the change, options added to the long run's own).
# init_weight2: ivf's loss is the cor sequence + the D^0 smooth-L1 + the cat sequence, so at 8 iterations (sequence
# weights summing to 4.14 each) D^0 has 1/9.3 of it against 1/5.1 in igev's; weight 2 gives it igev's share.
# Tried from ivf's 8,606 to 10,000 (2026-12-20): mean 4.15 px against 4.14 unchanged, so it did not join (README).
OPTION_SWITCHES: dict[str, tuple[str, list[str]]] = {
    "init_weight2": ("D^0 loss weighted 2x (igev's share of the loss)", ["--init-weight", "2"]),
    # on a CPU with bf16 hardware, where `--precision auto` trains the long runs in bf16 (2026-12-21: their realistic
    # cells got worse at three of four such milestones); elsewhere auto is fp32 already and the two arms are alike.
    # Tried from igev's 18,000 to 20,000 (2026-12-21): mean 2.97 px against 2.92 in bf16, so it did not join (README)
    "fp32": ("precision fp32 instead of auto's bf16 (the runs' precision from step 2,000 to 12,000-18,000)",
             ["--precision", "fp32"]),
}


def branch(long_run: Path, dest: Path, at: int, milestone: Path | None = None) -> Path | None:
    """Copy the long run at step `at` to `dest` (once; a half-done copy is never taken for a run).

    The state at `at` is the long run's state.pt, or its state_prev.pt once the run has gone on one checkpoint
    (--ckpt-every) past it, so the branch can be made while the unchanged arm already trains. Without such a
    state, a `milestone` checkpoint at step `at` is returned for the branch to continue from (`ivf train
    --continue`) into an empty `dest`; None when the branch is a copy."""
    if dest.exists():
        return milestone if milestone is not None and not any(dest.glob("state*.pt")) else None
    states = [long_run / name for name in (STATE_NAME, PREV_STATE_NAME)]
    found = [p for p in states if p.is_file() and int(read_state_file(p)["step"]) == at]
    if not found and milestone is not None and milestone.is_file() and checkpoint_step(milestone) == at:
        dest.mkdir(parents=True)
        return milestone
    if not found:
        raise SystemExit(f"{long_run} holds no training state at step {at} (it is at {current_step(long_run)}) "
                         f"and its committed milestone is not at {at}: branch it at a step its state.pt, "
                         f"state_prev.pt or milestone holds")
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(long_run, tmp, ignore=shutil.ignore_patterns("state*.pt", "model_step*.pt", "synthval_*.json"))
    shutil.copy2(found[0], tmp / STATE_NAME)  # (the CSV log is cut back to `at` when the branch resumes)
    tmp.rename(dest)
    return None


def epe_cells(run_folder: Path, model: str, step: int) -> list[float | None]:
    """EPE px of the four cells from the driver-style scores RUN/synthval_<set>_stepNNNNNN.json."""
    cells: list[float | None] = []
    for name, factor in CELLS:
        path = run_folder / f"synthval_{name}_step{step:06d}.json"
        row = None
        if path.exists():
            summary = json.loads(path.read_text())["summary"]
            row = next((r for r in summary if r["model"] == model and float(r["factor"]) == factor
                        and r["color"] == "gray"), None)
        cells.append(None if row is None else float(row["epe"]))
    return cells


def report(run: str, variant: str, at: int, steps: int) -> str:
    """Markdown: the long run and the trial at --at and --at + --steps, the four cells and their mean."""
    model = RUNS[run][1]
    long_scores = RESULTS / "recipe2" / f"{run}_small"
    trial_scores = RESULTS / "switch" / variant / f"{run}_small"
    head = ["run", "change", "step"] + [f"{s} k={k}" for s, k in CELLS] + ["mean"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = [("long run", "unchanged", long_scores, at), ("long run", "unchanged", long_scores, at + steps),
            ("trial", variant, trial_scores, at + steps)]
    for label, data, folder, step in rows:
        cells = epe_cells(folder, model, step)
        mean = "–" if None in cells else f"{sum(cells) / len(cells):.2f}"
        shown = ["–" if c is None else f"{c:.2f}" for c in cells]
        lines.append("| " + " | ".join([f"{run} {label}", data, str(step)] + shown + [mean]) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, type=Path, help="RUNS: corpora, held-out sets, recipe2/<run>_small")
    ap.add_argument("--run", default="igev", help=f"the long run to branch, one of {', '.join(RUNS)}")
    ap.add_argument("--at", type=int, required=True, help="the step the long run stands at (a milestone)")
    ap.add_argument("--steps", type=int, default=MILESTONE, help="steps to train the branch on")
    ap.add_argument("--variant", default="near_data",
                    help="a recipe_ablation variant that changes --data, or one of " + ", ".join(OPTION_SWITCHES))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--report", action="store_true", help="only print the comparison so far")
    args = ap.parse_args()
    if args.run not in RUNS:
        ap.error(f"--run: choose from {', '.join(RUNS)}")
    if args.variant not in VARIANTS and args.variant not in OPTION_SWITCHES:
        ap.error(f"--variant: choose from {', '.join(list(VARIANTS) + list(OPTION_SWITCHES))}")
    if not args.report:
        if args.variant in OPTION_SWITCHES:  # on the data the long run reads at --at
            change = ["--data", data_at(args.at, args.root)[0]] + OPTION_SWITCHES[args.variant][1]
        else:
            data = variant_data(args.variant)
            if data is None:
                ap.error(f"variant {args.variant} changes no data (it has no --data): choose one that does")
            data = data.replace("{root}", str(args.root))
            gen = [sys.executable, "-m", "ivf.data.corpus", "--workers", str(args.threads), "--out"]
            for folder, opts in EXTRA_CORPORA.items():
                if folder in data and subprocess.run(gen + [str(args.root / folder)] + opts).returncode != 0:
                    return 1
            change = ["--data", data]
        trial = args.root / "switch" / args.variant / f"{args.run}_small"
        start = branch(args.root / "recipe2" / f"{args.run}_small", trial, args.at,
                       MILESTONES / milestone_file(args.run))
        sets = {"plain": args.root / "synthval_235x304", "real": args.root / "synthreal_235x304"}
        base = [sys.executable, "-m", "ivf.cli", "train", "--threads", str(args.threads)]
        status = train_round_robin({args.run: trial}, args.at + args.steps, MILESTONE, base, sets, args.threads,
                                   run_args={args.run: RUNS[args.run] + change},
                                   recipe_of=lambda _: recipe(SCHEDULE), keep=RESULTS / "switch" / args.variant,
                                   continue_from={args.run: start} if start is not None else None)
        if status != 0:
            return status
    print(report(args.run, args.variant, args.at, args.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
