"""The shipped configuration's tables on the real scenes, composed from the two measurements it consists of.

    .venv/bin/python tools/shipped_table.py [--budget docs/results/final_budget/real_scenes.json]
        [--plain docs/results/final_refine/real_scenes.json] [--from igev=docs/results/final/real_scenes.json]
        [--checkpoints assets/checkpoints]

No new measurement: the shipped weights are those measured in --plain (docs/results/final_refine, input scale 1);
since then only the stored test-time configs of ivf, mc and mc+a changed (tools/scale_budget.py --ship: 1.25
within a disparity budget, measured once in --budget at every k, and from RULE_K.md only up to a right-view factor
K = `scale_max_factor`). Above K the shipped config runs the pair at its own size without a coarse pass
(ivf.models.base.StereoNetwork.run_scale), which is exactly --plain's configuration. So each cell is --budget's
row where the checkpoint's config applies the budget at that k and --plain's row elsewhere; SGBM comes from
--plain, igev from docs/results/final (its shipped weights are the 30,000-step ones: --plain holds its refine
stage, which was not promoted). Prints where each cell came from, then mean EPE, median and bad-2 tables and
issue 14's verdict (final_eval.print_report).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from final_eval import print_report


def budget_factors(checkpoint: Path) -> tuple[float, float] | None:
    """(budget px, K; 0 = every k) of a checkpoint whose stored config has a scale budget, else None."""
    from ivf.models.checkpoint import read_checkpoint
    from ivf.models.input_scale import budget_on

    cfg = read_checkpoint(checkpoint).config or {}
    if not budget_on(cfg.get("input_scale", 1.0), cfg.get("scale_budget_px", 0.0)):
        return None
    return float(cfg["scale_budget_px"]), float(cfg.get("scale_max_factor", 0))


def compose(plain: list[dict], budget: list[dict], limits: dict[str, float]) -> tuple[list[dict], list[str]]:
    """Summary rows of the shipped config: `budget`'s row for a model in `limits` at k <= its K (0: every k),
    `plain`'s otherwise; and one line per model saying which k came from where."""
    from_budget = {(r["model"], r["factor"]): r for r in budget if r["color"] == "gray"}
    rows, used = [], {}
    for r in plain:
        if r["color"] != "gray":
            continue
        m, f = r["model"], r["factor"]
        k_max = limits.get(m)
        take = k_max is not None and (k_max == 0 or f <= k_max) and (m, f) in from_budget
        rows.append(from_budget[(m, f)] if take else r)
        used.setdefault(m, []).append(f"k={f:g} {'budget' if take else 'plain'}")
    return rows, [f"{m}: {', '.join(v)}" for m, v in used.items()]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget", type=Path, default=Path("docs/results/final_budget/real_scenes.json"))
    ap.add_argument("--plain", type=Path, default=Path("docs/results/final_refine/real_scenes.json"))
    ap.add_argument("--from", dest="other", action="append", metavar="MODEL=JSON",
                    help="take MODEL's rows from this JSON instead of --plain (default igev=docs/results/final/...)")
    ap.add_argument("--checkpoints", type=Path, default=Path("assets/checkpoints"))
    args = ap.parse_args()
    from ivf.models import checkpoint_stem

    plain = json.loads(args.plain.read_text())["summary"]
    for spec in args.other or ["igev=docs/results/final/real_scenes.json"]:
        model, _, path = spec.partition("=")
        if not path:
            ap.error(f"--from {spec!r}: give MODEL=JSON")
        own = {r["factor"]: r for r in json.loads(Path(path).read_text())["summary"] if r["model"] == model}
        plain = [own.get(r["factor"], r) if r["model"] == model else r for r in plain]
    budget = json.loads(args.budget.read_text())["summary"]
    limits = {}
    for m in dict.fromkeys(r["model"] for r in budget):
        found = budget_factors(args.checkpoints / f"{checkpoint_stem(m)}_small.pt")
        if found is not None:
            limits[m] = found[1]
            print(f"{m}: input scale within a {found[0]:g} px budget, "
                  f"{'every k' if found[1] == 0 else f'k <= {found[1]:g}'}")
    rows, sources = compose(plain, budget, limits)
    print("cells: " + "; ".join(sources))
    print_report(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
