"""Recipe ablation (issue 14): short runs of recipe variants, scored on held-out synthetic scenes only.

    .venv/bin/python tools/recipe_ablation.py --root RUNS [--steps 1000] [--variants base,bn_train,...]
    .venv/bin/python tools/recipe_ablation.py --root RUNS --report [--markdown OUT.md]
    .venv/bin/python tools/recipe_ablation.py --root RUNS --folder ablation2k --steps 2000 \
        --variants recipe2,sep_corr,recipe2_lr4e-4                       # round 2

Every variant trains from the same seed on the same data in the same order (the pre-generated corpus of
tools/train_small_models.py, RUNS/corpus_235x304, written first if missing), batch 4, crop 192x256,
8 iterations, bf16, its own OneCycle schedule over --steps; only the options of the variant differ. The runs
advance round-robin in chunks (resumable: rerun the same command), so whenever the session stops their step
counts differ by at most one chunk. Each finished run is evaluated on every held-out synthetic set present
(RUNS/synthval_235x304: 48 plain generator scenes, seeds 1,000,000..; RUNS/synthreal_235x304: 48 scenes of
`--style real`, seeds 2,000,000.., styled like real pairs; more sets with --sets) at k = 1 and
k = 4 grey, 8 iterations, into RUN/score_<set>.json, and --report prints the table. The real scenes in
../shared/data/stereo are never used here: recipes are chosen on these scores alone.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

from train_small_models import CORPUS, SYNTH, current_step, restore_hint, train_round_robin

# name -> (what changes against `bn_train`, the run's own options). `base` is the recipe before issue 14.
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "base": ("before: every BatchNorm2d frozen at init (IGEV's freeze_bn)", ["--model", "ivf", "--batchnorm",
                                                                              "frozen"]),
    "bn_train": ("BatchNorm2d trained (from-scratch default)", ["--model", "ivf", "--batchnorm", "train"]),
    "sep_corr": ("+ own correlation extractor (ConvNeXt-atto U-Net, as MC small)",
                 ["--model", "ivf", "--batchnorm", "train", "--set", "corr.backbone=convnext_atto"]),
    "lr4e-4": ("+ peak lr 4e-4 (2x)", ["--model", "ivf", "--batchnorm", "train", "--lr", "4e-4"]),
    # half the samples from the `--style real` corpus (ivf.data.realism.REAL; 5,000 pairs, each drawn 4x as often)
    "real_data": ("+ half the data from realistic scenes (--style real)",
                  ["--model", "ivf", "--batchnorm", "train", "--data", "corpus:{root}/corpus_235x304,"
                   "corpus:{root}/corpus_real_235x304*4"]),
}
# round 2 (README "Recipe ablations"): the recipe round 1 chose, against it with a doubled peak lr
RECIPE2 = ["--model", "ivf", "--batchnorm", "frozen", "--set", "corr.backbone=convnext_atto"]
VARIANTS["recipe2"] = ("round 1's choice: BatchNorm2d frozen + own correlation extractor", RECIPE2)
VARIANTS["recipe2_lr4e-4"] = ("recipe2 + peak lr 4e-4 (2x)", RECIPE2 + ["--lr", "4e-4"])
# round 3 candidate (README "Where the errors lie"): the long runs' recipe with half its data from scenes whose
# nearest surface is nearer (NEAR_CORPUS), for the near surfaces that fail most
VARIANTS["near_data"] = ("recipe2_lr4e-4 + half the data from near-surface scenes (--scene-range-min 0.25)",
                         RECIPE2 + ["--lr", "4e-4", "--data", "corpus:{root}/corpus_235x304,"
                                    "corpus:{root}/corpus_near_235x304*4"])
# round 3 candidate (issue 14 item 3, a wider photo set): half the data from scenes textured also with the 60
# photographs of Debian's wallpaper packages (PHOTO_CORPUS; `bash tools/photo_packages.sh` installs them)
VARIANTS["photo_data"] = ("recipe2_lr4e-4 + half the data textured also with 60 more photographs (--photos)",
                          RECIPE2 + ["--lr", "4e-4", "--data", "corpus:{root}/corpus_235x304,"
                                     "corpus:{root}/corpus_photos_235x304*4"])
# round 3 candidate (README "Where they stand": ivf behind the identically trained igev): GRU2 reads IGEV's combined
# lookup, the GEV plus the all-pairs correlation of the concatenation features, instead of the GEV alone
VARIANTS["gru2_corr"] = ("recipe2_lr4e-4 + GRU2 looks up the all-pairs correlation too, as IGEV (gru2_corr)",
                         RECIPE2 + ["--lr", "4e-4", "--set", "gru2_corr=true"])
# round 4 (warm starts: short runs from scratch cannot see sub-pixel effects, round 3): the shipped 30,000-step
# ivf_small fine-tuned over --steps at a quarter of its peak lr, on the same corpus or half from realistic scenes
# rounds 4-8 fine-tuned or refined the shipped 30,000-step ivf_small; since its refine stage was promoted the
# shipped file has a refiner, so those rounds start from the 30,000-step file restored beside the milestones
# (train_small_models.restore_hint says how)
IVF_30K = str(Path(__file__).resolve().parents[1] / "assets" / "checkpoints" / "milestones" / "ivf_small.pt")
FINE_TUNE = RECIPE2 + ["--init", IVF_30K, "--lr", "1e-4"]
VARIANTS["ft"] = ("the shipped 30,000-step ivf_small fine-tuned (recipe2, peak lr 1e-4)", FINE_TUNE)
VARIANTS["ft_real"] = ("ft + half the data from realistic scenes (--style real)",
                       FINE_TUNE + ["--data", "corpus:{root}/corpus_235x304,corpus:{root}/corpus_real_235x304*4"])
# round 5's third variant: gru2_corr (round 3) as a warm start, GRU2's first conv widened with zero weights on the
# correlation taps (ivf.models.ivf_astereo.add_gru2_corr), so it starts as the shipped network
VARIANTS["ft_gru2corr"] = ("ft + GRU2 looks up the all-pairs correlation too (gru2_corr, widened from zero)",
                           FINE_TUNE + ["--set", "gru2_corr=true"])
# round 6 (README "Recipe ablations"): a sub-pixel refiner after the GRUs (ivf.nn.refine) on the 1/4 or the 1/2 grid,
# added to the shipped weights as the identity (its residual conv starts at zero) and fine-tuned with them
VARIANTS["ft_refine4"] = ("ft + a sub-pixel refiner on the 1/4 grid (refine.stride=4, new weights from zero)",
                          FINE_TUNE + ["--set", "refine.stride=4"])
VARIANTS["ft_refine2"] = ("ft + a sub-pixel refiner on the 1/2 grid (refine.stride=2, new weights from zero)",
                          FINE_TUNE + ["--set", "refine.stride=2"])
# round 7: round 6's refiners barely moved (median |change| 0.01 px after 800 steps at lr <= 1e-4 from a zero
# residual conv), so the refiner alone is trained, at 10x the lr, on the shipped network it refines (frozen)
REFINER_ONLY = RECIPE2 + ["--init", IVF_30K, "--lr", "1e-3", "--train-only", "refiner"]
VARIANTS["ref4"] = ("the shipped ivf_small frozen + a refiner on the 1/4 grid trained alone (peak lr 1e-3)",
                    REFINER_ONLY + ["--set", "refine.stride=4"])
VARIANTS["ref2"] = ("the shipped ivf_small frozen + a refiner on the 1/2 grid trained alone (peak lr 1e-3)",
                    REFINER_ONLY + ["--set", "refine.stride=2"])
# round 10 (README "Test-time input scale": the networks' median error falls when their 1/8 grid lands on finer
# pixels): the shipped igev_small (30,000 steps, no refiner) fine-tuned on its own 1/8 grid, against the same
# fine-tune on the 1/4 grid (the official layout: GRUs, volumes and U-Net output at 1/4), warm-started by name and
# shape (the U-Net then runs on the full view; its last stem at 1/4 gets the 32 channels the 1/8 stem had, so the
# matching head keeps its shape; the 1/4 stem and upsampler start new)
IGEV_30K = str(Path(__file__).resolve().parents[1] / "assets" / "checkpoints" / "igev_small.pt")
IGEV_FT = ["--model", "igev", "--batchnorm", "frozen", "--init", IGEV_30K, "--lr", "1e-4"]
VARIANTS["ft_igev8"] = ("the shipped igev_small fine-tuned on its 1/8 grid (peak lr 1e-4)", IGEV_FT)
VARIANTS["ft_igev4"] = ("ft_igev8 on the 1/4 grid (downsample=2, U-Net on the full view; warm start by name and "
                        "shape)", IGEV_FT + ["--set", "downsample=2", "--set", "concat.backbone_scale=1",
                                             "--set", "concat.stem_ch=16,32"])
DEFAULT_VARIANTS = "base,bn_train,sep_corr,lr4e-4,real_data"
# the realistic corpus and held-out set (seeds apart from the plain corpus 0..19,999 and held-out 1,000,000..)
REAL_CORPUS = ["--style", "real", "--count", "5000", "--height", "235", "--width", "304", "--first-seed", "100000"]
# nearest surface at 192 * 2^U(-2, 0) = 48..192 px instead of 12..192 (seeds apart from every other corpus)
NEAR_CORPUS = ["--scene-range-min", "0.25", "--count", "5000", "--height", "235", "--width", "304", "--first-seed",
               "300000"]
# the plain generator, its photographs the bundled 16 and the folders tools/photo_packages.sh installs (seeds apart)
PHOTO_CORPUS = ["--photos", "/usr/share/backgrounds/mate/nature", "--photos", "/usr/share/wallpapers", "--count",
                "5000", "--height", "235", "--width", "304", "--first-seed", "400000"]
# the extra corpora a variant's --data may read (RUNS/<folder>), each written only when a chosen variant reads it
EXTRA_CORPORA = {"corpus_real_235x304": REAL_CORPUS, "corpus_near_235x304": NEAR_CORPUS,
                 "corpus_photos_235x304": PHOTO_CORPUS}
REAL_SYNTH = ["--style", "real", "--scenes", "--count", "48", "--height", "235", "--width", "304",
              "--first-seed", "2000000"]
EVAL = ["--factors", "1,4", "--color", "gray", "--iters", "8"]


def _option(name: str, flag: str) -> str | None:
    """The value a variant gives `flag` (None when it does not give it)."""
    args = VARIANTS[name][1]
    return args[args.index(flag) + 1] if flag in args else None


def variant_data(name: str) -> str | None:
    """A variant's own --data spec, with its {root} placeholder for RUNS (None: it reads the shared corpus)."""
    return _option(name, "--data")


def recipe(steps: int) -> list[str]:
    """The options every variant shares (its own --lr, --set, --batchnorm come first and win)."""
    return ["--size", "small", "--steps", str(steps), "--batch", "4", "--crop", "192", "256", "--iters", "8",
            "--seed", "0", "--ckpt-every", "250", "--keep-at", str(steps), "--workers", "1", "--no-progress",
            "--log-every", "10"]


def start_of(names: list[str]) -> str | None:
    """The --init checkpoint the variants warm-start from (None: they train from scratch); one per round, so that
    its own score is the row every fine-tune is compared with."""
    warm = [n for n in names if _option(n, "--init") is not None]
    inits = {_option(n, "--init") for n in warm}
    if warm and (len(warm) != len(names) or len(inits) > 1):
        raise ValueError(f"variants {', '.join(names)} mix warm starts and runs from scratch, or several starts: "
                         "run them as separate rounds (--folder)")
    return next(iter(inits), None)


def score(model: str, ckpt: Path, out_dir: Path, sets: dict[str, Path], threads: int) -> None:
    """`ivf eval` of one checkpoint on each held-out set into OUT_DIR/score_<set>.json (skipped when that score
    exists or the checkpoint does not)."""
    for set_name, folder in sets.items():
        out = out_dir / f"score_{set_name}.json"
        if out.exists() or not ckpt.exists():
            continue
        out_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "ivf.cli", "eval", "--data", str(folder), "--models", model, "--checkpoint",
               f"{model}={ckpt}", "--threads", str(threads), "--json", str(out), "--no-progress"] + EVAL
        if subprocess.run(cmd).returncode != 0:
            print(f"[recipe_ablation] warning: scoring {ckpt} on {set_name} failed", flush=True)


def _cell(path: Path, model: str, factor: str, keys: tuple[str, str] = ("epe", "d1")) -> str:
    """`keys` of the grey-right summary row of `model` at `factor` in an `ivf eval` JSON as "A / B" (px, %), "–"
    when absent."""
    if not path.exists():
        return "–"
    summary = json.loads(path.read_text())["summary"]
    row = next((r for r in summary if r["model"] == model and float(r["factor"]) == float(factor)
                and r["color"] == "gray"), None)
    return "–" if row is None or row.get(keys[0]) is None else f"{row[keys[0]]:.2f} / {row[keys[1]]:.1f}"


def report(root: Path, names: list[str], sets: dict[str, Path], steps: int, folder: str = "ablation") -> str:
    """Markdown table: variant, change, steps trained, EPE / D1 % at k = 1 and 4 on each held-out set, then the
    precision target (README "The precision gap"): mean over the first set's scenes of their median error px /
    bad-1 % at k = 1. Warm-started variants get their start's row first (its weights scored as they are)."""
    first = next(iter(sets))
    head = ["variant", "change", "steps"] + [f"{s} k={k}" for s in sets for k in ("1", "4")]
    head.append(f"{first} k=1 median / bad-1")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def row(label: str, change: str, trained: str, run: Path, model: str) -> str:
        cells = [_cell(run / f"score_{s}.json", model, k) for s in sets for k in ("1", "4")]
        cells.append(_cell(run / f"score_{first}.json", model, "1", ("median", "bad1")))
        return "| " + " | ".join([label, change, trained] + cells) + " |"

    start = start_of(names)
    if start is not None:
        lines.append(row("start", f"the --init weights ({Path(start).name}) as they are", "0",
                         root / folder / "start", _option(names[0], "--model")))
    for name in names:
        run = root / folder / name
        lines.append(row(name, VARIANTS[name][0], f"{current_step(run)}/{steps}", run, _option(name, "--model")))
    return "\n".join(lines)


def _per_scene(path: Path, model: str) -> dict[tuple[str, float], float]:
    """(scene, factor) -> EPE of `model`'s grey-right rows in an `ivf eval` JSON (empty when absent)."""
    if not path.exists():
        return {}
    rows = json.loads(path.read_text())["results"]
    return {(r["scene"], float(r["factor"])): r["epe"] for r in rows if r["model"] == model and r["color"] == "gray"}


def paired(root: Path, names: list[str], sets: dict[str, Path], folder: str = "ablation") -> str:
    """Markdown table of each warm-started variant against its start, scene by scene: in how many scenes its EPE
    is lower, the median and the mean of the per-scene differences (px; negative: the variant better), and the
    largest gain. A mean that moves while the median does not is a few scenes, not the typical one."""
    start = root / folder / "start"
    lines = ["| variant | set k | scenes better | median diff | mean diff | largest gain |", "|---" * 6 + "|"]
    for name in names:
        model = _option(name, "--model")
        for s in sets:
            ref, own = _per_scene(start / f"score_{s}.json", model), _per_scene(root / folder / name /
                                                                               f"score_{s}.json", model)
            for k in sorted({f for _, f in ref}):
                diffs = [own[key] - ref[key] for key in ref if key[1] == k and key in own]
                if not diffs:
                    continue
                better = sum(d < 0 for d in diffs)
                lines.append(f"| {name} | {s} k={k:g} | {better} / {len(diffs)} | {statistics.median(diffs):+.3f} | "
                             f"{statistics.fmean(diffs):+.3f} | {min(diffs):+.2f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", required=True, type=Path, help="RUNS: corpus, held-out sets and ablation/<variant>")
    ap.add_argument("--steps", type=int, default=1000, help="steps per variant (its OneCycle schedule)")
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default=DEFAULT_VARIANTS, help=f"comma-separated of {', '.join(VARIANTS)}")
    ap.add_argument("--sets", default="", metavar="NAME=DIR,...", help="more held-out synthetic scene folders")
    ap.add_argument("--folder", default="ablation", help="runs live in ROOT/FOLDER/<variant> (a new folder for "
                    "a round at another --steps: each run's OneCycle schedule spans its --steps)")
    ap.add_argument("--report", action="store_true", help="only print the table of what is scored so far")
    ap.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    names = [n for n in args.variants.split(",") if n]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}: choose from {', '.join(VARIANTS)}")
    try:
        start = start_of(names)
    except ValueError as e:
        ap.error(str(e))
    if start is not None and not args.report and not Path(start).is_file():
        ap.error(restore_hint(Path(start)))
    sets = {"synth48": args.root / "synthval_235x304", "synthreal48": args.root / "synthreal_235x304"}
    sets.update({k: Path(v) for k, _, v in (item.partition("=") for item in args.sets.split(",") if item)})
    if not args.report:
        corpus = args.root / "corpus_235x304"
        gen = [sys.executable, "-m", "ivf.data.corpus", "--workers", str(args.threads), "--out"]
        read = " ".join(a for n in names for a in VARIANTS[n][1])
        cmds = [gen + [str(corpus)] + CORPUS, gen + [str(sets["synth48"])] + SYNTH,
                gen + [str(sets["synthreal48"])] + REAL_SYNTH]
        cmds += [gen + [str(args.root / folder)] + opts for folder, opts in EXTRA_CORPORA.items() if folder in read]
        for cmd in cmds:
            if subprocess.run(cmd).returncode != 0:
                return 1
        runs = {n: args.root / args.folder / n for n in names}
        base = [sys.executable, "-m", "ivf.cli", "train", "--threads", str(args.threads), "--data", f"corpus:{corpus}"]
        own = {n: [a.replace("{root}", str(args.root)) for a in VARIANTS[n][1]] for n in names}
        if train_round_robin(runs, args.steps, args.chunk, base, run_args=own, recipe_of=recipe) != 0:
            return 1
        if start is not None:
            score(_option(names[0], "--model"), Path(start), args.root / args.folder / "start", sets, args.threads)
        for n in names:
            score(_option(n, "--model"), runs[n] / f"model_step{args.steps:06d}.pt", runs[n], sets, args.threads)
    table = report(args.root, names, sets, args.steps, args.folder)
    if start is not None:
        table += "\n\nScene by scene against the start:\n\n" + paired(args.root, names, sets, args.folder)
    print(table)
    if args.markdown:
        args.markdown.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
