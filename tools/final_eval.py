"""Issue 14's goal, measured once: the finished networks, igev_sym and SGBM on the real scenes.

    .venv/bin/python tools/final_eval.py [--data ../shared/data/stereo] [--weights assets/checkpoints/milestones]
        [--steps 30000] [--out docs/results/final] [--threads 2]

Run it from the repository root (the default paths are relative to it).

It refuses to run unless every run's committed weights stand at --steps, the pre-registered end of its schedule
(so no milestone is chosen), and it refuses to run again once OUT holds a result (the real scenes are measured
once, for the report). It runs the documented `ivf eval` twice, grey right view, k = 1, 2, 4, 6, 8, each model's
own iterations: first ivf, igev, mc, mc+a and SGBM, then igev_sym as `igev` with its own weights. It writes both
JSONs and the command behind each (commands.json), and prints three tables from them (rows: models, columns:
k): mean EPE, median EPE (the mean over scenes of each scene's median) and bad-2. Then it prints the goal's
verdict: ivf's mean EPE must be below SGBM's at every k, and its bad-2 below SGBM's at k >= 2.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

FACTORS = "1,2,4,6,8"
# run name -> (model name for `ivf eval`, its folder under --weights)
RUNS = {"ivf": ("ivf", ""), "igev": ("igev", ""), "mc": ("mc", ""), "mc+a": ("mc+a", ""),
        "igev_sym": ("igev", "igev_sym")}
COMMANDS = "commands.json"  # result file name -> the `ivf eval` command that wrote it
METRICS = (("epe", "mean EPE (px)"), ("median", "median EPE (px, mean over scenes)"), ("bad2", "bad-2 (%)"))


def weights_file(run: str) -> Path:
    """Where tools/ship_checkpoints.py puts a run's weights, relative to --weights."""
    from ivf.models import checkpoint_stem

    model, folder = RUNS[run]
    return Path(folder) / f"{checkpoint_stem(model)}_small.pt"


def weights_step(path: Path) -> int:
    """The training step a committed checkpoint was saved at (its meta['steps'])."""
    import torch

    if not path.exists():
        raise SystemExit(f"final_eval: no weights at {path}: ship every run first (tools/ship_checkpoints.py)")
    return int(torch.load(path, map_location="cpu", weights_only=True)["meta"]["steps"])


def unfinished(weights: Path, steps: int) -> list[str]:
    """'run at N' for each run whose committed weights are not at `steps`."""
    found = {run: weights_step(weights / weights_file(run)) for run in RUNS}
    return [f"{run} at {n:,}" for run, n in found.items() if n != steps]


def eval_command(data: str, runs: list[str], weights: Path, out: Path, threads: int) -> list[str]:
    """`ivf eval` for `runs` (which map to distinct model names) with their committed weights."""
    models = [RUNS[r][0] for r in runs]
    with_sgbm = ["sgbm"] if "ivf" in runs else []  # SGBM once, beside ivf, for the goal's comparison
    cmd = ["ivf", "eval", "--data", data, "--models", ",".join(models + with_sgbm),
           "--factors", FACTORS, "--color", "gray", "--threads", str(threads), "--no-progress", "--json", str(out)]
    for run, model in zip(runs, models):
        cmd += ["--checkpoint", f"{model}={weights / weights_file(run)}"]
    return cmd


def record_commands(path: Path, commands: dict[str, str]) -> None:
    """Keep the exact command behind each result JSON beside them (the model cards quote it)."""
    path.write_text(json.dumps(commands, indent=1) + "\n")


def merged_summary(main_json: Path, sym_json: Path) -> list[dict]:
    """Both evaluations' summary rows, igev_sym's renamed from 'igev'."""
    rows = json.loads(main_json.read_text())["summary"]
    sym = [{**r, "model": "igev_sym"} for r in json.loads(sym_json.read_text())["summary"]]
    return rows + sym


def table(summary: list[dict], key: str, title: str) -> str:
    """A markdown table of `key`: rows = models, columns = k."""
    factors = list(dict.fromkeys(r["factor"] for r in summary))
    models = list(dict.fromkeys(r["model"] for r in summary))
    cell = {(r["model"], r["factor"]): r[key] for r in summary}
    fmt = "{:.1f}" if key.startswith("bad") else "{:.2f}"
    lines = [f"**{title}**", "", "| model | " + " | ".join(f"k={f:g}" for f in factors) + " |",
             "|---|" + "---|" * len(factors)]
    for m in models:
        lines.append(f"| {m} | " + " | ".join("-" if cell.get((m, f)) is None else fmt.format(cell[(m, f)])
                                              for f in factors) + " |")
    return "\n".join(lines)


def verdict(summary: list[dict]) -> tuple[bool, list[str]]:
    """The goal: ivf's mean EPE below SGBM's at every k and its bad-2 below SGBM's at k >= 2; lines per k with
    the margins (ivf minus SGBM, negative: ivf ahead)."""
    by = {(r["model"], r["factor"]): r for r in summary}
    met, lines = True, []
    for f in dict.fromkeys(r["factor"] for r in summary if r["model"] == "ivf"):
        ivf, sgbm = by[("ivf", f)], by[("sgbm", f)]
        d_epe, d_bad = ivf["epe"] - sgbm["epe"], ivf["bad2"] - sgbm["bad2"]
        ok = d_epe < 0 and (f < 2 or d_bad < 0)
        met &= ok
        lines.append(f"k={f:g}: EPE ivf {ivf['epe']:.2f} vs SGBM {sgbm['epe']:.2f} ({d_epe:+.2f} px), bad-2 "
                     f"{ivf['bad2']:.1f} vs {sgbm['bad2']:.1f} ({d_bad:+.1f} points)"
                     f"{'' if f >= 2 else ' (bad-2 not part of the goal at k=1)'}: {'met' if ok else 'NOT met'}")
    return met, lines


def print_report(summary: list[dict]) -> None:
    """The three tables (METRICS) and the goal's verdict, as printed after the measurement."""
    for key, title in METRICS:
        print("\n" + table(summary, key, title))
    met, lines = verdict(summary)
    print("\n" + "\n".join(lines) + f"\ngoal {'met' if met else 'NOT met'}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="../shared/data/stereo")
    ap.add_argument("--weights", type=Path, default=Path("assets/checkpoints/milestones"))
    ap.add_argument("--steps", type=int, default=30000, help="the step every run's weights must stand at")
    ap.add_argument("--out", type=Path, default=Path("docs/results/final"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    main_json, sym_json = args.out / "real_scenes.json", args.out / "real_scenes_igev_sym.json"
    if main_json.exists() or sym_json.exists():
        print(f"final_eval: {args.out} already holds the measurement; the real scenes are measured once",
              file=sys.stderr)
        return 2
    late = unfinished(args.weights, args.steps)
    if late:
        print(f"final_eval: not every run is at {args.steps:,}: {', '.join(late)}; train on "
              "(tools/train_recipe2.py) and ship, then run this again", file=sys.stderr)
        return 2
    commands = {}
    for runs, out in ((["ivf", "igev", "mc", "mc+a"], main_json), (["igev_sym"], sym_json)):
        cmd = eval_command(args.data, runs, args.weights, out, args.threads)
        print("$ " + " ".join(cmd), flush=True)
        subprocess.run([sys.executable, "-m", "ivf.cli", *cmd[1:]], check=True)
        commands[out.name] = " ".join(cmd)
        record_commands(args.out / COMMANDS, commands)
    print_report(merged_summary(main_json, sym_json))
    return 0


if __name__ == "__main__":
    sys.exit(main())
