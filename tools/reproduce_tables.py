"""The paper's ablations at small size (issue 15): Table 4 (input modes), Table 5 (K peaks), Table 6 (fusion).

    .venv/bin/python tools/reproduce_tables.py --root RUNS --tables table4,table5,table6,seeds [--steps 1000]
    .venv/bin/python tools/reproduce_tables.py --root RUNS --report

Every variant is IVF small trained by one short recipe (tools/train_recipe2.py's: BatchNorm frozen, own
correlation extractor, batch 4, 192x256, 8 iterations, `--precision auto`: bf16 or fp32 by the CPU, kept in
each run's run.json) from the same seed on the same corpus in the same order, differing only in the `--set`
of its row; runs live in RUNS/reproduce/<table>/<row> and are trained one after the other, each to its end
(resumable: rerun the command). Each finished run is scored at k = 4, right view grey, 8 iterations (as
trained), on the 48 held-out synthetic scenes (RUNS/synthval_235x304), on
the 48 held-out realistic ones (`--style real`, RUNS/synthreal_235x304) and on ../shared/data/stereo — the
real scenes are measured for the report only, never to choose anything. The scores go to
docs/results/reproduce_<steps>/ in the repo (commit them): the run state lives outside the repo and may be
lost with its machine, a finished run's scores are not, and `--report` reads only them. A longer --steps
is a new set of runs (each run's OneCycle schedule spans its --steps) with its own results folder. The
paper's own numbers are not in our notes (../shared/DESIGN.md names the tables, not their values): the column
says so. Rows that build the same network (each table's default row) share one run. The "seeds" table is not
the paper's: the default network trained again from seeds 1 and 2, whose spread says how large a difference
between two rows one short run can show.
"""
from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
from pathlib import Path

from recipe_ablation import REAL_SYNTH
from train_recipe2 import RECIPE
from train_small_models import CORPUS, RESULTS, SYNTH, current_step, train_round_robin

from ivf.models.configs import make_config
from ivf.models.settings import apply_settings

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "stereo"
BASE = ["--model", "ivf", "--set", "corr.backbone=convnext_atto"]
# table -> (what it varies, {row: (paper's label, its --set values)}); the shipped default is marked *
TABLES: dict[str, tuple[str, dict[str, tuple[str, list[str]]]]] = {
    "table4": ("input processing: the left view each branch sees", {
        "plain": ("I_L for both volumes", ["input_mode=plain"]),
        "degraded": ("I_L' for both volumes", ["input_mode=degraded"]),
        "swapped": ("I_L for f^cor, I_L' for f^cat", ["input_mode=swapped"]),
        "ivf": ("I_L' for f^cor, I_L for f^cat *", ["input_mode=ivf"]),
    }),
    "table5": ("K, peaks of GRU1's multi-peak lookup (small default 3)",
               {f"k{k}": (f"K = {k}" + (" *" if k == 3 else ""), [f"peaks={k}"]) for k in (1, 2, 3, 4)}),
    "table6": ("fusion scheme", {
        "f1": ("1: no fusion", ["fusion=1"]),
        "f2": ("2: GRU1 -> GRU2 at every iteration", ["fusion=2"]),
        "f3": ("3: GRU2 -> GRU1 at every iteration", ["fusion=3"]),
        "f4": ("4: both directions at every iteration", ["fusion=4"]),
        "f5": ("5: both directions, two phases *", ["fusion=5"]),
    }),
    # not a table of the paper: the default network again from other seeds (initialisation, data order and
    # augmentation), so a difference between two rows above can be read against the run-to-run spread
    "seeds": ("the default network from other seeds: run-to-run spread",
              {f"s{s}": (f"seed {s}" + (" *" if s == 0 else ""), []) for s in (0, 1, 2)}),
}
# 8 iterations, the runs' training iterations, as for every small model in the README (a checkpoint straight
# from the trainer would otherwise run its config's valid_iters, 16)
EVAL = ["--factors", "4", "--color", "gray", "--iters", "8"]


def run_args(table: str, row: str) -> list[str]:
    sets = TABLES[table][1][row][1]
    return BASE + [a for s in sets for a in ("--set", s)] + RECIPE


def seed_of(key: str) -> int:
    """The training seed of "table/row": 0, except the rows of the seed table ("seeds/s2" -> 2)."""
    table, row = key.split("/")
    return int(row[1:]) if table == "seeds" else 0


def run_folders(root: Path, tables: list[str]) -> dict[str, Path]:
    """"table/row" -> its run folder. Rows that build the default network (each table's * row) share
    RUNS/reproduce/default, whichever tables are asked for: it is trained once, not three times."""
    default = apply_settings(make_config("ivf", "small"), [BASE[-1]])
    folders = {}
    for t in tables:
        for r, (_, sets) in TABLES[t][1].items():
            same = apply_settings(default, sets) == default and seed_of(f"{t}/{r}") == 0
            folders[f"{t}/{r}"] = root / "reproduce" / ("default" if same else f"{t}/{r}")
    return folders


def recipe(steps: int, seed: int = 0) -> list[str]:
    return ["--size", "small", "--steps", str(steps), "--batch", "4", "--crop", "192", "256", "--iters", "8",
            "--seed", str(seed), "--ckpt-every", "250", "--keep-at", str(steps), "--workers", "1", "--no-progress",
            "--log-every", "10"]


def results_dir(results: Path, root: Path, run: Path, steps: int) -> Path:
    """Where a run's scores are kept in the repo: RESULTS/reproduce_<steps>/<the run's folder under reproduce/>."""
    return results / f"reproduce_{steps}" / run.relative_to(root / "reproduce")


RUN_FIELDS = ("steps", "samples_seen", "precision", "hardware", "wall_s", "history", "settings", "commit")


def score(run: Path, out_dir: Path, sets: dict[str, Path], steps: int, threads: int) -> None:
    """Score a finished run on each set into OUT_DIR/score_<set>.json, with OUT_DIR/run.json: how it trained."""
    from ivf.models.checkpoint import read_checkpoint

    ckpt = run / f"model_step{steps:06d}.pt"
    out_dir.mkdir(parents=True, exist_ok=True)
    if ckpt.exists() and not (out_dir / "run.json").exists():
        meta = read_checkpoint(ckpt).meta
        (out_dir / "run.json").write_text(json.dumps({k: meta.get(k) for k in RUN_FIELDS}, indent=1) + "\n")
    for name, folder in sets.items():
        out = out_dir / f"score_{name}.json"
        if out.exists() or not ckpt.exists() or not folder.exists():
            continue
        cmd = [sys.executable, "-m", "ivf.cli", "eval", "--data", str(folder), "--models", "ivf", "--checkpoint",
               f"ivf={ckpt}", "--threads", str(threads), "--json", str(out), "--no-progress"] + EVAL
        subprocess.run(cmd)


def _cell(path: Path) -> str:
    if not path.exists():
        return "–"
    row = json.loads(path.read_text())["summary"][0]
    return f"{row['epe']:.2f} / {row['d1']:.1f}"


# the sets each run is scored on (score_<set>.json): held-out synthetic, held-out realistic, shared real
SETS = ("synth48", "synthreal48", "real")


def _spread(kept: list[Path]) -> str:
    """max - min of the EPE over the scored runs of one set, e.g. "0.21 px over 3 seeds"."""
    epes = [json.loads(p.read_text())["summary"][0]["epe"] for p in kept if p.exists()]
    return f"{max(epes) - min(epes):.2f} px over {len(epes)} seeds" if len(epes) > 1 else "–"


def report(root: Path, results: Path, tables: list[str], steps: int) -> str:
    out = []
    folders = run_folders(root, tables)
    for t in tables:
        what, rows = TABLES[t]
        out += [f"**{t}** ({what}; k = 4 grey; EPE px / D1 %; * = the default)", "",
                "| row | steps | held-out synthetic (48) | held-out realistic synthetic (48) | shared real scenes "
                "(23) | paper |", "|---|---|---|---|---|---|"]
        kept = {r: results_dir(results, root, folders[f"{t}/{r}"], steps) for r in rows}
        for r, (label, _) in rows.items():
            done = steps if (kept[r] / "score_synth48.json").exists() else current_step(folders[f"{t}/{r}"])
            cells = " | ".join(_cell(kept[r] / f"score_{name}.json") for name in SETS)
            paper = "–" if t == "seeds" else "not in our notes"
            out.append(f"| {label} | {done}/{steps} | {cells} | {paper} |")
        if t == "seeds":
            cells = " | ".join(_spread([k / f"score_{name}.json" for k in kept.values()]) for name in SETS)
            out.append(f"| spread (max - min EPE) | | {cells} | – |")
        out.append("")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, type=Path, help="RUNS: corpus, held-out set, reproduce/<table>/<row>")
    ap.add_argument("--tables", default="table4,table5,table6,seeds")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--results", type=Path, default=RESULTS,
                    help="where the finished runs' scores go (default docs/results in the repo)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--real", type=Path, default=REAL, help="the shared real scenes (report only)")
    ap.add_argument("--report", action="store_true", help="only print the tables of what is scored so far")
    args = ap.parse_args()
    tables = [t for t in args.tables.split(",") if t]
    if any(t not in TABLES for t in tables):
        ap.error(f"--tables: choose from {', '.join(TABLES)}")
    if not args.report:
        corpus, synth = args.root / "corpus_235x304", args.root / "synthval_235x304"
        synthreal = args.root / "synthreal_235x304"
        gen = [sys.executable, "-m", "ivf.data.corpus", "--workers", str(args.threads), "--out"]
        for cmd in (gen + [str(corpus)] + CORPUS, gen + [str(synth)] + SYNTH, gen + [str(synthreal)] + REAL_SYNTH):
            if subprocess.run(cmd).returncode != 0:
                return 1
        keys = {}  # one run per distinct network: its first "table/row"
        for key, folder in run_folders(args.root, tables).items():
            keys.setdefault(folder, key)
        runs = {key: folder for folder, key in keys.items()}
        own = {key: run_args(*key.split("/")) for key in runs}
        base = [sys.executable, "-m", "ivf.cli", "train", "--threads", str(args.threads), "--data", f"corpus:{corpus}"]
        sets = dict(zip(SETS, (synth, synthreal, args.real)))  # score_<set>.json, in SETS' order
        for key, run in runs.items():  # one run to its end, scored, then the next: a lost machine loses one
            kept = results_dir(args.results, args.root, run, args.steps)
            if (kept / "score_synth48.json").exists():
                continue
            if train_round_robin({key: run}, args.steps, args.steps, base, run_args={key: own[key]},
                                 recipe_of=functools.partial(recipe, seed=seed_of(key))) != 0:
                return 1
            score(run, kept, sets, args.steps, args.threads)
    print(report(args.root, args.results, tables, args.steps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
