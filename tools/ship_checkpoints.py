"""Copy the current small-model weights into assets/checkpoints (fp16) with a model card each.

    .venv/bin/python tools/ship_checkpoints.py --root /work/train_runs --eval out/eval_small.json \
        [--models ivf,igev,mc]

The eval JSON is `ivf eval`'s output (DESIGN §7) for the shipped checkpoints on ../shared/data/stereo at
k = 1, 2, 4, 8 with a grey right view; the card quotes its summary and the command that made it.
Weights are stored in fp16 (halving the size); `ivf.models.load` casts them back to fp32.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
DEST = ROOT / "assets" / "checkpoints"
EVAL_CMD = ("ivf eval --data ../shared/data/stereo --models ivf,igev,mc,mc+a,sgbm --factors 1,2,4,6,8 --color gray --iters 8 "
            "--json out/eval_small.json")


def last_rows(log: Path, n: int = 20) -> list[dict]:
    rows = list(csv.DictReader(log.open())) if log.exists() else []
    return rows[-n:]


def card(name: str, meta: dict, rows: list[dict], summary: list[dict], params: int) -> str:
    loss = sum(float(r["loss"]) for r in rows) / max(len(rows), 1)
    epe = sum(float(r["epe"]) for r in rows) / max(len(rows), 1)
    lines = [
        f"# `{name}_small` — model card", "",
        "**Not the paper's SceneFlow weights.** Trained from scratch on this project's on-the-fly synthetic "
        "scenes only (no real data), on a 2-core CPU; expect far lower accuracy than the published models.", "",
        "| field | value |", "|---|---|",
        f"| architecture | `{name}`, size `small` ({params / 1e6:.2f} M parameters) |",
        f"| data | `{meta.get('data')}`: ivf.data.synthetic scenes, seeded per sample (the same samples, in the "
        "same order, for ivf, igev and mc), IGEV's spatial/photometric augmentation + asymmetric degradation "
        "of the right view (k ~ U(1, 8) bilinear, grey with p = 0.5; no blur/noise/JPEG), defaults of "
        "`ivf.data.augment.AugmentConfig` |",
        f"| steps | {meta.get('steps')} of a 10,000-step OneCycle schedule ({meta.get('samples_seen')} samples) |",
        f"| batch, crop, iterations | {meta.get('batch')}, {meta.get('crop')}, {meta.get('iters')} |",
        f"| optimiser | AdamW lr {meta.get('lr')} (OneCycle, linear), weight decay 1e-5, grad clip 1.0 |",
        f"| precision | {meta.get('precision')} autocast |",
        f"| wall time | {float(meta.get('wall_s', 0)) / 3600:.2f} h |",
        f"| hardware | {meta.get('hardware')} |",
        f"| final training loss (mean of the last {len(rows)} log rows) | {loss:.3f} (training EPE {epe:.2f} px) |",
        f"| seed | {meta.get('seed')} |",
        f"| inference iterations | {meta.get('iters')} by default (= training iterations; the config stored in the "
        "file says so) |",
        f"| code | commit {meta.get('commit')} |",
        f"| stored | fp16 weights (loaded as fp32) |", "",
        "## EPE / D1 on ../shared/data/stereo (23 real and synthetic scenes, evaluation only)", "",
        f"Right view downsampled by k (bilinear) and grey; mean over scenes. Command: `{EVAL_CMD}`", "",
    ]
    rows_m = [s for s in summary if s["model"] in (name, "sgbm")]
    factors = sorted({s["factor"] for s in rows_m})
    lines.append("| model | " + " | ".join(f"k={f:g}" for f in factors) + " |")
    lines.append("|---|" + "---|" * len(factors))
    for m in (name, "sgbm"):
        cells = []
        for f in factors:
            s = next((s for s in rows_m if s["model"] == m and s["factor"] == f), None)
            cells.append("-" if s is None or s["epe"] is None else f"{s['epe']:.2f} / {s['d1']:.1f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--eval", type=Path, default=None)
    ap.add_argument("--models", default="ivf,igev,mc")
    args = ap.parse_args()
    from ivf.models.checkpoint import atomic_torch_save

    summary = json.loads(args.eval.read_text())["summary"] if args.eval else []
    DEST.mkdir(parents=True, exist_ok=True)
    for name in args.models.split(","):
        run = args.root / f"{name}_small"
        src = run / "model.pt"
        if not src.exists():
            print(f"skip {name}: no {src}", file=sys.stderr)
            continue
        obj = torch.load(src, map_location="cpu", weights_only=True)
        obj["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in obj["state_dict"].items()}
        # default inference iterations = those it was trained with: the small cascade's last stage (from
        # iteration 9 on) never ran in training, so more iterations would use an untrained update block
        obj["config"]["valid_iters"] = int(obj["meta"].get("iters", obj["config"]["valid_iters"]))
        atomic_torch_save(obj, DEST / f"{name}_small.pt")
        params = sum(v.numel() for k, v in obj["state_dict"].items()
                     if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
        (DEST / f"{name}_small.md").write_text(card(name, obj["meta"], last_rows(run / "train_log.csv"),
                                                    summary, params))
        print(f"shipped {name}: step {obj['meta'].get('steps')} -> {DEST / (name + '_small.pt')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
