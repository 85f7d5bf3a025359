"""The like-for-like small models by the issue-14 recipe, round-robin and resumable (issue 14, deliverables 3-4).

    .venv/bin/python tools/train_recipe2.py --root RUNS [--steps 30000] [--chunk 2000] [--models ...] [--until STEP]
        [--stop-by HH:MM]

Seven runs, one recipe, the same data in the same order: `ivf`, `igev`, `mc`, `mc+a` (MC-Stereo trained on its own
inputs I_L', I_R up), `igev_sym` (IGEV trained without the right-view degradation: the paper's protocol for its
baselines), `igev_q` (IGEV on the 1/4 grid, from 2026-12-24: does a finer grid trained from scratch lift precision?
Dropped at 10,000 by its rule) and `ivf_40k` (from 2026-12-25: ivf branched at its step 20,000 onto a 40,000-step
schedule, SCHEDULES: does a longer schedule help?). What the recipe ablation (tools/recipe_ablation.py, README
"Recipe ablations") chose on held-out synthetic scenes only is in RECIPE / RUNS below. Round 2 (2,000 steps, README
"Recipe ablations"): BatchNorm frozen at identity beat trained BatchNorm (mean held-out EPE 6.90 vs 7.21 px), so it
stays frozen as in tools/train_small_models.py; a peak learning rate of 4e-4 beat 2e-4 (6.36 vs 6.90 px); IVF small
keeps its own ConvNeXt-atto correlation extractor (round 1: 7.90 vs 7.95 px with the shared trunk); the realistic
half of the data did not help (round 1: 8.10 px) and stays out.

The runs advance one milestone (MILESTONE steps) at a time in turn, so each milestone lands within one
session and its fp16 weights can be committed (tools/ship_checkpoints.py --dest assets/checkpoints/milestones).
The run state lives outside the repo: a run directory without one continues from its committed milestone
(`--continue-from`, default the committed milestones; `ivf train --continue`: the weights, step, schedule and
data order go on, AdamW's moments and the random states start afresh, and the model card's history says so).

Every milestone is evaluated between chunks on both held-out synthetic sets (plain and
`--style real`) into RUN/synthval_<set>_stepNNNNNN.json, its summary copied to
docs/results/recipe2/<run>_small/ (commit it): the learning curve, and the only input for choosing a
checkpoint. The real scenes are measured once, at the end, for the report.

`--stop-by HH:MM` (this machine's local time, within 24 hours) is a session's end: the trainer then running is
stopped by SIGTERM and saves at its step, and the latest weights of every run the driver trained are copied as
their milestone files (fp16 + card, tools/ship_checkpoints.py without --step; only the 2,000-step milestones are
scored), ready to commit, so a lost machine loses nothing past them.
"""
from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
from pathlib import Path

from recipe_ablation import EXTRA_CORPORA, REAL_SYNTH
from schedules import SCHEDULES, STEPS
from train_small_models import (
    CORPUS,
    RESULTS,
    STOPPED,
    SYNTH,
    checkpoint_step,
    evaluate_milestones,
    train_round_robin,
)

from ivf.models import checkpoint_has_refiner, checkpoint_stem

MILESTONE = 2000  # 15 points of the learning curve over 30,000 steps
# the ablation's choice (README "Recipe ablations"): options every run shares, and each run's own
RECIPE = ["--batchnorm", "frozen", "--lr", "4e-4"]  # round 2: lr 4e-4 6.36 vs 6.90 px; BN trained 7.21
RUNS = {
    "ivf": ["--model", "ivf", "--set", "corr.backbone=convnext_atto"],
    "igev": ["--model", "igev"],
    "mc": ["--model", "mc"],
    "mc+a": ["--model", "mc+a"],
    "igev_sym": ["--model", "igev", "--symmetric"],
    # the 1/4 grid trained from scratch (README "The long like-for-like runs": decided at step 10,000 against igev's
    # curve); GRUs, volumes and the U-Net's output at 1/4, the U-Net on the full view
    "igev_q": ["--model", "igev", "--set", "downsample=2", "--set", "concat.backbone_scale=1"],
}
# ivf on a longer schedule (README "Recipe ablations"): the ivf run's committed step-20,000 weights continued on a
# 40,000-step OneCycle schedule (SCHEDULES), decided at its end against ivf's step 30,000; ivf's options otherwise
RUNS["ivf_40k"] = RUNS["ivf"]
# The runs' data by step ({root} = RUNS): from each start step on, every run reads that --data, so the five runs
# switch at the same step and stay like for like. One phase so far: both data-switch trials (tools/data_switch_trial.py,
# README "Where the errors lie") lost against the unchanged run, half the samples on near-surface scenes from igev's
# 6,000 (mean held-out EPE at 8,000: 4.18 px against 3.84) and half on scenes textured also with 60 more
# photographs from igev's 8,000 (at 10,000: 3.65 against 3.57), so the plain corpus stays.
DATA_PHASES: list[tuple[int, str]] = [(0, "corpus:{root}/corpus_235x304")]


def data_at(step: int, root: Path) -> tuple[str, int | None]:
    """The --data spec of the phase of DATA_PHASES that `step` lies in, and the next phase's start (None)."""
    spec, stop = DATA_PHASES[0][1], None
    for i, (start, phase_spec) in enumerate(DATA_PHASES):
        if start <= step:
            spec = phase_spec
            stop = DATA_PHASES[i + 1][0] if i + 1 < len(DATA_PHASES) else None
    return spec.replace("{root}", str(root)), stop


TOOLS = Path(__file__).resolve().parent
SHIPPED = TOOLS.parent / "assets" / "checkpoints"
MILESTONES = SHIPPED / "milestones"


def milestone_file(run: str) -> str:
    """A run's committed milestone under MILESTONES, as tools/ship_checkpoints.py names it: <stem>_small.pt, in
    a folder of the run's name when the run is a variant of its model (igev_sym/igev_small.pt)."""
    model = RUNS[run][1]
    return ("" if run == model else f"{run}/") + f"{checkpoint_stem(model)}_small.pt"


def committed(run: str, folder: Path = MILESTONES) -> Path:
    """The committed weights a run without a training state continues from: its milestone file in `folder`; for
    the default folder, where a finished run's milestone was promoted (tools/ship_checkpoints.py --promote) and
    removed, the shipped file of that name in assets/checkpoints — unless that file has a refiner (a refine
    stage's output is not the run's own weights: then the missing milestone path, see
    train_small_models.restore_hint)."""
    kept = Path(folder) / milestone_file(run)
    shipped = SHIPPED / milestone_file(run)
    if kept.is_file() or Path(folder) != MILESTONES or not shipped.is_file():
        return kept
    return kept if checkpoint_has_refiner(shipped) else shipped


def ship_command(run: str, root: Path, dest: Path = MILESTONES) -> list[str]:
    """tools/ship_checkpoints.py copying the run's latest weights (fp16 + card) to dest/milestone_file(run)."""
    model = RUNS[run][1]
    return [sys.executable, str(TOOLS / "ship_checkpoints.py"), "--root", str(root / "recipe2"), "--models", model,
            "--run", f"{model}={root / 'recipe2' / f'{run}_small'}",
            "--dest", str(dest / Path(milestone_file(run)).parent)]


def schedule_of(names: list[str], steps: int | None = None) -> int:
    """The one schedule length the chosen runs share: their SCHEDULES entry, else STEPS; `steps` (--steps) must
    agree with a run's own. ValueError where they differ (a driver trains one schedule at a time)."""
    own = {n: SCHEDULES.get(n, steps or STEPS) for n in names}
    if len(set(own.values())) > 1 or (steps is not None and set(own.values()) != {steps}):
        mixed = ", ".join(f"{n} {s:,}" for n, s in own.items())
        raise ValueError(f"--models: these runs have different schedules ({mixed} steps"
                         f"{f', --steps {steps:,}' if steps else ''}); train each schedule in its own call")
    return next(iter(own.values()))


def deadline(hhmm: str, now: datetime.datetime | None = None) -> float:
    """time.time() of the next HH:MM (local time) after `now`."""
    try:
        at = datetime.datetime.strptime(hhmm, "%H:%M").time()
    except ValueError:
        raise SystemExit(f"--stop-by: {hhmm!r} is not a time HH:MM (e.g. 14:45)") from None
    now = now or datetime.datetime.now()
    when = datetime.datetime.combine(now.date(), at)
    return (when if when > now else when + datetime.timedelta(days=1)).timestamp()


def keep_latest(runs: list[str], root: Path, dest: Path = MILESTONES) -> None:
    """Copy each run's latest weights over its milestone file where they are ahead of it (a session's end)."""
    for run in runs:
        latest, kept = root / "recipe2" / f"{run}_small" / "model.pt", dest / milestone_file(run)
        if not latest.is_file() or (kept.is_file() and checkpoint_step(latest) <= checkpoint_step(kept)):
            continue
        subprocess.run(ship_command(run, root, dest), check=True)
        print(f"[train_recipe2] {run}: latest weights (step {checkpoint_step(latest)}) kept as {kept}; commit them",
              flush=True)


def recipe(steps: int) -> list[str]:
    keep = ",".join(str(s) for s in range(MILESTONE, steps + 1, MILESTONE))
    return RECIPE + ["--size", "small", "--steps", str(steps), "--batch", "4", "--crop", "192", "256", "--iters",
                     "8", "--seed", "0", "--ckpt-every", "250", "--keep-at", keep, "--workers", "1",
                     "--no-progress", "--log-every", "10"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, type=Path, help="RUNS: corpora, held-out sets, recipe2/<run>_small")
    ap.add_argument("--steps", type=int, default=None, help=f"the schedule's length (default {STEPS:,}, or the "
                    "chosen runs' own: SCHEDULES)")
    ap.add_argument("--until", type=int, default=None, metavar="STEP",
                    help="stop when the chosen runs reach STEP (their schedule stays --steps long)")
    ap.add_argument("--chunk", type=int, default=MILESTONE, help="steps a run advances before the next one's turn")
    ap.add_argument("--stop-by", default=None, metavar="HH:MM",
                    help="stop the trainer at this local time and keep every trained run's latest weights")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--models", default=",".join(n for n in RUNS if n not in SCHEDULES),
                    help=f"comma-separated of {', '.join(RUNS)} (default: the runs of the {STEPS:,}-step schedule)")
    ap.add_argument("--continue-from", default=str(MILESTONES), metavar="DIR",
                    help="committed milestones a run without a training state continues from (default "
                         "assets/checkpoints/milestones; '' to start such runs from scratch)")
    args = ap.parse_args()
    names = [n for n in args.models.split(",") if n]
    if any(n not in RUNS for n in names):
        ap.error(f"--models: choose from {', '.join(RUNS)}")
    try:
        args.steps = schedule_of(names, args.steps)
    except ValueError as exc:
        ap.error(str(exc))
    corpus = args.root / "corpus_235x304"
    sets = {"plain": args.root / "synthval_235x304", "real": args.root / "synthreal_235x304"}
    phases = [(start, spec.replace("{root}", str(args.root))) for start, spec in DATA_PHASES]
    gen = [sys.executable, "-m", "ivf.data.corpus", "--workers", str(args.threads), "--out"]
    cmds = [gen + [str(corpus)] + CORPUS, gen + [str(sets["plain"])] + SYNTH, gen + [str(sets["real"])] + REAL_SYNTH]
    cmds += [gen + [str(args.root / folder)] + opts for folder, opts in EXTRA_CORPORA.items()
             if any(folder in spec for _, spec in phases)]  # the extra corpora a phase reads
    for cmd in cmds:
        if subprocess.run(cmd).returncode != 0:
            return 1
    base = [sys.executable, "-m", "ivf.cli", "train", "--threads", str(args.threads)]
    runs = {n: args.root / "recipe2" / f"{n}_small" for n in names}
    kept = {n: committed(n, Path(args.continue_from)) for n in names} if args.continue_from else {}
    stop = min(args.until or args.steps, args.steps)
    stop_at = deadline(args.stop_by) if args.stop_by else None
    moved: list[str] = []
    status = 0
    for i, (start, data) in enumerate(phases):  # each phase takes every run to the next phase's start
        end = min(stop, phases[i + 1][0]) if i + 1 < len(phases) else stop
        if status != 0 or end <= start:
            continue
        status = train_round_robin(runs, end, args.chunk, base, sets, args.threads,
                                   run_args={n: RUNS[n] + ["--data", data] for n in names},
                                   recipe_of=lambda _: recipe(args.steps),
                                   continue_from={n: p for n, p in kept.items() if p.is_file()},
                                   keep=RESULTS / "recipe2", stop_at=stop_at, moved=moved)
    if status == STOPPED:  # the session's end: keep what moved, then stop (no evaluation past the deadline)
        keep_latest(moved, args.root, Path(args.continue_from) if args.continue_from else MILESTONES)
        return 0
    for n in names:  # catch up on milestones a stopped driver missed
        evaluate_milestones(RUNS[n][1], runs[n], sets, args.threads, RESULTS / "recipe2")
    return status


if __name__ == "__main__":
    sys.exit(main())
