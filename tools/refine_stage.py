"""The refine stage (issue 14; README "Recipe ablations", round 8 chose it): every finished like-for-like run of
tools/train_recipe2.py given its own sub-pixel refiner on the 1/4 grid, trained alone on the frozen network.

    .venv/bin/python tools/refine_stage.py --root RUNS [--steps 8000] [--runs igev,mc,mc+a,igev_sym] [--ship DIR]

Each run starts from its committed weights at the end of its schedule (30,000 steps; ivf_40k's 40,000;
train_recipe2.committed: the shipped files, igev_sym's and ivf_40k's milestones), gets `--set refine.stride=4`
(ivf.nn.refine: a refiner that starts as the identity) and trains only it (`--train-only refiner`: the network
stays exactly as committed) for --steps by its own recipe options
(train_recipe2.RUNS: mc+a's inputs, igev_sym's symmetric augmentation) and round 8's shared ones: BatchNorm frozen,
peak lr 1e-3, OneCycle over --steps, seed 0, the plain corpus in the same order for every run
(recipe_ablation.recipe). ivf's stage is round 8's own run (recipe_ablation `ref4`: the same options, seed, data and
order), committed as assets/checkpoints/milestones/refine/ivf_small.pt, so the default runs are the other four,
trained one after the other, each to its end in --chunk turns. Runs live in RUNS/refine_stage/<run>_small
(resumable: rerun the same command; a finished run is skipped). Each finished run is scored on both
held-out synthetic sets (RUN/synthval_<plain|real>_stepNNNNNN.json, copied to docs/results/refine_stage/, as the
long runs' milestones). With --ship DIR the finished weights are copied as fp16 files with model cards into DIR
(tools/ship_checkpoints.py; igev_sym in DIR/igev_sym), which tools/final_eval.py reads with --weights DIR --steps
STEPS. The real scenes are never used here.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from recipe_ablation import REAL_SYNTH, recipe
from train_recipe2 import RUNS, committed, milestone_file
from train_small_models import CORPUS, RESULTS, SYNTH, evaluate_milestones, restore_hint, train_round_robin

TOOLS = Path(__file__).resolve().parent
# what the stage changes for every run: a refiner, trained alone on the frozen network (round 8's `ref4`,
# recipe_ablation.REFINER_ONLY + refine.stride=4)
STAGE = ["--set", "refine.stride=4", "--batchnorm", "frozen", "--lr", "1e-3", "--train-only", "refiner"]


def run_options(run: str) -> list[str]:
    """The `ivf train` options of one run's stage: its own recipe options, the stage's, its start weights."""
    return RUNS[run] + STAGE + ["--init", str(committed(run))]


def ship(run: str, folder: Path, dest: Path, step: int) -> None:
    """The stage's weights of `run` at `step` as an fp16 file with its card in DEST/milestone_file(run)."""
    model = RUNS[run][1]
    out = dest / Path(milestone_file(run)).parent
    subprocess.run([sys.executable, str(TOOLS / "ship_checkpoints.py"), "--root", str(folder.parent), "--models",
                    model, "--run", f"{model}={folder}", "--dest", str(out), "--step", str(step)], check=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, type=Path, help="RUNS: corpus, held-out sets, refine_stage/<run>_small")
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--chunk", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", default="igev,mc,mc+a,igev_sym", help=f"comma-separated of {', '.join(RUNS)}")
    ap.add_argument("--ship", type=Path, default=None, metavar="DIR", help="copy the finished weights here (fp16)")
    args = ap.parse_args()
    names = [n for n in args.runs.split(",") if n]
    if any(n not in RUNS for n in names):
        ap.error(f"--runs: choose from {', '.join(RUNS)}")
    missing = [committed(n) for n in names if not committed(n).is_file()]
    if missing:
        ap.error("no committed weights to start from: " + "; ".join(restore_hint(p) for p in missing))
    corpus = args.root / "corpus_235x304"
    sets = {"plain": args.root / "synthval_235x304", "real": args.root / "synthreal_235x304"}
    gen = [sys.executable, "-m", "ivf.data.corpus", "--workers", str(args.threads), "--out"]
    for cmd in (gen + [str(corpus)] + CORPUS, gen + [str(sets["plain"])] + SYNTH,
                gen + [str(sets["real"])] + REAL_SYNTH):
        if subprocess.run(cmd).returncode != 0:
            return 1
    base = [sys.executable, "-m", "ivf.cli", "train", "--threads", str(args.threads), "--data", f"corpus:{corpus}"]
    for n in names:  # one run to its end before the next: each is scored and shipped as soon as it is done
        run = args.root / "refine_stage" / f"{n}_small"
        if train_round_robin({n: run}, args.steps, args.chunk, base, run_args={n: run_options(n)},
                             recipe_of=recipe) != 0:
            return 1
        evaluate_milestones(RUNS[n][1], run, sets, args.threads, RESULTS / "refine_stage")  # kept in the repo too
        if args.ship:
            ship(n, run, args.ship, args.steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
